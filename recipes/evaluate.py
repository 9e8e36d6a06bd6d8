"""Evaluate a saved graph run without training: a ``recipes/train_graph.py`` run folder (config.json, checkpoint.pt).

The agent is rebuilt as training built it (``cgraph_trl/experiments/graph_agent.py``: graph, Selector, Evaluators,
internal and external agents, controller, from the run's own config.json) and the checkpoint's controller (the
learned networks, the Selector) is loaded into it; the run's TensorBoard events, checkpoint and summary are left as
they are. Every episode is seeded and every policy deterministic, so a run evaluates the same every time.

Run:
    python recipes/evaluate.py runs/train_graph/<timestamp>                 # the fixed evaluation episodes
    python recipes/evaluate.py runs/train_graph/<timestamp> --goal 280 120  # RodManipulator: goal angles [deg]
    python recipes/evaluate.py runs/train_graph/<timestamp> --goal -4.5 2   # CartStemContact: goal x [cm]
    python recipes/evaluate.py runs/train_graph/<timestamp> --transfer      # the paper's transfer experiment
    python recipes/evaluate.py runs/train_graph/<timestamp> --no-fixed --goal 280 --out my_check
    python recipes/evaluate.py runs/train_graph/<timestamp> --no-fixed --export my_policy  # a policy folder

Writes in ``--out`` (default: the run folder):
    evaluation.json (also printed): the checkpoint's agent on the task's fixed evaluation episodes (those of
        training's evaluations: the same seed, the run's --env.eval-episodes), with the success rate overall and by
        goal class, the mean return and length, the return by goal class, the node occupancy (the share of the
        episodes' steps spent in each node) and the task's episode metrics. On the checkpoint of a run that ended
        on an evaluation they equal training's last evaluation.
    with ``--goal G ...``: per goal one episode in the scene of a one-world env seeded with the evaluation seed,
        its goal set to G (the env's ``pin_goals``; the range the task's reset draws goals from is allowed):
        goal_<G>.gif (the env's renderer), goal_<G>_nodes.png (the node along the episode, options shaded, the
        task's positions below) and goal_<G>_nodes.json (the goal, its class, success, return, and per step the
        node, the Evaluator's choice in effect, whether an option runs or starts there and towards which node, and
        the task's positions).
    with ``--transfer``: transfer.json, the transfer experiment (each agent the task offers swapped into some
        nodes of a run with SAC internal agents, the task's Evaluator rule in the Evaluators' place) on the run's
        --transfer-episodes fixed episodes.
    with ``--export DIR``: DIR/config.json and DIR/checkpoint.pt, the run as a policy folder (the controller's
        networks and the Selector, a few MB) that ``evaluate.py DIR`` plays as it plays the run; not resumable.
A stacked run (``--stack G``) is refused: evaluate each seed's own run.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import cgraph_envs
import torch
import tyro
from torchrl.envs import Compose, InitTracker, TransformedEnv

from cgraph_trl.checkpoint import load_checkpoint
from cgraph_trl.evaluation import rollout
from cgraph_trl.experiments.config import ConfigError, make_schedule, run_cli
from cgraph_trl.experiments.graph_agent import GraphRunConfig, build_graph_agent, transfer_experiment
from cgraph_trl.experiments.run_folder import load_config, saved_run_files, write_summary
from cgraph_trl.experiments.training import load_task, make_env, write_episode_views
from cgraph_trl.task import GraphTask
from cgraph_trl.trainer import seed_everything

RECIPE = Path(__file__).stem
GOAL_TRACE_KEYS = (("option", "steps"), ("option", "goal"), ("evaluator", "goal"))
"""The controller's entries a goal episode's trace records beside the node: an option starts where it runs with
0 steps done; the option's and the Evaluator's goal nodes."""


@dataclasses.dataclass
class Config:
    """Evaluate a saved train_graph.py run: its fixed evaluation episodes, goals of your choice, the transfer
    experiment."""

    run: tyro.conf.Positional[Path]
    """a train_graph.py run folder (config.json and checkpoint.pt), or its checkpoint.pt"""
    goal: tuple[float, ...] = ()
    """play one episode per goal and write its GIF and node trace (RodManipulator: a goal angle [deg], e.g. 280;
    CartStemContact: the goal x [cm], e.g. -4.5)"""
    fixed: bool = True
    """evaluate on the task's fixed evaluation episodes and write evaluation.json (--no-fixed: only --goal or
    --transfer)"""
    episodes: int | None = None
    """fixed evaluation episodes (None: the run's --env.eval-episodes, those of training's evaluations)"""
    transfer: bool = False
    """also run the transfer experiment and write transfer.json"""
    transfer_episodes: int | None = None
    """with --transfer: its fixed episodes (None: the run's --transfer-episodes)"""
    export: Path | None = None
    """write the run as a policy folder here (its config.json and a checkpoint.pt of the controller alone: the
    Selector, the Evaluators' and the agents' policies; no critics, optimisers or replay buffers) that evaluate.py
    plays like a run folder"""
    out: Path | None = None
    """folder of the outputs (None: the run folder)"""
    device: str | None = None
    """device of the envs and networks (None: the run's own; cpu evaluates a run trained on a GPU)"""
    fps: float = 4.0
    """frames per second of the goal episodes' GIFs"""


def load_run(path: Path) -> tuple[Path, GraphRunConfig, dict[str, Any]]:
    """A saved run's folder, resolved config (``resume`` set to its checkpoint, so that nothing is trained) and
    checkpoint.

    Raises:
        ConfigError: No checkpoint or config.json there, a config that is not a train_graph.py run's, or a stacked
            run.
        CheckpointError: The checkpoint is not a readable one.
    """
    run_dir, checkpoint = saved_run_files(path, problem=f"{path} is not a saved train_graph.py run")
    try:
        config = load_config(GraphRunConfig, run_dir / "config.json")
    except (ValueError, TypeError, KeyError) as error:
        raise ConfigError(f"{run_dir / 'config.json'} is not a train_graph.py run's config ({error})") from None
    if config.stack > 1:
        raise ConfigError(f"{run_dir} stacks {config.stack} runs (--stack {config.stack}); evaluate.py evaluates one "
                          "run: train the seeds as separate runs to evaluate them")
    state = load_checkpoint(checkpoint, required=("format", "frames", "controller"))
    return run_dir, dataclasses.replace(config, resume=str(checkpoint)), state


def node_occupancy(episodes: dict[str, torch.Tensor], names: tuple[str, ...]) -> dict[str, float]:
    """The share of the episodes' steps (before each one's end) spent in each node, by node name."""
    steps = torch.arange(episodes["node"].shape[1])
    alive = steps[None, :] < episodes["length"].long()[:, None]
    counts = torch.bincount(episodes["node"][alive].long(), minlength=len(names))
    total = max(int(alive.sum()), 1)
    return {name: float(count) / total for name, count in zip(names, counts.tolist(), strict=True)}


def evaluation_figures(task: GraphTask, episodes: dict[str, torch.Tensor]) -> dict[str, Any]:
    """What evaluation.json reports of one evaluation trace (``rollout``'s episodes, or a checkpoint's
    ``last_eval``): success, return and length, by goal class, node occupancy and the task's episode metrics."""
    return {"success_rate": float(episodes["success"].float().mean()),
            "mean_return": float(episodes["episode_return"].mean()),
            "mean_length": float(episodes["length"].float().mean()),
            "success_by_goal": task.success_by_class(episodes),
            "return_by_goal": task.mean_by_class(episodes, "episode_return"),
            "node_occupancy": node_occupancy(episodes, task.node_names),
            "metrics": dict(task.episode_metrics(episodes)) if task.episode_metrics else {}}


def goal_label(goal: float) -> str:
    """A goal as it appears in file names (280.0 -> "280", -4.5 -> "-4.5")."""
    return f"{goal:g}"


def goal_trace(task: GraphTask, episodes: dict[str, torch.Tensor], goal: float, asked: float) -> dict[str, Any]:
    """Episode 0 of a goal rollout (traced with :data:`GOAL_TRACE_KEYS`) as the node trace of goal_<G>_nodes.json."""
    names = task.node_names
    length = int(episodes["length"][0])
    observation = episodes["observation"][0, :length]
    positions = task.episode_positions(observation) if task.episode_positions is not None else {}
    classes = task.goal_classes(observation[:1]) if task.goal_classes is not None else {}
    in_option = episodes["in_option"][0, :length].tolist()
    option_steps = episodes["option", "steps"][0, :length].tolist()
    option_goal = episodes["option", "goal"][0, :length].tolist()
    choice = episodes["evaluator", "goal"][0, :length].tolist()
    steps = [{"step": step, "node": names[node], "evaluator_choice": names[choice[step]],
              "in_option": bool(in_option[step]), "option_started": bool(in_option[step] and option_steps[step] == 0),
              "option_goal": names[option_goal[step]] if in_option[step] else None,
              "positions": {label: float(values[step]) for label, values in positions.items()}}
             for step, node in enumerate(episodes["node"][0, :length].tolist())]
    return {"goal_asked": asked, "goal": goal,
            "goal_class": next((name for name, mask in classes.items() if bool(mask[0])), None),
            "success": bool(episodes["success"][0]), "episode_return": float(episodes["episode_return"][0]),
            "length": length, "options_started": sum(step["option_started"] for step in steps),
            "positions_label": task.positions_label, "steps": steps}


def play_goals(config: Config, task: GraphTask, controller, goal_env, *, eval_seed: int, out: Path) -> list[dict]:
    """One episode per goal of ``config.goal`` on ``goal_env`` (one world): its GIF, node timeline and trace."""
    env = TransformedEnv(goal_env, Compose(InitTracker(), controller.make_primer(goal_env.device)))
    traces = []
    for asked in config.goal:
        goal_env.pin_goals([asked])
        _, episodes, frames = rollout(controller, env, seed=eval_seed, max_steps=goal_env.max_episode_steps,
                                      render_index=0, trace_keys=(*task.trace_keys, *GOAL_TRACE_KEYS))
        trace = goal_trace(task, episodes, float(goal_env.episode_goals()[0]), asked)
        name = f"goal_{goal_label(asked)}"
        write_episode_views(task, frames, episodes, 0, gif=out / f"{name}.gif", nodes=out / f"{name}_nodes.png",
                            fps=config.fps)
        write_summary(out / f"{name}_nodes.json", trace)
        traces.append({key: trace[key] for key in ("goal", "goal_class", "success", "episode_return", "length",
                                                   "options_started")})
    goal_env.pin_goals(None)
    return traces


def check_goals(config: Config, task: GraphTask, goal_env) -> None:
    """Raises ConfigError naming the problem: the task's env offers no way to set a goal, a goal is given twice, or
    a goal lies outside the range the task's reset draws goals from."""
    if not config.goal:
        return
    if getattr(goal_env, "GOAL_KEY", None) is None or not hasattr(goal_env, "pin_goals"):
        raise ConfigError(f"--goal: task {task.name!r}'s env ({type(goal_env).__name__}) offers no way to set a goal "
                          "(a pin_goals(goals) method, as cgraph_envs' BatchedWarpEnv has)")
    labels = [goal_label(goal) for goal in config.goal]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise ConfigError(f"--goal lists {repeated} more than once")
    if not all(math.isfinite(goal) for goal in config.goal):
        raise ConfigError(f"--goal takes finite numbers, got {list(config.goal)}")
    try:
        for goal in config.goal:
            goal_env.pin_goals([goal])
    except ValueError as error:
        raise ConfigError(f"--goal: {error} (task {task.name!r})") from None
    finally:
        goal_env.pin_goals(None)


def export_policy(folder: Path, run_dir: Path, state: dict[str, Any], controller) -> Path:
    """Writes ``folder``/config.json (the run's) and ``folder``/checkpoint.pt holding the checkpoint's format, its
    env steps and the controller's state alone; returns the folder."""
    if folder.resolve() == run_dir.resolve():
        raise ConfigError(f"--export {folder}: that is the run folder itself; export to a new folder")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_bytes((run_dir / "config.json").read_bytes())
    torch.save({"format": state["format"], "frames": state["frames"], "controller": controller.state_dict()},
               folder / "checkpoint.pt")
    print(f"policy folder {folder}: {(folder / 'checkpoint.pt').stat().st_size / 1e6:.2f} MB")
    return folder


def main(config: Config) -> dict:
    if not (config.fixed or config.goal or config.transfer or config.export):
        raise ConfigError("nothing to evaluate: --no-fixed needs --goal, --transfer or --export")
    for name in ("episodes", "transfer_episodes"):
        value = getattr(config, name)
        if value is not None and value < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive number of episodes, got {value}")
    run_dir, run, state = load_run(config.run)
    run = dataclasses.replace(
        run, env=dataclasses.replace(run.env, device=config.device or run.env.device),
        transfer_episodes=config.transfer_episodes or run.transfer_episodes)
    task = load_task(run.task, cgraph_envs.make_task)
    if config.transfer and not ((run.internal == "sac" and task.internal_agents) or task.evaluator_rule is not None):
        raise ConfigError(f"--transfer: task {task.name!r} offers no Evaluator rule, and no internal agent to swap for "
                          f"the run's ({run.internal!r}): there is nothing to swap in")
    out = config.out or run_dir
    out.mkdir(parents=True, exist_ok=True)
    eval_seed = make_schedule(run.collector, run.logger, run.optim).eval_seed  # training's evaluation seed

    # ---------------------------------------------------------------- the envs and the agent, as training made them
    seed_everything(run.seed)
    features = task.env_features(run.internal, run.external)
    env = make_env(task, run.env, run.env.num_envs, seed=10 * run.seed, features=features)
    eval_env = make_env(task, run.env, config.episodes or run.env.eval_episodes, seed=0, features=features)
    goal_env = make_env(task, run.env, 1, seed=0, features=features) if config.goal else None
    check_goals(config, task, goal_env)
    agent = build_graph_agent(run, task, env)
    try:
        agent.controller.load_state_dict(state["controller"])
    except RuntimeError as error:
        raise ConfigError(f"{run.resume} does not fit the agent its config.json describes: "
                          f"{str(error).splitlines()[0]}") from None
    controller = agent.controller
    result: dict[str, Any] = {"run_dir": str(run_dir), "frames": state["frames"]}
    if config.export is not None:
        result["export"] = str(export_policy(config.export, run_dir, state, controller))

    # ---------------------------------------------------------------- the fixed evaluation episodes
    if config.fixed:
        wrapped = TransformedEnv(eval_env, Compose(InitTracker(), controller.make_primer(eval_env.device)))
        _, episodes, _ = rollout(controller, wrapped, seed=eval_seed,
                                 max_steps=int(getattr(eval_env, "max_episode_steps", run.collector.steps_per_batch)),
                                 trace_keys=task.trace_keys)
        result["evaluation"] = {"recipe": RECIPE, "run_dir": str(run_dir), "task": task.name,
                                "frames": state["frames"], "episodes": int(eval_env.batch_size[0]),
                                "eval_seed": eval_seed, **evaluation_figures(task, episodes)}
        write_summary(out / "evaluation.json", result["evaluation"])
        print(json.dumps(json.loads((out / "evaluation.json").read_text()), indent=2))

    # ---------------------------------------------------------------- goals of the user's choice
    if config.goal:
        result["goals"] = play_goals(config, task, controller, goal_env, eval_seed=eval_seed, out=out)
        for trace in result["goals"]:
            print(f"goal {goal_label(trace['goal'])}: {'solved' if trace['success'] else 'not solved'} in "
                  f"{trace['length']} actions, return {trace['episode_return']:.2f}, {trace['options_started']} "
                  f"option(s) started; {out / ('goal_' + goal_label(trace['goal']))}.gif, _nodes.png, _nodes.json")

    # ---------------------------------------------------------------- the transfer experiment
    if config.transfer:
        result["transfer"] = transfer_experiment(run, task, agent)
        write_summary(out / "transfer.json", {"frames": state["frames"], **result["transfer"]})
        print(json.dumps(json.loads((out / "transfer.json").read_text()), indent=2))
    return result


if __name__ == "__main__":
    run_cli(main, Config)
