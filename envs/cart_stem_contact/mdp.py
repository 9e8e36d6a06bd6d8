"""CartStemContact MDP logic shared by the TorchRL and Gymnasium faces: pure torch, batched over environments.

The simulator knows only the beam and the obstacles. Everything that makes it a task lives here: the SofaGym reset
distribution (with the project's "fixed" default and the faithful "sofagym2022" mode), the action scaling by
``max_move``, the 8-float observation, the reward and the success test and the paper's geometric
contact-configuration label, each described in docs/envs/cart_stem_contact.md. Every function takes and returns
tensors with a leading ``[num_envs]`` dimension and never leaves the device, so the faces stay thin and agree by
construction.

Example:
    >>> import torch
    >>> generator = torch.Generator().manual_seed(0)
    >>> scene = sample_reset(generator, 4, mode="fixed", lagged_goal_x=torch.full((4,), FIRST_LAGGED_GOAL_X))
    >>> bool(((scene.max_move >= 5) & (scene.max_move <= 7)).all())
    True
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import torch

__all__ = [
    "CUBE_SIZE",
    "FIRST_LAGGED_GOAL_X",
    "GOAL_RANGE",
    "OBSTACLE_HALF_DIAGONAL",
    "OBSTACLE_Z",
    "PIN_KEYS",
    "RESET_MODES",
    "ResetMode",
    "ResetSample",
    "START_MARGIN",
    "SUCCESS_DISTANCE",
    "GOAL_OFFSET_RANGE",
    "action_to_command",
    "compute_max_move",
    "compute_reward",
    "compute_success",
    "config_rule",
    "make_observation",
    "sample_reset",
]

ResetMode = Literal["fixed", "sofagym2022"]
RESET_MODES: tuple[str, ...] = ("fixed", "sofagym2022")
CUBE_SIZE: tuple[float, float, float] = (2.0, 1.0, 2.0)
"""Obstacle scale factors (half side lengths, cm) that the observation carries as entries 4, 5 and 6."""
OBSTACLE_HALF_DIAGONAL = 2.0 * math.sqrt(2.0)
"""Half-diagonal of a diamond obstacle (2.828 cm, the default of ``CartStemContactParams.obstacle_half_diagonal``;
the sizes 2, 1, 2 of the observation describe the same square): the distance from its centre to its inner corner."""
OBSTACLE_Z = 12.0
"""Height (cm) of both diamond centres, and so of their inner corners."""
START_MARGIN = 3.0
"""Distance (cm) from an obstacle centre to the nearest start position (SofaGym's ``low + 3`` / ``high - 3``)."""
GOAL_OFFSET_RANGE = 3.5
"""Largest goal offset (cm) from the goal-side obstacle centre, towards the middle."""
SUCCESS_DISTANCE = 0.15
"""Tip-to-goal distance (cm) below which an episode succeeds and terminates."""
FIRST_LAGGED_GOAL_X = 7.0
"""Goal x (cm) of the first episode in "sofagym2022" mode (SofaGym's default ``goalPos`` [7, 0, 20])."""
GOAL_RANGE: tuple[float, float] = (-6.0, 6.0)
"""The span (cm) of the goals :func:`sample_reset` draws: within ``GOAL_OFFSET_RANGE`` of the goal-side obstacle's
centre, towards the middle, the centres lying in [-6, -4] and [4, 6]."""
PIN_KEYS: tuple[str, ...] = ("x_left", "x_right", "x_cart", "x_goal")
"""Reset options that pin a scene value (cm) instead of sampling it."""


@dataclass(frozen=True)
class ResetSample:
    """One reset draw for every environment; all fields are float32 tensors of shape [num_envs] in cm.

    Attributes:
        x_left: Left obstacle centre.
        x_right: Right obstacle centre.
        x_cart: Start position of the cart (beam node 0), the beam straight above it.
        x_goal: Goal x used by this episode (observation entry 7 and the reward).
        max_move: Action scale M of the episode, ``max(|x_left - 1|, x_right + 1)`` in [5, 7].
        sampled_goal_x: Goal drawn at this reset. In "sofagym2022" mode it is used by the *next* episode (the
            goal-lag bug); in "fixed" mode it equals ``x_goal`` unless that was pinned.
    """

    x_left: torch.Tensor
    x_right: torch.Tensor
    x_cart: torch.Tensor
    x_goal: torch.Tensor
    max_move: torch.Tensor
    sampled_goal_x: torch.Tensor


def compute_max_move(x_left: torch.Tensor, x_right: torch.Tensor) -> torch.Tensor:
    """Action scale M (cm): the cart target range reaches 1 cm past the farther obstacle centre.

    Args:
        x_left: Left obstacle centre [cm], shape [num_envs].
        x_right: Right obstacle centre [cm], shape [num_envs].

    Returns:
        ``max(|x_left - 1|, x_right + 1)`` [cm], shape [num_envs].
    """
    return torch.maximum((x_left - 1.0).abs(), x_right + 1.0)


def _resolve_pin(pins: dict[str, torch.Tensor] | None, key: str, sampled: torch.Tensor) -> torch.Tensor:
    """Pinned value where the pin is a number, the sampled value where it is NaN or absent."""
    if pins is None or pins.get(key) is None:
        return sampled
    pin = torch.as_tensor(pins[key], dtype=sampled.dtype, device=sampled.device).reshape(-1).expand_as(sampled)
    return torch.where(torch.isnan(pin), sampled, pin)


def _validate_pins(pins: dict[str, torch.Tensor], num_envs: int) -> None:
    """Reject unknown pin names, wrong sizes and infinite values (NaN means "sample" and is allowed)."""
    unknown = sorted(set(pins) - set(PIN_KEYS))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; expected a subset of {list(PIN_KEYS)}")
    for key, value in pins.items():
        if value is None:
            continue
        value = torch.as_tensor(value)
        if value.numel() not in (1, num_envs):
            raise ValueError(f"reset option {key!r} has {value.numel()} values, expected 1 or num_envs={num_envs}")
        if torch.isinf(value).any():
            raise ValueError(f"reset option {key!r} must be finite (NaN means 'sample'), got {value.tolist()}")


def sample_reset(
    generator: torch.Generator,
    num_envs: int,
    *,
    mode: ResetMode,
    lagged_goal_x: torch.Tensor,
    pins: dict[str, torch.Tensor] | None = None,
    blocks: int = 1,
) -> ResetSample:
    """Draw the SofaGym reset for every environment, honouring pinned values
    (docs/envs/cart_stem_contact.md#reset-distribution).

    The draws are ``U1..U5 ~ U[0, 1)`` per environment, taken from ``generator`` for all ``num_envs`` at once so
    that which environments are reset never changes the stream. ``x_left = -6 + 2 U1``, ``x_right = 6 - 2 U2``,
    ``init_x_raw = (x_left + 3) + (x_right - x_left - 3) U3``, the goal ``x_left + 3.5 U5`` if ``U4 > 0.5`` else
    ``x_right - 3.5 U5``. The start is ``clamp(init_x_raw, x_left + 3, x_right - 3)`` in "fixed" mode, and the
    authors' sign-flip clamp ``max(-min(init_x_raw, x_right - 3), x_left + 3)`` in "sofagym2022" mode, which also
    keeps the goal-lag bug: the goal used is ``lagged_goal_x`` (drawn at the previous reset).

    A pinned ``x_left`` or ``x_right`` replaces the draw *before* the start, goal and M are derived, so a pinned
    scene is sampled consistently; a pinned ``x_cart`` or ``x_goal`` replaces the final value.

    Args:
        generator: The environment's own generator. It may live on another device than the result (the env keeps it
            on the CPU, so that a seed gives the same episodes on every device); the draws move to
            ``lagged_goal_x``'s device.
        num_envs: Number of environments drawn.

    Keyword Args:
        mode: "fixed" (the evident intent, default of the envs) or "sofagym2022" (the authors' code's quirks).
        lagged_goal_x: Goal drawn at each environment's previous reset [cm], shape [num_envs]; used only in
            "sofagym2022" mode.
        pins: Optional ``{name: tensor [num_envs] or scalar}`` for names in :data:`PIN_KEYS` [cm]; NaN = sample.
        blocks: Draw for ``num_envs / blocks`` environments and repeat the draws this many times (equal blocks of
            environments get the same scenes; block 0 gets the draw of ``num_envs / blocks`` environments).

    Returns:
        The draw for all ``num_envs`` environments (the caller applies its reset mask).

    Raises:
        ValueError: Unknown mode, unknown pin name, a pin of the wrong size or an infinite pin.
    """
    if mode not in RESET_MODES:
        raise ValueError(f"reset mode must be one of {RESET_MODES}, got {mode!r}")
    if pins:
        _validate_pins(pins, num_envs)
    draws = torch.rand((5, num_envs // blocks), generator=generator, device=generator.device, dtype=torch.float32)
    draws = draws.repeat(1, blocks).to(lagged_goal_x.device)
    x_left = _resolve_pin(pins, "x_left", -6.0 + 2.0 * draws[0])
    x_right = _resolve_pin(pins, "x_right", 6.0 - 2.0 * draws[1])
    lowest_start = x_left + START_MARGIN
    highest_start = x_right - START_MARGIN
    init_x_raw = lowest_start + (x_right - lowest_start) * draws[2]
    offset = GOAL_OFFSET_RANGE * draws[4]
    sampled_goal_x = torch.where(draws[3] > 0.5, x_left + offset, x_right - offset)
    if mode == "fixed":
        start = torch.minimum(torch.maximum(init_x_raw, lowest_start), highest_start)
        goal = sampled_goal_x
    else:
        start = torch.maximum(-torch.minimum(init_x_raw, highest_start), lowest_start)
        goal = lagged_goal_x.to(device=x_left.device, dtype=x_left.dtype).expand_as(x_left)
    return ResetSample(
        x_left=x_left,
        x_right=x_right,
        x_cart=_resolve_pin(pins, "x_cart", start),
        x_goal=_resolve_pin(pins, "x_goal", goal),
        max_move=compute_max_move(x_left, x_right),
        sampled_goal_x=sampled_goal_x,
    )


def action_to_command(action: torch.Tensor, max_move: torch.Tensor) -> torch.Tensor:
    """Cart target (cm) of an action: the action clipped to [-1, 1] times the episode's M
    (docs/envs/cart_stem_contact.md#action).

    Args:
        action: Actions, shape [num_envs, 1] (or [num_envs]).
        max_move: M of each episode [cm], shape [num_envs].

    Returns:
        The command target x [cm], shape [num_envs].

    Raises:
        ValueError: Some action is NaN or infinite; the message names the environment indices. Checking costs one
            device-to-host read of a flag, which is the price of the contract's error.
    """
    action = action.reshape(max_move.shape[0])
    if not bool(torch.isfinite(action).all()):
        bad = torch.nonzero(~torch.isfinite(action)).flatten().tolist()
        raise ValueError(f"action must be finite; got NaN or inf for environment(s) {bad}")
    return action.clamp(-1.0, 1.0) * max_move


@functools.cache
def _cube_size(device: torch.device) -> torch.Tensor:
    """The constant observation entries 4-6, made once per device (no host-to-device copy per step); read only."""
    return torch.tensor(CUBE_SIZE, dtype=torch.float32, device=device)


def make_observation(
    x_cart: torch.Tensor, x_tip: torch.Tensor, obstacle_x: torch.Tensor, x_goal: torch.Tensor
) -> torch.Tensor:
    """The 8 raw floats ``[x_cart, x_tip, x_left, x_right, 2, 1, 2, x_goal]`` in cm
    (docs/envs/cart_stem_contact.md#observation-reward-and-termination).

    Args:
        x_cart: Beam node-0 x [cm], shape [num_envs].
        x_tip: Beam tip (last node) x [cm], shape [num_envs].
        obstacle_x: Obstacle centres (x_left, x_right) [cm], shape [num_envs, 2].
        x_goal: Goal x [cm], shape [num_envs].

    Returns:
        Observation, float32, shape [num_envs, 8].
    """
    size = _cube_size(x_cart.device).expand(x_cart.shape[0], 3)
    columns = [x_cart.unsqueeze(-1), x_tip.unsqueeze(-1), obstacle_x, size, x_goal.unsqueeze(-1)]
    return torch.cat([column.float() for column in columns], dim=-1)


def compute_reward(x_tip: torch.Tensor, x_goal: torch.Tensor, max_move: torch.Tensor) -> torch.Tensor:
    """Reward ``max(-M, -|x_tip - x_goal|) / M`` in [-1, 0]; all arguments in cm, same shape
    (docs/envs/cart_stem_contact.md#observation-reward-and-termination)."""
    return torch.maximum(-max_move, -(x_tip - x_goal).abs()) / max_move


def compute_success(x_tip: torch.Tensor, x_goal: torch.Tensor) -> torch.Tensor:
    """Success flag ``|x_tip - x_goal| < 0.15`` cm (bool, same shape as the arguments)."""
    return (x_tip - x_goal).abs() < SUCCESS_DISTANCE


def config_rule(observation: torch.Tensor, *, half_diagonal: float = OBSTACLE_HALF_DIAGONAL) -> torch.Tensor:
    """The paper's geometric contact-configuration label of an observation.

    0 (left) if ``x_cart <= x_left + m``, else 2 (right) if ``x_cart >= x_right - m``, else 1 (no contact), with the
    margin ``m`` = ``half_diagonal`` (2.828 cm), the obstacles' own half-diagonal. The authors' code
    recomputes m from the observation's constant entries 4 and 6 with a square root; this takes the environment's
    constant instead, so that a state lying exactly on a boundary gets the same label on every CPU (a vectorised
    square root may differ by one ulp between machines). The comparisons are non-strict and checked in that order
    (docs/envs/cart_stem_contact.md#contact-configuration-rule).

    Args:
        observation: Observations, shape [..., 8].

    Keyword Args:
        half_diagonal: The obstacles' half-diagonal [cm] (the env's ``params.obstacle_half_diagonal``).

    Returns:
        Labels, int64, shape [...].
    """
    x_cart = observation[..., 0]
    right = torch.where(x_cart >= observation[..., 3] - half_diagonal, 2, 1)
    return torch.where(x_cart <= observation[..., 2] + half_diagonal, 0, right)
