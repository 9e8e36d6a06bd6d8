"""Env-steps/s of RodManipulator against the number of worlds: raw simulator and TorchRL env, with a profile split.

One env-step is one action: the engine's substeps of both fingers, the bar and their contacts (Newton 1.8: by
default 10 ``SolverVBD`` substeps of 0.01 s; ``--engine mujoco``: 50 MuJoCo Warp steps of 2 ms), the drivers and the
measurements. "simulator" times ``RodManipulatorSim.step`` on fixed random
targets (replayed as a CUDA graph on a GPU unless ``--no-capture``); "TorchRL env" times
``RodManipulatorEnv.step_and_maybe_reset`` with random actions, as a collector drives it (goal, reward, partial
resets, the NaN check included). On the CPU the rates are also given per CPU second of this process, which stays
meaningful on a shared machine. A separate, synchronised pass splits one env step into Newton's solver, Newton's
collision detection (within the solver for MuJoCo), our kernels (drivers, measurements) and the torch glue.

Run:
    python recipes/bench/bench_rod_manipulator.py                                        # CPU, 1 16 64 256 worlds
    taskset -c 0 env OMP_NUM_THREADS=1 python recipes/bench/bench_rod_manipulator.py --worlds 64
    python recipes/bench/bench_rod_manipulator.py --device cuda:0 --worlds 64 1024 4096 16384
    python recipes/bench/bench_rod_manipulator.py --device cuda:0 --engine mujoco --worlds 64 1024 4096 16384
    python recipes/bench/bench_rod_manipulator.py --worlds 2 --steps 2 --warmup 1 --profile-steps 1   # smoke test

Prints a markdown table and writes ``bench.json`` (config, machine, results) to
``runs/bench_rod_manipulator/<timestamp>/`` (or ``--output``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams  # noqa: E402

from cgraph_trl.experiments.bench import SimulatorBenchConfig, machine_info, synchronize, timed, write_bench  # noqa: E402


@dataclass
class BenchConfig(SimulatorBenchConfig):
    """What to measure."""

    worlds: list[int] = field(default_factory=lambda: [1, 16, 64, 256])
    """Numbers of worlds (environments) to time."""
    steps: int = 20
    """Timed actions per size."""
    warmup: int = 3
    """Untimed actions per size before timing (kernel load, allocator, the first contacts)."""
    profile_steps: int = 5
    """Actions of the synchronised profile pass per size (0: no profile)."""
    capture: bool = True
    """Replay each action as a CUDA graph on a GPU (ignored on the CPU)."""
    engine: Literal["vbd", "mujoco"] = "vbd"
    """The simulator's engine (``RodManipulatorParams.engine``)."""
    substeps: int | None = None
    """Solver substeps per action (the time step is 0.1 s / substeps; None: the engine's default)."""
    iterations: int | None = None
    """The solver's accuracy: VBD iterations per substep, MuJoCo's iteration cap (None: the engine's default)."""


def bench_size(config: BenchConfig, num_worlds: int) -> dict[str, float]:
    """Env-steps/s of the simulator and of the TorchRL env at ``num_worlds`` worlds, and the profile split."""
    params = RodManipulatorParams.for_engine(config.engine, substeps=config.substeps, iterations=config.iterations)
    env = RodManipulatorEnv(num_worlds, device=config.device, seed=config.seed, capture=config.capture, params=params)
    device = env.device
    generator = torch.Generator(device=device).manual_seed(config.seed)
    total = config.warmup + config.steps
    actions = torch.rand(total, num_worlds, 9, generator=generator, device=device) * 2 - 1
    targets = [wp.from_torch(torch.cat([45.0 * a[:, :8], -20.0 * a[:, 8:] - 20.0], dim=-1).contiguous())
               for a in actions]

    env.reset()
    sim_wall, sim_cpu = timed(device, config.warmup, config.steps, lambda i: env.sim.step(targets[i]))
    state = {"td": env.reset()}

    def torchrl_step(i: int) -> None:
        td = state["td"]
        td["action"] = actions[i]
        _, state["td"] = env.step_and_maybe_reset(td)

    env_wall, env_cpu = timed(device, config.warmup, config.steps, torchrl_step)
    row = {"num_worlds": num_worlds, "sim_env_steps_per_s": num_worlds / sim_wall,
           "torchrl_env_steps_per_s": num_worlds / env_wall}
    if device.type == "cpu":
        row["sim_env_steps_per_cpu_s"] = num_worlds / sim_cpu
        row["torchrl_env_steps_per_cpu_s"] = num_worlds / env_cpu
    if config.profile_steps > 0:
        row["profile"] = profile_split(env, actions, config.profile_steps)
    return row


def profile_split(env: RodManipulatorEnv, actions: torch.Tensor, steps: int) -> dict[str, float]:
    """Fractions of a TorchRL env step spent in Newton's solver, Newton's collision, our kernels and the torch glue
    (synchronised around each phase, without the CUDA graph: the fractions, not the speed, are the result)."""
    env.sim.phase_seconds = {}
    td = env.reset()
    synchronize(env.device)
    start = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i % len(actions)]
        _, td = env.step_and_maybe_reset(td)
    synchronize(env.device)
    total = time.perf_counter() - start
    phases, env.sim.phase_seconds = env.sim.phase_seconds, None
    split = {"solver": phases.get("solver", 0.0), "collision": phases.get("collision", 0.0),
             "our_kernels": phases.get("drivers", 0.0) + phases.get("measurements", 0.0)}
    split["torch_glue"] = max(total - sum(split.values()), 0.0)
    return {name: seconds / total for name, seconds in split.items()}


def main(config: BenchConfig) -> dict:
    if not config.worlds or min(config.worlds) < 1 or config.steps < 1 or config.warmup < 0:
        raise ValueError("need --worlds of at least 1, --steps >= 1 and --warmup >= 0")
    rows = []
    for size in config.worlds:  # a line per size as it is measured: a run cut off by a time limit keeps what it got
        rows.append(bench_size(config, size))
        print(f"{size} worlds: simulator {rows[-1]['sim_env_steps_per_s']:,.0f}, TorchRL env "
              f"{rows[-1]['torchrl_env_steps_per_s']:,.0f} env-steps/s", flush=True)
    info = machine_info()
    on_cpu = torch.device(config.device).type == "cpu"
    print(f"\nRodManipulator env-steps/s on {config.device} ({info.get('gpu', info.get('cpu_model', ''))})\n")
    columns = ["worlds", "simulator", "TorchRL env"] + (["simulator / CPU s", "TorchRL / CPU s"] if on_cpu else [])
    columns += ["solver", "collision", "our kernels", "torch glue"]
    print("| " + " | ".join(columns) + " |")
    print("|" + "---:|" * len(columns))
    for row in rows:
        cells = [str(row["num_worlds"]), f"{row['sim_env_steps_per_s']:,.0f}", f"{row['torchrl_env_steps_per_s']:,.0f}"]
        if on_cpu:
            cells += [f"{row['sim_env_steps_per_cpu_s']:,.0f}", f"{row['torchrl_env_steps_per_cpu_s']:,.0f}"]
        profile = row.get("profile", {})
        cells += [f"{100 * profile[name]:.1f} %" if name in profile else "-"
                  for name in ("solver", "collision", "our_kernels", "torch_glue")]
        print("| " + " | ".join(cells) + " |")
    result = write_bench("bench_rod_manipulator", config, info, results=rows)
    return result


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
