"""The hierarchical controller: Selector, Evaluator, options and per-node agents as one tensordict module.

One call decides the action of N environments at once, each possibly in a different node and a different option
(docs/method.md#control-loop, steps 1-4):

1. the Selector labels the state with a node ``i``;
2. an active option ends when ``i`` differs from the option's start node, or, for a fixed-length option (an expert
   trajectory, which may cross other nodes on its way), when it has run its length or reached its goal node; every
   option ends at an episode start (``is_init`` from torchrl's ``InitTracker``);
3. the environments that are not in an option query the Evaluator; the chosen slot gives a goal node, and a goal
   other than ``i`` starts an option;
4. the action comes from node ``i``'s internal agent where the environment stays, and from node ``i``'s external agent
   (towards the goal) where it is in an option.

The option state is carried by the collector: the controller writes the option in effect for ``a_t`` under
``("option", ...)`` and the advanced state (one more step) under ``("next", "option", ...)``, which ``EnvBase.step``
keeps in the ``"next"`` tensordict and ``step_mdp`` moves to the root of the following step, as ``LSTMModule`` does
for its recurrent state. :meth:`HierarchicalController.make_primer` registers these keys in the environment's specs
(and zeroes them at reset).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["HierarchicalController", "OPTION_KEYS", "one_node_controller"]

OPTION_KEYS: tuple[tuple[str, str], ...] = (
    ("option", "active"),
    ("option", "start_node"),
    ("option", "goal"),
    ("option", "steps"),
    ("option", "probs"),
)
"""The option state carried from step to step (docs/architecture.md, "Graph and controller keys")."""

_EVALUATOR_KEYS = (("evaluator", "probs"), ("evaluator", "slot"), ("evaluator", "goal"), ("evaluator", "log_prob"))
_DETERMINISTIC = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


def _distinct_modules(agents: Sequence[nn.Module | None]) -> list[tuple[nn.Module, torch.Tensor]]:
    """Groups a per-node agent assignment by module: (module, node mask [num_nodes]) for each distinct module."""
    groups: dict[int, tuple[nn.Module, torch.Tensor]] = {}
    for node, agent in enumerate(agents):
        if agent is None:
            continue
        if id(agent) not in groups:
            groups[id(agent)] = (agent, torch.zeros(len(agents), dtype=torch.bool))
        groups[id(agent)][1][node] = True
    return list(groups.values())


class HierarchicalController(TensorDictModuleBase):
    """The configuration-graph controller, runnable as a torchrl collector's policy.

    Args:
        graph: the ``ConfigurationGraph`` (uses ``neighbour_index`` and ``neighbour_mask``, [num_nodes, max_degree]).
        selector: a tensordict module writing ``"node"`` [N] (and ``"node_probs"``) from the state.
        evaluator: a tensordict module writing ``("evaluator", "probs")`` [N, max_degree], ``("evaluator", "slot")``,
            ``("evaluator", "goal")`` and ``("evaluator", "log_prob")`` [N] for the node in ``"node"``; ``None``
            always stays (slot 0), as the Evaluator of a one-node graph ``[[0]]`` (the SAC baseline) would.
        internal_agents: one module per node (the same module may serve several nodes, e.g. a stacked SAC policy
            reading ``"node"``, or a QP agent for node 1 only); each writes ``"action"`` [N, action_dim].
        external_agents: one module (or ``None`` for a node with no neighbour but itself) per node; each writes
            ``"action"`` towards the goal in ``("option", "goal")``.

    Keyword Args:
        action_spec: the environment's action spec; its bounds give the uniform actions of the random phase.
        option_lengths: a fixed option length [actions] per node's external agent (0 for none: the option runs
            until the node changes). Defaults to each external agent's ``option_length`` attribute, else 0.
        warmup_policy: a tensordict module writing ``"action"`` that replaces the uniform actions of the random
            phase (a task's scripted demonstrator: the warm-up then fills the buffers with its transitions); None:
            uniform actions.
        warmup_agents: in the random phase the agents act and only the Evaluator is random (the trainer then
            stores its transitions). Excludes ``warmup_policy``.
        warmup_evaluator: a tensordict module writing the Evaluator's keys (a task's hand-set rule) that makes the
            random phase's choices in the first ``warmup_evaluator_share`` of the environments (by index); implies
            ``warmup_agents``. Excludes ``warmup_policy``.
        warmup_evaluator_share: that share, in [0, 1] (rounded half up to whole environments).

    Sampling follows torchrl's ``set_exploration_type``: ``RANDOM`` (the collector's default) samples, any other type
    (or none set) is deterministic and passes the type on to the Selector, Evaluator and agents.

    Attributes:
        random_phase: while ``True`` (the trainer's warm-up) and sampling stochastically, the warm-up of
            docs/method.md#control-loop runs (why the variants: Decisions 8, 9 and 12 there).
        track_counters: whether calls update the logging counters (the trainer turns it off for evaluation).

    Example:
        >>> controller = HierarchicalController(graph, selector, evaluator, [internal] * 3, [external] * 3,
        ...                                     action_spec=env.action_spec)  # doctest: +SKIP
        >>> env = TransformedEnv(base_env, Compose(InitTracker(), controller.make_primer()))  # doctest: +SKIP
        >>> td = controller(env.reset())  # doctest: +SKIP
    """

    def __init__(
        self,
        graph,
        selector: nn.Module,
        evaluator: nn.Module | None,
        internal_agents: Sequence[nn.Module],
        external_agents: Sequence[nn.Module | None],
        *,
        action_spec: TensorSpec,
        option_lengths: Sequence[int] | None = None,
        warmup_policy: nn.Module | None = None,
        warmup_agents: bool = False,
        warmup_evaluator: nn.Module | None = None,
        warmup_evaluator_share: float = 1.0,
    ) -> None:
        super().__init__()
        warmup_agents = warmup_agents or warmup_evaluator is not None
        if warmup_agents and warmup_policy is not None:
            raise ValueError("warmup_agents (the agents act in the random phase, as a warmup_evaluator's choices "
                             "need) excludes a warmup_policy")
        if not 0.0 <= warmup_evaluator_share <= 1.0:
            raise ValueError(f"warmup_evaluator_share must lie in [0, 1], got {warmup_evaluator_share}")
        neighbour_index = torch.as_tensor(graph.neighbour_index, dtype=torch.long)
        neighbour_mask = torch.as_tensor(graph.neighbour_mask, dtype=torch.bool)
        num_nodes, max_degree = neighbour_index.shape
        if len(internal_agents) != num_nodes or len(external_agents) != num_nodes:
            raise ValueError(
                f"internal_agents and external_agents need one entry per node ({num_nodes}); got "
                f"{len(internal_agents)} and {len(external_agents)}"
            )
        if any(agent is None for agent in internal_agents):
            raise ValueError("every node needs an internal agent (the Evaluator may always choose to stay)")
        degree = neighbour_mask.sum(-1)
        for node, agent in enumerate(external_agents):
            if agent is None and degree[node] > 1:
                raise ValueError(f"node {node} has neighbours but no external agent")
        if option_lengths is None:
            option_lengths = [int(getattr(agent, "option_length", 0) or 0) for agent in external_agents]
        if len(option_lengths) != num_nodes or any(length < 0 for length in option_lengths):
            raise ValueError(f"option_lengths needs {num_nodes} non-negative lengths, got {option_lengths}")
        self.num_nodes, self.max_degree = int(num_nodes), int(max_degree)
        self.node_names = tuple(getattr(graph, "names", None) or (str(k) for k in range(num_nodes)))
        self.selector = selector
        self.evaluator = evaluator
        self.agents = nn.ModuleList([m for m, _ in _distinct_modules(list(internal_agents) + list(external_agents))])
        self._internal_groups = _distinct_modules(internal_agents)
        self._external_groups = _distinct_modules(external_agents)
        self.register_buffer("neighbour_index", neighbour_index)
        self.register_buffer("neighbour_mask", neighbour_mask)
        self.register_buffer("option_lengths", torch.as_tensor(list(option_lengths), dtype=torch.long))
        for index, (_, mask) in enumerate(self._internal_groups):
            self.register_buffer(f"_internal_mask_{index}", mask)
        for index, (_, mask) in enumerate(self._external_groups):
            self.register_buffer(f"_external_mask_{index}", mask)
        low = torch.as_tensor(action_spec.space.low, dtype=torch.float32)
        high = torch.as_tensor(action_spec.space.high, dtype=torch.float32)
        self.action_shape = tuple(action_spec.shape[-1:])
        self.register_buffer("action_low", low.reshape(-1, *self.action_shape)[0].clone())
        self.register_buffer("action_high", high.reshape(-1, *self.action_shape)[0].clone())
        self._carried = self._carried_option_specs()
        self._register_counters()
        self.random_phase = False
        self.track_counters = True
        self.warmup_policy = warmup_policy
        self.warmup_agents = bool(warmup_agents)
        self.warmup_evaluator = warmup_evaluator
        self.warmup_evaluator_share = float(warmup_evaluator_share)
        modules = (selector, *([] if evaluator is None else [evaluator]), *self.agents,
                   *(module for module in (warmup_policy, warmup_evaluator) if module is not None))
        agent_in_keys = {key for module in modules for key in getattr(module, "in_keys", [])}
        carried_next = (key for key in self._own_out_keys() if key[0] == "next")
        produced = {"node", "node_probs", "action", *_EVALUATOR_KEYS, *carried_next}
        self.in_keys = sorted({"observation", "is_init", *OPTION_KEYS, *self._carried, *agent_in_keys} - produced,
                              key=str)
        self.out_keys = sorted(self._own_out_keys(), key=str)

    # ------------------------------------------------------------------ keys and specs
    def _carried_option_specs(self) -> dict:
        """Option keys an agent carries itself (``("next", "option", name)`` in its out_keys, e.g. an expert's
        direction), with the agent's ``carried_specs[name]`` or an int64 scalar spec."""
        carried = {}
        for module in self.agents:
            for key in getattr(module, "out_keys", []):
                if isinstance(key, tuple) and len(key) == 3 and key[:2] == ("next", "option") \
                        and key[1:] not in OPTION_KEYS:
                    carried[key[1:]] = getattr(module, "carried_specs", {}).get(
                        key[2], Unbounded(shape=(), dtype=torch.long))
        return carried

    def _own_out_keys(self) -> set:
        option_keys = {*OPTION_KEYS, *self._carried}
        return {"node", "node_probs", "action", *_EVALUATOR_KEYS, *option_keys, *(("next", *k) for k in option_keys)}

    def _option_specs(self, device: torch.device | str | None = None) -> dict:
        return {
            **{key: spec.clone().to(device) if device is not None else spec.clone()
               for key, spec in self._carried.items()},
            ("option", "active"): Categorical(2, shape=(), dtype=torch.bool, device=device),
            ("option", "start_node"): Unbounded(shape=(), dtype=torch.long, device=device),
            ("option", "goal"): Unbounded(shape=(), dtype=torch.long, device=device),
            ("option", "steps"): Unbounded(shape=(), dtype=torch.long, device=device),
            ("option", "probs"): Unbounded(shape=(self.max_degree,), device=device),
        }

    @property
    def spec(self) -> Composite:
        """The specs of the controller's outputs, on the controller's device.

        A torchrl collector preallocates its rollout from them (``spec.zero()``), so they must follow the controller
        when it moves: specs made once at construction would stay on the CPU, and a CUDA rollout stacked into that
        buffer fails.
        """
        device = self.neighbour_index.device
        specs = {
            "node": Unbounded(shape=(), dtype=torch.long),
            "node_probs": Unbounded(shape=(self.num_nodes,)),
            "action": Unbounded(shape=self.action_shape),
            ("evaluator", "probs"): Unbounded(shape=(self.max_degree,)),
            ("evaluator", "slot"): Unbounded(shape=(), dtype=torch.long),
            ("evaluator", "goal"): Unbounded(shape=(), dtype=torch.long),
            ("evaluator", "log_prob"): Unbounded(shape=()),
        }
        for key, spec in self._option_specs().items():
            specs[key] = spec
            specs[("next", *key)] = spec.clone()
        return Composite(specs).to(device)

    def make_primer(self, device: torch.device | str | None = None) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` declaring the option keys in the env's specs (zeros = no option) at reset.

        Append it (after an ``InitTracker``) to the training and evaluation envs, so that ``step_mdp`` carries
        ``("next", "option", ...)`` to the next step and partial resets clear the option of the reset envs.
        ``device``: the env's (the primer makes its zeros there; torchrl does not move them to the env's device).
        """
        return TensorDictPrimer(self._option_specs(device), expand_specs=True)

    # ------------------------------------------------------------------ counters
    def _register_counters(self) -> None:
        n = self.num_nodes
        self.register_buffer("node_steps", torch.zeros(n, dtype=torch.long))
        self.register_buffer("evaluator_choices", torch.zeros(n, n, dtype=torch.long))
        self.register_buffer("options_started", torch.zeros(n, n, dtype=torch.long))
        self.register_buffer("options_ended_from", torch.zeros(n, dtype=torch.long))
        self.register_buffer("options_reached_from", torch.zeros(n, dtype=torch.long))
        for name in ("options_reached_goal", "options_left_elsewhere", "options_timed_out", "options_interrupted",
                     "option_length_total"):
            self.register_buffer(name, torch.zeros((), dtype=torch.long))

    def counters(self) -> dict[str, torch.Tensor]:
        """Copies of the logging counters since the last :meth:`reset_counters`.

        ``node_steps`` [num_nodes]: controller steps per Selector node; ``evaluator_choices`` [num_nodes, num_nodes]:
        Evaluator queries in node i that chose node j (j = i: stay); ``options_started`` [i, goal]; options that ended
        in their goal node, in another node, by reaching their fixed length, or at an episode end; the total
        length [actions] of the ended options; and per start node [num_nodes] the options that ended
        (``options_ended_from``) and those of them that reached their goal (``options_reached_from``).
        """
        names = ("node_steps", "evaluator_choices", "options_started", "options_ended_from", "options_reached_from",
                 "options_reached_goal",
                 "options_left_elsewhere", "options_timed_out", "options_interrupted", "option_length_total")
        return {name: getattr(self, name).clone() for name in names}

    def reset_counters(self) -> None:
        """Zeroes the logging counters (e.g. after a collector's trial call)."""
        for value in self.counters():
            getattr(self, value).zero_()

    def _count(self, node, queried, goal, started, ended, reached, left, timed_out, interrupted, steps, start):
        """Adds one call to the counters; index_add_ into fixed sizes (no host sync, unlike bincount on CUDA)."""
        n = self.num_nodes
        self.options_ended_from.index_add_(0, start, (ended & ~interrupted).long())
        self.options_reached_from.index_add_(0, start, (ended & reached).long())
        self.node_steps.index_add_(0, node, torch.ones_like(node))
        self.evaluator_choices.view(-1).index_add_(0, node * n + goal, queried.long())
        self.options_started.view(-1).index_add_(0, node * n + goal, started.long())
        self.options_reached_goal += (ended & reached).sum()
        self.options_left_elsewhere += (ended & left & ~reached).sum()
        self.options_timed_out += (ended & timed_out).sum()
        self.options_interrupted += (ended & interrupted).sum()
        self.option_length_total += torch.where(ended, steps, 0).sum()

    # ------------------------------------------------------------------ forward
    def _staying_evaluator(self, node: torch.Tensor) -> dict[str, torch.Tensor]:
        """The choice "stay" (slot 0, p one-hot on it) for every env, used when no Evaluator is given."""
        probs = torch.zeros(*node.shape, self.max_degree, device=node.device)
        probs[..., 0] = 1.0
        return {"probs": probs, "slot": torch.zeros_like(node), "goal": node,
                "log_prob": torch.zeros(node.shape, device=node.device)}

    def _random_evaluator(self, node: torch.Tensor) -> dict[str, torch.Tensor]:
        """The warm-up Evaluator: p = softmax(z), z ~ N(0, I) over node i's valid slots (zero on padding)."""
        mask = self.neighbour_mask[node]
        logits = torch.randn(mask.shape, device=node.device).masked_fill(~mask, float("-inf"))
        probs = torch.softmax(logits, dim=-1)
        slot = probs.argmax(-1)
        return {"probs": probs, "slot": slot, "goal": self.neighbour_index[node, slot],
                "log_prob": torch.zeros(node.shape, device=node.device)}

    def _warmup_choice(self, td: TensorDictBase, node: torch.Tensor) -> dict[str, torch.Tensor]:
        """The random phase's Evaluator: the ``warmup_evaluator``'s choice in the first ``warmup_evaluator_share``
        of the environments, the random one (:meth:`_random_evaluator`) in the others."""
        random = self._random_evaluator(node)
        if self.warmup_evaluator is None:
            return random
        ruled = self.warmup_evaluator(td.select(*self.warmup_evaluator.in_keys, strict=False))
        ruled_envs = int(self.warmup_evaluator_share * node.shape[0] + 0.5)  # half up: one env of two at 0.5
        by_rule = torch.arange(node.shape[0], device=node.device) < ruled_envs
        return {name: torch.where(by_rule.view(-1, *[1] * (value.dim() - 1)),
                                  ruled.get(("evaluator", name)).to(value.dtype), value)
                for name, value in random.items()}

    def _act(self, groups, masks, td: TensorDictBase, node: torch.Tensor, action: torch.Tensor,
             where: torch.Tensor) -> torch.Tensor:
        """Runs each distinct agent module on the whole batch and keeps its action where ``node`` (the env's node, or
        its option's start node) is one of the module's.

        Option keys the agent carries itself (:meth:`_carried_option_specs`) are merged into ``td`` the same way.
        """
        for (module, _), node_mask in zip(groups, masks, strict=True):
            proposal = module(td.copy())
            use = node_mask[node] & where
            action = torch.where(use.unsqueeze(-1), proposal.get("action").to(action.dtype), action)
            for key in self._carried:
                for nested in (key, ("next", *key)):
                    if nested in getattr(module, "out_keys", []):
                        value = proposal.get(nested)
                        mask = use.view(-1, *([1] * (value.ndim - 1)))
                        td.set(nested, torch.where(mask, value, td.get(nested)) if nested in td.keys(True) else value)
        return action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes node, Evaluator choice, option state (at s_t and advanced) and action for every env, in place."""
        td = tensordict
        batch = td.batch_size
        if len(batch) != 1:
            raise ValueError(f"HierarchicalController expects a tensordict with batch size [N], got {list(batch)}")
        device = td.device if td.device is not None else td.get("observation").device
        # Outside any set_exploration_type context, torchrl's convention (and the agents') is deterministic.
        stochastic = exploration_type() not in (*_DETERMINISTIC, None)
        random_phase = self.random_phase and stochastic

        self.selector(td)
        node = td.get("node").long()
        if node.shape != batch or ((node < 0) | (node >= self.num_nodes)).any():
            raise ValueError(f"the Selector must write 'node' of shape {list(batch)} with values in [0, "
                             f"{self.num_nodes}), got shape {list(node.shape)} and values {node.unique().tolist()}")
        zeros_long = torch.zeros(batch, dtype=torch.long, device=device)
        prior_active = td.get(("option", "active"), torch.zeros(batch, dtype=torch.bool, device=device)).bool()
        start = td.get(("option", "start_node"), zeros_long).long()
        goal = td.get(("option", "goal"), zeros_long).long()
        steps = td.get(("option", "steps"), zeros_long).long()
        probs = td.get(("option", "probs"), torch.zeros(*batch, self.max_degree, device=device))
        is_init = td.get("is_init", torch.zeros(*batch, 1, dtype=torch.bool, device=device)).reshape(batch).bool()

        # (2) option termination, or a new episode. An option without a length ends at the first node change; a
        # fixed-length one (an expert trajectory) is committed: it crosses the nodes on its way (a re-grasp lifts the
        # fingers through "no contact") and ends at its length, or earlier on reaching its goal node.
        length = self.option_lengths[start]
        committed = length > 0
        timed_out = committed & (steps >= length)
        left = node != start
        ended = prior_active & (is_init | timed_out | torch.where(committed, node == goal, left))
        active = prior_active & ~ended

        # (3) the Evaluator, for the envs not in an option.
        if self.evaluator is None:
            choice = self._staying_evaluator(node)
        elif random_phase:
            choice = self._warmup_choice(td, node)
        else:
            self.evaluator(td)
            choice = {name: td.get(("evaluator", name)) for name in ("probs", "slot", "goal", "log_prob")}
        queried = ~active
        chosen_goal = choice["goal"].long()
        started = queried & (chosen_goal != node)
        in_option = active | started
        new_start = torch.where(started, node, torch.where(active, start, node))
        new_goal = torch.where(in_option, torch.where(started, chosen_goal, goal), node)
        new_steps = torch.where(active, steps, 0)
        new_probs = torch.where(active.unsqueeze(-1), probs, choice["probs"].to(probs.dtype))
        option = {"active": in_option, "start_node": new_start, "goal": new_goal, "steps": new_steps,
                  "probs": new_probs}
        for name, value in option.items():
            td.set(("option", name), value)
        # The Evaluator keys hold the choice in effect: the option's where one runs.
        td.set(("evaluator", "probs"), new_probs)
        td.set(("evaluator", "goal"), new_goal)
        slot = torch.where(active, (self.neighbour_index[new_start] == goal.unsqueeze(-1)).long().argmax(-1),
                           choice["slot"].long())
        td.set(("evaluator", "slot"), slot)
        # The log-density is the fresh query's (meaningful where no option was running); losses recompute it.
        td.set(("evaluator", "log_prob"), choice["log_prob"])

        # (4) actions: internal where staying, external where in an option, uniform (or the warm-up policy's) in
        # the random phase.
        if random_phase and self.warmup_policy is not None:
            # on a selection: the policy's other outputs (its own bookkeeping) stay out of the collected steps
            action = self.warmup_policy(td.select(*self.warmup_policy.in_keys, strict=False)).get("action")
        elif random_phase and not self.warmup_agents:
            uniform = torch.rand(*batch, *self.action_shape, device=device)
            action = self.action_low + (self.action_high - self.action_low) * uniform
        else:
            action = torch.zeros(*batch, *self.action_shape, device=device)
            internal_masks = [getattr(self, f"_internal_mask_{i}") for i in range(len(self._internal_groups))]
            external_masks = [getattr(self, f"_external_mask_{i}") for i in range(len(self._external_groups))]
            action = self._act(self._internal_groups, internal_masks, td, node, action, where=~in_option)
            # an option is played by its start node's external agent (the current node, except while a committed
            # fixed-length option crosses other nodes)
            action = self._act(self._external_groups, external_masks, td, new_start, action, where=in_option)
        td.set("action", action)
        option["steps"] = torch.where(in_option, new_steps + 1, 0)
        for name, value in option.items():
            td.set(("next", "option", name), value)

        if self.track_counters:
            reached = node == goal
            self._count(node, queried, chosen_goal, started, ended, reached & ~is_init, left & ~is_init,
                        timed_out & ~left & ~is_init, is_init, steps, start)
        return td


def one_node_controller(agent: nn.Module, *, action_spec: TensorSpec) -> HierarchicalController:
    """The controller of a one-node graph [[0]] whose only agent acts at every step (a SAC baseline's policy, a
    scripted demonstrator), for evaluating a single policy with the kit's rollout and metrics."""
    from cgraph_trl.graph import ConfigurationGraph
    from cgraph_trl.modules.selector import RuleSelector

    def everywhere_node_0(observation: torch.Tensor) -> torch.Tensor:
        return torch.zeros(observation.shape[:-1], dtype=torch.long, device=observation.device)

    selector = RuleSelector(everywhere_node_0, in_keys=["observation"], num_nodes=1)
    return HierarchicalController(ConfigurationGraph([[0]], identifier_dim=1), selector, None, [agent], [None],
                                  action_spec=action_spec)
