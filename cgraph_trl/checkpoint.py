"""Checkpoint files: atomic writes, clear errors for files that are not checkpoints, and host copies of env states.

A training checkpoint is one ``torch.save`` dict (the trainer's ``state_dict``). Environment states hold Warp arrays
and device tensors; :func:`host_copy` turns them into numpy arrays and CPU tensors so that a checkpoint written on a
GPU loads anywhere, and :func:`restore_like` rebuilds them with the types, dtypes and devices of a live state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cgraph_trl.errors import CheckpointError

__all__ = [
    "CheckpointError",
    "collector_carrier",
    "host_copy",
    "load_checkpoint",
    "restore_carrier",
    "restore_generator",
    "restore_like",
    "save_checkpoint",
]


def save_checkpoint(state: Mapping[str, Any], path: str | Path) -> Path:
    """Writes ``state`` atomically (a temporary file, then a rename), so a run killed mid-write keeps its last
    complete checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(path.suffix + ".tmp")
    torch.save(dict(state), temporary)
    temporary.replace(path)
    return path


def load_checkpoint(path: str | Path, *, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Reads a checkpoint written by :func:`save_checkpoint` (a trusted file: it is unpickled).

    Keyword Args:
        required: Top-level entries the checkpoint must hold.

    Raises:
        CheckpointError: The file is missing, is not a torch checkpoint (truncated, corrupt, another format), is not
            a dict, or lacks a required entry; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file there")
    try:
        # Tensors come back on the device they were saved from (the live objects copy them where they belong); on a
        # machine without CUDA a CUDA checkpoint loads onto the CPU.
        state = torch.load(path, weights_only=False, map_location=None if torch.cuda.is_available() else "cpu")
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, ValueError, AttributeError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(f"{path} is not a valid checkpoint (torch.load failed: {reason}); it may be "
                              "truncated or corrupt: resume from another run folder or start again") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a valid checkpoint: it holds a {type(state).__name__}, not a dict")
    missing = [key for key in required if key not in state]
    if missing:
        raise CheckpointError(f"{path} is not a checkpoint of this trainer: it lacks {missing}")
    return state


def host_copy(value: Any) -> Any:
    """Copies a (nested) env state to host memory: Warp arrays and tensors become numpy arrays / CPU tensors."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {field.name: host_copy(getattr(value, field.name)) for field in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {key: host_copy(item) for key, item in value.items()}
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().clone()
    if _is_warp_array(value):
        return np.array(value.numpy(), copy=True)
    return value


def restore_like(template: Any, saved: Any) -> Any:
    """Rebuilds a state saved by :func:`host_copy` with the types, dtypes and devices of a live ``template``."""
    if dataclasses.is_dataclass(template) and not isinstance(template, type):
        return type(template)(**{f.name: restore_like(getattr(template, f.name), saved[f.name])
                                 for f in dataclasses.fields(template)})
    if isinstance(template, Mapping):
        return {key: restore_like(item, saved[key]) for key, item in template.items()}
    if isinstance(template, torch.Tensor):
        return saved.to(device=template.device, dtype=template.dtype)
    if _is_warp_array(template):
        import warp as wp

        return wp.array(saved, dtype=template.dtype, device=template.device)
    return saved


def _is_warp_array(value: Any) -> bool:
    """Duck-typed, so that this module does not import Warp for envs that do not use it."""
    return type(value).__module__.startswith("warp") and hasattr(value, "numpy") and hasattr(value, "device")


def collector_carrier(collector: Any) -> Any:
    """The tensordict a torchrl ``Collector`` carries from one batch to the next (the last step's ``"next"``
    entries, the option state among them).

    torchrl 0.15 has no public accessor for it, and a resumed run must restore it to continue mid-episode; this is
    the one place that reads the private attribute.

    Raises:
        TypeError: The collector has no carrier (another torchrl version).
    """
    carrier = getattr(collector, "_carrier", None)
    if carrier is None:
        raise TypeError(f"{type(collector).__name__} has no '_carrier': checkpoint/resume needs torchrl 0.15")
    return carrier


def restore_carrier(collector: Any, saved: Any) -> None:
    """Puts a saved carrier (:func:`collector_carrier`) back, each entry on the device of the live entry it replaces.

    The collector keeps some of its own entries on another device than the env's (``("collector", "traj_ids")``
    stays on the CPU while a CUDA env's entries are on the GPU), and stacks every step into a rollout buffer laid out
    the same way; moving the whole saved carrier to the env's device would break that stack.
    """
    live = collector_carrier(collector)
    keys = set(live.keys(include_nested=True, leaves_only=True))
    for key, value in saved.items(include_nested=True, leaves_only=True):
        device = live.get(key).device if key in keys else live.device
        live.set(key, value.to(device) if device is not None else value)


def restore_generator(generator: torch.Generator, state: torch.Tensor) -> None:
    """Sets a generator to a saved state; a state saved on another device type (a CUDA Philox state loaded into a
    CPU Mersenne-Twister generator, or back) cannot be set, so the generator is seeded from it instead: a checkpoint
    moved across devices continues with the same sampling distribution, not the same draws."""
    try:
        generator.set_state(state)
    except RuntimeError:
        digest = hashlib.sha256(state.cpu().numpy().tobytes()).digest()
        generator.manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
