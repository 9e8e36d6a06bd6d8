"""What every training recipe does the same way: resolve its task, make the task's environments, train with a
progress bar, and record an episode. Recipes stay one readable file each; the steps they share live here once.

The recipe names the environments: it passes the registry's ``make_task`` (``cgraph_envs.make_task``, or a package's
own) to :func:`load_task`, so the kit imports no environment package.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import tqdm
from torchrl.envs import EnvBase

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments.config import EnvConfig
from cgraph_trl.experiments.run_folder import config_markdown, write_run_outputs, write_summary
from cgraph_trl.logging import TrainingLogger
from cgraph_trl.task import GraphTask, check_agent_choice, check_selector_choice, parse_env_options
from cgraph_trl.trainer import GraphTrainer, TrainerConfig
from cgraph_trl.views import episode_nodes_figure, write_episode

__all__ = ["check_choices", "load_task", "make_env", "make_trainer", "make_warmup", "record_episode",
           "train_with_progress", "write_episode_views", "write_outputs"]


def load_task(name: str, make_task: Callable[[str], GraphTask]) -> GraphTask:
    """``make_task(name)``, the task a recipe's ``--task`` names, e.g. ``load_task(config.task,
    cgraph_envs.make_task)`` (a registered environment, or ``"package.module:make_task"``).

    Raises:
        ConfigError: ``make_task`` rejects the name (ValueError: its message, e.g. the registered names).
    """
    try:
        return make_task(name)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def check_choices(task: GraphTask, *, selector: str | None = None, internal: str | None = None,
                  external: str | None = None) -> None:
    """Raises ConfigError naming the choices when a Selector or agent name is not one the task offers."""
    try:
        if selector is not None:
            check_selector_choice(task, selector)
        if internal is not None:
            check_agent_choice(task, "internal", internal)
        if external is not None:
            check_agent_choice(task, "external", external)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def make_env(task: GraphTask, env: EnvConfig, num_envs: int, *, seed: int,
             features: frozenset[str] | tuple[str, ...] = frozenset(), blocks: int = 1) -> EnvBase:
    """One batched env of the task with the recipe's device and the task's options, and the env features the chosen
    agents read. Recipes make the training env with seed 10 x run seed (the authors' code's) and the evaluation env with
    seed 0 (the trainer reseeds it before every evaluation) and one block per stacked run, so that every run plays
    the same fixed episodes (those of an unstacked run).

    Raises:
        ConfigError: A non-positive size, or an env option the task does not have or of the wrong type.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ConfigError(f"the number of environments must be a positive integer, got {num_envs!r}")
    try:
        options = parse_env_options(task, env.options)
    except ValueError as error:
        raise ConfigError(str(error)) from None
    return task.make_env(num_envs, device=env.device, seed=seed, features=frozenset(features), blocks=blocks,
                         **options)


def make_warmup(task: GraphTask, warmup: str, env: EnvBase, *, rule_share: float = 1.0) -> dict[str, Any]:
    """The controller's warm-up keywords for ``--collector.warmup``: ``warmup_policy`` (None: uniform actions, or the
    task's demonstrator built for ``env``), ``warmup_agents`` (the agents act, only the Evaluator is random) and, for
    ``"rule"``, ``warmup_evaluator`` (the task's Evaluator rule, choosing in ``rule_share`` of the environments).

    Raises:
        ConfigError: ``"demonstrator"`` or ``"rule"`` for a task that offers none, a share outside [0, 1], or an
            unknown choice.
    """
    if warmup not in ("uniform", "demonstrator", "agents", "rule"):
        raise ConfigError(f"--collector.warmup must be 'uniform', 'demonstrator', 'agents' or 'rule', got {warmup!r}")
    if warmup == "demonstrator" and task.demonstrator is None:
        raise ConfigError(f"task {task.name!r} offers no demonstrator: use --collector.warmup uniform")
    if warmup == "rule" and task.evaluator_rule is None:
        raise ConfigError(f"task {task.name!r} offers no Evaluator rule: use --collector.warmup agents")
    if not 0.0 <= rule_share <= 1.0:
        raise ConfigError(f"--evaluator.warmup-rule-share must lie in [0, 1], got {rule_share}")
    keywords = {"warmup_policy": task.demonstrator.make(env) if warmup == "demonstrator" else None,
                "warmup_agents": warmup in ("agents", "rule")}
    if warmup == "rule":
        keywords.update(warmup_evaluator=task.evaluator_rule.make(env), warmup_evaluator_share=rule_share)
    return keywords


def make_trainer(task: GraphTask, env: EnvBase, eval_env: EnvBase, controller, router, kinds: Sequence, *,
                 schedule: TrainerConfig, run_dir: Path, config: Any, state: Mapping[str, Any] | None, stack: int,
                 label_keys: Mapping[str, str] | None = None, log: bool = True,
                 scalars: Mapping[str, float] | None = None) -> tuple[GraphTrainer, TrainingLogger | None]:
    """The recipe's trainer and its TensorBoard logger on ``run_dir``, with the task's evaluation readouts.

    A new run's events get ``config`` (a dataclass) as text, the task's custom-scalar layout and ``scalars`` at
    step 0; a resumed run (``state``: its checkpoint) purges the events written after the checkpoint and loads the
    checkpoint's state into the trainer. ``log=False`` makes no logger (an evaluation that must not touch the run's
    events); ``label_keys`` are the env entries logged as node labels (the task's ``label_keys``).
    """
    logger = TrainingLogger(run_dir, purge_step=state["frames"] + 1 if state else None) if log else None
    if state is None and logger is not None:
        logger.text("config", config_markdown(dataclasses.asdict(config)))
        neighbours = [index[mask].tolist() for index, mask in zip(controller.neighbour_index.cpu(),
                                                                   controller.neighbour_mask.cpu(), strict=True)]
        logger.layout(node_names=controller.node_names, goal_classes=task.goal_class_names(eval_env),
                      metrics=task.metric_names, neighbours=neighbours, runs=stack, label_keys=tuple(label_keys or ()))
        for tag, value in (scalars or {}).items():
            logger.scalar(tag, value, 0)
    trainer = GraphTrainer(env, eval_env, controller, router, list(kinds), config=schedule, logger=logger,
                           checkpoint_path=run_dir / "checkpoint.pt", eval_positions=task.episode_positions,
                           positions_label=task.positions_label, label_keys=label_keys,
                           goal_classes=task.goal_classes, episode_metrics=task.episode_metrics,
                           trace_keys=task.trace_keys, stack=stack)
    if state is not None:
        trainer.load_state_dict(state)
    return trainer, logger


def write_outputs(run_dir: Path, summary: dict[str, Any], schedule: TrainerConfig, *,
                  run_summaries: Sequence[dict[str, Any]] = ()) -> None:
    """Writes the run's learning curves and ``summary.json`` and prints the summary. With stacked runs
    (``run_summaries``: one summary per run of the stack), each run's curves and summary go to ``run_<g>/`` and the
    stack's ``summary`` to ``summary.json``."""
    curve = {"window": schedule.solve_window, "threshold": schedule.solve_threshold}
    if not run_summaries:
        write_run_outputs(run_dir, summary, **curve)
    else:
        for run, run_summary in enumerate(run_summaries):
            write_run_outputs(run_dir / f"run_{run}", run_summary, **curve)
        write_summary(run_dir / "summary.json", summary)
    print(json.dumps(summary, indent=2))


def train_with_progress(trainer: GraphTrainer, *, desc: str, progress: bool) -> tuple[dict[str, Any], float]:
    """Runs ``trainer.train()`` under a tqdm bar over training env steps; returns its summary and the seconds."""
    with tqdm.tqdm(total=trainer.config.total_frames, initial=trainer.frames, unit="step", disable=not progress,
                   desc=desc) as bar:
        started = time.perf_counter()
        summary = trainer.train(progress=bar)
    return summary, time.perf_counter() - started


def record_episode(trainer: GraphTrainer, task: GraphTask, run_dir: Path, *, fps: float = 4.0) -> int | None:
    """Writes one evaluation episode as ``episode.gif`` and its node timeline as ``episode_nodes.png``: the first
    solved episode of the task's showcase goal classes (the hard ones), else the first episode. Returns its index
    (None before any evaluation)."""
    episodes = trainer.last_eval
    if not episodes:
        return None
    index = task.showcase_episode(episodes)
    write_episode_views(task, trainer.episode_frames(index), episodes, index, gif=run_dir / "episode.gif",
                        nodes=run_dir / "episode_nodes.png", fps=fps)
    return index


def write_episode_views(task: GraphTask, frames: Sequence[Any], episodes: Mapping[str, Any], index: int, *,
                        gif: Path, nodes: Path, fps: float = 4.0) -> None:
    """Writes episode ``index`` of a rollout trace (:func:`~cgraph_trl.evaluation.rollout`'s ``episodes``) as the
    GIF ``gif`` of its ``frames`` and its node timeline (options shaded, the task's positions below) as the PNG
    ``nodes``."""
    write_episode(frames, gif, fps=fps)
    length = int(episodes["length"][index])
    observation = episodes["observation"][index, :length]
    positions = task.episode_positions(observation) if task.episode_positions is not None else None
    figure = episode_nodes_figure(episodes["node"][index, :length], in_option=episodes["in_option"][index, :length],
                                  positions=positions, names=task.node_names, positions_label=task.positions_label)
    figure.savefig(nodes, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(figure)
