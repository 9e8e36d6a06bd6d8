"""Stacked SAC networks (tanh-Gaussian actors, twin critics) for K agents of one kind, and their collection policies.

All K agents of one kind (the internal agents of every node, say) share one set of stacked tensors: a loss evaluates
stack k on batch k, a collection policy evaluates every stack on the environments' batch and gathers each environment's
own node (:func:`~cgraph_trl.modules.stacked.gather_stacks`).

Actor interface (shared with :class:`~cgraph_trl.modules.evaluator.StackedEvaluatorActor`, so that
:class:`~cgraph_trl.objectives.sac.StackedSACLoss` needs no special case):
    ``actor(x, deterministic=False) -> (action, log_prob)`` with x [K, B, in] or [B, in] (all stacks),
    action [K, B, action_dim], log_prob [K, B]; ``actor.num_stacks``, ``actor.action_dim``;
    ``actor.policy_parameters()`` (what the SAC actor optimiser trains); ``actor.default_target_entropy()`` [K].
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
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, exploration_type

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.stacked import StackedMLP, gather_stacks

__all__ = [
    "GoalConditionedSACPolicy",
    "NodeSACPolicy",
    "StackedNodePolicy",
    "StackedTanhGaussianActor",
    "StackedTwinQ",
    "is_deterministic_exploration",
    "tanh_gaussian_sample",
]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def tanh_gaussian_sample(
    mu: torch.Tensor,
    log_std: torch.Tensor,
    *,
    deterministic: bool = False,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draw u = tanh(z), z ~ N(mu, exp(log_std)^2) reparameterised, with the log-density of u.

    log pi(u) = sum_dims [log N(z; mu, sigma) - log(1 - tanh(z)^2)], the Jacobian term in the stable form
    2 (log 2 - z - softplus(-2 z)) (as the authors' code and ``torch.distributions.TanhTransform``).

    Args:
        mu: Gaussian means, shape [*B, A].
        log_std: Gaussian log standard deviations (already clamped), shape [*B, A].
        deterministic: Use z = mu (no noise); the log-density is then evaluated at z = mu.
        mask: Optional bool [*B, A] (broadcastable) of the dimensions that exist; the others are left out of the sum
            (the Evaluator's padded slots).

    Returns:
        (u, z, log_prob): u and z of shape [*B, A], log_prob of shape [*B].
    """
    if deterministic:
        noise = torch.zeros_like(mu)
    else:
        noise = torch.randn_like(mu)
    z = mu + log_std.exp() * noise
    log_density = -0.5 * noise.pow(2) - log_std - _LOG_SQRT_2PI - 2.0 * (math.log(2.0) - z - F.softplus(-2.0 * z))
    if mask is not None:
        log_density = log_density.masked_fill(~mask, 0.0)
    return torch.tanh(z), z, log_density.sum(-1)


class StackedTanhGaussianActor(nn.Module):
    """K tanh-Gaussian policies: MLP(in -> 2 action_dim) gives (mu, log_std), log_std clamped to [-20, 2].

    Args:
        num_stacks: K, the number of agents.
        in_features: Observation width (for external agents, observation plus goal code).
        action_dim: Action width; actions lie in (-1, 1).
        num_cells: Hidden width.
        depth: Hidden layers.
        log_std_min: Lower clamp of log_std.
        log_std_max: Upper clamp of log_std.
        input_scale: Fixed multipliers of the first input entries (``StackedMLP``).

    Example:
        >>> actor = StackedTanhGaussianActor(3, 8, 1, num_cells=16)
        >>> action, log_prob = actor(torch.randn(3, 5, 8))
        >>> action.shape, log_prob.shape
        (torch.Size([3, 5, 1]), torch.Size([3, 5]))
    """

    def __init__(
        self,
        num_stacks: int,
        in_features: int,
        action_dim: int,
        *,
        num_cells: int = 512,
        depth: int = 3,
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
        input_scale: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        self.num_stacks = num_stacks
        self.in_features = in_features
        self.action_dim = action_dim
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.net = StackedMLP(num_stacks, in_features, 2 * action_dim, num_cells=num_cells, depth=depth,
                              input_scale=input_scale)

    def distribution_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian parameters (mu, clamped log_std), each [K, B, action_dim], for x [K, B, in] or [B, in]."""
        mu, log_std = self.net(x).chunk(2, dim=-1)
        return mu, log_std.clamp(self.log_std_min, self.log_std_max)

    def forward(self, x: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample actions (reparameterised) or take tanh(mu); returns (action [K, B, A], log_prob [K, B])."""
        mu, log_std = self.distribution_params(x)
        action, _, log_prob = tanh_gaussian_sample(mu, log_std, deterministic=deterministic)
        return action, log_prob

    def policy_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters the SAC actor loss trains (all of them)."""
        return self.parameters()

    def default_target_entropy(self) -> torch.Tensor:
        """SAC's usual target entropy -action_dim for every stack, shape [K]."""
        return torch.full((self.num_stacks,), -float(self.action_dim))


class StackedTwinQ(nn.Module):
    """K pairs of independent critics Q_{m,k}(s, a), m in {0, 1}, as one StackedMLP of 2K stacks.

    Two outputs of one network would share hidden layers; the authors' code trains two separate networks, so the critics
    are 2K stacks (stack m K + k is critic m of agent k) and stay independent.

    Args:
        num_stacks: K, the number of agents.
        observation_dim: Observation width.
        action_dim: Action width (max_degree for Evaluators, whose action is p on the padded simplex).
        num_cells: Hidden width.
        depth: Hidden layers.
        input_scale: Fixed multipliers of the first observation entries (``StackedMLP``).
        layer_norm: Normalise the hidden layers (``StackedMLP``), which bounds the values.

    Example:
        >>> critic = StackedTwinQ(3, 8, 1, num_cells=16)
        >>> critic(torch.randn(3, 5, 8), torch.rand(3, 5, 1)).shape
        torch.Size([2, 3, 5])
    """

    def __init__(
        self, num_stacks: int, observation_dim: int, action_dim: int, *, num_cells: int = 512, depth: int = 3,
        input_scale: Sequence[float] | None = None, layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.num_stacks = num_stacks
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.net = StackedMLP(2 * num_stacks, observation_dim + action_dim, 1, num_cells=num_cells, depth=depth,
                              input_scale=input_scale, layer_norm=layer_norm)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q-values of shape [2, K, B].

        Args:
            observation: [K, B, obs] (agent k on batch k) or [B, obs] (shared by all agents).
            action: [K, B, A] or [B, A].
        """
        if observation.dim() == 2 and action.dim() == 2:
            x = torch.cat([observation, action], dim=-1)
            batch = x.shape[0]
        else:
            batch = observation.shape[-2]
            shape = (self.num_stacks, batch)
            x = torch.cat([observation.expand(*shape, -1), action.expand(*shape, -1)], dim=-1).repeat(2, 1, 1)
        return self.net(x).view(2, self.num_stacks, batch)


def is_deterministic_exploration(default: ExplorationType) -> bool:
    """Whether torchrl's current exploration type (``default`` outside any context) asks for the mode."""
    current = exploration_type()
    return (default if current is None else current) != ExplorationType.RANDOM


class StackedNodePolicy(TensorDictModuleBase):
    """Base of the collection modules over stacked per-node networks (:class:`NodeSACPolicy`,
    :class:`~cgraph_trl.modules.evaluator.EvaluatorPolicy`): holds the actor, the observation and node input keys
    (``in_keys``) and the exploration default; a subclass adds its output keys and ``forward``.

    Args:
        actor: The stacked network, one stack per node.
        observation_key: Input observation [N, obs].
        node_key: Input node of each environment [N] int64, the stack to use.
        default_exploration_type: Behaviour outside any ``set_exploration_type`` context (torchrl's convention is
            deterministic; collectors set RANDOM).
    """

    def __init__(self, actor: nn.Module, *, observation_key: NestedKey = "observation", node_key: NestedKey = "node",
                 default_exploration_type: ExplorationType = ExplorationType.DETERMINISTIC) -> None:
        super().__init__()
        self.actor = actor
        self.observation_key = observation_key
        self.node_key = node_key
        self.default_exploration_type = default_exploration_type
        self.in_keys = [observation_key, node_key]


class NodeSACPolicy(StackedNodePolicy):
    """Collection policy of K stacked agents: each environment acts with its current node's agent.

    Every stack is evaluated on the environments' batch and each row gathered by its node, so there is no loop over
    nodes. ``ExplorationType.RANDOM`` samples; every other type (MODE, DETERMINISTIC, MEAN...) takes tanh(mu).

    Args:
        actor: A StackedTanhGaussianActor (one stack per node).
        action_key: Output action [N, action_dim].
        log_prob_key: Output log-density of the action [N].
        **keys: :class:`StackedNodePolicy`'s input keys (observation [N, in], node) and exploration default.
    """

    def __init__(self, actor: StackedTanhGaussianActor, *, action_key: NestedKey = "action",
                 log_prob_key: NestedKey = "action_log_prob", **keys: Any) -> None:
        super().__init__(actor, **keys)
        self.action_key = action_key
        self.log_prob_key = log_prob_key
        self.out_keys = [action_key, log_prob_key]

    def actor_input(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The actor's input rows [N, in] (the observation)."""
        return tensordict.get(self.observation_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the action and its log-density for every environment."""
        node = tensordict.get(self.node_key)
        deterministic = is_deterministic_exploration(self.default_exploration_type)
        action, log_prob = self.actor(self.actor_input(tensordict), deterministic=deterministic)
        tensordict.set(self.action_key, gather_stacks(action, node))
        tensordict.set(self.log_prob_key, gather_stacks(log_prob, node))
        return tensordict


class GoalConditionedSACPolicy(NodeSACPolicy):
    """Collection policy of the external agents: node i's agent acts on [observation | goal_code(goal)].

    Args:
        actor: A StackedTanhGaussianActor with in_features = obs_dim + graph.goal_code_dim.
        graph: The configuration graph (gives the goal code, "paper" identifiers or local one-hots).
        goal_key: Input goal node [N] int64: ``("option", "goal")`` during an option, ``("evaluator", "goal")`` for
            the Evaluator's fresh choice.
        **keys: :class:`NodeSACPolicy`'s keys and exploration default (the node key is the option's start node
            while the option runs; the observation is [N, obs_dim]).
    """

    def __init__(self, actor: StackedTanhGaussianActor, graph: ConfigurationGraph, *,
                 goal_key: NestedKey = ("option", "goal"), **keys: Any) -> None:
        super().__init__(actor, **keys)
        self.graph = graph
        self.goal_key = goal_key
        self.in_keys = [self.observation_key, self.node_key, goal_key]

    def actor_input(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The actor's input rows [N, obs_dim + goal_code_dim]: observation and goal code."""
        code = self.graph.goal_code(tensordict.get(self.goal_key), tensordict.get(self.node_key))
        return torch.cat([tensordict.get(self.observation_key), code], dim=-1)
