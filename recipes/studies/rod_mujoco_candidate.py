"""Backs docs/studies/rod_solver_candidates.md, section "MuJoCo Warp" (issue 30: a solver candidate for RodManipulator).

RodManipulator's scene rebuilt for Newton's ``SolverMuJoCo`` (MuJoCo's C engine or MuJoCo Warp), played with the
checks' squeeze grasp and turn, to see whether its contact-rich motion converges in the time step and the solver
tolerance. Nothing of the environment changes: this is a study of a candidate engine, built with Newton's
``ModelBuilder`` from the same parameters (``RodManipulatorParams.segment_bodies()``, ``joint_stiffness()``):

- each finger a chain of capsule bodies, joint j between bodies j and j + 1 a D6 joint with three angular axes (bend
  about the body x and y axes, twist about the finger axis) at the segments' boundary, with MuJoCo passive joint
  stiffness equal to the rod joint's bend / twist stiffness and damping ``rayleigh_stiffness`` times it (Newton's
  ``JointDofConfig(stiffness=..., damping=...)``, exported as MuJoCo ``jnt_stiffness`` / ``dof_damping``; MuJoCo's
  ``implicitfast`` integrator treats the damping implicitly), plus armature ``--armature-time`` (2 ms) times the
  damping on each axis (without it the imposed orientations fail, docs page). Stretch and shear are rigid (the rod
  joints' are 5e4-2e5 N/m, about 1 um per 0.1 N);
- the base a kinematic body on a prismatic z joint to the world whose coordinate and velocity are written each step
  (SolverMuJoCo holds a kinematic root with mass by a weld to the world that locks its acceleration, so it moves
  with the velocity Newton pushes);
- the mid and tip zone orientations imposed by a kinematic driver body (a FREE root, pose and angular velocity
  written each step; 1 kg, 0.01 kg m^2, weight compensated) carrying a light "carriage" body (1 g) on three slide
  joints along the driver's axes with passive stiffness ``frame_spring`` (1 N/m), and a MuJoCo weld equality
  (solref 4 ms, solimp dmax 0.999) between the carriage and the zone body: the zone's rotation follows the driver,
  its position floats on the 1 N/m springs, as sim.py's D6 joint (locked rotation, linear springs). SolverMuJoCo
  maps loop joints to MuJoCo equalities only for FIXED, REVOLUTE and BALL types (read in its source, not run), so
  sim.py's D6 loop joint cannot be exported as it is and the loop is closed by the weld;
- finger weight compensated by MuJoCo ``gravcomp`` (sim.py's default ``finger_weight=False``); the bar a free body
  (0.2 kg); the floor a plane; friction 0.7, elliptic cones, condim 3; MuJoCo's own contacts, solref
  ``--contact-solref`` (4 ms) on every geom. With MuJoCo's native collision SolverMuJoCo zeroes geom margins (read in
  its source), so every shape is inflated by half ``contact_distance`` (0.75 mm; the floor raised as much) and has
  margin 0: touching surfaces sit where sim.py's settle, 1.5 mm apart;
- actions mapped as ``task.action_to_target`` does (frame angles 45 a deg, base height -20 a - 20 mm), the commands
  ramped linearly over each 0.1 s action as ``kernels.begin_action`` / ``drive_fingers`` do (frame orientation
  Ry(pitch) Rx(roll), the tip's angles added to the mid's).

The sequence is ``experts.SQUEEZE_GRASP + experts.SQUEEZE_TURN`` plus ``--hold`` (4) repeats of its last action,
after a 0.3 s settle. Printed per (time step, tolerance, iteration cap, world): the bar's final tot_ang (the env's
convention: cumulative, positive clockwise seen from above) and centre [mm], the finger-bar contacts of each finger
(gap < 0.5 mm) at the end of the grasp and at the end, the deepest finger-bar / finger-finger / bar-floor
penetrations over the run (every step with ``--engine c``, every 10th with ``warp``), the largest imposed-frame
orientation error [deg], the solver's iterations per step (mean / max) and the seconds of drive + solver step per env
action per world (measurements excluded). ``--worlds N --jitter s`` adds fixed uniform noise in [-s, s] to the frame
entries of worlds 1..N-1; ``--vbd 10x5 20x40`` plays the same sequence on the project's ``RodManipulatorSim`` (VBD,
S substeps x I iterations) for comparison.

Run (MuJoCo is the project's optional extra ``[mujoco]``):
    pip install -e ".[mujoco]"
    OMP_NUM_THREADS=1 python recipes/studies/rod_mujoco_candidate.py \
        --engine c --dt 0.002 0.001 0.0005 --tolerance 1e-6 1e-8 1e-10
    OMP_NUM_THREADS=1 python recipes/studies/rod_mujoco_candidate.py \
        --engine c --dt 0.002 0.0005 --tolerance 1e-10 --iterations 1 2 4 8
    OMP_NUM_THREADS=1 python recipes/studies/rod_mujoco_candidate.py \
        --engine c --worlds 5 --jitter 1e-3 --dt 0.002 0.0005 --vbd 10x5 20x40 40x80
    OMP_NUM_THREADS=1 python recipes/studies/rod_mujoco_candidate.py \
        --engine warp --worlds 16 --jitter 1e-6 --dt 0.002 --tolerance 1e-8
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN  # noqa: E402
from cgraph_envs.rod_manipulator.sim import (  # noqa: E402
    FINGER_X,
    MID_FRAME_Z,
    TIP_FRAME_Z,
    RodManipulatorParams,
)

MM = 1.0e-3
ACTION_SECONDS = 0.1
SETTLE_SECONDS = 0.3


@dataclass
class Config:
    engine: str = "c"
    """"c": MuJoCo's C engine (one world per solver, ``use_mujoco_cpu=True``); "warp": MuJoCo Warp on Warp's device"""
    worlds: int = 1
    """worlds per solver with --engine warp; with --engine c the worlds run one after another"""
    jitter: float = 0.0
    """world w > 0 adds uniform noise in [-jitter, jitter] (seed 0, fixed per world over the sequence) to the eight
    normalised frame-angle entries of every action; 0: identical worlds"""
    dt: list[float] = field(default_factory=lambda: [0.002])
    """MuJoCo time steps [s] (each divides the 0.1 s action)"""
    tolerance: list[float] = field(default_factory=lambda: [1e-8])
    """solver tolerances"""
    iterations: list[int] = field(default_factory=lambda: [100])
    """solver iteration caps"""
    ls_iterations: int = 50
    solver: str = "newton"
    cone: str = "elliptic"
    contact_solref: tuple[float, float] = (0.004, 1.0)
    """MuJoCo geom solref (time constant [s], damping ratio), the same for every dt (>= 2 dt for dt <= 2 ms)"""
    weld_solref: tuple[float, float] = (0.004, 1.0)
    weld_solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.001, 0.5, 2.0)
    """the imposed-frame welds' impedance (dmin, dmax, width [m], midpoint, power): dmax near 1, nearly hard"""
    armature_time: float = 0.002
    """joint armature = armature_time x joint damping [kg m^2]: MuJoCo computes constraint forces with the mass matrix
    M and integrates the joint damping B implicitly with M + dt B, so where dt B >> M (the fingers' segments) the
    welds' corrections are scaled down by M / (M + dt B); armature of that order restores them (see the docs page)"""
    rayleigh: float | None = None
    """the fingers' joint damping as a fraction of their stiffness [s]; None: RodManipulatorParams.rayleigh_stiffness"""
    carriage_mass: float = 1.0e-3
    """mass [kg] of each frame's carriage body (welded to the zone body; its inertia is that mass 1 mm off each axis)"""
    driver_mass: float = 1.0
    driver_inertia: float = 1.0e-2
    """mass [kg] and principal inertia [kg m^2] of each kinematic frame driver (weight compensated). A kinematic root
    only has its acceleration locked by a soft weld, and the frame weld splits its correction by inverse inertia: a
    light driver (and its carriage, whose rotation is the driver's) yields instead of the zone (see the docs page)"""
    hold: int = 4
    """holding actions after the turn (repeats of its last action)"""
    vbd: list[str] = field(default_factory=list)
    """VBD reference runs of the same sequence on the project's simulator, as SxI (S substeps of 0.1 s / S, I
    iterations), e.g. 10x5 (the defaults) 20x40"""
    speed: list[int] = field(default_factory=list)
    """world counts of a speed run instead of the rows (--engine warp, first --dt / --tolerance / --iterations): per
    count, the settle and the squeeze grasp played, then --speed-steps solver steps holding the grasp, timed eagerly
    and as a captured CUDA graph (on a CUDA device)"""
    speed_steps: int = 200
    device: str = "cpu"
    output: Path | None = None
    """JSON file for the rows"""


def frame_quat(roll_deg, pitch_deg) -> np.ndarray:
    """Ry(pitch) Rx(roll) as quaternions (x, y, z, w) [..., 4], kernels.frame_rotation's convention."""
    r, p = np.radians(np.asarray(roll_deg, dtype=float)) / 2.0, np.radians(np.asarray(pitch_deg, dtype=float)) / 2.0
    zero = np.zeros_like(r)
    qx = np.stack([np.sin(r), zero, zero, np.cos(r)], axis=-1)
    qy = np.stack([zero, np.sin(p), zero, np.cos(p)], axis=-1)
    return quat_mul(qy, qx)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of quaternions (x, y, z, w) [..., 4]."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q) * np.array([-1.0, -1.0, -1.0, 1.0])


def angular_velocity(q0: np.ndarray, q1: np.ndarray, dt: float) -> np.ndarray:
    """World angular velocities [..., 3] taking q0 to q1 [..., 4] in dt: q1 = exp(w dt) q0."""
    d = quat_mul(q1, quat_conj(q0))
    d = np.where(d[..., 3:] < 0.0, -d, d)
    s = np.linalg.norm(d[..., :3], axis=-1, keepdims=True)
    scale = np.where(s < 1e-12, 2.0, 2.0 * np.arctan2(s, d[..., 3:]) / np.maximum(s, 1e-12))
    return d[..., :3] * scale / dt


def action_targets(action: list[float]) -> np.ndarray:
    """task.action_to_target for one action: 45 a deg for the frame angles, -20 a - 20 mm for the base."""
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    return np.concatenate([45.0 * a[:8], [-20.0 * a[8] - 20.0]])


@dataclass
class Layout:
    """Per-world local indices (bodies, joints) and the shapes' roles."""

    bodies_per_world: int = 0
    joints_per_world: int = 0
    base_joint: list[int] = field(default_factory=list)
    driver_joint: list[int] = field(default_factory=list)  # mid 0, tip 0, mid 1, tip 1
    driver_body: list[int] = field(default_factory=list)
    zone_body: list[int] = field(default_factory=list)
    bar_body: int = -1
    shape_role: dict[int, int] = field(default_factory=dict)  # local shape -> 0 finger 0, 1 finger 1, 2 bar


def build(newton, params: RodManipulatorParams, cfg: Config, worlds: int):
    """The Newton model of ``worlds`` RodManipulator worlds for SolverMuJoCo, and its layout."""
    from newton.solvers import SolverMuJoCo
    from newton.solvers import mujoco as mjc

    p = params
    inflate = 0.5 * p.contact_distance * MM
    gravity = (0.0, 0.0, -p.gravity)
    world = newton.ModelBuilder(gravity=gravity)
    SolverMuJoCo.register_custom_attributes(world)
    layout = Layout()

    def shape_cfg(group: int) -> newton.ModelBuilder.ShapeConfig:
        return newton.ModelBuilder.ShapeConfig(density=0.0, mu=p.friction, margin=0.0, gap=0.0,
                                               collision_group=group)

    rest = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), math.pi)  # body +z along the finger, downward
    segments = p.segments()
    stiffness = p.joint_stiffness()
    gravcomp = {"mujoco:gravcomp": 0.0 if p.finger_weight else 1.0}
    for finger, x_mm in enumerate(FINGER_X):
        group = -(finger + 1)
        bodies = []
        for k, segment in enumerate(p.segment_bodies()):
            body = world.add_link(
                xform=wp.transform(wp.vec3(x_mm * MM, 0.0, segment.centre * MM), rest), mass=segment.mass,
                inertia=wp.mat33(*np.diag(segment.inertia).flatten()), lock_inertia=True, is_kinematic=k == 0,
                label=f"finger{finger}_segment{k}", custom_attributes=None if k == 0 else gravcomp)
            for offset, capsule_radius, half_height in segment.capsules:
                world.add_shape_capsule(body, xform=wp.transform(wp.vec3(0.0, 0.0, offset), wp.quat_identity()),
                                        radius=capsule_radius + inflate, half_height=half_height, cfg=shape_cfg(group))
                layout.shape_role[world.shape_count - 1] = finger
            bodies.append(body)
        joints = [world.add_joint_prismatic(
            -1, bodies[0], parent_xform=wp.transform(wp.vec3(x_mm * MM, 0.0, 0.5 * sum(segments[0]) * MM),
                                                     wp.quat_identity()),
            child_xform=wp.transform(wp.vec3(0.0), wp.quat_inverse(rest)), axis=(0.0, 0.0, 1.0),
            label=f"finger{finger}_base")]
        layout.base_joint.append(joints[0])
        for j, joint in enumerate(stiffness):
            upper, lower = segments[j], segments[j + 1]
            ks = (joint["bend"], joint["bend"], joint["twist"])
            beta = p.rayleigh_stiffness if cfg.rayleigh is None else cfg.rayleigh
            angular = [newton.ModelBuilder.JointDofConfig(axis=axis, stiffness=k, damping=beta * k,
                                                          armature=cfg.armature_time * beta * k)
                       for axis, k in zip(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), ks, strict=True)]
            joints.append(world.add_joint_d6(
                bodies[j], bodies[j + 1], linear_axes=[], angular_axes=angular,
                parent_xform=wp.transform(wp.vec3(0.0, 0.0, (0.5 * sum(upper) - upper[1]) * MM), wp.quat_identity()),
                child_xform=wp.transform(wp.vec3(0.0, 0.0, (0.5 * sum(lower) - lower[0]) * MM), wp.quat_identity()),
                label=f"finger{finger}_joint{j}"))
        world.add_articulation(joints, label=f"finger{finger}")
        for segment, frame_z, name, enabled in ((p.mid_segment, MID_FRAME_Z, "mid", p.drive_mid_frames),
                                                (p.tip_segment, TIP_FRAME_Z, "tip", p.drive_tip_frames)):
            if not enabled:
                raise ValueError("this study imposes both frames")
            pose = wp.transform(wp.vec3(x_mm * MM, 0.0, frame_z * MM), wp.quat_identity())
            driver = world.add_link(xform=pose, mass=cfg.driver_mass, is_kinematic=True, lock_inertia=True,
                                    inertia=wp.mat33(np.eye(3) * cfg.driver_inertia),
                                    label=f"finger{finger}_{name}_driver", custom_attributes=gravcomp)
            carriage = world.add_link(xform=pose, mass=cfg.carriage_mass, lock_inertia=True,
                                      inertia=wp.mat33(np.eye(3) * cfg.carriage_mass * MM**2),
                                      label=f"finger{finger}_{name}_carriage", custom_attributes=gravcomp)
            free = world.add_joint_free(driver, parent=-1, label=f"finger{finger}_{name}_driver")
            springs = [newton.ModelBuilder.JointDofConfig(axis=axis, stiffness=p.frame_spring)
                       for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
            slide = world.add_joint_d6(driver, carriage, linear_axes=springs, angular_axes=[],
                                       label=f"finger{finger}_{name}_springs")
            world.add_articulation([free, slide], label=f"finger{finger}_{name}_frame")
            mjc.add_equality_weld(world, carriage, bodies[segment], torquescale=1.0, solref=cfg.weld_solref,
                                  solimp=cfg.weld_solimp, label=f"finger{finger}_{name}_weld")
            layout.driver_joint.append(free)
            layout.driver_body.append(driver)
            layout.zone_body.append(bodies[segment])
    half = [0.5 * s * MM for s in p.bar_size]
    m = p.bar_mass
    inertia = wp.mat33(m * (4 * half[1] ** 2 + 4 * half[2] ** 2) / 12, 0.0, 0.0,
                       0.0, m * (4 * half[0] ** 2 + 4 * half[2] ** 2) / 12, 0.0,
                       0.0, 0.0, m * (4 * half[0] ** 2 + 4 * half[1] ** 2) / 12)
    bar = world.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, p.bar_start_z * MM), wp.quat_identity()), mass=m,
                         inertia=inertia, lock_inertia=True, label="bar")
    world.add_shape_box(bar, hx=half[0] + inflate, hy=half[1] + inflate, hz=half[2] + inflate, cfg=shape_cfg(1))
    layout.shape_role[world.shape_count - 1] = 2
    layout.bar_body = bar
    layout.bodies_per_world = world.body_count
    layout.joints_per_world = world.joint_count
    shapes_per_world = world.shape_count

    scene = newton.ModelBuilder(gravity=gravity)
    SolverMuJoCo.register_custom_attributes(scene)
    scene.replicate(world, copy_count=worlds)
    scene.add_ground_plane(height=p.floor_z * MM + inflate, cfg=shape_cfg(1))
    model = scene.finalize(device=cfg.device)
    solref = np.tile(np.array(cfg.contact_solref, dtype=np.float32), (model.shape_count, 1))
    model.mujoco.solref.assign(solref)
    model.mujoco.solref_mode.assign(np.ones(model.shape_count, dtype=np.int32))  # SOLREF_MODE_RAW
    roles = np.full(model.shape_count, -1, dtype=np.int32)  # -1: the floor
    for w in range(worlds):
        for local, role in layout.shape_role.items():
            roles[w * shapes_per_world + local] = role
    return model, layout, roles


class Episode:
    """One solver on one model: the drive of the commands, the stepping, the measurements."""

    def __init__(self, newton, params: RodManipulatorParams, cfg: Config, worlds: int, dt: float, tolerance: float,
                 iterations: int):
        from newton.solvers import SolverMuJoCo

        self.p, self.cfg, self.worlds, self.dt = params, cfg, worlds, dt
        self.model, self.layout, self.roles = build(newton, params, cfg, worlds)
        nconmax, njmax = 64, 600
        self.solver = SolverMuJoCo(self.model, use_mujoco_cpu=cfg.engine == "c", solver=cfg.solver,
                                   integrator="implicitfast", cone=cfg.cone, iterations=iterations,
                                   ls_iterations=cfg.ls_iterations, tolerance=tolerance, nconmax=nconmax, njmax=njmax)
        self.state0, self.state1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.command = np.zeros((worlds, 9))
        q_start, qd_start = self.model.joint_q_start.numpy(), self.model.joint_qd_start.numpy()
        lay = self.layout
        self.base_q = np.array([[q_start[w * lay.joints_per_world + j] for j in lay.base_joint] for w in range(worlds)])
        self.base_qd = np.array([[qd_start[w * lay.joints_per_world + j] for j in lay.base_joint]
                                 for w in range(worlds)])
        self.drv_q = np.array([[q_start[w * lay.joints_per_world + j] for j in lay.driver_joint]
                               for w in range(worlds)])
        self.drv_qd = np.array([[qd_start[w * lay.joints_per_world + j] for j in lay.driver_joint]
                                for w in range(worlds)])
        self.driver_pos = np.array([(x * MM, 0.0, z * MM) for x in FINGER_X for z in (MID_FRAME_Z, TIP_FRAME_Z)])
        self.rest = np.array([1.0, 0.0, 0.0, 0.0])  # Rx(pi) as (x, y, z, w)
        geom_to_shape = self.solver.mjc_geom_to_newton_shape.numpy()
        self.geom_role = np.where(geom_to_shape >= 0, self.roles[np.maximum(geom_to_shape, 0)], -1)
        self.geom_role[geom_to_shape < 0] = -2
        self.yaw = np.zeros(worlds)
        self.tot = np.zeros(worlds)
        self.max_depth = {k: np.zeros(worlds) for k in ("finger-bar", "finger-finger", "bar-floor", "finger-floor")}
        self.max_frame_error = np.zeros(worlds)
        self.max_base_error = np.zeros(worlds)
        self.solver_iterations = []
        self.step_seconds = 0.0
        """wall time in drive + solver step (without the measurements)"""
        self._measure_bar()
        self.tot[:] = 0.0

    # -- drive -------------------------------------------------------------------------------------------------------

    @staticmethod
    def _frame_quats(command: np.ndarray) -> np.ndarray:
        """The imposed orientations [..., 4 (mid 0, tip 0, mid 1, tip 1), 4] of commands [..., 9]."""
        out = []
        for finger in range(2):
            c = 4 * finger
            out.append(frame_quat(command[..., c + 2], command[..., c + 3]))
            out.append(frame_quat(command[..., c + 0] + command[..., c + 2], command[..., c + 1] + command[..., c + 3]))
        return np.stack(out, axis=-2)

    def _drive(self, new: np.ndarray) -> None:
        """Writes each world's kinematic coordinates at the current command and the velocities to ``new``."""
        q = self.state0.joint_q.numpy()
        qd = self.state0.joint_qd.numpy()
        old = self.command
        q[self.base_q] = old[:, 8:9] * MM
        qd[self.base_qd] = (new[:, 8:9] - old[:, 8:9]) * MM / self.dt
        q0, q1 = self._frame_quats(old), self._frame_quats(new)
        q[self.drv_q[:, :, None] + np.arange(7)] = np.concatenate(
            [np.broadcast_to(self.driver_pos, q0.shape[:-1] + (3,)), q0], axis=-1)
        qd[self.drv_qd[:, :, None] + np.arange(6)] = np.concatenate(
            [np.zeros(q0.shape[:-1] + (3,)), angular_velocity(q0, q1, self.dt)], axis=-1)
        self.state0.joint_q.assign(q)
        self.state0.joint_qd.assign(qd)
        self.command = new.copy()

    def step(self, increment: np.ndarray | None) -> None:
        start = time.perf_counter()
        new = self.command if increment is None else self.command + increment
        new = np.concatenate([np.clip(new[:, :8], -45.0, 45.0), np.clip(new[:, 8:], -40.0, 0.0)], axis=1)
        self._drive(new)
        self.solver.step(self.state0, self.state1, self.control, None, self.dt)
        self.state0, self.state1 = self.state1, self.state0
        wp.synchronize_device(self.model.device)
        self.step_seconds += time.perf_counter() - start

    def play(self, actions: np.ndarray, measure_every: int = 1) -> None:
        """Plays one action per world [worlds, 9] (normalised) over 0.1 s."""
        steps = round(ACTION_SECONDS / self.dt)
        targets = np.stack([action_targets(a) for a in actions])
        increment = (targets - self.command) / steps
        increment[:, :8] = np.clip(increment[:, :8], -45.0, 45.0)
        increment[:, 8] = np.clip(increment[:, 8], -40.0, 40.0)
        for k in range(steps):
            self.step(increment)
            if (k + 1) % measure_every == 0 or k == steps - 1:
                self.measure()

    def settle(self) -> None:
        for _ in range(round(SETTLE_SECONDS / self.dt)):
            self.step(None)
        self.measure()
        self.tot[:] = 0.0
        for d in self.max_depth.values():
            d[:] = 0.0
        self.max_frame_error[:] = 0.0

    # -- measurements ------------------------------------------------------------------------------------------------

    def _measure_bar(self) -> None:
        q = self.state0.body_q.numpy().reshape(self.worlds, self.layout.bodies_per_world, 7)[:, self.layout.bar_body]
        x, y, z, w = q[:, 3], q[:, 4], q[:, 5], q[:, 6]
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        step = (yaw - self.yaw + np.pi) % (2.0 * np.pi) - np.pi
        self.tot -= np.degrees(step)  # the env's tot_ang: positive clockwise seen from above
        self.yaw = yaw
        self.bar_centre = q[:, :3] / MM

    def contacts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(geom pairs [n, 2], signed distances [m], worlds) of the current MuJoCo contacts."""
        if self.cfg.engine == "c":
            d = self.solver.mj_data
            n = d.ncon
            return np.array(d.contact.geom[:n]).reshape(-1, 2), np.array(d.contact.dist[:n]), np.zeros(n, dtype=int)
        c = self.solver.mjw_data.contact
        n = int(self.solver.mjw_data.nacon.numpy()[0])
        return c.geom.numpy()[:n], c.dist.numpy()[:n], c.worldid.numpy()[:n]

    def contact_summary(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Per world: finger-bar contacts of each finger [worlds, 2], and the deepest penetration per pair kind."""
        geoms, dist, world = self.contacts()
        grid = np.zeros((self.worlds, 2), dtype=int)
        depth = {k: np.zeros(self.worlds) for k in self.max_depth}
        roles = self.geom_role[np.minimum(world, self.geom_role.shape[0] - 1)[:, None], geoms] if len(geoms) else None
        for i in range(len(dist)):
            a, b = sorted((int(roles[i, 0]), int(roles[i, 1])))
            kind = {(0, 2): "finger-bar", (1, 2): "finger-bar", (0, 1): "finger-finger", (-1, 2): "bar-floor",
                    (-1, 0): "finger-floor", (-1, 1): "finger-floor"}.get((a, b))
            if kind is None:
                continue
            if kind == "finger-bar" and dist[i] < 0.5 * MM:
                grid[world[i], a] += 1
            depth[kind][world[i]] = max(depth[kind][world[i]], -float(dist[i]) / MM)
        return grid, depth

    def measure(self) -> None:
        self._measure_bar()
        _, depth = self.contact_summary()
        for k, v in depth.items():
            np.maximum(self.max_depth[k], v, out=self.max_depth[k])
        body_q = self.state0.body_q.numpy().reshape(self.worlds, self.layout.bodies_per_world, 7)
        zone = body_q[:, self.layout.zone_body, 3:]
        error = quat_mul(quat_conj(quat_mul(self._frame_quats(self.command), self.rest)), zone)
        angle = 2.0 * np.arctan2(np.linalg.norm(error[..., :3], axis=-1), np.abs(error[..., 3]))
        np.maximum(self.max_frame_error, np.degrees(angle).max(axis=-1), out=self.max_frame_error)
        if self.cfg.engine == "c":
            self.solver_iterations.append(int(self.solver.mj_data.solver_niter[0]))
        else:
            self.solver_iterations.append(int(self.solver.mjw_data.solver_niter.numpy().max()))


def run_setting(newton, cfg: Config, dt: float, tolerance: float, iterations: int, jitter_worlds: list[float]):
    """Plays the sequence on one solver of len(jitter_worlds) worlds; returns one row per world."""
    params = RodManipulatorParams()
    sequence = [*SQUEEZE_GRASP, *SQUEEZE_TURN] + [SQUEEZE_TURN[-1]] * cfg.hold
    worlds = len(jitter_worlds)
    start = time.perf_counter()
    ep = Episode(newton, params, cfg, worlds, dt, tolerance, iterations)
    build_s = time.perf_counter() - start
    ep.settle()
    settled = ep.bar_centre.copy()
    measure_every = 1 if cfg.engine == "c" else 10
    grasp_contacts = None
    ep.step_seconds = 0.0
    start = time.perf_counter()
    for i, action in enumerate(sequence):
        actions = np.tile(np.asarray(action, dtype=float), (worlds, 1))
        actions[:, :8] += np.asarray(jitter_worlds)
        ep.play(actions, measure_every)
        if i == len(SQUEEZE_GRASP) - 1:
            grasp_contacts = ep.contact_summary()[0]
        if not np.all(np.isfinite(ep.bar_centre)):
            break
    wall = time.perf_counter() - start
    end_contacts = ep.contact_summary()[0]
    rows = []
    for w in range(worlds):
        rows.append({
            "engine": cfg.engine, "worlds": worlds, "dt": dt, "tolerance": tolerance, "iterations": iterations,
            "jitter": float(np.abs(jitter_worlds[w]).max()), "tot_ang": float(ep.tot[w]),
            "centre_mm": [round(float(v), 3) for v in ep.bar_centre[w]],
            "settled_centre_mm": [round(float(v), 3) for v in settled[w]],
            "grasp_contacts": grasp_contacts[w].tolist(), "end_contacts": end_contacts[w].tolist(),
            "max_penetration_mm": {k: round(float(v[w]), 3) for k, v in ep.max_depth.items()},
            "max_frame_error_deg": round(float(ep.max_frame_error[w]), 3),
            "solver_iterations_max": max(ep.solver_iterations), "solver_iterations_mean":
                round(float(np.mean(ep.solver_iterations)), 1),
            "seconds_per_action_per_world": ep.step_seconds / len(sequence) / worlds,
            "wall_seconds_per_action_per_world_with_measurements": wall / len(sequence) / worlds,
            "build_seconds": build_s,
        })
    return rows


def run_vbd(setting: str, hold: int) -> dict:
    """The same sequence on ``RodManipulatorSim`` (VBD) at S substeps x I iterations, one world."""
    from cgraph_envs.rod_manipulator.sim import RodManipulatorSim

    substeps, iterations = (int(v) for v in setting.split("x"))
    params = RodManipulatorParams(substeps=substeps, iterations=iterations)
    sim = RodManipulatorSim(1, params=params)
    sequence = [*SQUEEZE_GRASP, *SQUEEZE_TURN] + [SQUEEZE_TURN[-1]] * hold
    start = time.perf_counter()
    for action in sequence:
        sim.step(wp.array(action_targets(action)[None].astype(np.float32), dtype=float))
    wall = time.perf_counter() - start
    return {"engine": "vbd", "setting": setting, "tot_ang": float(sim.bar_angle.numpy()[0]),
            "centre_mm": [round(float(v), 3) for v in sim.bar_markers.numpy()[0, 1]],
            "contact_node": int(sim.contact.numpy()[0]),
            "seconds_per_action_per_world": wall / len(sequence)}


def time_solver(ep: Episode, steps: int, capture: bool) -> float:
    """Seconds per solver step of ``ep`` holding its command (no drive writes), eager or as one captured graph."""
    def advance() -> None:
        ep.solver.step(ep.state0, ep.state1, ep.control, None, ep.dt)
        ep.state0, ep.state1 = ep.state1, ep.state0

    if not capture:
        advance()
        wp.synchronize_device(ep.model.device)
        start = time.perf_counter()
        for _ in range(steps):
            advance()
        wp.synchronize_device(ep.model.device)
        return (time.perf_counter() - start) / steps
    with wp.ScopedCapture(device=ep.model.device) as capture_pair:
        advance()
        advance()  # an even count: the graph's last state is its first input again
    graph = capture_pair.graph
    wp.capture_launch(graph)
    wp.synchronize_device(ep.model.device)
    start = time.perf_counter()
    for _ in range(steps // 2):
        wp.capture_launch(graph)
    wp.synchronize_device(ep.model.device)
    return (time.perf_counter() - start) / (2 * (steps // 2))


def run_speed(newton, cfg: Config) -> list[dict]:
    """The speed rows of ``--speed``: solver seconds per step and env-steps/s against worlds, in a grasped state."""
    rows = []
    dt, tolerance, iterations = cfg.dt[0], cfg.tolerance[0], cfg.iterations[0]
    steps_per_action = round(ACTION_SECONDS / dt)
    for worlds in cfg.speed:
        start = time.perf_counter()
        ep = Episode(newton, RodManipulatorParams(), cfg, worlds, dt, tolerance, iterations)
        build_s = time.perf_counter() - start
        ep.settle()
        ep.step_seconds = 0.0
        for action in SQUEEZE_GRASP:
            ep.play(np.tile(np.asarray(action, dtype=float), (worlds, 1)), measure_every=steps_per_action)
        played = ep.step_seconds / (len(SQUEEZE_GRASP) * steps_per_action)
        grasp = ep.contact_summary()[0]
        row = {"worlds": worlds, "dt": dt, "tolerance": tolerance, "iterations": iterations, "device": cfg.device,
               "build_seconds": round(build_s, 2), "seconds_per_step_with_host_drive": played,
               "two_finger_grasps": int(np.sum(np.all(grasp > 0, axis=1))),
               "finite": bool(np.all(np.isfinite(ep.bar_centre)))}
        for capture in (False, True) if wp.get_device(cfg.device).is_cuda else (False,):
            key = "graph" if capture else "eager"
            try:
                seconds = time_solver(ep, cfg.speed_steps, capture)
            except Exception as error:  # noqa: BLE001 - a capture failure is a result of the study, reported as such
                row[f"{key}_error"] = f"{type(error).__name__}: {error}"[:300]
                continue
            row[f"{key}_seconds_per_step"] = seconds
            row[f"{key}_env_steps_per_s"] = worlds / (steps_per_action * seconds)
        row["solver_iterations_max"] = int(ep.solver.mjw_data.solver_niter.numpy().max())
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(cfg: Config) -> None:
    import newton

    wp.set_device(cfg.device)
    if cfg.speed:
        if cfg.engine != "warp":
            raise SystemExit("--speed measures MuJoCo Warp: pass --engine warp")
        rows = run_speed(newton, cfg)
        if cfg.output is not None:
            cfg.output.write_text(json.dumps({"config": asdict(cfg) | {"output": str(cfg.output)}, "rows": rows},
                                             indent=1))
        return
    noise = np.random.default_rng(0).uniform(-cfg.jitter, cfg.jitter, (cfg.worlds, 8))
    noise[0] = 0.0
    jitters = list(noise)
    rows = []
    print(f"{'eng':4} {'dt':>7} {'tol':>7} {'it':>4} {'jit':>8} {'tot_ang':>8} {'centre x, y, z [mm]':>26} "
          f"{'grasp':>6} {'end':>6} {'pen f-b':>7} {'f-f':>6} {'b-fl':>6} {'frame':>6} {'iter':>8} {'s/act/w':>8}")
    for dt in cfg.dt:
        for tolerance in cfg.tolerance:
            for iterations in cfg.iterations:
                groups = [[j] for j in jitters] if cfg.engine == "c" else [jitters]
                for group in groups:
                    for r in run_setting(newton, cfg, dt, tolerance, iterations, group):
                        rows.append(r)
                        pen = r["max_penetration_mm"]
                        print(f"{r['engine']:4} {dt:7.4f} {tolerance:7.0e} {iterations:4d} {r['jitter']:8.1e} "
                              f"{r['tot_ang']:8.2f} {str(r['centre_mm']):>26} {str(r['grasp_contacts']):>6} "
                              f"{str(r['end_contacts']):>6} {pen['finger-bar']:7.3f} {pen['finger-finger']:6.3f} "
                              f"{pen['bar-floor']:6.3f} {r['max_frame_error_deg']:6.2f} "
                              f"{r['solver_iterations_mean']:5.1f}/{r['solver_iterations_max']:<3d}"
                              f"{r['seconds_per_action_per_world']:8.3f}", flush=True)
    for setting in cfg.vbd:
        r = run_vbd(setting, cfg.hold)
        rows.append(r)
        print(f"vbd  {setting:>7}: tot_ang {r['tot_ang']:8.2f} centre {r['centre_mm']} node {r['contact_node']} "
              f"{r['seconds_per_action_per_world']:.3f} s/action", flush=True)
    if cfg.output is not None:
        cfg.output.write_text(json.dumps({"config": asdict(cfg) | {"output": str(cfg.output)}, "rows": rows},
                                         indent=1))


if __name__ == "__main__":
    main(tyro.cli(Config))
