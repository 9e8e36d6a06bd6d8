"""Train the SAC baseline on CartStemContact: the graph kit with a one-node graph [[0]] (no separate SAC code).

The one node's Evaluator always stays, so its internal SAC agent acts at every step. Two presets (project decision 5):
``same-settings`` uses the internal agents' settings of the graph method (batch 128, 1/6 gradient step per env
step); ``sb3`` reproduces the reference's stable-baselines3 run (batch 200, 5 gradient steps per env step, learning
from step 500; algorithm.md §11). Explicit ``--buffer.batch-size`` / ``--optim.updates-per-frame`` /
``--optim.learning-starts`` override the preset.

``--stack G`` trains G independent runs in this one process: G disjoint one-node graphs (one stacked update steps
all G agents), G blocks of ``--env.num-envs`` training environments and of ``--env.eval-episodes`` evaluation
episodes; every count (frames, intervals, updates per frame) is per run. This is what makes the SB3 preset's 5
gradient steps per env step affordable on a GPU (see docs/results.md).

Run:
    python recipes/train_sac_cart_stem_contact.py                    # preset same-settings
    python recipes/train_sac_cart_stem_contact.py --preset sb3
    python recipes/train_sac_cart_stem_contact.py --preset sb3 --stack 5 --env.device cuda:0
    python recipes/train_sac_cart_stem_contact.py --resume runs/train_sac_cart_stem_contact/<timestamp>
Outputs in runs/train_sac_cart_stem_contact/<timestamp>/: config.json, TensorBoard events, checkpoint.pt,
learning_curve.png, summary.json (also printed); with ``--stack G``, learning_curve.png and summary.json per run in
run_<g>/ and the evaluation scalars under eval/group_<g>/.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import torch
import tqdm
import tyro
from cgraph_envs import CartStemContactEnv

from cgraph_trl.config import CollectorConfig, EnvConfig, LoggerConfig, make_schedule
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger, config_markdown, open_run, write_run_outputs, write_summary
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import BlockSelector, RuleSelector
from cgraph_trl.trainer import GraphTrainer, SACSettings, make_sac_agent_kind, seed_everything

RECIPE = Path(__file__).stem
PRESETS = {
    "same-settings": {"batch_size": 128, "updates_per_frame": 1.0 / 6.0, "learning_starts": 0},
    "sb3": {"batch_size": 200, "updates_per_frame": 5.0, "learning_starts": 500},
}


@dataclasses.dataclass
class BufferConfig:
    capacity: int = 1_000_000
    """transitions kept"""
    batch_size: int | None = None
    """transitions per gradient step (None: the preset's, 128 or 200)"""


@dataclasses.dataclass
class OptimConfig:
    lr: float = 1e-4
    """Adam learning rate of actor, critics and temperature"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak coefficient of the target critics"""
    updates_per_frame: float | None = None
    """gradient steps per env step (None: the preset's, 1/6 or 5)"""
    learning_starts: int | None = None
    """no gradient step before this many env steps (None: the preset's, 0 or 500)"""


@dataclasses.dataclass
class NetworkConfig:
    num_cells: int = 128
    """hidden width of actor and critics (paper: 512; the graph recipe's default, for a fair comparison)"""
    depth: int = 2
    """hidden layers of actor and critics (paper: 3)"""


@dataclasses.dataclass
class Config:
    """SAC baseline on CartStemContact (a one-node configuration graph)."""

    seed: int = 0
    """run seed (torch, numpy, python; the training env uses 10 * seed as the reference)"""
    stack: int = 1
    """independent runs trained together in this process (stacked networks, a batch of num_envs envs per run)"""
    preset: Literal["same-settings", "sb3"] = "same-settings"
    """baseline settings: the graph method's internal agents, or the reference's SB3 run"""
    resume: str | None = None
    """a run folder (or its checkpoint.pt) to resume; its config.json is used, the other flags are ignored"""
    extend_to: int | None = None
    """with --resume: raise the run's cap to this many training env steps (continues a run that reached its cap)"""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=lambda: CollectorConfig(total_frames=250_000))
    buffer: BufferConfig = dataclasses.field(default_factory=BufferConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)


def resolve_preset(config: Config) -> Config:
    """Fills the preset's values into the fields left at None (the resolved config is what config.json records)."""
    preset = PRESETS[config.preset]
    buffer = dataclasses.replace(config.buffer, batch_size=config.buffer.batch_size or preset["batch_size"])
    optim = dataclasses.replace(
        config.optim,
        updates_per_frame=preset["updates_per_frame"] if config.optim.updates_per_frame is None
        else config.optim.updates_per_frame,
        learning_starts=preset["learning_starts"] if config.optim.learning_starts is None
        else config.optim.learning_starts,
    )
    return dataclasses.replace(config, buffer=buffer, optim=optim)


def single_node(observation: torch.Tensor) -> torch.Tensor:
    """The Selector of a one-node graph: every state is in node 0."""
    return torch.zeros(observation.shape[:-1], dtype=torch.long, device=observation.device)


def main(config: Config) -> dict:
    # ---------------------------------------------------------------- run folder, config, seeding
    root = Path(config.logger.root) if config.logger.root else Path(__file__).resolve().parents[1] / "runs"
    run_dir, config, state = open_run(RECIPE, resolve_preset(config), root=root, resume=config.resume,
                                      extend_to=config.extend_to)
    seed_everything(config.seed)
    device = config.env.device

    # ---------------------------------------------------------------- environments
    runs, num_envs = config.stack, config.env.num_envs * config.stack
    env = CartStemContactEnv(num_envs, device=device, reset_mode=config.env.reset_mode, seed=10 * config.seed)
    eval_env = CartStemContactEnv(config.env.eval_episodes * runs, device=device, reset_mode=config.env.reset_mode,
                                  seed=0)

    # ---------------------------------------------------------------- modules, losses, buffer
    # one node per run, no edges: run g's environments stay in node g and train only agent g
    graph = ConfigurationGraph([[node] for node in range(runs)], identifier_dim=1,
                               names=tuple(f"run_{node}" for node in range(runs)) if runs > 1 else ("all",))
    settings = SACSettings(num_cells=config.network.num_cells, depth=config.network.depth, actor_lr=config.optim.lr,
                           critic_lr=config.optim.lr, alpha_lr=config.optim.lr, gamma=config.optim.gamma,
                           tau=config.optim.tau, capacity=config.buffer.capacity, batch_size=config.buffer.batch_size)
    kind, policy = make_sac_agent_kind("internal", graph, obs_dim=8, action_dim=1, settings=settings, device=device)
    selector = BlockSelector(RuleSelector(single_node, in_keys=["observation"], num_nodes=1), groups=runs)
    controller = HierarchicalController(graph, selector, None, [policy] * runs, [None] * runs,
                                        action_spec=env.action_spec)
    controller.to(device)
    router = TransitionRouter(graph, num_envs, obs_dim=8, action_dim=1, gamma=config.optim.gamma, device=device)

    # ---------------------------------------------------------------- trainer (collector, schedule, logging)
    schedule = make_schedule(config.collector, config.logger, updates_per_frame=config.optim.updates_per_frame,
                             learning_starts=config.optim.learning_starts)
    logger = TrainingLogger(run_dir, purge_step=state["frames"] + 1 if state else None)
    if state is None:
        logger.text("config", config_markdown(dataclasses.asdict(config)))
    trainer = GraphTrainer(env, eval_env, controller, router, [kind], config=schedule, logger=logger,
                           checkpoint_path=run_dir / "checkpoint.pt",
                           eval_positions=lambda obs: {"x_cart": obs[:, 0], "x_tip": obs[:, 1], "x_goal": obs[:, 7]},
                           groups=runs)
    if state is not None:
        trainer.load_state_dict(state)

    # ---------------------------------------------------------------- training loop
    with tqdm.tqdm(total=schedule.total_frames, initial=trainer.frames, unit="step", disable=not config.logger.progress,
                   desc=RECIPE) as bar:
        summary = trainer.train(progress=bar)
    logger.close()
    summary = {"recipe": RECIPE, "run_dir": str(run_dir), "seed": config.seed, "preset": config.preset,
               "stack": runs, **summary}
    curve = {"window": schedule.solve_window, "threshold": schedule.solve_threshold}
    if runs == 1:
        write_run_outputs(run_dir, summary, **curve)
    else:
        for group, run_summary in enumerate(summary["groups"]):
            write_run_outputs(run_dir / f"run_{group}", run_summary, **curve)
        write_summary(run_dir / "summary.json", summary)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Config))
