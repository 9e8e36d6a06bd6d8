"""Benchmark: what stacking seeds in one process buys for the SAC baseline's updates (``--stack`` of the SAC recipe).

A stacked run of G seeds does one stacked SAC update for all G agents (``GraphTrainer(stack=G)``), where G separate
processes would do G updates. This measures seed-updates per second (G gradient steps of one agent each per stacked
update) for G = 1, 2, 5, 10 at the SB3 preset's sizes (2x128 networks, batch 200, no neighbour bootstrap, the
baseline's graph having no edges), eager and, on CUDA, as a captured CUDA graph; the ratio is to G = 1 of the same
path in the same run.

Run:
    python recipes/bench/bench_stacked_seeds.py --device cpu --threads 1
    python recipes/bench/bench_stacked_seeds.py --device cuda:0
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import tyro

from cgraph_trl.experiments.bench import random_batch, seconds_per_call
from cgraph_trl.modules.sac import StackedTanhGaussianActor, StackedTwinQ
from cgraph_trl.objectives.capture import CudaGraphUpdater
from cgraph_trl.objectives.sac import StackedSACLoss, StackedSACUpdater

OBS_DIM, ACTION_DIM = 8, 1
"""CartStemContact's observation and action sizes."""


@dataclass
class Config:
    """Stacked-seed update benchmark settings."""

    device: str = "cpu"
    """Torch device ("cpu", "cuda:0")."""
    stacks: list[int] = field(default_factory=lambda: [1, 2, 5, 10])
    """Seeds per stacked update (G)."""
    iterations: int = 200
    """Timed updates per G."""
    warmup: int = 10
    """Untimed updates before timing."""
    batch_size: int = 200
    """Transitions per agent per gradient step (the SB3 preset's)."""
    num_cells: int = 128
    """Hidden width of actor and critics."""
    depth: int = 2
    """Hidden layers."""
    threads: int = 0
    """torch intra-op threads (0 keeps torch's default)."""
    seed: int = 0
    """Torch seed."""


def stacked_update(cfg: Config, stacks: int, *, cuda_graph: bool) -> Callable[[], object]:
    """One SAC update of ``stacks`` one-node agents on a fixed random batch, eager or replayed."""
    net = {"num_cells": cfg.num_cells, "depth": cfg.depth}
    loss = StackedSACLoss(StackedTanhGaussianActor(stacks, OBS_DIM, ACTION_DIM, **net),
                          StackedTwinQ(stacks, OBS_DIM, ACTION_DIM, **net)).to(cfg.device)
    updater = StackedSACUpdater(loss)
    batch = random_batch(stacks, cfg.batch_size, OBS_DIM, torch.rand(stacks, cfg.batch_size, 1) * 2 - 1, cfg.device,
                         0.0)
    if cuda_graph:
        updater = CudaGraphUpdater(updater, batch)
    return lambda: updater.update(batch)


def main(cfg: Config) -> None:
    """Print seed-updates/s per G and path, and the ratio to G = 1."""
    if any(g < 1 for g in cfg.stacks):
        raise ValueError(f"--stacks must be positive, got {cfg.stacks}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    name = torch.cuda.get_device_name(cfg.device) if cfg.device.startswith("cuda") else "cpu"
    print(f"device {cfg.device} ({name}), batch {cfg.batch_size}, networks {cfg.depth}x{cfg.num_cells}, "
          f"threads {torch.get_num_threads()}")
    paths = [False, True] if cfg.device.startswith("cuda") else [False]
    for cuda_graph in paths:
        base = None
        for stacks in cfg.stacks:
            seconds = seconds_per_call(stacked_update(cfg, stacks, cuda_graph=cuda_graph), cfg.iterations,
                                       cfg.warmup, cfg.device)
            rate = stacks / seconds
            base = base or rate
            print(f"{'CUDA graph' if cuda_graph else 'eager':>10}  G={stacks:<3d} {seconds * 1e3:7.3f} ms/update  "
                  f"{rate:9.1f} seed-updates/s  {rate / base:5.2f}x G=1")


if __name__ == "__main__":
    main(tyro.cli(Config))
