"""RodManipulator MDP logic shared by the TorchRL and Gymnasium faces: pure torch, batched over environments.

The simulator knows the fingers, the bar and their contacts, and measures the markers, the cumulative bar angle and
the contact-configuration node in Warp kernels. What makes it a task lives here (``docs/envs/rod_manipulator.md``):
the action mapping (additive Euler angles of the imposed frames, the shared base height, +1 = down), the reward
(3 reward_ang + reward_dist / 4), the success test on the rounded angle and the authors' code's goal sampling. Every
function takes and returns tensors with a leading ``[num_envs]`` dimension and never leaves the device.

Example:
    >>> import torch
    >>> action_to_target(torch.tensor([[0.0, 0.0, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]), num_envs=1).tolist()[0][2:9:6]
    [31.5, -40.0]
"""

from __future__ import annotations

import torch

__all__ = [
    "ACTION_DIM",
    "BAR_HALF_HEIGHT",
    "BASE_HALF_RANGE",
    "GOAL_RANGE",
    "LIFT_CLEARANCE",
    "MAX_FRAME_ANGLE",
    "OBSERVATION_DIM",
    "SENSOR_REACH",
    "SUCCESS_TOLERANCE",
    "XY_SCALE",
    "Z_SCALE",
    "action_to_target",
    "check_action",
    "compute_reward",
    "compute_success",
    "fingers_lifted",
    "sample_goal",
]

ACTION_DIM = 9
"""Tip roll, tip pitch, mid roll, mid pitch of finger 0 (0-3) and finger 1 (4-7), then the shared base height (8)."""
OBSERVATION_DIM = 23
MAX_FRAME_ANGLE = 45.0
"""Frame angle [deg] of an action entry of 1 (the target angle is 45 a)."""
BASE_HALF_RANGE = 20.0
"""Base height target -20 a - 20 [mm]: a = +1 lowers both bases by 40 mm (toward the bar), a = -1 keeps them at 0."""
XY_SCALE = 100.0
Z_SCALE = 150.0
"""Observation scaling of positions: x / 100, y / 100, z / 150 [mm]."""
BAR_HALF_HEIGHT = 10.0
"""Half the bar's 20 mm height [mm]: its top face lies this far above the observed bar centre."""
LIFT_CLEARANCE = 1.0
"""A finger is lifted when its tip effector is this far [mm] above the bar's top face."""
SENSOR_REACH = 30.0
"""Sensor-to-bar-axis distance [mm] beyond which reward_dist turns negative."""
SUCCESS_TOLERANCE = 5.0
"""Success when |goal - round(tot_ang, 1)| < 5 [deg]."""
GOAL_RANGE = (1, 359)
"""Goals are integers in [1, 359] degrees."""


def fingers_lifted(observation: torch.Tensor) -> torch.Tensor:
    """Whether both fingers' tip effectors are more than ``LIFT_CLEARANCE`` above the bar's top face, from
    observations [..., 23] (bool [...]): the fingers are clear of the bar (at rest, in an expert trajectory's lift)."""
    z = observation[..., [2, 11]] * Z_SCALE
    top = observation[..., 20:21] * Z_SCALE + BAR_HALF_HEIGHT
    return (z > top + LIFT_CLEARANCE).all(-1)


def check_action(action: torch.Tensor, num_envs: int, *, key: str = "action") -> torch.Tensor:
    """The action as float32 [num_envs, 9], or a ValueError naming what is wrong.

    Raises:
        ValueError: The shape is not [num_envs, 9] (the message names the key and the expected shape), or some entry
            is NaN or infinite (the message names the environments). Checking costs one device-to-host read of a
            flag, the price of the contract's error.
    """
    if tuple(action.shape) != (num_envs, ACTION_DIM):
        raise ValueError(f"{key!r} must have shape [num_envs, {ACTION_DIM}] = [{num_envs}, {ACTION_DIM}], got "
                         f"{list(action.shape)}")
    action = action.to(torch.float32)
    finite = torch.isfinite(action).all(dim=-1)
    if not bool(finite.all()):
        bad = torch.nonzero(~finite).flatten().tolist()
        raise ValueError(f"{key!r} must be finite; got NaN or inf for environment(s) {bad}")
    return action


def action_to_target(action: torch.Tensor, *, num_envs: int) -> torch.Tensor:
    """Targets of the simulator's commands: the authors' code's mapping of actions clipped to [-1, 1].

    Entries 0-7 give frame angles 45 a [deg] (finger f: tip roll, tip pitch, mid roll, mid pitch; the simulator adds
    each tip angle to its mid angle, the authors' code's additive Euler angles); entry 8 gives the base height
    -20 a - 20 [mm].

    Args:
        action: Actions, shape [num_envs, 9].

    Keyword Args:
        num_envs: Expected batch size.

    Returns:
        float32 [num_envs, 9] (8 angles [deg], the base height [mm]).
    """
    action = check_action(action, num_envs).clamp(-1.0, 1.0)
    return torch.cat([MAX_FRAME_ANGLE * action[:, :8], -BASE_HALF_RANGE * action[:, 8:] - BASE_HALF_RANGE], dim=-1)


def compute_reward(bar_angle: torch.Tensor, goal: torch.Tensor, sensor_distance: torch.Tensor, *,
                   distance_term: bool = True, clip_angle_reward: bool = False) -> torch.Tensor:
    """The authors' code's reward 3 reward_ang + reward_dist / 4 (``distance_term=False``: 3 reward_ang alone).

    reward_ang = -|goal - tot_ang| / |goal|; reward_dist = sum over the fingers of min(0, (30 - d_f) / 30), d_f the
    smallest distance from finger f's sensors to the bar axis.

    Args:
        bar_angle: tot_ang [deg], shape [num_envs].
        goal: Goal angle [deg], shape [num_envs] (never 0: goals are drawn in [1, 359]).
        sensor_distance: d_f [mm], shape [num_envs, 2].

    Keyword Args:
        distance_term: Whether reward_dist is added (the authors' code's reward has it; without it nothing rewards
            approaching the bar before it turns).
        clip_angle_reward: Whether reward_ang is clipped at -1, its value for an untouched bar (not the authors' code's:
            with it, turning the bar the wrong way or past twice the goal costs no more than not touching it).

    Returns:
        float32 [num_envs].
    """
    reward_ang = -(goal - bar_angle).abs() / goal.abs()
    if clip_angle_reward:
        reward_ang = reward_ang.clamp(min=-1.0)
    if not distance_term:
        return (3.0 * reward_ang).float()
    reward_dist = torch.clamp((SENSOR_REACH - sensor_distance) / SENSOR_REACH, max=0.0).sum(dim=-1)
    return (3.0 * reward_ang + 0.25 * reward_dist).float()


def compute_success(bar_angle: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """|goal - round(tot_ang, 1)| < 5 (bool, same shape): the authors' code's termination test."""
    rounded = torch.round(bar_angle * 10.0) / 10.0
    return (goal - rounded).abs() < SUCCESS_TOLERANCE


def sample_goal(generator: torch.Generator, num_envs: int, *, device: torch.device | str | None = None,
                blocks: int = 1) -> torch.Tensor:
    """Integer goals in [1, 359] degrees, float32 [num_envs] on ``device`` (default: the generator's), drawn for
    every environment at once (so which environments are reset never changes the stream) on the generator's device
    (so a CPU generator gives the same goals whatever device the env runs on). With ``blocks`` > 1 the draw for
    ``num_envs / blocks`` environments is repeated: equal blocks of environments get the same goals."""
    low, high = GOAL_RANGE
    goals = torch.randint(low, high + 1, (num_envs // blocks,), generator=generator, device=generator.device)
    goals = goals.float().repeat(blocks)
    return goals if device is None else goals.to(device)
