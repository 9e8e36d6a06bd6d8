"""CartStemContactEnv: the batched TorchRL face of the CartStemContact Warp simulator (a
:class:`~cgraph_envs.torchrl_base.BatchedWarpEnv`).

Commands reach the simulator through zero-copy :class:`~cgraph_envs.warp_torch.WarpTorchBridge` views, so a step
moves no data between host and device. The MDP (reset distribution, action scaling, observation, reward,
termination, the rule label) is :mod:`cgraph_envs.cart_stem_contact.mdp`; the episode bookkeeping is the goal, M and
the action counter.

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> check_env_specs(CartStemContactEnv(4, seed=0))
    >>> out = CartStemContactEnv(4, seed=0).reset()
    >>> out["observation"].shape, out["config_rule"].shape
    (torch.Size([4, 8]), torch.Size([4]))
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded

from ..torchrl_base import BatchedWarpEnv
from ..warp_torch import WarpTorchBridge, import_warp
from . import mdp
from .render import render_frame

__all__ = ["CartStemContactEnv", "NONFINITE_POLICIES"]

NONFINITE_POLICIES: tuple[str, ...] = ("raise", "reset")
"""What a step does when the simulation of some environments turns non-finite."""


class CartStemContactEnv(BatchedWarpEnv):
    """Batched CartStemContact as a TorchRL environment (docs/envs/cart_stem_contact.md).

    One action per environment is a cart target divided by the episode's ``max_move`` M; it drives the simulator
    for 30 substeps of 0.01 s. Outputs per step (all ``[num_envs, ...]``): ``observation`` [8] (cm), ``reward`` [1],
    ``done``/``terminated``/``truncated`` [1] (terminated on success, truncated after ``max_episode_steps``
    actions), ``contact`` (simulated contact label: 0 left, 1 none, 2 right), ``config_rule`` (the paper's geometric
    label), ``tip`` [2] (x, z in cm), ``success`` [1], ``max_move`` [1] (cm), and with ``linearisation=True``
    ``tip_sensitivity`` [1] (d x_tip / d x_cart with the active contacts kept).

    ``reset`` honours a ``"_reset"`` mask [num_envs, 1] (the other environments are left bitwise untouched) and
    optional pinning entries ``x_left``, ``x_right``, ``x_cart``, ``x_goal`` [num_envs] in cm, NaN meaning "sample".
    :meth:`pin_goals` sets the goal x of every later reset (within ``GOAL_RANGE``, [-6, 6] cm), the rest of the scene
    drawn as usual.

    Args:
        num_envs: Number of environments simulated together (the batch size).

    Keyword Args:
        device: Torch device of the tensors and of the Warp simulator ("cpu", "cuda:0").
        reset_mode: "fixed" (default: start clamped to [x_left + 3, x_right - 3], no goal lag) or "sofagym2022"
            (the authors' code's sign-flip clamp and goal-lag bug, docs/envs/cart_stem_contact.md#reset-distribution).
        max_episode_steps: Actions per episode before ``truncated``.
        linearisation: Also output ``tip_sensitivity`` after every reset and step (for the QP internal agent).
        params: Simulator parameters (``CartStemContactParams``); the defaults are the paper's V2 scene.
        seed: Seed of the env's own generator; ``None`` draws one from the OS.
        blocks: The batch is this many equal blocks of environments that draw the same scenes (obstacles, start,
            goal) at every reset; block 0 draws what an env of ``num_envs / blocks`` draws with the same seed.
        on_nonfinite: "raise" (default): a step that leaves some simulation non-finite raises ``RuntimeError``
            naming the environments (reset them to go on). "reset": those environments are reset inside the step,
            returned with ``truncated`` and a ``nonfinite`` [num_envs, 1] flag, so no NaN ever reaches the output
            (this draws a reset sample every step, so its random stream differs from "raise").

    Raises:
        ValueError: A bad argument (non-positive sizes, unknown mode or policy).

    Host syncs (two flags a step, a copy per reset on CUDA): docs/envs/cart_stem_contact.md#simulator-state.
    """

    EPISODE_KEYS = ("x_goal", "max_move", "steps", "lagged_goal_x")
    GOAL_KEY = "x_goal"
    GOAL_RANGE = mdp.GOAL_RANGE
    GOAL_UNIT = "cm"

    def __init__(
        self,
        num_envs: int = 1,
        *,
        device: str | torch.device = "cpu",
        reset_mode: mdp.ResetMode = "fixed",
        max_episode_steps: int = 30,
        linearisation: bool = False,
        params: Any = None,
        seed: int | None = None,
        on_nonfinite: Literal["raise", "reset"] = "raise",
        blocks: int = 1,
    ) -> None:
        self._check_choice("reset_mode", reset_mode, mdp.RESET_MODES)
        self._check_choice("on_nonfinite", on_nonfinite, NONFINITE_POLICIES)
        super().__init__(num_envs, device=device, max_episode_steps=max_episode_steps, blocks=blocks)
        device = self.device
        self.reset_mode = reset_mode
        self.linearisation = linearisation
        self.on_nonfinite = on_nonfinite

        import_warp()  # here, before the simulator module initialises Warp, so that `import cgraph_envs` stays cheap
        from .sim import CartStemContactSim

        self.sim = CartStemContactSim(num_envs, device=str(device), params=params)
        self._warp = WarpTorchBridge(self.sim, device)
        self._x_goal = torch.zeros(num_envs, device=device)
        self._max_move = torch.ones(num_envs, device=device)
        self._lagged_goal_x = torch.full((num_envs,), mdp.FIRST_LAGGED_GOAL_X, device=device)
        self._make_specs()
        self._set_seed(seed)
        self.reset_tensors()

    # ----------------------------------------------------------------------------------------------- specs, seeding
    def _make_specs(self) -> None:
        n, device = self.num_envs, self.device
        observations = {
            "observation": Unbounded((n, 8), dtype=torch.float32, device=device),
            "contact": Categorical(3, (n,), dtype=torch.int64, device=device),
            "config_rule": Categorical(3, (n,), dtype=torch.int64, device=device),
            "tip": Unbounded((n, 2), dtype=torch.float32, device=device),
            "success": Categorical(2, (n, 1), dtype=torch.bool, device=device),
            "max_move": Unbounded((n, 1), dtype=torch.float32, device=device),
        }
        if self.linearisation:
            observations["tip_sensitivity"] = Unbounded((n, 1), dtype=torch.float32, device=device)
        if self.on_nonfinite == "reset":
            observations["nonfinite"] = Categorical(2, (n, 1), dtype=torch.bool, device=device)
        self.observation_spec = Composite(observations, shape=(n,), device=device)
        self._make_control_specs(1)

    def _set_seed(self, seed: int | None) -> None:
        """Reseed the env's generator and restart the goal-lag chain, so a seed fixes the whole episode sequence."""
        super()._set_seed(seed)
        self._lagged_goal_x.fill_(mdp.FIRST_LAGGED_GOAL_X)

    # -------------------------------------------------------------------------------------------- tensor interface
    def reset_tensors(
        self, mask: torch.Tensor | None = None, *, pins: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """Reset the masked environments and return the outputs of all of them, without a TensorDict.

        This is what :meth:`reset` does; the single-env Gymnasium face and the benchmark call it directly.

        Args:
            mask: Which environments to reset, bool [num_envs] (or [num_envs, 1]); ``None`` resets all.

        Keyword Args:
            pins: Optional ``{name: [num_envs] tensor}`` for names in ``PIN_KEYS`` [cm], NaN = sample.

        Returns:
            The output entries (``observation``, ``contact``, ... and the done flags, all False where reset).
        """
        mask = self._as_mask(mask)
        if pins:
            pins = {key: torch.as_tensor(value, device=self.device) for key, value in pins.items()}
        self._reset_masked(mask, pins)
        nonfinite = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        return self._outputs(nonfinite=nonfinite, after_step=False)

    def step_tensors(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Advance every environment by one action and return the outputs, without a TensorDict.

        This is what :meth:`step` does. A NaN/inf action raises before anything changes. The action is cast to
        float32 (the simulator's dtype: a float64 or integer action steps as its float32 rounding) and moved to the
        env's device, as RodManipulator does.

        Args:
            action: Actions in [-1, 1] (clipped), shape [num_envs, 1], any real dtype, on any device.

        Returns:
            The output entries, including ``reward`` and the done flags.

        Raises:
            ValueError: The action is not of shape [num_envs, 1], or some action is NaN or infinite (the message names
                the environments); the state is unchanged.
            RuntimeError: With ``on_nonfinite="raise"``, the simulation of some environments became non-finite.
        """
        if tuple(action.shape) not in ((self.num_envs, 1), (self.num_envs,)):
            raise ValueError(f"'action' must have shape [{self.num_envs}, 1] (num_envs, cart target), got "
                             f"{list(action.shape)}")
        action = action.to(self.device, torch.float32)
        command = mdp.action_to_command(action, self._max_move)
        with self._warp.stream():
            self.sim.step(self._warp.to_warp(command, "base_x"))
        self._steps += 1
        nonfinite = self._warp.view("nonfinite").reshape(self.num_envs) != 0
        if self.on_nonfinite == "raise":
            if bool(nonfinite.any()):
                bad = torch.nonzero(nonfinite).flatten().tolist()
                raise RuntimeError(
                    f"the simulation of environment(s) {bad} became non-finite; reset them (\"_reset\" mask) to go on"
                )
        else:
            self._reset_masked(nonfinite, None)
        return self._outputs(nonfinite=nonfinite, after_step=True)

    # ------------------------------------------------------------------------------------------------- internals
    def _reset_keywords(self, tensordict: TensorDictBase) -> dict[str, Any]:
        """The pinned scene entries of ``PIN_KEYS`` that a reset tensordict carries."""
        return {"pins": {key: tensordict.get(key) for key in mdp.PIN_KEYS if key in tensordict.keys()} or None}

    def _reset_masked(self, mask: torch.Tensor, pins: dict[str, torch.Tensor] | None) -> None:
        """Sample a scene for every env, apply it where ``mask`` is True; the other envs keep every bit."""
        goal = self._goal_with_pins((pins or {}).get("x_goal"))
        if goal is not None:
            pins = {**(pins or {}), "x_goal": goal}
        sample = mdp.sample_reset(self._generator, self.num_envs, mode=self.reset_mode,
                                   lagged_goal_x=self._lagged_goal_x, pins=pins, blocks=self.blocks)
        if pins:
            crossed = mask & ~(sample.x_left < sample.x_right)
            if bool(crossed.any()):
                raise ValueError(f"reset needs x_left < x_right; pinned values break it for environment(s) "
                                 f"{torch.nonzero(crossed).flatten().tolist()}")
        obstacle_x = torch.stack([sample.x_left, sample.x_right], dim=-1)
        with self._warp.stream():
            self.sim.reset(self._warp.to_warp(sample.x_cart, "base_x"), self._warp.to_warp(obstacle_x, "obstacle_x"),
                           self._warp.mask(mask))
        self._x_goal = torch.where(mask, sample.x_goal, self._x_goal)
        self._max_move = torch.where(mask, sample.max_move, self._max_move)
        self._steps = torch.where(mask, 0, self._steps)
        self._lagged_goal_x = torch.where(mask, sample.sampled_goal_x, self._lagged_goal_x)

    def _outputs(self, *, nonfinite: torch.Tensor, after_step: bool) -> dict[str, torch.Tensor]:
        """Assemble the output entries from the simulator views; every entry is a fresh tensor, not a view.

        After a step: ``terminated`` on success, ``truncated`` once ``max_episode_steps`` actions are done (both may
        hold at once) or where a non-finite simulation was reset, and the ``reward``. After a reset the done flags
        are all False, as TorchRL requires.
        """
        if self.linearisation:
            with self._warp.stream():
                self.sim.compute_tip_sensitivity()
        nodes = self._warp.view("nodes").reshape(self.num_envs, -1, 2)
        obstacle_x = self._warp.view("obstacle_x").reshape(self.num_envs, 2)
        tip = nodes[:, -1].clone()
        observation = mdp.make_observation(self._warp.view("base_x").reshape(-1), tip[:, 0], obstacle_x, self._x_goal)
        out = {
            "observation": observation,
            "contact": self._warp.view("contact").reshape(-1).to(torch.int64),
            "config_rule": mdp.config_rule(observation, half_diagonal=self.sim.params.obstacle_half_diagonal),
            "tip": tip,
            "success": mdp.compute_success(tip[:, 0], self._x_goal).unsqueeze(-1),
            "max_move": self._max_move.unsqueeze(-1).clone(),
        }
        nonfinite = nonfinite.unsqueeze(-1)
        if after_step:
            out["terminated"] = out["success"] & ~nonfinite
            out["truncated"] = (self._steps >= self.max_episode_steps).unsqueeze(-1) | nonfinite
            out["reward"] = mdp.compute_reward(tip[:, 0], self._x_goal, self._max_move).unsqueeze(-1)
        else:
            out["terminated"] = out["truncated"] = torch.zeros_like(nonfinite)
        out["done"] = out["terminated"] | out["truncated"]
        if self.linearisation:
            out["tip_sensitivity"] = self._warp.view("tip_sensitivity").reshape(-1, 1).clone()
        if self.on_nonfinite == "reset":
            out["nonfinite"] = nonfinite
        return out

    # ------------------------------------------------------------------------------------------ state and render
    def _save_sim(self) -> Any:
        return self.sim.save_state()

    def _restore_sim(self, state: Any, mask: torch.Tensor | None) -> None:
        with self._warp.stream():
            self.sim.restore_state(state, self._warp.mask(self._as_mask(mask)))

    def beam_nodes(self) -> torch.Tensor:
        """Beam centreline of every environment, (x, z) in cm from the base (row 0) to the tip: a copy, [N, K, 2]."""
        return self._warp.view("nodes").reshape(self.num_envs, -1, 2).clone()

    def _render_frame(self, env_index: int, width: int, height: int) -> np.ndarray:
        """See :func:`~cgraph_envs.cart_stem_contact.render.render_frame`; the touched obstacle's inner corner (from
        the simulated ``contact`` label) is drawn as the contact point."""
        nodes = self._warp.view("nodes").reshape(self.num_envs, -1, 2)[env_index].cpu().numpy().copy()
        obstacle_x = self._warp.view("obstacle_x").reshape(self.num_envs, 2)[env_index].cpu().numpy()
        contact = int(self._warp.view("contact").reshape(-1)[env_index])
        contacts = None
        if contact in (0, 2):
            side = 1.0 if contact == 0 else -1.0
            contacts = np.array([[obstacle_x[contact // 2] + side * mdp.OBSTACLE_HALF_DIAGONAL, mdp.OBSTACLE_Z]])
        return render_frame(nodes, obstacle_x, float(self._x_goal[env_index]), contacts=contacts, width=width,
                            height=height)
