"""Train the configuration-graph agent on CartStemContact (Ménager & Duriez, RoboSoft 2024), on CPU by default.

Three nodes (left contact, no contact, right contact; neighbourhoods [[0, 1], [0, 1, 2], [1, 2]]), a Selector (the
paper's geometric rule by default, the simulated contact label, or the learned attention Selector trained first on
labelled states), per-node Evaluators, internal agents (SAC, or the ProxSuite QP with ``--internal qp``) and
goal-conditioned external SAC agents with the HER-like relabelling.

Run:
    python recipes/train_graph_cart_stem_contact.py                      # rule Selector, QP internal agents
    python recipes/train_graph_cart_stem_contact.py --internal sac       # SAC internal agents
    python recipes/train_graph_cart_stem_contact.py --selector learned   # learned Selector (data collection first)
    python recipes/train_graph_cart_stem_contact.py --resume runs/train_graph_cart_stem_contact/<timestamp>
Outputs in runs/train_graph_cart_stem_contact/<timestamp>/: config.json, TensorBoard events, checkpoint.pt,
learning_curve.png, summary.json (also printed), episode.gif and episode_nodes.png (a solved evaluation episode).
Watch with ``tensorboard --logdir runs``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Literal

import torch
import tqdm
import tyro
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.render import write_episode
from cgraph_envs.cart_stem_contact.task import OBSTACLE_HALF_DIAGONAL
from torchrl.envs import Compose, InitTracker, TransformedEnv

from cgraph_trl.config import CollectorConfig, EnvConfig, LoggerConfig, make_schedule
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.data.selector_data import collect_labelled_states, load_selector
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger, config_markdown, episode_nodes_figure, open_run, write_run_outputs
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.qp import CartStemContactQPAgent
from cgraph_trl.modules.selector import AttentionSelector, ContactLabelSelector, RuleSelector, cart_stem_contact_rule
from cgraph_trl.objectives.selector import train_selector
from cgraph_trl.trainer import (
    GraphTrainer,
    SACSettings,
    evaluate_controller,
    make_sac_agent_kind,
    seed_everything,
)

RECIPE = Path(__file__).stem
TRANSFER_SEED = 2_000_003  # fixed episodes of the transfer experiment, apart from the training and evaluation ones
NEIGHBOURS = [[0, 1], [0, 1, 2], [1, 2]]


@dataclasses.dataclass
class BufferConfig:
    capacity: int = 1_000_000
    """transitions kept per node and agent kind"""
    batch_size: int = 128
    """transitions per node per gradient step"""


@dataclasses.dataclass
class OptimConfig:
    lr: float = 1e-4
    """Adam learning rate of actors, critics and temperatures"""
    evaluator_alpha_lr: float = 3e-4
    """Adam learning rate of the Evaluators' temperatures (reference: 3e-4)"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak coefficient of the target critics"""
    updates_per_frame: float = 1.0 / 6.0
    """gradient steps per env step per agent (reference: 5 per 30-step episode)"""
    selector_lr: float = 1e-4
    """Adam learning rate of the learned Selector"""
    selector_epochs: int = 30
    """epochs of the learned Selector's supervised training (at most)"""


@dataclasses.dataclass
class NetworkConfig:
    num_cells: int = 128
    """hidden width of the SAC actors, critics and Evaluators (paper: 512; 128 keeps a CPU run to minutes)"""
    depth: int = 2
    """hidden layers of the SAC actors, critics and Evaluators (paper: 3)"""
    identifier_dim: int = 64
    """dimension of the node identifiers h_i"""
    selector_num_cells: int = 256
    """hidden width of the learned Selector's encoder"""


@dataclasses.dataclass
class Config:
    """Configuration-graph agent on CartStemContact."""

    seed: int = 0
    """run seed (torch, numpy, python; the training env uses 10 * seed as the reference)"""
    selector: Literal["rule", "contact", "learned"] = "rule"
    """Selector: the paper's geometric rule, the simulated contact label, or the learned attention Selector"""
    selector_states: int = 50_000
    """labelled states collected for the learned Selector [states]"""
    selector_checkpoint: str | None = None
    """with --selector learned: a selector.pt of recipes/train_selector_cart_stem_contact.py to load, not train"""
    internal: Literal["sac", "qp"] = "qp"
    """internal agents: the ProxSuite QP agent, or per-node SAC"""
    transfer_episodes: int = 1000
    """with --internal sac: after training, evaluate on this many fixed episodes with the learned internal agents and
    with QP agents swapped into node 1, nodes 0 and 2, and every node (the paper's transfer experiment; 0 skips)"""
    penalty: float = -1.0
    """Evaluator reward when a 'stay' step crosses into another node (replaces the reward)"""
    her_rewards: tuple[float, float, float] = (-1.0, 20.0, -2.0)
    """external relabelling rewards (step, success, failure)"""
    resume: str | None = None
    """a run folder (or its checkpoint.pt) to resume; its config.json is used, the other flags are ignored"""
    extend_to: int | None = None
    """with --resume: raise the run's cap to this many training env steps (continues a run that reached its cap)"""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=lambda: CollectorConfig(total_frames=60_000))
    buffer: BufferConfig = dataclasses.field(default_factory=BufferConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)


def make_selector(config: Config, graph: ConfigurationGraph, report: dict) -> torch.nn.Module:
    """The Selector; the learned one is trained here on states of the reference exploration policy (§6)."""
    if config.selector == "rule":
        return RuleSelector(cart_stem_contact_rule, in_keys=["observation"], num_nodes=graph.num_nodes)
    if config.selector == "contact":
        return ContactLabelSelector(num_nodes=graph.num_nodes)
    if config.selector_checkpoint is not None:
        return load_selector(config.selector_checkpoint, graph=graph).to(config.env.device).requires_grad_(False)
    selector = AttentionSelector(graph, 8, num_cells=config.network.selector_num_cells).to(config.env.device)
    if config.resume is None:  # a resumed run restores the trained Selector from its checkpoint
        data_env = CartStemContactEnv(config.env.num_envs, device=config.env.device, seed=10 * config.seed + 7,
                                      reset_mode=config.env.reset_mode)
        data = collect_labelled_states(data_env, config.selector_states)
        result = train_selector(selector, data["observation"], data["label"], lr=config.optim.selector_lr,
                                max_epochs=config.optim.selector_epochs, seed=config.seed)
        report.update(selector_test_accuracy=result.test_accuracy, selector_sizes=result.sizes)
    return selector.requires_grad_(False)


def success_by_goal(last_eval: dict) -> dict[str, float]:
    """Success of the last evaluation split by where the goal lies: behind the left obstacle (x_goal left of its inner
    corner, reachable only by pushing on the right one), behind the right one, or in the free band between them."""
    if not last_eval:  # no evaluation yet
        return {}
    first = last_eval["observation"][:, 0]  # [episodes, 8] at reset
    x_left, x_right, x_goal = first[:, 2], first[:, 3], first[:, 7]
    classes = {"behind_left": x_goal < x_left + OBSTACLE_HALF_DIAGONAL,
               "behind_right": x_goal > x_right - OBSTACLE_HALF_DIAGONAL}
    classes["free"] = ~(classes["behind_left"] | classes["behind_right"])
    success = last_eval["success"].float()
    return {name: round(float(success[mask].mean()), 3) if bool(mask.any()) else float("nan")
            for name, mask in classes.items()}


def record_solved_episode(trainer: GraphTrainer, run_dir: Path) -> int | None:
    """Writes one evaluation episode as ``episode.gif`` and its node timeline as ``episode_nodes.png``: the first
    episode whose goal lies behind an obstacle and that succeeded (the tip reaching behind one obstacle by pushing on
    the other), else the first episode. Returns its index."""
    if not trainer.last_eval:
        return None
    episodes = trainer.last_eval
    first = episodes["observation"][:, 0]
    x_left, x_right, x_goal = first[:, 2], first[:, 3], first[:, 7]
    behind = (x_goal < x_left + OBSTACLE_HALF_DIAGONAL) | (x_goal > x_right - OBSTACLE_HALF_DIAGONAL)
    candidates = torch.nonzero(behind & episodes["success"]).flatten()
    index = int(candidates[0]) if len(candidates) else 0
    write_episode(trainer.episode_frames(index), run_dir / "episode.gif", fps=4)
    length = int(episodes["length"][index])
    observation = episodes["observation"][index, :length]
    figure = episode_nodes_figure(episodes["node"][index, :length], in_option=episodes["in_option"][index, :length],
                                  positions={"x_cart": observation[:, 0], "x_tip": observation[:, 1],
                                             "x_goal": observation[:, 7]}, names=("left", "free", "right"))
    figure.savefig(run_dir / "episode_nodes.png", dpi=110)
    return index


def transfer_experiment(config: Config, graph: ConfigurationGraph, selector, policies: dict, action_spec) -> dict:
    """The trained agent with its internal agents swapped for QP agents in one or several nodes (Selector, Evaluators
    and external agents unchanged), on the same fixed episodes; the change of mean return against all-learned."""
    qp = CartStemContactQPAgent().to(config.env.device)
    swaps = {"learned": (), "qp_node_1": (1,), "qp_nodes_0_2": (0, 2), "qp_all_nodes": (0, 1, 2)}
    controllers = {name: HierarchicalController(
        graph, selector, policies["evaluator"],
        [qp if node in nodes else policies["internal"] for node in range(graph.num_nodes)],
        [policies["external"]] * graph.num_nodes, action_spec=action_spec).to(config.env.device)
        for name, nodes in swaps.items()}
    base = CartStemContactEnv(config.transfer_episodes, device=config.env.device, reset_mode=config.env.reset_mode,
                              linearisation=True, seed=0)
    env = TransformedEnv(base, Compose(InitTracker(), controllers["learned"].make_primer(base.device)))
    results = {name: evaluate_controller(controller, env, seed=TRANSFER_SEED, max_steps=base.max_episode_steps)[0]
               for name, controller in controllers.items()}
    learned = results["learned"]["mean_return"]
    for result in results.values():
        result["return_change_percent"] = 100.0 * (result["mean_return"] - learned) / abs(learned)
    return results


def main(config: Config) -> dict:
    # ---------------------------------------------------------------- run folder, config, seeding
    root = Path(config.logger.root) if config.logger.root else Path(__file__).resolve().parents[1] / "runs"
    run_dir, config, state = open_run(RECIPE, config, root=root, resume=config.resume,
                                      extend_to=config.extend_to)
    seed_everything(config.seed)
    device, qp = config.env.device, config.internal == "qp"

    # ---------------------------------------------------------------- environments
    env = CartStemContactEnv(config.env.num_envs, device=device, reset_mode=config.env.reset_mode,
                             linearisation=qp, seed=10 * config.seed)
    eval_env = CartStemContactEnv(config.env.eval_episodes, device=device, reset_mode=config.env.reset_mode,
                                  linearisation=qp, seed=0)

    # ---------------------------------------------------------------- modules, losses, buffers
    graph = ConfigurationGraph(NEIGHBOURS, identifier_dim=config.network.identifier_dim,
                               names=("left", "free", "right"))
    report: dict = {}
    selector = make_selector(config, graph, report)
    settings = SACSettings(num_cells=config.network.num_cells, depth=config.network.depth, actor_lr=config.optim.lr,
                           critic_lr=config.optim.lr, alpha_lr=config.optim.lr, gamma=config.optim.gamma,
                           tau=config.optim.tau, capacity=config.buffer.capacity, batch_size=config.buffer.batch_size)
    kinds, policies = {}, {}
    for name in ("external", "internal", "evaluator"):
        if name == "internal" and qp:
            continue
        kind_settings = dataclasses.replace(settings, alpha_lr=config.optim.evaluator_alpha_lr) \
            if name == "evaluator" else settings
        kinds[name], policies[name] = make_sac_agent_kind(name, graph, obs_dim=8, action_dim=1,
                                                          settings=kind_settings, device=device)
    internal = CartStemContactQPAgent() if qp else policies["internal"]
    controller = HierarchicalController(graph, selector, policies["evaluator"], [internal] * graph.num_nodes,
                                        [policies["external"]] * graph.num_nodes, action_spec=env.action_spec)
    controller.to(device)
    router = TransitionRouter(graph, config.env.num_envs, obs_dim=8, action_dim=1, penalty=config.penalty,
                              her_rewards=config.her_rewards, gamma=config.optim.gamma, device=device)

    # ---------------------------------------------------------------- trainer (collector, schedule, logging)
    schedule = make_schedule(config.collector, config.logger, updates_per_frame=config.optim.updates_per_frame)
    logger = TrainingLogger(run_dir, purge_step=state["frames"] + 1 if state else None)
    if state is None:
        logger.text("config", config_markdown(dataclasses.asdict(config)))
        if "selector_test_accuracy" in report:
            logger.scalar("selector/test_accuracy", report["selector_test_accuracy"], 0)
    trainer = GraphTrainer(env, eval_env, controller, router, [kinds[k] for k in ("external", "internal", "evaluator")
                                                               if k in kinds],
                           config=schedule, logger=logger, checkpoint_path=run_dir / "checkpoint.pt",
                           eval_positions=lambda obs: {"x_cart": obs[:, 0], "x_tip": obs[:, 1], "x_goal": obs[:, 7]})
    if state is not None:
        trainer.load_state_dict(state)

    # ---------------------------------------------------------------- training loop
    with tqdm.tqdm(total=schedule.total_frames, initial=trainer.frames, unit="step", disable=not config.logger.progress,
                   desc=RECIPE) as bar:
        started = time.perf_counter()
        summary = trainer.train(progress=bar)
        wall_clock = time.perf_counter() - started
    logger.close()
    summary = {"recipe": RECIPE, "run_dir": str(run_dir), "seed": config.seed, "selector": config.selector,
               "internal": config.internal, **report, **summary,
               "final_eval_success_by_goal": success_by_goal(trainer.last_eval)}
    summary["recorded_episode"] = record_solved_episode(trainer, run_dir)
    if not qp and config.transfer_episodes > 0:
        summary["transfer"] = transfer_experiment(config, graph, selector, policies, env.action_spec)
    write_run_outputs(run_dir, summary, window=schedule.solve_window, threshold=schedule.solve_threshold)
    print(json.dumps(summary, indent=2))
    solved = summary["steps_to_solve"]
    print(f"{'solved' if solved else 'not solved'} (rolling success >= {schedule.solve_threshold} over "
          f"{schedule.solve_window} evaluations){f' at {solved:,} env steps' if solved else ''}; trained "
          f"{summary['frames']:,} env steps in {wall_clock / 60:.1f} min (this process)")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Config))
