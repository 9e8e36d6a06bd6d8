"""Transition routing: which collected transition goes into which per-node replay buffer
(docs/method.md#transition-routing).

The :class:`TransitionRouter` is called once per collected environment step, for all N environments at once. It keeps,
per environment, the states of the running option and of the current segment (every step since the episode start or
the last node change) in tensors of shape [N, max_episode_steps, ...], and returns three flat batches of transitions,
one per agent kind, each of variable length and built with masks and boolean indexing (no loop over environments):

* internal: one transition per environment and step, owned by the Selector node i of s_t (the authors' code's step 10:
  random, internal, option and external steps alike);
* Evaluator: a one-step transition where no option runs (with the boundary penalty where the node changed), and, when
  an option ends, one transition for every state s_k the option visited, from s_k to the option's last state
  (the authors' code's steps 7, 8, 12);
* external: when the node changes from i to j in N_i, the HER-like relabelling of the segment for every candidate goal
  g in N_i \\ {i} (the authors' code's step 11, docs/method.md#her-relabelling).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["COUNTER_NAMES", "OPTION_DISCOUNT_MODES", "PENALTY_MODES", "RoutedTransitions", "TransitionRouter"]

PENALTY_MODES = ("replace", "add", "none")
"""How the boundary penalty enters a one-step Evaluator transition whose node changed: "replace" (the authors' code),
"add" (reward + penalty) or "none"."""

OPTION_DISCOUNT_MODES = ("none", "smdp")
"""How option returns are summed: "none" (the authors' code: undiscounted sum, bootstrap with gamma^1) or "smdp"
(sum_{t'} gamma^(t'-k) r_t', bootstrap with gamma^(T-k))."""

COUNTER_NAMES = (
    "internal_transitions",
    "evaluator_transitions",
    "external_transitions",
    "options_ended",
    "options_succeeded",
    "option_steps",
    "segments_dropped",
)
"""The logging counters of :meth:`TransitionRouter.counters`, each int64 [num_nodes]."""


class RoutedTransitions(NamedTuple):
    """The flat transitions of one router call, one TensorDict of batch size [M_kind] per agent kind.

    Each holds ``observation``, ``action``, ``reward`` [M, 1], ``("next", "observation")``, ``("next", "done")``
    [M, 1] (bool; success only, time-outs are not terminal), ``node`` [M] (the owner: whose buffer it goes to) and
    ``("next", "node")`` [M]. ``evaluator`` also holds ``discount_exponent`` [M, 1] (the n of gamma^n in the bootstrap:
    1 in the authors' code's mode, T - k for an SMDP option transition) and its ``action`` is the Evaluator's p
    [M, max_degree]. ``external`` also holds ``goal`` [M] (the relabelled goal node) and its observations carry the
    goal code appended: [M, obs_dim + code_dim]. ``internal`` shares memory with the step it was read from (the
    buffers copy on extend).
    """

    internal: TensorDictBase
    evaluator: TensorDictBase
    external: TensorDictBase


def _graph_goal_code(graph, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The graph's goal code, computed where the graph lives (a graph left on the CPU serves a CUDA router)."""
    device = graph.identifiers.device
    return graph.goal_code(goal.to(device), start.to(device))


class TransitionRouter:
    """Turns collected steps into internal, Evaluator (option) and external (HER-relabelled) transitions.

    Each call reads a TensorDict of batch size [N] with the step s_t -> s_{t+1} of every environment:

    * ``observation`` [N, obs_dim], ``action`` [N, action_dim], ``node`` [N] (the Selector node i of s_t);
    * ``("evaluator", "probs")`` [N, max_degree]: the Evaluator choice in effect (the option's initial p while in
      an option);
    * the option in effect for a_t, as the controller writes it: ``("option", "active")`` [N] bool,
      ``("option", "goal")``, ``("option", "start_node")`` [N] and, optionally, ``("option", "steps")`` [N] (steps
      already taken in the option; 0 on its first step);
    * ``("next", "observation")``, ``("next", "node")`` [N] (node j of s_{t+1}), ``("next", "reward")`` [N, 1],
      ``("next", "terminated")`` [N, 1] (success) and ``("next", "done")`` [N, 1] (episode end, time-outs included);
    * ``store_evaluator`` [N] or [N, 1] bool: whether Evaluator transitions may be stored at this step (False during
      the authors' code's 500-step warm-up, the authors' code's step 8).

    An option's transitions (one per step k, return R_k, p_opt its first step's p) are emitted when it ends; the
    per-env records are cleared at an episode end, a node change and an option end. Which transition goes where and
    when an option ends: docs/method.md#transition-routing.

    Args:
        graph: The :class:`~cgraph_trl.graph.ConfigurationGraph` (reads ``neighbour_index``, ``neighbour_mask``,
            ``slot_of`` and ``goal_code``: the code appended to the external agents' states, the graph's mode,
            which the external policies also use).
        num_envs: Number N of environments collected in parallel.

    Keyword Args:
        obs_dim: Observation width.
        action_dim: Action width of the low-level agents.
        max_episode_steps: Longest episode [actions]; sizes the per-env records.
        penalty: Boundary penalty of a one-step Evaluator transition whose node changed (the authors' code: -1).
        penalty_mode: One of :data:`PENALTY_MODES`.
        option_discount: One of :data:`OPTION_DISCOUNT_MODES`.
        gamma: Discount used by the "smdp" option sums.
        her_rewards: (R_step, R_succ, R_fail) of the external relabelling (the authors' config: -1, 20, -2).
        flush_segment_at_episode_end: The authors' code's ``-ft``: at an episode end without a node change, the segment
            is still stored for every candidate goal, every step with R_step and no terminal flag.
        option_lengths: The controller's fixed option length per start node (``HierarchicalController.option_lengths``;
            0: none). A fixed-length option is committed: it is not closed at a node change but when it reaches its
            goal node, when the episode ends, or when the controller stops it at its length.
        timeouts_terminal: Treat every episode end as terminal, time-outs included (the authors' code's SB3 baseline
            did; docs/method.md#sac-baseline). Off by default: a time-out is not a terminal state.
        device: Device of the records and of the returned transitions.

    Example:
        >>> from cgraph_trl.graph import ConfigurationGraph
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=4)
        >>> router = TransitionRouter(graph, 2, obs_dim=8, action_dim=1)
        >>> routed = router(step_td)  # doctest: +SKIP
        >>> buffers.internal.extend(routed.internal)  # doctest: +SKIP
    """

    def __init__(
        self,
        graph,
        num_envs: int,
        *,
        obs_dim: int,
        action_dim: int,
        max_episode_steps: int = 30,
        penalty: float = -1.0,
        penalty_mode: str = "replace",
        option_discount: str = "none",
        gamma: float = 0.99,
        her_rewards: tuple[float, float, float] = (-1.0, 20.0, -2.0),
        flush_segment_at_episode_end: bool = False,
        timeouts_terminal: bool = False,
        option_lengths: Sequence[int] | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        for name, value in (("num_envs", num_envs), ("obs_dim", obs_dim), ("action_dim", action_dim),
                            ("max_episode_steps", max_episode_steps)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if penalty_mode not in PENALTY_MODES:
            raise ValueError(f"penalty_mode must be one of {PENALTY_MODES}, got {penalty_mode!r}.")
        if option_discount not in OPTION_DISCOUNT_MODES:
            raise ValueError(f"option_discount must be one of {OPTION_DISCOUNT_MODES}, got {option_discount!r}.")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}.")
        if len(her_rewards) != 3:
            raise ValueError(f"her_rewards must be (R_step, R_succ, R_fail), got {her_rewards!r}.")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.num_envs = num_envs
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.max_episode_steps = max_episode_steps
        self.penalty = float(penalty)
        self.penalty_mode = penalty_mode
        self.option_discount = option_discount
        self.gamma = float(gamma)
        self.her_rewards = tuple(float(r) for r in her_rewards)
        self.flush_segment_at_episode_end = bool(flush_segment_at_episode_end)
        self.timeouts_terminal = bool(timeouts_terminal)
        lengths = [0] * graph.num_nodes if option_lengths is None else [int(n) for n in option_lengths]
        if len(lengths) != graph.num_nodes or min(lengths) < 0:
            raise ValueError(f"option_lengths needs {graph.num_nodes} non-negative lengths, got {option_lengths!r}.")
        self.option_lengths = torch.tensor(lengths, dtype=torch.long, device=self.device)
        self._goal_code = functools.partial(_graph_goal_code, graph)

        self.neighbour_index = torch.as_tensor(graph.neighbour_index, dtype=torch.long).to(self.device)
        self.neighbour_mask = torch.as_tensor(graph.neighbour_mask, dtype=torch.bool).to(self.device)
        self.slot_of = torch.as_tensor(graph.slot_of, dtype=torch.long).to(self.device)
        self.num_nodes, self.max_degree = self.neighbour_index.shape
        steps = torch.arange(max_episode_steps, device=self.device)
        self._steps = steps
        # gamma^e for the SMDP sums, e = 0 .. max_episode_steps - 1.
        self._gamma_powers = torch.full((max_episode_steps,), self.gamma, device=self.device) ** steps
        self._state = self._empty_state()

    # ------------------------------------------------------------------ state
    def _empty_state(self) -> dict[str, torch.Tensor]:
        n, t, dev = self.num_envs, self.max_episode_steps, self.device
        state = {
            "segment_observation": torch.zeros(n, t, self.obs_dim, device=dev),
            "segment_action": torch.zeros(n, t, self.action_dim, device=dev),
            "segment_next_observation": torch.zeros(n, t, self.obs_dim, device=dev),
            "segment_length": torch.zeros(n, dtype=torch.long, device=dev),
            "option_observation": torch.zeros(n, t, self.obs_dim, device=dev),
            "option_return": torch.zeros(n, t, device=dev),
            "option_length": torch.zeros(n, dtype=torch.long, device=dev),
            "option_probs": torch.zeros(n, self.max_degree, device=dev),
            "option_start_node": torch.zeros(n, dtype=torch.long, device=dev),
            "option_goal": torch.zeros(n, dtype=torch.long, device=dev),
        }
        for name in COUNTER_NAMES:
            state[f"counter/{name}"] = torch.zeros(self.num_nodes, dtype=torch.long, device=dev)
        return state

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copies of the per-env records and counters, so that a resumed run continues mid-episode exactly."""
        return {name: value.clone() for name, value in self._state.items()}

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Restores :meth:`state_dict` output; raises ValueError on a missing entry or a shape mismatch."""
        missing = set(self._state) - set(state_dict)
        if missing:
            raise ValueError(f"TransitionRouter.load_state_dict: missing entries {sorted(missing)}.")
        for name, value in self._state.items():
            if state_dict[name].shape != value.shape:
                raise ValueError(f"TransitionRouter.load_state_dict: {name} has shape {list(state_dict[name].shape)}, "
                                 f"expected {list(value.shape)}.")
            value.copy_(state_dict[name])

    def counters(self) -> dict[str, torch.Tensor]:
        """Copies of the logging counters, each int64 [num_nodes], indexed by the owning (start) node.

        ``internal_transitions``, ``evaluator_transitions``, ``external_transitions``: transitions emitted per buffer;
        ``options_ended``: options closed (node change, episode end, or stopped by the controller);
        ``options_succeeded``: those whose end state lies in the option's goal node; ``option_steps``: total length
        [actions] of the ended options (mean length = option_steps / options_ended); ``segments_dropped``: node
        changes to a non-neighbour (j not in N_i), whose segment is discarded.
        """
        return {name: self._state[f"counter/{name}"].clone() for name in COUNTER_NAMES}

    def reset_counters(self) -> None:
        """Zeroes the logging counters (the records are kept)."""
        for name in COUNTER_NAMES:
            self._state[f"counter/{name}"].zero_()

    def _count(self, name: str, node: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """Adds ``weight`` (default 1) per entry of ``node`` to counter ``name``."""
        counter = self._state[f"counter/{name}"]
        counter.index_add_(0, node, torch.ones_like(node) if weight is None else weight.long())

    # ------------------------------------------------------------------ call
    def __call__(self, td: TensorDictBase) -> RoutedTransitions:
        """Routes one collected step of all environments; see the class docstring for the keys read."""
        step = self._read(td)
        s = self._state
        node, next_node, done = step["node"], step["next_node"], step["done"]
        active, store = step["active"], step["store_evaluator"]
        if bool(((s["segment_length"] >= self.max_episode_steps) | (s["option_length"] >= self.max_episode_steps))
                .any()):
            raise ValueError(f"an episode ran longer than max_episode_steps={self.max_episode_steps}: the router's "
                             "records are full; raise max_episode_steps to the environment's time limit.")

        internal = self._transitions(
            observation=step["observation"], action=step["action"], reward=step["reward"],
            next_observation=step["next_observation"], terminal=step["terminated"], node=node, next_node=next_node)
        self._count("internal_transitions", node)

        # Options the controller stopped without a node change: close them with the current state as s_end.
        first_step = step["option_steps"] == 0 if step["option_steps"] is not None else torch.zeros_like(active)
        stopped = (s["option_length"] > 0) & (~active | first_step)
        late = self._close_options(stopped, store, next_observation=step["observation"], next_node=node,
                                   terminated=torch.zeros_like(stopped))

        # Record s_t in the running options and add r_t to every entry: entry k holds sum_{t'=k}^{t} r_t'.
        starting = active & (s["option_length"] == 0)
        s["option_probs"] = torch.where(starting[:, None], step["probs"], s["option_probs"])
        s["option_start_node"] = torch.where(starting, step["start_node"], s["option_start_node"])
        s["option_goal"] = torch.where(starting, step["goal"], s["option_goal"])
        position = s["option_length"]
        write = active[:, None] & (self._steps[None] == position[:, None])
        s["option_observation"] = torch.where(write[..., None], step["observation"][:, None], s["option_observation"])
        length = position + active.long()
        inside = self._steps[None] < length[:, None]
        if self.option_discount == "smdp":
            exponent = (length[:, None] - 1 - self._steps[None]).clamp(min=0)
            weight = self._gamma_powers[exponent]
        else:
            weight = torch.ones_like(s["option_return"])
        s["option_return"] = s["option_return"] + torch.where(inside, weight * step["reward"][:, None], 0.0)
        s["option_length"] = length

        # Evaluator, one-step transitions where no option runs, with the boundary penalty where the node changed.
        reward = step["reward"]
        crossed = next_node != node
        if self.penalty_mode == "replace":
            reward = torch.where(crossed, torch.full_like(reward, self.penalty), reward)
        elif self.penalty_mode == "add":
            reward = torch.where(crossed, reward + self.penalty, reward)
        stay = ~active & store
        one_step = self._transitions(
            observation=step["observation"][stay], action=step["probs"][stay], reward=reward[stay],
            next_observation=step["next_observation"][stay], terminal=step["terminated"][stay], node=node[stay],
            next_node=next_node[stay], discount_exponent=torch.ones_like(reward[stay]))
        self._count("evaluator_transitions", node[stay])
        committed = self.option_lengths[s["option_start_node"]] > 0
        crossed_out = torch.where(committed, next_node == s["option_goal"], next_node != s["option_start_node"])
        ended = active & (crossed_out | done)
        closed = self._close_options(ended, store, next_observation=step["next_observation"], next_node=next_node,
                                     terminated=step["terminated"])
        evaluator = torch.cat([one_step, late, closed], dim=0)

        # Segments: append (s_t, a_t, s_{t+1}); relabel on a node change (and at episode end with the flush).
        position = s["segment_length"]
        write = (self._steps[None] == position[:, None])[..., None]
        s["segment_observation"] = torch.where(write, step["observation"][:, None], s["segment_observation"])
        s["segment_action"] = torch.where(write, step["action"][:, None], s["segment_action"])
        s["segment_next_observation"] = torch.where(write, step["next_observation"][:, None],
                                                    s["segment_next_observation"])
        s["segment_length"] = position + 1
        neighbour = self.slot_of[node, next_node] >= 0
        self._count("segments_dropped", node[crossed & ~neighbour])
        flush = done & ~crossed & self.flush_segment_at_episode_end
        external = self._relabel(crossed & neighbour, flush, node, next_node)

        s["segment_length"] = torch.where(crossed | done, 0, s["segment_length"])
        s["option_length"] = torch.where(done, 0, s["option_length"])
        return RoutedTransitions(internal=internal, evaluator=evaluator, external=external)

    # ------------------------------------------------------------------ pieces
    def _close_options(self, mask: torch.Tensor, store: torch.Tensor, *, next_observation: torch.Tensor,
                       next_node: torch.Tensor, terminated: torch.Tensor) -> TensorDictBase:
        """Emits the all-k transitions of the options in ``mask`` (if ``store``), counts them and clears them."""
        s = self._state
        length, start = s["option_length"], s["option_start_node"]
        self._count("options_ended", start, mask)
        self._count("options_succeeded", start, mask & (next_node == s["option_goal"]))
        self._count("option_steps", start, torch.where(mask, length, 0))
        emit = (mask & store)[:, None] & (self._steps[None] < length[:, None])
        env, k = emit.nonzero(as_tuple=True)
        if self.option_discount == "smdp":
            exponent = (length[env] - k).to(s["option_return"].dtype)
        else:
            exponent = torch.ones(env.shape, device=self.device)
        transitions = self._transitions(
            observation=s["option_observation"][env, k], action=s["option_probs"][env],
            reward=s["option_return"][env, k], next_observation=next_observation[env], terminal=terminated[env],
            node=start[env], next_node=next_node[env], discount_exponent=exponent)
        self._count("evaluator_transitions", start[env])
        s["option_length"] = torch.where(mask, 0, length)
        s["option_return"] = torch.where(mask[:, None], 0.0, s["option_return"])
        return transitions

    def _relabel(self, leave: torch.Tensor, flush: torch.Tensor, node: torch.Tensor,
                 next_node: torch.Tensor) -> TensorDictBase:
        """HER-like relabelling of the segments of the envs in ``leave | flush`` for every goal in N_i \\ {i}.

        Flat order: environment, then candidate goal (slot order), then step.
        """
        s = self._state
        r_step, r_succ, r_fail = self.her_rewards
        goals = self.neighbour_index[node, 1:]
        candidate = self.neighbour_mask[node, 1:]
        length = s["segment_length"]
        emit = ((leave | flush)[:, None, None] & candidate[:, :, None]
                & (self._steps[None, None] < length[:, None, None]))
        env, slot, k = emit.nonzero(as_tuple=True)
        goal, owner, reached = goals[env, slot], node[env], next_node[env]
        last = k == length[env] - 1
        final_reward = torch.where(goal == reached, r_succ, torch.where(flush[env], r_step, r_fail))
        reward = torch.where(last, final_reward, torch.full_like(final_reward, r_step))
        code = self._goal_code(owner, goal).detach().to(device=self.device, dtype=s["segment_observation"].dtype)
        transitions = self._transitions(
            observation=torch.cat([s["segment_observation"][env, k], code], dim=-1),
            action=s["segment_action"][env, k], reward=reward,
            next_observation=torch.cat([s["segment_next_observation"][env, k], code], dim=-1),
            terminal=last & ~flush[env], node=owner, next_node=torch.where(last, reached, owner))
        transitions.set("goal", goal)
        self._count("external_transitions", owner)
        return transitions

    def _transitions(self, *, observation, action, reward, next_observation, terminal, node, next_node,
                     discount_exponent=None) -> TensorDictBase:
        """Packs flat transitions in the buffers' layout (reward, done and exponent as [M, 1])."""
        fields = {
            "observation": observation,
            "action": action,
            "reward": reward.reshape(-1, 1).float(),
            "node": node,
            "next": {
                "observation": next_observation,
                "done": terminal.reshape(-1, 1).bool(),
                "node": next_node,
            },
        }
        if discount_exponent is not None:
            fields["discount_exponent"] = discount_exponent.reshape(-1, 1).float()
        return TensorDict(fields, batch_size=[node.shape[0]], device=self.device)

    def _read(self, td: TensorDictBase) -> dict[str, torch.Tensor | None]:
        """Reads and validates one collected step; every tensor is moved to the router's device."""
        n = self.num_envs
        if td.batch_size != torch.Size([n]):
            raise ValueError(f"TransitionRouter expects a tensordict of batch size [{n}], got {list(td.batch_size)}.")

        def get(key, width=None, *, dtype=None, optional=False):
            if optional and key not in td.keys(include_nested=True):
                return None
            value = td.get(key).to(self.device)
            if width is None:
                if value.shape not in (torch.Size([n]), torch.Size([n, 1])):
                    raise ValueError(f"{key}: expected shape [{n}] or [{n}, 1], got {list(value.shape)}.")
                value = value.reshape(n)
            elif value.shape != torch.Size([n, width]):
                raise ValueError(f"{key}: expected shape [{n}, {width}], got {list(value.shape)}.")
            return value.to(dtype) if dtype is not None else value

        step = {
            "observation": get("observation", self.obs_dim, dtype=torch.float32),
            "action": get("action", self.action_dim, dtype=torch.float32),
            "node": get("node", dtype=torch.long),
            "probs": get(("evaluator", "probs"), self.max_degree, dtype=torch.float32),
            "active": get(("option", "active"), dtype=torch.bool),
            "goal": get(("option", "goal"), dtype=torch.long),
            "start_node": get(("option", "start_node"), dtype=torch.long),
            "option_steps": get(("option", "steps"), dtype=torch.long, optional=True),
            "next_observation": get(("next", "observation"), self.obs_dim, dtype=torch.float32),
            "next_node": get(("next", "node"), dtype=torch.long),
            "reward": get(("next", "reward"), dtype=torch.float32),
            "terminated": get(("next", "done") if self.timeouts_terminal else ("next", "terminated"),
                              dtype=torch.bool),
            "done": get(("next", "done"), dtype=torch.bool),
            "store_evaluator": get("store_evaluator", dtype=torch.bool),
        }
        nodes = torch.stack([step[name] for name in ("node", "next_node", "start_node", "goal")])
        if bool(((nodes < 0) | (nodes >= self.num_nodes)).any()):
            raise ValueError(f"node, ('next', 'node'), ('option', 'start_node') and ('option', 'goal') must lie in "
                             f"[0, {self.num_nodes}).")
        return step
