"""RodManipulator physics against the reference's expectations (docs/envs/rod_manipulator.md, "Checks"): the rest
state, the imposed frames, free bending, grasping into a two-finger node, an expert reconfiguration, turning the bar
by friction, Coulomb friction on the floor, the angle accounting, the floor's collision groups and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp
from cgraph_envs import RodManipulatorEnv
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN, expert_table
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams, RodManipulatorSim
from recipe_loader import load_recipe

REST = [0.0] * 8 + [-1.0]
"""Every frame straight, both bases up."""


@pytest.fixture(scope="module")
def env():
    """One single-environment env shared by the tests of this file (each test resets it)."""
    return RodManipulatorEnv(1, seed=0)


def _play(env, actions) -> list[dict[str, torch.Tensor]]:
    return [env.step_tensors(torch.tensor([action], dtype=torch.float32)) for action in actions]


def test_rest_state(env):
    """At rest the effectors sit at z = -120, -110.77, -101.54 on the finger axes, the bar centre at -142.5 within
    0.5 mm, and the reward of a rest action is -3."""
    env.reset_tensors(goal=torch.tensor([90.0]))
    out = _play(env, [REST])[-1]
    effectors = env.sim.effectors.numpy()[0]
    for finger, x in enumerate((20.0, -20.0)):
        expected = [[x, 0.0, -120.0 * (1.0 - i / 13.0)] for i in range(3)]
        assert effectors[3 * finger:3 * finger + 3] == pytest.approx(np.array(expected), abs=0.05)
    assert env.sim.bar_markers.numpy()[0, 1] == pytest.approx([0.0, 0.0, -142.5], abs=0.5)
    assert out["reward"].item() == pytest.approx(-3.0, abs=1e-6)
    assert out["bar_angle"].item() == pytest.approx(0.0, abs=1e-3)


def test_imposed_frames_track_their_commands(env):
    """After each of a series of random actions (tip angles added to the mid ones) every imposed frame's orientation
    is within 0.5 degree of its command."""
    env.reset_tensors()
    generator = torch.Generator().manual_seed(4)
    for _ in range(6):
        action = torch.rand(1, 9, generator=generator) * 2 - 1
        action[0, 8] = -1.0  # bases up: free space
        env.step_tensors(action)
        assert env.sim.frame_error.numpy().max() < 0.5


def test_free_space_bending_matches_constant_curvature(env):
    """a[2] = 0.7 (mid roll 31.5 degrees, the tip frame following) bends the upper soft part into an arc: the tip
    effector ends about 48.6 mm toward +y and 12.5 mm higher (the constant-curvature estimate of a 49 mm arc and a
    68 mm straight rest); finger 1 stays put."""
    env.reset_tensors()
    _play(env, [[0.0, 0.0, 0.7] + [0.0] * 5 + [-1.0]] * 6)
    tip = env.sim.effectors.numpy()[0, 0]
    angle = math.radians(31.5)
    radius = 49.0 / angle
    expected_y = radius * (1.0 - math.cos(angle)) + 68.0 * math.sin(angle)
    expected_rise = 120.0 - (3.0 + radius * math.sin(angle) + 68.0 * math.cos(angle))
    assert tip[1] == pytest.approx(expected_y, abs=2.0)
    assert tip[2] + 120.0 == pytest.approx(expected_rise, abs=1.5)
    assert env.sim.effectors.numpy()[0, 3] == pytest.approx([-20.0, 0.0, -120.0], abs=0.05)


def test_a_squeezing_grasp_lands_in_a_two_finger_node(env):
    """The squeeze grasp ends with finger 0 pressing the bar's +y face and finger 1 its -y face, below the top edge:
    a two-finger node of that side pairing (1 or 2: both fingers stand over the bar's centre, so which one is the
    larger along the bar, "cross" or not, is a matter of a millimetre)."""
    env.reset_tensors()
    out = _play(env, SQUEEZE_GRASP)
    assert [o["contact"].item() for o in out[:5]] == [0] * 5
    assert out[-1]["contact"].item() in (1, 2)
    centroid = env.sim.contact_centroid.numpy()[0]
    assert centroid[0, 1] > 10.0 and centroid[1, 1] < -10.0
    bar_top = env.sim.bar_markers.numpy()[0, 1, 2] + 10.0
    assert np.all(centroid[:, 2] < bar_top - 1.0)


def test_a_squeezing_grasp_turns_the_bar_by_friction(env):
    """From the grasp, swinging the fingers the opposite ways along the bar (finger 0 toward -x on the +y face,
    finger 1 toward +x on the -y face) drags the bar round counter-clockwise (tot_ang falls by more than 10 degrees)
    while both fingers keep touching it."""
    env.reset_tensors()
    start = _play(env, SQUEEZE_GRASP)[-1]["bar_angle"].item()
    out = _play(env, SQUEEZE_TURN)
    assert out[-1]["bar_angle"].item() < start - 10.0
    assert all(o["contact"].item() in (1, 2, 3, 4) for o in out)


def test_an_expert_trajectory_changes_the_node(env):
    """The reference's expert of the grasp's node (direction +1) lifts the bases to 0 (the sensors then more than 30
    mm from the bar axis: reward_dist < 0), swaps the fingers' sides and lowers them to -34 mm or more: it ends in
    another two-finger node."""
    env.reset_tensors()
    start = _play(env, SQUEEZE_GRASP)[-1]["contact"].item()
    assert start in (1, 2)
    table = expert_table()
    heights, distances, nodes = [], [], []
    for step in range(8):
        out = env.step_tensors(table[start, 0, step // 2][None])
        heights.append(float(env.sim.command.numpy()[0, 8]))
        distances.append(env.sim.sensor_distance.numpy()[0].min())
        nodes.append(out["contact"].item())
    assert max(heights) == pytest.approx(0.0, abs=1e-4) and heights[-1] <= -34.0 + 1e-3
    assert max(distances[:4]) > 30.0
    assert nodes[-1] in (1, 2, 3, 4) and nodes[-1] != start


def test_bar_sticks_below_the_friction_bound_and_slides_by_coulomb_above():
    """A horizontal force of 0.5 and 0.9 times mu m g leaves the bar in place (under 0.3 mm in 0.5 s); at 1.2 and
    1.5 times it slides as Coulomb's law says: the friction coefficient recovered from the distance is 0.7 within
    3 %."""
    checks = load_recipe("studies/check_rod_manipulator.py")
    p = RodManipulatorParams()
    ratios, moved = checks.friction_pushes(p)
    duration = checks.FRICTION_PUSH_SECONDS
    assert np.all(np.abs(moved[:2]) < 0.3e-3)
    recovered = (ratios[2:] * p.friction * p.gravity - 2.0 * moved[2:] / duration**2) / p.gravity
    assert recovered == pytest.approx([p.friction, p.friction], rel=0.03)


def test_a_rigid_clockwise_turn_adds_to_the_angle_and_can_end_the_episode():
    """Turning the bar rigidly by -10 degrees about +z adds +10 to tot_ang; with the goal at 12 the next step
    terminates with success."""
    env = RodManipulatorEnv(1, seed=0)
    env.reset_tensors(goal=torch.tensor([12.0]))
    env.sim.place_bar(env.sim.bar_markers.numpy()[:, 1], np.array([-10.0]))
    env.sim.relax(0)
    assert float(env.sim.bar_angle.numpy()[0]) == pytest.approx(10.0, abs=1e-3)
    out = env.step_tensors(torch.tensor([REST]))
    assert out["bar_angle"].item() == pytest.approx(10.0, abs=0.05)
    assert out["terminated"].item() and out["success"].item()


@pytest.mark.parametrize("finger1_floor_contact", [True, False])
def test_floor_collision_groups(finger1_floor_contact):
    """By default both fingers stand on the floor when pushed down; with the reference's groups finger 1 goes through
    it while finger 0 still stands on it (the bar moved out of the way)."""
    tip_z = load_recipe("studies/check_rod_manipulator.py").floor_tip_heights(finger1_floor_contact)
    floor = RodManipulatorParams().floor_z
    assert tip_z[0] > floor - 1.0
    if finger1_floor_contact:
        assert tip_z[1] > floor - 1.0
    else:
        assert tip_z[1] < floor - 4.0  # 40 mm down puts a free tip at -160


def test_same_seed_same_actions_same_run_on_the_cpu():
    """Two envs built alike and driven alike agree bit for bit (same machine; not a cross-machine claim)."""
    first, second = load_recipe("studies/check_rod_manipulator.py").twin_runs()
    assert first.shape == (5, 2, 23) and torch.equal(first, second)


def test_substeps_refine_the_time_step_and_keep_the_motion_timing():
    """``substeps`` alone refines the solve: the step is action_time / substeps, and the settling run lasts
    settle_time whatever the step."""
    fine = RodManipulatorParams(substeps=40)
    assert fine.dt == pytest.approx(RodManipulatorParams().dt / 4)
    assert fine.dt * fine.substeps == pytest.approx(RodManipulatorParams().action_time)
    assert fine.settle_substeps * fine.dt == pytest.approx(fine.settle_time)
    with pytest.raises(ValueError, match="action_time"):
        RodManipulatorParams(action_time=0.0)


def test_contact_penetration_matches_the_bar_height():
    """The bar pressed into the floor by a load of 20 times its weight sinks below its contact distance; the measured
    bar-floor penetration equals that sinking (from the bar centre's height, the bar flat) within 0.02 mm, in the
    loaded world only, and no finger touches anything."""
    sim = RodManipulatorSim(2)
    p = sim.params
    force = np.zeros((2, 3), dtype=np.float32)
    force[1, 2] = -20.0 * p.bar_mass * p.gravity
    sim.bar_force.assign(force)
    sim.step(wp.zeros((2, 9), dtype=float))  # every frame straight, both bases up
    depth = sim.contact_penetration()
    touching = p.floor_z + 0.5 * p.bar_size[2] + p.contact_distance
    sinking = touching - sim.bar_markers.numpy()[:, 1, 2]
    assert sinking[1] > 0.1  # the load is felt: 20 times the rest penetration at least
    assert depth["bar-floor"][1] == pytest.approx(sinking[1], abs=0.02)
    assert depth["bar-floor"][0] == pytest.approx(max(sinking[0], 0.0), abs=0.02)
    assert depth["bar-floor"][0] < 0.05
    for kind in ("finger-bar", "finger-finger", "finger-floor"):
        assert depth[kind].max() == 0.0


@pytest.mark.parametrize(("keywords", "message"), [
    ({"substeps": 0}, "substeps must be a positive int"),
    ({"iterations": 2.5}, "iterations must be a positive int"),
    ({"friction": -0.1}, "friction must be >= 0"),
    ({"contact_stiffness": 0.0}, "contact_stiffness must be > 0"),
    ({"action_time": float("nan")}, "action_time must be a finite number"),
    ({"finger_weight": 1}, "finger_weight must be a bool"),
    ({"poissons_ratio": 0.5}, r"poissons_ratio must lie in \[0, 0.5\)"),
    ({"bar_size": (80.0, 20.0)}, "bar_size must be three positive lengths"),
])
def test_bad_parameters_are_named(keywords, message):
    with pytest.raises(ValueError, match=message):
        RodManipulatorParams(**keywords)
