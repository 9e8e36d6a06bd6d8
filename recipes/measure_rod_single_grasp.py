"""The largest single-grasp rotation of RodManipulator, measured on the simulator: grasp, then turn until the bar
stops following or the contact is lost.

Every world plays the checks' squeeze grasp (``experts.SQUEEZE_GRASP``: both fingers over the bar's centre, finger 0
pressing the +y face, finger 1 the -y face), then a scripted turn: each action commands both fingers' lower ends to
the points of a circle of radius ``rho`` about the measured bar centre, at the measured bar angle plus a lead, finger
1 opposite finger 0 (its mirror through the centre), the bases held at -30 mm. The commands come from a linear map of
the squeeze pose (finger 0's mid roll r and pitch p, the tip leaning back by 0.2) to its tip position, fitted here in
free space with the bar moved away: x = 20 - k_x p, y = k_y r + y_0 [mm]. A clockwise target (seen from above) makes
tot_ang grow, the sign of the task's goals. The worlds differ in the lead and the radius (a grid, one world each).

A world stops at the first of: contact lost (the contact node is 0 for two actions in a row), the bar no more than
``stall_degrees`` further than ``stall_actions`` actions before (it stopped following), ``max_actions`` actions. Its
single-grasp rotation is the largest tot_ang at an action after which both fingers still touch the bar in a grasp
node (1-4) and the bar turned by at most ``max_increment`` degrees in that action (a larger jump is the bar spinning
out of the grip, not following it). The result is the largest over the grid; the JSON keeps every world's trace.

Run:
    OMP_NUM_THREADS=1 python recipes/measure_rod_single_grasp.py --output docs/bench/rod_manipulator_single_grasp.json
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, squeeze_action  # noqa: E402
from cgraph_envs.rod_manipulator.task import XY_SCALE  # noqa: E402

LEAN = 0.2
"""Tip roll back past vertical of the squeeze pose (as in ``SQUEEZE_GRASP``'s closing actions)."""
BASE = 0.5
"""Base action of the turn: -30 mm, the grasp's height."""


@dataclasses.dataclass
class Config:
    """Grid of the scripted turn and its stopping rules."""

    leads: tuple[float, ...] = (15.0, 30.0, 45.0, 60.0, 75.0)
    """angle [deg] by which the fingers' target runs ahead of the measured bar angle"""
    radii: tuple[float, ...] = (9.0, 12.0, 15.0, 18.0, 21.0, 24.0)
    """radius [mm] of the commanded circle of the fingers' lower ends (smaller: a harder squeeze)"""
    max_actions: int = 150
    """actions of the turn at most"""
    stall_actions: int = 15
    """the bar stopped following when it turned at most stall_degrees in this many actions"""
    stall_degrees: float = 2.0
    max_increment: float = 30.0
    """an action that turns the bar by more [deg] is a spin out of the grip, not following"""
    episode_actions: int = 30
    """also report the largest rotation within an episode of this many actions, grasp included"""
    output: Path | None = None
    """JSON file of the result (default: print only)"""


def fit_tip_map(num_rolls: int = 5, num_pitches: int = 4) -> dict[str, float]:
    """Fits x = 20 - k_x p, y = k_y r + y_0 [mm] of finger 0's tip effector to squeeze poses (mid roll r, pitch p,
    lean 0.2, bases at -30 mm) in free space, the bar moved 500 mm away; pitches >= 0.3 are left out (the fingers
    meet at the centre there)."""
    rolls, pitches = np.linspace(-0.2, 0.6, num_rolls), np.linspace(-0.6, 0.2, num_pitches)
    grid = [(r, p) for r in rolls for p in pitches]
    env = RodManipulatorEnv(len(grid), seed=0, max_episode_steps=100)
    env.reset_tensors(goal=torch.full((len(grid),), 90.0))
    env.sim.place_bar(np.tile([500.0, 0.0, -142.5], (len(grid), 1)), np.zeros(len(grid)))
    action = torch.tensor([squeeze_action(r, BASE, p, lean=LEAN) for r, p in grid], dtype=torch.float32)
    for _ in range(6):
        out = env.step_tensors(action)
    tip = out["observation"][:, 0:2].double().numpy() * XY_SCALE
    r, p = np.array(grid).T
    k_x = float(np.linalg.lstsq(-p[:, None], tip[:, 0] - 20.0, rcond=None)[0][0])
    (k_y, y_0), *_ = np.linalg.lstsq(np.stack([r, np.ones_like(r)], -1), tip[:, 1], rcond=None)
    residual = np.abs(np.stack([20.0 - k_x * p, k_y * r + y_0], -1) - tip).max()
    return {"k_x": k_x, "k_y": float(k_y), "y_0": float(y_0), "max_residual_mm": float(residual)}


def turn_action(centre: torch.Tensor, angle: torch.Tensor, radius: torch.Tensor, tip_map: dict) -> torch.Tensor:
    """Commands that put finger 0's lower end at centre + radius (sin a, cos a) and finger 1's at the opposite point
    (the bar's +y face turned clockwise by a), bases at -30 mm. ``angle`` [rad], ``centre`` [N, 2] [mm]."""
    k_x, k_y, y_0 = tip_map["k_x"], tip_map["k_y"], tip_map["y_0"]
    offset = radius[:, None] * torch.stack([torch.sin(angle), torch.cos(angle)], -1)
    columns = []
    for target in (centre + offset, -(centre - offset)):  # finger 1's target, seen through the mirror of its pose
        pitch, roll = (20.0 - target[:, 0]) / k_x, (target[:, 1] - y_0) / k_y
        columns.append((roll, pitch))
    (r0, p0), (r1, p1) = columns
    action = torch.stack([-r0 - LEAN, -p0, r0, p0, r1 + LEAN, p1, -r1, -p1, torch.full_like(r0, BASE)], -1)
    return action.clamp(-1.0, 1.0).float()


def measure(config: Config) -> dict:
    """Runs the grid (one world per lead and radius) and returns every world's result and the largest rotation."""
    started = time.perf_counter()
    tip_map = fit_tip_map()
    grid = [(lead, radius) for lead in config.leads for radius in config.radii]
    n = len(grid)
    lead = torch.tensor([g[0] for g in grid], dtype=torch.float64)
    radius = torch.tensor([g[1] for g in grid], dtype=torch.float64)
    env = RodManipulatorEnv(n, seed=0, max_episode_steps=10_000)
    env.reset_tensors(goal=torch.full((n,), 359.0))
    nodes, angles = [], []
    for action in SQUEEZE_GRASP:
        out = env.step_tensors(torch.tensor([action] * n, dtype=torch.float32))
        nodes.append(out["contact"].clone())
        angles.append(out["bar_angle"].flatten().double())
    grasp_actions = len(SQUEEZE_GRASP)
    stopped = torch.zeros(n, dtype=torch.bool)
    stop_reason = [""] * n
    zero_run = torch.zeros(n, dtype=torch.long)
    for step in range(config.max_actions):
        observation = out["observation"].double()
        centre = observation[:, 18:20] * XY_SCALE
        target = torch.deg2rad(observation[:, 21] + lead)
        action = turn_action(centre, target, radius, tip_map)
        action = torch.where(stopped[:, None], torch.tensor(squeeze_action(0.0, -1.0), dtype=torch.float32), action)
        out = env.step_tensors(action)
        node, angle = out["contact"].clone(), out["bar_angle"].flatten().double()
        nodes.append(node)
        angles.append(angle)
        zero_run = torch.where(node == 0, zero_run + 1, 0)
        history = torch.stack(angles, 1)
        stalled = torch.zeros(n, dtype=torch.bool)
        if step >= config.stall_actions:
            stalled = (angle - history[:, -1 - config.stall_actions]) <= config.stall_degrees
        for world in range(n):
            if stopped[world]:
                continue
            if zero_run[world] >= 2:
                stopped[world], stop_reason[world] = True, f"contact lost at turn action {step + 1}"
            elif stalled[world]:
                stopped[world], stop_reason[world] = True, f"bar stopped following at turn action {step + 1}"
        if bool(stopped.all()):
            break
    for world in range(n):
        stop_reason[world] = stop_reason[world] or f"{config.max_actions} turn actions"
    node_trace, angle_trace = torch.stack(nodes, 1), torch.stack(angles, 1)
    increment = torch.diff(angle_trace, dim=1, prepend=torch.zeros(n, 1, dtype=torch.float64))
    worlds = []
    for world, (world_lead, world_radius) in enumerate(grid):
        reason = stop_reason[world]
        end = len(angles) if reason.endswith("turn actions") else grasp_actions + int(reason.rsplit(" ", 1)[1])
        valid = (node_trace[world, :end] > 0) & (increment[world, :end].abs() <= config.max_increment)
        held = torch.where(valid, angle_trace[world, :end], torch.tensor(float("-inf"), dtype=torch.float64))
        best = float(held.max())
        in_episode = float(held[:config.episode_actions].max())
        worlds.append({
            "lead_deg": world_lead, "radius_mm": world_radius, "stop": reason,
            "single_grasp_rotation_deg": round(best, 2),
            f"within_{config.episode_actions}_actions_deg": round(in_episode, 2),
            "largest_step_deg": round(float(increment[world, :end].max()), 2),
            "angle_trace_deg": [round(v, 2) for v in angle_trace[world].tolist()],
            "node_trace": node_trace[world].tolist(),
        })
    best_world = max(worlds, key=lambda w: w["single_grasp_rotation_deg"])
    best_episode = max(worlds, key=lambda w: w[f"within_{config.episode_actions}_actions_deg"])
    return {
        "date": time.strftime("%Y-%m-%d"), "machine": platform.platform(), "processor": platform.processor(),
        "command": "OMP_NUM_THREADS=1 python recipes/measure_rod_single_grasp.py", "config": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()},
        "tip_map": tip_map, "grasp_actions": grasp_actions,
        "largest_single_grasp_rotation_deg": best_world["single_grasp_rotation_deg"],
        "largest_at": {"lead_deg": best_world["lead_deg"], "radius_mm": best_world["radius_mm"],
                       "stop": best_world["stop"]},
        f"largest_within_{config.episode_actions}_actions_deg": best_episode[
            f"within_{config.episode_actions}_actions_deg"],
        "seconds": round(time.perf_counter() - started, 1), "worlds": worlds,
    }


def main(config: Config) -> dict:
    result = measure(config)
    key = f"within_{config.episode_actions}_actions_deg"
    print(f"tip map: {result['tip_map']}")
    print("| lead [deg] | radius [mm] | single-grasp rotation [deg] | within "
          f"{config.episode_actions} actions [deg] | largest step [deg] | stop |")
    print("|---:|---:|---:|---:|---:|---|")
    for world in result["worlds"]:
        print(f"| {world['lead_deg']:.0f} | {world['radius_mm']:.0f} | {world['single_grasp_rotation_deg']:.1f} | "
              f"{world[key]:.1f} | {world['largest_step_deg']:.1f} | {world['stop']} |")
    print(f"largest single-grasp rotation: {result['largest_single_grasp_rotation_deg']:.1f} deg at "
          f"{result['largest_at']}; within {config.episode_actions} actions: {result['largest_' + key]:.1f} deg "
          f"({result['seconds']} s)")
    if config.output is not None:
        config.output.parent.mkdir(parents=True, exist_ok=True)
        config.output.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main(tyro.cli(Config))
