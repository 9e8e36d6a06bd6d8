"""Physics checks of the CartStemContact Warp simulator (beam theory, elastica, the V2 reference state and lever table).

Known answers come from docs/envs/cart_stem_contact.md#reference-values (SOFA snapshot and derived quasi-static
tables) and from beam theory solved in the test (Euler-Bernoulli tip deflection, the planar elastica by scipy's
``solve_bvp``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp
from cgraph_envs.cart_stem_contact.sim import CartStemContactParams, CartStemContactSim, SimState
from scipy.integrate import solve_bvp

PARAMS = CartStemContactParams()
CORNER_OFFSET = PARAMS.obstacle_half_diagonal  # inner corner = x_left + 2.828 = x_right - 2.828
FAR_OBSTACLES = (-1000.0, 1000.0)
SETTLE_SUBSTEPS = 400  # 0.909^400 ~ 3e-17: the relaxation has converged to float32 precision

# docs/envs/cart_stem_contact.md#reference-values (b): d (target past the corner), base - target, tip - corner,
# tip z, tilt [deg].
LEVER_TABLE = np.array(
    [
        [-0.2, 0.008, 0.51, 30.00, 0.7],
        [0.0, 0.023, 0.92, 29.99, 2.0],
        [0.5, 0.061, 1.94, 29.90, 5.2],
        [1.0, 0.098, 2.95, 29.73, 8.5],
        [2.0, 0.165, 4.91, 29.17, 15.0],
        [3.0, 0.221, 6.73, 28.32, 21.4],
        [3.83, 0.255, 8.09, 27.42, 26.7],
    ]
)


def f32(values) -> wp.array:
    """A float32 Warp array on the CPU."""
    return wp.array(np.asarray(values, dtype=np.float32), dtype=float)


def obstacles(pairs) -> wp.array:
    """Obstacle centres [N, 2] from a list of (left, right) pairs."""
    return f32(np.asarray(pairs, dtype=np.float32).reshape(-1, 2))


def state_arrays(sim: CartStemContactSim) -> dict[str, np.ndarray]:
    """Numpy copies of every per-env array of the simulator."""
    return {name: getattr(sim, name).numpy().copy() for name in SimState.__dataclass_fields__}


def push_past_corner(sim: CartStemContactSim, start: np.ndarray, target: np.ndarray, scenes: np.ndarray) -> float:
    """Resets at ``start``, drives the base toward ``target`` with actions, then settles with the spring target there.

    Returns the largest penetration seen on the way [cm].
    """
    sim.reset(f32(start), obstacles(scenes))
    penetration = 0.0
    for _ in range(int(np.max(np.abs(target - start)) / 0.6) + 2):
        sim.step(f32(target))
        penetration = max(penetration, float(sim.max_penetration.numpy().max()))
    sim.target_x.assign(f32(target))
    sim.relax(SETTLE_SUBSTEPS)
    return max(penetration, float(sim.max_penetration.numpy().max()))


def tilt_degrees(nodes: np.ndarray) -> np.ndarray:
    """Angle of the last segment from +z [deg], nodes [N, n+1, 2]."""
    last = nodes[:, -1] - nodes[:, -2]
    return np.degrees(np.arctan2(last[:, 0], last[:, 1]))


def elastica_tip(load_number: float) -> tuple[float, float]:
    """Tip (x, z) of the clamped planar elastica under a horizontal tip dead load, F L^2 / EI = load_number.

    theta(s) from +z: EI theta'' = -F cos(theta), theta(0) = 0, theta'(L) = 0; x' = sin(theta), z' = cos(theta).
    """
    length = PARAMS.length
    a = load_number / length**2

    def rhs(s, y):
        return np.vstack([y[1], -a * np.cos(y[0]), np.sin(y[0]), np.cos(y[0])])

    def boundary(ya, yb):
        return np.array([ya[0], yb[1], ya[2], ya[3]])

    s = np.linspace(0.0, length, 201)
    guess = np.vstack([a * length * s, np.zeros_like(s), np.zeros_like(s), s])
    solution = solve_bvp(rhs, boundary, s, guess, tol=1e-9, max_nodes=10000)
    assert solution.status == 0, solution.message
    return float(solution.y[2, -1]), float(solution.y[3, -1])


def cantilever(loads: np.ndarray) -> tuple[CartStemContactSim, np.ndarray, np.ndarray]:
    """Settles zero-gravity beams with horizontal tip loads; returns (sim, tip - base [N, 2], last-action change)."""
    params = CartStemContactParams(gravity=0.0)
    sim = CartStemContactSim(len(loads), params=params)
    sim.reset(f32(np.zeros(len(loads))), obstacles([FAR_OBSTACLES] * len(loads)))
    sim.tip_force.assign(wp.array([wp.vec2(float(f), 0.0) for f in loads], dtype=wp.vec2))
    sim.relax(SETTLE_SUBSTEPS)
    before = sim.tip.numpy() - sim.base_x.numpy()[:, None] * np.array([1.0, 0.0])
    sim.relax(PARAMS.substeps)
    after = sim.tip.numpy() - sim.base_x.numpy()[:, None] * np.array([1.0, 0.0])
    return sim, after, np.abs(after - before).max(axis=1)


# ---------------------------------------------------------------------------------------------------------------------
# Beam theory
# ---------------------------------------------------------------------------------------------------------------------


def test_small_tip_load_matches_euler_bernoulli():
    """A small tip load deflects the tip by F L^3 / (3 EI) (times 1.00125, the discrete factor of the half clamp)."""
    ei, length, n = PARAMS.bending_stiffness, PARAMS.length, PARAMS.num_segments
    load = 3.0 * ei * 0.05 / length**3  # 0.05 cm linear deflection: geometric nonlinearity ~1e-6
    _, tip, change = cantilever(np.array([load]))
    ratio = tip[0, 0] / (load * length**3 / (3.0 * ei))
    discrete = (n**2 / 2 + (n - 1) * n * (2 * n - 1) / 6) / (n**3 / 3)
    assert change[0] < 1e-6
    assert abs(ratio - 1.0) < 0.01
    assert abs(ratio - discrete) < 3e-4


def test_large_tip_load_matches_planar_elastica():
    """Tip loads F L^2 / EI = 2 and 3 give the elastica tip position within 1 % at 20 segments."""
    load_numbers = np.array([2.0, 3.0])
    _, tip, change = cantilever(load_numbers * PARAMS.bending_stiffness / PARAMS.length**2)
    assert np.all(change < 1e-5)
    for load_number, (x, z) in zip(load_numbers, tip, strict=True):
        x_ref, z_ref = elastica_tip(load_number)
        assert abs(x / x_ref - 1.0) < 0.01
        assert abs(z / z_ref - 1.0) < 0.01
        assert x_ref > 14.0  # truly large deflection


def test_base_and_free_stem_follow_the_spring_filter():
    """A free stem stays straight; a spring-target step closes 1 - 0.909^30 of the gap in one action."""
    sim = CartStemContactSim(1)
    sim.reset(f32([0.5]), obstacles([(-6.0, 6.0)]))
    sim.target_x.assign(f32([1.5]))
    sim.relax(PARAMS.substeps)
    closed = sim.base_x.numpy()[0] - 0.5
    assert closed == pytest.approx(1.0 - (1.0 - PARAMS.relaxation) ** PARAMS.substeps, abs=1e-5)
    assert closed == pytest.approx(0.9427, abs=1e-3)
    assert np.all(sim.theta.numpy() == 0.0)
    assert sim.tip.numpy()[0, 0] == sim.base_x.numpy()[0]


def test_full_speed_motion_is_rate_limited_with_steady_lag():
    """Per action the base moves <= 0.6 cm; at full speed the target leads by 0.02 (1-c)/c after a substep."""
    sim = CartStemContactSim(2)
    sim.reset(f32([-3.0, 3.0]), obstacles([FAR_OBSTACLES] * 2))
    previous = sim.base_x.numpy().copy()
    moves = []
    for _ in range(8):
        sim.step(f32([3.0, -3.0]))
        moves.append(np.abs(sim.base_x.numpy() - previous))
        previous = sim.base_x.numpy().copy()
    increment = PARAMS.max_speed * PARAMS.dt
    lag = np.abs(sim.target_x.numpy() - sim.base_x.numpy())
    assert np.max(moves) <= 0.6 + 1e-5
    assert np.all(np.abs(np.array(moves[-1]) - 0.6) < 1e-3)  # steady full speed
    assert lag == pytest.approx(increment * (1.0 - PARAMS.relaxation) / PARAMS.relaxation, rel=1e-3)
    # The spring sees target_new - base_old = increment / c = 0.22 cm at the start of each substep
    # (docs/envs/cart_stem_contact.md#reference-values).
    assert lag + increment == pytest.approx(0.22, rel=0.05)
    assert np.all(sim.tip.numpy()[:, 0] == sim.base_x.numpy())


# ---------------------------------------------------------------------------------------------------------------------
# Contact: reference state, lever table, onset, penetration
# ---------------------------------------------------------------------------------------------------------------------


def test_reference_sofa_state():
    """Base at -4.283 against obstacles [-6, 6] puts the tip within 0.05 cm of SOFA's (0.265, 29.624), axis 0.3 off."""
    sim = CartStemContactSim(1)
    sim.reset(f32([-2.0]), obstacles([(-6.0, 6.0)]))
    for _ in range(4):
        sim.step(f32([-4.283]))
    for _ in range(4):  # fixed point on the spring target so that the settled base sits at -4.283
        sim.target_x.assign(sim.target_x.numpy() + (-4.283 - sim.base_x.numpy()))
        sim.relax(SETTLE_SUBSTEPS)
    nodes = sim.nodes.numpy()[0]
    corner = np.array([-6.0 + CORNER_OFFSET, PARAMS.obstacle_z])
    segments = nodes[1:] - nodes[:-1]
    t = np.clip(np.einsum("ij,ij->i", corner - nodes[:-1], segments) / np.einsum("ij,ij->i", segments, segments), 0, 1)
    axis_distance = np.min(np.linalg.norm(nodes[:-1] + t[:, None] * segments - corner, axis=1))
    k = np.searchsorted(nodes[:, 1], corner[1])
    s = (corner[1] - nodes[k - 1, 1]) / (nodes[k, 1] - nodes[k - 1, 1])
    axis_x_at_corner = nodes[k - 1, 0] + s * (nodes[k, 0] - nodes[k - 1, 0])
    assert sim.base_x.numpy()[0] == pytest.approx(-4.283, abs=1e-4)
    assert np.linalg.norm(nodes[-1] - np.array([0.265, 29.624])) < 0.05
    assert axis_distance == pytest.approx(PARAMS.proximity, abs=1e-4)
    assert axis_x_at_corner - corner[0] == pytest.approx(0.304, abs=0.005)
    assert tilt_degrees(nodes[None])[0] == pytest.approx(10.08, abs=0.5)
    assert sim.contact.numpy()[0] == 0


def test_lever_table_on_both_obstacles():
    """Base shift, tip - corner and tip z match docs/envs/cart_stem_contact.md#reference-values (b) within 5 % (0.02 cm
    floor), mirrored on the right."""
    d = LEVER_TABLE[:, 0]
    m = len(d)
    left, right = -6.0 + CORNER_OFFSET, 6.0 - CORNER_OFFSET
    target = np.concatenate([left - d, right + d])
    start = np.concatenate([np.full(m, left + 1.0), np.full(m, right - 1.0)])
    sim = CartStemContactSim(2 * m)
    penetration = push_past_corner(sim, start, target, np.tile([-6.0, 6.0], (2 * m, 1)))
    nodes = sim.nodes.numpy()
    shift = sim.base_x.numpy() - target
    tip = nodes[:, -1]
    measured_left = np.stack([shift[:m], tip[:m, 0] - left, tip[:m, 1]], axis=1)
    measured_right = np.stack([-shift[m:], right - tip[m:, 0], tip[m:, 1]], axis=1)
    expected = LEVER_TABLE[:, 1:4]
    tolerance = np.maximum(0.05 * np.abs(expected), 0.02)
    assert np.all(np.abs(measured_left - expected) <= tolerance)
    np.testing.assert_allclose(measured_right, measured_left, atol=2e-4)
    np.testing.assert_allclose(tilt_degrees(nodes[:m]), LEVER_TABLE[:, 4], atol=0.5)
    assert np.all(sim.contact.numpy() == np.repeat([0, 2], m))
    assert penetration < 1e-3


def test_contact_onset_at_corner_plus_proximity():
    """A straight stem touches at x_L + 2.828 + 0.30 (mirrored right); without contact x_tip == x_cart exactly."""
    onset_left, onset_right = -5.0 + CORNER_OFFSET + PARAMS.proximity, 5.5 - CORNER_OFFSET - PARAMS.proximity
    eps = 2e-3
    start = [onset_left - eps, onset_left + eps, onset_right + eps, onset_right - eps]
    sim = CartStemContactSim(4)
    sim.reset(f32(start), obstacles([(-5.0, 5.5)] * 4))
    assert sim.contact.numpy().tolist() == [0, 1, 2, 1]
    sim.relax(SETTLE_SUBSTEPS)
    tip_offset = sim.tip.numpy()[:, 0] - sim.base_x.numpy()
    assert sim.contact.numpy().tolist() == [0, 1, 2, 1]
    assert tip_offset[1] == 0.0 and tip_offset[3] == 0.0
    assert 0.0 < tip_offset[0] < 0.05 and -0.05 < tip_offset[2] < 0.0


def test_no_penetration_when_pushing_hard():
    """Commands 3.83 cm past each corner, held for many actions, never sink the capsule 1e-3 cm into an obstacle."""
    scenes = np.array([[-6.0, 6.0], [-6.0, 6.0], [-4.0, 4.0], [-4.0, 4.0]])
    command = np.array([-6.0 + CORNER_OFFSET - 3.83, 6.0 - CORNER_OFFSET + 3.83, -4.0 + CORNER_OFFSET - 3.83,
                        4.0 - CORNER_OFFSET + 3.83])  # fmt: skip
    sim = CartStemContactSim(4)
    sim.reset(f32([-2.0, 2.0, 0.0, 0.0]), obstacles(scenes))
    penetration = []
    for _ in range(16):
        sim.step(f32(command))
        penetration.append(sim.max_penetration.numpy().copy())
    assert np.max(penetration) < 1e-3
    assert sim.contact.numpy().tolist() == [0, 2, 0, 2]
    assert np.all(np.abs(sim.base_x.numpy() - command) < 0.05)  # target settles at command - base shift
    assert np.all(sim.nonfinite.numpy() == 0)


def test_reset_inside_obstacle_is_pushed_out():
    """A straight stem reset inside the right obstacle (sofagym2022 start) is pushed out toward the gap, finitely."""
    sim = CartStemContactSim(1)
    sim.reset(f32([3.0]), obstacles([(-5.0, 4.5)]))
    # The axis at z = 12 lies (2.828 - 1.5) / sqrt(2) inside the diamond's edges, plus the 0.3 proximity.
    expected_depth = (CORNER_OFFSET - 1.5) / math.sqrt(2.0) + PARAMS.proximity
    assert sim.max_penetration.numpy()[0] == pytest.approx(expected_depth, abs=1e-4)
    sim.step(f32([3.0]))
    nodes = sim.nodes.numpy()[0]
    assert sim.max_penetration.numpy()[0] < 1e-5
    assert sim.nonfinite.numpy()[0] == 0 and sim.contact.numpy()[0] == 2
    assert nodes[-1, 0] < 4.5 - CORNER_OFFSET  # the tip went to the gap side of the corner


# ---------------------------------------------------------------------------------------------------------------------
# Tip sensitivity
# ---------------------------------------------------------------------------------------------------------------------


def test_tip_sensitivity_is_one_in_free_space():
    """Without contact d x_tip / d b is exactly 1."""
    sim = CartStemContactSim(2)
    sim.reset(f32([0.0, 1.0]), obstacles([(-6.0, 6.0), FAR_OBSTACLES]))
    sim.step(f32([0.5, 2.0]))
    assert sim.compute_tip_sensitivity().numpy().tolist() == [1.0, 1.0]


def test_tip_sensitivity_matches_finite_differences_on_clones():
    """In contact the KKT sensitivity matches central differences of cloned, shifted, settled states."""
    d = np.array([0.5, 1.0, 2.0, 3.0])
    m = len(d)
    left, right = -6.0 + CORNER_OFFSET, 6.0 - CORNER_OFFSET
    target = np.concatenate([left - d, right + d])
    start = np.concatenate([np.full(m, left + 1.0), np.full(m, right - 1.0)])
    sim = CartStemContactSim(6 * m)
    scenes = np.tile([-6.0, 6.0], (6 * m, 1))
    push_past_corner(sim, np.tile(start, 3), np.tile(target, 3), scenes)
    sim.reset(f32(np.zeros(6 * m)), obstacles(scenes), mask=wp.array(np.repeat([0, 1, 1], 2 * m), dtype=wp.int32))
    base = np.arange(2 * m, dtype=np.int32)
    sim.clone(wp.array(base, dtype=wp.int32), wp.array(base + 2 * m, dtype=wp.int32))
    sim.clone(wp.array(base, dtype=wp.int32), wp.array(base + 4 * m, dtype=wp.int32))
    sensitivity = sim.compute_tip_sensitivity().numpy()[: 2 * m].copy()
    eps = 0.02
    sim.target_x.assign(f32(np.concatenate([target, target + eps, target - eps])))
    sim.relax(SETTLE_SUBSTEPS)
    b, x = sim.base_x.numpy(), sim.tip.numpy()[:, 0]
    finite_difference = (x[2 * m : 4 * m] - x[4 * m :]) / (b[2 * m : 4 * m] - b[4 * m :])
    relative = np.abs(sensitivity / finite_difference - 1.0)
    assert np.all(relative[[0, 1, 2, 4, 5, 6]] < 0.03)  # d <= 2
    assert np.all(relative[[3, 7]] < 0.06)  # d = 3: the contact curvature left out of the KKT starts to show
    np.testing.assert_allclose(sensitivity[:m], sensitivity[m:], atol=1e-4)  # mirror symmetry: same sign both sides
    assert np.all(sensitivity < -1.5)


def test_tip_sensitivity_agrees_with_lever_table_slope():
    """At d = 1.5 the sensitivity matches the lever-table secant d(tip)/d(base) between d = 1 and 2 within 5 %."""
    table = LEVER_TABLE[3:5]
    secant = (table[1, 2] - table[0, 2]) / (-(table[1, 0] - table[0, 0]) + (table[1, 1] - table[0, 1]))
    left = -6.0 + CORNER_OFFSET
    sim = CartStemContactSim(1)
    push_past_corner(sim, np.array([left + 1.0]), np.array([left - 1.5]), np.array([[-6.0, 6.0]]))
    sensitivity = sim.compute_tip_sensitivity().numpy()[0]
    assert secant == pytest.approx(-2.10, abs=0.01)
    assert sensitivity == pytest.approx(secant, rel=0.05)


# ---------------------------------------------------------------------------------------------------------------------
# State handling, batching, robustness
# ---------------------------------------------------------------------------------------------------------------------


def test_save_restore_and_clone_are_bitwise():
    """restore_state and clone reproduce the saved trajectory bit for bit, masked envs only."""
    sim = CartStemContactSim(3)
    sim.reset(f32([-2.0, 0.0, 2.0]), obstacles([(-6.0, 6.0), (-5.0, 4.5), (-4.0, 4.0)]))
    commands = [f32([-5.0, 0.3, 4.0]), f32([-5.5, -0.2, 4.5]), f32([-6.0, 0.1, 3.0])]
    for command in commands[:2]:
        sim.step(command)
    saved = sim.save_state()
    reference = state_arrays(sim)
    sim.step(commands[2])
    after = state_arrays(sim)
    sim.restore_state(saved, mask=wp.array([1, 0, 1], dtype=wp.int32))
    restored = state_arrays(sim)
    for name in reference:
        np.testing.assert_array_equal(restored[name][[0, 2]], reference[name][[0, 2]])
        np.testing.assert_array_equal(restored[name][1], after[name][1])
    sim.restore_state(saved)
    sim.step(commands[2])
    for name, value in state_arrays(sim).items():
        np.testing.assert_array_equal(value, after[name])
    sim.restore_state(saved)
    sim.clone(wp.array([0], dtype=wp.int32), wp.array([2], dtype=wp.int32))
    cloned = state_arrays(sim)
    for name in reference:
        np.testing.assert_array_equal(cloned[name][2], reference[name][0])
    sim.step(f32([-6.0, 0.1, -6.0]))
    assert np.array_equal(sim.nodes.numpy()[0], sim.nodes.numpy()[2])


def test_batch_equals_single_env_sims():
    """N envs with different scenes in one sim equal N single-env sims bit for bit."""
    start = np.array([-2.5, 0.0, 2.0, 3.0])
    scenes = np.array([[-6.0, 6.0], [-4.5, 5.0], [-5.0, 4.2], [-5.0, 4.5]])
    commands = [np.array([-6.0, 0.8, 4.0, 3.0]), np.array([-6.5, -3.0, 5.0, 1.0]), np.array([-1.0, -4.0, 0.0, 2.5])]
    batch = CartStemContactSim(len(start))
    batch.reset(f32(start), obstacles(scenes))
    singles = [CartStemContactSim(1) for _ in start]
    for i, single in enumerate(singles):
        single.reset(f32(start[i : i + 1]), obstacles(scenes[i : i + 1]))
    for command in commands * 3:
        batch.step(f32(command))
        for i, single in enumerate(singles):
            single.step(f32(command[i : i + 1]))
    batch_state = state_arrays(batch)
    for i, single in enumerate(singles):
        for name, value in state_arrays(single).items():
            np.testing.assert_array_equal(value[0], batch_state[name][i])


def test_nonfinite_input_keeps_the_previous_state():
    """A NaN command or a NaN tip force flags the env and leaves its state as before the action; others go on."""
    sim = CartStemContactSim(3)
    sim.reset(f32([-2.0, 0.0, 2.0]), obstacles([(-6.0, 6.0)] * 3))
    sim.step(f32([-4.0, 0.5, 3.5]))
    before = state_arrays(sim)
    sim.tip_force.assign(wp.array([wp.vec2(0.0, 0.0), wp.vec2(0.0, 0.0), wp.vec2(math.nan, 0.0)], dtype=wp.vec2))
    sim.step(f32([math.nan, 0.8, 3.5]))
    after = state_arrays(sim)
    assert sim.nonfinite.numpy().tolist() == [1, 0, 1]
    for name in ("base_x", "theta", "target_x", "nodes", "contact", "max_penetration"):
        np.testing.assert_array_equal(after[name][[0, 2]], before[name][[0, 2]])
        assert np.all(np.isfinite(after[name]))
    assert after["base_x"][1] != before["base_x"][1]
    sim.reset(f32([-2.0, 0.0, 2.0]), obstacles([(-6.0, 6.0)] * 3), mask=wp.array([1, 0, 0], dtype=wp.int32))
    assert sim.nonfinite.numpy().tolist() == [0, 0, 1]


def test_invalid_parameters_and_inputs_raise():
    """Bad parameters, shapes, dtypes and states raise clear errors."""
    with pytest.raises(ValueError, match="num_segments"):
        CartStemContactParams(num_segments=0)
    with pytest.raises(ValueError, match="dt"):
        CartStemContactParams(dt=-0.01)
    with pytest.raises(ValueError, match="spring_stiffness"):
        CartStemContactParams(spring_stiffness=math.inf)
    with pytest.raises(ValueError, match="alarm_distance"):
        CartStemContactParams(alarm_distance=0.2)
    with pytest.raises(ValueError, match="num_envs"):
        CartStemContactSim(0)
    sim = CartStemContactSim(2)
    with pytest.raises(ValueError, match="obstacle_x"):
        sim.reset(f32([0.0, 0.0]), f32([-6.0, 6.0]))
    with pytest.raises(TypeError, match="command_x"):
        sim.step(wp.zeros(2, dtype=wp.float64))
    with pytest.raises(ValueError, match="command_x"):
        sim.step(f32([0.0]))
    with pytest.raises(TypeError, match="command_x"):
        sim.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="num_substeps"):
        sim.relax(-1)
    with pytest.raises(ValueError, match="state.base_x"):
        sim.restore_state(CartStemContactSim(3).save_state())


@pytest.mark.gpu
def test_cpu_and_cuda_agree():
    """The same scenes on CPU and CUDA agree to 1e-4 cm after actions in contact."""
    if not wp.get_cuda_device_count():
        pytest.skip("warp sees no CUDA device")
    start = np.array([-2.5, 0.0, 2.0, 3.0], dtype=np.float32)
    scenes = np.array([[-6.0, 6.0], [-4.5, 5.0], [-5.0, 4.2], [-5.0, 4.5]], dtype=np.float32)
    results = []
    for device in ("cpu", "cuda:0"):
        sim = CartStemContactSim(len(start), device=device)
        sim.reset(wp.array(start, dtype=float, device=device), wp.array(scenes, dtype=float, device=device))
        for command in ([-6.0, 0.8, 4.0, 3.0], [-6.5, -3.0, 5.0, 1.0]) * 4:
            sim.step(wp.array(np.asarray(command, dtype=np.float32), dtype=float, device=device))
        sim.compute_tip_sensitivity()
        results.append((sim.nodes.numpy(), sim.contact.numpy(), sim.tip_sensitivity.numpy()))
    np.testing.assert_allclose(results[0][0], results[1][0], atol=1e-4)
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_allclose(results[0][2], results[1][2], atol=1e-3)
