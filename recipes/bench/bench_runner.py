"""What the Ray layer of the comparison runner costs against its local process pool, on this machine.

Two measurements, both backends alternating, ``--repeats`` times:
- ``sweep``: ``recipes/compare.py run`` of 4 tiny SAC runs (1,200 env steps each, 1x16 networks, 10 evaluation
  episodes), 2 at a time (``--jobs 2``: a local Ray instance of 2 CPUs, or 2 threads), wall-clock of the command;
  plus each run's launch-to-exit time from its attempts.json.
- ``noop``: the runner alone (``cgraph_trl.experiments.runner.run_all``) on 4 runs of a script that does nothing: the
  fixed cost of each backend; for Ray also split into ``ray.init``, the 4 runs, and ``ray.shutdown``.

Run:
    python recipes/bench/bench_runner.py --output docs/bench/runner_overhead.json
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tyro

from cgraph_trl.experiments.runner import RunSpec, read_attempts, run_all

REPO = Path(__file__).resolve().parents[2]


@dataclasses.dataclass
class Config:
    """Ray runner overhead against the local pool."""

    repeats: int = 3
    """repetitions of each measurement (backends alternating)"""
    frames: int = 1200
    """env steps of each tiny run"""
    skip_sweep: bool = False
    """only the no-op measurement"""
    output: str | None = None
    """JSON file for the figures"""


def cpu_model() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in subprocess.run(
            ["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines()
            if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor()


def run_durations(root: Path) -> list[float]:
    durations = []
    for record in sorted(root.glob("*/seed_*/attempts.json")):
        attempt = read_attempts(record.parent)["attempts"][-1]
        started = datetime.datetime.fromisoformat(attempt["started"])
        durations.append((datetime.datetime.fromisoformat(attempt["ended"]) - started).total_seconds())
    return durations


def main(config: Config) -> dict:
    scratch = Path(tempfile.mkdtemp(prefix="bench_runner_"))
    results = {"date": time.strftime("%Y-%m-%d"), "cpu": cpu_model(), "cores": os.cpu_count(),
               "python": platform.python_version(), "sweep": [], "noop": [], "noop_ray_split": []}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    try:
        for repeat in range(config.repeats):
            for backend in ("local", "ray"):
                if config.skip_sweep:
                    break
                root = scratch / f"sweep-{backend}-{repeat}"
                command = [sys.executable, str(REPO / "recipes" / "compare.py"), "run", "--backend", backend,
                           "--jobs", "2", "--methods", "sac", "--seeds", "0", "1", "2", "3", "--frames",
                           f"sac={config.frames}", "--num-cells", "16", "--depth", "1", "--eval-episodes", "10",
                           "--root", str(root)]
                load = os.getloadavg()[0]
                start = time.perf_counter()
                subprocess.run(command, env=env, capture_output=True, check=True)
                row = {"repeat": repeat, "backend": backend, "wall_s": round(time.perf_counter() - start, 2),
                       "run_s": run_durations(root), "load_before": round(load, 2),
                       "load_after": round(os.getloadavg()[0], 2)}
                results["sweep"].append(row)
                print(row, flush=True)
            noop = scratch / "noop.py"
            noop.write_text('"""A stand-in recipe that does nothing."""\n')
            for backend in ("local", "ray"):
                root = scratch / f"noop-{backend}-{repeat}"
                specs = [RunSpec(name=f"noop/seed_{k}", folder=str(root / f"seed_{k}"), script=str(noop), args=())
                         for k in range(4)]
                start = time.perf_counter()
                run_all(specs, backend=backend, jobs=2, report=lambda line: None)
                row = {"repeat": repeat, "backend": backend, "wall_s": round(time.perf_counter() - start, 2)}
                results["noop"].append(row)
                print(row, flush=True)
            import ray

            root = scratch / f"noop-split-{repeat}"
            specs = [RunSpec(name=f"noop/seed_{k}", folder=str(root / f"seed_{k}"), script=str(noop), args=())
                     for k in range(4)]
            start = time.perf_counter()
            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING")
            initialised = time.perf_counter()
            run_all(specs, backend="ray", report=lambda line: None)
            ran = time.perf_counter()
            ray.shutdown()
            row = {"repeat": repeat, "init_s": round(initialised - start, 2), "runs_s": round(ran - initialised, 2),
                   "shutdown_s": round(time.perf_counter() - ran, 2)}
            results["noop_ray_split"].append(row)
            print(row, flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    if config.output:
        Path(config.output).write_text(json.dumps(results, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
