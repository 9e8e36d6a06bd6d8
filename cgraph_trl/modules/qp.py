"""ProxSuite QP internal agents: one box-constrained least-squares move per environment and action
(docs/method.md#qp-internal-agent).

The authors' code's QP twin minimises, in its current contact configuration, the effector error plus a small actuation
energy under the actuator's displacement and speed bounds (SoftRobots.Inverse, epsilon 1e-3). Here the simulator
provides the linearisation instead of a twin scene: y(u) = y0 + S u, with S the sensitivity of the effector to the
actuator with the active contacts kept, and each action solves

    minimise_u  0.5 ||y0 + S u - y_goal||^2 + 0.5 eps ||u||^2   subject to  lower <= u <= upper,

i.e. H = S^T S + eps I, g = S^T (y0 - y_goal), with ProxSuite's dense solver, all environments in one
``proxsuite.proxqp.dense.BatchQP`` solved by ``solve_in_parallel`` (C++ threads), or (``backend="torch"``) with a
batched projected Newton method in torch on the inputs' device, without a host round trip. An environment package
wraps :class:`QPInternalAgent` into a tensordict module that reads its own effector, sensitivity and bounds.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["BACKENDS", "QPInternalAgent"]


BACKENDS = ("proxsuite", "torch")
STEP_HALVINGS = 12
"""Step lengths 1, 1/2, ... 1/2^11 tried at once along each projected Newton direction of the torch backend."""


class QPInternalAgent(nn.Module):
    """Batched box-constrained least-squares moves solved with ProxSuite (one dense QP per environment) or in torch.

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
        backend: "proxsuite" (the reference) or "torch": projected Newton steps on the inputs' device (a Newton step
            on the free variables with the epsilon-active bounds fixed, the best of :data:`STEP_HALVINGS` step
            lengths along it projected onto the box), ``max_iter`` of them at most (``4 m + 8`` when that is fewer),
            then ``m + 1`` exact solves on the bounds the iterate sits on; a QP whose projected gradient is not
            under ``eps_abs`` (relative to its gradient's scale) after them falling back; no host synchronisation
            (docs/method.md#qp-internal-agent).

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
        backend: str = "proxsuite",
    ) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
        self.backend = backend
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
        if self.backend == "torch":
            return self._solve_in_torch(y0, sensitivity, y_goal, lower, upper)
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

    def _solve_in_torch(self, y0: torch.Tensor, sensitivity: torch.Tensor, y_goal: torch.Tensor, lower: torch.Tensor,
                        upper: torch.Tensor) -> torch.Tensor:
        """The torch backend: projected Newton steps for every QP at once, in float64 on the inputs' device."""
        s, y0_, goal, lo, up = (v.detach().to(torch.float64) for v in (sensitivity, y0, y_goal, lower, upper))
        n, _, m = s.shape
        eye = torch.eye(m, dtype=torch.float64, device=s.device).expand(n, m, m)
        hessian = s.transpose(1, 2) @ s + self.eps * eye
        gradient = (s.transpose(1, 2) @ (y0_ - goal)[..., None])[..., 0]
        finite_box = torch.isfinite(lo).all(-1) & torch.isfinite(up).all(-1) & (lo <= up).all(-1)
        solvable = finite_box & torch.isfinite(hessian).flatten(1).all(-1) & torch.isfinite(gradient).all(-1)
        usable = solvable[:, None]
        hessian = torch.where(usable[..., None], hessian, eye)  # an unusable QP becomes min 0.5 |u|^2 in [0, 0]
        gradient = torch.where(usable, gradient, 0.0)
        lo, up = torch.where(usable, lo, 0.0), torch.where(usable, up, 0.0)
        u = torch.clamp(torch.linalg.solve(hessian, -gradient), lo, up)
        steps = 0.5 ** torch.arange(STEP_HALVINGS, dtype=torch.float64, device=s.device)

        def objective(x: torch.Tensor) -> torch.Tensor:  # [n, k, m] -> [n, k]
            return 0.5 * torch.einsum("nki,nij,nkj->nk", x, hessian, x) + torch.einsum("nki,ni->nk", x, gradient)

        for _ in range(min(self.max_iter, 4 * m + 8)):
            grad = (hessian @ u[..., None])[..., 0] + gradient
            # bounds within the projected gradient's reach count as active (Bertsekas' epsilon-active set)
            reach = (u - torch.clamp(u - grad, lo, up)).abs().amax(-1, keepdim=True).clamp(max=1e-3)
            active = ((u <= lo + reach) & (grad > 0.0)) | ((u >= up - reach) & (grad < 0.0))
            free = ~active
            system = torch.where(free[:, :, None] & free[:, None, :], hessian, eye)
            newton = torch.linalg.solve(system, torch.where(free, -grad, 0.0))
            # the direction: a Newton step on the free variables, the projected gradient on the active ones
            direction = torch.where(free, newton, -grad)
            trials = torch.clamp(u[:, None] + steps[None, :, None] * direction[:, None], lo[:, None], up[:, None])
            trials = torch.cat([u[:, None], trials], dim=1)
            best = objective(trials).argmin(-1)
            u = trials[torch.arange(n, device=s.device), best]
        for _ in range(m + 1):  # polish: the KKT system of the bounds the iterate sits on, solved exactly
            grad = (hessian @ u[..., None])[..., 0] + gradient
            active = ((u <= lo) & (grad > 0.0)) | ((u >= up) & (grad < 0.0))
            free = ~active
            system = torch.where(free[:, :, None] & free[:, None, :], hessian, eye)
            fixed = (torch.where(active[:, None, :], hessian, 0.0) @ u[..., None])[..., 0]
            u = torch.clamp(torch.linalg.solve(system, torch.where(free, -(gradient + fixed), u)), lo, up)
        grad = (hessian @ u[..., None])[..., 0] + gradient
        projected = (u - torch.clamp(u - grad, lo, up)).abs().amax(-1)
        scale = 1.0 + gradient.abs().amax(-1)
        fallback = ~(solvable & (projected <= self.eps_abs * scale))
        u = torch.where(fallback[:, None], torch.clamp(torch.zeros_like(u), lo, up), u)
        self.last_fallback = fallback
        if self.fallbacks.device != fallback.device:
            self.fallbacks = self.fallbacks.to(fallback.device)
        self.fallbacks += fallback.sum()
        return u.to(dtype=sensitivity.dtype)
