"""RodManipulator on the MuJoCo engine (``RodManipulatorParams.for_engine("mujoco")``, docs/envs/rod_manipulator.md,
"Engines"): the converged grasp-and-turn, its independence of the time step and the action jitter, Coulomb friction,
the penetration measure, exact snapshots and partial resets, and the engine's parameter errors."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams, RodManipulatorSim
from recipe_loader import load_recipe

MUJOCO = RodManipulatorParams.for_engine("mujoco")
GRASP_TURN = [*SQUEEZE_GRASP, *SQUEEZE_TURN]
GRASP_TURN_DEG = -41.2
"""The grasp-and-turn's final bar angle on MuJoCo at 2, 1 and 0.5 ms and tolerances 1e-6 to 1e-10 (-41.19 to -41.33:
docs/studies/rod_solver_candidates.md)."""


def targets(action, worlds: int, jitter: np.ndarray | None = None) -> wp.array:
    """``task.action_to_target`` of one action for every world (frame angles 45 a deg, base -20 a - 20 mm)."""
    a = np.tile(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0), (worlds, 1))
    if jitter is not None:
        a[:, :8] += jitter
    return wp.array(np.concatenate([45.0 * a[:, :8], -20.0 * a[:, 8:] - 20.0], axis=1).astype(np.float32),
                    dtype=float)


@pytest.fixture(scope="module")
def turned():
    """Three worlds played through the grasp and the turn, worlds 1 and 2 with 1e-6 action jitter; the nodes after
    the grasp and the penetrations after the turn."""
    sim = RodManipulatorSim(3, params=MUJOCO)
    jitter = np.random.default_rng(0).uniform(-1e-6, 1e-6, (3, 8))
    jitter[0] = 0.0
    deepest = {}
    for i, action in enumerate(GRASP_TURN):
        sim.step(targets(action, 3, jitter))
        for kind, depth in sim.contact_penetration().items():
            deepest[kind] = np.maximum(deepest.get(kind, 0.0), depth)
        if i == len(SQUEEZE_GRASP) - 1:
            grasp_nodes = sim.contact.numpy().copy()
    return sim, grasp_nodes, deepest


def test_the_grasp_lands_in_a_two_finger_node_and_the_turn_reaches_the_converged_angle(turned):
    sim, grasp_nodes, deepest = turned
    assert np.all(np.isin(grasp_nodes, (1, 2)))
    angle = sim.bar_angle.numpy()
    assert angle[0] == pytest.approx(GRASP_TURN_DEG, abs=0.5)
    assert np.ptp(angle) < 0.01  # 1e-6 jitter: the bound is 0.5 degree
    assert np.all(sim.diverged.numpy() == 0)
    assert sim.frame_error.numpy().max() < 0.5
    for kind, depth in deepest.items():
        assert depth.max() < 2.0, kind


@pytest.mark.slow
def test_half_the_time_step_and_a_100x_tighter_tolerance_give_the_same_turn(turned):
    """The issue's convergence criterion on the grasp-and-turn: within 1 degree and 1 mm of a solve at half the step
    with a 100 times tighter tolerance."""
    sim, _, _ = turned
    fine = RodManipulatorSim(1, params=RodManipulatorParams.for_engine("mujoco", substeps=100, tolerance=1e-10))
    for action in GRASP_TURN:
        fine.step(targets(action, 1))
    assert float(fine.bar_angle.numpy()[0]) == pytest.approx(float(sim.bar_angle.numpy()[0]), abs=1.0)
    assert fine.bar_markers.numpy()[0, 1] == pytest.approx(sim.bar_markers.numpy()[0, 1], abs=1.0)


def test_bar_sticks_below_the_friction_bound_and_slides_by_coulomb_above():
    """Horizontal forces of 0.5 and 0.9 mu m g leave the bar on the floor in place (under 0.3 mm in 0.5 s); at 1.2 and
    1.5 mu m g it slides with the Coulomb acceleration: the friction coefficient recovered from the distance is 0.7
    within 3 %."""
    checks = load_recipe("studies/check_rod_manipulator.py")
    ratios, moved = checks.friction_pushes(MUJOCO)
    p, duration = MUJOCO, checks.FRICTION_PUSH_SECONDS
    assert np.all(np.abs(moved[:2]) < 0.3e-3)
    recovered = (ratios[2:] * p.friction * p.gravity - 2.0 * moved[2:] / duration**2) / p.gravity
    assert recovered == pytest.approx([p.friction, p.friction], rel=0.03)


def test_contact_penetration_matches_the_bar_height():
    """The bar pressed into the floor by 20 times its weight: the measured bar-floor penetration equals its sinking
    below the contact distance (from the centre's height) within 0.02 mm, in the loaded world only."""
    sim = RodManipulatorSim(2, params=MUJOCO)
    p = sim.params
    force = np.zeros((2, 3), dtype=np.float32)
    force[1, 2] = -20.0 * p.bar_mass * p.gravity
    sim.bar_force.assign(force)
    sim.step(wp.zeros((2, 9), dtype=float))
    depth = sim.contact_penetration()
    sinking = p.floor_z + 0.5 * p.bar_size[2] + p.contact_distance - sim.bar_markers.numpy()[:, 1, 2]
    assert sinking[1] > 0.01
    assert depth["bar-floor"][1] == pytest.approx(sinking[1], abs=0.02)
    assert depth["bar-floor"][0] < 0.05
    for kind in ("finger-bar", "finger-finger", "finger-floor"):
        assert depth[kind].max() == 0.0


@pytest.mark.slow
def test_a_snapshot_replays_exactly_and_a_partial_reset_leaves_the_other_world():
    """save_state after the grasp, two turn actions, restore, the same two actions: the same state bit for bit (one
    process); a reset of world 0 only brings it back to the settled start and leaves world 1 as it was."""
    sim = RodManipulatorSim(2, params=MUJOCO)
    start = sim.bar_markers.numpy().copy()
    for action in SQUEEZE_GRASP:
        sim.step(targets(action, 2))
    saved = sim.save_state()
    runs = []
    for _ in range(2):
        sim.restore_state(saved)
        for action in SQUEEZE_TURN[:2]:
            sim.step(targets(action, 2))
        runs.append((sim.bar_markers.numpy().copy(), sim.bar_angle.numpy().copy(), sim.contact.numpy().copy()))
    for first, second in zip(*runs, strict=True):
        assert np.array_equal(first, second)
    before = sim.bar_markers.numpy().copy()
    sim.reset(wp.array([1, 0], dtype=wp.int32))
    after = sim.bar_markers.numpy()
    assert np.array_equal(after[0], start[0]) and np.array_equal(after[1], before[1])
    assert float(sim.bar_angle.numpy()[0]) == 0.0


@pytest.mark.parametrize(("changes", "message"), [
    ({"substeps": 10}, "at most 2 ms"),
    ({"tip_load_stiffness": 100.0}, "only with engine='vbd'"),
    ({"drive_tip_frames": False}, "imposes both frames"),
])
def test_settings_the_engine_does_not_model_are_refused_by_name(changes, message):
    with pytest.raises(ValueError, match=message):
        RodManipulatorSim(1, params=RodManipulatorParams.for_engine("mujoco", **changes))


def test_an_unknown_engine_is_named():
    with pytest.raises(ValueError, match="engine must be one of"):
        RodManipulatorParams(engine="physx")


def test_a_rigid_turn_of_the_bar_adds_to_its_angle():
    """place_bar turns the bar rigidly by -10 degrees about +z (through its free joint's coordinates): the next
    measurement counts +10 in tot_ang, and the bar rests where it was put."""
    sim = RodManipulatorSim(2, params=MUJOCO)
    centre = sim.bar_markers.numpy()[:, 1].copy()
    sim.place_bar(centre, np.array([-10.0, 0.0]))
    sim.relax(0)
    assert sim.bar_angle.numpy() == pytest.approx([10.0, 0.0], abs=1e-3)
    sim.relax(5)
    assert sim.bar_markers.numpy()[:, 1] == pytest.approx(centre, abs=0.05)
