"""BatchedWarpEnv: what the batched TorchRL faces of the Warp simulators share.

Both environments are ``batch_size=[num_envs]`` TorchRL envs over one batched simulator whose state stays in Warp
arrays, with a CPU reset generator (one seed, one set of episodes on every device), episode bookkeeping held as
``[num_envs]`` tensors, masked resets that leave the other environments bitwise untouched, and checkpoints of the
episodes in progress plus the generator. This base holds that part once; a subclass adds its simulator, its MDP
(``mdp.py``) and its outputs.

A subclass:

- calls ``super().__init__(num_envs, device=..., max_episode_steps=..., blocks=...)`` first, then builds its
  simulator and its bookkeeping tensors (``self._<name>`` for each name of :attr:`EPISODE_KEYS`), its specs (with
  :meth:`_make_control_specs` for the action, reward and done entries), then seeds and resets;
- implements ``reset_tensors(mask, **pins)`` and ``step_tensors(action)`` (the tensor interface the Gymnasium faces
  and the benchmarks call), :meth:`_reset_keywords` (the pins a reset tensordict carries), :meth:`_save_sim` /
  :meth:`_restore_sim`, and :meth:`_render_frame` (its picture; :attr:`RENDER_SIZE` the default size);
- for an env with a goal, names its bookkeeping entry (:attr:`GOAL_KEY`), the goals its reset draws
  (:attr:`GOAL_RANGE`, :attr:`GOAL_UNIT`), and gives its resets the goals of :meth:`_goal_with_pins` (those of
  :meth:`pin_goals` where the reset itself pins none).
"""

from __future__ import annotations

import secrets
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .warp_torch import check_positive_int

__all__ = ["BatchedWarpEnv"]


class BatchedWarpEnv(EnvBase):
    """A batched TorchRL env over one Warp simulator: sizes, device, seeding, masks, state and checkpoints.

    Args:
        num_envs: Number of environments simulated together (the batch size).

    Keyword Args:
        device: Torch device of the tensors and of the simulator ("cpu", "cuda:0"; "cuda" is the current card).
        max_episode_steps: Actions per episode before ``truncated``.
        blocks: The batch is this many equal blocks of environments that draw the same episodes.

    Raises:
        ValueError: A non-positive size, or ``blocks`` not dividing ``num_envs``.
    """

    batch_locked = True
    EPISODE_KEYS: tuple[str, ...] = ("steps",)
    """The episode bookkeeping, each a ``[num_envs]`` tensor held as ``self._<name>``, that :meth:`save_state`
    copies and :meth:`restore_state` brings back per environment."""
    RENDER_SIZE: tuple[int, int] = (480, 480)
    """The (width, height) [px] of a :meth:`render` picture by default."""
    GOAL_KEY: str | None = None
    """The :attr:`EPISODE_KEYS` entry that holds each episode's goal (None: the env has no goal to set)."""
    GOAL_RANGE: tuple[float, float] = (-float("inf"), float("inf"))
    """The closed interval the reset draws goals from: the goals :meth:`pin_goals` accepts, in :attr:`GOAL_UNIT`."""
    GOAL_UNIT: str = ""
    """The goal's unit (messages, figures)."""

    def __init__(self, num_envs: int, *, device: str | torch.device, max_episode_steps: int, blocks: int) -> None:
        check_positive_int("num_envs", num_envs)
        if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1 or num_envs % blocks:
            raise ValueError(f"blocks must be a positive int dividing num_envs={num_envs}, got {blocks!r}")
        check_positive_int("max_episode_steps", max_episode_steps)
        device = torch.device(device)
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.blocks = blocks
        self._generator = torch.Generator()  # on the CPU on every device: one seed, one set of episodes
        self._steps = torch.zeros(num_envs, dtype=torch.int64, device=device)
        self._goal_pins: torch.Tensor | None = None  # pin_goals': the goal of every later reset, NaN = draw

    # ----------------------------------------------------------------------------------------------- specs, seeding
    @staticmethod
    def _check_choice(name: str, value: Any, choices: tuple) -> None:
        """Raises ValueError naming the keyword ``name`` and its ``choices`` when ``value`` is not one of them."""
        if value not in choices:
            raise ValueError(f"{name} must be one of {choices}, got {value!r}")

    def _make_control_specs(self, action_dim: int) -> None:
        """The action ([-1, 1], ``[num_envs, action_dim]``), reward and done/terminated/truncated specs."""
        n, device = self.num_envs, self.device
        self.action_spec = Bounded(-1.0, 1.0, (n, action_dim), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32, device=device)
        flag = Categorical(2, (n, 1), dtype=torch.bool, device=device)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,),
                                   device=device)

    def _set_seed(self, seed: int | None) -> None:
        """Reseed the reset generator (``None``: a seed from the OS), so a seed fixes the whole episode sequence."""
        self._generator.manual_seed(secrets.randbits(63) if seed is None else int(seed))

    # -------------------------------------------------------------------------------------------- tensor interface
    def reset_tensors(self, mask: torch.Tensor | None = None, **pins: Any) -> dict[str, torch.Tensor]:
        """Reset the masked environments (``None``: all) and return the outputs of all of them."""
        raise NotImplementedError

    def step_tensors(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Advance every environment by one action and return the outputs."""
        raise NotImplementedError

    # ------------------------------------------------------------------------------------------------------ goals
    def pin_goals(self, goals: Any) -> None:
        """Gives every later reset of environment i the goal ``goals[i]`` (NaN: drawn as usual), until
        ``pin_goals(None)``: a trained agent played on goals of one's choice. The reset's draws are still taken, so
        the rest of each episode (e.g. the obstacles and the start) and the generator's stream are those of the
        unpinned env; a goal the reset itself pins (an entry of its tensordict) comes first. The pins are a setting,
        not episode state: :meth:`state_dict` leaves them out.

        Args:
            goals: One goal per environment ([num_envs]) or one for all, in :attr:`GOAL_UNIT`, within
                :attr:`GOAL_RANGE`; None removes the pins.

        Raises:
            ValueError: The env has no goal (:attr:`GOAL_KEY` None), the number of goals is neither 1 nor num_envs,
                or a goal lies outside :attr:`GOAL_RANGE` (the message names them and the range).
        """
        if self.GOAL_KEY is None:
            raise ValueError(f"{type(self).__name__} has no goal to pin")
        if goals is None:
            self._goal_pins = None
            return
        goals = torch.as_tensor(goals, dtype=torch.float32, device=self.device).reshape(-1)
        if goals.numel() not in (1, self.num_envs):
            raise ValueError(f"pin_goals got {goals.numel()} goals, expected 1 or num_envs={self.num_envs}")
        goals = goals.expand(self.num_envs).clone()
        low, high = self.GOAL_RANGE
        outside = ~torch.isnan(goals) & ((goals < low) | (goals > high))
        if bool(outside.any()):
            unit = f" {self.GOAL_UNIT}" if self.GOAL_UNIT else ""
            raise ValueError(f"goals {goals[outside].tolist()} lie outside [{low:g}, {high:g}]{unit}, the goals "
                             f"{type(self).__name__} draws")
        self._goal_pins = goals

    def _goal_with_pins(self, goal: torch.Tensor | None) -> torch.Tensor | None:
        """The goals of a reset: those the reset pins (``goal``, NaN = none), else :meth:`pin_goals`' (None: none
        pinned at all)."""
        if self._goal_pins is None:
            return goal
        if goal is None:
            return self._goal_pins
        goal = torch.as_tensor(goal, dtype=torch.float32, device=self.device).reshape(-1)  # [num_envs] or [1]
        return torch.where(torch.isnan(goal), self._goal_pins, goal)

    def episode_goals(self) -> torch.Tensor:
        """The goal of each environment's episode in progress, float [num_envs] (a copy), in :attr:`GOAL_UNIT`.

        Raises:
            ValueError: The env has no goal (:attr:`GOAL_KEY` None).
        """
        if self.GOAL_KEY is None:
            raise ValueError(f"{type(self).__name__} has no goal")
        return getattr(self, f"_{self.GOAL_KEY}").float().clone()

    # ---------------------------------------------------------------------------------------------- TorchRL hooks
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask, pins = None, {}
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            pins = self._reset_keywords(tensordict)
        return TensorDict(self.reset_tensors(mask, **pins), batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return TensorDict(self.step_tensors(tensordict.get("action")), batch_size=self.batch_size, device=self.device)

    def _reset_keywords(self, tensordict: TensorDictBase) -> dict[str, Any]:
        """The keywords of ``reset_tensors`` that a reset tensordict carries (pinned scene values); none here."""
        return {}

    # ------------------------------------------------------------------------------------------------------ masks
    def _full_mask(self) -> torch.Tensor:
        return torch.ones(self.num_envs, dtype=torch.bool, device=self.device)

    def _as_mask(self, mask: torch.Tensor | None) -> torch.Tensor:
        """A bool [num_envs] mask on the env's device from ``mask`` ([num_envs] or [num_envs, 1]; None: all)."""
        return self._full_mask() if mask is None else mask.reshape(self.num_envs).to(self.device, torch.bool)

    # ------------------------------------------------------------------------------------------------------ picture
    def render(self, env_index: int = 0, *, width: int | None = None, height: int | None = None) -> np.ndarray:
        """RGB picture of one environment, uint8 [height, width, 3] (drawn by the subclass's :meth:`_render_frame`).

        Args:
            env_index: Which environment to draw.

        Keyword Args:
            width: Image width [px] (None: ``RENDER_SIZE``'s).
            height: Image height [px] (None: ``RENDER_SIZE``'s).

        Raises:
            ValueError: ``env_index`` outside [0, num_envs).
        """
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index must be in [0, {self.num_envs}), got {env_index}")
        default_width, default_height = self.RENDER_SIZE
        return self._render_frame(env_index, default_width if width is None else width,
                                  default_height if height is None else height)

    def _render_frame(self, env_index: int, width: int, height: int) -> np.ndarray:
        """The picture of environment ``env_index`` (a valid index), uint8 [height, width, 3]."""
        raise NotImplementedError

    # ------------------------------------------------------------------------------------------------------ state
    def _save_sim(self) -> Any:
        """A snapshot of the simulator state of every environment."""
        raise NotImplementedError

    def _restore_sim(self, state: Any, mask: torch.Tensor | None) -> None:
        """Brings back a :meth:`_save_sim` snapshot for the masked environments (``None``: all of them)."""
        raise NotImplementedError

    def save_state(self) -> dict[str, Any]:
        """Snapshot of every environment: the simulator state plus the episode bookkeeping.

        Returns:
            ``{"sim": <the simulator's snapshot>, <name>: <copy> for each name of EPISODE_KEYS}``.
        """
        return {"sim": self._save_sim(), **{name: getattr(self, f"_{name}").clone() for name in self.EPISODE_KEYS}}

    def restore_state(self, state: dict[str, Any], *, mask: torch.Tensor | None = None) -> None:
        """Bring back a :meth:`save_state` snapshot for the masked environments (all if ``mask`` is None).

        Args:
            state: A snapshot of this env (same ``num_envs``).

        Keyword Args:
            mask: Which environments to restore, bool [num_envs]; the others keep every bit.
        """
        self._restore_sim(state["sim"], mask)
        mask = self._as_mask(mask)
        for name in self.EPISODE_KEYS:
            current = getattr(self, f"_{name}")
            setattr(self, f"_{name}", torch.where(mask, state[name].to(self.device), current))

    def state_dict(self) -> dict[str, Any]:
        """Everything a checkpoint needs to continue bit for bit: :meth:`save_state` plus the reset generator."""
        return {"episodes": self.save_state(), "generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Bring back a :meth:`state_dict` (the episodes in progress and the reset generator)."""
        self.restore_state(state["episodes"])
        self._generator.set_state(state["generator"].cpu())
