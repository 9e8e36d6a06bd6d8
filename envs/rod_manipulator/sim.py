"""Batched Newton simulator of RodManipulator (the authors' BarManipulator): two soft fingers turning a square bar.

Model (see ``docs/envs/rod_manipulator.md``): each finger is a Newton rod, a chain of rigid capsule bodies joined by
rod joints (stretch, shear, bend, twist), laid out on the reference finger's revolved radius profile. Three of its
bodies are the reference's rigidified zones: the base (moved kinematically in z), the mid zone around the neck and
the tip zone, whose orientations are imposed by kinematic driver bodies through D6 joints with locked rotation and a
weak translational spring (the reference's 1 mN/mm), so that their positions float. The bar is a rigid box, the floor
a plane; Coulomb friction acts on every pair. ``SolverVBD`` integrates all worlds of one Newton model, the
``CollisionPipeline`` finds their contacts, and the kernels of :mod:`.kernels` drive the fingers and measure what the
task reads. Newton runs in SI units; every array this class publishes is in millimetres and degrees.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from . import kernels

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
wp.init()

__all__ = [
    "CAPSULES",
    "EFFECTOR_Z",
    "ENGINE_SOLVER_DEFAULTS",
    "FINGER_X",
    "MID_FRAME_Z",
    "MID_ZONE",
    "RodManipulatorParams",
    "RodManipulatorSim",
    "SENSOR_RADIUS",
    "SENSOR_Z",
    "SegmentBody",
    "SimState",
    "TIP_FRAME_Z",
    "TIP_ZONE",
    "finger_radius",
]

MM = 1.0e-3
"""Metres per millimetre."""

FINGER_X: tuple[float, float] = (20.0, -20.0)
"""Axis x of finger 0 and finger 1 [mm] (both at y = 0, hanging from z = 0 to z = -120)."""
FINGER_LENGTH = 120.0
BASE_ZONE = (0.0, -3.0)
"""The base flange [mm]: clamped to the base driver."""
MID_ZONE = (-51.0, -61.0)
"""The reference's rigid mid group around the neck [mm], one rigid body whose orientation is imposed."""
TIP_ZONE = (-111.0, -120.0)
"""The reference's rigid tip group [mm], one rigid body whose orientation is imposed."""
MID_FRAME_Z = -55.0
TIP_FRAME_Z = -115.0
"""Heights of the imposed mid and tip frames [mm]; their drivers stay at (finger x, 0, these z)."""
EFFECTOR_Z: tuple[float, float, float] = (-120.0, -120.0 * 12.0 / 13.0, -120.0 * 11.0 / 13.0)
"""The three observed axis points of each finger [mm]: -120 (1 - i / 13) for i = 0, 1, 2."""
SENSOR_Z = -114.0
SENSOR_RADIUS = 10.0
"""The four reward sensors of each finger: on its surface (radius 10) at z = -114, at 0, 90, 180 and 270 degrees."""

_PROFILE_Z = (-120.0, -116.0, -64.0, -60.0, -56.0, -3.0)
_PROFILE_R = (6.0, 10.0, 10.0, 6.0, 10.0, 10.0)
FLANGE_RADIUS = 13.0

CAPSULES: tuple[tuple[float, float, float], ...] = ((-3.0, -51.0, 10.0), (-56.0, -64.0, 6.0), (-68.0, -110.0, 10.0))
"""Collision capsules along a straight finger as (axis top z, axis bottom z, radius) [mm]. Their union follows the
radius profile: radius 10, the spherical caps closing to the neck (radius 6 at z = -60, matching the 45-degree tapers
at 8 and 6 mm) and a rounded tip that ends at z = -120 (radius 6 at z = -118). Each body carries the part of these
axes that lies in its own segment. The flange (radius 13 on z in [-3, 0]) has none: nothing can reach it."""


def finger_radius(z: np.ndarray | float) -> np.ndarray:
    """The reference finger's radius [mm] at height z [mm]: the flange (13) above z = -3, then radius 10 with a
    45-degree taper to the neck (6 at z = -60) and back, and a taper to the flat tip face (6 at z = -120)."""
    z = np.asarray(z, dtype=float)
    return np.where(z > BASE_ZONE[1], FLANGE_RADIUS, np.interp(z, _PROFILE_Z, _PROFILE_R))


def _integral(function, top: float, bottom: float, samples: int = 2001) -> float:
    """Integral of function(z) dz over [bottom, top] [mm] by the trapezoid rule (the profile is piecewise linear)."""
    z = np.linspace(bottom, top, samples)
    return float(np.trapezoid(function(z), z))


_SIGNED = ("bar_start_z", "floor_z")
ENGINE_SOLVER_DEFAULTS: dict[str, dict[str, int]] = {"vbd": {"substeps": 10, "iterations": 5},
                                                     "mujoco": {"substeps": 50, "iterations": 100}}
"""Each engine's ``substeps`` (time step 0.1 s / substeps) and ``iterations``, as
:meth:`RodManipulatorParams.for_engine` sets them."""
_MAY_BE_ZERO = ("contact_damping", "rayleigh_stiffness", "tip_load_stiffness", "contact_gap", "friction",
                "poissons_ratio")


@dataclass(frozen=True, kw_only=True)
class RodManipulatorParams:
    """Physical and numerical parameters of the scene. Lengths in mm at the interface, SI inside Newton.

    Attributes:
        upper_segments: Rod segments of the soft part between the base and the mid zone (z in [-3, -51]).
        lower_segments: Rod segments of the soft part between the mid and the tip zone (z in [-61, -111]).
        youngs_modulus: Young's modulus of the fingers [Pa].
        poissons_ratio: Poisson's ratio of the fingers.
        bending_scale_upper: Factor on the Euler-Bernoulli bending stiffness of the upper joints (calibration against
            the tet-FEM finger, ``docs/envs/rod_manipulator.md#calibration``).
        bending_scale_lower: The same for the lower joints.
        shear_scale: Factor on the Timoshenko shear stiffness of every joint (calibration).
        rayleigh_stiffness: Damping of the bend and twist joint modes as a fraction of their stiffness [s] (a
            Rayleigh stiffness coefficient; the stretch and shear modes stay undamped; why it differs from the
            reference's 0.1: ``docs/envs/rod_manipulator.md#solver-settings``).
        finger_mass: Mass of each finger [kg], spread over its volume.
        finger_weight: Whether the fingers' weight acts (False: it is compensated;
            ``docs/envs/rod_manipulator.md#model`` says why).
        frame_spring: Stiffness of the springs that hold the mid and tip frames near their drivers [N/m]
            (1 N/m = the reference's 1 mN/mm).
        drive_mid_frames: Whether the mid frames' orientations are imposed (False only for calibration tests).
        drive_tip_frames: Whether the tip frames' orientations are imposed (False only for calibration tests).
        tip_load_stiffness: If > 0, a spring of this stiffness [N/m] ties each finger's tip point (z = -120) to a
            kinematic anchor that :meth:`RodManipulatorSim.move_tip_anchors` places: an implicit, exactly static
            load for the calibration tests. 0 (default) adds nothing.
        bar_size: Bar edge lengths (x, y, z) [mm].
        bar_mass: Bar mass [kg].
        bar_start_z: Initial height of the bar centre [mm] (it settles onto the floor at reset).
        floor_z: Height of the floor's top face [mm].
        friction: Coulomb friction coefficient of every contact pair.
        contact_distance: Surface distance kept between touching shapes [mm] (each shape's margin is half of it).
        contact_stiffness: Penalty stiffness of the contacts [N/m].
        contact_damping: Normal damping of the contacts [N s/m].
        contact_gap: Extra distance at which Newton starts reporting contacts, ahead of touching [mm].
        contacts_per_world: Contact slots per world in Newton's contact buffer (a busy grasp uses about 30).
        finger1_floor_contact: Whether finger 1 collides with the floor (False: the reference's collision groups).
        action_time: Simulated time of one action [s] (the task's control period).
        substeps: Substeps per action: the time step :attr:`dt` is ``action_time / substeps``, so doubling
            ``substeps`` halves the step and leaves the motion's timing unchanged.
        iterations: The solver's accuracy: VBD iterations per substep, or MuJoCo's iteration cap per step.
        engine: "vbd" (Newton's SolverVBD, the default) or "mujoco" (Newton's SolverMuJoCo on MuJoCo Warp:
            ``docs/envs/rod_manipulator.md#engines``); :meth:`for_engine` gives each engine's solver defaults.
        tolerance: MuJoCo's solver tolerance (unused by VBD).
        settle_time: Simulated time run once at construction to let the bar settle [s]; resets restore that state.
        contact_tolerance: Gap below which a finger-bar contact counts for the contact label [mm].
        max_distance: A world whose bodies leave |x| <= max_distance [mm] is flagged as diverged.
        max_speed: A world whose bodies move faster than this [mm/s] is flagged as diverged.
        max_floor_penetration: A world whose bar sinks deeper than this into the floor [mm] is flagged as diverged.
        gravity: Gravitational acceleration [m/s^2].
    """

    upper_segments: int = 3
    lower_segments: int = 3
    youngs_modulus: float = 3.0e6
    poissons_ratio: float = 0.3
    bending_scale_upper: float = 0.8266
    bending_scale_lower: float = 0.7587
    shear_scale: float = 4.2402
    rayleigh_stiffness: float = 0.3
    finger_mass: float = 0.1
    finger_weight: bool = False
    frame_spring: float = 1.0
    drive_mid_frames: bool = True
    drive_tip_frames: bool = True
    tip_load_stiffness: float = 0.0
    bar_size: tuple[float, float, float] = (80.0, 20.0, 20.0)
    bar_mass: float = 0.2
    bar_start_z: float = -140.0
    floor_z: float = -154.0
    friction: float = 0.7
    contacts_per_world: int = 64
    contact_distance: float = 1.5
    contact_stiffness: float = 1.0e5
    contact_damping: float = 0.0
    contact_gap: float = 5.0
    finger1_floor_contact: bool = True
    action_time: float = 0.1
    substeps: int = 10
    iterations: int = 5
    engine: str = "vbd"
    tolerance: float = 1.0e-8
    settle_time: float = 0.3
    contact_tolerance: float = 0.5
    max_distance: float = 1000.0
    max_speed: float = 20000.0
    max_floor_penetration: float = 5.0
    gravity: float = 9.81

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.type == "bool":
                if not isinstance(value, bool):
                    raise ValueError(f"RodManipulatorParams.{field.name} must be a bool, got {value!r}")
            elif field.type == "int":
                if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                    raise ValueError(f"RodManipulatorParams.{field.name} must be a positive int, got {value!r}")
            elif field.type == "float":
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"RodManipulatorParams.{field.name} must be a finite number, got {value!r}")
                if field.name in _SIGNED:
                    continue
                if value < 0.0 or (value == 0.0 and field.name not in _MAY_BE_ZERO):
                    bound = ">= 0" if field.name in _MAY_BE_ZERO else "> 0"
                    raise ValueError(f"RodManipulatorParams.{field.name} must be {bound}, got {value!r}")
        if len(self.bar_size) != 3 or not all(math.isfinite(v) and v > 0 for v in self.bar_size):
            raise ValueError(f"RodManipulatorParams.bar_size must be three positive lengths, got {self.bar_size!r}")
        if not 0.0 <= self.poissons_ratio < 0.5:
            raise ValueError(f"RodManipulatorParams.poissons_ratio must lie in [0, 0.5), got {self.poissons_ratio}")
        if self.engine not in ENGINE_SOLVER_DEFAULTS:
            raise ValueError(f"RodManipulatorParams.engine must be one of {sorted(ENGINE_SOLVER_DEFAULTS)}, got "
                             f"{self.engine!r}")

    @classmethod
    def from_setting(cls, text: str) -> RodManipulatorParams:
        """A solver setting as the studies and benches write it: ``"[ENGINE:]SxI[@TOLERANCE]"`` (S substeps, I
        iterations; engine "vbd" when omitted), e.g. ``"10x5"``, ``"mujoco:50x100"``, ``"mujoco:100x400@1e-10"``.

        Raises:
            ValueError: naming the setting that does not parse or whose values are invalid.
        """
        engine, _, rest = text.rpartition(":")
        rest, _, tolerance = rest.partition("@")
        try:
            substeps, iterations = (int(part) for part in rest.lower().split("x"))
            solver = {"substeps": substeps, "iterations": iterations}
            if tolerance:
                solver["tolerance"] = float(tolerance)
        except ValueError:
            raise ValueError(f"a solver setting is [ENGINE:]SUBSTEPSxITERATIONS[@TOLERANCE], e.g. 20x40 or "
                             f"mujoco:50x100@1e-8; got {text!r}") from None
        return cls.for_engine(engine or "vbd", **solver)

    @property
    def setting(self) -> str:
        """This solver setting in :meth:`from_setting`'s form."""
        if self.engine == "vbd":
            return f"{self.substeps}x{self.iterations}"
        return f"{self.engine}:{self.substeps}x{self.iterations}@{self.tolerance:g}"

    @classmethod
    def for_engine(cls, engine: str, **changes) -> RodManipulatorParams:
        """Parameters for ``engine`` with its solver defaults (:data:`ENGINE_SOLVER_DEFAULTS`), then the ``changes``
        that are not None (a None keeps the default)."""
        if engine not in ENGINE_SOLVER_DEFAULTS:
            raise ValueError(f"engine must be one of {sorted(ENGINE_SOLVER_DEFAULTS)}, got {engine!r}")
        given = {name: value for name, value in changes.items() if value is not None}
        return cls(**{"engine": engine, **ENGINE_SOLVER_DEFAULTS[engine], **given})

    @property
    def dt(self) -> float:
        """The substep [s]: ``action_time / substeps``."""
        return self.action_time / self.substeps

    @property
    def settle_substeps(self) -> int:
        """Substeps of the settling run: ``settle_time / dt``, rounded (at least one)."""
        return max(1, round(self.settle_time / self.dt))

    @property
    def shear_modulus(self) -> float:
        """G = E / (2 (1 + nu)) [Pa]."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poissons_ratio))

    @property
    def shear_coefficient(self) -> float:
        """Cowper's Timoshenko coefficient of a solid circle, 6 (1 + nu) / (7 + 6 nu)."""
        return 6.0 * (1.0 + self.poissons_ratio) / (7.0 + 6.0 * self.poissons_ratio)

    def segments(self) -> list[tuple[float, float]]:
        """Every body of one finger as (top z, bottom z) [mm], from the base to the tip."""
        upper = np.linspace(BASE_ZONE[1], MID_ZONE[0], self.upper_segments + 1)
        lower = np.linspace(MID_ZONE[1], TIP_ZONE[0], self.lower_segments + 1)
        edges = [BASE_ZONE[0], *upper, *lower, TIP_ZONE[1]]
        return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]

    def segment_bodies(self) -> list[SegmentBody]:
        """Every body of one finger (:meth:`segments`, base to tip) with its mass, inertia and collision capsules:
        the finger's mass spread over the revolved profile's volume, each body a solid cylinder of its segment's
        length and volume, its capsules the parts of :data:`CAPSULES` inside the segment."""
        segments = self.segments()
        volumes = np.array([_integral(lambda z: math.pi * finger_radius(z) ** 2, top, bottom)
                            for top, bottom in segments])
        masses = self.finger_mass * volumes / volumes.sum()
        bodies = []
        for (top, bottom), volume, mass in zip(segments, volumes, masses, strict=True):
            centre, length = 0.5 * (top + bottom), (top - bottom) * MM
            radius = math.sqrt(volume / (math.pi * (top - bottom))) * MM
            axial = float(mass) * (3.0 * radius**2 + length**2) / 12.0
            capsules = []
            for axis_top, axis_bottom, capsule_radius in CAPSULES:
                high, low = min(top, axis_top), max(bottom, axis_bottom)
                if high - low > 1e-9:  # body frame: origin at the segment centre, local z = -(world z - centre)
                    capsules.append(((centre - 0.5 * (high + low)) * MM, capsule_radius * MM, 0.5 * (high - low) * MM))
            bodies.append(SegmentBody(centre=centre, mass=float(mass),
                                      inertia=(axial, axial, 0.5 * float(mass) * radius**2), capsules=tuple(capsules)))
        return bodies

    @property
    def mid_segment(self) -> int:
        """Index of the mid-zone body in :meth:`segments`."""
        return 1 + self.upper_segments

    @property
    def tip_segment(self) -> int:
        """Index of the tip-zone body in :meth:`segments` (the last)."""
        return 2 + self.upper_segments + self.lower_segments

    def joint_stiffness(self) -> list[dict[str, float]]:
        """Stiffness of every rod joint of a finger, base to tip: ``stretch``, ``shear`` [N/m], ``bend``, ``twist``
        [N m/rad].

        Joint j (between bodies j and j + 1) lumps the compliance of the soft material between the two bodies'
        centres: bend 1 / int dz / (s_b E I(z)), shear 1 / int dz / (s_s kappa G A(z)), stretch 1 / int dz / (E A(z)),
        twist 1 / int dz / (G J(z)), with I = pi r^4 / 4, J = 2 I, A = pi r^2 along the radius profile. The three rigid
        zones contribute nothing, so each soft part bends between its imposed end frames as in the reference.
        """
        rigid = (BASE_ZONE, MID_ZONE, TIP_ZONE)

        def soft(z: np.ndarray) -> np.ndarray:
            inside = np.zeros_like(z, dtype=bool)
            for top, bottom in rigid:
                inside |= (z <= top) & (z >= bottom)
            return ~inside

        radius = lambda z: finger_radius(z) * MM  # noqa: E731
        e, g = self.youngs_modulus, self.shear_modulus
        joints = []
        segments = self.segments()
        for j in range(len(segments) - 1):
            top = 0.5 * sum(segments[j])
            bottom = 0.5 * sum(segments[j + 1])
            scale = self.bending_scale_upper if j < self.mid_segment else self.bending_scale_lower

            def compliance(section, top=top, bottom=bottom):
                return _integral(lambda z: soft(z) / section(radius(z)), top, bottom) * MM

            joints.append({
                "bend": 1.0 / compliance(lambda r, scale=scale: scale * e * math.pi * r**4 / 4.0),
                "twist": 1.0 / compliance(lambda r: g * math.pi * r**4 / 2.0),
                "stretch": 1.0 / compliance(lambda r: e * math.pi * r**2),
                "shear": 1.0 / compliance(lambda r: self.shear_scale * self.shear_coefficient * g * math.pi * r**2),
            })
        return joints


def add_finger_segments(builder, params: RodManipulatorParams, finger: int, shape_config, *, inflate: float = 0.0,
                        custom_attributes: dict | None = None) -> tuple[list[int], list[int]]:
    """Adds finger ``finger``'s chain of segment bodies (the first kinematic: the base) with their capsules, each
    ``inflate`` [m] thicker, to a Newton ``ModelBuilder``; ``custom_attributes`` go to every body but the base.
    Returns (bodies, shapes), local to the builder."""
    rest = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), math.pi)  # body +z along the finger, downward
    x_mm = FINGER_X[finger]
    bodies, shapes = [], []
    for k, segment in enumerate(params.segment_bodies()):
        body = builder.add_link(
            xform=wp.transform(wp.vec3(x_mm * MM, 0.0, segment.centre * MM), rest), mass=segment.mass,
            inertia=wp.mat33(*np.diag(segment.inertia).flatten()), lock_inertia=True, is_kinematic=k == 0,
            label=f"finger{finger}_segment{k}", custom_attributes=None if k == 0 else custom_attributes)
        for offset, capsule_radius, half_height in segment.capsules:
            builder.add_shape_capsule(body, xform=wp.transform(wp.vec3(0.0, 0.0, offset), wp.quat_identity()),
                                      radius=capsule_radius + inflate, half_height=half_height, cfg=shape_config)
            shapes.append(builder.shape_count - 1)
        bodies.append(body)
    return bodies, shapes


def deepest_penetration(num_envs: int, world: np.ndarray, role0: np.ndarray, role1: np.ndarray,
                        gap: np.ndarray) -> dict[str, np.ndarray]:
    """Per world, the deepest penetration [mm] (>= 0) of each pair kind ("finger-bar", "finger-finger", "bar-floor",
    "finger-floor") among contacts given by their world, their shapes' roles (-1 floor, 0 / 1 fingers, 2 bar) and
    their gaps [mm] (negative: penetrating)."""
    kind_class = np.array([0, 1, 1, 2])  # floor 0, finger 1, bar 2 (roles -1, 0 and 1, 2)
    low, high = np.sort(np.stack([kind_class[role0 + 1], kind_class[role1 + 1]]), axis=0)
    codes = {"finger-bar": (1, 2), "finger-finger": (1, 1), "bar-floor": (0, 2), "finger-floor": (0, 1)}
    depth = {kind: np.zeros(num_envs) for kind in codes}
    for kind, deepest in depth.items():
        selected = (low == codes[kind][0]) & (high == codes[kind][1]) & (gap < 0.0)
        np.maximum.at(deepest, world[selected], -gap[selected])
    return depth


@dataclass(frozen=True)
class SegmentBody:
    """One rigid body of a finger chain, as :meth:`RodManipulatorParams.segment_bodies` gives it.

    Attributes:
        centre: Height of its centre on the straight finger [mm].
        mass: Mass [kg].
        inertia: Principal moments about its centre [kg m^2], body axes (the third along the finger).
        capsules: Its collision capsules as (offset along the body's z [m], radius [m], half height [m]).
    """

    centre: float
    mass: float
    inertia: tuple[float, float, float]
    capsules: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class SimState:
    """Copies of every per-world array of a :class:`RodManipulatorSim`: Newton's body state, the solver's persistent
    multipliers and histories, the commands and the derived measurements (``arrays``: name -> Warp array)."""

    arrays: dict[str, wp.array]


@dataclass(frozen=True)
class _Layout:
    """Where one world's bodies and joints sit in Newton's flat arrays (indices local to a world)."""

    bodies_per_world: int
    base_body: tuple[int, int]
    mid_driver: tuple[int, int]
    tip_driver: tuple[int, int]
    tip_anchor: tuple[int, int]
    mid_body: tuple[int, int]
    tip_body: tuple[int, int]
    bar_body: int
    finger_bodies: tuple[tuple[int, ...], tuple[int, ...]]


class RodManipulatorSim:
    """N RodManipulator worlds in one Newton model, stepped together (one action = ``substeps`` VBD substeps).

    Public arrays (on ``device``; millimetres and degrees):
        command: float32 [N, 9], the commanded frame angles [deg] (finger f: tip roll, tip pitch, mid roll, mid
            pitch at 4 f + 0..3) and the shared base height [mm] at index 8, as ramped so far.
        target: float32 [N, 9], the current action's targets (copied in by :meth:`step`).
        effectors: vec3 [N, 6], the three axis points of finger 0, then of finger 1.
        sensors: vec3 [N, 8], the four surface sensors of finger 0, then of finger 1.
        bar_markers: vec3 [N, 3], the bar's end A (local -x), its centre and its end B (local +x).
        sensor_distance: float32 [N, 2], per finger the smallest sensor-to-bar-axis distance.
        bar_angle: float64 [N], the cumulative in-plane bar rotation [deg] (positive clockwise seen from above).
        contact: int32 [N], the contact-configuration node (0-4) from the finger-bar contacts.
        contact_centroid: vec3 [N, 2], the mean finger-bar contact point of each finger (zero without contact).
        frame_error: float32 [N, 4], angle between each imposed frame and its command [deg] (mid 0, tip 0, mid 1,
            tip 1).
        diverged: int32 [N], 1 once a world's state became non-finite or left the scene (until it is reset).
        bar_force: vec3 [N], an external force on the bar centre [N] (zero unless a test sets it).
    Every array keeps its identity (zero-copy views stay valid): write into it, never rebind it.

    Args:
        num_envs: Number of worlds N.

    Keyword Args:
        device: Warp device ("cpu", "cuda:0", ...).
        params: Scene parameters; defaults to the reference scene.
        capture: Replay each action as a CUDA graph (``None``: on CUDA devices, with a warning and kernel launches
            if the capture fails; ``True``: a failed capture raises; ignored on the CPU).

    Example:
        >>> sim = RodManipulatorSim(1)
        >>> round(float(sim.bar_markers.numpy()[0, 1, 2]), 1)
        -142.5
    """

    _shape_inflation = 0.0
    """How far [m] the collision capsules extend past the fingers' radius (the renderer draws the radius)."""

    def __new__(cls, num_envs: int, *, device: str = "cpu", params: RodManipulatorParams | None = None,
                capture: bool | None = None):
        if cls is RodManipulatorSim and isinstance(params, RodManipulatorParams) and params.engine == "mujoco":
            from .mujoco_sim import MujocoRodManipulatorSim

            cls = MujocoRodManipulatorSim
        return super().__new__(cls)

    def __init__(self, num_envs: int, *, device: str = "cpu", params: RodManipulatorParams | None = None,
                 capture: bool | None = None) -> None:
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if params is None:
            params = RodManipulatorParams()
        if not isinstance(params, RodManipulatorParams):
            raise TypeError(f"params must be a RodManipulatorParams, got {type(params).__name__}")
        import newton  # here, so that importing the package (and its task module) does not load Newton

        self._newton = newton
        self.num_envs = num_envs
        self.params = params
        self.device = wp.get_device(device)
        self.phase_seconds: dict[str, float] | None = None
        """Set to a dict to accumulate the wall time of each phase of a substep ("drivers", "collision",
        "solver", "measurements") over the following calls (synchronising the device around each: profiling only,
        and never with the CUDA graph, which runs the phases as one)."""
        with wp.ScopedDevice(self.device):
            self._build(newton)
            self._allocate()
            self._settle()
        self._graph = None
        self._geometry = None
        if self.device.is_cuda and capture is not False:
            self._graph = self._capture_action(required=capture is True)

    # -- construction -------------------------------------------------------------------------------------------------

    def _build(self, newton) -> None:
        """One world (two fingers with their drivers, the bar) replicated N times, then the global floor."""
        p = self.params
        gravity = (0.0, 0.0, -p.gravity)
        world = newton.ModelBuilder(gravity=gravity)
        margin = 0.5 * p.contact_distance * MM

        def shape_config(group: int, density: float = 0.0):
            return newton.ModelBuilder.ShapeConfig(density=density, ke=p.contact_stiffness, kd=p.contact_damping,
                                                   mu=p.friction,
                                                   margin=margin, gap=p.contact_gap * MM, collision_group=group)

        rest = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), math.pi)  # body +z along the finger, downward
        self._rest_rotation = rest
        segments = p.segments()
        stiffness = p.joint_stiffness()
        finger_bodies, finger_shapes, base, mid_drv, tip_drv, anchors = [], [], [], [], [], []
        for finger, x_mm in enumerate(FINGER_X):
            bodies, shapes = add_finger_segments(world, p, finger, shape_config(-(finger + 1)))
            for j, joint in enumerate(stiffness):
                upper, lower = segments[j], segments[j + 1]
                upper_centre, lower_centre = 0.5 * sum(upper), 0.5 * sum(lower)
                world.add_joint_rod(
                    bodies[j], bodies[j + 1],
                    parent_xform=wp.transform(wp.vec3(0.0, 0.0, (upper_centre - upper[1]) * MM), wp.quat_identity()),
                    child_xform=wp.transform(wp.vec3(0.0, 0.0, (lower_centre - lower[0]) * MM), wp.quat_identity()),
                    stretch_stiffness=joint["stretch"], shear_stiffness=joint["shear"],
                    bend_stiffness=joint["bend"], twist_stiffness=joint["twist"], stretch_damping=0.0,
                    shear_damping=0.0, bend_damping=p.rayleigh_stiffness * joint["bend"],
                    twist_damping=p.rayleigh_stiffness * joint["twist"], label=f"finger{finger}_rod{j}")
            drivers = []
            for enabled, segment, frame_z, name in ((p.drive_mid_frames, p.mid_segment, MID_FRAME_Z, "mid"),
                                                    (p.drive_tip_frames, p.tip_segment, TIP_FRAME_Z, "tip")):
                if not enabled:
                    drivers.append(-1)
                    continue
                driver = world.add_link(xform=wp.transform(wp.vec3(x_mm * MM, 0.0, frame_z * MM), wp.quat_identity()),
                                        mass=0.0, is_kinematic=True, label=f"finger{finger}_{name}_driver")
                centre = 0.5 * sum(segments[segment])
                springs = [newton.ModelBuilder.JointDofConfig(axis=axis, target_ke=p.frame_spring)
                           for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
                # no angular axes: the child's rotation is locked to the driver's, its position held by the springs
                world.add_joint_d6(driver, bodies[segment], linear_axes=springs, angular_axes=[],
                                   child_xform=wp.transform(wp.vec3(0.0, 0.0, (centre - frame_z) * MM),
                                                            wp.quat_inverse(rest)),
                                   label=f"finger{finger}_{name}_frame")
                drivers.append(driver)
            anchor = -1
            if p.tip_load_stiffness > 0.0:
                anchor_pose = wp.transform(wp.vec3(x_mm * MM, 0.0, TIP_ZONE[1] * MM), wp.quat_identity())
                anchor = world.add_link(xform=anchor_pose, mass=0.0, is_kinematic=True,
                                        label=f"finger{finger}_tip_anchor")
                centre = 0.5 * sum(segments[p.tip_segment])
                springs = [newton.ModelBuilder.JointDofConfig(axis=axis, target_ke=p.tip_load_stiffness)
                           for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
                free = [newton.ModelBuilder.JointDofConfig(axis=axis)
                        for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
                world.add_joint_d6(anchor, bodies[p.tip_segment], linear_axes=springs, angular_axes=free,
                                   child_xform=wp.transform(wp.vec3(0.0, 0.0, (centre - TIP_ZONE[1]) * MM),
                                                            wp.quat_inverse(rest)), label=f"finger{finger}_tip_load")
            finger_bodies.append(tuple(bodies))
            finger_shapes.append(shapes)
            base.append(bodies[0])
            mid_drv.append(drivers[0])
            tip_drv.append(drivers[1])
            anchors.append(anchor)
        half = [0.5 * size * MM for size in p.bar_size]
        bar = world.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, p.bar_start_z * MM), wp.quat_identity()),
                             label="bar")
        bar_volume = 8.0 * half[0] * half[1] * half[2]
        world.add_shape_box(bar, hx=half[0], hy=half[1], hz=half[2], cfg=shape_config(1, p.bar_mass / bar_volume))
        self._bar_shape_local = world.shape_count - 1
        self._finger_shapes_local = finger_shapes
        self._shapes_per_world = world.shape_count
        self.layout = _Layout(
            bodies_per_world=world.body_count, base_body=tuple(base), mid_driver=tuple(mid_drv),
            tip_driver=tuple(tip_drv), tip_anchor=tuple(anchors),
            mid_body=tuple(b[p.mid_segment] for b in finger_bodies),
            tip_body=tuple(b[p.tip_segment] for b in finger_bodies), bar_body=bar,
            finger_bodies=tuple(finger_bodies))

        scene = newton.ModelBuilder(gravity=gravity)
        scene.replicate(world, copy_count=self.num_envs)
        floor = scene.add_ground_plane(height=p.floor_z * MM, cfg=shape_config(1))
        if not p.finger1_floor_contact:
            for w in range(self.num_envs):
                for shape in finger_shapes[1]:
                    scene.add_shape_collision_filter_pair(floor, w * self._shapes_per_world + shape)
        scene.color()
        self.model = scene.finalize(device=self.device, skip_validation_joints=True)
        self._check_layout()
        # Contact history (matched contacts warm-start their multipliers from the previous substep) is what makes
        # static friction hold: without it a bar pushed at half its friction bound creeps 1.4 mm in 0.5 s.
        self.pipeline = newton.CollisionPipeline(self.model, contact_matching="latest",
                                                 rigid_contact_max=self.num_envs * p.contacts_per_world)
        self.contacts = self.pipeline.contacts()
        self.solver = newton.solvers.SolverVBD(self.model, iterations=p.iterations, rigid_contact_history=True)
        self.state = self.model.state()
        self._scratch = self.model.state()
        self.control = self.model.control()

    def _check_layout(self) -> None:
        """Every world's bodies, joints and solver slots must form equal contiguous blocks (the slot copies and the
        per-world kernels index them as ``world * block + local``)."""
        n = self.num_envs
        for name in ("body_world", "joint_world"):
            worlds = getattr(self.model, name).numpy()
            if len(worlds) % n or not np.array_equal(worlds, np.repeat(np.arange(n), len(worlds) // n)):
                raise RuntimeError(f"Newton laid out {name} in an unexpected order; the world blocks would be wrong")

    def _allocate(self) -> None:
        """The environment-side arrays and the constant tables of the kernels."""
        n, p, layout = self.num_envs, self.params, self.layout

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype)

        self.command = zeros((n, 9))
        self.target = zeros((n, 9))
        self.increment = zeros((n, 9))
        self.effectors = zeros((n, 6), wp.vec3)
        self.sensors = zeros((n, 8), wp.vec3)
        self.bar_markers = zeros((n, 3), wp.vec3)
        self.sensor_distance = zeros((n, 2))
        self.bar_angle = zeros(n, wp.float64)
        self._bar_normal = zeros(n, wp.vec3d)
        self.contact = zeros(n, wp.int32)
        self.contact_centroid = zeros((n, 2), wp.vec3)
        self._contact_sum = zeros((n, 2), wp.vec3)
        self._contact_count = zeros((n, 2), wp.int32)
        self.frame_error = zeros((n, 4))
        self.diverged = zeros(n, wp.int32)
        self.bar_force = zeros(n, wp.vec3)
        self._all_worlds = wp.ones(n, dtype=wp.int32)
        self._reset_worlds = wp.zeros(n + 1, dtype=wp.bool)  # Newton's world mask (the last entry: global shapes)

        segments = p.segments()

        def body_point(finger: int, z: float, radial: tuple[float, float] = (0.0, 0.0)) -> tuple[int, wp.vec3]:
            """(local body, body-frame offset [m]) of the rest point (finger x + radial, z) [mm]."""
            k = next(k for k, (top, bottom) in enumerate(segments) if top >= z >= bottom)
            centre = 0.5 * sum(segments[k])
            # world (dx, dy, dz) -> body frame (dx, -dy, -dz): the rest rotation is a half turn about x
            return layout.finger_bodies[finger][k], wp.vec3(radial[0] * MM, -radial[1] * MM, (centre - z) * MM)

        effectors = [body_point(f, z) for f in (0, 1) for z in EFFECTOR_Z]
        sensors = [body_point(f, SENSOR_Z, (SENSOR_RADIUS * math.cos(a), SENSOR_RADIUS * math.sin(a)))
                   for f in (0, 1) for a in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)]
        self._effector_body = wp.array([b for b, _ in effectors], dtype=int)
        self._effector_offset = wp.array([o for _, o in effectors], dtype=wp.vec3)
        self._sensor_body = wp.array([b for b, _ in sensors], dtype=int)
        self._sensor_offset = wp.array([o for _, o in sensors], dtype=wp.vec3)
        self._frame_body = wp.array([layout.mid_body[0], layout.tip_body[0], layout.mid_body[1], layout.tip_body[1]],
                                    dtype=int)
        self._frame_driver = wp.array([layout.mid_driver[0], layout.tip_driver[0], layout.mid_driver[1],
                                       layout.tip_driver[1]], dtype=int)
        compensation = np.zeros(layout.bodies_per_world, dtype=np.float32)
        if not p.finger_weight:
            for bodies in layout.finger_bodies:
                compensation[list(bodies[1:])] = 1.0
        self._weight_compensation = wp.array(compensation, dtype=float)
        self._finger_x = wp.array([x * MM for x in FINGER_X], dtype=float)
        self._base_body = wp.array(layout.base_body, dtype=int)
        self._mid_driver = wp.array(layout.mid_driver, dtype=int)
        self._tip_driver = wp.array(layout.tip_driver, dtype=int)
        roles = np.full(self.model.shape_count, -1, dtype=np.int32)
        for w in range(self.num_envs):
            start = w * self._shapes_per_world
            for finger in (0, 1):
                roles[[start + s for s in self._finger_shapes_local[finger]]] = finger
            roles[start + self._bar_shape_local] = 2
        self._shape_role = wp.array(roles, dtype=wp.int32)
        # (name, array, per-world block): everything a world's future depends on, for snapshots and resets
        self._slots: list[tuple[str, wp.array, int]] = self._solver_slots()
        for name in ("command", "target", "increment", "effectors", "sensors", "bar_markers", "sensor_distance",
                     "bar_angle", "_bar_normal", "contact", "contact_centroid", "frame_error", "diverged", "bar_force"):
            array = getattr(self, name)
            self._slots.append((name, array, array.size // n))

    def _solver_slots(self) -> list[tuple[str, wp.array, int]]:
        """(name, array, per-world block) of Newton's state and the solver's per-world histories."""
        n, model = self.num_envs, self.model
        blocks = {"body": model.body_count, "joint": model.joint_count,
                  "constraint": self.solver.joint_penalty_k.shape[0],
                  "dof": model.joint_dof_count}
        for kind, total in blocks.items():
            if total % n:
                raise RuntimeError(f"{kind} arrays of {total} entries do not split into {n} worlds")
        solver_arrays = {
            "body_q_prev": "body",
            "joint_lambda_lin": "joint", "joint_lambda_ang": "joint", "joint_C0_lin": "joint", "joint_C0_ang": "joint",
            "joint_sigma_prev": "joint", "joint_kappa_prev": "joint", "joint_dkappa_prev": "joint",
            "joint_penalty_k": "constraint", "joint_rho": "constraint",
            "joint_drive_lambda": "dof", "joint_limit_lambda": "dof", "joint_angle_prev": "dof",
            "joint_drive_limit_support": "dof",
        }
        slots = []
        for label, state in (("state", self.state), ("scratch", self._scratch)):
            for name in ("body_q", "body_qd"):
                slots.append((f"{label}.{name}", getattr(state, name), blocks["body"] // n))
        for name, kind in solver_arrays.items():
            array = getattr(self.solver, name)
            if array.shape[0] != blocks[kind]:
                raise RuntimeError(f"SolverVBD.{name} has {array.shape[0]} entries, expected {blocks[kind]}")
            slots.append((f"solver.{name}", array, blocks[kind] // n))
        return slots

    def _settle(self) -> None:
        """Let the bar drop onto the floor with the fingers at rest, then keep that state for every reset.

        Every episode, the first included, then starts from it with cold contacts (no warm-started multipliers).
        """
        self.relax(self.params.settle_substeps)
        wp.launch(kernels.accumulate_bar_angle, dim=self.num_envs, inputs=[self.bar_markers, 1],
                  outputs=[self._bar_normal, self.bar_angle])
        self.bar_angle.zero_()
        self._initial = SimState(arrays={name: wp.clone(array) for name, array, _ in self._slots})
        self._global_slots = self._contact_slots()

    def _contact_slots(self) -> list[tuple[str, wp.array]]:
        """Starts the contacts cold and returns the global contact state that :meth:`save_state` copies whole."""
        self.pipeline.reset_contact_matching()
        # Newton's contact buffer, its frame-to-frame matching and the solver's warm-start copies: global arrays
        # (contacts are not laid out per world), saved whole by save_state for an exact resume.
        matcher = self.pipeline._contact_matcher
        slots = [(f"contacts.{k}", v) for k, v in vars(self.contacts).items() if isinstance(v, wp.array)]
        slots += [(f"matcher.{k}", v) for k, v in vars(matcher).items() if isinstance(v, wp.array)]
        return slots + [(f"solver.{k}", getattr(self.solver, k)) for k in (
            "_prev_contact_lambda", "_prev_contact_penalty_k", "_prev_contact_normal", "_prev_contact_frame")]

    # -- public API ---------------------------------------------------------------------------------------------------

    def step(self, target: wp.array) -> None:
        """One action for every world: ``substeps`` substeps ramping the commands linearly to ``target``.

        Args:
            target: float32 [N, 9], the frame angles [deg] (each within +-45) and the base height [mm] (within
                [-40, 0]) to reach by the end of the action.
        """
        self._check_array("target", target, wp.float32, (self.num_envs, 9))
        with wp.ScopedDevice(self.device):
            wp.copy(self.target, target)
            if self._graph is not None and self.phase_seconds is None:
                wp.capture_launch(self._graph)
            else:
                self._simulate_action()

    def relax(self, num_substeps: int) -> None:
        """Runs ``num_substeps`` substeps with the commands held (settling, tests), then measures."""
        if not isinstance(num_substeps, int) or isinstance(num_substeps, bool) or num_substeps < 0:
            raise ValueError(f"num_substeps must be a non-negative int, got {num_substeps!r}")
        with wp.ScopedDevice(self.device):
            self.increment.zero_()
            for _ in range(num_substeps):
                self._substep()
            self._finish()

    def reset(self, mask: wp.array | None = None) -> None:
        """Brings the masked worlds (all when ``mask`` is None) back to the settled initial state, bit for bit, with
        their contacts starting cold.

        Args:
            mask: int32 [N], nonzero = reset this world.
        """
        self._restore_worlds(self._initial, mask)

    def save_state(self) -> SimState:
        """Copies of every per-world array (Newton state, solver history, commands, measurements) and of the global
        contact state (Newton's contact buffer, its matching history, the solver's warm-start copies)."""
        arrays = {name: wp.clone(array) for name, array, _ in self._slots}
        arrays.update({name: wp.clone(array) for name, array in self._global_slots})
        return SimState(arrays=arrays)

    def restore_state(self, state: SimState, mask: wp.array | None = None) -> None:
        """Copies ``state`` back: with ``mask`` None every world and the global contact state, bit for bit (an exact
        resume); with a mask only the masked worlds, whose contacts then start cold (the contact buffer is shared).

        Args:
            state: A state saved by :meth:`save_state` from a simulator of the same size and parameters.
            mask: int32 [N], nonzero = restore this world.
        """
        self._restore_worlds(state, mask)
        if mask is None:
            for name, live in self._global_slots:
                saved = self._saved_array(state, name, live)
                wp.copy(live, saved)

    def _restore_worlds(self, state: SimState, mask: wp.array | None) -> None:
        """Per-world copy of ``state`` into the masked worlds (all if None) and a cold start of their contacts."""
        if not isinstance(state, SimState):
            raise TypeError(f"state must be a SimState, got {type(state).__name__}")
        if mask is None:
            mask = self._all_worlds
        self._check_array("mask", mask, wp.int32, (self.num_envs,))
        for name, live, block in self._slots:
            saved = self._saved_array(state, name, live)
            wp.launch(kernels.copy_world_blocks, dim=(self.num_envs, block),
                      inputs=[saved.flatten(), live.flatten(), mask, block], device=self.device)
        self._cold_contacts(mask)

    def _cold_contacts(self, mask: wp.array) -> None:
        """The masked worlds' contacts start cold (no warm-started multipliers)."""
        wp.launch(kernels.mask_to_bool, dim=self.num_envs, inputs=[mask], outputs=[self._reset_worlds],
                  device=self.device)
        self.pipeline.reset_contact_matching(self._reset_worlds)

    def _saved_array(self, state: SimState, name: str, live: wp.array) -> wp.array:
        saved = state.arrays.get(name)
        if saved is None:
            raise ValueError(f"state has no array {name!r}: it was not saved by this simulator")
        self._check_array(f"state.{name}", saved, live.dtype, live.shape)
        return saved

    def write_observation(self, goal: wp.array, out: wp.array, *, xy_scale: float = 100.0,
                          z_scale: float = 150.0) -> None:
        """Writes the task's 23 observation floats of every world into ``out``: the six effector points and the
        bar centre as (x / xy_scale, y / xy_scale, z / z_scale) [mm], then tot_ang and the goal [deg].

        Args:
            goal: float32 [N], each world's goal angle [deg].
            out: float32 [N, 23], written in place.
        """
        self._check_array("goal", goal, wp.float32, (self.num_envs,))
        self._check_array("out", out, wp.float32, (self.num_envs, 23))
        wp.launch(kernels.write_observation, dim=self.num_envs,
                  inputs=[self.effectors, self.bar_markers, self.bar_angle, goal, xy_scale, z_scale], outputs=[out],
                  device=self.device)

    def move_tip_anchors(self, offset_mm: np.ndarray) -> None:
        """Places the calibration anchors (``params.tip_load_stiffness > 0``) at the tip rest points plus
        ``offset_mm`` [N, 2, 3] [mm]; each spring then pulls its tip with tip_load_stiffness times the stretch."""
        if self.params.tip_load_stiffness <= 0.0:
            raise RuntimeError("move_tip_anchors needs params.tip_load_stiffness > 0 (the anchors exist only then)")
        offset = np.asarray(offset_mm, dtype=np.float32).reshape(self.num_envs, 2, 3) * MM
        poses = self.state.body_q.numpy()
        for finger, x_mm in enumerate(FINGER_X):
            bodies = np.arange(self.num_envs) * self.layout.bodies_per_world + self.layout.tip_anchor[finger]
            poses[bodies, :3] = np.array([x_mm * MM, 0.0, TIP_ZONE[1] * MM]) + offset[:, finger]
            poses[bodies, 3:] = (0.0, 0.0, 0.0, 1.0)
        self.state.body_q.assign(poses)
        self._scratch.body_q.assign(poses)

    def place_bar(self, position_mm: np.ndarray, yaw_deg: np.ndarray) -> None:
        """Moves every world's bar, at rest, to ``position_mm`` [N, 3] [mm] turned by ``yaw_deg`` [N] [deg] about +z
        (a rigid placement for tests and scripted scenes; the next measurement counts the turn in ``bar_angle``)."""
        position = np.asarray(position_mm, dtype=np.float32).reshape(self.num_envs, 3) * MM
        half_yaw = np.radians(np.asarray(yaw_deg, dtype=np.float32).reshape(self.num_envs)) / 2.0
        bars = np.arange(self.num_envs) * self.layout.bodies_per_world + self.layout.bar_body
        for poses in (self.state.body_q, self._scratch.body_q, self.solver.body_q_prev):
            values = poses.numpy()
            values[bars, :3] = position
            values[bars, 3:] = np.stack([np.zeros_like(half_yaw), np.zeros_like(half_yaw), np.sin(half_yaw),
                                         np.cos(half_yaw)], axis=-1)
            poses.assign(values)
        for velocities in (self.state.body_qd, self._scratch.body_qd):
            values = velocities.numpy()
            values[bars] = 0.0
            velocities.assign(values)

    def body_poses(self) -> np.ndarray:
        """Every body's pose per world as [N, bodies_per_world, 7] (position [mm], quaternion x, y, z, w): a copy
        for the renderer and the tests."""
        poses = self.state.body_q.numpy().reshape(self.num_envs, self.layout.bodies_per_world, 7).copy()
        poses[..., :3] /= MM
        return poses

    def contact_penetration(self) -> dict[str, np.ndarray]:
        """Each world's deepest penetration past the contact distance [mm] (>= 0) among the contacts of the last
        substep, by pair kind ("finger-bar", "finger-finger", "bar-floor", "finger-floor"): float [N] each, 0 where
        there is none. A host copy of the contact buffer (diagnostics and tests)."""
        c = self.contacts
        n = int(c.rigid_contact_count.numpy()[0])
        if n == 0:
            return deepest_penetration(self.num_envs, *(np.zeros(0, dtype=int) for _ in range(3)), np.zeros(0))
        shape0, shape1 = c.rigid_contact_shape0.numpy()[:n], c.rigid_contact_shape1.numpy()[:n]
        shape_body, role = self.model.shape_body.numpy(), self._shape_role.numpy()
        poses = self.state.body_q.numpy()

        def world_points(shapes: np.ndarray, points: np.ndarray) -> np.ndarray:
            bodies = shape_body[shapes]
            pose = poses[np.maximum(bodies, 0)]
            q, t = pose[:, 3:6], pose[:, 6:7]  # quaternion (x, y, z), w
            cross = np.cross(q, points)
            moved = points + 2.0 * t * cross + 2.0 * np.cross(q, cross) + pose[:, :3]
            return np.where((bodies >= 0)[:, None], moved, points)

        p0 = world_points(shape0, c.rigid_contact_point0.numpy()[:n])
        p1 = world_points(shape1, c.rigid_contact_point1.numpy()[:n])
        gap = (np.einsum("ij,ij->i", p1 - p0, c.rigid_contact_normal.numpy()[:n]) - c.rigid_contact_margin0.numpy()[:n]
               - c.rigid_contact_margin1.numpy()[:n]) / MM
        worlds = self.model.shape_world.numpy()
        world = np.where(worlds[shape0] >= 0, worlds[shape0], worlds[shape1])
        return deepest_penetration(self.num_envs, world, role[shape0], role[shape1], gap)

    def scene_geometry(self):
        """The finger capsules (body frames), the bar's size and the floor height [mm], for the renderer."""
        from .render import SceneGeometry

        if self._geometry is None:
            shapes = [s for finger in (0, 1) for s in self._finger_shapes_local[finger]]
            transforms = self.model.shape_transform.numpy()[shapes]
            scales = self.model.shape_scale.numpy()[shapes]
            axes = np.array([wp.quat_rotate(wp.quat(*t[3:]), wp.vec3(0.0, 0.0, 1.0)) for t in transforms])
            self._geometry = SceneGeometry(
                capsule_body=self.model.shape_body.numpy()[shapes].astype(int), capsule_centre=transforms[:, :3] / MM,
                capsule_axis=axes, capsule_half_height=scales[:, 1] / MM,
                capsule_radius=(scales[:, 0] - self._shape_inflation) / MM,
                capsule_finger=np.repeat([0, 1], [len(shapes) for shapes in self._finger_shapes_local]),
                base_body=self.layout.base_body, bar_body=self.layout.bar_body,
                bar_half_extents=tuple(0.5 * v for v in self.params.bar_size), floor_z=self.params.floor_z)
        return self._geometry

    # -- internals ----------------------------------------------------------------------------------------------------

    def _capture_action(self, required: bool):
        """Records one action as a CUDA graph (recorded, not run). A failed capture raises if it was asked for,
        else warns and leaves the kernels launched one by one: slower, the same physics.

        The recording runs on a stream of its own: the caller's current stream may be torch's legacy default
        stream (what :class:`RodManipulatorEnv` hands Warp), which CUDA cannot capture on, and a graph recorded on
        one stream replays on any."""
        try:
            with (wp.ScopedDevice(self.device), wp.ScopedStream(wp.Stream(self.device)),
                  wp.ScopedCapture() as graph):
                self._simulate_action()
        except Exception as error:
            if required:
                raise
            warnings.warn(f"RodManipulatorSim: CUDA graph capture failed ({type(error).__name__}: {error}); "
                          "launching each substep's kernels instead", RuntimeWarning, stacklevel=3)
            return None
        return graph.graph

    def _simulate_action(self) -> None:
        """One action: the increments, the substeps, the measurements (the sequence a CUDA graph replays)."""
        p = self.params
        with self._phase("drivers"):
            wp.launch(kernels.begin_action, dim=(self.num_envs, 9),
                      inputs=[self.target, self.command, p.substeps, 45.0, 40.0], outputs=[self.increment])
        for _ in range(p.substeps):
            self._substep()
        self._finish()

    def _substep(self) -> None:
        """Drivers and external forces, Newton's contacts and one VBD solve; ``state`` holds the result."""
        p, layout = self.params, self.layout
        with self._phase("drivers"):
            wp.launch(kernels.drive_fingers, dim=self.num_envs, inputs=[
                self.increment, 45.0, -40.0, 0.0, self._finger_x, 0.5 * sum(BASE_ZONE) * MM, MID_FRAME_Z * MM,
                TIP_FRAME_Z * MM, self._rest_rotation, layout.bodies_per_world, self._base_body, self._mid_driver,
                self._tip_driver, layout.bar_body, self.model.body_mass, self._weight_compensation, p.gravity,
                self.bar_force], outputs=[self.command, self.state.body_q, self._scratch.body_q, self.state.body_f])
        with self._phase("collision"):
            self.pipeline.collide(self.state, self.contacts)
        with self._phase("solver"):
            self.solver.step(self.state, self._scratch, self.control, self.contacts, p.dt)

    def _phase(self, name: str) -> contextlib.AbstractContextManager:
        """Times a phase into ``phase_seconds`` when profiling, else does nothing."""
        if self.phase_seconds is None:
            return contextlib.nullcontext()
        return self._timed(name)

    @contextlib.contextmanager
    def _timed(self, name: str):
        wp.synchronize_device(self.device)
        start = time.perf_counter()
        yield
        wp.synchronize_device(self.device)
        self.phase_seconds[name] = self.phase_seconds.get(name, 0.0) + time.perf_counter() - start

    def _finish(self) -> None:
        """Measurements of the state after a call: markers, contact label, bar angle, divergence flag."""
        with self._phase("measurements"):
            self._measure()

    def _measure(self) -> None:
        p, layout = self.params, self.layout
        wp.launch(kernels.measure_markers, dim=self.num_envs, inputs=[
            self.state.body_q, layout.bodies_per_world, self._effector_body, self._effector_offset,
            self._sensor_body, self._sensor_offset, layout.bar_body, 0.5 * p.bar_size[0] * MM, self._frame_body,
            self._frame_driver, self._rest_rotation, self.command],
            outputs=[self.effectors, self.sensors, self.bar_markers, self.sensor_distance, self.frame_error])
        self._accumulate_contacts()
        wp.launch(kernels.label_contact_configuration, dim=self.num_envs,
                  inputs=[self._contact_sum, self._contact_count, self.bar_markers, 6.0, 16.0, 11.0],
                  outputs=[self.contact_centroid, self.contact])
        wp.launch(kernels.accumulate_bar_angle, dim=self.num_envs, inputs=[self.bar_markers, 0],
                  outputs=[self._bar_normal, self.bar_angle])
        lowest_bar = p.floor_z + 0.5 * min(p.bar_size) - p.max_floor_penetration
        wp.launch(kernels.check_divergence, dim=self.num_envs, inputs=[
            self.state.body_q, self.state.body_qd, layout.bodies_per_world, p.max_distance * MM, p.max_speed * MM,
            layout.bar_body, lowest_bar * MM], outputs=[self.diverged])

    def _accumulate_contacts(self) -> None:
        """Adds the active finger-bar contacts of the last substep to the per-finger sums of the contact label."""
        p, contacts = self.params, self.contacts
        wp.launch(kernels.accumulate_finger_contacts, dim=contacts.rigid_contact_max, inputs=[
            contacts.rigid_contact_count, contacts.rigid_contact_shape0, contacts.rigid_contact_shape1,
            contacts.rigid_contact_point0, contacts.rigid_contact_point1, contacts.rigid_contact_normal,
            contacts.rigid_contact_margin0, contacts.rigid_contact_margin1, self.model.shape_body,
            self.model.shape_world, self._shape_role, 0.5 * p.contact_distance * MM, p.contact_tolerance * MM,
            self.state.body_q], outputs=[self._contact_sum, self._contact_count])

    def _check_array(self, name: str, array: object, dtype: type, shape: tuple[int, ...]) -> None:
        if not isinstance(array, wp.array):
            raise TypeError(f"{name} must be a wp.array, got {type(array).__name__}")
        if array.dtype != dtype:
            expected, got = wp.types.type_repr(dtype), wp.types.type_repr(array.dtype)
            raise TypeError(f"{name} must have dtype {expected}, got {got}")
        if tuple(array.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(array.shape)}")
        if array.device != self.device:
            raise ValueError(f"{name} is on {array.device}, the simulator on {self.device}")

