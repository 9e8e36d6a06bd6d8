"""Run folders and what a recipe writes in them: ``<root>/<recipe>/<timestamp>/`` with the resolved
``config.json`` (written, reread to resume), ``summary.json``, the learning-curve PNGs and the config as a markdown
table for TensorBoard's text tab.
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
from cgraph_trl.logging import rolling_mean

__all__ = [
    "config_markdown",
    "flatten_config",
    "load_config",
    "new_run_dir",
    "open_run",
    "repository_runs",
    "save_config",
    "saved_run_files",
    "write_learning_curve",
    "write_run_outputs",
    "write_summary",
]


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


def load_config(cls: type, path: str | Path, *, partial: bool = False) -> Any:
    """Rebuilds a nested dataclass config of type ``cls`` from :func:`save_config` output (lists become tuples
    where the field's default is a tuple; a field the file lacks keeps its default). ``partial``: ``cls`` reads a
    subset of the file's settings on purpose, and the others are skipped. Settings a config class names in its
    ``RETIRED_SETTINGS`` class attribute (flags older versions of the recipe wrote that no longer change anything)
    are skipped too, so that older runs still resume.

    Raises:
        ConfigError: Unless ``partial``, the file holds a setting ``cls`` does not have, or a group that is not a
            mapping (a config written by another version of the recipe): it names the settings, so that a resumed
            run never drops one silently.
    """
    import dataclasses
    import typing

    def build(kind, data, where: str):
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: setting {where!r} is {data!r}, but this recipe reads a group of settings "
                              "there (the config was written by another version of the recipe)")
        names = {field.name for field in dataclasses.fields(kind)}
        unknown = sorted(set(data) - names - set(getattr(kind, "RETIRED_SETTINGS", ())))
        if unknown and not partial:
            prefix = f"{where}." if where else ""
            raise ConfigError(f"{path}: settings {[prefix + name for name in unknown]} are not read by this recipe "
                              "(the config was written by another version of the recipe); resuming would drop them")
        hints = typing.get_type_hints(kind)
        values = {}
        for field in dataclasses.fields(kind):
            if field.name not in data:
                continue
            value = data[field.name]
            hint = hints[field.name]
            if dataclasses.is_dataclass(hint):
                value = build(hint, value, f"{where}.{field.name}" if where else field.name)
            elif isinstance(value, list):
                value = tuple(value)
            values[field.name] = value
        return kind(**values)

    return build(cls, json.loads(Path(path).read_text()), "")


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


def saved_run_files(path: str | Path, *, problem: str) -> tuple[Path, Path]:
    """A saved run's folder and checkpoint, from the folder or its ``checkpoint.pt``.

    Raises:
        ConfigError: There is no checkpoint or no ``config.json``; the message starts with ``problem`` (what cannot
            be done, e.g. "cannot resume").
    """
    path = Path(path)
    run_dir, checkpoint = (path.parent, path) if path.is_file() else (path, path / "checkpoint.pt")
    if not checkpoint.is_file():
        raise ConfigError(f"{problem}: no checkpoint at {checkpoint}")
    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"{problem}: no config.json in {run_dir}")
    return run_dir, checkpoint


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
    run_dir, checkpoint = saved_run_files(resume, problem="cannot resume")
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


def repository_runs(recipe_file: str, root: str | None) -> Path:
    """The folder of the run folders: ``root``, else the repository's ``runs/`` (beside the ``recipes/`` folder that
    holds ``recipe_file``, also from ``recipes/studies/`` or ``recipes/bench/``)."""
    if root:
        return Path(root)
    path = Path(recipe_file).resolve()
    recipes = next((parent for parent in path.parents if parent.name == "recipes"), path.parent)
    return recipes.parent / "runs"
