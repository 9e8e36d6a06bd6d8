"""Static compliance of the rod finger in closed form, and the fit of its stiffness scales to the tet-FEM finger.

The rod finger (:class:`~cgraph_envs.rod_manipulator.sim.RodManipulatorParams`) is a chain of rigid bodies whose
joints lump bending and shear compliance at their positions z_j: c_b,j = 1 / bend_j, c_s,j = 1 / shear_j. Under a small
lateral force F at the tip point (z = -120 mm) the load cases of :mod:`.calibration` have closed forms:

- clamped (the base held, nothing else): tip deflection / F = sum_j c_b,j (z_j - z_tip)^2 + c_s,j over every joint;
- a guided piece (both end sections' rotations held): deflection / F = sum_j c_b,j M_j (z_j - z_tip) + c_s,j with
  M_j = (z_j - z_tip) + M_0 and M_0 making sum_j c_b,j M_j = 0, over the joints of that piece;
- the mid frame held, tip free: the distal joints as a cantilever (first rule) and the proximal ones as a guided
  piece (second rule).

Newton's static solution of the same chain matches these sums (``tests/envs/test_rod_manipulator_calibration_rod.py``
measures it), so they serve to fit the three stiffness scales of the parameters: the bending scales of the upper and
lower soft parts and the shear scale, chosen to minimise the largest relative error over the four FEM cases below.
``python -m cgraph_envs.rod_manipulator.stiffness`` prints the fit and the table of ``docs/envs/rod_manipulator.md``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .sim import MID_ZONE, TIP_ZONE, RodManipulatorParams

__all__ = ["FEM_CASES", "fit_stiffness_scales", "rod_compliance"]

FEM_CASES: tuple[str, ...] = ("clamped_tip_force", "guided_mid_distal", "guided_mid_proximal", "guided_mid_tip_distal")
"""The lateral load cases of :mod:`.calibration` that the rod can reproduce exactly (a tip force, the base clamped,
the mid frame free or guided, the tip frame free or guided)."""

_MM = 1.0e-3


def rod_compliance(params: RodManipulatorParams, case: str) -> float:
    """Closed-form compliance [mm/N] of the rod finger of ``params`` in FEM load case ``case``."""
    segments = params.segments()
    joints = params.joint_stiffness()
    z = np.array([segments[j + 1][0] for j in range(len(joints))]) * _MM  # joint j sits on top of body j + 1
    bend = np.array([1.0 / joint["bend"] for joint in joints])
    shear = np.array([1.0 / joint["shear"] for joint in joints])
    z_tip = TIP_ZONE[1] * _MM
    upper = z >= MID_ZONE[0] * _MM  # the joints above the mid zone

    def cantilever(select: np.ndarray) -> float:
        return float(np.sum(bend[select] * (z[select] - z_tip) ** 2 + shear[select]))

    def guided(select: np.ndarray) -> float:
        arm = z[select] - z_tip
        end_moment = -np.sum(bend[select] * arm) / np.sum(bend[select])
        return float(np.sum(bend[select] * (arm + end_moment) * arm + shear[select]))

    value = {
        "clamped_tip_force": lambda: cantilever(np.ones_like(upper)),
        "guided_mid_distal": lambda: cantilever(~upper),
        "guided_mid_proximal": lambda: guided(upper),
        "guided_mid_tip_distal": lambda: guided(~upper),
    }
    if case not in value:
        raise ValueError(f"unknown load case {case!r}; the rod reproduces {list(FEM_CASES)}")
    return value[case]() * 1000.0  # m/N -> mm/N


def fit_stiffness_scales(reference: dict[str, float], params: RodManipulatorParams | None = None
                         ) -> RodManipulatorParams:
    """``params`` with the bending and shear scales that minimise max |log(rod / FEM)| over ``reference``.

    Args:
        reference: FEM compliance [mm/N] by load case (keys from :data:`FEM_CASES`).
        params: The parameters to start from (their scales are the initial guess); the defaults if None.
    """
    from scipy.optimize import minimize  # only the fit needs it

    params = params or RodManipulatorParams()
    start = np.log([params.bending_scale_upper, params.bending_scale_lower, params.shear_scale])

    def scaled(log_scales: np.ndarray) -> RodManipulatorParams:
        upper, lower, shear = np.exp(log_scales)
        return dataclasses.replace(params, bending_scale_upper=float(upper), bending_scale_lower=float(lower),
                                   shear_scale=float(shear))

    def worst(log_scales: np.ndarray) -> float:
        candidate = scaled(log_scales)
        return max(abs(math.log(rod_compliance(candidate, case) / value)) for case, value in reference.items())

    result = minimize(worst, start, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
    return scaled(result.x)


def main() -> None:
    """Print the FEM reference, the unscaled and the fitted rod, and the fitted scales."""
    from .calibration import reference_tip_compliance

    reference = {case: reference_tip_compliance(case) for case in FEM_CASES}
    raw = dataclasses.replace(RodManipulatorParams(), bending_scale_upper=1.0, bending_scale_lower=1.0,
                              shear_scale=1.0)
    fitted = fit_stiffness_scales(reference, raw)
    print(f"fitted scales: bending_scale_upper={fitted.bending_scale_upper:.4f}, "
          f"bending_scale_lower={fitted.bending_scale_lower:.4f}, shear_scale={fitted.shear_scale:.4f}")
    defaults = RodManipulatorParams()
    print("\n| case | FEM [mm/N] | rod, E-B + Timoshenko | ratio | rod, defaults | ratio |")
    print("|---|---:|---:|---:|---:|---:|")
    for case, value in reference.items():
        plain, tuned = rod_compliance(raw, case), rod_compliance(defaults, case)
        print(f"| {case} | {value:.4f} | {plain:.4f} | {plain / value:.3f} | {tuned:.4f} | {tuned / value:.3f} |")


if __name__ == "__main__":
    main()
