"""Batched Warp simulator of CartStemContact, the authors' V2 scene (planar beam, spring-driven base, two diamonds).

Model (see ``docs/envs/cart_stem_contact.md``): an inextensible planar beam of ``num_segments`` rigid segments with
generalised coordinates q = (b, theta_0 .. theta_{n-1}) (base x [cm], segment angles from +z [rad]); elastic energy
E = 0.5 (2 EI/ds) theta_0^2 + sum_l 0.5 (EI/ds) (theta_l - theta_{l-1})^2 + 0.5 k (b - target)^2 with a constant
Hessian K; massless Rayleigh-damped implicit Euler, i.e. a relaxation with factor rs / (dt + rs) per substep; hard
frictionless contact of the beam capsule (radius + contact distance) with the diamonds by a sequential linearised
projection in the metric K / c, solved with projected Gauss-Seidel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from ..warp_torch import check_positive_int, sim_params
from . import kernels

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
wp.init()

__all__ = ["CartStemContactParams", "CartStemContactSim", "SimState"]


@dataclass(frozen=True, kw_only=True)
class CartStemContactParams:
    """Physical and numerical parameters of the V2 scene (cm, kg, s).

    Attributes:
        length: Beam length [cm].
        num_segments: Number of rigid beam segments (nodes = num_segments + 1).
        youngs_modulus: Young's modulus [kg/(cm s^2)]; with ``radius`` gives EI = E pi r^4 / 4.
        radius: Mechanical cross-section radius [cm] (bending stiffness only).
        spring_stiffness: Stiffness of the spring pulling the base to its target [kg/s^2].
        contact_radius: Radius of the collision capsule around the beam axis [cm].
        contact_distance: Proximity kept between capsule and obstacle surfaces [cm].
        obstacle_half_diagonal: Half-diagonal of the diamond obstacles [cm].
        obstacle_z: Height of the diamond centres [cm].
        dt: Substep [s].
        substeps: Substeps per action.
        max_speed: Largest spring-target speed [cm/s]; the per-substep increment is clipped to max_speed * dt.
        rayleigh_stiffness: Rayleigh stiffness damping [s]; relaxation factor per substep rs / (dt + rs).
        gravity: Gravity along z [cm/s^2].
        mass_density: Beam mass density [kg/cm^3] (lumped on the nodes).
        contact_passes: Most re-linearised contact projections per substep.
        pgs_iterations: Projected Gauss-Seidel sweeps per projection (also Gauss-Seidel sweeps of the sensitivity).
        max_contacts_per_obstacle: Contact constraints kept per obstacle (the smallest gaps).
        alarm_distance: Beam-axis-to-obstacle distance below which a contact candidate is kept [cm].
        contact_tolerance: Gap below which a contact counts as active (label, tip sensitivity) [cm].
        penetration_tolerance: Penetration below which a substep's projections stop [cm].
    """

    length: float = 30.0
    num_segments: int = 20
    youngs_modulus: float = 1.0e6
    radius: float = 0.5
    spring_stiffness: float = 1.0e3
    contact_radius: float = 0.2
    contact_distance: float = 0.1
    obstacle_half_diagonal: float = 2.0 * math.sqrt(2.0)
    obstacle_z: float = 12.0
    dt: float = 0.01
    substeps: int = 30
    max_speed: float = 2.0
    rayleigh_stiffness: float = 0.1
    gravity: float = -981.0
    mass_density: float = 1.0e-5
    contact_passes: int = 3
    pgs_iterations: int = 20
    max_contacts_per_obstacle: int = 4
    alarm_distance: float = 1.0
    contact_tolerance: float = 1.0e-3
    penetration_tolerance: float = 1.0e-5

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.type == "int":
                if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                    raise ValueError(f"CartStemContactParams.{field.name} must be a positive int, got {value!r}")
            elif not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"CartStemContactParams.{field.name} must be a finite number, got {value!r}")
        positive = ("length", "youngs_modulus", "radius", "spring_stiffness", "obstacle_half_diagonal", "dt",
                    "rayleigh_stiffness")  # fmt: skip
        non_negative = ("contact_radius", "contact_distance", "max_speed", "mass_density", "contact_tolerance",
                        "penetration_tolerance")  # fmt: skip
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"CartStemContactParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ValueError(f"CartStemContactParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.alarm_distance <= self.proximity:
            raise ValueError(
                f"CartStemContactParams.alarm_distance ({self.alarm_distance}) must exceed contact_radius + "
                f"contact_distance ({self.proximity}), or contacts are found only after they are violated"
            )

    @property
    def segment_length(self) -> float:
        """Segment length ds = length / num_segments [cm]."""
        return self.length / self.num_segments

    @property
    def bending_stiffness(self) -> float:
        """EI = E pi r^4 / 4 [kg cm^3 / s^2]."""
        return self.youngs_modulus * math.pi * self.radius**4 / 4.0

    @property
    def relaxation(self) -> float:
        """c = dt / (dt + rayleigh_stiffness): fraction of the elastic residual removed per substep."""
        return self.dt / (self.dt + self.rayleigh_stiffness)

    @property
    def proximity(self) -> float:
        """Beam-axis-to-surface distance kept in contact: contact_radius + contact_distance [cm]."""
        return self.contact_radius + self.contact_distance

    @property
    def max_contacts(self) -> int:
        """Contact slots per env (two obstacles)."""
        return 2 * self.max_contacts_per_obstacle

    def stiffness_theta_block(self) -> tuple[np.ndarray, float]:
        """The tridiagonal K_tt: (diagonal [n] float64, constant off-diagonal).

        The clamp hinge spans half a segment (stiffness 2 EI/ds), which makes the small-load tip deflection
        (n^2/2 + (n-1) n (2n-1)/6) / (n^3/3) of F L^3 / (3 EI), i.e. 1.00125 at n = 20.
        """
        n = self.num_segments
        hinge = self.bending_stiffness / self.segment_length
        diagonal = np.full(n, 2.0 * hinge)
        diagonal[0] = 2.0 * hinge + (hinge if n > 1 else 0.0)
        if n > 1:
            diagonal[-1] = hinge
        return diagonal, -hinge

    def gravity_weight(self) -> np.ndarray:
        """ds * gravity * (mass of the nodes beyond segment l), [n] float64: f_theta_l = -weight_l sin theta_l."""
        n = self.num_segments
        node_mass = np.full(n + 1, self.mass_density * math.pi * self.radius**2 * self.segment_length)
        node_mass[0] *= 0.5
        node_mass[-1] *= 0.5
        beyond = np.cumsum(node_mass[::-1])[::-1][1:]
        return self.segment_length * self.gravity * beyond


@dataclass(frozen=True)
class SimState:
    """Copies of every per-env array of a :class:`CartStemContactSim` (shapes as on the simulator)."""

    base_x: wp.array
    theta: wp.array
    target_x: wp.array
    obstacle_x: wp.array
    tip_force: wp.array
    nodes: wp.array
    contact: wp.array
    max_penetration: wp.array
    nonfinite: wp.array
    tip_sensitivity: wp.array


_STATE_ARRAYS = tuple(field.name for field in fields(SimState))


class CartStemContactSim:
    """N independent CartStemContact scenes integrated by Warp kernels (one thread per env, one launch per action).

    State arrays (float32 unless noted, on ``device``):
        base_x: Base (node 0) x [cm], shape [N].
        theta: Segment angles from +z [rad], shape [N, n] (env-major; node k = base + ds sum_{l<k} (sin, cos) theta_l).
        target_x: Spring target x [cm], shape [N].
        obstacle_x: Diamond centre x, (left, right) [cm], shape [N, 2].
        tip_force: External dead load on the tip node (x, z) [kg cm/s^2], shape [N] vec2 (zero by default).
    Derived after ``reset``, ``step`` and ``relax``:
        nodes: Node positions (x, z) [cm], shape [N, n + 1] vec2.
        contact: int32 [N]: 0 touching the left obstacle, 1 none, 2 touching the right one (gap <= contact_tolerance).
        max_penetration: Largest depth of the beam capsule inside an obstacle over the last call's substeps [cm], [N].
        nonfinite: int32 [N], 1 once an action produced a non-finite state (that action is then discarded: the env
            keeps its previous state); cleared by ``reset``.
        tip_sensitivity: d x_tip / d b filled by :meth:`compute_tip_sensitivity`, [N] (1 after reset).
    Every array is allocated once and keeps its identity (zero-copy views stay valid): write into it (``assign``,
    kernels), never rebind the attribute.

    Args:
        num_envs: Number of environments N.

    Keyword Args:
        device: Warp device ("cpu", "cuda:0", ...).
        params: Scene parameters; defaults to the V2 scene.

    Example:
        >>> import warp as wp
        >>> sim = CartStemContactSim(2)
        >>> sim.reset(wp.array([-3.0, 0.0], dtype=float), wp.array([[-6.0, 6.0], [-5.0, 5.0]], dtype=float))
        >>> sim.step(wp.array([-3.6, 0.5], dtype=float))
        >>> sim.contact.numpy().tolist()
        [0, 1]
    """

    def __init__(self, num_envs: int, *, device: str = "cpu", params: CartStemContactParams | None = None) -> None:
        check_positive_int("num_envs", num_envs)
        params = sim_params(params, CartStemContactParams)
        self.num_envs = num_envs
        self.params = params
        self.device = wp.get_device(device)
        n = params.num_segments
        slots = params.max_contacts

        def zeros(shape: int | tuple[int, ...], dtype: type = float) -> wp.array:
            return wp.zeros(shape, dtype=dtype, device=self.device)

        self.base_x = zeros(num_envs)
        self.theta = zeros((num_envs, n))
        self.target_x = zeros(num_envs)
        self.obstacle_x = wp.array(np.tile([-1.0e3, 1.0e3], (num_envs, 1)), dtype=float, device=self.device)
        self.tip_force = zeros(num_envs, wp.vec2)
        self.nodes = zeros((num_envs, n + 1), wp.vec2)
        self.contact = wp.full(num_envs, 1, dtype=wp.int32, device=self.device)
        self.max_penetration = zeros(num_envs)
        self.nonfinite = zeros(num_envs, wp.int32)
        self.tip_sensitivity = wp.ones(num_envs, dtype=float, device=self.device)

        diagonal, off_diagonal = params.stiffness_theta_block()
        factor, inv_pivot = np.zeros(n), np.zeros(n)
        pivot = diagonal[0]
        inv_pivot[0] = 1.0 / pivot
        for row in range(1, n):
            factor[row] = off_diagonal / pivot
            pivot = diagonal[row] - factor[row] * off_diagonal
            inv_pivot[row] = 1.0 / pivot
        self._off_diagonal = float(off_diagonal)
        self._stiffness_diagonal = wp.array(diagonal, dtype=float, device=self.device)
        self._thomas_factor = wp.array(factor, dtype=float, device=self.device)
        self._thomas_inv_pivot = wp.array(inv_pivot, dtype=float, device=self.device)
        self._gravity_weight = wp.array(params.gravity_weight(), dtype=float, device=self.device)

        # Scratch, [element, env] so that neighbouring threads touch neighbouring addresses.
        self._work = zeros((n, num_envs))
        self._free = zeros((n, num_envs))
        self._sin_theta = zeros((n, num_envs))
        self._cos_theta = zeros((n, num_envs))
        self._contact_segment = zeros((slots, num_envs), wp.int32)
        self._contact_t = zeros((slots, num_envs))
        self._contact_normal = zeros((slots, num_envs), wp.vec2)
        self._contact_gap = zeros((slots, num_envs))
        self._contact_obstacle = zeros((slots, num_envs), wp.int32)
        self._jacobian = zeros((slots * n, num_envs))
        self._jacobian_base = zeros((slots, num_envs))
        self._stiffness_solve = zeros((slots * n, num_envs))
        self._delassus = zeros((slots * slots, num_envs))
        self._rhs = zeros((slots, num_envs))
        self._impulse = zeros((slots, num_envs))
        self._no_mask = zeros(1, wp.int32)
        self._record_launches()

    # -- public API ---------------------------------------------------------------------------------------------------

    def reset(self, base_x: wp.array, obstacle_x: wp.array, mask: wp.array | None = None) -> None:
        """Puts the masked envs (all when ``mask`` is None) straight and at rest at ``base_x``, target there too.

        Args:
            base_x: New base x [cm], float32 [N] (read only where masked).
            obstacle_x: New diamond centre x (left, right) [cm], float32 [N, 2].
            mask: int32 [N], nonzero = reset this env.
        """
        self._check_array("base_x", base_x, wp.float32, (self.num_envs,))
        self._check_array("obstacle_x", obstacle_x, wp.float32, (self.num_envs, 2))
        use_mask, mask = self._mask_or_dummy(mask)
        self._reset_launch.set_param_at_index(0, base_x)
        self._reset_launch.set_param_at_index(1, obstacle_x)
        self._reset_launch.set_param_at_index(2, mask)
        self._reset_launch.set_param_at_index(3, use_mask)
        self._reset_launch.launch()

    def step(self, command_x: wp.array) -> None:
        """One action for all envs: ``substeps`` substeps moving the spring target toward ``command_x``.

        The per-substep increment clip((command_x - base_x) / substeps, +-max_speed dt) is computed once from the
        base x at the start of the action and added to the target before each substep (no clip of the target).

        Args:
            command_x: Commanded base position [cm], float32 [N].
        """
        self._check_array("command_x", command_x, wp.float32, (self.num_envs,))
        self._integrate(command_x, apply_command=1, num_substeps=self.params.substeps)

    def relax(self, num_substeps: int) -> None:
        """Runs ``num_substeps`` substeps with the spring target fixed (settling, tests)."""
        if not isinstance(num_substeps, int) or isinstance(num_substeps, bool) or num_substeps < 0:
            raise ValueError(f"num_substeps must be a non-negative int, got {num_substeps!r}")
        if num_substeps > 0:
            self._integrate(self.target_x, apply_command=0, num_substeps=num_substeps)

    def compute_tip_sensitivity(self) -> wp.array:
        """Fills and returns ``tip_sensitivity``: d x_tip / d b with the active contacts kept as equalities.

        Quasi-static linearisation at the current state (the contact curvature and the load stiffness of gravity are
        left out): exactly 1 without contact, about -2.2 when the beam bends around one inner corner (the tip moves
        opposite to the base, on either obstacle).
        """
        self._sensitivity_launch.launch()
        return self.tip_sensitivity

    def save_state(self) -> SimState:
        """Returns copies of every per-env array (state, scene, derived)."""
        return SimState(**{name: wp.clone(getattr(self, name)) for name in _STATE_ARRAYS})

    def restore_state(self, state: SimState, mask: wp.array | None = None) -> None:
        """Copies ``state`` back into the masked env slots (all when ``mask`` is None), bit for bit.

        Args:
            state: A state saved from a simulator of the same size and parameters.
            mask: int32 [N], nonzero = restore this env.
        """
        if not isinstance(state, SimState):
            raise TypeError(f"state must be a SimState, got {type(state).__name__}")
        for name in _STATE_ARRAYS:
            live = getattr(self, name)
            self._check_array(f"state.{name}", getattr(state, name), live.dtype, live.shape)
        if mask is None:
            slots = np.arange(self.num_envs, dtype=np.int32)
        else:
            self._check_array("mask", mask, wp.int32, (self.num_envs,))
            slots = np.flatnonzero(mask.numpy()).astype(np.int32)
        self._copy_slots(state, slots, slots)

    def clone(self, src: wp.array, dst: wp.array) -> None:
        """Copies env slot src[i] into slot dst[i] (state, scene and derived arrays), bit for bit.

        Args:
            src: int32 [M] source slots.
            dst: int32 [M] destination slots; none of them may also be a source (the copies run in parallel).
        """
        self._check_array("src", src, wp.int32, None)
        self._check_array("dst", dst, wp.int32, src.shape)
        self._copy_slots(self, src, dst)

    def _copy_slots(self, source: SimState | CartStemContactSim, src: wp.array | np.ndarray,
                    dst: wp.array | np.ndarray) -> None:
        """One launch copying slot src[i] of ``source``'s arrays into slot dst[i] of the live arrays."""
        if len(src) == 0:
            return
        src, dst = (wp.array(x, dtype=wp.int32, device=self.device) if isinstance(x, np.ndarray) else x
                    for x in (src, dst))
        wp.launch(
            kernels.copy_env_slots,
            dim=src.shape[0],
            inputs=[src, dst, self.params.num_segments]
            + [getattr(source, name) for name in _STATE_ARRAYS]
            + [getattr(self, name) for name in _STATE_ARRAYS],
            device=self.device,
        )

    @property
    def tip(self) -> wp.array:
        """Tip node positions (x, z) [cm], a view of shape [N] vec2 into ``nodes``."""
        return self.nodes[:, self.params.num_segments]

    # -- internals ----------------------------------------------------------------------------------------------------

    def _integrate(self, command_x: wp.array, *, apply_command: int, num_substeps: int) -> None:
        self._integrate_launch.set_param_at_index(0, command_x)
        self._integrate_launch.set_param_at_index(1, apply_command)
        self._integrate_launch.set_param_at_index(2, num_substeps)
        self._integrate_launch.launch()

    def _record_launches(self) -> None:
        """Records the launches of the hot kernels once: re-launching skips Warp's per-call argument packing, which
        costs several times the kernel itself for a single env on the CPU. Only the arguments that change per call
        (commands, reset inputs) are swapped in; hence the state arrays are never rebound, only written into.
        """
        p = self.params
        half_side = p.obstacle_half_diagonal / math.sqrt(2.0)
        geometry = [p.obstacle_z, half_side, p.obstacle_half_diagonal, p.proximity, p.alarm_distance]
        contacts = [self._sin_theta, self._cos_theta, self._contact_segment, self._contact_t, self._contact_normal,
                    self._contact_gap, self._contact_obstacle]  # fmt: skip
        solver = [self._jacobian, self._jacobian_base, self._stiffness_solve, self._delassus, self._rhs, self._impulse]
        thomas = [self._thomas_factor, self._thomas_inv_pivot]

        def record(kernel, inputs: list) -> wp.Launch:
            return wp.launch(kernel, dim=self.num_envs, inputs=inputs, device=self.device, record_cmd=True)

        self._integrate_launch = record(
            kernels.integrate_actions,
            inputs=[self.target_x, 0, 0, p.num_segments, p.segment_length, p.spring_stiffness, p.relaxation,
                    p.max_speed * p.dt, self._gravity_weight, self._stiffness_diagonal, self._off_diagonal, *thomas,
                    *geometry, p.contact_tolerance, p.penetration_tolerance, p.max_contacts_per_obstacle,
                    p.contact_passes, p.pgs_iterations, self.obstacle_x, self.tip_force, self.base_x, self.theta,
                    self.target_x, self.nodes, self.contact, self.max_penetration, self.nonfinite, self._work,
                    self._free, *contacts, *solver],
        )  # fmt: skip
        self._reset_launch = record(
            kernels.reset_envs,
            inputs=[self.base_x, self.obstacle_x, self._no_mask, 0, p.num_segments, p.segment_length, *geometry,
                    p.contact_tolerance, p.max_contacts_per_obstacle, self.obstacle_x, self.base_x, self.theta,
                    self.target_x, self.nodes, self.contact, self.max_penetration, self.nonfinite,
                    self.tip_sensitivity, self._work, *contacts],
        )  # fmt: skip
        self._sensitivity_launch = record(
            kernels.compute_tip_sensitivity,
            inputs=[p.num_segments, p.segment_length, self._off_diagonal, *thomas, *geometry, p.contact_tolerance,
                    p.max_contacts_per_obstacle, p.pgs_iterations, self.obstacle_x, self.base_x, self.theta,
                    self.tip_sensitivity, self._work, *contacts, *solver],
        )  # fmt: skip

    def _mask_or_dummy(self, mask: wp.array | None) -> tuple[int, wp.array]:
        if mask is None:
            return 0, self._no_mask
        self._check_array("mask", mask, wp.int32, (self.num_envs,))
        return 1, mask

    def _check_array(self, name: str, array: object, dtype: type, shape: tuple[int, ...] | None) -> None:
        if not isinstance(array, wp.array):
            raise TypeError(f"{name} must be a wp.array, got {type(array).__name__}")
        if array.dtype != dtype:
            expected, got = wp.types.type_repr(dtype), wp.types.type_repr(array.dtype)
            raise TypeError(f"{name} must have dtype {expected}, got {got}")
        if shape is None and array.ndim != 1:
            raise ValueError(f"{name} must be one-dimensional, got shape {array.shape}")
        if shape is not None and tuple(array.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(array.shape)}")
        if array.device != self.device:
            raise ValueError(f"{name} is on {array.device}, the simulator on {self.device}")
