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
The agent's construction is cgraph_trl/experiments/graph_agent.py's (recipes/evaluate.py rebuilds a saved run from it
and evaluates it: fixed episodes, goals of your choice, the transfer experiment).
Outputs in runs/train_graph/<timestamp>/: config.json, TensorBoard events, checkpoint.pt, learning_curve.png,
summary.json (also printed), episode.gif and episode_nodes.png (a solved evaluation episode of a hard goal class).
Watch with ``tensorboard --logdir runs``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cgraph_envs

from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.experiments.config import (
    BufferConfig,
    ConfigError,
    EvaluatorConfig,
    GraphNetworkConfig,
    make_schedule,
    run_cli,
)
from cgraph_trl.experiments.graph_agent import GraphRunConfig, build_graph_agent, resolve, transfer_experiment
from cgraph_trl.experiments.run_folder import open_run, repository_runs
from cgraph_trl.experiments.training import (
    load_task,
    make_env,
    make_trainer,
    record_episode,
    train_with_progress,
    write_outputs,
)
from cgraph_trl.trainer import seed_everything

__all__ = ["BufferConfig", "Config", "ConfigError", "EvaluatorConfig", "GraphNetworkConfig", "main"]

RECIPE = Path(__file__).stem


@dataclasses.dataclass
class Config(GraphRunConfig):
    """Configuration-graph agent on a task."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS: cart_stem_contact, rod_manipulator; or 'package.module:make_task')"""
    selector: str | None = None
    """Selector: one the task offers (cart_stem_contact: rule, contact; rod_manipulator: contact) or 'learned'
    (None: the task's default)"""
    internal: str | None = None
    """internal agents: 'sac' or one the task offers (cart_stem_contact: qp; rod_manipulator: turn) (None: the
    task's default)"""
    external: str | None = None
    """external agents: 'sac' (goal-conditioned, HER) or one the task offers (rod_manipulator: expert)
    (None: the task's default)"""


def main(config: Config) -> dict:
    # ---------------------------------------------------------------- run folder, config, seeding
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

    # ---------------------------------------------------------------- modules (cgraph_trl/experiments/graph_agent.py)
    agent = build_graph_agent(config, task, env)
    sizes, controller, report = agent.sizes, agent.controller, agent.report
    router = TransitionRouter(agent.graph, env.batch_size[0], obs_dim=sizes.obs_dim, action_dim=sizes.action_dim,
                              max_episode_steps=sizes.max_episode_steps, penalty=config.penalty,
                              penalty_mode=config.penalty_mode, her_rewards=config.her_rewards,
                              gamma=config.optim.gamma, option_discount=config.option_discount,
                              option_lengths=controller.option_lengths.tolist(), device=device)

    # ---------------------------------------------------------------- trainer (collector, schedule, logging)
    schedule = make_schedule(config.collector, config.logger, config.optim)
    trainer, logger = make_trainer(
        task, env, eval_env, controller, router, agent.kinds.values(), schedule=schedule, run_dir=run_dir,
        config=config, state=state, stack=runs, label_keys=task.label_keys,
        scalars={"selector/test_accuracy": report["selector_test_accuracy"]} if "selector_test_accuracy" in report
        else None)

    # ---------------------------------------------------------------- training loop
    summary, wall_clock = train_with_progress(trainer, desc=f"{RECIPE} {task.name}", progress=config.logger.progress)
    logger.close()
    summary = {"recipe": RECIPE, "task": task.name, "run_dir": str(run_dir), "seed": config.seed,
               "selector": config.selector, "internal": config.internal, "external": config.external, "stack": runs,
               **report, **summary}
    if runs > 1:  # one learning curve and summary per run, in run_<g>/
        blocks = trainer.run_episodes(trainer.last_eval)
        for run_summary, episodes in zip(summary["groups"], blocks, strict=True):
            run_summary["final_eval_success_by_goal"] = task.success_by_class(episodes)
        write_outputs(run_dir, summary, schedule, run_summaries=summary["groups"])
        solved = [run_summary["steps_to_solve"] for run_summary in summary["groups"]]
        print(f"{sum(step is not None for step in solved)} of {runs} runs solved (steps to solve {solved}); trained "
              f"{summary['frames']:,} env steps per run in {wall_clock / 60:.1f} min (this process)")
        return summary
    summary["final_eval_success_by_goal"] = task.success_by_class(trainer.last_eval)
    summary["recorded_episode"] = record_episode(trainer, task, run_dir)
    if config.internal == "sac" and (task.internal_agents or task.evaluator_rule) and config.transfer_episodes > 0:
        summary["transfer"] = transfer_experiment(config, task, agent)
    write_outputs(run_dir, summary, schedule)
    solved = summary["steps_to_solve"]
    print(f"{'solved' if solved else 'not solved'} (rolling success >= {schedule.solve_threshold} over "
          f"{schedule.solve_window} evaluations){f' at {solved:,} env steps' if solved else ''}; trained "
          f"{summary['frames']:,} env steps in {wall_clock / 60:.1f} min (this process)")
    return summary


if __name__ == "__main__":
    run_cli(main, Config)
