"""RodManipulatorGymEnv: the single-environment Gymnasium face of RodManipulator (numpy in, numpy out).

It drives a one-environment :class:`~cgraph_envs.rod_manipulator.env.RodManipulatorEnv` on the CPU through its
tensor interface (``reset_tensors`` / ``step_tensors``, no TensorDict), so both faces run the same simulator and the
same task code and cannot drift apart; this file only converts to numpy and builds ``info``. SB3, CleanRL and
Gymnasium's ``check_env`` use it as is.

Example:
    >>> import gymnasium as gym
    >>> import cgraph_envs
    >>> env = gym.make("cgraph/RodManipulator-v0")  # doctest: +SKIP
    >>> observation, info = env.reset(seed=0, options={"goal": 90.0})  # doctest: +SKIP
    >>> observation.shape, float(observation[22]), info["contact"]  # doctest: +SKIP
    ((23,), 90.0, 0)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from .env import RodManipulatorEnv
from .task import ACTION_DIM, OBSERVATION_DIM

__all__ = ["RodManipulatorGymEnv"]

_OBSERVATION_BOUND = 1.0e5
"""Finite Box bounds (Gymnasium warns on infinite ones): positions are O(1) after scaling, tot_ang a few hundred
degrees; 1e5 holds anything a non-diverged episode can reach."""


class RodManipulatorGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """RodManipulator for one environment with the Gymnasium API.

    Observation: float32 (23,): the three effector points of each finger and the bar centre as (x / 100, y / 100,
    z / 150) [mm], then tot_ang and the goal [deg]. Action: float32 (9,) in [-1, 1] (clipped; NaN/inf raises
    ``ValueError`` and changes nothing): finger f's tip roll, tip pitch, mid roll, mid pitch at 4 f + 0..3 (45 degrees
    per unit, the tip's added to the mid's) and the shared base height (+1 = 40 mm down).
    ``terminated`` on success (|goal - round(tot_ang, 1)| < 5 degrees), ``truncated`` after ``max_episode_steps``
    actions. ``info`` always holds ``contact`` (the contact-configuration node 0-4), ``bar_angle`` (tot_ang [deg]),
    ``goal`` [deg] and ``success``. A diverged simulation raises ``RuntimeError`` (reset to go on).

    Keyword Args:
        render_mode: None or "rgb_array" (``render()`` returns an RGB uint8 frame).
        max_episode_steps: Actions per episode before ``truncated``.
        params: Simulator parameters (``RodManipulatorParams``).
        width: Rendered frame width [px].
        height: Rendered frame height [px].
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        render_mode: str | None = None,
        max_episode_steps: int = 30,
        params: Any = None,
        width: int = 480,
        height: int = 360,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._width, self._height = width, height
        self._batch = RodManipulatorEnv(1, device="cpu", max_episode_steps=max_episode_steps, params=params,
                                        on_diverged="raise")
        self.observation_space = gym.spaces.Box(-_OBSERVATION_BOUND, _OBSERVATION_BOUND, shape=(OBSERVATION_DIM,),
                                                dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    @property
    def batched_env(self) -> RodManipulatorEnv:
        """The one-environment TorchRL env underneath (its ``sim``, ``save_state``, ``restore_state``)."""
        return self._batch

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options={"goal": degrees}`` pins the goal (else an integer in [1, 359] is drawn).

        Raises:
            ValueError: An unknown option, or a goal that is not one finite, non-zero number.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._batch.set_seed(seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"goal"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; the only option is 'goal' (degrees)")
        goal = options.get("goal")
        if goal is not None:
            goal = np.asarray(goal, dtype=np.float32).reshape(-1)
            if goal.size != 1 or not np.isfinite(goal).all():
                raise ValueError(f"reset option 'goal' must be one finite number (degrees), got {options['goal']!r}")
            goal = torch.from_numpy(goal)
        out = self._batch.reset_tensors(goal=goal)
        return out["observation"][0].numpy(), self._info(out)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply one action (shape (9,)) for 10 substeps of 0.01 s.

        Raises:
            ValueError: The action does not hold 9 values, or is NaN or infinite (the state is left unchanged).
            RuntimeError: The simulation diverged.
        """
        action = np.asarray(action, dtype=np.float32)
        if action.size != ACTION_DIM:
            raise ValueError(f"action must hold {ACTION_DIM} values (shape ({ACTION_DIM},)), got shape {action.shape}")
        out = self._batch.step_tensors(torch.from_numpy(action.reshape(1, ACTION_DIM)))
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
    def _info(out: dict[str, torch.Tensor]) -> dict[str, Any]:
        return {
            "contact": int(out["contact"][0]),
            "bar_angle": float(out["bar_angle"][0, 0]),
            "goal": float(out["goal"][0, 0]),
            "success": bool(out["success"][0, 0]),
        }
