"""TensorBoard logging of a configuration-graph run (the run folders are :mod:`cgraph_trl.experiments.run_folder`'s).

:class:`TrainingLogger` wraps ``torch.utils.tensorboard.SummaryWriter`` and keeps every scalar it writes in memory
(``history``), so that the learning-curve PNG, the summary JSON and the checkpoint/resume tests read the same numbers
TensorBoard shows. The x-axis of every scalar is the number of training env steps. :func:`controller_scalars` turns
the controller's counters into tags (node occupancy, ``evaluator/choice_<i>_to_<j>``, options); the pictures are in
:mod:`cgraph_trl.views`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["TrainingLogger", "controller_scalars", "rolling_mean"]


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
