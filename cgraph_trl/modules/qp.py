"""ProxSuite QP internal agents: one box-constrained least-squares move per environment and action
(docs/method.md#qp-internal-agent).

The authors' code's QP twin minimises, in its current contact configuration, the effector error plus a small actuation
energy under the actuator's displacement and speed bounds (SoftRobots.Inverse, epsilon 1e-3). Here the simulator
provides the linearisation instead of a twin scene: y(u) = y0 + S u, with S the sensitivity of the effector to the
actuator with the active contacts kept, and each action solves

    minimise_u  0.5 ||y0 + S u - y_goal||^2 + 0.5 eps ||u||^2   subject to  lower <= u <= upper,

i.e. H = S^T S + eps I, g = S^T (y0 - y_goal), with ProxSuite's dense solver, all environments in one
``proxsuite.proxqp.dense.BatchQP`` solved by ``solve_in_parallel`` (C++ threads). An environment package wraps
:class:`QPInternalAgent` into a tensordict module that reads its own effector, sensitivity and bounds.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["QPInternalAgent"]


class QPInternalAgent(nn.Module):
    """Batched box-constrained least-squares moves solved with ProxSuite (one dense QP per environment).

    A problem that cannot be solved (non-finite input, empty box, solver failure, a result outside the box) gets the
    zero move projected onto the box, ``clamp(0, lower, upper)`` (0 where the bounds are unusable), is counted in
    :attr:`fallbacks` (cumulative int64 buffer, logged as ``qp/fallbacks``) and flagged in :attr:`last_fallback`
    ([N] bool, the latest call). The QP and its tolerances: docs/method.md#qp-internal-agent.

    Keyword Args:
        eps: Weight of the regularising energy 0.5 eps ||u||^2 (the authors' solver's epsilon, 1e-3).
        eps_abs: ProxSuite's absolute stopping tolerance, on the primal and dual residuals and on the duality gap
            (why the gap: docs/method.md#qp-internal-agent).
        max_iter: ProxSuite's iteration cap per QP (a QP that reaches it falls back).
        bound_tolerance: How far outside the box a returned u may lie before it counts as a failure.
        num_threads: Threads of ``solve_in_parallel`` (None: ProxSuite's default, the OpenMP maximum).

    Example:
        >>> agent = QPInternalAgent()
        >>> u = agent(torch.zeros(2, 1), torch.ones(2, 1, 1), torch.ones(2, 1), -torch.ones(2, 1), torch.ones(2, 1))
        >>> u.squeeze(-1).tolist()  # doctest: +ELLIPSIS
        [0.999..., 0.999...]
    """

    def __init__(
        self,
        *,
        eps: float = 1e-3,
        eps_abs: float = 1e-10,
        max_iter: int = 1000,
        bound_tolerance: float = 1e-6,
        num_threads: int | None = None,
    ) -> None:
        super().__init__()
        if not eps > 0.0:
            raise ValueError(f"eps must be positive (it makes the QP strictly convex), got {eps!r}.")
        if not eps_abs > 0.0 or not bound_tolerance >= 0.0:
            raise ValueError(f"eps_abs must be positive and bound_tolerance non-negative, got {eps_abs!r}, "
                             f"{bound_tolerance!r}.")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}.")
        self.eps = float(eps)
        self.eps_abs = float(eps_abs)
        self.max_iter = max_iter
        self.bound_tolerance = float(bound_tolerance)
        self.num_threads = num_threads
        self.register_buffer("fallbacks", torch.zeros((), dtype=torch.long))
        self.last_fallback = torch.zeros(0, dtype=torch.bool)

    def logged_scalars(self) -> dict[str, torch.Tensor]:
        """What the trainer logs of this agent (:class:`cgraph_trl.agents.LoggedScalars`): ``qp/fallbacks``, the
        cumulative fallback count."""
        return {"qp/fallbacks": self.fallbacks}

    def forward(
        self,
        y0: torch.Tensor,
        sensitivity: torch.Tensor,
        y_goal: torch.Tensor,
        lower: torch.Tensor,
        upper: torch.Tensor,
    ) -> torch.Tensor:
        """Solves the N QPs.

        Args:
            y0: Effector outputs at u = 0, shape [N, p].
            sensitivity: S = dy/du, shape [N, p, m].
            y_goal: Effector targets, shape [N, p].
            lower: Lower bounds of u, shape [N, m].
            upper: Upper bounds of u, shape [N, m].

        Returns:
            The moves u*, shape [N, m], on the inputs' device and dtype.

        Raises:
            ValueError: On inconsistent shapes.
        """
        if sensitivity.ndim != 3:
            raise ValueError(f"sensitivity must have shape [N, p, m], got {list(sensitivity.shape)}.")
        n, p, m = sensitivity.shape
        for name, value, shape in (("y0", y0, (n, p)), ("y_goal", y_goal, (n, p)), ("lower", lower, (n, m)),
                                   ("upper", upper, (n, m))):
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}.")
        import proxsuite  # lazy: `import cgraph_trl` must not load ProxSuite

        def as_numpy(value: torch.Tensor) -> np.ndarray:
            return value.detach().to("cpu", torch.float64).numpy()

        s, y0_, goal, lo, up = (as_numpy(v) for v in (sensitivity, y0, y_goal, lower, upper))
        hessian = np.einsum("npi,npj->nij", s, s) + self.eps * np.eye(m)
        gradient = np.einsum("npi,np->ni", s, y0_ - goal)
        finite_box = np.isfinite(lo).all(-1) & np.isfinite(up).all(-1) & (lo <= up).all(-1)
        solvable = finite_box & np.isfinite(hessian).all((-1, -2)) & np.isfinite(gradient).all(-1)
        move = np.where(finite_box[:, None], np.clip(0.0, lo, up), 0.0)

        # ProxSuite's Python API builds the QPs one at a time (no batched init); the solve itself runs in parallel.
        indices = np.flatnonzero(solvable)
        batch = proxsuite.proxqp.dense.BatchQP(len(indices))
        identity = np.eye(m)
        for index in indices:
            qp = batch.init_qp_in_place(m, 0, m)
            qp.settings.eps_abs = self.eps_abs
            qp.settings.eps_rel = 0.0
            qp.settings.check_duality_gap = True
            qp.settings.eps_duality_gap_abs = self.eps_abs
            qp.settings.eps_duality_gap_rel = 0.0
            qp.settings.max_iter = self.max_iter
            qp.init(hessian[index], gradient[index], None, None, identity, lo[index], up[index])
        if len(indices):
            if self.num_threads is None:
                proxsuite.proxqp.dense.solve_in_parallel(batch)
            else:
                proxsuite.proxqp.dense.solve_in_parallel(batch, num_threads=self.num_threads)
        solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        for position, index in enumerate(indices):
            result = batch.get(position).results
            x = np.asarray(result.x)
            inside = (x >= lo[index] - self.bound_tolerance).all() & (x <= up[index] + self.bound_tolerance).all()
            if result.info.status == solved and np.isfinite(x).all() and inside:
                move[index] = np.clip(x, lo[index], up[index])
            else:
                solvable[index] = False
        fallback = torch.from_numpy(~solvable)
        self.last_fallback = fallback
        self.fallbacks += int(fallback.sum())
        return torch.from_numpy(move).to(device=sensitivity.device, dtype=sensitivity.dtype)
