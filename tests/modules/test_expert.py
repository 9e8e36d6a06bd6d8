"""Expert-trajectory options: the RodManipulator reference table, the held waypoint sequence, batched lookup."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs.rod_manipulator.experts import direction as rod_manipulator_direction
from cgraph_envs.rod_manipulator.experts import expert_table as rod_manipulator_expert_table
from tensordict import TensorDict

from cgraph_trl.modules.expert import ExpertTrajectoryAgent

# The reference table (docs/method.md#rodmanipulator-experiment), written as (c, d | g, h; i) = action indices
# (2, 3 | 6, 7; 8): {(ms, dir): [a1, a2, a3, a4]}.
SPEC = {
    (3, +1): [(-.7, -.7, .7, .7, -1), (.7, 1, -.7, -1, -.7), (.3, 1, -.3, -1, .8), (.3, .3, -.3, -.3, 1)],
    (3, -1): [(-.7, -.7, .7, .7, -1), (.7, -.5, -.7, .5, -1), (.3, -.3, -.3, .3, .8), (.3, .1, -.3, -.1, .8)],
    (1, +1): [(.7, -.7, -.7, .7, -1), (-.7, -.5, .7, .5, -1), (-.3, -.3, .3, .3, .8), (-.3, .1, .3, -.1, .8)],
    (1, -1): [(.7, -.7, -.7, .7, -1), (-.7, 1, .7, -1, -.7), (-.3, 1, .3, -1, .8), (-.3, .3, .3, -.3, 1)],
    ("other", +1): [(-1, 0, 1, 0, -1), (.7, 0, -.7, 0, -1), (.7, 0, -.7, 0, .7), (.3, 0, -.3, 0, .7)],
    ("other", -1): [(1, 0, -1, 0, -1), (-.7, 0, .7, 0, -1), (-.7, 0, .7, 0, .7), (-.3, 0, .3, 0, .7)],
}


def spec_action(ms, direction, waypoint) -> torch.Tensor:
    c, d, g, h, i = SPEC[(ms if ms in (1, 3) else "other", direction)][waypoint]
    action = torch.zeros(9)
    action[[2, 3, 6, 7, 8]] = torch.tensor([c, d, g, h, i], dtype=torch.float32)
    return action


def test_rod_table_matches_the_reference():
    """Every (node, direction, waypoint) entry equals the reference table; unlisted entries are 0."""
    table = rod_manipulator_expert_table()
    assert table.shape == (5, 2, 4, 9)
    for node in range(5):
        for index, direction in enumerate((+1, -1)):
            for waypoint in range(4):
                torch.testing.assert_close(table[node, index, waypoint], spec_action(node, direction, waypoint))
    assert (table[..., [0, 1, 4, 5]] == 0).all()
    with pytest.raises(ValueError, match="num_nodes"):
        rod_manipulator_expert_table(3)


def test_direction_rule():
    """dir = -1 (index 1) if tot_ang > goal, else +1 (index 0); tot_ang = obs[-2], goal = obs[-1]."""
    observation = torch.zeros(3, 23)
    observation[:, 21] = torch.tensor([10.0, 90.0, 45.0])
    observation[:, 22] = torch.tensor([90.0, 10.0, 45.0])
    assert rod_manipulator_direction(observation).tolist() == [0, 1, 0]


def rod_td(start, steps, tot_ang, goal, direction=None) -> TensorDict:
    n = len(start)
    observation = torch.zeros(n, 23)
    observation[:, 21] = torch.tensor(tot_ang, dtype=torch.float32)
    observation[:, 22] = torch.tensor(goal, dtype=torch.float32)
    fields = {"observation": observation, ("option", "start_node"): torch.tensor(start),
              ("option", "steps"): torch.tensor(steps)}
    if direction is not None:
        fields[("option", "direction")] = torch.tensor(direction)
    return TensorDict(fields, batch_size=[n])


def test_hold_sequence_a1_a1_a2_a2_a3_a3_a4_a4():
    """Over its 8 steps an option plays A1 A1 A2 A2 A3 A3 A4 A4 with the direction fixed at its start."""
    agent = ExpertTrajectoryAgent(rod_manipulator_expert_table(), hold=2, direction_fn=rod_manipulator_direction)
    assert agent.option_length == 8
    td = rod_td([1], [0], tot_ang=[10.0], goal=[90.0])
    played = []
    for step in range(8):
        td = agent(td)
        played.append(td["action"][0])
        # The carried state, as the collector would move it; tot_ang crosses the goal mid-option.
        td = rod_td([1], [step + 1], tot_ang=[100.0], goal=[90.0], direction=td["next", "option", "direction"].tolist())
    expected = [spec_action(1, +1, w) for w in (0, 0, 1, 1, 2, 2, 3, 3)]
    torch.testing.assert_close(torch.stack(played), torch.stack(expected))


def test_batched_lookup_mixes_nodes_directions_and_steps():
    """One call serves envs in different start nodes, directions (fresh or carried) and steps."""
    agent = ExpertTrajectoryAgent(rod_manipulator_expert_table(), hold=2, direction_fn=rod_manipulator_direction)
    td = rod_td(start=[0, 1, 3, 4, 3, 2], steps=[0, 3, 5, 7, 0, 9], tot_ang=[5.0, 5.0, 50.0, 0.0, 80.0, 0.0],
                goal=[20.0, 20.0, 20.0, 10.0, 20.0, 10.0], direction=[1, 1, 0, 1, 0, 0])
    out = agent(td)
    # env 0: fresh (step 0) dir +1; env 1: carried -1, waypoint 1; env 2: carried +1 (tot_ang > goal ignored);
    # env 3: carried -1 on node 4 (approach rows), waypoint 3; env 4: fresh dir -1; env 5: past the end: last waypoint.
    expected = torch.stack([spec_action(0, +1, 0), spec_action(1, -1, 1), spec_action(3, +1, 2),
                            spec_action(4, -1, 3), spec_action(3, -1, 0), spec_action(2, +1, 3)])
    torch.testing.assert_close(out["action"], expected)
    assert out["option", "direction"].tolist() == [0, 1, 0, 1, 1, 0]
    assert out["next", "option", "direction"].tolist() == [0, 1, 0, 1, 1, 0]


def test_generic_table_without_direction_and_bad_input():
    """Without direction_fn the single direction row is used; bad tables and indices raise ValueError."""
    table = torch.arange(2 * 1 * 3 * 2, dtype=torch.float32).reshape(2, 1, 3, 2)
    agent = ExpertTrajectoryAgent(table, hold=1)
    out = agent(TensorDict({"observation": torch.zeros(3, 4), ("option", "start_node"): torch.tensor([0, 1, 1]),
                            ("option", "steps"): torch.tensor([2, 0, 1])}, batch_size=[3]))
    torch.testing.assert_close(out["action"], torch.stack([table[0, 0, 2], table[1, 0, 0], table[1, 0, 1]]))
    with pytest.raises(ValueError, match="table"):
        ExpertTrajectoryAgent(torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match="start nodes"):
        agent(TensorDict({"observation": torch.zeros(1, 4), ("option", "start_node"): torch.tensor([2]),
                          ("option", "steps"): torch.tensor([0])}, batch_size=[1]))
