"""Backs docs/studies/cart_sb3_sac.md, "Stable-Baselines3 SAC (its own defaults): the strongest SAC row".

Which obstacle a trained CartStemContact SAC policy uses, per goal class, and where the reset puts the cart.

For each run folder given (a ``train_sac.py`` run with one stack), its checkpoint's policy acts deterministically on
the trainer's 100 fixed evaluation episodes; per goal class (behind the left obstacle, behind the right one, free)
the success rate, the share of episodes in which the cart passes the paper's rule margin of the left / right
obstacle (rule label 0 / 2), the final |tip - goal| [cm] and the cart's mean lowest and highest x [cm]; and the share
of the run's replay buffer (its first 20,000 transitions, and all) past each margin. Then, over
100,000 resets of the env, how often the start is clamped to 3 cm from the right obstacle and the mean distances to
the two obstacles (docs/studies/cart_sb3_sac.md).

Run:
    OMP_NUM_THREADS=2 python recipes/studies/measure_cart_sac_sides.py \
        --runs runs/compare_cart_stem_contact/sac-sb3-defaults/seed_*/train_sac/*
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
import tyro
import warp as wp

wp.config.quiet = True

import cgraph_envs  # noqa: E402
from cgraph_envs import CartStemContactEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.cart_stem_contact.mdp import config_rule  # noqa: E402
from torchrl.envs import Compose, InitTracker, TransformedEnv  # noqa: E402

from cgraph_trl.agents import make_sac_agent_kind  # noqa: E402
from cgraph_trl.evaluation import rollout  # noqa: E402
from cgraph_trl.experiments.config import BufferConfig, EnvConfig, NetworkConfig, OptimConfig, sac_settings  # noqa: E402
from cgraph_trl.experiments.training import load_task, make_env  # noqa: E402
from cgraph_trl.graph import ConfigurationGraph  # noqa: E402
from cgraph_trl.modules.controller import one_node_controller  # noqa: E402
from cgraph_trl.task import env_sizes  # noqa: E402
from cgraph_trl.trainer import TrainerConfig  # noqa: E402


@dataclasses.dataclass
class Config:
    runs: tuple[Path, ...] = ()
    """train_sac.py run folders (each with config.json and checkpoint.pt)"""
    resets: int = 100_000
    """resets of the start-distribution measurement"""


def sides(run: Path) -> dict:
    """The run's policy on the 100 fixed evaluation episodes, per goal class."""
    config = json.loads((run / "config.json").read_text())
    if config.get("stack", 1) != 1 or config.get("task") != "cart_stem_contact":
        raise ValueError(f"{run}: needs a one-stack CartStemContact train_sac.py run, got task {config.get('task')!r} "
                         f"with stack {config.get('stack')}")
    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    task = load_task(config["task"], cgraph_envs.make_task)
    base = make_env(task, EnvConfig(), 100, seed=0)
    sizes = env_sizes(base)
    settings = sac_settings(NetworkConfig(**config["network"]), OptimConfig(**config["optim"]),
                            BufferConfig(**config["buffer"]), observation_scale=task.observation_scale)
    _, policy = make_sac_agent_kind("internal", ConfigurationGraph([[0]], identifier_dim=1), obs_dim=sizes.obs_dim,
                                    action_dim=sizes.action_dim, settings=settings)
    controller = one_node_controller(policy, action_spec=base.action_spec)
    controller.load_state_dict(state["controller"])
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer()))
    scores, episodes, _ = rollout(controller, env, seed=TrainerConfig.eval_seed, max_steps=base.max_episode_steps)
    observation = episodes["observation"]
    valid = torch.arange(observation.shape[1])[None] < episodes["length"][:, None]
    label = config_rule(observation)
    error = (episodes["final_observation"][:, 1] - episodes["final_observation"][:, 7]).abs()
    x_cart = observation[..., 0]
    rows = {}
    for name, mask in task.goal_classes(observation[:, 0]).items():
        rows[name] = {
            "episodes": int(mask.sum()), "success": float(episodes["success"][mask].float().mean()),
            "past_left_margin": float(((label[mask] == 0) & valid[mask]).any(1).float().mean()),
            "past_right_margin": float(((label[mask] == 2) & valid[mask]).any(1).float().mean()),
            "final_tip_error_cm": float(error[mask].mean()),
            "lowest_x_cart_cm": float(torch.where(valid[mask], x_cart[mask], float("inf")).amin(1).mean()),
            "highest_x_cart_cm": float(torch.where(valid[mask], x_cart[mask], float("-inf")).amax(1).mean())}
    stored = state["agents"]["internal"]["buffers"]["nodes"][0]["data"]["observation"]  # in the order collected
    buffer = {f"{part}_{side}": float((config_rule(states) == node).float().mean())
              for part, states in (("first_20k", stored[:20_000]), ("all", stored))
              for side, node in (("past_left_margin", 0), ("past_right_margin", 2))}
    return {"run": str(run), "frames": state["frames"], "success": scores["success_rate"], "classes": rows,
            "buffer": buffer}


def start_distribution(resets: int) -> dict:
    """Where the reset puts the cart relative to the obstacles (observation: x_cart, x_tip, x_left, x_right, ...)."""
    observation = CartStemContactEnv(resets, seed=0).reset()["observation"]
    x_cart, x_left, x_right = observation[:, 0], observation[:, 2], observation[:, 3]
    return {"resets": resets, "share_at_right_clamp": float(((x_cart - (x_right - 3.0)).abs() < 1e-4).float().mean()),
            "mean_x_cart_cm": float(x_cart.mean()), "mean_distance_to_left_cm": float((x_cart - x_left).mean()),
            "mean_distance_to_right_cm": float((x_right - x_cart).mean())}


def main(config: Config) -> None:
    for run in config.runs:
        result = sides(run)
        print(f"{result['run']} at {result['frames']:,} env steps: success {result['success']:.2f}")
        for name, row in result["classes"].items():
            print(f"  {name:13s} " + " ".join(f"{key} {value:.2f}" if isinstance(value, float) else f"{key} {value}"
                                              for key, value in row.items()))
        print("  replay buffer: " + " ".join(f"{key} {value:.4f}" for key, value in result["buffer"].items()))
    print(json.dumps(start_distribution(config.resets)))


if __name__ == "__main__":
    main(tyro.cli(Config))
