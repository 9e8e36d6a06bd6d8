"""Config groups shared by the training recipes: one definition each, so recipes override defaults, never copy.

Each group is a dataclass with a one-line docstring per field (tyro turns them into ``--help``); a recipe nests them
in its own ``Config`` and changes a default with ``dataclasses.field(default_factory=lambda: Group(x=...))``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from cgraph_trl.trainer import TrainerConfig

__all__ = ["CollectorConfig", "EnvConfig", "LoggerConfig", "make_schedule"]


@dataclasses.dataclass
class EnvConfig:
    num_envs: int = 8
    """training environments simulated together (N)"""
    eval_episodes: int = 100
    """fixed evaluation episodes, run as one batch"""
    reset_mode: Literal["fixed", "sofagym2022"] = "fixed"
    """reset distribution (envs.md 1.8): the fixed clamp, or the reference's sign-flip clamp with goal lag"""
    device: str = "cpu"
    """torch/Warp device of the simulators and networks"""


@dataclasses.dataclass
class CollectorConfig:
    total_frames: int = 150_000
    """training env steps of the whole run (cap)"""
    steps_per_batch: int = 30
    """collector steps per environment per batch [actions]"""
    warmup_frames: int = 500
    """env steps of uniform actions (and random Evaluator) at the start"""
    eval_interval: int = 600
    """env steps between evaluations"""
    stop_after_solved: int | None = 8
    """stop this many evaluations after solving (rolling success >= 0.9); None runs to total_frames"""


@dataclasses.dataclass
class LoggerConfig:
    root: str | None = None
    """folder that holds runs/<recipe>/<timestamp>/ (None: the repository's runs/)"""
    checkpoint_interval: int = 6000
    """env steps between checkpoints (one is always written at the end)"""
    progress: bool = True
    """show a progress bar"""


def make_schedule(collector: CollectorConfig, logger: LoggerConfig, *, updates_per_frame: float,
                  learning_starts: int = 0) -> TrainerConfig:
    """The trainer's schedule from the recipe's collector and logger groups."""
    return TrainerConfig(total_frames=collector.total_frames, steps_per_batch=collector.steps_per_batch,
                         warmup_frames=collector.warmup_frames, learning_starts=learning_starts,
                         updates_per_frame=updates_per_frame, eval_interval=collector.eval_interval,
                         stop_after_solved=collector.stop_after_solved,
                         checkpoint_interval=logger.checkpoint_interval)
