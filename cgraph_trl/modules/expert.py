"""Expert-trajectory options: fixed waypoint sequences played as external agents
(docs/method.md#expert-options).

An expert option plays, from its start node and a direction fixed when it starts, waypoints A_1 .. A_W, each held
``hold`` actions (e.g. A1 A1 A2 A2 A3 A3 A4 A4 for four waypoints held twice, T = 8). The table and the
direction rule are the environment's (its task description offers the agent); the controller runs the option for its
``option_length`` actions, across the nodes it passes, or until it reaches its goal node.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ExpertTrajectoryAgent"]

_DIRECTION_KEY = ("option", "direction")


class ExpertTrajectoryAgent(TensorDictModuleBase):
    """Plays ``table[start_node, direction, steps // hold]``, batched over environments.

    Reads ``observation``, ``("option", "start_node")``, ``("option", "steps")`` [N] (actions already taken in the
    option, 0 on its first) and ``("option", "direction")`` [N] when present. The direction is ``direction_fn``'s on
    the option's first step and the carried one after it (fixed for the whole option; recomputed at every step where
    the key is not carried); it is written to ``("option", "direction")`` and ``("next", "option", "direction")``.
    Steps past the last waypoint keep the last waypoint. Why: docs/method.md#expert-options.

    Args:
        table: Waypoint actions, shape [num_nodes, num_directions, num_waypoints, action_dim].

    Keyword Args:
        hold: Actions each waypoint is held.
        direction_fn: Maps ``observation`` [N, obs_dim] to direction indices [N] (int64 in [0, num_directions));
            None: always direction 0.

    Example:
        >>> table = torch.zeros(5, 2, 4, 9)  # [nodes, directions, waypoints, action_dim]
        >>> ExpertTrajectoryAgent(table, hold=2).option_length
        8
    """

    def __init__(
        self,
        table: torch.Tensor,
        *,
        hold: int = 2,
        direction_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        table = torch.as_tensor(table)
        if table.ndim != 4 or 0 in table.shape:
            raise ValueError("table must have shape [num_nodes, num_directions, num_waypoints, action_dim], got "
                             f"{list(table.shape)}.")
        if not torch.isfinite(table).all():
            raise ValueError("table holds non-finite actions.")
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
            raise ValueError(f"hold must be a positive integer, got {hold!r}.")
        if direction_fn is not None and not callable(direction_fn):
            raise TypeError(f"direction_fn must be callable, got {direction_fn!r}.")
        self.register_buffer("table", table.float())
        self.hold = hold
        self.direction_fn = direction_fn
        self.num_nodes, self.num_directions, self.num_waypoints, self.action_dim = table.shape
        self.in_keys = ["observation", ("option", "start_node"), ("option", "steps"), _DIRECTION_KEY]
        self.out_keys = ["action", _DIRECTION_KEY, ("next", *_DIRECTION_KEY)]

    @property
    def option_length(self) -> int:
        """Length of one expert option [actions]: num_waypoints * hold."""
        return self.num_waypoints * self.hold

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the expert action [N, action_dim] and the option's direction [N] for every environment."""
        start = tensordict.get(("option", "start_node")).long()
        steps = tensordict.get(("option", "steps")).long()
        if start.shape != steps.shape or start.ndim != 1:
            raise ValueError(f"('option', 'start_node') and ('option', 'steps') must both have shape [N], got "
                             f"{list(start.shape)} and {list(steps.shape)}.")
        if self.direction_fn is None:
            fresh = torch.zeros_like(start)
        else:
            fresh = torch.as_tensor(self.direction_fn(tensordict.get("observation"))).long().reshape(start.shape)
        carried = tensordict.get(_DIRECTION_KEY, None)
        direction = fresh if carried is None else torch.where(steps == 0, fresh, carried.long().reshape(start.shape))
        if bool(((start < 0) | (start >= self.num_nodes) | (direction < 0) | (direction >= self.num_directions)
                 | (steps < 0)).any()):
            raise ValueError(f"start nodes must lie in [0, {self.num_nodes}), directions in [0, "
                             f"{self.num_directions}) and steps must be non-negative.")
        waypoint = torch.div(steps, self.hold, rounding_mode="floor").clamp(max=self.num_waypoints - 1)
        tensordict.set("action", self.table[start, direction, waypoint])
        tensordict.set(_DIRECTION_KEY, direction)
        tensordict.set(("next", *_DIRECTION_KEY), direction)
        return tensordict
