"""BatchedWarpEnv: what the batched TorchRL faces of the Warp simulators share.

Both environments are ``batch_size=[num_envs]`` TorchRL envs over one batched simulator whose state stays in Warp
arrays, with a CPU reset generator (one seed, one set of episodes on every device), episode bookkeeping held as
``[num_envs]`` tensors, masked resets that leave the other environments bitwise untouched, and checkpoints of the
episodes in progress plus the generator. This base holds that part once; a subclass adds its simulator, its task and
its outputs.

A subclass:

- calls ``super().__init__(num_envs, device=..., max_episode_steps=..., blocks=...)`` first, then builds its
  simulator and its bookkeeping tensors (``self._<name>`` for each name of :attr:`EPISODE_KEYS`), its specs (with
  :meth:`_make_control_specs` for the action, reward and done entries), then seeds and resets;
- implements ``reset_tensors(mask, **pins)`` and ``step_tensors(action)`` (the tensor interface the Gymnasium faces
  and the benchmarks call), :meth:`_reset_keywords` (the pins a reset tensordict carries), :meth:`_save_sim` /
  :meth:`_restore_sim`, and :meth:`_render_frame` (its picture; :attr:`RENDER_SIZE` the default size).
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
