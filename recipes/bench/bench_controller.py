"""Benchmark: decisions per second of the hierarchical controller on CartStemContact (policy only, no env step).

One controller call decides the actions of N environments at once (Selector, option bookkeeping, Evaluator, internal
and external agents of every node, selected per environment); "controller steps/s" = N x calls/s. The agents are
the graph recipe's learned ones (stacked SAC actors, Evaluators) with the chosen network size; the state is a real
CartStemContactEnv reset, so the environments sit in different nodes.

Run:
    python recipes/bench/bench_controller.py --num-envs 1 8 64 1024 --num-cells 512 --depth 3
"""

from __future__ import annotations

import dataclasses
import time

import torch
import tyro
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.mdp import config_rule
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cgraph_trl.agents import SACSettings, make_sac_agent_kind
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import RuleSelector


@dataclasses.dataclass
class Config:
    """Controller benchmark settings."""

    num_envs: list[int] = dataclasses.field(default_factory=lambda: [1, 8, 64, 1024])
    """batch sizes to time"""
    num_cells: int = 512
    """hidden width of every network"""
    depth: int = 3
    """hidden layers of every network"""
    calls: int = 200
    """timed controller calls per size"""
    device: str = "cpu"
    """torch / Warp device"""


def controller_rate(config: Config, num_envs: int) -> float:
    """Controller steps (decisions) per second at ``num_envs`` environments, sampling (training) mode."""
    graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]])
    settings = SACSettings(num_cells=config.num_cells, depth=config.depth)
    policies = {name: make_sac_agent_kind(name, graph, obs_dim=8, action_dim=1, settings=settings)[1]
                for name in ("internal", "external", "evaluator")}
    selector = RuleSelector(config_rule, in_keys=["observation"], num_nodes=graph.num_nodes)
    base = CartStemContactEnv(num_envs, device=config.device, seed=0)
    controller = HierarchicalController(graph, selector, policies["evaluator"], [policies["internal"]] * 3,
                                        [policies["external"]] * 3, action_spec=base.action_spec).to(config.device)
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer(base.device)))
    state: TensorDict = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(10):
            controller(state.clone())
        if config.device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(config.calls):
            controller(state.clone())
        if config.device.startswith("cuda"):
            torch.cuda.synchronize()
    return num_envs * config.calls / (time.perf_counter() - start)


def main(config: Config) -> None:
    """Print one markdown row per batch size."""
    print(f"networks {config.depth}x{config.num_cells}, device {config.device}, threads {torch.get_num_threads()}")
    print("| num_envs | controller steps/s |\n|---:|---:|")
    for num_envs in config.num_envs:
        print(f"| {num_envs} | {controller_rate(config, num_envs):,.0f} |", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Config))
