"""The benchmark recipes' synthetic inputs, timing and record: random stacked transitions, the mean seconds of a call
with the device synchronised around the timed loop, where the figures come from, and the bench.json they write."""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

__all__ = ["SimulatorBenchConfig", "machine_info", "random_batch", "random_next_node", "seconds_per_call",
           "synchronize", "timed", "write_bench"]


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
    return timed(device, warmup, iterations, lambda i: fn())[0]


def timed(device: str | torch.device, warmup: int, steps: int, run_one: Callable[[int], None]) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) per call of ``run_one(i)`` over the timed calls ``i = warmup, ...,
    warmup + steps - 1``, after the untimed ``i = 0, ..., warmup - 1``; the device is synchronised around the timed
    loop."""
    for i in range(warmup):
        run_one(i)
    synchronize(device)
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(warmup, warmup + steps):
        run_one(i)
    synchronize(device)
    return (time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps


@dataclasses.dataclass
class SimulatorBenchConfig:
    """The settings every simulator benchmark has; its recipe's ``BenchConfig`` subclasses it."""

    device: str = "cpu"
    """Torch / Warp device of the batched simulators ("cpu", "cuda:0")."""
    seed: int = 0
    """Seed of the envs and of the random actions."""
    output: Path | None = None
    """JSON file to write (None: runs/<recipe>/<timestamp>/bench.json)."""


def write_bench(recipe: str, config: SimulatorBenchConfig, info: dict, **results: Any) -> dict:
    """The benchmark's record, ``{"config": config (paths as strings), "machine": info, **results}``, written as
    JSON to ``config.output`` (None: ``runs/<recipe>/<timestamp>/bench.json``); prints where, returns it."""
    record = {"config": {key: str(value) if isinstance(value, Path) else value
                         for key, value in dataclasses.asdict(config).items()},
              "machine": info, **results}
    output = config.output
    if output is None:
        output = Path("runs") / recipe / datetime.datetime.now().strftime("%Y%m%d-%H%M%S") / "bench.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(record, indent=2))
    print(f"\nwrote {output}")
    return record


def synchronize(device: str | torch.device) -> None:
    """Wait for the queued GPU work of torch and Warp on ``device`` (nothing to do on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        import warp as wp

        torch.cuda.synchronize(device)
        wp.synchronize_device(str(device))


def machine_info() -> dict[str, str | int]:
    """Where the figures come from: platform, CPU model and count, threads, load, the versions of torch, Warp and
    Newton, the date, and the GPU if there is one."""
    info: dict[str, str | int] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count() or 0,
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""),
        "torch": torch.__version__,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    for key, distribution in (("warp", "warp-lang"), ("newton", "newton")):
        try:
            info[key] = importlib.metadata.version(distribution)
        except importlib.metadata.PackageNotFoundError:
            pass
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        info["cpu_model"] = next(line.split(":", 1)[1].strip() for line in lscpu.splitlines()
                                 if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        pass
    try:
        info["load_average"] = " ".join(f"{load:.2f}" for load in os.getloadavg())
    except OSError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info
