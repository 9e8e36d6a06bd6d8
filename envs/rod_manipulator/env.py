"""RodManipulatorEnv: the batched TorchRL face of the RodManipulator Newton simulator.

The simulator state stays in Warp arrays on the env's device; this class reads them and writes the action targets
through zero-copy :class:`~cgraph_envs.warp_torch.WarpTorchBridge` views, so a step moves no data between host and
device. The MDP (action mapping, reward, success, goal sampling) is :mod:`cgraph_envs.rod_manipulator.mdp`; the
episode bookkeeping (goal, action counter) is held here as ``[num_envs]`` tensors and updated with masks, never with
Python loops over environments.

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = RodManipulatorEnv(2, seed=0)
    >>> check_env_specs(env)
    >>> env.reset()["observation"].shape
    torch.Size([2, 23])
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded

from ..torchrl_base import BatchedWarpEnv
from ..warp_torch import WarpTorchBridge, import_warp, warp_stream
from .mdp import (
    ACTION_DIM,
    GOAL_RANGE,
    OBSERVATION_DIM,
    XY_SCALE,
    Z_SCALE,
    action_to_target,
    compute_reward,
    compute_success,
    sample_goal,
)

__all__ = ["DIVERGED_POLICIES", "NUM_NODES", "PIN_GOAL_KEY", "RodManipulatorEnv", "START_STATES"]

NUM_NODES = 5
"""Contact-configuration nodes: 0 none / other, 1-4 the two-finger grasps (docs/envs/rod_manipulator.md)."""
PIN_GOAL_KEY = "pinned_goal"
"""Reset entry that pins the goal [deg] of the environments being reset (NaN = sample)."""
DIVERGED_POLICIES: tuple[str, ...] = ("reset", "raise")
"""What a step does when the simulation of some environments diverges."""
START_STATES: tuple[str, ...] = ("rest", "grasped")
"""Where an episode starts: the settled rest state (the paper's task), or the fingers already holding the bar."""


class RodManipulatorEnv(BatchedWarpEnv):
    """Batched RodManipulator (the authors' BarManipulator) as a TorchRL environment.

    Two soft fingers above a 80 x 20 x 20 mm bar on the floor; the goal is a cumulative bar rotation about z. One action
    per environment sets the targets of the four imposed frame orientations and of the shared base height; the
    simulator reaches them linearly over 10 substeps of 0.01 s. Outputs per step (all ``[num_envs, ...]``):
    ``observation`` [23] (effector points and bar centre scaled, tot_ang and goal in degrees), ``reward`` [1],
    ``done``/``terminated``/``truncated`` [1] (terminated on success, truncated after ``max_episode_steps`` actions or
    on a diverged, reset world), ``success`` [1], ``contact`` (the contact-configuration node 0-4 from the simulated
    finger-bar contacts), ``bar_angle`` [1] (tot_ang [deg]), ``goal`` [1] [deg] and ``diverged`` [1].

    ``reset`` honours a ``"_reset"`` mask [num_envs, 1] (the other environments are left bitwise untouched) and an
    optional ``"pinned_goal"`` entry [num_envs] (or [num_envs, 1]) in degrees, NaN meaning "sample" (not ``"goal"``:
    a collector passes the last step's outputs, ``"goal"`` among them, to the reset of a finished episode). Every
    episode starts from the same settled physical state; only the goal varies (integers in [1, 359] by default).
    :meth:`pin_goals` sets the goal of every later reset (within ``GOAL_RANGE``, [1, 359] degrees).

    Args:
        num_envs: Number of environments simulated together (the batch size).

    Keyword Args:
        device: Torch device of the tensors and of the simulator ("cpu", "cuda:0").
        max_episode_steps: Actions per episode before ``truncated``.
        params: Simulator parameters (``RodManipulatorParams``); the defaults are the authors' scene.
        seed: Seed of the env's own generator; ``None`` draws one from the OS.
        blocks: The batch is this many equal blocks of environments that draw the same goals at every reset; block
            0 draws what an env of ``num_envs / blocks`` draws with the same seed.
        on_diverged: "reset" (default): an environment whose simulation diverges (non-finite or runaway state) is
            reset inside the step and returned, reset, with ``truncated`` and ``diverged`` set, so no NaN reaches the
            outputs (this draws goals every step, so its random stream differs from "raise"); "raise": the step raises
            ``RuntimeError`` naming the environments (reset them to go on).
        capture: Replay each action's substeps as a CUDA graph (``None``: on CUDA devices; never on the CPU).
        distance_term: Whether the reward has the authors' code's distance term reward_dist / 4 (``False``: the reward
            is 3 reward_ang alone; :func:`~cgraph_envs.rod_manipulator.mdp.compute_reward`).
        clip_angle_reward: Whether reward_ang is clipped at -1, the untouched bar's value (not the authors' code's).
        start: "rest" (default, the paper's task): every episode starts from the settled rest state; "grasped": from
            the state the checks' squeeze grasp (``experts.SQUEEZE_GRASP``, 8 actions played once at construction)
            leaves, both fingers pressing the bar's side faces, tot_ang counted from there (not the paper's task).

    Raises:
        ValueError: A bad argument (non-positive sizes, unknown policy).

    Host syncs (two flags a step, a copy per reset on CUDA): docs/envs/rod_manipulator.md#state-checkpoints-determinism.
    """

    EPISODE_KEYS = ("goal", "steps")
    GOAL_KEY = "goal"
    GOAL_RANGE = tuple(float(bound) for bound in GOAL_RANGE)
    GOAL_UNIT = "deg"
    RENDER_SIZE = (480, 360)

    def __init__(
        self,
        num_envs: int = 1,
        *,
        device: str | torch.device = "cpu",
        max_episode_steps: int = 30,
        params: Any = None,
        seed: int | None = None,
        on_diverged: Literal["reset", "raise"] = "reset",
        capture: bool | None = None,
        distance_term: bool = True,
        clip_angle_reward: bool = False,
        start: Literal["rest", "grasped"] = "rest",
        blocks: int = 1,
    ) -> None:
        self._check_choice("on_diverged", on_diverged, DIVERGED_POLICIES)
        self._check_choice("start", start, START_STATES)
        super().__init__(num_envs, device=device, max_episode_steps=max_episode_steps, blocks=blocks)
        device = self.device
        self.on_diverged = on_diverged
        self.distance_term = bool(distance_term)
        self.clip_angle_reward = bool(clip_angle_reward)

        import_warp()  # here, before the simulator module initialises Warp, so that `import cgraph_envs` stays cheap
        from .sim import RodManipulatorSim

        with warp_stream(device):
            self.sim = RodManipulatorSim(num_envs, device=str(device), params=params, capture=capture)
        self._warp = WarpTorchBridge(self.sim, device)
        self._goal = torch.ones(num_envs, device=device)
        self._make_specs()
        self._set_seed(seed)
        self._start_state = self._grasped_state() if start == "grasped" else None
        self.reset_tensors()

    # ----------------------------------------------------------------------------------------------- specs, seeding
    def _make_specs(self) -> None:
        n, device = self.num_envs, self.device
        flag = Categorical(2, (n, 1), dtype=torch.bool, device=device)
        self.observation_spec = Composite(
            observation=Unbounded((n, OBSERVATION_DIM), dtype=torch.float32, device=device),
            contact=Categorical(NUM_NODES, (n,), dtype=torch.int64, device=device),
            bar_angle=Unbounded((n, 1), dtype=torch.float32, device=device),
            goal=Unbounded((n, 1), dtype=torch.float32, device=device),
            success=flag.clone(),
            diverged=flag.clone(),
            shape=(n,), device=device,
        )
        self._make_control_specs(ACTION_DIM)

    # -------------------------------------------------------------------------------------------- tensor interface
    def reset_tensors(self, mask: torch.Tensor | None = None, *,
                      goal: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Reset the masked environments and return the outputs of all of them, without a TensorDict.

        This is what :meth:`reset` does; the single-env Gymnasium face and the benchmark call it directly.

        Args:
            mask: Which environments to reset, bool [num_envs] (or [num_envs, 1]); ``None`` resets all.

        Keyword Args:
            goal: Optional goals [deg], [num_envs] (or [num_envs, 1], or one value), NaN = sample.

        Returns:
            The output entries (``observation``, ``contact``, ... and the done flags, all False).

        Raises:
            ValueError: A goal of the wrong size, infinite, or 0 (reward_ang divides by the goal).
        """
        mask = self._as_mask(mask)
        if goal is not None:
            goal = self._check_goal(goal)
        self._reset_masked(mask, goal)
        return self._outputs(diverged=torch.zeros(self.num_envs, dtype=torch.bool, device=self.device),
                             after_step=False)

    def step_tensors(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Advance every environment by one action and return the outputs, without a TensorDict.

        This is what :meth:`step` does. A wrongly shaped or a NaN/inf action raises before anything changes.

        Args:
            action: Actions in [-1, 1] (clipped), shape [num_envs, 9].

        Returns:
            The output entries, including ``reward`` and the done flags.

        Raises:
            ValueError: The action's shape is not [num_envs, 9], or some entry is NaN or infinite (the message names
                the environments); the state is unchanged.
            RuntimeError: With ``on_diverged="raise"``, the simulation of some environments diverged.
        """
        target = action_to_target(action.to(self.device), num_envs=self.num_envs)
        with self._warp.stream():
            self.sim.step(self._warp.to_warp(target))
        self._steps += 1
        diverged = (self._warp.view("diverged") != 0).clone()
        if self.on_diverged == "raise":
            if bool(diverged.any()):
                bad = torch.nonzero(diverged).flatten().tolist()
                raise RuntimeError(f"the simulation of environment(s) {bad} diverged (non-finite or runaway state); "
                                   "reset them (\"_reset\" mask) to go on")
        else:
            # a masked reset (a no-op where nothing diverged) instead of a host read of the flags
            self._reset_masked(diverged, None)
        return self._outputs(diverged=diverged, after_step=True)

    # ------------------------------------------------------------------------------------------------- internals
    def _reset_keywords(self, tensordict: TensorDictBase) -> dict[str, Any]:
        """The pinned goal (``PIN_GOAL_KEY``) that a reset tensordict may carry."""
        return {"goal": tensordict.get(PIN_GOAL_KEY, None)}

    def _check_goal(self, goal: torch.Tensor) -> torch.Tensor:
        goal = torch.as_tensor(goal, dtype=torch.float32, device=self.device).reshape(-1)
        if goal.numel() not in (1, self.num_envs):
            raise ValueError(f"goal has {goal.numel()} values, expected 1 or num_envs={self.num_envs}")
        goal = goal.expand(self.num_envs)
        pinned = ~torch.isnan(goal)
        if bool((pinned & (torch.isinf(goal) | (goal == 0.0))).any()):
            raise ValueError(f"goal must be finite and non-zero degrees (NaN means 'sample'), got {goal.tolist()}")
        return goal

    def _reset_masked(self, mask: torch.Tensor, goal: torch.Tensor | None) -> None:
        """Restore the settled state where ``mask`` is True, with a fresh goal; the other envs keep every bit."""
        sampled = sample_goal(self._generator, self.num_envs, device=self.device, blocks=self.blocks)
        goal = self._goal_with_pins(goal)
        if goal is not None:
            sampled = torch.where(torch.isnan(goal), sampled, goal)
        with self._warp.stream():
            if self._start_state is None:
                self.sim.reset(self._warp.mask(mask))
            else:
                self.sim.restore_state(self._start_state, self._warp.mask(mask))
        self._goal = torch.where(mask, sampled, self._goal)
        self._steps = torch.where(mask, 0, self._steps)

    def _grasped_state(self):
        """The simulator state after the squeeze grasp, played from rest in every world (they are identical). It
        drives the simulator directly, not through ``step_tensors``, whose divergence check draws goals."""
        from .experts import SQUEEZE_GRASP

        with self._warp.stream():
            self.sim.reset()
            for action in SQUEEZE_GRASP:
                action = torch.tensor(action, dtype=torch.float32, device=self.device).expand(self.num_envs, -1)
                self.sim.step(self._warp.to_warp(action_to_target(action, num_envs=self.num_envs)))
            self.sim.bar_angle.zero_()  # the goal is a turn from the grasped pose
            return self.sim.save_state()

    def _observation(self) -> torch.Tensor:
        observation = torch.empty(self.num_envs, OBSERVATION_DIM, dtype=torch.float32, device=self.device)
        with self._warp.stream():
            self.sim.write_observation(self._warp.to_warp(self._goal), self._warp.to_warp(observation),
                                       xy_scale=XY_SCALE, z_scale=Z_SCALE)
        return observation

    def _outputs(self, *, diverged: torch.Tensor, after_step: bool) -> dict[str, torch.Tensor]:
        """Assemble the output entries from the simulator views; every entry is a fresh tensor, not a view.

        After a step: ``terminated`` on success, ``truncated`` once ``max_episode_steps`` actions are done (both may
        hold at once) or where a diverged simulation is reset, and the ``reward``. After a reset the done flags are
        all False, as TorchRL requires.
        """
        bar_angle = self._warp.view("bar_angle").to(torch.float32)
        diverged = diverged.reshape(self.num_envs, 1)
        success = compute_success(bar_angle, self._goal).unsqueeze(-1) & ~diverged
        out = {
            "observation": self._observation(),
            "contact": self._warp.view("contact").to(torch.int64),
            "bar_angle": bar_angle.unsqueeze(-1),
            "goal": self._goal.unsqueeze(-1).clone(),
            "success": success,
            "diverged": diverged.clone(),
        }
        if after_step:
            reward = compute_reward(bar_angle, self._goal, self._warp.view("sensor_distance").reshape(self.num_envs, 2),
                                    distance_term=self.distance_term, clip_angle_reward=self.clip_angle_reward)
            out["reward"] = reward.unsqueeze(-1)
            out["terminated"] = success.clone()
            out["truncated"] = (self._steps >= self.max_episode_steps).unsqueeze(-1) | diverged
        else:
            out["terminated"] = out["truncated"] = torch.zeros_like(diverged)
        out["done"] = out["terminated"] | out["truncated"]
        return out

    # ------------------------------------------------------------------------------------------ state and render
    def _save_sim(self) -> Any:
        with self._warp.stream():
            return self.sim.save_state()

    def _restore_sim(self, state: Any, mask: torch.Tensor | None) -> None:
        """Without a mask the restore is exact (the continuation matches the saved run bit for bit); with one the
        restored environments' contacts start cold (Newton's contact buffer is shared by all worlds)."""
        with self._warp.stream():
            self.sim.restore_state(state, None if mask is None else self._warp.mask(self._as_mask(mask)))

    def _render_frame(self, env_index: int, width: int, height: int) -> np.ndarray:
        """See :func:`~cgraph_envs.rod_manipulator.render.render_frame`."""
        from .render import render_frame

        centroids = self.sim.contact_centroid.numpy()[env_index]
        touching = bool(self._warp.view("contact")[env_index] > 0)
        return render_frame(self.sim.body_poses()[env_index], self.sim.scene_geometry(),
                            goal=float(self._goal[env_index]), contacts=centroids if touching else None, width=width,
                            height=height)
