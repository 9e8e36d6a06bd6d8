"""TensorBoard logging of a configuration-graph run (the run folders are :mod:`cgraph_trl.experiments.run_folder`'s).

:class:`TrainingLogger` wraps ``torch.utils.tensorboard.SummaryWriter`` and keeps every scalar it writes in memory
(``history``), so that the learning-curve PNG, the summary JSON and the checkpoint/resume tests read the same numbers
TensorBoard shows. The x-axis of every scalar is the number of training env steps. :func:`controller_scalars` turns
the controller's counters into tags (node occupancy, ``node/<i>/evaluator_to_<j>``, options); the pictures are in
:mod:`cgraph_trl.views`. The tags' first components are :data:`TAG_GROUPS`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["TAG_GROUPS", "TrainingLogger", "controller_scalars", "rolling_mean"]

TAG_GROUPS = ("eval", "node", "option", "qp", "selector", "time", "train")
"""The first components of the kit's tags, in the order TensorBoard's default pages (Time Series, Scalars) show them
(alphabetical): ``eval/`` (the evaluations: success, per goal class, returns, the task's quantities), ``node/``
(occupancy and Evaluator choices per node), ``option/``, then the diagnostics: ``qp/`` (QP fallbacks), ``selector/``
(agreement with the labels), ``time/`` (wall seconds) and ``train/`` (training episodes, ``train/loss/...``,
``train/buffer/...``)."""


def rolling_mean(values: Sequence[float], window: int) -> list[float]:
    """Mean of each full window of ``window`` consecutive values, NaN before the first full window.

    This is pandas' ``rolling(window).mean()`` (default ``min_periods = window``), as the authors' plots use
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

    def layout(self, *, node_names: Sequence[str], goal_classes: Sequence[str] = (), metrics: Sequence[str] = (),
               neighbours: Sequence[Sequence[int]] | None = None, runs: int = 1,
               label_keys: Sequence[str] = ()) -> None:
        """Writes TensorBoard's custom-scalars layout (the CUSTOM SCALARS tab; every tag stays on the default pages
        too): success (overall, rolling, per goal class), node occupancy and Evaluator choices, options, the task's
        quantities, then the Selector's agreement and the speed. Each chart draws one tag, so that the series of one
        run are told apart by their titles (a chart's colour stands for the run). Tags: :data:`TAG_GROUPS`.

        Keyword Args:
            node_names: The graph's node names (the ``node/<name>/...`` and ``option/from_<name>/...`` tags).
            goal_classes: The task's goal classes (``eval/success_by_goal/<class>``).
            metrics: The task's evaluation quantities (``eval/<name>``).
            neighbours: Per node, the nodes its Evaluator can choose (``node/<i>/evaluator_to_<j>``; itself, "stay",
                always); None: every node. A node with a neighbour besides itself starts options.
            runs: Stacked runs (``--stack``): more than one charts each run's ``eval/group_<g>/...`` (after the
                mean success and return).
            label_keys: The Selector's agreement tags (``selector/<name>``, the trainer's ``label_keys``).
        """
        names = list(node_names)
        if neighbours is None:
            neighbours = [range(len(names))] * len(names)
        choices = [[i, *(int(j) for j in row if int(j) != i)] for i, row in enumerate(neighbours)]
        success = _charts(("success rate", "eval/success_rate"), ("mean return", "eval/mean_return"))
        if runs == 1:
            success.update(_charts(("rolling success rate", "eval/rolling_success_rate"),
                                   ("rolling mean return", "eval/rolling_mean_return"),
                                   *((f"success, goals {name}", f"eval/success_by_goal/{name}")
                                     for name in goal_classes)))
        for g in range(runs) if runs > 1 else ():
            prefix = f"eval/group_{g}"
            success.update(_charts((f"run {g}: success rate", f"{prefix}/success_rate"),
                                   (f"run {g}: rolling success rate", f"{prefix}/rolling_success_rate"),
                                   *((f"run {g}: success, goals {name}", f"{prefix}/success_by_goal/{name}")
                                     for name in goal_classes),
                                   (f"run {g}: mean return", f"{prefix}/mean_return")))
        nodes = _charts(*((f"occupancy of {name}", f"node/{name}/occupancy") for name in names),
                        *((f"Evaluator in {names[i]}: to {names[j]}", f"node/{names[i]}/evaluator_to_{names[j]}")
                          for i, row in enumerate(choices) for j in row))
        starts = [names[i] for i, row in enumerate(choices) if len(row) > 1]
        options = _charts(("option success (all start nodes)", "option/success_rate"),
                          ("option length", "option/length"),
                          *((f"options started from {name}", f"option/from_{name}/started") for name in starts),
                          *((f"option success from {name}", f"option/from_{name}/success_rate") for name in starts))
        layout = {"1 success": success, "2 nodes and Evaluator": nodes, "3 options": options}
        if metrics:
            prefixes = [("", "eval")] if runs == 1 else [(f"run {g}: ", f"eval/group_{g}") for g in range(runs)]
            layout["4 task"] = _charts(*((f"{title}{name}", f"{prefix}/{name}") for title, prefix in prefixes
                                         for name in metrics))
        layout["5 training"] = _charts(*((f"Selector agreement: {name}", f"selector/{name}") for name in label_keys),
                                       ("env steps per second", "time/env_steps_per_s"))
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


def _charts(*charts: tuple[str, str]) -> dict[str, list]:
    """Custom-scalar charts of one tag each (``(title, tag)``); the tag is matched exactly (TensorBoard reads a
    chart's tag as a regular expression matched at the tag's start)."""
    return {title: ["Multiline", [re.escape(tag) + "$"]] for title, tag in charts}


def controller_scalars(counters: Mapping[str, torch.Tensor], *, names: Sequence[str] | None = None) -> dict[str, float]:
    """TensorBoard scalars of the controller's counters (:meth:`HierarchicalController.counters`).

    Returns ``node/<k>/occupancy`` (fraction of steps the Selector put in node k), ``node/<i>/evaluator_to_<j>``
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
                out[f"node/{names[i]}/evaluator_to_{names[j]}"] = float(choices[i, j] / queries)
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
