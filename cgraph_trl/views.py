"""The interpretability views of a configuration-graph run, and episode animations.

Which node the state is in along an evaluation episode (options shaded), which moves the Evaluator chooses (a heat
map of ``node/<i>/evaluator_to_<j>``), and an episode's rendered frames as a GIF or MP4 (the frames come from the
environment's own ``render``).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["episode_nodes_figure", "evaluator_moves_figure", "write_episode"]


def episode_nodes_figure(nodes: torch.Tensor, *, in_option: torch.Tensor | None = None,
                         positions: Mapping[str, torch.Tensor] | None = None, names: Sequence[str] | None = None,
                         positions_label: str = "position"):
    """The node along one episode (top) and, optionally, task quantities such as positions or angles (bottom).

    Args:
        nodes: Selector node per step, int [T].

    Keyword Args:
        in_option: Whether an option ran at each step, bool [T] (shaded).
        positions: ``label -> values [T]``, plotted against the step (the task's ``episode_positions``).
        names: Node names for the y-axis.
        positions_label: The y-axis label of the positions, with its unit.

    Returns:
        A matplotlib figure (Agg backend), to pass to :meth:`TrainingLogger.figure` or save.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(nodes.shape[0])
    rows = 2 if positions else 1
    figure, axes = plt.subplots(rows, 1, figsize=(6, 2.2 * rows), sharex=True, squeeze=False)
    axis = axes[0, 0]
    axis.step(steps, nodes.cpu().numpy(), where="post", color="tab:blue")
    if in_option is not None:
        for step in steps[in_option.cpu().numpy().astype(bool)]:
            axis.axvspan(step, step + 1, color="tab:orange", alpha=0.2, linewidth=0)
    num_nodes = len(names) if names is not None else int(nodes.max()) + 1
    axis.set_yticks(range(num_nodes), labels=list(names) if names is not None else None)
    axis.set_ylabel("node")
    axis.set_title("Selector node (shaded: option running)")
    if positions:
        axis = axes[1, 0]
        for label, values in positions.items():
            axis.plot(steps, values.cpu().numpy(), label=label)
        axis.set_ylabel(positions_label)
        axis.legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("step [actions]")
    figure.tight_layout()
    return figure


def evaluator_moves_figure(choices: torch.Tensor, *, names: Sequence[str] | None = None):
    """Heat map of the Evaluator's choices: row i = current node, column j = chosen node, normalised per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = choices.double().cpu().numpy()
    rates = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1.0)
    figure, axis = plt.subplots(figsize=(3.5, 3))
    image = axis.imshow(rates, vmin=0.0, vmax=1.0, cmap="viridis")
    labels = list(names) if names is not None else [str(k) for k in range(counts.shape[0])]
    axis.set_xticks(range(len(labels)), labels=labels)
    axis.set_yticks(range(len(labels)), labels=labels)
    axis.set_xlabel("chosen node")
    axis.set_ylabel("current node")
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            axis.text(j, i, f"{rates[i, j]:.2f}", ha="center", va="center", color="w", fontsize="small")
    figure.colorbar(image, ax=axis)
    figure.tight_layout()
    return figure


def write_episode(frames: Sequence[np.ndarray], path: str | Path, *, fps: float = 10.0) -> Path:
    """Write frames as an animation; the suffix of ``path`` chooses the format.

    ``.gif`` always works (imageio's Pillow plugin, looping forever). ``.mp4`` needs an ffmpeg backend for imageio
    (the ``av`` or ``imageio-ffmpeg`` package); without one this raises rather than writing something else.

    Args:
        frames: RGB frames, each uint8 [H, W, 3], all the same size.
        path: Output file, ``.gif`` or ``.mp4``; parent folders are created.

    Keyword Args:
        fps: Frames per second.

    Returns:
        The path written.

    Raises:
        ValueError: No frames, frames of different shapes, or an unsupported suffix.
        RuntimeError: ``.mp4`` was asked for and no ffmpeg backend is installed.
    """
    path = Path(path)
    if len(frames) == 0:
        raise ValueError("write_episode needs at least one frame")
    shapes = {np.shape(frame) for frame in frames}
    if len(shapes) != 1:
        raise ValueError(f"all frames must have the same shape, got {sorted(shapes)}")
    stack = np.stack([np.asarray(frame, dtype=np.uint8) for frame in frames])
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"write_episode writes .gif or .mp4, got {path.name!r}")
    import imageio.v3 as iio  # imported here: only writing an episode needs it

    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    elif importlib.util.find_spec("av") is not None:
        iio.imwrite(path, stack, plugin="pyav", codec="libx264", fps=fps)
    elif importlib.util.find_spec("imageio_ffmpeg") is not None:
        iio.imwrite(path, stack, plugin="FFMPEG", fps=fps)
    else:
        raise RuntimeError("writing .mp4 needs an ffmpeg backend for imageio (pip install av); write a .gif instead")
    return path
