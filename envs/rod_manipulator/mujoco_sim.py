"""RodManipulator on MuJoCo Warp: the same scene and interface as :class:`~.sim.RodManipulatorSim`, solved by
Newton's ``SolverMuJoCo`` (``RodManipulatorParams.for_engine("mujoco")``; docs/envs/rod_manipulator.md#engines).

Each finger is a chain of capsule bodies under a kinematic base on a prismatic z joint, its joints three angular
axes with MuJoCo passive stiffness (the rod joints' bend and twist stiffness), damping ``rayleigh_stiffness`` times
it and armature :data:`ARMATURE_TIME` times the damping; stretch and shear are rigid. The mid and tip zones follow
kinematic driver bodies (free joints set every step) through a weld to a light carriage that floats on three
``frame_spring`` slide joints, so a zone's rotation is imposed and its position held weakly, as VBD's D6 joint does.
MuJoCo finds the contacts (every shape inflated by half ``contact_distance`` and given no margin, so that touching
surfaces rest ``contact_distance`` apart as in the VBD model) and solves them, elliptic cones, to ``tolerance``.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from . import kernels
from .sim import (
    FINGER_X,
    MID_FRAME_Z,
    MM,
    TIP_FRAME_Z,
    RodManipulatorSim,
    _Layout,
    add_finger_segments,
    deepest_penetration,
)

__all__ = ["ARMATURE_TIME", "CONTACT_SOLREF", "MujocoRodManipulatorSim"]

ARMATURE_TIME = 0.002
"""Joint armature = ARMATURE_TIME x joint damping [kg m^2]: lets the welds impose the frames against the implicitly
integrated joint damping (``docs/studies/rod_solver_candidates.md``)."""
CONTACT_SOLREF = (0.004, 1.0)
"""MuJoCo contact solref of every shape (time constant [s], damping ratio); the time step must be at most half it."""
WELD_SOLREF = (0.004, 1.0)
WELD_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""The frame welds' solref and solimp (dmin, dmax, width [m], midpoint, power): nearly hard."""
CARRIAGE_MASS = 1.0e-3
"""Mass [kg] of each frame's carriage (its inertia: that mass 1 mm off each axis)."""
DRIVER_MASS, DRIVER_INERTIA = 1.0, 1.0e-2
"""Mass [kg] and principal inertia [kg m^2] of each kinematic frame driver (weight compensated): heavy, so that the
weld's correction moves the zone rather than the driver."""
LINE_SEARCH_ITERATIONS = 50


class MujocoRodManipulatorSim(RodManipulatorSim):
    """N RodManipulator worlds on MuJoCo Warp (one action = ``substeps`` MuJoCo steps); built by
    ``RodManipulatorSim(n, params=RodManipulatorParams.for_engine("mujoco"))``. Public arrays and methods are
    :class:`~.sim.RodManipulatorSim`'s; ``move_tip_anchors`` (``tip_load_stiffness``) is VBD's alone."""

    def _build(self, newton) -> None:
        from newton.solvers import SolverMuJoCo
        from newton.solvers import mujoco as mjc

        p = self.params
        if p.tip_load_stiffness > 0.0:
            raise ValueError("RodManipulatorParams.tip_load_stiffness (the calibration's tip loads) exists only with "
                             "engine='vbd'")
        if p.dt > 0.5 * CONTACT_SOLREF[0]:
            raise ValueError(f"engine='mujoco' needs a time step of at most {0.5 * CONTACT_SOLREF[0] * 1e3:g} ms (half "
                             f"the contact time constant), got action_time / substeps = {p.dt * 1e3:g} ms: use "
                             "RodManipulatorParams.for_engine('mujoco') or more substeps")
        inflate = 0.5 * p.contact_distance * MM
        self._shape_inflation = inflate
        gravity = (0.0, 0.0, -p.gravity)
        world = newton.ModelBuilder(gravity=gravity)
        SolverMuJoCo.register_custom_attributes(world)

        def shape_config(group: int) -> newton.ModelBuilder.ShapeConfig:
            return newton.ModelBuilder.ShapeConfig(density=0.0, mu=p.friction, margin=0.0, gap=0.0,
                                                   collision_group=group)

        rest = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), math.pi)  # body +z along the finger, downward
        self._rest_rotation = rest
        segments = p.segments()
        gravcomp = {"mujoco:gravcomp": 0.0 if p.finger_weight else 1.0}
        finger_bodies, finger_shapes, base, drivers, base_joints, driver_joints = [], [], [], [], [], []
        for finger, x_mm in enumerate(FINGER_X):
            # a negative group: no contact inside a finger, contact with everything else
            bodies, shapes = add_finger_segments(world, p, finger, shape_config(-(finger + 1)), inflate=inflate,
                                                 custom_attributes=gravcomp)
            joints = [world.add_joint_prismatic(
                -1, bodies[0], parent_xform=wp.transform(wp.vec3(x_mm * MM, 0.0, 0.5 * sum(segments[0]) * MM),
                                                         wp.quat_identity()),
                child_xform=wp.transform(wp.vec3(0.0), wp.quat_inverse(rest)), axis=(0.0, 0.0, 1.0),
                label=f"finger{finger}_base")]
            base_joints.append(joints[0])
            for j, joint in enumerate(p.joint_stiffness()):
                upper, lower = segments[j], segments[j + 1]
                axes = zip(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                           (joint["bend"], joint["bend"], joint["twist"]), strict=True)
                angular = [newton.ModelBuilder.JointDofConfig(
                    axis=axis, stiffness=k, damping=p.rayleigh_stiffness * k,
                    armature=ARMATURE_TIME * p.rayleigh_stiffness * k) for axis, k in axes]
                joints.append(world.add_joint_d6(
                    bodies[j], bodies[j + 1], linear_axes=[], angular_axes=angular,
                    parent_xform=wp.transform(wp.vec3(0.0, 0.0, (0.5 * sum(upper) - upper[1]) * MM),
                                              wp.quat_identity()),
                    child_xform=wp.transform(wp.vec3(0.0, 0.0, (0.5 * sum(lower) - lower[0]) * MM),
                                             wp.quat_identity()),
                    label=f"finger{finger}_joint{j}"))
            world.add_articulation(joints, label=f"finger{finger}")
            finger_drivers = []
            for enabled, segment, frame_z, name in ((p.drive_mid_frames, p.mid_segment, MID_FRAME_Z, "mid"),
                                                    (p.drive_tip_frames, p.tip_segment, TIP_FRAME_Z, "tip")):
                if not enabled:
                    raise ValueError("engine='mujoco' imposes both frames: drive_mid_frames and drive_tip_frames "
                                     "must be True")
                pose = wp.transform(wp.vec3(x_mm * MM, 0.0, frame_z * MM), wp.quat_identity())
                driver = world.add_link(xform=pose, mass=DRIVER_MASS, is_kinematic=True, lock_inertia=True,
                                        inertia=wp.mat33(np.eye(3) * DRIVER_INERTIA),
                                        label=f"finger{finger}_{name}_driver", custom_attributes=gravcomp)
                carriage = world.add_link(xform=pose, mass=CARRIAGE_MASS, lock_inertia=True,
                                          inertia=wp.mat33(np.eye(3) * CARRIAGE_MASS * MM**2),
                                          label=f"finger{finger}_{name}_carriage", custom_attributes=gravcomp)
                free = world.add_joint_free(driver, parent=-1, label=f"finger{finger}_{name}_driver")
                springs = [newton.ModelBuilder.JointDofConfig(axis=axis, stiffness=p.frame_spring)
                           for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
                slide = world.add_joint_d6(driver, carriage, linear_axes=springs, angular_axes=[],
                                           label=f"finger{finger}_{name}_springs")
                world.add_articulation([free, slide], label=f"finger{finger}_{name}_frame")
                mjc.add_equality_weld(world, carriage, bodies[segment], torquescale=1.0, solref=WELD_SOLREF,
                                      solimp=WELD_SOLIMP, label=f"finger{finger}_{name}_weld")
                finger_drivers.append(driver)
                driver_joints.append(free)
            finger_bodies.append(tuple(bodies))
            finger_shapes.append(shapes)
            base.append(bodies[0])
            drivers.append(finger_drivers)
        half = [0.5 * size * MM for size in p.bar_size]
        m = p.bar_mass
        inertia = wp.mat33(m * (half[1] ** 2 + half[2] ** 2) / 3.0, 0.0, 0.0,
                           0.0, m * (half[0] ** 2 + half[2] ** 2) / 3.0, 0.0,
                           0.0, 0.0, m * (half[0] ** 2 + half[1] ** 2) / 3.0)
        bar = world.add_body(xform=wp.transform(wp.vec3(0.0, 0.0, p.bar_start_z * MM), wp.quat_identity()), mass=m,
                             inertia=inertia, lock_inertia=True, label="bar")
        world.add_shape_box(bar, hx=half[0] + inflate, hy=half[1] + inflate, hz=half[2] + inflate,
                            cfg=shape_config(1))
        self._bar_shape_local = world.shape_count - 1
        self._finger_shapes_local = finger_shapes
        self._shapes_per_world = world.shape_count
        self.layout = _Layout(
            bodies_per_world=world.body_count, base_body=tuple(base), mid_driver=(drivers[0][0], drivers[1][0]),
            tip_driver=(drivers[0][1], drivers[1][1]), tip_anchor=(-1, -1),
            mid_body=tuple(b[p.mid_segment] for b in finger_bodies),
            tip_body=tuple(b[p.tip_segment] for b in finger_bodies), bar_body=bar,
            finger_bodies=tuple(finger_bodies))

        scene = newton.ModelBuilder(gravity=gravity)
        SolverMuJoCo.register_custom_attributes(scene)
        scene.replicate(world, copy_count=self.num_envs)
        scene.add_ground_plane(height=p.floor_z * MM + inflate, cfg=shape_config(1))
        if not p.finger1_floor_contact:
            raise ValueError("engine='mujoco' has finger 1 touch the floor: finger1_floor_contact must be True")
        self.model = scene.finalize(device=self.device)
        self._check_layout()
        solref = np.tile(np.array(CONTACT_SOLREF, dtype=np.float32), (self.model.shape_count, 1))
        self.model.mujoco.solref.assign(solref)
        self.model.mujoco.solref_mode.assign(np.ones(self.model.shape_count, dtype=np.int32))  # raw (time, damping)
        self.solver = SolverMuJoCo(self.model, use_mujoco_cpu=False, solver="newton", integrator="implicitfast",
                                   cone="elliptic", iterations=p.iterations, ls_iterations=LINE_SEARCH_ITERATIONS,
                                   tolerance=p.tolerance, nconmax=p.contacts_per_world, njmax=600)
        self.state = self.model.state()
        self.control = self.model.control()
        self.contacts = None

        n = self.num_envs
        q_start, qd_start = self.model.joint_q_start.numpy(), self.model.joint_qd_start.numpy()
        self._coords_per_world = self.model.joint_coord_count // n
        self._dofs_per_world = self.model.joint_dof_count // n
        for name, total in (("joint_q", self.model.joint_coord_count), ("joint_qd", self.model.joint_dof_count)):
            if total % n:
                raise RuntimeError(f"{name} of {total} entries does not split into {n} worlds")
        self._base_coord = wp.array([int(q_start[j]) for j in base_joints], dtype=int)
        self._base_dof = wp.array([int(qd_start[j]) for j in base_joints], dtype=int)
        self._driver_coord = wp.array([int(q_start[j]) for j in driver_joints], dtype=int)
        self._driver_dof = wp.array([int(qd_start[j]) for j in driver_joints], dtype=int)
        self._driver_position = wp.array([(x * MM, 0.0, z * MM) for x in FINGER_X for z in (MID_FRAME_Z, TIP_FRAME_Z)],
                                         dtype=wp.vec3)
        bar_joint = int(np.flatnonzero(self.model.joint_child.numpy() == bar)[0])  # the free joint Newton adds
        self._bar_coord, self._bar_dof = int(q_start[bar_joint]), int(qd_start[bar_joint])

    def _solver_slots(self) -> list[tuple[str, wp.array, int]]:
        n, slots = self.num_envs, []
        for name in ("joint_q", "joint_qd", "body_q", "body_qd"):
            array = getattr(self.state, name)
            slots.append((f"state.{name}", array, array.shape[0] // n))
        # the solver's warm start, and the velocity terms that MuJoCo Warp carries into the next step
        for name in ("qacc_warmstart", "cvel", "cdof_dot"):
            array = getattr(self.solver.mjw_data, name)
            if array.shape[0] != n:
                raise RuntimeError(f"MuJoCo Warp's {name} holds {array.shape[0]} worlds, expected {n}")
            slots.append((f"solver.{name}", array, array.size // n))
        return slots

    def _contact_slots(self) -> list[tuple[str, wp.array]]:
        return []  # MuJoCo finds the contacts anew every step; its warm start is per world (a solver slot)

    def _cold_contacts(self, mask: wp.array) -> None:
        pass  # nothing of a contact outlives its step but the per-world warm start, restored with the world

    def _substep(self) -> None:
        p = self.params
        with self._phase("drivers"):
            wp.launch(kernels.drive_joints, dim=self.num_envs, inputs=[
                self.increment, 45.0, -40.0, 0.0, p.dt, self._coords_per_world, self._dofs_per_world,
                self._base_coord, self._base_dof, self._driver_coord, self._driver_dof, self._driver_position,
                self.layout.bodies_per_world, self.layout.bar_body, self.bar_force],
                outputs=[self.command, self.state.joint_q, self.state.joint_qd, self.state.body_f])
        with self._phase("solver"):
            self.solver.step(self.state, self.state, self.control, None, p.dt)

    def _accumulate_contacts(self) -> None:
        data = self.solver.mjw_data
        contact = data.contact
        wp.launch(kernels.accumulate_solver_contacts, dim=contact.dist.shape[0], inputs=[
            data.nacon, contact.geom, contact.dist, contact.pos, contact.worldid,
            self.solver.mjc_geom_to_newton_shape, self._shape_role, self.params.contact_tolerance * MM],
            outputs=[self._contact_sum, self._contact_count])

    def place_bar(self, position_mm: np.ndarray, yaw_deg: np.ndarray) -> None:
        position = np.asarray(position_mm, dtype=np.float32).reshape(self.num_envs, 3) * MM
        half_yaw = np.radians(np.asarray(yaw_deg, dtype=np.float32).reshape(self.num_envs)) / 2.0
        rotation = np.stack([np.zeros_like(half_yaw), np.zeros_like(half_yaw), np.sin(half_yaw), np.cos(half_yaw)],
                            axis=-1)
        q, qd = self.state.joint_q.numpy(), self.state.joint_qd.numpy()
        coords = np.arange(self.num_envs)[:, None] * self._coords_per_world + self._bar_coord + np.arange(7)
        q[coords] = np.concatenate([position, rotation], axis=-1)
        dofs = np.arange(self.num_envs)[:, None] * self._dofs_per_world + self._bar_dof + np.arange(6)
        qd[dofs] = 0.0
        self.state.joint_q.assign(q)
        self.state.joint_qd.assign(qd)
        poses = self.state.body_q.numpy()
        bars = np.arange(self.num_envs) * self.layout.bodies_per_world + self.layout.bar_body
        poses[bars] = np.concatenate([position, rotation], axis=-1)
        self.state.body_q.assign(poses)

    def contact_penetration(self) -> dict[str, np.ndarray]:
        data = self.solver.mjw_data
        n = int(data.nacon.numpy()[0])
        geoms, dist = data.contact.geom.numpy()[:n], data.contact.dist.numpy()[:n]
        world = data.contact.worldid.numpy()[:n]
        shapes = self.solver.mjc_geom_to_newton_shape.numpy()[world[:, None], geoms]
        role = np.where(shapes >= 0, self._shape_role.numpy()[np.maximum(shapes, 0)], -1)
        return deepest_penetration(self.num_envs, world, role[:, 0], role[:, 1], dist / MM)
