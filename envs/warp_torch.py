"""Warp <-> torch glue shared by the batched environments.

Each simulator keeps its state in Warp arrays on the env's device; its env reads them through zero-copy
``wp.to_torch`` views and hands tensors to Warp through ``wp.from_torch``, so a step moves no data between host and
device. Warp is imported only when an env is built, never by this module, so that ``import cgraph_envs`` stays cheap.
"""

from __future__ import annotations

import contextlib
from typing import Any, TypeVar

import torch

__all__ = ["WarpTorchBridge", "check_positive_int", "import_warp", "sim_params", "warp_stream"]

ParamsT = TypeVar("ParamsT")


def check_positive_int(name: str, value: Any) -> None:
    """Raises ValueError naming the argument ``name`` when ``value`` is not a positive int (a bool is not one)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def sim_params(params: ParamsT | None, kind: type[ParamsT]) -> ParamsT:
    """A simulator's ``params`` argument: ``kind()`` when it is None, else ``params`` itself.

    Raises:
        TypeError: ``params`` is not a ``kind``.
    """
    if params is None:
        return kind()
    if not isinstance(params, kind):
        raise TypeError(f"params must be a {kind.__name__}, got {type(params).__name__}")
    return params


def import_warp() -> Any:
    """Import Warp with its banner off; call it before a simulator module initialises Warp (no banner per script)."""
    import warp as wp

    wp.config.quiet = True
    return wp


def warp_stream(device: torch.device) -> contextlib.AbstractContextManager:
    """Launch Warp work on torch's current stream, so tensors freed by torch are not reused too early (CPU: no-op)."""
    if device.type != "cuda":
        return contextlib.nullcontext()
    wp = import_warp()
    return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(device)))


class WarpTorchBridge:
    """The glue between one env's tensors and its simulator's Warp arrays.

    Args:
        sim: The simulator; its Warp arrays are read as attributes by name.
        device: The env's torch device (the simulator's device).
    """

    def __init__(self, sim: Any, device: torch.device) -> None:
        self.sim = sim
        self.device = device
        self._wp = import_warp()
        self._views: dict[str, tuple[Any, torch.Tensor]] = {}

    def view(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of the simulator array ``name`` (re-wrapped only if the sim replaced the array)."""
        array = getattr(self.sim, name)
        cached = self._views.get(name)
        if cached is None or cached[0] is not array:
            cached = (array, self._wp.to_torch(array, requires_grad=False))
            self._views[name] = cached
        return cached[1]

    def to_warp(self, tensor: torch.Tensor, like: str | None = None) -> Any:
        """Wrap ``tensor`` (made contiguous, on the env device) as a Warp array, without a copy where it already is.

        Its dtype is that of the simulator array ``like``, or float32 when ``like`` is None.
        """
        dtype = self._wp.float32 if like is None else getattr(self.sim, like).dtype
        return self._wp.from_torch(tensor.contiguous(), dtype=dtype)

    def mask(self, mask: torch.Tensor) -> Any:
        """A bool mask [num_envs] as the int32 Warp array the simulators' masked kernels take."""
        return self._wp.from_torch(mask.to(torch.int32).contiguous(), dtype=self._wp.int32)

    def stream(self) -> contextlib.AbstractContextManager:
        """:func:`warp_stream` on the env's device."""
        return warp_stream(self.device)
