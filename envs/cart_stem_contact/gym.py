"""CartStemContactGymEnv: the single-environment Gymnasium face of CartStemContact (numpy in, numpy out).

It drives a one-environment :class:`~cgraph_envs.cart_stem_contact.env.CartStemContactEnv` on the CPU through its
tensor interface (``reset_tensors`` / ``step_tensors``, no TensorDict), so both faces run the same simulator and the
same task code and cannot drift apart; this file only converts to numpy and builds ``info``. SB3, CleanRL and
Gymnasium's ``check_env`` use it as is.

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

from .env import CartStemContactEnv
from .task import PIN_KEYS, ResetMode

__all__ = ["CartStemContactGymEnv"]

_POSITION_BOUND = 1000.0


class CartStemContactGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """CartStemContact for one environment with the Gymnasium API.

    Observation: float32 (8,) ``[x_cart, x_tip, x_left, x_right, 2, 1, 2, x_goal]`` in cm (Box bounds +-1000 cm).
    Action: float32 (1,) in [-1, 1], the cart target divided by ``max_move`` (clipped; NaN/inf raises
    ``ValueError`` and changes nothing).
    ``terminated`` on success (|x_tip - x_goal| < 0.15 cm), ``truncated`` after ``max_episode_steps`` actions.
    ``info`` always holds ``tip`` (x, z), ``nodes`` (K, 2) from base to tip, ``contact`` (simulated: 0 left, 1 none,
    2 right), ``config_rule`` (the paper's geometric label), ``max_move`` and ``success``.

    Keyword Args:
        render_mode: None or "rgb_array" (``render()`` returns an RGB uint8 frame).
        reset_mode: "fixed" (default) or "sofagym2022", as in :class:`CartStemContactEnv`.
        max_episode_steps: Actions per episode before ``truncated``.
        params: Simulator parameters (``CartStemContactParams``).
        width: Rendered frame width [px].
        height: Rendered frame height [px].
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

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
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._width, self._height = width, height
        self._batch = CartStemContactEnv(
            1, device="cpu", reset_mode=reset_mode, max_episode_steps=max_episode_steps, params=params
        )
        # Finite bounds (Gymnasium warns on infinite ones, and on equal ones for the constant entries 4-6):
        # +-1000 cm holds any scene the env can reach (cart within max_move ~ 7 cm, tip within 30 cm of it).
        self.observation_space = gym.spaces.Box(-_POSITION_BOUND, _POSITION_BOUND, shape=(8,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    @property
    def batched_env(self) -> CartStemContactEnv:
        """The one-environment TorchRL env underneath (its ``sim``, ``save_state``, ``restore_state``)."""
        return self._batch

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options`` may pin any of ``x_left``, ``x_right``, ``x_cart``, ``x_goal`` (cm).

        Raises:
            ValueError: An unknown option, a non-finite pin, or pins with ``x_left >= x_right``.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._batch.set_seed(seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(PIN_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; expected a subset of {list(PIN_KEYS)}")
        pins = {key: self._pin_tensor(key, value) for key, value in options.items() if value is not None}
        out = self._batch.reset_tensors(pins=pins or None)
        return out["observation"][0].numpy(), self._info(out)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one action (shape (1,) or a scalar) for 30 substeps of 0.01 s.

        Raises:
            ValueError: The action has more than one value, or is NaN or infinite (the state is left unchanged).
        """
        action = np.asarray(action, dtype=np.float32)
        if action.size != 1:
            raise ValueError(f"action must hold one value, got shape {action.shape}")
        out = self._batch.step_tensors(torch.from_numpy(action.reshape(1, 1)))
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
