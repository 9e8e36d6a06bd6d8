"""The Evaluator: per node i, a choice among the slots N_i, built by attention on the neighbours' keys.

Node i's network maps s to queries in R^d; with the keys H_i [max_degree, d] of its neighbours, a query Q gives one
logit per slot, Q H_i^T / sqrt(d). Two policies are built on these logits:

* :class:`StackedEvaluatorActor`, the authors' code's: queries (Q_mu, Q_sigma) give mu = Q_mu H_i^T / sqrt(d) and
  log sigma = clamp(Q_sigma H_i^T, -20, 2) (unscaled, as in the authors' code). The sample u = tanh(z), z ~ N(mu,
  sigma^2), becomes p = softmax(u) over the real slots; the choice is argmax p (the deterministic p is softmax(mu)). Its
  log-density is that of u, unbounded as u saturates.
* :class:`StackedCategoricalEvaluatorActor`: one query gives logits l; the slot is sampled from softmax(l) and the
  action is its one-hot vector (discrete SAC: entropy and critic on the choice itself, the entropy bounded by
  log |N_i|; docs/method.md#decision-10-categorical-evaluator).

Padded slots get p = 0 and stay out of the log-densities, so one stacked Evaluator serves nodes of any degree; a node
of degree 1 always stays.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.sac import (
    StackedNodePolicy,
    StackedTwinQ,
    is_deterministic_exploration,
    tanh_gaussian_sample,
)
from cgraph_trl.modules.stacked import StackedMLP, gather_stacks

__all__ = [
    "EVALUATOR_KEY_MODES",
    "EvaluatorPolicy",
    "EvaluatorRule",
    "StackedCategoricalEvaluatorActor",
    "StackedCategoricalEvaluatorCritic",
    "StackedEvaluatorActor",
    "StackedEvaluatorCritic",
]

EVALUATOR_KEY_MODES = ("identifiers", "fixed_random")
"""Evaluator keys: "identifiers" attends over the graph's identifiers h_j (detached; the paper), "fixed_random" over
fixed N(0, I) vectors drawn at construction (the authors' code's artefact), saved in the state dict."""


class _NeighbourAttention(nn.Module):
    """Per-node queries from s and the neighbours' keys: what both Evaluator policies compute their logits from.

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        queries: Queries per node (each of width ``graph.identifier_dim``).
        num_cells: Hidden width of the per-node MLP obs -> queries x d.
        depth: Hidden layers.
        keys: One of :data:`EVALUATOR_KEY_MODES`.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).
    """

    def __init__(self, graph: ConfigurationGraph, obs_dim: int, *, queries: int, num_cells: int, depth: int,
                 keys: str, input_scale: Sequence[float] | None) -> None:
        super().__init__()
        if keys not in EVALUATOR_KEY_MODES:
            raise ValueError(f"keys must be one of {EVALUATOR_KEY_MODES}, got {keys!r}.")
        self.graph = graph
        self.keys = keys
        self.num_stacks = graph.num_nodes
        self.in_features = obs_dim
        self.action_dim = graph.max_degree
        self.queries = queries
        dim = graph.identifier_dim
        self.scale = 1.0 / math.sqrt(dim)
        self.net = StackedMLP(graph.num_nodes, obs_dim, queries * dim, num_cells=num_cells, depth=depth,
                              input_scale=input_scale)
        if keys == "fixed_random":
            self.register_buffer("fixed_keys", torch.randn(graph.num_nodes, dim))

    def neighbour_keys(self) -> torch.Tensor:
        """H_i for every node: the keys of its slots, detached, shape [K, max_degree, d]."""
        keys = self.fixed_keys if self.keys == "fixed_random" else self.graph.identifiers.detach()
        return keys[self.graph.neighbour_index]

    def slot_scores(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Q H_i^T for each query (unscaled), each [K, B, max_degree], for x [K, B, obs] or [B, obs]."""
        keys_t = self.neighbour_keys().transpose(1, 2)
        return tuple(torch.bmm(query, keys_t) for query in self.net(x).chunk(self.queries, dim=-1))

    def policy_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters the SAC actor loss trains: the per-node MLP (the keys are not trained here)."""
        return self.net.parameters()


class StackedEvaluatorActor(_NeighbourAttention):
    """The Evaluators of every node, stacked; follows the stacked actor interface of :mod:`cgraph_trl.modules.sac`.

    Its "action" is p [K, B, max_degree] on each node's simplex (zero on padded slots).

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        num_cells: Hidden width of the per-node MLP obs -> 2 d.
        depth: Hidden layers.
        keys: One of :data:`EVALUATOR_KEY_MODES`.
        log_std_min: Lower clamp of log sigma.
        log_std_max: Upper clamp of log sigma.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).

    Example:
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
        >>> evaluator = StackedEvaluatorActor(graph, 8, num_cells=16)
        >>> probs, log_prob = evaluator(torch.randn(5, 8))
        >>> probs.shape, bool((probs[0, :, 2] == 0).all())  # node 0 has two slots: p = 0 on the padding
        (torch.Size([3, 5, 3]), True)
    """

    def __init__(
        self,
        graph: ConfigurationGraph,
        obs_dim: int,
        *,
        num_cells: int = 512,
        depth: int = 3,
        keys: str = "identifiers",
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
        input_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__(graph, obs_dim, queries=2, num_cells=num_cells, depth=depth, keys=keys,
                         input_scale=input_scale)
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max

    def distribution_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Slot logits (mu, clamped log sigma), each [K, B, max_degree], for x [K, B, obs] or [B, obs]."""
        mu, log_std = self.slot_scores(x)
        return mu * self.scale, log_std.clamp(self.log_std_min, self.log_std_max)

    def forward(self, x: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (p [K, B, max_degree], log_prob [K, B]); p = softmax(tanh z) sampled, or softmax(mu) if deterministic.

        The log-density is the tanh-Gaussian one of u over the real slots (at z = mu when deterministic).
        """
        mu, log_std = self.distribution_params(x)
        mask = self.graph.neighbour_mask[:, None, :]
        squashed, _, log_prob = tanh_gaussian_sample(mu, log_std, deterministic=deterministic, mask=mask)
        logits = mu if deterministic else squashed
        probs = torch.softmax(logits.masked_fill(~mask, -math.inf), dim=-1)
        return probs, log_prob

    def default_target_entropy(self) -> torch.Tensor:
        """The authors' code's target entropy -|N_i| per node, shape [K]."""
        return -self.graph.degree.to(torch.get_default_dtype())


class StackedEvaluatorCritic(StackedTwinQ):
    """Twin critics of every node's Evaluator on [s | p], p padded to max_degree (zero on padding).

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        num_cells: Hidden width.
        depth: Hidden layers.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).
        layer_norm: Normalise the hidden layers (``StackedMLP``).
    """

    def __init__(self, graph: ConfigurationGraph, obs_dim: int, *, num_cells: int = 512, depth: int = 3,
                 input_scale: Sequence[float] | None = None, layer_norm: bool = False) -> None:
        super().__init__(graph.num_nodes, obs_dim, graph.max_degree, num_cells=num_cells, depth=depth,
                         input_scale=input_scale, layer_norm=layer_norm)


class StackedCategoricalEvaluatorActor(_NeighbourAttention):
    """The categorical Evaluators of every node, stacked: pi_i(slot | s) = softmax(Q H_i^T / sqrt(d)) over N_i.

    Its "action" is the one-hot vector of the chosen slot [K, B, max_degree]; its log-probability is that of the
    choice, so the entropy lies in [0, log |N_i|] (docs/method.md#decision-10-categorical-evaluator). The stacked
    actor interface holds (``forward``, ``policy_parameters``, ``default_target_entropy``), and
    :meth:`distribution` gives the whole choice distribution the discrete SAC loss takes expectations over.

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        num_cells: Hidden width of the per-node MLP obs -> d.
        depth: Hidden layers.
        keys: One of :data:`EVALUATOR_KEY_MODES`.
        target_entropy_fraction: Default target entropy of node i as a fraction of log |N_i| (the uniform
            choice's entropy), in [0, 1).
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).

    Example:
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
        >>> evaluator = StackedCategoricalEvaluatorActor(graph, 8, num_cells=16)
        >>> choice, log_prob = evaluator(torch.randn(5, 8))
        >>> choice.sum(-1).unique().tolist(), bool((choice[0, :, 2] == 0).all())  # one-hot, never on the padding
        ([1.0], True)
    """

    def __init__(
        self,
        graph: ConfigurationGraph,
        obs_dim: int,
        *,
        num_cells: int = 512,
        depth: int = 3,
        keys: str = "identifiers",
        target_entropy_fraction: float = 0.5,
        input_scale: Sequence[float] | None = None,
    ) -> None:
        if not 0.0 <= target_entropy_fraction < 1.0:
            raise ValueError(f"target_entropy_fraction must lie in [0, 1), got {target_entropy_fraction}.")
        super().__init__(graph, obs_dim, queries=1, num_cells=num_cells, depth=depth, keys=keys,
                         input_scale=input_scale)
        self.target_entropy_fraction = target_entropy_fraction

    def distribution(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pi, log pi) over the slots, each [K, B, max_degree], for x [K, B, obs] or [B, obs]; both are 0 on the
        padded slots (so sums of pi log pi need no mask)."""
        logits = self.slot_scores(x)[0] * self.scale
        mask = self.graph.neighbour_mask[:, None, :]
        log_probs = torch.log_softmax(logits.masked_fill(~mask, -math.inf), dim=-1)
        log_probs = torch.where(mask, log_probs, torch.zeros_like(log_probs))
        return log_probs.exp() * mask, log_probs

    def forward(self, x: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (one-hot choice [K, B, max_degree], log pi(choice) [K, B]): the slot is sampled (Gumbel-max, no host
        sync), or the most probable one if deterministic."""
        probs, log_probs = self.distribution(x)
        if deterministic:
            slot = probs.argmax(dim=-1)
        else:
            uniform = torch.rand_like(log_probs).clamp_min(torch.finfo(log_probs.dtype).tiny)
            scores = (log_probs - torch.log(-torch.log(uniform))).masked_fill(~self.graph.neighbour_mask[:, None, :],
                                                                             -math.inf)
            slot = scores.argmax(dim=-1)
        choice = nn.functional.one_hot(slot, self.action_dim).to(log_probs.dtype)
        return choice, log_probs.gather(-1, slot.unsqueeze(-1)).squeeze(-1)

    def default_target_entropy(self) -> torch.Tensor:
        """target_entropy_fraction x log |N_i| per node, shape [K] (0 for a node of degree 1)."""
        return self.target_entropy_fraction * self.graph.degree.to(torch.get_default_dtype()).log()


class StackedCategoricalEvaluatorCritic(nn.Module):
    """Twin critics of every node's categorical Evaluator: Q_{m,i}(s, .), one value per slot, 2K stacks as
    :class:`~cgraph_trl.modules.sac.StackedTwinQ` (stack m K + k is critic m of node k).

    ``forward(observation, action)`` is Q at the slot argmax(action): the choice made, whether the action is the
    categorical Evaluator's one-hot vector or the warm-up's random p (whose argmax was the choice).

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        num_cells: Hidden width.
        depth: Hidden layers.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).
        layer_norm: Normalise the hidden layers (``StackedMLP``).

    Example:
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
        >>> critic = StackedCategoricalEvaluatorCritic(graph, 8, num_cells=16)
        >>> critic.slot_values(torch.randn(5, 8)).shape, critic(torch.randn(3, 5, 8), torch.rand(3, 5, 3)).shape
        (torch.Size([2, 3, 5, 3]), torch.Size([2, 3, 5]))
    """

    def __init__(self, graph: ConfigurationGraph, obs_dim: int, *, num_cells: int = 512, depth: int = 3,
                 input_scale: Sequence[float] | None = None, layer_norm: bool = False) -> None:
        super().__init__()
        self.num_stacks = graph.num_nodes
        self.observation_dim = obs_dim
        self.action_dim = graph.max_degree
        self.net = StackedMLP(2 * graph.num_nodes, obs_dim, graph.max_degree, num_cells=num_cells, depth=depth,
                              input_scale=input_scale, layer_norm=layer_norm)

    def slot_values(self, observation: torch.Tensor) -> torch.Tensor:
        """Q-values of every slot, [2, K, B, max_degree], for observation [K, B, obs] or [B, obs] (shared)."""
        x = observation if observation.dim() == 2 else observation.expand(self.num_stacks, -1, -1).repeat(2, 1, 1)
        return self.net(x).view(2, self.num_stacks, x.shape[-2], self.action_dim)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q-values of the chosen slots, [2, K, B], for observation [K, B, obs] or [B, obs], action [K, B, A] or
        [B, A]."""
        values = self.slot_values(observation)
        slot = action.argmax(dim=-1).expand(values.shape[1:3])
        return values.gather(-1, slot.expand(2, -1, -1).unsqueeze(-1)).squeeze(-1)


class EvaluatorPolicy(StackedNodePolicy):
    """Collection module of the Evaluator: each environment's node chooses a slot of its neighbourhood.

    ``ExplorationType.RANDOM`` samples the actor's action; every other type takes its deterministic one (the
    ``reference`` Evaluator's softmax(mu), the categorical one's most probable slot): either way the choice is argmax
    mu.

    Args:
        actor: A StackedEvaluatorActor or StackedCategoricalEvaluatorActor.
        probs_key: Output p [N, max_degree] (zero on padding; the categorical Evaluator's one-hot choice).
        slot_key: Output chosen local slot [N] int64 (argmax p; ties go to the lowest slot, i.e. "stay" first).
        goal_key: Output chosen global node [N] int64 (``neighbour_index[node, slot]``).
        log_prob_key: Output log-density of p (log-probability of the categorical choice) [N].
        **keys: :class:`~cgraph_trl.modules.sac.StackedNodePolicy`'s input keys (observation [N, obs], current
            node) and exploration default.
    """

    def __init__(
        self,
        actor: StackedEvaluatorActor | StackedCategoricalEvaluatorActor,
        *,
        probs_key: NestedKey = ("evaluator", "probs"),
        slot_key: NestedKey = ("evaluator", "slot"),
        goal_key: NestedKey = ("evaluator", "goal"),
        log_prob_key: NestedKey = ("evaluator", "log_prob"),
        **keys: Any,
    ) -> None:
        super().__init__(actor, **keys)
        self.probs_key = probs_key
        self.slot_key = slot_key
        self.goal_key = goal_key
        self.log_prob_key = log_prob_key
        self.out_keys = [probs_key, slot_key, goal_key, log_prob_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write p, the chosen slot, the goal node and the log-density for every environment."""
        node = tensordict.get(self.node_key)
        deterministic = is_deterministic_exploration(self.default_exploration_type)
        probs, log_prob = self.actor(tensordict.get(self.observation_key), deterministic=deterministic)
        probs = gather_stacks(probs, node)
        slot = probs.argmax(dim=-1)
        tensordict.set(self.probs_key, probs)
        tensordict.set(self.slot_key, slot)
        tensordict.set(self.goal_key, self.actor.graph.neighbour_index[node, slot])
        tensordict.set(self.log_prob_key, gather_stacks(log_prob, node))
        return tensordict


class EvaluatorRule(TensorDictModuleBase):
    """A hand-set rule in the Evaluator's place (a task's ``evaluator_rule``): a subclass's ``choose(node,
    observation)`` picks a slot per environment, and this writes it as :class:`EvaluatorPolicy` writes a learned
    choice: one-hot ``("evaluator", "probs")``, the slot, its node ``("evaluator", "goal")``, log-probability 0.

    Args:
        neighbour_index: The graph's slots [num_nodes, max_degree] (``ConfigurationGraph.neighbour_index``; slot 0
            is the node itself).
        neighbour_mask: Its real slots [num_nodes, max_degree].
    """

    def __init__(self, neighbour_index: torch.Tensor, neighbour_mask: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("neighbour_index", neighbour_index.clone(), persistent=False)
        self.register_buffer("neighbour_mask", neighbour_mask.clone(), persistent=False)
        self.in_keys = ["node", "observation"]
        self.out_keys = [("evaluator", name) for name in ("probs", "slot", "goal", "log_prob")]

    def choose(self, node: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        """The chosen slot [N] int64 of each environment's node [N] (int64) given its observation [N, obs]."""
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        node, observation = tensordict.get("node").long().reshape(-1), tensordict.get("observation")
        slot = self.choose(node, observation)
        tensordict.set(("evaluator", "probs"),
                       nn.functional.one_hot(slot, self.neighbour_index.shape[1]).to(observation.dtype))
        tensordict.set(("evaluator", "slot"), slot)
        tensordict.set(("evaluator", "goal"), self.neighbour_index[node, slot])
        tensordict.set(("evaluator", "log_prob"), observation.new_zeros(node.shape))
        return tensordict
