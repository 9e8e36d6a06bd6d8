"""Warp kernels of the CartStemContact simulator (the authors' V2 scene, planar x-z).

The beam is described by generalised coordinates q = (b, theta_0 .. theta_{n-1}): b is the base (node 0) x [cm] and
theta_l the angle of segment l from +z [rad]. Node k sits at p_k = (b, 0) + ds sum_{l<k} (sin theta_l, cos theta_l),
so the beam is inextensible by construction and the clamp is theta_{-1} = 0. The elastic energy is quadratic in q with a
constant tridiagonal Hessian K (see ``sim.py``), so every substep is one relaxation q_free = q + c K^-1 (f(q) - K q)
followed by a hard frictionless contact projection in the metric A = K / c.

One thread integrates one environment over all substeps of an action: a single launch per action keeps the launch
overhead out of the single-env CPU path. Per-env scratch arrays use an ``[element, env]`` layout so that neighbouring
threads touch neighbouring addresses on the GPU.

Loop-carried kernel variables are declared as ``float(0.0)`` / ``int(0)``: Warp treats a bare literal as a constant
that a dynamic loop may not reassign (hence the file-wide UP018 exemption).
"""

# ruff: noqa: UP018

from __future__ import annotations

import warp as wp

__all__ = [
    "compute_tip_sensitivity",
    "copy_env_slots",
    "integrate_actions",
    "reset_envs",
]

INV_SQRT2 = wp.constant(0.70710678118654752)
LARGE_GAP = wp.constant(1.0e30)
NO_CONTACT_LABEL = wp.constant(1)


# ---------------------------------------------------------------------------------------------------------------------
# Geometry: segment against a diamond (a square rotated 45 degrees)
# ---------------------------------------------------------------------------------------------------------------------


@wp.func
def square_sdf(u: float, v: float, half_side: float):
    """Exact signed distance of the axis-aligned square |u|, |v| <= half_side and its gradient (gu, gv)."""
    su = wp.where(u >= 0.0, 1.0, -1.0)
    sv = wp.where(v >= 0.0, 1.0, -1.0)
    qu = wp.abs(u) - half_side
    qv = wp.abs(v) - half_side
    if qu > 0.0 or qv > 0.0:
        ou = wp.max(qu, 0.0)
        ov = wp.max(qv, 0.0)
        distance = wp.sqrt(ou * ou + ov * ov)
        return distance, su * ou / distance, sv * ov / distance
    if qu > qv:
        return qu, su, 0.0
    return qv, 0.0, sv


@wp.func
def clamped_ratio(numerator: float, denominator: float):
    """numerator / denominator clamped to [0, 1]; 0 for a zero denominator (that candidate is the endpoint t = 0)."""
    if denominator == 0.0:
        return 0.0
    return wp.clamp(numerator / denominator, 0.0, 1.0)


@wp.func
def keep_lower_sdf(au: float, av: float, du: float, dv: float, half_side: float, t: float, best: float, best_t: float):
    """Evaluates the square SDF at segment parameter t and keeps the lower of it and the current best."""
    value, gu, gv = square_sdf(au + t * du, av + t * dv, half_side)
    if value < best:
        return value, t
    return best, best_t


@wp.func
def segment_diamond_distance(a: wp.vec2, b: wp.vec2, centre: wp.vec2, half_side: float):
    """Minimum signed distance from segment a-b to a diamond, its segment parameter t and the world contact normal.

    In the diamond frame (u, v) = rotation by 45 degrees the diamond is an axis-aligned square. The SDF along a segment
    is convex; its minimum lies at an endpoint, at the projection of a square corner (outside) or where two edge-plane
    functions of max(|u|, |v|) - half_side cross (inside): u = 0, v = 0, u = v, u = -v. The exact SDF is evaluated
    at each candidate, so the minimum is exact. The normal is the SDF gradient at the minimiser (pointing out).
    """
    ax = a[0] - centre[0]
    az = a[1] - centre[1]
    bx = b[0] - centre[0]
    bz = b[1] - centre[1]
    au = (ax + az) * INV_SQRT2
    av = (az - ax) * INV_SQRT2
    du = (bx + bz) * INV_SQRT2 - au
    dv = (bz - bx) * INV_SQRT2 - av
    length_sq = du * du + dv * dv
    best, g0u, g0v = square_sdf(au, av, half_side)
    best_t = float(0.0)
    best, best_t = keep_lower_sdf(au, av, du, dv, half_side, 1.0, best, best_t)
    h = half_side
    best, best_t = keep_lower_sdf(
        au, av, du, dv, h, clamped_ratio((h - au) * du + (h - av) * dv, length_sq), best, best_t
    )
    best, best_t = keep_lower_sdf(
        au, av, du, dv, h, clamped_ratio((h - au) * du + (-h - av) * dv, length_sq), best, best_t
    )
    best, best_t = keep_lower_sdf(
        au, av, du, dv, h, clamped_ratio((-h - au) * du + (h - av) * dv, length_sq), best, best_t
    )
    best, best_t = keep_lower_sdf(
        au, av, du, dv, h, clamped_ratio((-h - au) * du + (-h - av) * dv, length_sq), best, best_t
    )
    best, best_t = keep_lower_sdf(au, av, du, dv, h, clamped_ratio(-au, du), best, best_t)
    best, best_t = keep_lower_sdf(au, av, du, dv, h, clamped_ratio(-av, dv), best, best_t)
    best, best_t = keep_lower_sdf(au, av, du, dv, h, clamped_ratio(av - au, du - dv), best, best_t)
    best, best_t = keep_lower_sdf(au, av, du, dv, h, clamped_ratio(-(au + av), du + dv), best, best_t)
    value, gu, gv = square_sdf(au + best_t * du, av + best_t * dv, half_side)
    normal = wp.vec2((gu - gv) * INV_SQRT2, (gu + gv) * INV_SQRT2)
    return value, best_t, normal


@wp.func
def point_segment_distance(p: wp.vec2, a: wp.vec2, b: wp.vec2):
    """Euclidean distance from point p to segment a-b (the broad phase)."""
    d = b - a
    length_sq = wp.dot(d, d)
    t = float(0.0)
    if length_sq > 0.0:
        t = wp.clamp(wp.dot(p - a, d) / length_sq, 0.0, 1.0)
    return wp.length(p - (a + t * d))


# ---------------------------------------------------------------------------------------------------------------------
# Beam helpers
# ---------------------------------------------------------------------------------------------------------------------


@wp.func
def solve_stiffness(
    x: wp.array2d(dtype=float),
    row: int,
    env: int,
    num_segments: int,
    thomas_factor: wp.array(dtype=float),
    thomas_inv_pivot: wp.array(dtype=float),
    off_diagonal: float,
):
    """Overwrites x[row .. row + n - 1, env] with K_tt^-1 x (Thomas algorithm on the pre-factored tridiagonal K_tt)."""
    previous = x[row, env]
    for l in range(1, num_segments):
        previous = x[row + l, env] - thomas_factor[l] * previous
        x[row + l, env] = previous
    following = x[row + num_segments - 1, env] * thomas_inv_pivot[num_segments - 1]
    x[row + num_segments - 1, env] = following
    for r in range(num_segments - 1):
        l = num_segments - 2 - r
        following = (x[row + l, env] - off_diagonal * following) * thomas_inv_pivot[l]
        x[row + l, env] = following


@wp.func
def copy_state_to_work(env: int, theta: wp.array2d(dtype=float), work: wp.array2d(dtype=float), num_segments: int):
    """Copies theta[env, :] (state layout [N, n]) into work[:, env] (scratch layout [n, N])."""
    for l in range(num_segments):
        work[l, env] = theta[env, l]


@wp.func
def write_nodes(
    env: int,
    base: float,
    work: wp.array2d(dtype=float),
    num_segments: int,
    segment_length: float,
    nodes: wp.array2d(dtype=wp.vec2),
):
    """Fills nodes[env, :] from the base x and the segment angles."""
    p = wp.vec2(base, 0.0)
    nodes[env, 0] = p
    for l in range(num_segments):
        p = p + segment_length * wp.vec2(wp.sin(work[l, env]), wp.cos(work[l, env]))
        nodes[env, l + 1] = p


@wp.func
def detect_contacts(
    env: int,
    base: float,
    work: wp.array2d(dtype=float),
    num_segments: int,
    segment_length: float,
    obstacle_x: wp.array2d(dtype=float),
    obstacle_z: float,
    half_side: float,
    half_diagonal: float,
    proximity: float,
    alarm_distance: float,
    max_contacts_per_obstacle: int,
    sin_theta: wp.array2d(dtype=float),
    cos_theta: wp.array2d(dtype=float),
    contact_segment: wp.array2d(dtype=int),
    contact_t: wp.array2d(dtype=float),
    contact_normal: wp.array2d(dtype=wp.vec2),
    contact_gap: wp.array2d(dtype=float),
    contact_obstacle: wp.array2d(dtype=int),
):
    """Finds the contact candidates of one env and returns (count, smallest gap).

    gap = SDF(beam axis) - proximity, proximity = contact radius + contact distance. A segment's minimiser is kept
    when it is a local minimum of the SDF along the beam (an interior point, or a node that the previous segment also
    has as its minimiser) and its SDF is below the alarm distance: one constraint per touching region, none twice.
    Each obstacle keeps its ``max_contacts_per_obstacle`` smallest gaps. Also fills sin/cos of theta (used by J).
    """
    count = int(0)
    smallest_gap = float(LARGE_GAP)
    for l in range(num_segments):
        sin_theta[l, env] = wp.sin(work[l, env])
        cos_theta[l, env] = wp.cos(work[l, env])
    for obstacle in range(2):
        centre = wp.vec2(obstacle_x[env, obstacle], obstacle_z)
        first_slot = count
        region_count = int(0)
        previous_sdf = float(LARGE_GAP)
        p = wp.vec2(base, 0.0)
        for l in range(num_segments):
            q = p + segment_length * wp.vec2(sin_theta[l, env], cos_theta[l, env])
            segment_sdf = float(LARGE_GAP)
            t = float(0.0)
            normal = wp.vec2(0.0, 0.0)
            if point_segment_distance(centre, p, q) <= half_diagonal + alarm_distance:
                segment_sdf, t, normal = segment_diamond_distance(p, q, centre, half_side)
            accept = segment_sdf < alarm_distance
            if t >= 1.0 and l < num_segments - 1:
                accept = False  # the next segment sees this node at t = 0
            if t <= 0.0 and l > 0 and previous_sdf < segment_sdf:
                accept = False  # the node is not a local minimum: the previous segment is closer
            if accept:
                gap = segment_sdf - proximity
                slot = first_slot + region_count
                if region_count < max_contacts_per_obstacle:
                    region_count += 1
                else:
                    worst = first_slot
                    for k in range(first_slot + 1, first_slot + region_count):
                        if contact_gap[k, env] > contact_gap[worst, env]:
                            worst = k
                    slot = -1
                    if gap < contact_gap[worst, env]:
                        slot = worst
                if slot >= 0:
                    contact_segment[slot, env] = l
                    contact_t[slot, env] = t
                    contact_normal[slot, env] = normal
                    contact_gap[slot, env] = gap
                    contact_obstacle[slot, env] = obstacle
                smallest_gap = wp.min(smallest_gap, gap)
            previous_sdf = segment_sdf
            p = q
        count = first_slot + region_count
    return count, smallest_gap


@wp.func
def build_contact_jacobians(
    env: int,
    count: int,
    num_segments: int,
    segment_length: float,
    sin_theta: wp.array2d(dtype=float),
    cos_theta: wp.array2d(dtype=float),
    contact_segment: wp.array2d(dtype=int),
    contact_t: wp.array2d(dtype=float),
    contact_normal: wp.array2d(dtype=wp.vec2),
    jacobian: wp.array2d(dtype=float),
    jacobian_base: wp.array2d(dtype=float),
    stiffness_solve: wp.array2d(dtype=float),
    thomas_factor: wp.array(dtype=float),
    thomas_inv_pivot: wp.array(dtype=float),
    off_diagonal: float,
):
    """Fills the gap Jacobian rows J_k = n . dp/dq and Y_k = K_tt^-1 J_k,theta for contacts 0 .. count-1.

    Rows are stored at jacobian[k * n + l, env]; dp/db = (1, 0) and dp/dtheta_l = ds (cos, -sin) theta_l weighted by
    1 (l < segment), t (l == segment) or 0 (beyond).
    """
    for k in range(count):
        segment = contact_segment[k, env]
        t = contact_t[k, env]
        normal = contact_normal[k, env]
        jacobian_base[k, env] = normal[0]
        row = k * num_segments
        for l in range(num_segments):
            weight = float(0.0)
            if l < segment:
                weight = 1.0
            elif l == segment:
                weight = t
            value = weight * segment_length * (normal[0] * cos_theta[l, env] - normal[1] * sin_theta[l, env])
            jacobian[row + l, env] = value
            stiffness_solve[row + l, env] = value
        solve_stiffness(stiffness_solve, row, env, num_segments, thomas_factor, thomas_inv_pivot, off_diagonal)


@wp.func
def solve_gauss_seidel(
    env: int,
    count: int,
    delassus: wp.array2d(dtype=float),
    rhs: wp.array2d(dtype=float),
    impulse: wp.array2d(dtype=float),
    iterations: int,
    project: int,
):
    """Gauss-Seidel on W x + rhs = 0 (W = delassus[i * C + j]); with ``project`` the LCP 0 <= x perp W x + rhs >= 0.

    W is stored with row stride ``count`` (dense count x count block). A zero diagonal (a constraint no DOF can move)
    keeps its impulse at zero.
    """
    for k in range(count):
        impulse[k, env] = 0.0
    for _sweep in range(iterations):
        for i in range(count):
            diagonal = delassus[i * count + i, env]
            if diagonal > 0.0:
                residual = rhs[i, env]
                for j in range(count):
                    residual += delassus[i * count + j, env] * impulse[j, env]
                value = impulse[i, env] - residual / diagonal
                if project != 0:
                    value = wp.max(value, 0.0)
                impulse[i, env] = value


@wp.func
def contact_label(
    env: int,
    count: int,
    contact_gap: wp.array2d(dtype=float),
    contact_obstacle: wp.array2d(dtype=int),
    tolerance: float,
):
    """0 touching the left obstacle, 2 the right one, 1 none; with both, the one with the smaller gap wins."""
    label = int(NO_CONTACT_LABEL)
    smallest = float(tolerance)
    for k in range(count):
        gap = contact_gap[k, env]
        if gap <= smallest:
            smallest = gap
            label = 2 * contact_obstacle[k, env]
    return label


# ---------------------------------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------------------------------


@wp.kernel
def integrate_actions(
    command_x: wp.array(dtype=float),
    apply_command: int,
    num_substeps: int,
    num_segments: int,
    segment_length: float,
    spring_stiffness: float,
    relaxation: float,
    max_increment: float,
    gravity_weight: wp.array(dtype=float),
    stiffness_diagonal: wp.array(dtype=float),
    off_diagonal: float,
    thomas_factor: wp.array(dtype=float),
    thomas_inv_pivot: wp.array(dtype=float),
    obstacle_z: float,
    half_side: float,
    half_diagonal: float,
    proximity: float,
    alarm_distance: float,
    contact_tolerance: float,
    penetration_tolerance: float,
    max_contacts_per_obstacle: int,
    contact_passes: int,
    pgs_iterations: int,
    obstacle_x: wp.array2d(dtype=float),
    tip_force: wp.array(dtype=wp.vec2),
    base_x: wp.array(dtype=float),
    theta: wp.array2d(dtype=float),
    target_x: wp.array(dtype=float),
    nodes: wp.array2d(dtype=wp.vec2),
    contact: wp.array(dtype=int),
    max_penetration: wp.array(dtype=float),
    nonfinite: wp.array(dtype=int),
    work: wp.array2d(dtype=float),
    free: wp.array2d(dtype=float),
    sin_theta: wp.array2d(dtype=float),
    cos_theta: wp.array2d(dtype=float),
    contact_segment: wp.array2d(dtype=int),
    contact_t: wp.array2d(dtype=float),
    contact_normal: wp.array2d(dtype=wp.vec2),
    contact_gap: wp.array2d(dtype=float),
    contact_obstacle: wp.array2d(dtype=int),
    jacobian: wp.array2d(dtype=float),
    jacobian_base: wp.array2d(dtype=float),
    stiffness_solve: wp.array2d(dtype=float),
    delassus: wp.array2d(dtype=float),
    rhs: wp.array2d(dtype=float),
    impulse: wp.array2d(dtype=float),
):
    """Advances each env by ``num_substeps`` substeps (one action, or a relaxation when ``apply_command`` is 0).

    Per substep: the spring target moves by the action's increment; free relaxation q_free = q + c K^-1 (f(q) - K q)
    (c = dt / (dt + rayleigh_stiffness)); then up to ``contact_passes`` projections q = q_free + c K^-1 J^T lambda
    with the gaps linearised at the latest iterate (sequential QP; the first at the start of the substep), lambda from
    projected Gauss-Seidel, until the deepest penetration is below ``penetration_tolerance``. The state arrays are
    written back only when the whole action stayed finite; otherwise nonfinite[env] = 1 and the state is kept.
    """
    env = wp.tid()
    n = num_segments
    base = base_x[env]
    target = target_x[env]
    increment = float(0.0)
    if apply_command != 0:
        command = command_x[env]
        if not wp.isfinite(command):  # clamp would turn NaN into a bound and hide it
            nonfinite[env] = 1
            return
        increment = wp.clamp((command - base) / float(num_substeps), -max_increment, max_increment)
    force = tip_force[env]
    copy_state_to_work(env, theta, work, n)
    # Contacts are linearised at feasible iterates (the start of each substep, then the corrected states): at q_free
    # the axis can cross an obstacle corner, where the SDF gradient jumps and the linearisation would be poor.
    count, smallest_gap = detect_contacts(
        env, base, work, n, segment_length, obstacle_x, obstacle_z, half_side, half_diagonal, proximity,
        alarm_distance, max_contacts_per_obstacle, sin_theta, cos_theta, contact_segment, contact_t, contact_normal,
        contact_gap, contact_obstacle,
    )  # fmt: skip
    penetration = float(0.0)
    for _substep in range(num_substeps):
        target += increment
        # Free motion: residual r = f(q) - K q into ``free``, solved in place, then q_free = q + c K^-1 r.
        for l in range(n):
            angle = work[l, env]
            elastic = stiffness_diagonal[l] * angle
            if l > 0:
                elastic += off_diagonal * work[l - 1, env]
            if l < n - 1:
                elastic += off_diagonal * work[l + 1, env]
            sin_a = wp.sin(angle)
            external = segment_length * (force[0] * wp.cos(angle) - force[1] * sin_a) - gravity_weight[l] * sin_a
            free[l, env] = external - elastic
        solve_stiffness(free, 0, env, n, thomas_factor, thomas_inv_pivot, off_diagonal)
        for l in range(n):
            free[l, env] = work[l, env] + relaxation * free[l, env]
        base_free = base + relaxation * (force[0] / spring_stiffness - (base - target))
        # Projections q = q_free + c K^-1 J^T lambda with the gaps linearised at the latest iterate (``work``, ``base``,
        # contacts from its detection); without contacts the iterate becomes q_free. Stops once the penetration is gone.
        for _contact_pass in range(contact_passes):
            build_contact_jacobians(
                env, count, n, segment_length, sin_theta, cos_theta, contact_segment, contact_t, contact_normal,
                jacobian, jacobian_base, stiffness_solve, thomas_factor, thomas_inv_pivot, off_diagonal,
            )  # fmt: skip
            for i in range(count):
                linear_gap = contact_gap[i, env] + jacobian_base[i, env] * (base_free - base)
                for l in range(n):
                    linear_gap += jacobian[i * n + l, env] * (free[l, env] - work[l, env])
                rhs[i, env] = linear_gap
                for j in range(count):
                    coupling = jacobian_base[i, env] * jacobian_base[j, env] / spring_stiffness
                    for l in range(n):
                        coupling += jacobian[i * n + l, env] * stiffness_solve[j * n + l, env]
                    delassus[i * count + j, env] = relaxation * coupling
            solve_gauss_seidel(env, count, delassus, rhs, impulse, pgs_iterations, 1)
            base_shift = float(0.0)
            for l in range(n):
                work[l, env] = free[l, env]
            for k in range(count):
                scaled = relaxation * impulse[k, env]
                base_shift += scaled * jacobian_base[k, env] / spring_stiffness
                for l in range(n):
                    work[l, env] = work[l, env] + scaled * stiffness_solve[k * n + l, env]
            base = base_free + base_shift
            # Detect at the new iterate: the next pass's (or next substep's) linearisation and the measurement.
            count, smallest_gap = detect_contacts(
                env, base, work, n, segment_length, obstacle_x, obstacle_z, half_side, half_diagonal, proximity,
                alarm_distance, max_contacts_per_obstacle, sin_theta, cos_theta, contact_segment, contact_t,
                contact_normal, contact_gap, contact_obstacle,
            )  # fmt: skip
            if smallest_gap >= -penetration_tolerance:
                break
        penetration = wp.max(penetration, -smallest_gap)
    label = contact_label(env, count, contact_gap, contact_obstacle, contact_tolerance)
    finite = wp.isfinite(base) and wp.isfinite(target)
    for l in range(n):
        finite = finite and wp.isfinite(work[l, env])
    if not finite:
        nonfinite[env] = 1
        return
    base_x[env] = base
    target_x[env] = target
    for l in range(n):
        theta[env, l] = work[l, env]
    write_nodes(env, base, work, n, segment_length, nodes)
    contact[env] = label
    max_penetration[env] = penetration


@wp.kernel
def reset_envs(
    new_base_x: wp.array(dtype=float),
    new_obstacle_x: wp.array2d(dtype=float),
    mask: wp.array(dtype=int),
    use_mask: int,
    num_segments: int,
    segment_length: float,
    obstacle_z: float,
    half_side: float,
    half_diagonal: float,
    proximity: float,
    alarm_distance: float,
    contact_tolerance: float,
    max_contacts_per_obstacle: int,
    obstacle_x: wp.array2d(dtype=float),
    base_x: wp.array(dtype=float),
    theta: wp.array2d(dtype=float),
    target_x: wp.array(dtype=float),
    nodes: wp.array2d(dtype=wp.vec2),
    contact: wp.array(dtype=int),
    max_penetration: wp.array(dtype=float),
    nonfinite: wp.array(dtype=int),
    tip_sensitivity: wp.array(dtype=float),
    work: wp.array2d(dtype=float),
    sin_theta: wp.array2d(dtype=float),
    cos_theta: wp.array2d(dtype=float),
    contact_segment: wp.array2d(dtype=int),
    contact_t: wp.array2d(dtype=float),
    contact_normal: wp.array2d(dtype=wp.vec2),
    contact_gap: wp.array2d(dtype=float),
    contact_obstacle: wp.array2d(dtype=int),
):
    """Puts the masked envs in the straight rest state at new_base_x (target there too) and fills the derived arrays."""
    env = wp.tid()
    if use_mask != 0:
        if mask[env] == 0:
            return
    base = new_base_x[env]
    base_x[env] = base
    target_x[env] = base
    obstacle_x[env, 0] = new_obstacle_x[env, 0]
    obstacle_x[env, 1] = new_obstacle_x[env, 1]
    for l in range(num_segments):
        theta[env, l] = 0.0
        work[l, env] = 0.0
    write_nodes(env, base, work, num_segments, segment_length, nodes)
    count, smallest_gap = detect_contacts(
        env, base, work, num_segments, segment_length, obstacle_x, obstacle_z, half_side, half_diagonal, proximity,
        alarm_distance, max_contacts_per_obstacle, sin_theta, cos_theta, contact_segment, contact_t, contact_normal,
        contact_gap, contact_obstacle,
    )  # fmt: skip
    contact[env] = contact_label(env, count, contact_gap, contact_obstacle, contact_tolerance)
    max_penetration[env] = wp.max(0.0, -smallest_gap)
    tip_sensitivity[env] = 1.0
    finite = wp.isfinite(base) and wp.isfinite(obstacle_x[env, 0]) and wp.isfinite(obstacle_x[env, 1])
    nonfinite[env] = wp.where(finite, 0, 1)


@wp.kernel
def compute_tip_sensitivity(
    num_segments: int,
    segment_length: float,
    off_diagonal: float,
    thomas_factor: wp.array(dtype=float),
    thomas_inv_pivot: wp.array(dtype=float),
    obstacle_z: float,
    half_side: float,
    half_diagonal: float,
    proximity: float,
    alarm_distance: float,
    contact_tolerance: float,
    max_contacts_per_obstacle: int,
    solver_iterations: int,
    obstacle_x: wp.array2d(dtype=float),
    base_x: wp.array(dtype=float),
    theta: wp.array2d(dtype=float),
    tip_sensitivity: wp.array(dtype=float),
    work: wp.array2d(dtype=float),
    sin_theta: wp.array2d(dtype=float),
    cos_theta: wp.array2d(dtype=float),
    contact_segment: wp.array2d(dtype=int),
    contact_t: wp.array2d(dtype=float),
    contact_normal: wp.array2d(dtype=wp.vec2),
    contact_gap: wp.array2d(dtype=float),
    contact_obstacle: wp.array2d(dtype=int),
    jacobian: wp.array2d(dtype=float),
    jacobian_base: wp.array2d(dtype=float),
    stiffness_solve: wp.array2d(dtype=float),
    delassus: wp.array2d(dtype=float),
    rhs: wp.array2d(dtype=float),
    impulse: wp.array2d(dtype=float),
):
    """d x_tip / d b with the active contacts (gap <= tolerance) held as equalities; exactly 1 without contact.

    KKT of the quasi-static response to a unit base shift: K_tt dtheta = J_t^T mu and J_t dtheta + J_b = 0, so
    (J_t K_tt^-1 J_t^T) mu = -J_b and S = 1 + sum_l ds cos(theta_l) dtheta_l. Inactive candidates are compacted out.
    """
    env = wp.tid()
    n = num_segments
    copy_state_to_work(env, theta, work, n)
    count, smallest_gap = detect_contacts(
        env, base_x[env], work, n, segment_length, obstacle_x, obstacle_z, half_side, half_diagonal, proximity,
        alarm_distance, max_contacts_per_obstacle, sin_theta, cos_theta, contact_segment, contact_t, contact_normal,
        contact_gap, contact_obstacle,
    )  # fmt: skip
    active = int(0)
    for k in range(count):
        if contact_gap[k, env] <= contact_tolerance:
            contact_segment[active, env] = contact_segment[k, env]
            contact_t[active, env] = contact_t[k, env]
            contact_normal[active, env] = contact_normal[k, env]
            active += 1
    build_contact_jacobians(
        env, active, n, segment_length, sin_theta, cos_theta, contact_segment, contact_t, contact_normal, jacobian,
        jacobian_base, stiffness_solve, thomas_factor, thomas_inv_pivot, off_diagonal,
    )  # fmt: skip
    for i in range(active):
        rhs[i, env] = jacobian_base[i, env]
        for j in range(active):
            coupling = float(0.0)
            for l in range(n):
                coupling += jacobian[i * n + l, env] * stiffness_solve[j * n + l, env]
            delassus[i * active + j, env] = coupling
    solve_gauss_seidel(env, active, delassus, rhs, impulse, solver_iterations, 0)
    sensitivity = float(1.0)
    for l in range(n):
        d_theta = float(0.0)
        for k in range(active):
            d_theta += impulse[k, env] * stiffness_solve[k * n + l, env]
        sensitivity += segment_length * cos_theta[l, env] * d_theta
    tip_sensitivity[env] = sensitivity


@wp.kernel
def copy_env_slots(
    src: wp.array(dtype=int),
    dst: wp.array(dtype=int),
    num_segments: int,
    from_base_x: wp.array(dtype=float),
    from_theta: wp.array2d(dtype=float),
    from_target_x: wp.array(dtype=float),
    from_obstacle_x: wp.array2d(dtype=float),
    from_tip_force: wp.array(dtype=wp.vec2),
    from_nodes: wp.array2d(dtype=wp.vec2),
    from_contact: wp.array(dtype=int),
    from_max_penetration: wp.array(dtype=float),
    from_nonfinite: wp.array(dtype=int),
    from_tip_sensitivity: wp.array(dtype=float),
    base_x: wp.array(dtype=float),
    theta: wp.array2d(dtype=float),
    target_x: wp.array(dtype=float),
    obstacle_x: wp.array2d(dtype=float),
    tip_force: wp.array(dtype=wp.vec2),
    nodes: wp.array2d(dtype=wp.vec2),
    contact: wp.array(dtype=int),
    max_penetration: wp.array(dtype=float),
    nonfinite: wp.array(dtype=int),
    tip_sensitivity: wp.array(dtype=float),
):
    """Copies env slot src[i] of the first array set into slot dst[i] of the second (restore: a saved state into
    the live arrays, same slots; clone: live into live, the caller guaranteeing no dst is also a src)."""
    i = wp.tid()
    src_env = src[i]
    dst_env = dst[i]
    base_x[dst_env] = from_base_x[src_env]
    target_x[dst_env] = from_target_x[src_env]
    obstacle_x[dst_env, 0] = from_obstacle_x[src_env, 0]
    obstacle_x[dst_env, 1] = from_obstacle_x[src_env, 1]
    tip_force[dst_env] = from_tip_force[src_env]
    contact[dst_env] = from_contact[src_env]
    max_penetration[dst_env] = from_max_penetration[src_env]
    nonfinite[dst_env] = from_nonfinite[src_env]
    tip_sensitivity[dst_env] = from_tip_sensitivity[src_env]
    for l in range(num_segments):
        theta[dst_env, l] = from_theta[src_env, l]
        nodes[dst_env, l] = from_nodes[src_env, l]
    nodes[dst_env, num_segments] = from_nodes[src_env, num_segments]
