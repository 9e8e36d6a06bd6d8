"""Train the SAC baseline on a task: the graph kit with a one-node graph [[0]] (no separate SAC code).

The one node's Evaluator always stays, so its internal SAC agent acts at every step. Presets
(docs/method.md#decision-5-sac-baselines): ``same-settings`` uses the internal agents' settings of the graph method
(batch 128, 1/6 gradient step per env step); ``sb3`` reproduces the authors' code's stable-baselines3 run (batch 200, 5
gradient steps per env step, learning from step 500; docs/method.md#sac-baseline); ``sb3-defaults`` is
Stable-Baselines3's own defaults (batch 256, 1 gradient step per env step, learning from step 100, lr 3e-4,
256x256 networks). Explicit ``--buffer.batch-size`` / ``--optim.updates-per-frame`` / ``--optim.learning-starts``
override the preset.

``--stack G`` trains G independent runs in this one process: G disjoint one-node graphs (one stacked update steps
all G agents), G blocks of ``--env.num-envs`` training environments and of ``--env.eval-episodes`` evaluation
episodes; every count (frames, intervals, updates per frame) is per run. This is what makes the SB3 preset's 5
gradient steps per env step affordable on a GPU (see docs/results.md).

Run:
    python recipes/train_sac.py                                      # CartStemContact, preset same-settings
    python recipes/train_sac.py --preset sb3
    python recipes/train_sac.py --preset sb3 --stack 5 --env.device cuda:0
    python recipes/train_sac.py --task rod_manipulator
    python recipes/train_sac.py --resume runs/train_sac/<timestamp>
Outputs in runs/train_sac/<timestamp>/: config.json, TensorBoard events, checkpoint.pt,
learning_curve.png, summary.json (also printed); with ``--stack G``, learning_curve.png and summary.json per run in
run_<g>/ and the evaluation scalars under eval/group_<g>/.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import cgraph_envs
import torch

from cgraph_trl.agents import make_sac_agent_kind
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.experiments.config import (
    RECIPE_DEFAULTS,
    BufferConfig,
    NetworkConfig,
    OptimConfig,
    TrainingRunConfig,
    fill_defaults,
    make_schedule,
    run_cli,
    sac_settings,
)
from cgraph_trl.experiments.run_folder import open_run, repository_runs
from cgraph_trl.experiments.training import (
    load_task,
    make_env,
    make_trainer,
    make_warmup,
    train_with_progress,
    write_outputs,
)
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import BlockSelector, RuleSelector
from cgraph_trl.task import env_sizes
from cgraph_trl.trainer import seed_everything

RECIPE = Path(__file__).stem
PRESETS = {
    "same-settings": RECIPE_DEFAULTS,
    "sb3": {"network": {"num_cells": 128, "depth": 2},
            "optim": {"lr": 1e-4, "updates_per_frame": 5.0, "learning_starts": 500},
            "buffer": {"batch_size": 200}},
    "sb3-defaults": {"network": {"num_cells": 256, "depth": 2},
                     "optim": {"lr": 3e-4, "updates_per_frame": 1.0, "learning_starts": 100},
                     "buffer": {"batch_size": 256}},
}
"""Values of the fields left at None, per preset (explicit flags win)."""


@dataclasses.dataclass
class Config(TrainingRunConfig):
    """SAC baseline on a task (a one-node configuration graph)."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS: cart_stem_contact, rod_manipulator; or 'package.module:make_task')"""
    seed: int = 0
    """run seed (torch, numpy, python; the training env uses 10 * seed as the authors' code)"""
    stack: int = 1
    """independent runs trained together in this process (stacked networks, a batch of num_envs envs per run)"""
    preset: Literal["same-settings", "sb3", "sb3-defaults"] = "same-settings"
    """settings of the fields left unset: the graph method's internal agents, the authors' code's SB3 run, or
    Stable-Baselines3's own defaults"""
    timeouts_terminal: bool = False
    """treat time-outs as terminal states (the authors' code's SB3 run did; off: a time-out is not terminal)"""
    buffer: BufferConfig = dataclasses.field(default_factory=BufferConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)


def resolve(config: Config) -> Config:
    """Fills the preset's values and the task's run length into the fields left at None (the resolved config is
    what config.json records)."""
    task = load_task(config.task, cgraph_envs.make_task)
    config = fill_defaults(config, PRESETS[config.preset])
    return dataclasses.replace(config, collector=dataclasses.replace(
        config.collector, total_frames=config.collector.total_frames or task.defaults.sac_total_frames))


def single_node(observation: torch.Tensor) -> torch.Tensor:
    """The Selector of a one-node graph: every state is in node 0."""
    return torch.zeros(observation.shape[:-1], dtype=torch.long, device=observation.device)


def main(config: Config) -> dict:
    # ---------------------------------------------------------------- run folder, config, seeding
    run_dir, config, state = open_run(RECIPE, resolve(config), root=repository_runs(__file__, config.logger.root),
                                      resume=config.resume, extend_to=config.extend_to)
    task = load_task(config.task, cgraph_envs.make_task)
    seed_everything(config.seed)
    device = config.env.device

    # ---------------------------------------------------------------- environments (sizes from their specs)
    runs = config.stack
    env = make_env(task, config.env, config.env.num_envs * runs, seed=10 * config.seed)
    eval_env = make_env(task, config.env, config.env.eval_episodes * runs, seed=0, blocks=runs)
    sizes = env_sizes(env)

    # ---------------------------------------------------------------- modules, losses, buffer
    # one node per run, no edges: run g's environments stay in node g and train only agent g
    graph = ConfigurationGraph([[node] for node in range(runs)], identifier_dim=1,
                               names=tuple(f"run_{node}" for node in range(runs)) if runs > 1 else ("all",))
    settings = sac_settings(config.network, config.optim, config.buffer, observation_scale=task.observation_scale)
    kind, policy = make_sac_agent_kind("internal", graph, obs_dim=sizes.obs_dim, action_dim=sizes.action_dim,
                                       settings=settings, device=device)
    selector = BlockSelector(RuleSelector(single_node, in_keys=["observation"], num_nodes=1), stack=runs)
    controller = HierarchicalController(graph, selector, None, [policy] * runs, [None] * runs,
                                        action_spec=env.action_spec,
                                        **make_warmup(task, config.collector.warmup, env))
    controller.to(device)
    router = TransitionRouter(graph, env.batch_size[0], obs_dim=sizes.obs_dim, action_dim=sizes.action_dim,
                              max_episode_steps=sizes.max_episode_steps, gamma=config.optim.gamma,
                              timeouts_terminal=config.timeouts_terminal, device=device)

    # ---------------------------------------------------------------- trainer (collector, schedule, logging)
    schedule = make_schedule(config.collector, config.logger, config.optim)
    trainer, logger = make_trainer(task, env, eval_env, controller, router, [kind], schedule=schedule, run_dir=run_dir,
                                   config=config, state=state, stack=runs)

    # ---------------------------------------------------------------- training loop
    summary, _ = train_with_progress(trainer, desc=f"{RECIPE} {task.name}", progress=config.logger.progress)
    logger.close()
    summary = {"recipe": RECIPE, "task": task.name, "run_dir": str(run_dir), "seed": config.seed,
               "preset": config.preset, "stack": runs, **summary}
    write_outputs(run_dir, summary, schedule, run_summaries=summary["groups"] if runs > 1 else ())
    return summary


if __name__ == "__main__":
    run_cli(main, Config)
