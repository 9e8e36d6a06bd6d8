"""CartStemContactGymEnv: the single-environment Gymnasium face of CartStemContact (numpy in, numpy out).

A :class:`~cgraph_envs.gym_face.GymFace` over a one-environment :class:`CartStemContactEnv` (one simulator and task code
for both faces); this file sets the spaces, the reset options and ``info``. SB3, CleanRL and ``check_env`` use it as is.

Example:
    >>> import gymnasium as gym
    >>> import cgraph_envs
    >>> env = gym.make("cgraph/CartStemContact-v0")
    >>> observation, info = env.reset(seed=0, options={"x_goal": 1.0})
    >>> observation.shape, float(observation[7])
    ((8,), 1.0)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ..gym_face import GymFace
from .env import CartStemContactEnv
from .mdp import PIN_KEYS, ResetMode

__all__ = ["CartStemContactGymEnv"]

_POSITION_BOUND = 1000.0


class CartStemContactGymEnv(GymFace[CartStemContactEnv]):
    """CartStemContact for one environment with the Gymnasium API.

    Observation: float32 (8,) ``[x_cart, x_tip, x_left, x_right, 2, 1, 2, x_goal]`` in cm (Box bounds +-1000 cm).
    Action: float32 (1,) or a scalar in [-1, 1], the cart target divided by ``max_move`` (clipped; NaN/inf raises
    ``ValueError`` and changes nothing), applied for 30 substeps of 0.01 s.
    ``terminated`` on success (|x_tip - x_goal| < 0.15 cm), ``truncated`` after ``max_episode_steps`` actions.
    ``info`` always holds ``tip`` (x, z), ``nodes`` (K, 2) from base to tip, ``contact`` (simulated: 0 left, 1 none,
    2 right), ``config_rule`` (the paper's geometric label), ``max_move`` and ``success``.
    Reset ``options`` may pin any of ``x_left``, ``x_right``, ``x_cart``, ``x_goal`` (cm); an unknown option, a
    non-finite pin, or pins with ``x_left >= x_right`` raise ``ValueError``.

    Keyword Args:
        render_mode: None or "rgb_array" (``render()`` returns an RGB uint8 frame).
        reset_mode: "fixed" (default) or "sofagym2022", as in :class:`CartStemContactEnv`.
        max_episode_steps: Actions per episode before ``truncated``.
        params: Simulator parameters (``CartStemContactParams``).
        width: Rendered frame width [px].
        height: Rendered frame height [px].
    """

    _action_values = "one value"

    def __init__(
        self,
        *,
        render_mode: str | None = None,
        reset_mode: ResetMode = "fixed",
        max_episode_steps: int = 30,
        params: Any = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        super().__init__(render_mode=render_mode, width=width, height=height)
        self._batch = CartStemContactEnv(
            1, device="cpu", reset_mode=reset_mode, max_episode_steps=max_episode_steps, params=params
        )
        # Finite bounds (Gymnasium warns on infinite ones, and on equal ones for the constant entries 4-6):
        # +-1000 cm holds any scene the env can reach (cart within max_move ~ 7 cm, tip within 30 cm of it).
        self.observation_space = gym.spaces.Box(-_POSITION_BOUND, _POSITION_BOUND, shape=(8,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def _reset_batch(self, options: dict[str, Any]) -> dict[str, torch.Tensor]:
        unknown = sorted(set(options) - set(PIN_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; expected a subset of {list(PIN_KEYS)}")
        pins = {key: self._pin_tensor(key, value) for key, value in options.items() if value is not None}
        return self._batch.reset_tensors(pins=pins or None)

    @staticmethod
    def _pin_tensor(key: str, value: Any) -> torch.Tensor:
        pin = torch.as_tensor(np.asarray(value, dtype=np.float32).reshape(-1))
        if pin.numel() != 1 or not bool(torch.isfinite(pin).all()):
            raise ValueError(f"reset option {key!r} must be one finite number (cm), got {value!r}")
        return pin

    def _info(self, out: dict[str, torch.Tensor]) -> dict[str, Any]:
        return {
            "tip": out["tip"][0].numpy(),
            "nodes": self._batch.beam_nodes()[0].numpy(),
            "contact": int(out["contact"][0]),
            "config_rule": int(out["config_rule"][0]),
            "max_move": float(out["max_move"][0, 0]),
            "success": bool(out["success"][0, 0]),
        }
