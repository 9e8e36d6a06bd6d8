"""Warp kernels of the RodManipulator environment: the drivers, the measurements, the contact label, the angle.

Newton (``SolverVBD`` and its ``CollisionPipeline``) integrates the fingers, the bar and their contacts; these kernels
do what the environment adds around it (see ``docs/envs/rod_manipulator.md``):

- :func:`begin_action` and :func:`drive_fingers`: the reference's linear command ramp and the kinematic drivers (base
  height, imposed mid and tip frame orientations), plus the external body forces (finger-weight compensation, test
  loads), every substep; :func:`drive_joints` does the same for the MuJoCo engine, through joint coordinates;
- :func:`measure_markers`: the effector, sensor and bar marker points in millimetres, the sensor-to-bar distances of
  the reward and the orientation error of the imposed frames;
- :func:`accumulate_finger_contacts` (Newton's contacts) or :func:`accumulate_solver_contacts` (MuJoCo's) and
  :func:`label_contact_configuration`: the contact-configuration node from the simulated finger-bar contacts;
- :func:`accumulate_bar_angle`: the cumulative in-plane bar rotation (the observation's tot_ang);
- :func:`check_divergence`, :func:`write_observation` and :func:`copy_world_blocks` (snapshots and partial resets).

Conventions: one thread per world (``world = wp.tid()``) unless stated; bodies, joints and solver slots of world w
occupy the contiguous block ``[w * block, (w + 1) * block)`` of Newton's flat arrays. Newton works in metres; the
arrays these kernels publish are in millimetres and degrees (the environment's units).

Loop-carried kernel variables are declared as ``float(0.0)`` / ``int(0)``: Warp treats a bare literal as a constant
that a dynamic loop may not reassign (hence the file-wide UP018 exemption).
"""

# ruff: noqa: UP018

from __future__ import annotations

from typing import Any

import warp as wp

__all__ = [
    "accumulate_bar_angle",
    "accumulate_finger_contacts",
    "begin_action",
    "check_divergence",
    "copy_world_blocks",
    "drive_fingers",
    "drive_joints",
    "accumulate_solver_contacts",
    "label_contact_configuration",
    "mask_to_bool",
    "measure_markers",
    "write_observation",
]

NUM_CHANNELS = wp.constant(9)
"""Command channels: finger f's tip roll, tip pitch, mid roll, mid pitch at 4 f + 0..3, then the shared base z."""
MM_PER_M = wp.constant(1000.0)
DEG_PER_RAD = wp.constant(57.29577951308232)


# ---------------------------------------------------------------------------------------------------------------------
# Drivers
# ---------------------------------------------------------------------------------------------------------------------


@wp.kernel
def begin_action(
    target: wp.array2d[float],
    command: wp.array2d[float],
    num_substeps: int,
    max_angle_increment: float,
    max_height_increment: float,
    increment: wp.array2d[float],
):
    """Per-substep increments of one action: (target - command) / num_substeps, computed once from the command at
    the start of the action and clipped per channel (angles [deg], base height [mm]), as the reference's animation.
    Launched over (num_worlds, 9)."""
    world, channel = wp.tid()
    step = (target[world, channel] - command[world, channel]) / float(num_substeps)
    bound = wp.where(channel == NUM_CHANNELS - 1, max_height_increment, max_angle_increment)
    increment[world, channel] = wp.clamp(step, -bound, bound)


@wp.func
def frame_rotation(roll_deg: float, pitch_deg: float):
    """The reference's control-frame orientation Ry(pitch) Rx(roll) (angles in degrees)."""
    pitch = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), pitch_deg / DEG_PER_RAD)
    roll = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), roll_deg / DEG_PER_RAD)
    return pitch * roll


@wp.kernel
def drive_fingers(
    increment: wp.array2d[float],
    max_angle: float,
    min_height: float,
    max_height: float,
    finger_x: wp.array[float],
    base_centre_z: float,
    mid_frame_z: float,
    tip_frame_z: float,
    rest_rotation: wp.quat,
    bodies_per_world: int,
    base_body: wp.array[int],
    mid_driver: wp.array[int],
    tip_driver: wp.array[int],
    bar_body: int,
    body_mass: wp.array[float],
    weight_compensation: wp.array[float],
    gravity: float,
    bar_force: wp.array[wp.vec3],
    command: wp.array2d[float],
    body_q: wp.array[wp.transform],
    body_q_next: wp.array[wp.transform],
    body_f: wp.array[wp.spatial_vector],
):
    """One substep of the drivers of one world, before Newton's solve.

    Adds the action's increment to the commands (the angles clipped to +-max_angle [deg], the base height to
    [min_height, max_height] [mm]), then writes the kinematic poses [m]: each base body at its finger's axis and the
    base height, each mid / tip driver at its fixed frame position with the orientation Ry(pitch) Rx(roll) of the
    command (the tip's angles are added to the mid's: the reference's additive Euler angles). Finally it rewrites every
    body force of the world (Newton adds gravity itself): ``weight_compensation[b] * m_b * g`` upward (1 on the finger
    segments unless their weight is simulated) and ``bar_force`` on the bar centre (a test load, [N], world frame).
    """
    world = wp.tid()
    for channel in range(NUM_CHANNELS):
        value = command[world, channel] + increment[world, channel]
        if channel == NUM_CHANNELS - 1:
            value = wp.clamp(value, min_height, max_height)
        else:
            value = wp.clamp(value, -max_angle, max_angle)
        command[world, channel] = value
    base_z = command[world, NUM_CHANNELS - 1] / MM_PER_M + base_centre_z
    first = world * bodies_per_world
    for finger in range(2):
        x = finger_x[finger]
        c = 4 * finger
        mid = frame_rotation(command[world, c + 2], command[world, c + 3])
        tip = frame_rotation(command[world, c + 0] + command[world, c + 2],
                             command[world, c + 1] + command[world, c + 3])
        poses = wp.vec3i(first + base_body[finger], first + mid_driver[finger], first + tip_driver[finger])
        base_pose = wp.transform(wp.vec3(x, 0.0, base_z), rest_rotation)
        mid_pose = wp.transform(wp.vec3(x, 0.0, mid_frame_z), mid)
        tip_pose = wp.transform(wp.vec3(x, 0.0, tip_frame_z), tip)
        body_q[poses[0]] = base_pose
        body_q_next[poses[0]] = base_pose
        if mid_driver[finger] >= 0:
            body_q[poses[1]] = mid_pose
            body_q_next[poses[1]] = mid_pose
        if tip_driver[finger] >= 0:
            body_q[poses[2]] = tip_pose
            body_q_next[poses[2]] = tip_pose
    for local in range(bodies_per_world):
        body = first + local
        lift = weight_compensation[local] * body_mass[body] * gravity
        body_f[body] = wp.spatial_vector(wp.vec3(0.0, 0.0, lift), wp.vec3(0.0))
    body_f[first + bar_body] = wp.spatial_vector(bar_force[world], wp.vec3(0.0))


Command = wp.types.vector(length=9, dtype=wp.float32)
"""One world's nine command channels, as a value."""


@wp.func
def commanded_frame(command: Command, frame: int):
    """The imposed orientation of frame ``frame`` (0 mid 0, 1 tip 0, 2 mid 1, 3 tip 1) under ``command``: the tip's
    angles are added to the mid's (the reference's additive Euler angles)."""
    c = 4 * (frame // 2)
    roll = command[c + 2]
    pitch = command[c + 3]
    if frame % 2 == 1:
        roll = roll + command[c + 0]
        pitch = pitch + command[c + 1]
    return frame_rotation(roll, pitch)


@wp.func
def rotation_rate(q0: wp.quat, q1: wp.quat, dt: float):
    """The constant world angular velocity [rad/s] that turns q0 into q1 in dt (q1 = exp(w dt) q0)."""
    d = q1 * wp.quat_inverse(q0)
    if d[3] < 0.0:
        d = wp.quat(-d[0], -d[1], -d[2], -d[3])
    v = wp.vec3(d[0], d[1], d[2])
    s = wp.length(v)
    rate = v * (2.0 / dt)
    if s > 1.0e-12:
        rate = v * (2.0 * wp.atan2(s, d[3]) / (s * dt))
    return rate


@wp.kernel
def drive_joints(
    increment: wp.array2d[float],
    max_angle: float,
    min_height: float,
    max_height: float,
    dt: float,
    coords_per_world: int,
    dofs_per_world: int,
    base_coord: wp.array[int],
    base_dof: wp.array[int],
    driver_coord: wp.array[int],
    driver_dof: wp.array[int],
    driver_position: wp.array[wp.vec3],
    bodies_per_world: int,
    bar_body: int,
    bar_force: wp.array[wp.vec3],
    command: wp.array2d[float],
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    body_f: wp.array[wp.spatial_vector],
):
    """One solver step of the drivers of one world, for the MuJoCo engine (kinematic joints).

    The commands advance by the action's increment, clipped as :func:`drive_fingers` does. Each finger's base
    (a prismatic z joint) and each mid / tip driver (a free joint) is set to the old command's coordinates with
    the velocity that reaches the new command at the end of the step [m, rad, m/s, rad/s]. ``bar_force`` [N] is
    written as the bar's external force."""
    world = wp.tid()
    old = Command()
    new = Command()
    for channel in range(NUM_CHANNELS):
        old[channel] = command[world, channel]
        value = old[channel] + increment[world, channel]
        if channel == NUM_CHANNELS - 1:
            value = wp.clamp(value, min_height, max_height)
        else:
            value = wp.clamp(value, -max_angle, max_angle)
        new[channel] = value
        command[world, channel] = value
    height = NUM_CHANNELS - 1
    for finger in range(2):
        joint_q[world * coords_per_world + base_coord[finger]] = old[height] / MM_PER_M
        joint_qd[world * dofs_per_world + base_dof[finger]] = (new[height] - old[height]) / (MM_PER_M * dt)
    for frame in range(driver_coord.shape[0]):
        q0 = commanded_frame(old, frame)
        rate = rotation_rate(q0, commanded_frame(new, frame), dt)
        coord = world * coords_per_world + driver_coord[frame]
        dof = world * dofs_per_world + driver_dof[frame]
        position = driver_position[frame]
        for k in range(3):
            joint_q[coord + k] = position[k]
            joint_qd[dof + k] = 0.0
            joint_qd[dof + 3 + k] = rate[k]
        for k in range(4):
            joint_q[coord + 3 + k] = q0[k]
    body_f[world * bodies_per_world + bar_body] = wp.spatial_vector(bar_force[world], wp.vec3(0.0))


# ---------------------------------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------------------------------


@wp.func
def point_segment_distance(p: wp.vec3, a: wp.vec3, b: wp.vec3):
    """Distance from point p to the segment a-b."""
    ab = b - a
    length2 = wp.dot(ab, ab)
    t = float(0.0)
    if length2 > 0.0:
        t = wp.clamp(wp.dot(p - a, ab) / length2, 0.0, 1.0)
    return wp.length(p - (a + t * ab))


@wp.func
def rotation_angle_deg(q: wp.quat):
    """Angle of the rotation q [deg] in [0, 180] (atan2 keeps small angles accurate in float32, unlike acos)."""
    return 2.0 * wp.atan2(wp.length(wp.vec3(q[0], q[1], q[2])), wp.abs(q[3])) * DEG_PER_RAD


@wp.kernel
def measure_markers(
    body_q: wp.array[wp.transform],
    bodies_per_world: int,
    effector_body: wp.array[int],
    effector_offset: wp.array[wp.vec3],
    sensor_body: wp.array[int],
    sensor_offset: wp.array[wp.vec3],
    bar_body: int,
    bar_half_length: float,
    frame_body: wp.array[int],
    frame_driver: wp.array[int],
    rest_rotation: wp.quat,
    command: wp.array2d[float],
    effectors: wp.array2d[wp.vec3],
    sensors: wp.array2d[wp.vec3],
    bar_markers: wp.array2d[wp.vec3],
    sensor_distance: wp.array2d[float],
    frame_error: wp.array2d[float],
):
    """Marker points of one world in millimetres.

    ``effectors`` [6]: the three axis points of finger 0 then finger 1 (body-local offsets [m] on their bodies);
    ``sensors`` [8]: the four surface sensors of each finger; ``bar_markers`` [3]: the bar ends A (local -x), the
    centre and B (+x); ``sensor_distance`` [2]: per finger, the smallest distance from its sensors to the segment AB
    [mm]; ``frame_error`` [4]: the angle between each imposed frame's body and its commanded orientation (mid 0, tip 0,
    mid 1, tip 1) [deg], i.e. how well the orientation is imposed (0 where the frame has no driver).
    """
    world = wp.tid()
    first = world * bodies_per_world
    for i in range(effector_body.shape[0]):
        effectors[world, i] = wp.transform_point(body_q[first + effector_body[i]], effector_offset[i]) * MM_PER_M
    bar = body_q[first + bar_body]
    a = wp.transform_point(bar, wp.vec3(-bar_half_length, 0.0, 0.0)) * MM_PER_M
    b = wp.transform_point(bar, wp.vec3(bar_half_length, 0.0, 0.0)) * MM_PER_M
    bar_markers[world, 0] = a
    bar_markers[world, 1] = wp.transform_get_translation(bar) * MM_PER_M
    bar_markers[world, 2] = b
    per_finger = sensor_body.shape[0] // 2
    for finger in range(2):
        nearest = float(1.0e30)
        for k in range(per_finger):
            i = finger * per_finger + k
            point = wp.transform_point(body_q[first + sensor_body[i]], sensor_offset[i]) * MM_PER_M
            sensors[world, i] = point
            nearest = wp.min(nearest, point_segment_distance(point, a, b))
        sensor_distance[world, finger] = nearest
    commands = Command()
    for channel in range(NUM_CHANNELS):
        commands[channel] = command[world, channel]
    for i in range(frame_body.shape[0]):
        error = float(0.0)
        if frame_driver[i] >= 0:
            actual = wp.transform_get_rotation(body_q[first + frame_body[i]]) * wp.quat_inverse(rest_rotation)
            error = rotation_angle_deg(wp.quat_inverse(commanded_frame(commands, i)) * actual)
        frame_error[world, i] = error


@wp.kernel
def accumulate_bar_angle(
    bar_markers: wp.array2d[wp.vec3],
    reset: int,
    bar_normal: wp.array[wp.vec3d],
    bar_angle: wp.array[wp.float64],
):
    """The reference's tot_ang (degrees) of one world, in double precision as the reference's numpy.

    n = (B - A) / |B - A| x z (not renormalised: a tilted bar shortens it, as in the reference); the increment is
    arccos(n_prev . n) with the sign of (n x n_prev) . z, so the angle grows for a clockwise turn seen from +z. With
    ``reset`` = 1 only n is stored (the angle is left as it is).
    """
    world = wp.tid()
    a = bar_markers[world, 0]
    b = bar_markers[world, 2]
    axis = wp.vec3d(wp.float64(b[0] - a[0]), wp.float64(b[1] - a[1]), wp.float64(b[2] - a[2]))
    length = wp.length(axis)
    normal = wp.vec3d(0.0, 0.0, 0.0)
    if length > wp.float64(0.0):
        normal = wp.cross(axis / length, wp.vec3d(0.0, 0.0, 1.0))
    if reset == 0:
        previous = bar_normal[world]
        cosine = wp.clamp(wp.dot(previous, normal), wp.float64(-1.0), wp.float64(1.0))
        turn = wp.cross(normal, previous)[2]
        sign = wp.where(turn > wp.float64(0.0), wp.float64(1.0), wp.where(turn < wp.float64(0.0), wp.float64(-1.0),
                                                                            wp.float64(0.0)))
        bar_angle[world] = bar_angle[world] + sign * wp.acos(cosine) * wp.float64(DEG_PER_RAD)
    bar_normal[world] = normal


# ---------------------------------------------------------------------------------------------------------------------
# Contact configuration
# ---------------------------------------------------------------------------------------------------------------------


@wp.func
def finger_touching_bar(role0: int, role1: int):
    """The finger (0, 1) of a finger-bar pair of shape roles (0, 1 fingers, 2 the bar), else -1."""
    finger = int(-1)
    if role0 == 2 and (role1 == 0 or role1 == 1):
        finger = role1
    if role1 == 2 and (role0 == 0 or role0 == 1):
        finger = role0
    return finger


@wp.kernel
def accumulate_finger_contacts(
    contact_count: wp.array[wp.int32],
    contact_shape0: wp.array[wp.int32],
    contact_shape1: wp.array[wp.int32],
    contact_point0: wp.array[wp.vec3],
    contact_point1: wp.array[wp.vec3],
    contact_normal: wp.array[wp.vec3],
    contact_margin0: wp.array[float],
    contact_margin1: wp.array[float],
    shape_body: wp.array[wp.int32],
    shape_world: wp.array[wp.int32],
    shape_role: wp.array[wp.int32],
    shape_margin: float,
    active_gap: float,
    body_q: wp.array[wp.transform],
    point_sum: wp.array2d[wp.vec3],
    point_count: wp.array2d[wp.int32],
):
    """Adds every active finger-bar contact of Newton's contact buffer to its world's per-finger sums.

    One thread per contact slot. A contact is active when the surfaces, each offset by its shape margin, are at most
    ``active_gap`` apart [m] (Newton also reports speculative contacts up to its detection gap). The point added is
    the contact point on the finger's surface [mm]. ``shape_role``: 0 or 1 for finger 0 / 1, 2 for the bar, -1 else.
    """
    i = wp.tid()
    if i >= contact_count[0]:
        return
    shape0 = contact_shape0[i]
    shape1 = contact_shape1[i]
    role0 = shape_role[shape0]
    role1 = shape_role[shape1]
    finger = finger_touching_bar(role0, role1)
    if finger < 0:
        return
    p0 = wp.transform_point(body_q[shape_body[shape0]], contact_point0[i])
    p1 = wp.transform_point(body_q[shape_body[shape1]], contact_point1[i])
    normal = contact_normal[i]  # from shape 0 to shape 1
    gap = wp.dot(p1 - p0, normal) - contact_margin0[i] - contact_margin1[i]
    if gap > active_gap:
        return
    surface = p0 + normal * (contact_margin0[i] - shape_margin)
    if role1 == finger:
        surface = p1 - normal * (contact_margin1[i] - shape_margin)
    world = shape_world[shape0]
    wp.atomic_add(point_sum, world, finger, surface * MM_PER_M)
    wp.atomic_add(point_count, world, finger, 1)


@wp.kernel
def accumulate_solver_contacts(
    contact_count: wp.array[wp.int32],
    contact_geom: wp.array[wp.vec2i],
    contact_dist: wp.array[float],
    contact_pos: wp.array[wp.vec3],
    contact_world: wp.array[wp.int32],
    geom_shape: wp.array2d[wp.int32],
    shape_role: wp.array[wp.int32],
    active_gap: float,
    point_sum: wp.array2d[wp.vec3],
    point_count: wp.array2d[wp.int32],
):
    """Adds every active finger-bar contact of MuJoCo's contact list to its world's per-finger sums: one thread per
    contact slot; active when the collision surfaces are at most ``active_gap`` apart [m]; the point added is the
    contact's midpoint [mm]. ``geom_shape`` maps (world, MuJoCo geom) to the Newton shape (-1: none)."""
    i = wp.tid()
    if i >= contact_count[0]:
        return
    if contact_dist[i] > active_gap:
        return
    world = contact_world[i]
    geoms = contact_geom[i]
    role0 = int(-1)
    role1 = int(-1)
    shape0 = geom_shape[world, geoms[0]]
    shape1 = geom_shape[world, geoms[1]]
    if shape0 >= 0:
        role0 = shape_role[shape0]
    if shape1 >= 0:
        role1 = shape_role[shape1]
    finger = finger_touching_bar(role0, role1)
    if finger < 0:
        return
    wp.atomic_add(point_sum, world, finger, contact_pos[i] * MM_PER_M)
    wp.atomic_add(point_count, world, finger, 1)


@wp.kernel
def label_contact_configuration(
    point_sum: wp.array2d[wp.vec3],
    point_count: wp.array2d[wp.int32],
    bar_markers: wp.array2d[wp.vec3],
    min_lateral: float,
    max_lateral: float,
    max_vertical: float,
    centroid: wp.array2d[wp.vec3],
    label: wp.array[wp.int32],
):
    """The reference's contact-configuration node (0-4) of one world from its finger-bar contact centroids.

    With G, D the bar ends of smaller and larger x, v = (D - G) / |D - G|, n = z x v and O the bar centre, finger f's
    centroid c_f gives side_f = (c_f - O) . n, dz_f = |(c_f - O) . z| and along_f = (c_f - G) . v. Both fingers must
    touch with min_lateral < |side_f| < max_lateral and dz_f < max_vertical [mm]; then 1 (side_0 >= 0 > side_1,
    along_0 <= along_1: cross, finger 1 on top), 2 (same sides, along_0 > along_1), 3 (side_0 < 0 <= side_1,
    along_0 <= along_1), 4 (same, along_0 > along_1), otherwise 0. Clears the sums for the next call.
    """
    world = wp.tid()
    a = bar_markers[world, 0]
    b = bar_markers[world, 2]
    g = a
    d = b
    if b[0] < a[0]:
        g = b
        d = a
    v = wp.normalize(d - g)
    n = wp.cross(wp.vec3(0.0, 0.0, 1.0), v)
    origin = bar_markers[world, 1]
    valid = int(1)
    side = wp.vec2(0.0)
    along = wp.vec2(0.0)
    for finger in range(2):
        count = point_count[world, finger]
        c = wp.vec3(0.0)
        if count > 0:
            c = point_sum[world, finger] / float(count)
        else:
            valid = 0
        centroid[world, finger] = c
        offset = c - origin
        side[finger] = wp.dot(offset, n)
        lateral = wp.abs(side[finger])
        vertical = wp.abs(offset[2])
        along[finger] = wp.dot(c - g, v)
        if not (lateral > min_lateral and lateral < max_lateral and vertical < max_vertical):
            valid = 0
        point_sum[world, finger] = wp.vec3(0.0)
        point_count[world, finger] = 0
    node = int(0)
    if valid == 1:
        crossed = along[0] <= along[1]
        if side[0] >= 0.0 and side[1] < 0.0:
            node = wp.where(crossed, 1, 2)
        elif side[0] < 0.0 and side[1] >= 0.0:
            node = wp.where(crossed, 3, 4)
    label[world] = node


# ---------------------------------------------------------------------------------------------------------------------
# Health, observation, slots
# ---------------------------------------------------------------------------------------------------------------------


@wp.kernel
def check_divergence(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    bodies_per_world: int,
    max_distance: float,
    max_speed: float,
    bar_body: int,
    min_bar_z: float,
    diverged: wp.array[wp.int32],
):
    """Flags a world (``diverged`` = 1, sticky until a reset) whose body poses or velocities are not finite, whose
    bodies left the box |x| <= max_distance [m] or move faster than max_speed [m/s], or whose bar centre sank below
    min_bar_z [m] (pushed through the floor: no resting pose of the bar has its centre that low)."""
    world = wp.tid()
    bad = int(0)
    for local in range(bodies_per_world):
        body = world * bodies_per_world + local
        position = wp.transform_get_translation(body_q[body])
        rotation = wp.transform_get_rotation(body_q[body])
        velocity = wp.spatial_top(body_qd[body])
        spin = wp.spatial_bottom(body_qd[body])
        finite = wp.isfinite(position) and wp.isfinite(rotation) and wp.isfinite(velocity) and wp.isfinite(spin)
        if not finite:
            bad = 1
        elif wp.max(wp.abs(position)) > max_distance or wp.length(velocity) > max_speed:
            bad = 1
        elif local == bar_body and position[2] < min_bar_z:
            bad = 1
    if bad == 1:
        diverged[world] = 1


@wp.kernel
def write_observation(
    effectors: wp.array2d[wp.vec3],
    bar_markers: wp.array2d[wp.vec3],
    bar_angle: wp.array[wp.float64],
    goal: wp.array[float],
    xy_scale: float,
    z_scale: float,
    observation: wp.array2d[float],
):
    """The 23 observation entries of one world: the six effector points and the bar centre as (x / xy_scale,
    y / xy_scale, z / z_scale) [mm], then the cumulative bar angle and the goal [deg], unscaled."""
    world = wp.tid()
    for i in range(7):
        p = bar_markers[world, 1]
        if i < 6:
            p = effectors[world, i]
        observation[world, 3 * i + 0] = p[0] / xy_scale
        observation[world, 3 * i + 1] = p[1] / xy_scale
        observation[world, 3 * i + 2] = p[2] / z_scale
    observation[world, 21] = float(bar_angle[world])
    observation[world, 22] = goal[world]


@wp.kernel
def mask_to_bool(mask: wp.array[wp.int32], worlds: wp.array[wp.bool]):
    """Newton's per-world reset mask (bool, one entry per world plus a last one for global shapes, left False)."""
    world = wp.tid()
    worlds[world] = mask[world] != 0


@wp.kernel
def copy_world_blocks(src: wp.array(dtype=Any), dst: wp.array(dtype=Any), mask: wp.array[wp.int32], block: int):
    """dst[w * block + i] = src[w * block + i] for the worlds with mask[w] != 0. Launched over (num_worlds, block) on
    flattened arrays: a snapshot, a restore or a partial reset of whole worlds, bit for bit."""
    world, i = wp.tid()
    if mask[world] != 0:
        dst[world * block + i] = src[world * block + i]
