"""The Evaluator: per node i, a tanh-Gaussian policy over N_i built by attention on the neighbours' keys.

Node i's network maps s to (Q_mu, Q_sigma) in R^d each; with the keys H_i [max_degree, d] of its neighbours,
mu = Q_mu H_i^T / sqrt(d) and log sigma = clamp(Q_sigma H_i^T, -20, 2) (unscaled, as in the reference). The sample
u = tanh(z), z ~ N(mu, sigma^2), becomes p = softmax(u) over the real slots; the choice is argmax p (the
deterministic p is softmax(mu)). Padded slots get p = 0 and stay out of the log-density, so one stacked Evaluator
serves nodes of any degree; a node of degree 1 always stays.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.sac import StackedTwinQ, is_deterministic_exploration, tanh_gaussian_sample
from cgraph_trl.modules.stacked import StackedMLP, gather_stacks

__all__ = ["EVALUATOR_KEY_MODES", "EvaluatorPolicy", "StackedEvaluatorActor", "StackedEvaluatorCritic"]

EVALUATOR_KEY_MODES = ("identifiers", "fixed_random")
"""Evaluator keys: "identifiers" attends over the graph's identifiers h_j (detached; the paper), "fixed_random" over
fixed N(0, I) vectors drawn at construction (the reference code's artefact), saved in the state dict."""


class StackedEvaluatorActor(nn.Module):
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
        super().__init__()
        if keys not in EVALUATOR_KEY_MODES:
            raise ValueError(f"keys must be one of {EVALUATOR_KEY_MODES}, got {keys!r}.")
        self.graph = graph
        self.keys = keys
        self.num_stacks = graph.num_nodes
        self.in_features = obs_dim
        self.action_dim = graph.max_degree
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        dim = graph.identifier_dim
        self.scale = 1.0 / math.sqrt(dim)
        self.net = StackedMLP(graph.num_nodes, obs_dim, 2 * dim, num_cells=num_cells, depth=depth,
                              input_scale=input_scale)
        if keys == "fixed_random":
            self.register_buffer("fixed_keys", torch.randn(graph.num_nodes, dim))

    def neighbour_keys(self) -> torch.Tensor:
        """H_i for every node: the keys of its slots, detached, shape [K, max_degree, d]."""
        keys = self.fixed_keys if self.keys == "fixed_random" else self.graph.identifiers.detach()
        return keys[self.graph.neighbour_index]

    def distribution_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Slot logits (mu, clamped log sigma), each [K, B, max_degree], for x [K, B, obs] or [B, obs]."""
        q_mu, q_sigma = self.net(x).chunk(2, dim=-1)
        keys_t = self.neighbour_keys().transpose(1, 2)
        mu = torch.bmm(q_mu, keys_t) * self.scale
        log_std = torch.bmm(q_sigma, keys_t).clamp(self.log_std_min, self.log_std_max)
        return mu, log_std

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

    def policy_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters the SAC actor loss trains: the per-node MLP (the keys are not trained here)."""
        return self.net.parameters()

    def default_target_entropy(self) -> torch.Tensor:
        """The reference's target entropy -|N_i| per node, shape [K]."""
        return -self.graph.degree.to(torch.get_default_dtype())


class StackedEvaluatorCritic(StackedTwinQ):
    """Twin critics of every node's Evaluator on [s | p], p padded to max_degree (zero on padding).

    Args:
        graph: The configuration graph (one stack per node).
        obs_dim: Observation width.
        num_cells: Hidden width.
        depth: Hidden layers.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).
    """

    def __init__(self, graph: ConfigurationGraph, obs_dim: int, *, num_cells: int = 512, depth: int = 3,
                 input_scale: Sequence[float] | None = None) -> None:
        super().__init__(graph.num_nodes, obs_dim, graph.max_degree, num_cells=num_cells, depth=depth,
                         input_scale=input_scale)


class EvaluatorPolicy(TensorDictModuleBase):
    """Collection module of the Evaluator: each environment's node chooses a slot of its neighbourhood.

    ``ExplorationType.RANDOM`` samples p; every other type uses softmax(mu) (argmax mu, as the reference evaluation).

    Args:
        actor: The StackedEvaluatorActor.
        observation_key: Input observation [N, obs].
        node_key: Input current node [N] int64.
        probs_key: Output p [N, max_degree] (zero on padding).
        slot_key: Output chosen local slot [N] int64 (argmax p; ties go to the lowest slot, i.e. "stay" first).
        goal_key: Output chosen global node [N] int64 (``neighbour_index[node, slot]``).
        log_prob_key: Output log-density of p [N].
        default_exploration_type: Behaviour outside any ``set_exploration_type`` context.
    """

    def __init__(
        self,
        actor: StackedEvaluatorActor,
        *,
        observation_key: NestedKey = "observation",
        node_key: NestedKey = "node",
        probs_key: NestedKey = ("evaluator", "probs"),
        slot_key: NestedKey = ("evaluator", "slot"),
        goal_key: NestedKey = ("evaluator", "goal"),
        log_prob_key: NestedKey = ("evaluator", "log_prob"),
        default_exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.observation_key = observation_key
        self.node_key = node_key
        self.probs_key = probs_key
        self.slot_key = slot_key
        self.goal_key = goal_key
        self.log_prob_key = log_prob_key
        self.default_exploration_type = default_exploration_type
        self.in_keys = [observation_key, node_key]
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
