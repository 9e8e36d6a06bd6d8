"""The authors' code's expert trajectories of RodManipulator: the waypoint table and the direction rule.

An expert option plays, from the contact-configuration node it starts in and a direction fixed when it starts
(+1 when tot_ang <= goal, else -1), four waypoint actions A1..A4, each held two actions (A1 A1 A2 A2 A3 A3 A4 A4): lift
both fingers while swinging their mid sections apart, swap their sides, lower them and squeeze the bar in a new
configuration (``docs/envs/rod_manipulator.md#expert-trajectories``). Nodes 1 and 3 (the two "cross" grasps) have
their own rows; every other node uses the approach rows. The kit's generic ``ExpertTrajectoryAgent`` plays the table.

Example:
    >>> table = expert_table()
    >>> table.shape, table[0, 0, 0].tolist()
    (torch.Size([5, 2, 4, 9]), [0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0])
"""

from __future__ import annotations

import torch

__all__ = ["CENTRED_PITCH", "EXPERT_HOLD", "SQUEEZE_GRASP", "SQUEEZE_TURN", "direction", "expert_table",
           "squeeze_action"]

EXPERT_HOLD = 2
"""Actions each waypoint is held (the authors' code's A1 A1 A2 A2 A3 A3 A4 A4)."""

# (a2, a3, a8) of A1..A4: finger 0's mid roll and pitch and the base height; finger 1's mid frame mirrors finger 0's
# (a6 = -a2, a7 = -a3) and the tip entries stay 0. First index: direction +1, then -1.
_APPROACH = (((-1.0, 0.0, -1.0), (0.7, 0.0, -1.0), (0.7, 0.0, 0.7), (0.3, 0.0, 0.7)),
             ((1.0, 0.0, -1.0), (-0.7, 0.0, -1.0), (-0.7, 0.0, 0.7), (-0.3, 0.0, 0.7)))
_ROWS = {
    1: (((0.7, -0.7, -1.0), (-0.7, -0.5, -1.0), (-0.3, -0.3, 0.8), (-0.3, 0.1, 0.8)),
        ((0.7, -0.7, -1.0), (-0.7, 1.0, -0.7), (-0.3, 1.0, 0.8), (-0.3, 0.3, 1.0))),
    3: (((-0.7, -0.7, -1.0), (0.7, 1.0, -0.7), (0.3, 1.0, 0.8), (0.3, 0.3, 1.0)),
        ((-0.7, -0.7, -1.0), (0.7, -0.5, -1.0), (0.3, -0.3, 0.8), (0.3, 0.1, 0.8))),
}


def direction(observation: torch.Tensor) -> torch.Tensor:
    """The authors' code's ``dir`` as an index: 0 (+1) if tot_ang <= goal, 1 (-1) if tot_ang > goal.

    Args:
        observation: RodManipulator observations [N, 23]; tot_ang [deg] at index 21, the goal [deg] at 22.

    Returns:
        Direction indices, int64 [N].
    """
    return (observation[..., -2] > observation[..., -1]).long()


def expert_table(num_nodes: int = 5) -> torch.Tensor:
    """The waypoint actions, shape [num_nodes, 2 directions, 4 waypoints, 9].

    Args:
        num_nodes: Nodes of the graph (at least 4, so that nodes 1 and 3 exist).
    """
    if isinstance(num_nodes, bool) or not isinstance(num_nodes, int) or num_nodes < 4:
        raise ValueError(f"num_nodes must be an integer >= 4 (nodes 1 and 3 have their own rows), got {num_nodes!r}")
    rows = torch.tensor([_ROWS.get(node, _APPROACH) for node in range(num_nodes)])  # [num_nodes, 2, 4, 3]
    table = torch.zeros(num_nodes, 2, 4, 9)
    table[..., 2], table[..., 3], table[..., 8] = rows[..., 0], rows[..., 1], rows[..., 2]
    table[..., 6], table[..., 7] = -rows[..., 0], -rows[..., 1]
    return table


def squeeze_action(mid_roll: float, base: float, pitch: float = 0.0, lean: float = 0.0) -> list[float]:
    """A symmetric two-finger action (not from the authors' code: the scripted grasp of the checks).

    Finger 0's mid frame rolls by ``mid_roll`` (toward +y) and its tip frame rolls back past vertical by ``lean``
    (its lower end toward the bar); finger 1 mirrors it (toward -y); ``pitch`` swings finger 0's mid frame toward -x
    and finger 1's toward +x, their tip frames pitched back to vertical in x; both bases go to -20 base - 20 mm.
    """
    tip_roll = -mid_roll - lean
    return [tip_roll, -pitch, mid_roll, pitch, -tip_roll, pitch, -mid_roll, -pitch, base]


CENTRED_PITCH = 0.43
"""Mid pitch (the tip pitched back) that brings both fingers' lower ends over the bar's centre (x = 0)."""
SQUEEZE_GRASP: tuple[list[float], ...] = tuple(
    [squeeze_action(0.7, -1.0, CENTRED_PITCH)] * 2 + [squeeze_action(0.7, 0.5, CENTRED_PITCH)] * 3
    + [squeeze_action(0.33, 0.5, CENTRED_PITCH, lean=0.2)] * 3)
"""The checks' grasp from the rest state: open the fingers (S-shaped, the lower ends about 32 mm off the bar axis,
over its centre), lower them to -30 mm beside the bar, close them with their lower ends leaning in, so that each
presses the side face it stands at below the top edge (finger 0 the +y face). Standing over the centre matters: two
fingers pressing opposite faces at different x make a couple that spins the bar out of the grip."""
SQUEEZE_TURN: tuple[list[float], ...] = tuple(
    squeeze_action(0.33, 0.5, CENTRED_PITCH + swing, lean=0.2) for swing in (0.1, 0.2, 0.3))
"""The checks' turn from that grasp: the fingers swing the opposite ways along the bar (finger 0 toward -x on the +y
face), and friction drags the bar round counter-clockwise. Chaotic: the grasp sits on the node 1 / node 2 boundary,
so a 1e-6 change of the grasp's and the turn's actions moves the end angle by degrees (docs/envs/rod_manipulator.md)."""
