"""Train the configuration-graph agent (Ménager & Duriez, RoboSoft 2024) on a task, on CPU by default.

The task (``--task``, default ``cart_stem_contact``) gives the graph, the Selectors and the agents it offers
(``cgraph_envs.TASKS``; docs/architecture.md). The recipe composes: a Selector (one of the task's rule / collision
Selectors, or the learned attention Selector trained first on labelled states), per-node Evaluators, internal agents
(per-node SAC, or an agent the task offers such as CartStemContact's ProxSuite QP) and external agents
(goal-conditioned SAC with the HER-like relabelling, or the task's expert trajectories, e.g. RodManipulator's).
Every choice left unset takes the task's default.

Run:
    python recipes/train_graph.py                                  # CartStemContact: rule Selector, QP internal
    python recipes/train_graph.py --internal sac                   # SAC internal agents
    python recipes/train_graph.py --selector learned               # learned Selector (data collection first)
    python recipes/train_graph.py --task rod_manipulator           # collision Selector, SAC internal, expert options
    python recipes/train_graph.py --evaluator.policy categorical   # Evaluators choose slots by discrete SAC
    python recipes/train_graph.py --resume runs/train_graph/<timestamp>
Outputs in runs/train_graph/<timestamp>/: config.json, TensorBoard events, checkpoint.pt, learning_curve.png,
summary.json (also printed), episode.gif and episode_nodes.png (a solved evaluation episode of a hard goal class).
Watch with ``tensorboard --logdir runs``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import cgraph_envs
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from cgraph_trl.agents import make_sac_agent_kind
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.data.selector_data import collect_labelled_states, load_selector
from cgraph_trl.evaluation import evaluate_controller
from cgraph_trl.experiments.config import (
    BufferConfig,
    ConfigError,
    EvaluatorConfig,
    GraphNetworkConfig,
    GraphOptimConfig,
    TrainingRunConfig,
    evaluator_settings,
    fill_defaults,
    make_schedule,
    run_cli,
    sac_settings,
)
from cgraph_trl.experiments.run_folder import open_run, repository_runs
from cgraph_trl.experiments.training import (
    check_choices,
    load_task,
    make_env,
    make_trainer,
    make_warmup,
    record_episode,
    train_with_progress,
    write_outputs,
)
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import AttentionSelector, BlockSelector
from cgraph_trl.objectives.selector import train_selector
from cgraph_trl.task import GraphTask, env_sizes
from cgraph_trl.trainer import seed_everything

RECIPE = Path(__file__).stem
TRANSFER_SEED = 2_000_003  # fixed episodes of the transfer experiment, apart from the training and evaluation ones


@dataclasses.dataclass
class Config(TrainingRunConfig):
    """Configuration-graph agent on a task."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS: cart_stem_contact, rod_manipulator; or 'package.module:make_task')"""
    seed: int = 0
    """run seed (torch, numpy, python; the training env uses 10 * seed as the reference)"""
    selector: str | None = None
    """Selector: one the task offers (cart_stem_contact: rule, contact; rod_manipulator: contact) or 'learned'
    (None: the task's default)"""
    selector_states: int = 50_000
    """labelled states collected for the learned Selector [states]"""
    selector_checkpoint: str | None = None
    """with --selector learned: a selector.pt of recipes/train_selector.py to load, not train"""
    internal: str | None = None
    """internal agents: 'sac' or one the task offers (cart_stem_contact: qp) (None: the task's default)"""
    external: str | None = None
    """external agents: 'sac' (goal-conditioned, HER) or one the task offers (rod_manipulator: expert)
    (None: the task's default)"""
    transfer_episodes: int = 1000
    """with --internal sac: after training, evaluate on this many fixed episodes with the learned internal agents,
    with each agent the task offers swapped into some nodes (the paper's transfer experiment) and with the task's
    Evaluator rule in the Evaluators' place (0 skips)"""
    transfer_only: bool = False
    """with --resume: evaluate the checkpoint's agents that way and write transfer.json in the run folder, without
    training or touching its TensorBoard events (any run; the internal swaps only with --internal sac)"""
    penalty: float = -1.0
    """Evaluator reward when a 'stay' step crosses into another node (replaces the reward)"""
    her_rewards: tuple[float, float, float] = (-1.0, 20.0, -2.0)
    """external relabelling rewards (step, success, failure)"""
    option_discount: Literal["none", "smdp"] = "none"
    """Evaluator option transitions: 'none' (the reference's: the option's rewards summed, bootstrap gamma^1) or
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


def resolve(config: Config, task: GraphTask) -> Config:
    """Fills every field left at None with the task's (or this recipe's) default and checks the choices; the
    resolved config is what config.json records."""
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


def make_selector(config: Config, task: GraphTask, graph: ConfigurationGraph, env, obs_dim: int,
                  report: dict) -> torch.nn.Module:
    """The Selector; the learned one is trained here on labelled states of the task's exploration policy."""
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


def transfer_experiment(config: Config, task: GraphTask, graph: ConfigurationGraph, selector, evaluator,
                        internal: torch.nn.Module, external: torch.nn.Module) -> dict:
    """The trained agent with its internal agents swapped for each agent the task offers in some nodes (Selector,
    Evaluators and external agents unchanged), then with its Evaluators swapped for the task's Evaluator rule
    (the learned agents unchanged), on the same fixed episodes: the change of mean return against all-learned,
    success and return per goal class and the task's episode metrics. The rule row tells a learned Evaluator's bad
    choice (the rule returns more) from a reward that does not pay for success (the rule succeeds more and returns
    less)."""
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
        agent = offer.make(base).to(config.env.device)
        for name, nodes in {"learned": (), **swaps}.items():
            swapped = [agent if node in nodes else internal for node in range(graph.num_nodes)]
            results[name] = evaluate(base, evaluator, swapped)
    if task.evaluator_rule is not None:
        base = make_env(task, config.env, config.transfer_episodes, seed=0, features=frozenset())
        if "learned" not in results:
            results["learned"] = evaluate(base, evaluator, learned_internal)
        results["evaluator_rule"] = evaluate(base, task.evaluator_rule.make(base).to(config.env.device),
                                             learned_internal)
    learned = results.get("learned", {}).get("mean_return")
    for result in results.values():
        result["return_change_percent"] = 100.0 * (result["mean_return"] - learned) / abs(learned)
    return results


def main(config: Config) -> dict:
    # ---------------------------------------------------------------- run folder, config, seeding
    transfer_only = config.transfer_only  # a resumed run's config.json replaces the flags
    if transfer_only and config.resume is None:
        raise ConfigError("--transfer-only evaluates a saved run: pass --resume <run folder>")
    config = resolve(config, load_task(config.task, cgraph_envs.make_task))
    run_dir, config, state = open_run(RECIPE, config, root=repository_runs(__file__, config.logger.root),
                                      resume=config.resume, extend_to=config.extend_to)
    task = load_task(config.task, cgraph_envs.make_task)
    seed_everything(config.seed)
    device = config.env.device

    # ---------------------------------------------------------------- environments (sizes from their specs)
    runs = config.stack
    features = task.env_features(config.internal, config.external)
    env = make_env(task, config.env, config.env.num_envs * runs, seed=10 * config.seed, features=features)
    eval_env = make_env(task, config.env, config.env.eval_episodes * runs, seed=0, features=features, blocks=runs)
    sizes = env_sizes(env)

    # ---------------------------------------------------------------- modules, losses, buffers
    run_graph = ConfigurationGraph(task.neighbours, identifier_dim=config.network.identifier_dim,
                                   names=task.node_names)
    report: dict = {}
    selector = make_selector(config, task, run_graph, env, sizes.obs_dim, report)
    graph = run_graph.repeated(runs)  # stacked runs: run g owns nodes [g L, (g + 1) L)
    if runs > 1:
        selector = BlockSelector(selector, groups=runs)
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
    internal = policies.get("internal") or task.internal_agents[config.internal].make(env)
    external = policies.get("external") or task.external_agents[config.external].make(env)
    controller = HierarchicalController(graph, selector, policies["evaluator"], [internal] * graph.num_nodes,
                                        [external] * graph.num_nodes, action_spec=env.action_spec,
                                        **make_warmup(task, config.collector.warmup, env,
                                                       rule_share=config.evaluator.warmup_rule_share))
    controller.to(device)
    router = TransitionRouter(graph, env.batch_size[0], obs_dim=sizes.obs_dim, action_dim=sizes.action_dim,
                              max_episode_steps=sizes.max_episode_steps, penalty=config.penalty,
                              her_rewards=config.her_rewards, gamma=config.optim.gamma,
                              option_discount=config.option_discount,
                              option_lengths=controller.option_lengths.tolist(), device=device)

    # ---------------------------------------------------------------- trainer (collector, schedule, logging)
    schedule = make_schedule(config.collector, config.logger, config.optim)
    trainer, logger = make_trainer(
        task, env, eval_env, controller, router, kinds.values(), schedule=schedule, run_dir=run_dir, config=config,
        state=state, groups=runs, label_keys=task.label_keys, log=not transfer_only,
        scalars={"selector/test_accuracy": report["selector_test_accuracy"]} if "selector_test_accuracy" in report
        else None)
    if transfer_only:
        if runs > 1:
            raise ConfigError(f"--transfer-only evaluates one run; {run_dir} stacks {runs}")
        transfer = transfer_experiment(config, task, graph, selector, policies["evaluator"], internal, external)
        (run_dir / "transfer.json").write_text(json.dumps({"frames": trainer.frames, **transfer}, indent=2) + "\n")
        print(json.dumps(transfer, indent=2))
        return transfer

    # ---------------------------------------------------------------- training loop
    summary, wall_clock = train_with_progress(trainer, desc=f"{RECIPE} {task.name}", progress=config.logger.progress)
    logger.close()
    summary = {"recipe": RECIPE, "task": task.name, "run_dir": str(run_dir), "seed": config.seed,
               "selector": config.selector, "internal": config.internal, "external": config.external, "stack": runs,
               **report, **summary}
    if runs > 1:  # one learning curve and summary per run, in run_<g>/
        blocks = trainer.group_episodes(trainer.last_eval)
        for run_summary, episodes in zip(summary["groups"], blocks, strict=True):
            run_summary["final_eval_success_by_goal"] = task.success_by_class(episodes)
        write_outputs(run_dir, summary, schedule, group_summaries=summary["groups"])
        solved = [run_summary["steps_to_solve"] for run_summary in summary["groups"]]
        print(f"{sum(step is not None for step in solved)} of {runs} runs solved (steps to solve {solved}); trained "
              f"{summary['frames']:,} env steps per run in {wall_clock / 60:.1f} min (this process)")
        return summary
    summary["final_eval_success_by_goal"] = task.success_by_class(trainer.last_eval)
    summary["recorded_episode"] = record_episode(trainer, task, run_dir)
    if config.internal == "sac" and (task.internal_agents or task.evaluator_rule) and config.transfer_episodes > 0:
        summary["transfer"] = transfer_experiment(config, task, graph, selector, policies["evaluator"], internal,
                                                  external)
    write_outputs(run_dir, summary, schedule)
    solved = summary["steps_to_solve"]
    print(f"{'solved' if solved else 'not solved'} (rolling success >= {schedule.solve_threshold} over "
          f"{schedule.solve_window} evaluations){f' at {solved:,} env steps' if solved else ''}; trained "
          f"{summary['frames']:,} env steps in {wall_clock / 60:.1f} min (this process)")
    return summary


if __name__ == "__main__":
    run_cli(main, Config)
