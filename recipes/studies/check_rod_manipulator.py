"""Backs docs/envs/rod_manipulator.md, "Checks" and "Solver settings".

The RodManipulator physics checks with their measured values (the tests assert them; this prints them).

Runs the scenes of ``tests/envs/test_rod_manipulator_physics.py`` on the CPU and prints each measured quantity beside
its target: the rest state, the imposed frames, free bending against constant curvature, the squeeze grasp, turning
the bar by friction, the expert reconfiguration, Coulomb friction on the floor, the angle accounting, the floor's
collision groups, CPU determinism, and (``--calibration``) the finger's compliance against the tet FEM. ``--stress``
adds random-action statistics (diverged worlds, deepest contact violations) over many worlds.

Run:
    python recipes/studies/check_rod_manipulator.py
    python recipes/studies/check_rod_manipulator.py --calibration --stress-worlds 32 --stress-steps 90
    python recipes/studies/check_rod_manipulator.py --engine mujoco
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator import stiffness  # noqa: E402
from cgraph_envs.rod_manipulator.experts import (  # noqa: E402
    SQUEEZE_GRASP,
    SQUEEZE_TURN,
    expert_table,
)
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams, RodManipulatorSim  # noqa: E402

REST = [0.0] * 8 + [-1.0]


@dataclass
class CheckConfig:
    """Which checks to run."""

    calibration: bool = False
    """also solve the tet-FEM ground truth (about a minute) and measure the finger against it"""
    stress_worlds: int = 0
    """worlds of the random-action stress run (0: none)"""
    stress_steps: int = 90
    """actions of the stress run"""
    solver_study: bool = False
    """also measure how the solver settings shape the response: the finger-weight sag, and per action the bending
    and the loaded-tip responses for damping 0.1 / 0.3 / 0.5 s at 5 iterations and for 40 iterations"""
    engine: Literal["vbd", "mujoco"] = "vbd"
    """the simulator's engine of the checks' scenes (docs/envs/rod_manipulator.md#engines; the calibration and the
    solver study are VBD's)"""
    output: Path | None = None
    """JSON file for the measured values (default: print only)"""



FRICTION_PUSH_SECONDS = 0.5
"""How long the friction scene pushes the bars [s]."""


def friction_pushes(params: RodManipulatorParams) -> tuple[np.ndarray, np.ndarray]:
    """Four bars alone on the floor (the fingers up) pushed along +x for :data:`FRICTION_PUSH_SECONDS` by 0.5, 0.9,
    1.2 and 1.5 times mu m g: (those ratios, each bar's displacement [m])."""
    sim = RodManipulatorSim(4, params=params)
    ratios = np.array([0.5, 0.9, 1.2, 1.5])
    force = np.zeros((4, 3), dtype=np.float32)
    force[:, 0] = ratios * params.friction * params.bar_mass * params.gravity
    sim.bar_force.assign(force)
    start_x = sim.bar_markers.numpy()[:, 1, 0].copy()
    hold = wp.zeros((4, 9), dtype=float)  # targets: every frame straight, both bases up
    for _ in range(round(FRICTION_PUSH_SECONDS / params.action_time)):
        sim.step(hold)
    return ratios, (sim.bar_markers.numpy()[:, 1, 0] - start_x) * 1e-3


def twin_runs(params: RodManipulatorParams | None = None) -> list[torch.Tensor]:
    """The observations [5, 2, 23] of two envs built alike (seed 5, ``params``) and driven alike by 5 random actions
    (seed 9)."""
    generator = torch.Generator().manual_seed(9)
    actions = [torch.rand(2, 9, generator=generator) * 2 - 1 for _ in range(5)]
    runs = []
    for _ in range(2):
        twin = RodManipulatorEnv(2, seed=5, params=params)
        twin.reset_tensors()
        runs.append(torch.stack([twin.step_tensors(action)["observation"] for action in actions]))
    return runs


def floor_tip_heights(finger1_floor_contact: bool) -> np.ndarray:
    """Both fingers' tip heights [mm] after three actions pushing the bases 40 mm down, the bar moved out of the way
    (the floor's collision groups: with ``finger1_floor_contact`` False finger 1 goes through the floor)."""
    floor = RodManipulatorSim(1, params=RodManipulatorParams(finger1_floor_contact=finger1_floor_contact))
    floor.place_bar(np.array([[0.0, 150.0, -142.5]]), np.array([0.0]))
    down = wp.array(np.array([[0.0] * 8 + [-40.0]], dtype=np.float32), dtype=float)
    for _ in range(3):
        floor.step(down)
    return floor.effectors.numpy()[0, [0, 3], 2]

def play(env, actions) -> list[dict[str, torch.Tensor]]:
    return [env.step_tensors(torch.tensor([action], dtype=torch.float32)) for action in actions]


def contact_violations(sim: RodManipulatorSim) -> dict[str, float]:
    """Deepest penetration past the contact distance [mm] in the current contact buffer, by pair kind."""
    c = sim.contacts
    n = int(c.rigid_contact_count.numpy()[0])
    if n == 0:
        return {}
    poses = sim.state.body_q.numpy()
    shape_body = sim.model.shape_body.numpy()
    role = sim._shape_role.numpy()
    names = {0: "finger", 1: "finger", 2: "bar", -1: "floor"}

    def world_points(shapes, points):
        out = points.copy()
        for i, shape in enumerate(shapes):
            body = shape_body[shape]
            if body >= 0:
                pose = poses[body]
                out[i] = wp.transform_point(wp.transform(wp.vec3(*pose[:3]), wp.quat(*pose[3:])), wp.vec3(*points[i]))
        return out

    shape0, shape1 = c.rigid_contact_shape0.numpy()[:n], c.rigid_contact_shape1.numpy()[:n]
    p0 = world_points(shape0, c.rigid_contact_point0.numpy()[:n])
    p1 = world_points(shape1, c.rigid_contact_point1.numpy()[:n])
    gap = (np.einsum("ij,ij->i", p1 - p0, c.rigid_contact_normal.numpy()[:n]) - c.rigid_contact_margin0.numpy()[:n]
           - c.rigid_contact_margin1.numpy()[:n]) * 1000.0
    worst: dict[str, float] = {}
    for i in range(n):
        kind = "-".join(sorted((names[role[shape0[i]]], names[role[shape1[i]]])))
        worst[kind] = min(worst.get(kind, 0.0), float(gap[i]))
    return worst


def solver_study() -> dict[str, object]:
    """Responses that depend on the VBD iterations and the joint damping (docs, "Solver settings")."""
    study: dict[str, object] = {}
    for iterations in (5, 20):
        sim = RodManipulatorSim(1, params=RodManipulatorParams(finger_weight=True, iterations=iterations))
        sim.step(wp.array(np.array([REST], dtype=np.float32), dtype=float))
        for _ in range(9):
            sim.step(wp.array(np.array([REST], dtype=np.float32), dtype=float))
        study[f"finger_weight_tip_sag_mm_{iterations}_iterations"] = float(-120.0 - sim.effectors.numpy()[0, 0, 2])
    bend = wp.array(np.array([[0.0, 0.0, 31.5] + [0.0] * 6], dtype=np.float32), dtype=float)
    for damping, iterations in ((0.1, 5), (0.3, 5), (0.5, 5), (0.3, 40)):
        params = RodManipulatorParams(rayleigh_stiffness=damping, iterations=iterations)
        sim = RodManipulatorSim(1, params=params)
        bending = []
        for _ in range(8):
            sim.step(bend)
            bending.append(round(float(sim.effectors.numpy()[0, 0, 1]), 2))
        loaded = RodManipulatorSim(1, params=RodManipulatorParams(
            rayleigh_stiffness=damping, iterations=iterations, drive_mid_frames=False, drive_tip_frames=False,
            tip_load_stiffness=10.0))
        offset = np.zeros((1, 2, 3))
        offset[0, 0, 1] = 10.0
        loaded.move_tip_anchors(offset)
        load = []
        for _ in range(20):
            loaded.step(wp.zeros((1, 9), dtype=float))
            load.append(round(float(loaded.effectors.numpy()[0, 0, 1]), 3))
        study[f"bend_tip_y_mm_damping_{damping}_iterations_{iterations}"] = bending
        study[f"loaded_tip_y_mm_damping_{damping}_iterations_{iterations}"] = load
    return study


def main(config: CheckConfig) -> dict:
    values: dict[str, object] = {"engine": config.engine}
    params = RodManipulatorParams.for_engine(config.engine)
    env = RodManipulatorEnv(1, seed=0, params=params)

    env.reset_tensors(goal=torch.tensor([90.0]))
    out = play(env, [REST])[-1]
    effectors = env.sim.effectors.numpy()[0]
    expected = np.array([[x, 0.0, -120.0 * (1 - i / 13)] for x in (20.0, -20.0) for i in range(3)])
    values["rest_effector_error_mm"] = float(np.abs(effectors - expected).max())
    values["rest_bar_centre_z_mm"] = float(env.sim.bar_markers.numpy()[0, 1, 2])
    values["rest_reward"] = out["reward"].item()

    env.reset_tensors()
    generator = torch.Generator().manual_seed(4)
    worst = 0.0
    for _ in range(6):
        action = torch.rand(1, 9, generator=generator) * 2 - 1
        action[0, 8] = -1.0
        env.step_tensors(action)
        worst = max(worst, float(env.sim.frame_error.numpy().max()))
    values["frame_error_max_deg"] = worst

    env.reset_tensors()
    tips = []
    for _ in range(6):
        play(env, [[0.0, 0.0, 0.7] + [0.0] * 5 + [-1.0]])
        tips.append(env.sim.effectors.numpy()[0, 0].tolist())
    angle = math.radians(31.5)
    radius = 49.0 / angle
    values["bending_tip_y_per_action_mm"] = [round(t[1], 2) for t in tips]
    values["bending_tip_rise_per_action_mm"] = [round(t[2] + 120.0, 2) for t in tips]
    values["bending_estimate_y_rise_mm"] = [radius * (1 - math.cos(angle)) + 68.0 * math.sin(angle),
                                            120.0 - (3.0 + radius * math.sin(angle) + 68.0 * math.cos(angle))]

    env.reset_tensors()
    out = play(env, SQUEEZE_GRASP)
    values["grasp_nodes"] = [o["contact"].item() for o in out]
    values["grasp_centroids_mm"] = np.round(env.sim.contact_centroid.numpy()[0], 2).tolist()
    start = out[-1]["bar_angle"].item()
    out = play(env, SQUEEZE_TURN)
    values["friction_turn_nodes"] = [o["contact"].item() for o in out]
    values["friction_turn_deg"] = out[-1]["bar_angle"].item() - start

    env.reset_tensors()
    node = play(env, SQUEEZE_GRASP)[-1]["contact"].item()
    table = expert_table()
    trace = []
    for step in range(8):
        out = env.step_tensors(table[node, 0, step // 2][None])
        trace.append({"node": out["contact"].item(), "base_mm": float(env.sim.command.numpy()[0, 8]),
                      "sensor_distance_mm": round(float(env.sim.sensor_distance.numpy()[0].min()), 1)})
    values["expert_start_node"] = node
    values["expert_trace"] = trace

    ratios, moved = friction_pushes(params)
    mu, g = params.friction, params.gravity
    values["friction_push_ratios"] = ratios.tolist()
    values["friction_displacement_mm"] = (moved * 1e3).round(4).tolist()
    values["friction_mu_recovered"] = ((ratios[2:] * mu * g - 2 * moved[2:] / FRICTION_PUSH_SECONDS**2) / g).round(
        4).tolist()

    turn = RodManipulatorEnv(1, seed=0, params=params)
    turn.reset_tensors(goal=torch.tensor([12.0]))
    turn.sim.place_bar(turn.sim.bar_markers.numpy()[:, 1], np.array([-10.0]))
    turn.sim.relax(0)
    values["rigid_turn_tot_ang_deg"] = float(turn.sim.bar_angle.numpy()[0])
    out = turn.step_tensors(torch.tensor([REST]))
    values["rigid_turn_terminated"] = bool(out["terminated"].item())

    if config.engine == "vbd":  # the authors' collision groups (finger 1 through the floor) are VBD's alone
        for contact in (True, False):
            values[f"floor_tips_z_mm_{'both' if contact else 'reference'}"] = floor_tip_heights(contact).tolist()

    runs = twin_runs(params)
    values["cpu_rerun_bitwise_equal"] = bool(torch.equal(runs[0], runs[1]))

    if config.calibration:
        from cgraph_envs.rod_manipulator.calibration import reference_tip_compliance

        measured = stiffness.newton_compliances(RodManipulatorParams())
        values["calibration"] = {case: {"fem": reference_tip_compliance(case), "newton": value,
                                        "ratio": value / reference_tip_compliance(case)}
                                 for case, value in measured.items()}

    if config.stress_worlds > 0:
        stress = RodManipulatorEnv(config.stress_worlds, seed=0, params=params)
        generator = torch.Generator().manual_seed(1)
        td = stress.reset()
        diverged, worst = 0, {}
        for _ in range(config.stress_steps):
            td["action"] = torch.rand(config.stress_worlds, 9, generator=generator) * 2 - 1
            out, td = stress.step_and_maybe_reset(td)
            diverged += int(out["next", "diverged"].sum())
            for kind, gap in contact_violations(stress.sim).items():
                worst[kind] = min(worst.get(kind, 0.0), gap)
        values["stress_env_steps"] = config.stress_worlds * config.stress_steps
        values["stress_diverged"] = diverged
        values["stress_worst_violation_mm"] = worst

    if config.solver_study:
        values.update(solver_study())

    for name, value in values.items():
        print(f"{name}: {value}")
    if config.output is not None:
        config.output.parent.mkdir(parents=True, exist_ok=True)
        config.output.write_text(json.dumps(values, indent=2))
    return values


if __name__ == "__main__":
    main(tyro.cli(CheckConfig))
