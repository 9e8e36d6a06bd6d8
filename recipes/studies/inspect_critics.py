"""Backs docs/method.md, "Decision 11: twin-mean target", and the critic diagnoses of docs/studies/rod_critics.md and
rod_rule_warmup_huber.md.

What the Evaluator critics of a graph run believe, read from its checkpoint (no env, no training).

Per node, on its last ``--last`` stored transitions: the stored rewards, Q at the stored choices and its Bellman
residual against the loss's own target (``StackedSACLoss.target_value``: the same neighbour bootstrap as training),
the target twins' disagreement |Q1 - Q2| / 2 (what a clipped double-Q bootstrap into the node subtracts); then, for
categorical Evaluators, every slot's Q by the task's goal class (read from each stored state: the tasks keep the goal
in every observation). Why: the rewards bound the values a critic should hold (between r_min / (1 - gamma) and
r_max / (1 - gamma) with non-terminal time-outs); values far outside that range, or a large residual, say that the
critic, not the task, makes an Evaluator prefer one slot (docs/studies/rod_critics.md, "Why two seeds of three wait").

Run:
    python recipes/studies/inspect_critics.py runs/train_graph/<timestamp>
    python recipes/studies/inspect_critics.py runs/train_graph/<timestamp> --last 5000 --output critics.json
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cgraph_envs
import torch
import tyro

from cgraph_trl.agents import make_sac_agent_kind
from cgraph_trl.checkpoint import load_checkpoint
from cgraph_trl.experiments.config import (
    BufferConfig,
    ConfigError,
    EvaluatorConfig,
    GraphNetworkConfig,
    OptimConfig,
    evaluator_settings,
    run_cli,
    sac_settings,
)
from cgraph_trl.experiments.run_folder import load_config
from cgraph_trl.experiments.training import load_task
from cgraph_trl.graph import ConfigurationGraph


@dataclasses.dataclass
class SavedRun:
    """The part of a train_graph.py run's config.json that rebuilds its Evaluator kind (the other keys are not read)."""

    task: str
    evaluator: EvaluatorConfig
    network: GraphNetworkConfig
    optim: OptimConfig
    buffer: BufferConfig


@dataclasses.dataclass
class Config:
    run: tyro.conf.Positional[Path]
    """a train_graph.py run folder (config.json and checkpoint.pt)"""
    last: int = 20_000
    """the most recent stored transitions of each node to inspect"""
    output: Path | None = None
    """also write the figures as JSON here"""


def summary(values: torch.Tensor) -> dict[str, float]:
    return {"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}


def inspect_node(loss, data, node: int, num_nodes: int, goal_classes, slot_names: list[str]) -> dict:
    """Node ``node``'s figures on its transitions ``data`` [n]: the batch is that data on every stack's row (the
    loss takes [K, B]), of which row ``node`` is read."""
    batch = torch.stack([data] * num_nodes)
    with torch.no_grad():
        q_value = loss.critic(batch["observation"], batch["action"])[:, node].amin(dim=0)
        residual = q_value - loss.target_value(batch)[node]
        target_twins = loss.target_critic(batch["observation"], batch["action"])[:, node]
    choice = data["action"].argmax(dim=-1)
    figures = {"transitions": len(data), "reward": summary(data["reward"]), "q_at_choice": summary(q_value),
               "residual_mean": float(residual.mean()), "residual_rms": float(residual.pow(2).mean().sqrt()),
               # what a clipped double-Q bootstrap into this node subtracts: min = mean - |Q1 - Q2| / 2
               "target_twin_gap_at_choice": float((target_twins[0] - target_twins[1]).abs().mean() / 2),
               # an option stores one transition per action it ran, so these are shares of transitions, not choices
               "share_of_transitions": {name: float((choice == slot).float().mean()) for slot, name in
                                        enumerate(slot_names)},
               "reward_by_choice": {name: float(data["reward"][choice == slot].mean()) for slot, name in
                                    enumerate(slot_names) if bool((choice == slot).any())}}
    if hasattr(loss.critic, "slot_values"):
        with torch.no_grad():
            slots = loss.critic.slot_values(data["observation"])[:, node].amin(dim=0)
            twins = loss.target_critic.slot_values(data["observation"])[:, node]
        figures["target_twin_gap"] = {slot_name: float((twins[0, :, slot] - twins[1, :, slot]).abs().mean() / 2)
                                      for slot, slot_name in enumerate(slot_names)}
        figures["q_by_goal_class"] = {
            name: {slot_name: float(slots[mask, slot].mean()) for slot, slot_name in enumerate(slot_names)}
            for name, mask in goal_classes(data["observation"]).items() if bool(mask.any())}
    return figures


def main(config: Config) -> dict:
    if not (config.run / "checkpoint.pt").is_file() or not (config.run / "config.json").is_file():
        raise ConfigError(f"{config.run} is not a train_graph.py run folder (needs config.json and checkpoint.pt)")
    if config.last < 1:
        raise ConfigError(f"--last must be a positive number of transitions, got {config.last}")
    run = load_config(SavedRun, config.run / "config.json", partial=True)
    task = load_task(run.task, cgraph_envs.make_task)
    state = load_checkpoint(config.run / "checkpoint.pt", required=("frames", "agents"))
    saved = state["agents"]["evaluator"]
    nodes = saved["buffers"]["nodes"]
    obs_dim = next(node["data"]["observation"].shape[-1] for node in nodes if node["data"] is not None)
    graph = ConfigurationGraph(task.neighbours, identifier_dim=run.network.identifier_dim, names=task.node_names)
    settings = sac_settings(run.network, run.optim, run.buffer, observation_scale=task.observation_scale)
    kind, _ = make_sac_agent_kind(
        "evaluator", graph, obs_dim=obs_dim, action_dim=graph.max_degree, settings=settings,
        evaluator=evaluator_settings(run.evaluator))
    loss = kind.updater.loss
    loss.load_state_dict(saved["loss"])
    names = graph.names
    report = {"run": str(config.run), "frames": state["frames"], "gamma": run.optim.gamma,
              "alpha": loss.log_alpha.exp().tolist(), "nodes": {}}
    for node, stored in enumerate(nodes):
        if stored["data"] is None:
            continue
        slot_names = [names[int(j)] for j, real in zip(graph.neighbour_index[node], graph.neighbour_mask[node],
                                                       strict=True) if real]
        figures = inspect_node(loss, stored["data"][-config.last:], node, graph.num_nodes,
                               task.goal_classes or (lambda _: {}), slot_names)
        figures["trained"] = len(stored["data"]) > saved["buffers"]["batch_size"]  # the update condition
        report["nodes"][names[node]] = figures
    print(f"{config.run}: {state['frames']:,} env steps, gamma {run.optim.gamma}")
    for name, figures in report["nodes"].items():  # nodes without data are left out
        q, reward = figures["q_at_choice"], figures["reward"]
        untrained = "" if figures["trained"] else ", never trained: no more than a batch stored"
        alpha = report["alpha"][names.index(name)]
        print(f"node {name} (alpha {alpha:.3g}, {figures['transitions']} transitions{untrained}): "
              f"reward [{reward['min']:.1f}, {reward['max']:.1f}], Q {q['mean']:.1f} [{q['min']:.1f}, {q['max']:.1f}], "
              f"residual mean {figures['residual_mean']:.1f} rms {figures['residual_rms']:.1f}, target twins' "
              f"|Q1 - Q2| / 2 at the choices {figures['target_twin_gap_at_choice']:.2f}; transitions per choice "
              + ", ".join(f"{slot} {share:.2f}" for slot, share in figures["share_of_transitions"].items()))
        print("    mean stored reward per choice: "
              + ", ".join(f"{slot} {value:.2f}" for slot, value in figures["reward_by_choice"].items()))
        if "target_twin_gap" in figures:
            print("    target twins' |Q1 - Q2| / 2 per slot: "
                  + ", ".join(f"{slot} {gap:.2f}" for slot, gap in figures["target_twin_gap"].items()))
        for goal_class, slots in figures.get("q_by_goal_class", {}).items():
            print(f"    goal {goal_class}: " + ", ".join(f"Q({slot}) {value:.1f}" for slot, value in slots.items()))
    if config.output is not None:
        config.output.write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    run_cli(main, Config)
