"""The configuration-graph agent of a graph run, built once for every recipe that needs it: ``recipes/train_graph.py``
trains it, ``recipes/evaluate.py`` rebuilds it from a saved run and loads its checkpoint.

:class:`GraphRunConfig` is the graph recipe's configuration (what a run's ``config.json`` holds), :func:`resolve`
fills its unset choices from the task, :func:`build_graph_agent` composes the graph, the Selector, the learned agent
kinds (external, internal, Evaluators, in that order: the networks' initial draws follow it), the task's agents and
the controller, and :func:`transfer_experiment` is the paper's swap evaluation of a trained agent. The recipe passes
the task (``load_task(config.task, cgraph_envs.make_task)``), so this module imports no environment package.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

import torch
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from cgraph_trl.agents import AgentKind, make_sac_agent_kind
from cgraph_trl.data.selector_data import collect_labelled_states, load_selector
from cgraph_trl.errors import ConfigError
from cgraph_trl.evaluation import evaluate_controller
from cgraph_trl.experiments.config import (
    BufferConfig,
    EvaluatorConfig,
    GraphNetworkConfig,
    GraphOptimConfig,
    TrainingRunConfig,
    evaluator_settings,
    fill_defaults,
    sac_settings,
)
from cgraph_trl.experiments.training import check_choices, make_env, make_warmup
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import AttentionSelector, BlockSelector
from cgraph_trl.objectives.selector import train_selector
from cgraph_trl.task import EnvSizes, GraphTask, env_sizes

__all__ = ["TRANSFER_SEED", "GraphAgent", "GraphRunConfig", "build_graph_agent", "make_selector", "resolve",
           "transfer_experiment"]

TRANSFER_SEED = 2_000_003
"""Seed of the transfer experiment's fixed episodes, apart from the training and evaluation ones."""


@dataclasses.dataclass
class GraphRunConfig(TrainingRunConfig):
    """Configuration-graph agent on a task."""

    RETIRED_SETTINGS: ClassVar[tuple[str, ...]] = ("transfer_only",)
    """Settings that older runs' config.json hold and that no longer change anything (``transfer_only``: the
    transfer experiment of a saved run is ``recipes/evaluate.py --transfer`` now); a saved run is read without
    them (:func:`~cgraph_trl.experiments.run_folder.load_config`)."""

    task: str = ""
    """the task: a name of the recipe's task registry or 'package.module:make_task' (the recipe sets the default)"""
    seed: int = 0
    """run seed (torch, numpy, python; the training env uses 10 * seed as the authors' code)"""
    selector: str | None = None
    """Selector: one the task offers or 'learned' (None: the task's default)"""
    selector_states: int = 50_000
    """labelled states collected for the learned Selector [states]"""
    selector_checkpoint: str | None = None
    """with --selector learned: a selector.pt of recipes/train_selector.py to load, not train"""
    internal: str | None = None
    """internal agents: 'sac' or one the task offers (None: the task's default)"""
    external: str | None = None
    """external agents: 'sac' (goal-conditioned, HER) or one the task offers (None: the task's default)"""
    transfer_episodes: int = 1000
    """with --internal sac: after training, evaluate on this many fixed episodes with the learned internal agents,
    with each agent the task offers swapped into some nodes (the paper's transfer experiment) and with the task's
    Evaluator rule in the Evaluators' place (0 skips; recipes/evaluate.py --transfer runs it on a saved run)"""
    penalty: float = -1.0
    """the boundary penalty: the Evaluator's reward when a 'stay' step crosses into another node"""
    penalty_mode: Literal["replace", "add", "none"] = "replace"
    """how the boundary penalty enters such a step's reward: 'replace' it (the authors' code), 'add' to it, or 'none'
    (the reward as it is)"""
    her_rewards: tuple[float, float, float] = (-1.0, 20.0, -2.0)
    """external relabelling rewards (step, success, failure)"""
    option_discount: Literal["none", "smdp"] = "none"
    """Evaluator option transitions: 'none' (the authors' code's: the option's rewards summed, bootstrap gamma^1) or
    'smdp' (discounted within the option, bootstrap gamma^T for T actions; docs/method.md#transition-routing)"""
    stack: int = 1
    """independent runs trained together in this process (seeds: one stacked update steps every run's agents): the
    graph's disjoint union, a block of num_envs training envs and eval_episodes episodes per run; the runs share
    the Selector and the node identifiers. Internal agents 'sac' or one that reads no node, external 'sac', no rule
    warm-up, no transfer experiment or recorded episode"""
    buffer: BufferConfig = dataclasses.field(default_factory=BufferConfig)
    optim: GraphOptimConfig = dataclasses.field(default_factory=GraphOptimConfig)
    network: GraphNetworkConfig = dataclasses.field(default_factory=GraphNetworkConfig)
    evaluator: EvaluatorConfig = dataclasses.field(default_factory=EvaluatorConfig)


def resolve(config: GraphRunConfig, task: GraphTask) -> GraphRunConfig:
    """Fills every field left at None with the task's (or the recipe's) default and checks the choices; the
    resolved config is what config.json records.

    Raises:
        ConfigError: A choice the task does not offer, a bad Evaluator option, or a stack the agents cannot serve.
    """
    config = dataclasses.replace(
        config,
        selector=config.selector or task.defaults.selector or next(iter(task.selectors)),
        internal=config.internal or task.defaults.internal,
        external=config.external or task.defaults.external,
        collector=dataclasses.replace(config.collector, total_frames=config.collector.total_frames
                                      or task.defaults.total_frames),
    )
    config = fill_defaults(config)
    check_choices(task, selector=config.selector, internal=config.internal, external=config.external)
    evaluator_settings(config.evaluator)
    if config.stack < 1:
        raise ConfigError(f"--stack must be >= 1, got {config.stack}")
    if config.stack > 1 and (config.external != "sac" or config.collector.warmup == "rule"):
        raise ConfigError(f"--stack {config.stack} needs --external sac and no --collector.warmup rule (the task's "
                          "expert options and Evaluator rule read one run's node numbers)")
    return config


def make_selector(config: GraphRunConfig, task: GraphTask, graph: ConfigurationGraph, env: EnvBase, obs_dim: int,
                  report: dict) -> torch.nn.Module:
    """The Selector; the learned one is trained here on labelled states of the task's exploration policy (a run
    with ``config.resume`` set restores it from its checkpoint instead, and its training figures go to ``report``)."""
    if config.selector != "learned":
        return task.selectors[config.selector](env)
    if config.selector_checkpoint is not None:
        return load_selector(config.selector_checkpoint, graph=graph).to(config.env.device).requires_grad_(False)
    selector = AttentionSelector(graph, obs_dim, num_cells=config.network.selector_num_cells).to(config.env.device)
    if config.resume is None:  # a resumed run restores the trained Selector from its checkpoint
        data_env = make_env(task, config.env, config.env.num_envs, seed=10 * config.seed + 7)
        data = collect_labelled_states(data_env, config.selector_states, label_key=task.selector_label_key,
                                       exploration=task.exploration)
        result = train_selector(selector, data["observation"], data["label"], lr=config.optim.selector_lr,
                                max_epochs=config.optim.selector_epochs, seed=config.seed)
        report.update(selector_test_accuracy=result.test_accuracy, selector_sizes=result.sizes)
    return selector.requires_grad_(False)


@dataclasses.dataclass
class GraphAgent:
    """The parts :func:`build_graph_agent` composes.

    Attributes:
        graph: The run's graph (with ``config.stack`` runs, their disjoint union: run g owns nodes [g L, (g + 1) L)).
        selector: The Selector (a :class:`BlockSelector` over stacked runs).
        kinds: The learned agent kinds (loss, updater, buffers) by name, in construction order (no "evaluator" with
            ``--evaluator.no-learn``).
        policies: Their collection policies by name (``"evaluator"`` always; ``"internal"``, ``"external"`` when SAC).
        internal: The internal agent of every node.
        external: The external agent of every node.
        controller: The hierarchical controller over them, on the run's device.
        sizes: The env's sizes.
        report: The learned Selector's training figures (empty for another Selector or a resumed run).
    """

    graph: ConfigurationGraph
    selector: torch.nn.Module
    kinds: dict[str, AgentKind]
    policies: dict[str, torch.nn.Module]
    internal: torch.nn.Module
    external: torch.nn.Module
    controller: HierarchicalController
    sizes: EnvSizes
    report: dict[str, Any]


def build_graph_agent(config: GraphRunConfig, task: GraphTask, env: EnvBase) -> GraphAgent:
    """The graph agent of a resolved config for the training env ``env`` (made with ``make_env`` as the recipe
    makes it): the same modules, built in the same order (so the same initial draws after ``seed_everything``),
    whether a run trains them or a saved run's checkpoint replaces their weights.

    Raises:
        ConfigError: A warm-up the task cannot serve (:func:`~cgraph_trl.experiments.training.make_warmup`).
    """
    runs, device = config.stack, config.env.device
    sizes = env_sizes(env)
    run_graph = ConfigurationGraph(task.neighbours, identifier_dim=config.network.identifier_dim,
                                   names=task.node_names)
    report: dict[str, Any] = {}
    selector = make_selector(config, task, run_graph, env, sizes.obs_dim, report)
    graph = run_graph.repeated(runs)  # stacked runs: run g owns nodes [g L, (g + 1) L)
    if runs > 1:
        selector = BlockSelector(selector, stack=runs)
    settings = sac_settings(config.network, config.optim, config.buffer, observation_scale=task.observation_scale)
    learned = [name for name in ("external", "internal") if getattr(config, name) == "sac"] + ["evaluator"]
    kinds, policies = {}, {}
    for name in learned:  # in this order: the networks' initial draws follow it
        kind_settings = dataclasses.replace(
            settings, alpha_lr=config.evaluator.alpha_lr,
            critic_lr=config.evaluator.critic_lr or settings.critic_lr) if name == "evaluator" else settings
        kinds[name], policies[name] = make_sac_agent_kind(
            name, graph, obs_dim=sizes.obs_dim, action_dim=sizes.action_dim, settings=kind_settings,
            evaluator=evaluator_settings(config.evaluator), device=device)
    if not config.evaluator.learn:  # drawn as above (the same initial networks), then left out of the learned kinds
        del kinds["evaluator"]
    internal = policies.get("internal") or task.internal_agents[config.internal].make(env)
    external = policies.get("external") or task.external_agents[config.external].make(env)
    controller = HierarchicalController(graph, selector, policies["evaluator"], [internal] * graph.num_nodes,
                                        [external] * graph.num_nodes, action_spec=env.action_spec,
                                        **make_warmup(task, config.collector.warmup, env,
                                                       rule_share=config.evaluator.warmup_rule_share))
    controller.to(device)
    return GraphAgent(graph, selector, kinds, policies, internal, external, controller, sizes, report)


def transfer_experiment(config: GraphRunConfig, task: GraphTask, agent: GraphAgent) -> dict:
    """The trained agent with its internal agents swapped for each agent the task offers in some nodes (Selector,
    Evaluators and external agents unchanged), then with its Evaluators swapped for the task's Evaluator rule
    (the learned agents unchanged), on the same ``config.transfer_episodes`` fixed episodes: the change of mean
    return against all-learned, success and return per goal class and the task's episode metrics. The rule row
    tells a learned Evaluator's bad choice (the rule returns more) from a reward that does not pay for success (the
    rule succeeds more and returns less). The internal swaps need ``config.internal == "sac"``; without them and
    without an Evaluator rule the result is empty."""
    graph, selector, internal, external = agent.graph, agent.selector, agent.internal, agent.external
    evaluator = agent.policies["evaluator"]

    def evaluate(base, evaluator, internal_agents) -> dict:
        controller = HierarchicalController(graph, selector, evaluator, internal_agents, [external] * graph.num_nodes,
                                            action_spec=base.action_spec).to(config.env.device)
        env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer(base.device)))
        scores, episodes = evaluate_controller(controller, env, seed=TRANSFER_SEED, max_steps=base.max_episode_steps,
                                               trace_keys=task.trace_keys)
        metrics = task.episode_metrics(episodes) if task.episode_metrics else {}
        return {**scores, "success_by_goal": task.success_by_class(episodes),
                "return_by_goal": task.mean_by_class(episodes, "episode_return"), "metrics": metrics}

    learned_internal = [internal] * graph.num_nodes
    results = {}
    for offer_name, offer in task.internal_agents.items() if config.internal == "sac" else ():
        swaps = task.defaults.transfer_swaps
        if swaps is None:
            swaps = {f"{offer_name}_all_nodes": tuple(range(graph.num_nodes))}
        base = make_env(task, config.env, config.transfer_episodes, seed=0, features=offer.env_features)
        offered = offer.make(base).to(config.env.device)
        for name, nodes in {"learned": (), **swaps}.items():
            swapped = [offered if node in nodes else internal for node in range(graph.num_nodes)]
            results[name] = evaluate(base, evaluator, swapped)
    if task.evaluator_rule is not None:
        base = make_env(task, config.env, config.transfer_episodes, seed=0,  # what the run's own agents read
                        features=task.env_features(config.internal, config.external))
        if "learned" not in results:
            results["learned"] = evaluate(base, evaluator, learned_internal)
        results["evaluator_rule"] = evaluate(base, task.evaluator_rule.make(base).to(config.env.device),
                                             learned_internal)
    learned = results.get("learned", {}).get("mean_return")
    for result in results.values():
        result["return_change_percent"] = 100.0 * (result["mean_return"] - learned) / abs(learned)
    return results
