"""The benchmark recipes' synthetic inputs and timing: random stacked transitions, and the mean seconds of a call
with the device synchronised around the timed loop."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

__all__ = ["random_batch", "random_next_node", "seconds_per_call"]


def random_next_node(num_stacks: int, batch: int, boundary_fraction: float) -> torch.Tensor:
    """Next nodes [K, B]: the own node, except a boundary_fraction of samples moved to a uniform other node."""
    own = torch.arange(num_stacks)[:, None].expand(num_stacks, batch)
    moved = torch.rand(num_stacks, batch) < boundary_fraction
    other = (own + torch.randint(1, max(num_stacks, 2), (num_stacks, batch))) % num_stacks
    return torch.where(moved, other, own)


def random_batch(
    num_stacks: int, batch: int, obs_dim: int, action: torch.Tensor, device: str, boundary_fraction: float
) -> TensorDict:
    """A stacked batch [K, B] of random transitions, a boundary_fraction of them crossing to another node."""
    return TensorDict(
        {
            "observation": torch.randn(num_stacks, batch, obs_dim),
            "action": action,
            "reward": torch.randn(num_stacks, batch, 1),
            ("next", "observation"): torch.randn(num_stacks, batch, obs_dim),
            ("next", "done"): torch.rand(num_stacks, batch, 1) < 0.05,
            ("next", "node"): random_next_node(num_stacks, batch, boundary_fraction),
        },
        [num_stacks, batch],
    ).to(device)


def seconds_per_call(fn: Callable[[], None], iterations: int, warmup: int, device: str) -> float:
    """Mean wall-clock seconds of fn (device synchronised around the timed loop)."""
    synchronize = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(warmup):
        fn()
    synchronize()
    start = time.perf_counter()
    for _ in range(iterations):
        fn()
    synchronize()
    return (time.perf_counter() - start) / iterations
