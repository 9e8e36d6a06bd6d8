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

__all__ = ["FEM_CASES", "fit_stiffness_scales", "newton_compliances", "rod_compliance"]

FEM_CASES: tuple[str, ...] = ("clamped_tip_force", "guided_mid_distal", "guided_mid_proximal", "guided_mid_tip_distal")
"""The lateral load cases of :mod:`.calibration` that the rod can reproduce exactly (a tip force, the base clamped,
the mid frame free or guided, the tip frame free or guided)."""

_MM = 1.0e-3


def _chain(params: RodManipulatorParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Joint heights z_j [m], bending and shear compliances c_b,j [rad/(N m)], c_s,j [m/N], and whether each joint
    lies above the mid zone."""
    segments = params.segments()
    joints = params.joint_stiffness()
    z = np.array([segments[j + 1][0] for j in range(len(joints))]) * _MM  # joint j sits on top of body j + 1
    bend = np.array([1.0 / joint["bend"] for joint in joints])
    shear = np.array([1.0 / joint["shear"] for joint in joints])
    return z, bend, shear, z >= MID_ZONE[0] * _MM


def _case_compliance(case: str, z: np.ndarray, bend: np.ndarray, shear: np.ndarray, upper: np.ndarray) -> float:
    """The closed forms of the module docstring [mm/N]."""
    z_tip = TIP_ZONE[1] * _MM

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


def rod_compliance(params: RodManipulatorParams, case: str) -> float:
    """Closed-form compliance [mm/N] of the rod finger of ``params`` in FEM load case ``case``."""
    return _case_compliance(case, *_chain(params))


def fit_stiffness_scales(reference: dict[str, float], params: RodManipulatorParams | None = None
                         ) -> RodManipulatorParams:
    """``params`` with the bending and shear scales that minimise max |log(rod / FEM)| over ``reference``.

    The compliances are linear in the inverse scales, so the chain is integrated once; a coarse grid of scales
    (0.25 to 4) seeds a Nelder-Mead refinement of the (non-smooth) worst-case error.

    Args:
        reference: FEM compliance [mm/N] by load case (keys from :data:`FEM_CASES`).
        params: The parameters whose other fields (geometry, material) to keep; the defaults if None.
    """
    from scipy.optimize import minimize  # only the fit needs it

    params = params or RodManipulatorParams()
    unit = dataclasses.replace(params, bending_scale_upper=1.0, bending_scale_lower=1.0, shear_scale=1.0)
    z, bend, shear, upper = _chain(unit)

    def worst(log_scales: np.ndarray) -> float:
        scale_upper, scale_lower, scale_shear = np.exp(log_scales)
        scaled_bend = bend / np.where(upper, scale_upper, scale_lower)
        return max(abs(math.log(_case_compliance(case, z, scaled_bend, shear / scale_shear, upper) / value))
                   for case, value in reference.items())

    grid = np.log(np.geomspace(0.25, 4.0, 13))
    seeds = sorted(np.array(np.meshgrid(grid, grid, grid)).reshape(3, -1).T, key=worst)
    results = [minimize(worst, point, method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-10, "maxiter": 4000})
               for point in seeds[:5]]
    upper_scale, lower_scale, shear_scale = np.exp(min(results, key=lambda result: result.fun).x)
    return dataclasses.replace(params, bending_scale_upper=float(upper_scale), bending_scale_lower=float(lower_scale),
                               shear_scale=float(shear_scale))


def newton_compliances(params: RodManipulatorParams | None = None, *, iterations: int = 20,
                       load_stiffness: float = 10.0, anchor_offset: float = 10.0) -> dict[str, float]:
    """Compliance [mm/N] of the simulated finger 0 in every case of :data:`FEM_CASES`, measured in Newton.

    A spring of ``load_stiffness`` [N/m] from the tip point (z = -120) to an anchor moved ``anchor_offset`` [mm] along
    +y loads the finger (an implicit load: an explicit force would enter VBD's predictor and, with few iterations,
    bias the settled state); the mid / tip frames are held or free as the case says. After the deflection settles
    (a held action changes it by less than 2e-4 mm) the load is the spring's stretch times its stiffness. A settled
    state is VBD's fixed point, the static equilibrium, whatever the iteration count; ``iterations`` only speeds the
    settling (the environment's 5 reach the same compliance, slower; docs/envs/rod_manipulator.md#calibration).
    """
    import warp as wp

    from .sim import RodManipulatorSim

    base = dataclasses.replace(params or RodManipulatorParams(), tip_load_stiffness=load_stiffness,
                               iterations=iterations)

    def settle(drive_mid: bool, drive_tip: bool) -> tuple[float, float, float]:
        sim = RodManipulatorSim(1, params=dataclasses.replace(base, drive_mid_frames=drive_mid,
                                                              drive_tip_frames=drive_tip))
        rest_mid = float(sim.body_poses()[0, sim.layout.mid_body[0], 1])
        offset = np.zeros((1, 2, 3))
        offset[0, 0, 1] = anchor_offset
        sim.move_tip_anchors(offset)
        hold = wp.zeros((1, 9), dtype=float, device=sim.device)
        previous = math.inf
        for _ in range(60):
            sim.step(hold)
            tip = float(sim.effectors.numpy()[0, 0, 1])
            if abs(tip - previous) < 2e-4:
                break
            previous = tip
        else:
            raise RuntimeError("the loaded finger did not settle in 60 actions")
        mid = float(sim.body_poses()[0, sim.layout.mid_body[0], 1]) - rest_mid
        return tip, mid, load_stiffness * (anchor_offset - tip) * _MM

    tip, _, load = settle(False, False)
    cases = {"clamped_tip_force": tip / load}
    tip, mid, load = settle(True, False)
    cases["guided_mid_distal"] = (tip - mid) / load
    cases["guided_mid_proximal"] = mid / load
    tip, mid, load = settle(True, True)
    cases["guided_mid_tip_distal"] = (tip - mid) / load
    return cases


def main(argv: list[str] | None = None) -> None:
    """Print the FEM ground truth, the unscaled and the calibrated rod (closed form, and with ``--newton`` measured in
    the simulator), and the fitted scales."""
    import argparse

    from .calibration import reference_tip_compliance

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--newton", action="store_true", help="also measure the calibrated finger in Newton")
    args = parser.parse_args(argv)
    reference = {case: reference_tip_compliance(case) for case in FEM_CASES}
    raw = dataclasses.replace(RodManipulatorParams(), bending_scale_upper=1.0, bending_scale_lower=1.0,
                              shear_scale=1.0)
    fitted = fit_stiffness_scales(reference)
    print(f"fitted scales: bending_scale_upper={fitted.bending_scale_upper:.4f}, "
          f"bending_scale_lower={fitted.bending_scale_lower:.4f}, shear_scale={fitted.shear_scale:.4f}")
    defaults = RodManipulatorParams()
    measured = newton_compliances(defaults) if args.newton else {}
    header = "| case | FEM [mm/N] | rod, E-B + Timoshenko | ratio | rod, defaults | ratio |"
    print("\n" + header + (" Newton, defaults | ratio |" if measured else ""))
    print("|---|" + "---:|" * (header.count("|") - 2 + (2 if measured else 0)))
    for case, value in reference.items():
        plain, tuned = rod_compliance(raw, case), rod_compliance(defaults, case)
        row = f"| {case} | {value:.4f} | {plain:.4f} | {plain / value:.3f} | {tuned:.4f} | {tuned / value:.3f} |"
        if measured:
            row += f" {measured[case]:.4f} | {measured[case] / value:.3f} |"
        print(row)


if __name__ == "__main__":
    main()
