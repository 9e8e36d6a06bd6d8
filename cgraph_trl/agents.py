"""Learned agent kinds: the stacked SAC agents of a graph (one per node) with their replay buffers and updater.

A graph has up to three learned kinds (docs/method.md#networks): the internal agents (act inside a node), the
external agents (goal-conditioned, move between nodes) and the Evaluators (stay or move). Each kind is K stacked
agents, one per node, updated together by one :class:`~cgraph_trl.objectives.sac.StackedSACUpdater` from per-node
replay buffers.

What an agent logs is its own to say, never found by name: a learned kind gives its buffer sizes
(:meth:`AgentKind.buffer_scalars`); any module of the controller (a non-learned agent, or a solver inside one) that
has scalars of its own implements :class:`LoggedScalars` (e.g. a QP agent's fallback count), and the trainer logs
:func:`agent_scalars` of the controller after every batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Literal, Protocol, runtime_checkable

import torch
from torch import nn

from cgraph_trl.data.buffers import NodeReplayBuffers
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.objectives.sac import StackedAdam, StackedCategoricalSACLoss, StackedSACLoss, StackedSACUpdater

__all__ = [
    "AGENT_KIND_NAMES",
    "AgentKind",
    "AgentKindName",
    "EvaluatorSettings",
    "LoggedScalars",
    "SACSettings",
    "agent_scalars",
    "clone_behaviour",
    "make_sac_agent_kind",
]

AgentKindName = Literal["internal", "evaluator", "external"]
AGENT_KIND_NAMES: tuple[str, ...] = ("internal", "evaluator", "external")
"""The learned agent kinds, each filled by the router output of the same name."""


@dataclasses.dataclass
class AgentKind:
    """One learned agent kind: its per-node replay buffers and the stacked SAC updater of its K agents.

    Attributes:
        name: "internal", "evaluator" or "external": the router output that fills the buffers, and the TensorBoard
            group ``train/loss/<name>/node_<k>/...``.
        buffers: The per-node replay buffers (``extend(td)`` routed by ``"node"``; ``sample() -> (batch [K, B],
            ready [K])``).
        updater: The stacked SAC updater (``update(batch, ready)`` -> per-agent metrics [K]; ``loss`` owns the
            networks).
    """

    name: AgentKindName
    buffers: NodeReplayBuffers
    updater: StackedSACUpdater

    def __post_init__(self) -> None:
        if self.name not in AGENT_KIND_NAMES:
            raise ValueError(f"AgentKind.name must be one of {AGENT_KIND_NAMES}, got {self.name!r}")

    def buffer_scalars(self) -> dict[str, int]:
        """What the kind logs of its buffers: ``train/buffer/<name>/node_<k>/size``, the transitions stored per node."""
        return {f"train/buffer/{self.name}/node_{node}/size": size
                for node, size in enumerate(self.buffers.lengths().tolist())}


@runtime_checkable
class LoggedScalars(Protocol):
    """A module of the controller that logs scalars of its own (structural: implement the method, import nothing).

    ``logged_scalars()`` returns its TensorBoard scalars by tag, e.g. ``{"qp/fallbacks": count}``; a module reports
    its own quantities only (a wrapper does not repeat those of a module inside it: :func:`agent_scalars` visits
    every submodule).
    """

    def logged_scalars(self) -> Mapping[str, float | torch.Tensor]: ...


def agent_scalars(modules: Iterable[nn.Module]) -> dict[str, float]:
    """The scalars of every :class:`LoggedScalars` among ``modules`` (e.g. ``controller.modules()``, each distinct
    module once), each tag summed over the modules that log it (two QP agents' fallbacks add up); {} when none logs.
    """
    totals: dict[str, float] = {}
    for module in modules:
        if isinstance(module, LoggedScalars):
            for tag, value in module.logged_scalars().items():
                value = value.item() if isinstance(value, torch.Tensor) else value
                totals[tag] = totals.get(tag, 0) + value
    return totals


@dataclasses.dataclass
class EvaluatorSettings:
    """Which Evaluator policy the ``"evaluator"`` kind builds (docs/method.md#decision-10-categorical-evaluator).

    Attributes:
        policy: "reference" (the authors' code's Evaluator: p = softmax(tanh z), SAC; the paper's) or "categorical" (the
            slot sampled from the softmax of the attention logits, discrete SAC).
        entropy_fraction: Categorical only: node i's target entropy as a fraction of log |N_i|, in [0, 1).
        backup_entropy: Categorical only: keep the temperature term in the critic target (soft values). Off by
            default: a node whose "stay" self-loop collects alpha H every step, beside neighbours of degree 1 that
            collect none, values staying ever higher as alpha rises, and alpha rises without bound.
        target_twins: Categorical only: how the twin target critics combine in the bootstrap, "min" (clipped
            double Q) or "mean" (``cgraph_trl.objectives.sac.TARGET_TWINS``).
        critic_loss: Categorical only: "mse" or "huber" (``cgraph_trl.objectives.sac.CRITIC_LOSSES``).
        huber_delta: The Huber loss's delta, with ``critic_loss="huber"``.
    """

    policy: Literal["reference", "categorical"] = "reference"
    entropy_fraction: float = 0.5
    backup_entropy: bool = False
    target_twins: Literal["min", "mean"] = "min"
    critic_loss: Literal["mse", "huber"] = "mse"
    huber_delta: float = 1.0

    def __post_init__(self) -> None:
        if self.policy not in ("reference", "categorical"):
            raise ValueError(f"EvaluatorSettings.policy must be 'reference' or 'categorical', got {self.policy!r}")
        if self.policy == "reference" and self.target_twins != "min":
            raise ValueError(f"EvaluatorSettings.target_twins={self.target_twins!r} needs policy='categorical' (the "
                             "reference Evaluator keeps SAC's clipped double Q)")
        if self.policy == "reference" and self.critic_loss != "mse":
            raise ValueError(f"EvaluatorSettings.critic_loss={self.critic_loss!r} needs policy='categorical' (the "
                             "reference Evaluator keeps SAC's squared error)")


@dataclasses.dataclass
class SACSettings:
    """Networks, optimisers and buffers of one stacked SAC agent kind (docs/method.md#decision-4-hyperparameters).

    Attributes:
        num_cells: Hidden width of actors and critics.
        depth: Hidden layers.
        actor_lr: Adam learning rate of the actors.
        critic_lr: Adam learning rate of the critics.
        alpha_lr: Adam learning rate of the temperatures (the authors' code: 3e-4 for the Evaluators, 1e-4 otherwise).
        gamma: Discount.
        tau: Polyak coefficient of the target critics.
        capacity: Replay capacity per node [transitions].
        batch_size: Transitions per node per gradient step.
        observation_scale: Fixed multipliers of the first observation entries at every network's input (None: raw);
            a task declares them (:attr:`cgraph_trl.task.GraphTask.observation_scale`).
        critic_layer_norm: Layer normalisation in the critics' hidden layers (``StackedMLP``; the actors keep
            none), docs/method.md#decision-14-critic-layer-normalisation.
    """

    num_cells: int = 512
    depth: int = 3
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    alpha_lr: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.005
    capacity: int = 1_000_000
    batch_size: int = 128
    observation_scale: tuple[float, ...] | None = None
    critic_layer_norm: bool = False


def make_sac_agent_kind(name: AgentKindName, graph: ConfigurationGraph, *, obs_dim: int, action_dim: int,
                        settings: SACSettings | None = None, evaluator: EvaluatorSettings | None = None,
                        device: torch.device | str | None = None) -> tuple[AgentKind, torch.nn.Module]:
    """Builds one learned agent kind of ``graph`` and its collection policy, networks, optimiser states and replay
    buffers on ``device`` (default CPU): they are made there, since moving the policy later would leave the critics,
    the Adam moments and the buffers behind.

    ``"internal"``: a ``NodeSACPolicy`` over K stacked tanh-Gaussian actors, bootstrapped across nodes (when the
    graph has edges, docs/method.md#neighbour-bootstrapping);
    ``"external"``: a ``GoalConditionedSACPolicy`` on [s | goal code], plain SAC (docs/method.md#her-relabelling);
    ``"evaluator"``: an ``EvaluatorPolicy`` over the stacked Evaluators, bootstrapped across nodes: the authors' code's
    p = softmax(tanh z) with SAC, or categorical choices with discrete SAC (``evaluator``).

    Keyword Args:
        obs_dim: Observation width (read it from the env, :func:`cgraph_trl.task.env_sizes`).
        action_dim: Action width (idem).
        settings: Network, optimiser and buffer sizes.
        evaluator: For ``"evaluator"``: which Evaluator policy (default: the authors' code's).
        device: Where everything is built.

    Returns:
        The :class:`AgentKind` (buffers and updater) and the policy module to give the controller.
    """
    from cgraph_trl.modules.evaluator import (
        EvaluatorPolicy,
        StackedCategoricalEvaluatorActor,
        StackedCategoricalEvaluatorCritic,
        StackedEvaluatorActor,
        StackedEvaluatorCritic,
    )
    from cgraph_trl.modules.sac import GoalConditionedSACPolicy, NodeSACPolicy, StackedTanhGaussianActor, StackedTwinQ

    settings = SACSettings() if settings is None else settings
    evaluator = EvaluatorSettings() if evaluator is None else evaluator
    loss_class, loss_options = StackedSACLoss, {}
    k = graph.num_nodes
    net = {"num_cells": settings.num_cells, "depth": settings.depth, "input_scale": settings.observation_scale}
    critic_net = {**net, "layer_norm": settings.critic_layer_norm}
    if name == "internal":
        actor = StackedTanhGaussianActor(k, obs_dim, action_dim, **net)
        critic = StackedTwinQ(k, obs_dim, action_dim, **critic_net)
        policy = NodeSACPolicy(actor)
    elif name == "external":
        width = obs_dim + graph.goal_code_dim
        actor = StackedTanhGaussianActor(k, width, action_dim, **net)
        critic = StackedTwinQ(k, width, action_dim, **critic_net)
        policy = GoalConditionedSACPolicy(actor, graph)
    elif name == "evaluator" and evaluator.policy == "reference":
        actor = StackedEvaluatorActor(graph, obs_dim, **net)
        critic = StackedEvaluatorCritic(graph, obs_dim, **critic_net)
        policy = EvaluatorPolicy(actor)
    elif name == "evaluator":
        actor = StackedCategoricalEvaluatorActor(graph, obs_dim, target_entropy_fraction=evaluator.entropy_fraction,
                                                 **net)
        critic = StackedCategoricalEvaluatorCritic(graph, obs_dim, **critic_net)
        policy = EvaluatorPolicy(actor)
        loss_class = StackedCategoricalSACLoss
        loss_options = {"backup_entropy": evaluator.backup_entropy, "target_twins": evaluator.target_twins,
                        "critic_loss": evaluator.critic_loss, "huber_delta": evaluator.huber_delta}
    else:
        raise ValueError(f"unknown agent kind {name!r}: expected one of {AGENT_KIND_NAMES}")
    # A graph without edges (the SAC baseline, stacked runs) has no boundary to bootstrap across.
    bootstrap = name != "external" and graph.max_degree > 1
    loss = loss_class(actor, critic, gamma=settings.gamma, neighbour_bootstrap=bootstrap, **loss_options).to(device)
    updater = StackedSACUpdater(loss, actor_lr=settings.actor_lr, critic_lr=settings.critic_lr,
                                alpha_lr=settings.alpha_lr, tau=settings.tau)
    buffers = NodeReplayBuffers(k, capacity=settings.capacity, batch_size=settings.batch_size, device=device)
    return AgentKind(name, buffers, updater), policy


def clone_behaviour(kind: AgentKind, steps: int, *, lr: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Fits the kind's actors to the actions in their own buffers: ``steps`` Adam steps (a fresh optimiser, dropped
    after) on :meth:`StackedSACLoss.cloning_loss`, each on a new batch per node. The critics are untouched. Used
    once, when a demonstrator's warm-up ends (docs/method.md#decision-8-demonstration-warm-up).

    Returns:
        The per-agent cloning loss of the first and of the last step, each [K] (zero for a node whose buffer is not
        ready: it is left unchanged).

    Raises:
        ValueError: ``steps`` is not a positive integer, or the kind is not "internal" or "external" (the
            Evaluators' actions are choice probabilities, not demonstrated moves).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"clone_behaviour: steps must be a positive integer, got {steps!r}")
    if kind.name not in ("internal", "external"):
        raise ValueError(f"clone_behaviour: the {kind.name!r} kind has no demonstrated actions to clone")
    loss = kind.updater.loss
    optimizer = StackedAdam(loss.actor.policy_parameters(), loss.num_stacks, lr=lr)
    first = last = None
    for _ in range(steps):
        batch, ready = kind.buffers.sample()
        cloning = loss.cloning_loss(batch, ready)
        optimizer.zero_grad()
        cloning.sum().backward()
        optimizer.step(ready)
        last = cloning.detach()
        first = last if first is None else first
    return first, last
