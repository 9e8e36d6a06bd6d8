"""TensorBoard logging, run folders and run outputs of a configuration-graph run.

:class:`TrainingLogger` wraps ``torch.utils.tensorboard.SummaryWriter`` and keeps every scalar it writes in memory
(``history``), so that the learning-curve PNG, the summary JSON and the checkpoint/resume tests read the same numbers
TensorBoard shows. The x-axis of every scalar is the number of training env steps. :func:`controller_scalars` turns
the controller's counters into tags (node occupancy, ``evaluator/choice_<i>_to_<j>``, options); the pictures are in
:mod:`cgraph_trl.views`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cgraph_trl.errors import ConfigError

__all__ = [
    "TrainingLogger",
    "config_markdown",
    "controller_scalars",
    "flatten_config",
    "load_config",
    "save_config",
    "new_run_dir",
    "open_run",
    "write_run_outputs",
    "rolling_mean",
    "write_learning_curve",
    "write_summary",
]


def rolling_mean(values: Sequence[float], window: int) -> list[float]:
    """Mean of each full window of ``window`` consecutive values, NaN before the first full window.

    This is pandas' ``rolling(window).mean()`` (default ``min_periods = window``), as the reference plots use
    (docs/method.md#evaluation-protocol): a curve point needs ``window`` evaluations.
    """
    if window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    array = np.asarray(values, dtype=np.float64)
    out = np.full(array.shape, np.nan)
    if array.size >= window:
        sums = np.convolve(array, np.ones(window), mode="valid")
        out[window - 1:] = sums / window
    return out.tolist()


class TrainingLogger:
    """A SummaryWriter that also remembers what it wrote.

    Args:
        log_dir: Folder of the TensorBoard events (created if needed).

    Keyword Args:
        purge_step: On resume, one past the checkpoint's training step: TensorBoard drops the events the interrupted
            run wrote at or after it, so the resumed curve has no duplicates.

    Attributes:
        history: ``tag -> [(step, value), ...]`` of every scalar written (and restored by :meth:`load_state_dict`).
    """

    def __init__(self, log_dir: str | Path, *, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(self.log_dir), purge_step=purge_step)
        self.history: dict[str, list[tuple[int, float]]] = {}

    def scalar(self, tag: str, value: float | torch.Tensor, step: int) -> None:
        """Writes one scalar at training step ``step`` [env steps]; a non-finite value raises ValueError."""
        value = float(value.detach().cpu()) if isinstance(value, torch.Tensor) else float(value)
        if not math.isfinite(value):
            raise ValueError(f"non-finite value {value} logged for {tag!r} at step {step}")
        self.writer.add_scalar(tag, value, global_step=int(step))
        self.history.setdefault(tag, []).append((int(step), value))

    def scalars(self, values: Mapping[str, float | torch.Tensor], step: int) -> None:
        """Writes several scalars at the same step."""
        for tag, value in values.items():
            self.scalar(tag, value, step)

    def layout(self, *, node_names: Sequence[str], goal_classes: Sequence[str] = (),
               metrics: Sequence[str] = ()) -> None:
        """Writes TensorBoard's custom-scalars layout, so that its first screen shows what a user looks at first:
        success (overall, rolling, by goal class), node occupancy and Evaluator choices, options, then the task's
        quantities and the losses (the CUSTOM SCALARS tab; every tag stays in SCALARS too).

        Keyword Args:
            node_names: The graph's node names (the ``node/<name>/...`` and ``evaluator/choice_...`` tags).
            goal_classes: The task's goal classes (``eval/success_by_goal/<class>``).
            metrics: The task's evaluation quantities (``eval/<name>``).
        """
        success = ["eval/success_rate", "eval/rolling_success_rate", *(f"eval/success_by_goal/{name}"
                                                                         for name in goal_classes)]
        layout = {
            "1 success": {"success rate (overall, rolling 8, by goal class)": ["Multiline", success],
                          "return": ["Multiline", ["eval/mean_return", "eval/rolling_mean_return"]]},
            "2 nodes and Evaluator": {
                "node occupancy": ["Multiline", [f"node/{name}/occupancy" for name in node_names]],
                **{f"Evaluator choices in {name}": ["Multiline", [f"evaluator/choice_{name}_to_.*"]]
                   for name in node_names}},
            "3 options": {"options started per start node": ["Multiline", ["option/from_.*/started"]],
                          "option success per start node": ["Multiline", ["option/from_.*/success_rate",
                                                                          "option/success_rate"]],
                          "option length": ["Multiline", ["option/length"]]},
        }
        if metrics:
            layout["4 task"] = {name: ["Multiline", [f"eval/{name}"]] for name in metrics}
        layout["5 training"] = {"critic losses": ["Multiline", ["loss/.*/loss_qvalue"]],
                                "selector agreement": ["Multiline", ["selector/.*"]],
                                "env steps per second": ["Multiline", ["time/env_steps_per_s"]]}
        self.writer.add_custom_scalars(layout)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """Writes a markdown text (e.g. the resolved config as a table)."""
        self.writer.add_text(tag, text, global_step=step)

    def figure(self, tag: str, figure, step: int) -> None:
        """Writes a matplotlib figure as an image and closes it."""
        self.writer.add_figure(tag, figure, global_step=step, close=True)

    def last(self, tag: str) -> float | None:
        """The last value written for ``tag`` (None if never written)."""
        points = self.history.get(tag)
        return points[-1][1] if points else None

    def flush(self) -> None:
        """Flushes the events file."""
        self.writer.flush()

    def close(self) -> None:
        """Flushes and closes the events file."""
        self.writer.close()

    def state_dict(self) -> dict[str, Any]:
        """The scalar history (for checkpoints)."""
        return {"history": {tag: list(points) for tag, points in self.history.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores the scalar history of :meth:`state_dict`."""
        self.history = {tag: [(int(s), float(v)) for s, v in points] for tag, points in state["history"].items()}


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested config groups as one level of dotted names (``optim.lr``)."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, prefix=f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def config_markdown(config: Mapping[str, Any]) -> str:
    """The flattened config as a two-column markdown table (CleanRL's ``hyperparameters`` text)."""
    rows = [f"|{key}|{value}|" for key, value in flatten_config(config).items()]
    return "|param|value|\n|-|-|\n" + "\n".join(rows)


def controller_scalars(counters: Mapping[str, torch.Tensor], *, names: Sequence[str] | None = None) -> dict[str, float]:
    """TensorBoard scalars of the controller's counters (:meth:`HierarchicalController.counters`).

    Returns ``node/<k>/occupancy`` (fraction of steps the Selector put in node k), ``evaluator/choice_<i>_to_<j>``
    (fraction of node i's Evaluator queries choosing node j; j = i is "stay"), ``option/started``,
    ``option/length`` (mean actions per ended option), ``option/success_rate`` (ended in the goal node, among
    options that ended by a node change, a fixed length or an episode end) and, per start node i (whose external
    agent, e.g. an expert trajectory, plays the option), ``option/from_<i>/started`` and
    ``option/from_<i>/success_rate``. Rates without data are left out.
    """
    node_steps = counters["node_steps"].double()
    num_nodes = node_steps.numel()
    names = [str(k) for k in range(num_nodes)] if names is None else list(names)
    out: dict[str, float] = {}
    total = node_steps.sum()
    if total > 0:
        for k in range(num_nodes):
            out[f"node/{names[k]}/occupancy"] = float(node_steps[k] / total)
    choices = counters["evaluator_choices"].double()
    for i in range(num_nodes):
        queries = choices[i].sum()
        if queries == 0:
            continue
        for j in range(num_nodes):
            if choices[i, j] > 0 or i == j:
                out[f"evaluator/choice_{names[i]}_to_{names[j]}"] = float(choices[i, j] / queries)
    out["option/started"] = float(counters["options_started"].sum())
    for i in range(num_nodes):
        started, ended = float(counters["options_started"][i].sum()), float(counters["options_ended_from"][i])
        if started > 0:
            out[f"option/from_{names[i]}/started"] = started
        if ended > 0:
            out[f"option/from_{names[i]}/success_rate"] = float(counters["options_reached_from"][i]) / ended
    ended = sum(float(counters[name]) for name in ("options_reached_goal", "options_left_elsewhere",
                                                  "options_timed_out", "options_interrupted"))
    if ended > 0:
        out["option/length"] = float(counters["option_length_total"]) / ended
        out["option/success_rate"] = float(counters["options_reached_goal"]) / ended
    return out


def write_learning_curve(path: str | Path, curves: Mapping[str, tuple[Sequence[int], Sequence[float]]], *,
                         window: int = 8, ylabel: str = "value", threshold: float | None = None) -> Path:
    """Saves a learning-curve PNG: raw evaluation points and their rolling mean over ``window`` evaluations.

    Args:
        path: PNG file to write.
        curves: ``label -> (training steps, values)``.

    Keyword Args:
        window: Rolling window [evaluations] (docs/method.md#decision-6-evaluation: 8).
        ylabel: The y-axis label.
        threshold: A horizontal line (e.g. the 0.9 success rate that defines "solved").
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    for label, (steps, values) in curves.items():
        line = axis.plot(steps, values, alpha=0.3, linewidth=1)[0]
        axis.plot(steps, rolling_mean(values, window), color=line.get_color(), label=f"{label} (rolling {window})")
    if threshold is not None:
        axis.axhline(threshold, color="grey", linestyle="--", linewidth=1)
    axis.set_xlabel("training env steps")
    axis.set_ylabel(ylabel)
    axis.legend(loc="best", fontsize="small")
    axis.grid(alpha=0.3)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> Path:
    """Writes the run summary as indented JSON (tensors become numbers or lists; NaN becomes null)."""

    def plain(value):
        if isinstance(value, torch.Tensor):
            value = value.tolist()
        if isinstance(value, Mapping):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, np.generic):
            return value.item()
        return value

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plain(summary), indent=2) + "\n")
    return path


def save_config(path: str | Path, config: Any) -> Path:
    """Writes a (nested) dataclass config as JSON, the run's resolved ``config.json``."""
    import dataclasses

    path = Path(path)
    path.write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    return path


def load_config(cls: type, path: str | Path) -> Any:
    """Rebuilds a nested dataclass config of type ``cls`` from :func:`save_config` output (lists become tuples
    where the field's default is a tuple)."""
    import dataclasses
    import typing

    def build(kind, data):
        hints = typing.get_type_hints(kind)
        values = {}
        for field in dataclasses.fields(kind):
            if field.name not in data:
                continue
            value = data[field.name]
            hint = hints[field.name]
            if dataclasses.is_dataclass(hint):
                value = build(hint, value)
            elif isinstance(value, list):
                value = tuple(value)
            values[field.name] = value
        return kind(**values)

    return build(cls, json.loads(Path(path).read_text()))


def new_run_dir(root: str | Path, recipe: str) -> Path:
    """Creates ``<root>/<recipe>/<timestamp>/`` (a suffix ``-1``, ``-2``... if two runs start in the same second)."""
    import time

    base = Path(root) / recipe / time.strftime("%Y%m%d-%H%M%S")
    path, suffix = base, 0
    while path.exists():
        suffix += 1
        path = base.with_name(f"{base.name}-{suffix}")
    path.mkdir(parents=True)
    return path


def open_run(recipe: str, config: Any, *, root: str | Path, resume: str | Path | None = None,
             extend_to: int | None = None) -> tuple[Path, Any, dict[str, Any] | None]:
    """Starts a run folder, or reopens one to resume.

    A new run gets ``<root>/<recipe>/<timestamp>/`` and its ``config.json``. With ``resume`` (a run folder or its
    ``checkpoint.pt``), the run's own ``config.json`` replaces ``config`` (so the resumed run is the same
    experiment; its ``resume`` field is set to the checkpoint) and the checkpoint is loaded (a trusted file: it is
    unpickled). ``extend_to`` raises the resumed run's cap (``config.collector.total_frames``) to continue a run
    that reached it; the new cap is written to its ``config.json``.

    Raises:
        ConfigError: There is no checkpoint or config to resume, or ``extend_to`` is given without ``resume`` or
            lowers the cap.
        CheckpointError: The checkpoint file is not a readable checkpoint.

    Returns:
        The run folder, the config to use, and the checkpoint state (None for a new run).
    """
    import dataclasses

    from cgraph_trl.checkpoint import load_checkpoint

    if resume is None:
        if extend_to is not None:
            raise ConfigError("--extend-to raises the cap of a resumed run: pass --resume too")
        run_dir = new_run_dir(root, recipe)
        save_config(run_dir / "config.json", config)
        return run_dir, config, None
    path = Path(resume)
    run_dir, checkpoint = (path.parent, path) if path.is_file() else (path, path / "checkpoint.pt")
    if not checkpoint.is_file():
        raise ConfigError(f"cannot resume: no checkpoint at {checkpoint}")
    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"cannot resume: no config.json in {run_dir}")
    try:
        saved = load_config(type(config), run_dir / "config.json")
    except (ValueError, TypeError, KeyError) as error:
        raise ConfigError(f"cannot resume: {run_dir / 'config.json'} is not a config of this recipe ({error})") \
            from None
    config = dataclasses.replace(saved, resume=str(checkpoint))
    if extend_to is not None:
        cap = config.collector.total_frames
        if extend_to < cap:
            raise ConfigError(f"--extend-to {extend_to} would lower the run's cap of {cap} training env steps")
        config = dataclasses.replace(config, collector=dataclasses.replace(config.collector, total_frames=extend_to))
        save_config(run_dir / "config.json", config)
    return run_dir, config, load_checkpoint(checkpoint, required=("format", "frames"))


def write_run_outputs(run_dir: str | Path, summary: Mapping[str, Any], *, window: int = 8,
                      threshold: float = 0.9) -> dict[str, Path]:
    """Writes a run's learning curves (``learning_curve.png``: success rate and return) and ``summary.json``.

    Args:
        run_dir: The run folder.
        summary: :meth:`GraphTrainer.summary` output, plus anything else worth keeping (e.g. the Selector's test
            accuracy); needs ``eval_steps``, ``eval_success_rate`` and ``eval_mean_return``.

    Keyword Args:
        window: Rolling window [evaluations].
        threshold: The success rate that counts as solved (drawn as a line).

    Returns:
        The paths written, by name.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    steps = summary["eval_steps"]
    figure, axes = plt.subplots(2, 1, figsize=(6, 6), sharex=True)
    for axis, key, label in ((axes[0], "eval_success_rate", "success rate"), (axes[1], "eval_mean_return", "return")):
        values = summary[key]
        line = axis.plot(steps, values, alpha=0.3, linewidth=1)[0]
        axis.plot(steps, rolling_mean(values, window), color=line.get_color(), label=f"rolling mean ({window})")
        axis.set_ylabel(f"eval {label}")
        axis.grid(alpha=0.3)
    axes[0].axhline(threshold, color="grey", linestyle="--", linewidth=1)
    axes[0].legend(loc="best", fontsize="small")
    axes[1].set_xlabel("training env steps")
    figure.tight_layout()
    curve = run_dir / "learning_curve.png"
    figure.savefig(curve, dpi=120)
    plt.close(figure)
    return {"learning_curve": curve, "summary": write_summary(run_dir / "summary.json", summary)}
