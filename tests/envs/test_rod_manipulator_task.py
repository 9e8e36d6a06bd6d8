"""RodManipulator task logic and kernels on synthetic inputs: action mapping, reward, success, goals, experts, the
contact-configuration rule and the angle accounting (no Newton model is built)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp
from cgraph_envs.rod_manipulator import kernels
from cgraph_envs.rod_manipulator.experts import direction, expert_table
from cgraph_envs.rod_manipulator.mdp import (
    action_to_target,
    check_action,
    compute_reward,
    compute_success,
    sample_goal,
)

wp.config.quiet = True


def test_action_mapping_is_the_reference_one():
    """Angles are 45 a degrees, the base height -20 a - 20 mm (+1 = 40 mm down), out-of-range actions are clipped."""
    action = torch.tensor([[1.0, -1.0, 0.7, 0.0, 0.2, 0.0, -0.7, 0.5, 1.0],
                           [3.0, -7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -2.0]])
    target = action_to_target(action, num_envs=2)
    assert target[0].tolist() == pytest.approx([45.0, -45.0, 31.5, 0.0, 9.0, 0.0, -31.5, 22.5, -40.0])
    assert target[1].tolist() == pytest.approx([45.0, -45.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def test_bad_actions_raise_naming_the_problem():
    """A wrong shape names the key and [num_envs, 9]; NaN or inf names the environments."""
    with pytest.raises(ValueError, match=r"'action' must have shape \[num_envs, 9\] = \[2, 9\]"):
        check_action(torch.zeros(2, 8), 2)
    bad = torch.zeros(3, 9)
    bad[1, 4] = float("nan")
    bad[2, 0] = float("inf")
    with pytest.raises(ValueError, match=r"environment\(s\) \[1, 2\]"):
        check_action(bad, 3)


def test_reward_is_three_reward_ang_plus_a_quarter_reward_dist():
    """reward = -3 |goal - tot_ang| / |goal| + sum_f min(0, (30 - d_f) / 30) / 4."""
    reward = compute_reward(torch.tensor([0.0, 45.0, 100.0]), torch.tensor([90.0, 90.0, 50.0]),
                            torch.tensor([[28.5, 28.5], [60.0, 20.0], [45.0, 75.0]]))
    expected = [-3.0, -1.5 + 0.25 * -1.0, -3.0 + 0.25 * (-0.5 - 1.5)]
    assert reward.tolist() == pytest.approx(expected)


def test_the_clipped_angle_reward_costs_no_more_than_an_untouched_bar():
    """clip_angle_reward: reward_ang >= -1, so a bar turned the wrong way (-30 for goal 90) or past twice the goal
    (200 for 90) scores as an untouched one; nearer the goal nothing changes."""
    angles, goals, near = torch.tensor([-30.0, 200.0, 45.0]), torch.full((3,), 90.0), torch.full((3, 2), 28.5)
    reference = compute_reward(angles, goals, near, distance_term=False)
    clipped = compute_reward(angles, goals, near, distance_term=False, clip_angle_reward=True)
    assert reference.tolist() == pytest.approx([-4.0, -3.0 * 110 / 90, -1.5])
    assert clipped.tolist() == pytest.approx([-3.0, -3.0, -1.5])


def test_success_uses_the_angle_rounded_to_a_tenth():
    """|goal - round(tot_ang, 1)| < 5 degrees: for goal 100, 95.06 rounds to 95.1 (success), 95.04 to 95.0 (not: the
    bound is strict), 104.94 to 104.9 (success), 105.05 to 105.0 or 105.1 (not)."""
    success = compute_success(torch.tensor([95.06, 95.04, 104.94, 105.05], dtype=torch.float64),
                              torch.full((4,), 100.0, dtype=torch.float64))
    assert success.tolist() == [True, False, True, False]


def test_goals_are_seeded_integers_from_1_to_359():
    """The goal draw covers [1, 359] with integers only and repeats under the same seed."""
    goals = sample_goal(torch.Generator().manual_seed(3), 20000)
    assert goals.min().item() == 1.0 and goals.max().item() == 359.0
    assert torch.equal(goals, goals.round())
    assert torch.equal(goals, sample_goal(torch.Generator().manual_seed(3), 20000))


def test_expert_table_holds_the_reference_rows():
    """Rows of the reference table (finger 0's mid roll and pitch, finger 1 mirrored, base), as the reference lists
    them for nodes 3 and 1 and the approach rows."""
    table = expert_table()
    assert table.shape == (5, 2, 4, 9)
    # node 3, dir +1, waypoint a2 = (.7, 1 | -.7, -1; -.7)
    assert table[3, 0, 1].tolist() == pytest.approx([0, 0, 0.7, 1.0, 0, 0, -0.7, -1.0, -0.7])
    # node 1, dir -1, waypoint a4 = (-.3, .3 | .3, -.3; 1)
    assert table[1, 1, 3].tolist() == pytest.approx([0, 0, -0.3, 0.3, 0, 0, 0.3, -0.3, 1.0])
    # every other node, dir -1, waypoint a1 = (1, 0 | -1, 0; -1)
    for node in (0, 2, 4):
        assert table[node, 1, 0].tolist() == pytest.approx([0, 0, 1.0, 0, 0, 0, -1.0, 0, -1.0])
    assert torch.all(table[..., [0, 1, 4, 5]] == 0)
    with pytest.raises(ValueError, match="num_nodes"):
        expert_table(3)


def test_direction_is_plus_one_up_to_the_goal():
    """dir index 0 (+1) while tot_ang <= goal, 1 (-1) past it."""
    observation = torch.zeros(3, 23)
    observation[:, 21] = torch.tensor([10.0, 90.0, 91.0])
    observation[:, 22] = 90.0
    assert direction(observation).tolist() == [0, 0, 1]


def _label(centroids: list[tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]],
           yaw_deg: float = 0.0) -> list[int]:
    """The label kernel on one world per entry: finger contact centroids [mm] (None: no contact) around a bar at the
    origin, z = 0, turned by yaw about z."""
    n = len(centroids)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    markers = np.tile(np.array([[-40.0 * c, -40.0 * s, 0.0], [0.0, 0.0, 0.0], [40.0 * c, 40.0 * s, 0.0]]), (n, 1, 1))
    sums = np.zeros((n, 2, 3), dtype=np.float32)
    counts = np.zeros((n, 2), dtype=np.int32)
    for w, pair in enumerate(centroids):
        for f, point in enumerate(pair):
            if point is not None:
                sums[w, f] = 2.0 * np.array(point)  # two contact points averaging to the centroid
                counts[w, f] = 2
    label = wp.zeros(n, dtype=wp.int32)
    centroid = wp.zeros((n, 2), dtype=wp.vec3)
    wp.launch(kernels.label_contact_configuration, dim=n,
              inputs=[wp.array(sums, dtype=wp.vec3), wp.array(counts, dtype=wp.int32),
                      wp.array(markers.astype(np.float32), dtype=wp.vec3), 6.0, 16.0, 11.0],
              outputs=[centroid, label])
    return label.numpy().tolist()


def test_contact_rule_gives_the_reference_nodes():
    """Finger 0 on the +n side and at smaller 'along' is node 1 (cross), larger 'along' node 2; mirrored sides give 3
    and 4; one finger, same sides, too near / far in-plane or too high is node 0."""
    side = 11.5
    assert _label([((-15.0, side, 0.0), (15.0, -side, 0.0)),      # side0 >= 0 > side1, along0 <= along1
                   ((15.0, side, 0.0), (-15.0, -side, 0.0)),      # along0 > along1
                   ((-15.0, -side, 0.0), (15.0, side, 0.0)),      # side0 < 0 <= side1
                   ((15.0, -side, 0.0), (-15.0, side, 0.0)),
                   ((15.0, side, 0.0), None),                      # one finger only
                   ((15.0, side, 0.0), (-15.0, side, 0.0)),       # same side
                   ((15.0, 5.0, 0.0), (-15.0, -side, 0.0)),       # dxy below 6
                   ((15.0, 17.0, 0.0), (-15.0, -side, 0.0)),      # dxy above 16
                   ((15.0, side, 11.5), (-15.0, -side, 0.0))]) == [1, 2, 3, 4, 0, 0, 0, 0, 0]


def test_contact_rule_follows_the_bar_axis():
    """With the bar turned by 120 degrees, G and D swap (the smaller-x end is B) and the sides rotate with it."""
    yaw = math.radians(120.0)
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    normal = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # z x (B - A) / |B - A|
    # v = (D - G) / |D - G| = -axis, n = z x v = -normal: finger 0 at +normal is on the -n side
    finger0 = tuple(10.0 * axis + 11.5 * normal)
    finger1 = tuple(-10.0 * axis - 11.5 * normal)
    # side0 < 0 <= side1; along0 = (c0 - G) . v with v = -axis: finger 0 (at +axis) has the smaller 'along'
    assert _label([(finger0, finger1)], yaw_deg=120.0) == [3]


def _angle_after(markers_deg: list[float], *, tilt_second: float = 0.0) -> float:
    """tot_ang after the bar's in-plane heading goes through ``markers_deg`` (degrees about +z), starting at 0, the
    bar tilted out of the plane by ``tilt_second`` [rad] from the second heading on."""
    normal = wp.zeros(1, dtype=wp.vec3d)
    angle = wp.zeros(1, dtype=wp.float64)
    for step, heading in enumerate(markers_deg):
        h, tilt = math.radians(heading), tilt_second if step > 0 else 0.0
        end = 40.0 * np.array([math.cos(h) * math.cos(tilt), math.sin(h) * math.cos(tilt), math.sin(tilt)])
        markers = wp.array(np.stack([-end, np.zeros(3), end])[None].astype(np.float32), dtype=wp.vec3)
        wp.launch(kernels.accumulate_bar_angle, dim=1, inputs=[markers, 1 if step == 0 else 0], outputs=[normal, angle])
    return float(angle.numpy()[0])


def test_a_clockwise_turn_adds_to_the_angle():
    """A rigid -10 degree turn about +z (clockwise seen from above) adds +10; turning back removes it; the angle
    accumulates past 180 degrees."""
    assert _angle_after([0.0, -10.0]) == pytest.approx(10.0, abs=1e-4)
    assert _angle_after([0.0, -10.0, 0.0]) == pytest.approx(0.0, abs=1e-4)
    assert _angle_after([0.0, 5.0]) == pytest.approx(-5.0, abs=1e-4)
    assert _angle_after([-40.0 * k for k in range(8)]) == pytest.approx(280.0, abs=1e-3)


def test_a_tilted_bar_shortens_the_normal_as_in_the_reference():
    """n is not renormalised: a turn of a tilted bar counts arccos(cos(tilt) cos(turn)) (the reference's arithmetic),
    and a tilt alone counts nothing (the sign of a zero cross product is 0)."""
    tilt = 0.3
    assert _angle_after([0.0, 0.0], tilt_second=tilt) == pytest.approx(0.0, abs=1e-6)
    expected = math.degrees(math.acos(math.cos(tilt) * math.cos(math.radians(10.0))))
    assert _angle_after([0.0, -10.0], tilt_second=tilt) == pytest.approx(expected, abs=1e-3)
