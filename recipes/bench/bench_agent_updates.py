"""Benchmark: SAC agent-updates per second of the stacked learning core, against torchrl's eager SACLoss.

One update round of the CartStemContact graph updates every agent once: 3 internal agents (neighbour bootstrapping),
3 external agents (input [s | h_g], no bootstrapping) and 3 Evaluators (bootstrapping, masked slots), each a 3x512
network, batch 128. One "agent-update" is one gradient step of one agent. The anchor, measured in the same run, is
torchrl's ``SACLoss`` with the same 3x512 networks and batch, one Adam step and one Polyak update per agent-update.
The random batches have a realistic ``--boundary-fraction`` of next nodes that differ from the own node (what the
"sparse" neighbour bootstrap's cost depends on); ``--bootstrap`` picks the path (``StackedSACLoss``'s keyword).
On a CPU shared with another job, ``--threads 1`` avoids the stalls of two threads waiting for a busy core.

Run:
    python recipes/bench/bench_agent_updates.py --device cpu --iterations 20
    python recipes/bench/bench_agent_updates.py --device cpu --iterations 20 --bootstrap dense  # the capturable path
    python recipes/bench/bench_agent_updates.py --device cuda:0 --iterations 200  # adds the CUDA-graph replay
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import tyro
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from cgraph_trl.experiments.bench import random_batch, seconds_per_call
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.evaluator import StackedEvaluatorActor, StackedEvaluatorCritic
from cgraph_trl.modules.sac import StackedTanhGaussianActor, StackedTwinQ
from cgraph_trl.objectives.capture import CudaGraphUpdater
from cgraph_trl.objectives.sac import BOOTSTRAP_PATHS, StackedSACLoss, StackedSACUpdater

CART_STEM_CONTACT = [[0, 1], [0, 1, 2], [1, 2]]
OBS_DIM, ACTION_DIM = 8, 1
"""CartStemContact's observation and action sizes."""


@dataclass
class Config:
    """Agent-update benchmark settings."""

    device: str = "cpu"
    """Torch device ("cpu", "cuda:0")."""
    iterations: int = 50
    """Timed update rounds (and timed torchrl steps, times 9)."""
    warmup: int = 5
    """Untimed rounds before timing."""
    batch_size: int = 128
    """Transitions per agent per gradient step."""
    num_cells: int = 512
    """Hidden width of every network (three hidden layers)."""
    identifier_dim: int = 64
    """Identifier dimension d (external agents' goal code width)."""
    boundary_fraction: float = 0.05
    """Fraction of transitions whose next node differs from the own node (uniform over the other nodes)."""
    bootstrap: str = "auto"
    """Neighbour-bootstrap path of the losses, one of BOOTSTRAP_PATHS ("auto": sparse on CPU, dense on CUDA)."""
    threads: int = 0
    """torch intra-op threads (0 keeps torch's default)."""
    seed: int = 0
    """Torch seed."""


def stacked_round(cfg: Config, *, cuda_graph: bool = False) -> tuple[Callable[[], None], list[str]]:
    """One update of the 9 agents of the CartStemContact graph (3 stacked updaters), eager or CUDA-graph replayed.

    Returns the round and the bootstrap path of each kind of agent (internal, external, Evaluator).
    """
    graph = ConfigurationGraph(CART_STEM_CONTACT, identifier_dim=cfg.identifier_dim).to(cfg.device)
    k, b, cells = graph.num_nodes, cfg.batch_size, cfg.num_cells
    ext_dim = OBS_DIM + graph.goal_code_dim
    evaluator = StackedEvaluatorActor(graph, OBS_DIM, num_cells=cells).to(cfg.device)
    probs = evaluator(torch.randn(k, b, OBS_DIM, device=cfg.device))[0].detach().cpu()
    agents = [
        (StackedTanhGaussianActor(k, OBS_DIM, ACTION_DIM, num_cells=cells),
         StackedTwinQ(k, OBS_DIM, ACTION_DIM, num_cells=cells), True, 1e-4, OBS_DIM, torch.rand(k, b, 1) * 2 - 1),
        (StackedTanhGaussianActor(k, ext_dim, ACTION_DIM, num_cells=cells),
         StackedTwinQ(k, ext_dim, ACTION_DIM, num_cells=cells), False, 1e-4, ext_dim, torch.rand(k, b, 1) * 2 - 1),
        (evaluator, StackedEvaluatorCritic(graph, OBS_DIM, num_cells=cells), True, 3e-4, OBS_DIM, probs),
    ]
    updaters, batches = [], []
    for actor, critic, bootstrap, alpha_lr, obs_dim, action in agents:
        loss = StackedSACLoss(actor, critic, neighbour_bootstrap=bootstrap, bootstrap=cfg.bootstrap).to(cfg.device)
        updaters.append(StackedSACUpdater(loss, alpha_lr=alpha_lr))
        batches.append(random_batch(k, b, obs_dim, action, cfg.device, cfg.boundary_fraction))
    paths = [updater.loss.bootstrap_path() for updater in updaters]
    if cuda_graph:
        updaters = [CudaGraphUpdater(updater, batch) for updater, batch in zip(updaters, batches, strict=True)]

    def run() -> None:
        for updater, batch in zip(updaters, batches, strict=True):
            updater.update(batch)

    return run, paths


def torchrl_step(cfg: Config) -> Callable[[], None]:
    """One eager torchrl SACLoss gradient step of one agent with the same network sizes."""
    cells = [cfg.num_cells] * 3
    actor_net = nn.Sequential(MLP(in_features=OBS_DIM, out_features=2 * ACTION_DIM, num_cells=cells),
                              NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
        distribution_class=TanhNormal, return_log_prob=True, spec=Bounded(-1.0, 1.0, (ACTION_DIM,)),
    )
    qvalue = ValueOperator(MLP(in_features=OBS_DIM + ACTION_DIM, out_features=1, num_cells=cells),
                           in_keys=["observation", "action"])
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", target_entropy=-float(ACTION_DIM))
    loss = loss.to(cfg.device)
    target_updater = SoftUpdate(loss, tau=0.005)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-4)
    n = cfg.batch_size
    batch = TensorDict(
        {
            "observation": torch.randn(n, OBS_DIM), "action": torch.rand(n, ACTION_DIM) * 2 - 1,
            ("next", "observation"): torch.randn(n, OBS_DIM), ("next", "reward"): torch.randn(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    ).to(cfg.device)

    def run() -> None:
        losses = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
        optimizer.step()
        target_updater.step()

    return run


def main(cfg: Config) -> None:
    """Measure both and print agent-updates/s and the ratio."""
    if cfg.bootstrap not in BOOTSTRAP_PATHS:
        raise ValueError(f"--bootstrap must be one of {BOOTSTRAP_PATHS}, got {cfg.bootstrap!r}.")
    if not 0.0 <= cfg.boundary_fraction <= 1.0:
        raise ValueError(f"--boundary-fraction must lie in [0, 1], got {cfg.boundary_fraction}.")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    agents_per_round = 9
    round_fn, paths = stacked_round(cfg)
    stacked = seconds_per_call(round_fn, cfg.iterations, cfg.warmup, cfg.device)
    anchor = seconds_per_call(torchrl_step(cfg), cfg.iterations * agents_per_round, cfg.warmup, cfg.device)
    stacked_rate, anchor_rate = agents_per_round / stacked, 1.0 / anchor
    name = torch.cuda.get_device_name(cfg.device) if cfg.device.startswith("cuda") else "cpu"
    print(f"device {cfg.device} ({name}), batch {cfg.batch_size}, networks 3x{cfg.num_cells}, "
          f"threads {torch.get_num_threads()}")
    kinds = ("internal", "external", "evaluator")
    print(f"bootstrap {cfg.bootstrap!r}, boundary fraction {cfg.boundary_fraction:.2f}: paths "
          + ", ".join(f"{kind} {path}" for kind, path in zip(kinds, paths, strict=True)))
    print(f"cgraph_trl stacked round (9 agents): {stacked * 1e3:.2f} ms/round, {stacked_rate:.1f} agent-updates/s")
    if cfg.device.startswith("cuda"):
        captured_fn, _ = stacked_round(cfg, cuda_graph=True)
        captured = seconds_per_call(captured_fn, cfg.iterations, cfg.warmup, cfg.device)
        captured_rate = agents_per_round / captured
        print(f"cgraph_trl stacked round, CUDA graph: {captured * 1e3:.2f} ms/round, "
              f"{captured_rate:.1f} agent-updates/s ({captured_rate / anchor_rate:.2f}x the anchor)")
    print(f"torchrl SACLoss (anchor):            {anchor * 1e3:.2f} ms/update, {anchor_rate:.1f} agent-updates/s")
    print(f"speed-up: {stacked_rate / anchor_rate:.2f}x")


if __name__ == "__main__":
    main(tyro.cli(Config))
