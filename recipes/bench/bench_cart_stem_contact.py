"""Env-steps/s of CartStemContact against the number of environments: raw simulator, TorchRL env, Gymnasium env.

The raw simulator (``CartStemContactSim.step`` on a fixed Warp command array) is the baseline; the TorchRL env
(``step_and_maybe_reset``, as a collector drives it, resets included) and the single Gymnasium env are quoted as
ratios to it, so the figures say what the wrappers cost on the same machine in the same run. Each size is warmed up
before timing, and GPU work is synchronised (torch and Warp) at both ends of every timed block.

Run:
    python recipes/bench/bench_cart_stem_contact.py                                   # CPU, 1 .. 4096 envs
    python recipes/bench/bench_cart_stem_contact.py --device cuda:0 --max-envs 262144
    python recipes/bench/bench_cart_stem_contact.py --max-envs 4 --steps 3 --gym-steps 3   # smoke test

Prints a markdown table and writes ``bench.json`` (config, machine, results) to
``runs/bench_cart_stem_contact/<timestamp>/`` (or ``--output``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import CartStemContactEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.cart_stem_contact.gym import CartStemContactGymEnv  # noqa: E402

from cgraph_trl.experiments.bench import SimulatorBenchConfig, machine_info, timed, write_bench  # noqa: E402


@dataclass
class BenchConfig(SimulatorBenchConfig):
    """What to measure (the Gymnasium env always steps on the CPU)."""

    min_envs: int = 1
    """Smallest number of environments."""
    max_envs: int = 4096
    """Largest number of environments (up to 262144 on a GPU)."""
    factor: int = 4
    """Ratio between consecutive sizes."""
    steps: int = 50
    """Timed actions per size (each action is 30 substeps of 0.01 s)."""
    warmup: int = 5
    """Untimed actions per size before timing (kernel load, allocator, caches)."""
    gym_steps: int = 300
    """Timed actions of the single Gymnasium env (plus the warm-up)."""


def bench_size(config: BenchConfig, num_envs: int) -> dict[str, float]:
    """Env-steps/s of the raw simulator and of the TorchRL env at ``num_envs`` environments."""
    env = CartStemContactEnv(num_envs, device=config.device, seed=config.seed)
    generator = torch.Generator(device=env.device).manual_seed(config.seed)
    total = config.warmup + config.steps
    actions = torch.rand(total, num_envs, 1, generator=generator, device=env.device) * 2 - 1
    commands = [wp.from_torch((actions[i, :, 0] * 6.0).contiguous()) for i in range(total)]

    def sim_step(i: int) -> None:
        env.sim.step(commands[i])

    env.reset()
    sim_seconds, _ = timed(config.device, config.warmup, config.steps, sim_step)
    state = {"td": env.reset()}

    def torchrl_step(i: int) -> None:
        td = state["td"]
        td["action"] = actions[i]
        _, state["td"] = env.step_and_maybe_reset(td)

    torchrl_seconds, _ = timed(config.device, config.warmup, config.steps, torchrl_step)
    return {
        "num_envs": num_envs,
        "sim_env_steps_per_s": num_envs / sim_seconds,
        "torchrl_env_steps_per_s": num_envs / torchrl_seconds,
    }


def bench_gym(config: BenchConfig) -> float:
    """Env-steps/s of the single Gymnasium env (CPU), resetting at the end of each episode."""
    env = CartStemContactGymEnv()
    env.reset(seed=config.seed)
    actions = np.random.default_rng(config.seed).uniform(-1, 1, size=(config.warmup + config.gym_steps, 1))
    actions = actions.astype(np.float32)

    def gym_step(i: int) -> None:
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            env.reset()

    return 1.0 / timed("cpu", config.warmup, config.gym_steps, gym_step)[0]


def main(config: BenchConfig) -> dict:
    if config.min_envs < 1 or config.max_envs < config.min_envs or config.factor < 2:
        raise ValueError("need 1 <= min_envs <= max_envs and factor >= 2")
    sizes = []
    num_envs = config.min_envs
    while num_envs <= config.max_envs:
        sizes.append(num_envs)
        num_envs *= config.factor
    rows = [bench_size(config, size) for size in sizes]
    gym_rate = bench_gym(config)
    sim_single = CartStemContactEnv(1, seed=config.seed)
    single_command = wp.zeros(1, dtype=float, device="cpu")
    single_seconds, _ = timed("cpu", config.warmup, config.gym_steps, lambda i: sim_single.sim.step(single_command))
    sim_single_rate = 1.0 / single_seconds

    info = machine_info()
    print(f"\nCartStemContact env-steps/s on {config.device} ({info.get('gpu', info['processor'])})\n")
    print("| num_envs | simulator | TorchRL env | TorchRL / simulator |")
    print("|---:|---:|---:|---:|")
    for row in rows:
        ratio = row["torchrl_env_steps_per_s"] / row["sim_env_steps_per_s"]
        print(f"| {row['num_envs']} | {row['sim_env_steps_per_s']:,.0f} | {row['torchrl_env_steps_per_s']:,.0f} "
              f"| {ratio:.2f} |")
    print(f"\nGymnasium single env (CPU): {gym_rate:,.0f} env-steps/s = {gym_rate / sim_single_rate:.2f} x the raw "
          f"CPU simulator at 1 env ({sim_single_rate:,.0f} env-steps/s)")

    result = write_bench("bench_cart_stem_contact", config, info, results=rows,
                         gym={"env_steps_per_s": gym_rate, "cpu_sim_single_env_steps_per_s": sim_single_rate})
    return result


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
