"""Backs docs/envs/rod_manipulator.md, "Limitations", and docs/studies/bench_rod_cuda_tests.md.

How well conditioned the checks' grasp-and-turn is: the bar angle after each action, on the CPU and on CUDA, and how
far it spreads when nothing a policy could control changes.

Every world plays ``experts.SQUEEZE_GRASP`` then ``experts.SQUEEZE_TURN`` from a reset (goal 90 degrees). Printed:
- per device, one world's bar angle and node after every action (the grasp's 8, then the turn's 3); on CUDA
  also the same world with the kernels launched one by one (``capture=False``), and ``--cuda-worlds`` identical
  worlds (they differ only by the order of their atomic sums);
- on the CPU, for each ``--jitter`` scale, ``--cpu-worlds`` worlds whose normalised frame-angle actions are shifted by
  uniform noise in [-scale, scale] (world 0 unshifted, seed 0): the spread of their final angles over the worlds that
  keep the bar, and how many keep it.
``tests/envs/test_rod_manipulator_cuda.py`` checks CUDA against the CPU's 1e-6 band with the same worlds.

Run:
    OMP_NUM_THREADS=1 python recipes/studies/probe_rod_turn_sensitivity.py               # the CPU (and cuda:0 if any)
    OMP_NUM_THREADS=1 python recipes/studies/probe_rod_turn_sensitivity.py --jitter 1e-6 1e-5 1e-4
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN  # noqa: E402

GOAL = 90.0


@dataclass
class Config:
    jitter: list[float] = field(default_factory=lambda: [1e-6, 1e-5])
    """action noise scales of the CPU bands (normalised actions: 1 is 45 degrees of frame angle)"""
    cpu_worlds: int = 16
    """worlds per CPU band (world 0 unshifted)"""
    cuda_worlds: int = 8
    """identical CUDA worlds"""
    cuda: bool = True
    """also probe cuda:0 when torch sees a GPU"""


def cpu_jitter(worlds: int, scale: float) -> torch.Tensor:
    """Per-world action offsets: world 0 none, the others uniform in [-scale, scale] on the 8 frame angles (seed 0)."""
    offsets = torch.zeros(worlds, 9)
    noise = torch.rand(worlds - 1, 8, generator=torch.Generator().manual_seed(0))
    offsets[1:, :8] = scale * (2 * noise - 1)
    return offsets


def grasp_then_turn(device: str, offsets: torch.Tensor, capture: bool | None = None) -> list[dict[str, torch.Tensor]]:
    """Every world plays the grasp then the turn from a reset, world k's actions shifted by ``offsets[k]``; the env's
    outputs after every action."""
    env = RodManipulatorEnv(offsets.shape[0], device=device, seed=0, capture=capture)
    env.reset_tensors(goal=torch.full((env.num_envs,), GOAL, device=device))
    offsets = offsets.to(device)
    return [env.step_tensors(torch.tensor([action] * env.num_envs, dtype=torch.float32, device=device) + offsets)
            for action in SQUEEZE_GRASP + SQUEEZE_TURN]


def keeps_the_bar(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """Per world: still in a grasp node (1-4)."""
    node = out["contact"].reshape(-1)
    return (node >= 1) & (node <= 4)


def first_grasp(outputs: list[dict[str, torch.Tensor]]) -> torch.Tensor:
    """Per world: the index of the first action after which it is in a grasp node (the fingers close on the bar)."""
    return torch.stack([keeps_the_bar(o) for o in outputs]).int().argmax(0)


def describe(name: str, outputs: list[dict[str, torch.Tensor]]) -> None:
    angles = torch.stack([o["bar_angle"].reshape(-1).cpu() for o in outputs])
    nodes = [o["contact"].reshape(-1)[0].item() for o in outputs]
    print(f"{name:28s} world 0, angle per action: " + " ".join(f"{a:7.2f}" for a in angles[:, 0].tolist())
          + f"   nodes: {nodes}")
    if angles.shape[1] > 1:
        print(f"{'':28s} final angle over {angles.shape[1]} worlds: [{angles[-1].min():.2f}, {angles[-1].max():.2f}]")


def main(config: Config) -> None:
    describe("cpu", grasp_then_turn("cpu", torch.zeros(1, 9)))
    if config.cuda and torch.cuda.is_available():
        describe("cuda:0 (CUDA graph)", grasp_then_turn("cuda:0", torch.zeros(1, 9)))
        describe("cuda:0 (launches)", grasp_then_turn("cuda:0", torch.zeros(1, 9), capture=False))
        describe(f"cuda:0 x{config.cuda_worlds}", grasp_then_turn("cuda:0", torch.zeros(config.cuda_worlds, 9)))
    for scale in config.jitter:
        final = grasp_then_turn("cpu", cpu_jitter(config.cpu_worlds, scale))[-1]
        kept = keeps_the_bar(final)
        angles = final["bar_angle"].reshape(-1)[kept]
        band = f"[{angles.min():.2f}, {angles.max():.2f}]" if kept.any() else "none"
        print(f"cpu, actions +-{scale:g}: {int(kept.sum())} of {config.cpu_worlds} worlds keep the bar, "
              f"their final angles {band}")


if __name__ == "__main__":
    main(tyro.cli(Config))
