"""GymFace: what the single-environment Gymnasium faces of the batched envs share (numpy in, numpy out).

A face drives a one-environment batched env on the CPU through its tensor interface (``reset_tensors`` /
``step_tensors``, no TensorDict), so both faces run the same simulator and the same task code and cannot drift apart.
This base holds the conversions to numpy, the seeding and the rendering; a face adds its spaces, its reset options
(:meth:`GymFace._reset_batch`) and its ``info`` (:meth:`GymFace._info`).
"""

from __future__ import annotations

from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np
import torch

__all__ = ["GymFace"]

BatchT = TypeVar("BatchT")


class GymFace(gym.Env[np.ndarray, np.ndarray], Generic[BatchT]):
    """One environment of a batched env with the Gymnasium API.

    A subclass calls ``super().__init__`` first (it checks ``render_mode`` before the costly batched env is built),
    then sets ``self._batch`` (a one-environment batched env on the CPU), ``observation_space`` and ``action_space``
    (a flat Box), and names its action size in ``_action_values`` (for the message of a wrongly sized action).

    Keyword Args:
        render_mode: None or "rgb_array" (``render()`` returns an RGB uint8 frame).
        width: Rendered frame width [px].
        height: Rendered frame height [px].
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    _batch: BatchT
    _action_values: str

    def __init__(self, *, render_mode: str | None, width: int, height: int) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._width, self._height = width, height

    @property
    def batched_env(self) -> BatchT:
        """The one-environment TorchRL env underneath (its ``sim``, ``save_state``, ``restore_state``)."""
        return self._batch

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode (``seed`` reseeds the batched env); the class docstring lists the ``options``.

        Raises:
            ValueError: An unknown or bad option.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._batch.set_seed(seed)
        out = self._reset_batch(dict(options or {}))
        return out["observation"][0].numpy(), self._info(out)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one action (any array of ``action_space``'s size) for one step of the batched env.

        Raises:
            ValueError: The action does not hold as many values as ``action_space``, or is NaN or infinite (the state
                is left unchanged).
            RuntimeError: The batched env's step raised it (a diverged simulation).
        """
        action = np.asarray(action, dtype=np.float32)
        size = self.action_space.shape[0]
        if action.size != size:
            raise ValueError(f"action must hold {self._action_values}, got shape {action.shape}")
        out = self._batch.step_tensors(torch.from_numpy(action.reshape(1, size)))
        return (
            out["observation"][0].numpy(),
            float(out["reward"][0, 0]),
            bool(out["terminated"][0, 0]),
            bool(out["truncated"][0, 0]),
            self._info(out),
        )

    def render(self) -> np.ndarray | None:
        """RGB uint8 frame [height, width, 3] with ``render_mode="rgb_array"``, else None."""
        if self.render_mode is None:
            return None
        return self._batch.render(0, width=self._width, height=self._height)

    def _reset_batch(self, options: dict[str, Any]) -> dict[str, torch.Tensor]:
        """Check the reset ``options`` and reset the batched env with them; returns its outputs."""
        raise NotImplementedError

    def _info(self, out: dict[str, torch.Tensor]) -> dict[str, Any]:
        """The step's or reset's ``info`` from the batched env's outputs."""
        raise NotImplementedError
