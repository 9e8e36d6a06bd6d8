"""RodManipulatorGymEnv: the single-environment Gymnasium face of RodManipulator (numpy in, numpy out).

A :class:`~cgraph_envs.gym_face.GymFace` over a one-environment :class:`RodManipulatorEnv` (one simulator and task code
for both faces); this file sets the spaces, the reset option and ``info``. SB3, CleanRL and ``check_env`` use it as is.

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

from ..gym_face import GymFace
from .env import RodManipulatorEnv
from .mdp import ACTION_DIM, OBSERVATION_DIM

__all__ = ["RodManipulatorGymEnv"]

_OBSERVATION_BOUND = 1.0e5
"""Finite Box bounds (Gymnasium warns on infinite ones): positions are O(1) after scaling, tot_ang a few hundred
degrees; 1e5 holds anything a non-diverged episode can reach."""


class RodManipulatorGymEnv(GymFace[RodManipulatorEnv]):
    """RodManipulator for one environment with the Gymnasium API.

    Observation: float32 (23,): the three effector points of each finger and the bar centre as (x / 100, y / 100,
    z / 150) [mm], then tot_ang and the goal [deg]. Action: float32 (9,) in [-1, 1] (clipped; NaN/inf raises
    ``ValueError`` and changes nothing), applied over 10 substeps of 0.01 s: finger f's tip roll, tip pitch, mid roll,
    mid pitch at 4 f + 0..3 (45 degrees per unit, the tip's added to the mid's) and the shared base height (+1 = 40 mm
    down). ``terminated`` on success (|goal - round(tot_ang, 1)| < 5 degrees), ``truncated`` after
    ``max_episode_steps`` actions. ``info`` always holds ``contact`` (the contact-configuration node 0-4),
    ``bar_angle`` (tot_ang [deg]), ``goal`` [deg] and ``success``. A diverged simulation raises ``RuntimeError``
    (reset to go on). Reset ``options={"goal": degrees}`` pins the goal (else an integer in [1, 359] is drawn); an
    unknown option, or a goal that is not one finite, non-zero number, raises ``ValueError``.

    Keyword Args:
        render_mode: None or "rgb_array" (``render()`` returns an RGB uint8 frame).
        max_episode_steps: Actions per episode before ``truncated``.
        params: Simulator parameters (``RodManipulatorParams``).
        width: Rendered frame width [px].
        height: Rendered frame height [px].
    """

    _action_values = f"{ACTION_DIM} values (shape ({ACTION_DIM},))"

    def __init__(
        self,
        *,
        render_mode: str | None = None,
        max_episode_steps: int = 30,
        params: Any = None,
        width: int = 480,
        height: int = 360,
    ) -> None:
        super().__init__(render_mode=render_mode, width=width, height=height)
        self._batch = RodManipulatorEnv(1, device="cpu", max_episode_steps=max_episode_steps, params=params,
                                        on_diverged="raise")
        self.observation_space = gym.spaces.Box(-_OBSERVATION_BOUND, _OBSERVATION_BOUND, shape=(OBSERVATION_DIM,),
                                                dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    def _reset_batch(self, options: dict[str, Any]) -> dict[str, torch.Tensor]:
        unknown = sorted(set(options) - {"goal"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; the only option is 'goal' (degrees)")
        goal = options.get("goal")
        if goal is not None:
            goal = np.asarray(goal, dtype=np.float32).reshape(-1)
            if goal.size != 1 or not np.isfinite(goal).all():
                raise ValueError(f"reset option 'goal' must be one finite number (degrees), got {options['goal']!r}")
            goal = torch.from_numpy(goal)
        return self._batch.reset_tensors(goal=goal)

    @staticmethod
    def _info(out: dict[str, torch.Tensor]) -> dict[str, Any]:
        return {
            "contact": int(out["contact"][0]),
            "bar_angle": float(out["bar_angle"][0, 0]),
            "goal": float(out["goal"][0, 0]),
            "success": bool(out["success"][0, 0]),
        }
