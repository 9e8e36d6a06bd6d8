"""Backs docs/envs/rod_manipulator.md, "Limitations" and "Scripted controller and demonstrator".

The largest single-grasp rotation of RodManipulator, measured on the simulator: grasp, then turn until the bar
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

With ``--regrasp``, the same script also measures what one reconfiguration adds within one 30-action episode of the
task's goal ``--regrasp-goal`` (280 degrees, the paper's figure): grasp, turn until tot_ang passes a release angle,
reconfigure (``--regrasp-by expert``: the authors' code's expert option of the node held, toward the goal, which lifts
the fingers, swaps their sides and lowers them onto the other faces; ``squeeze``: lift in the closed pose, then the
squeeze grasp again from the air), turn on with the bar angle less 180 degrees (the fingers hold the other faces),
leading the bar at most ``GOAL_LEAD`` past the goal, until the env reports success or the episode ends. One world per
(lead, radius, release angle); ``--gif`` replays one world's episode alone and renders it. Per world the JSON gives
where it was solved and what the reconfiguration did to the bar: the largest bar turn in one action with no finger
touching it, and how far its centre moved (a bar at rest on the floor does neither; a flung one does both). These are
scripted internal agents around the authors' code's expert option: they say the goal is reachable on this simulator with
one reconfiguration, not that a learned agent finds it.

Run:
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py \
        --output docs/bench/rod_manipulator_single_grasp.json
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --regrasp --output \
        docs/bench/rod_manipulator_regrasp.json --gif docs/figures/rod_manipulator_regrasp_280.gif --gif-world 30
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --regrasp --regrasp-by squeeze \
        --output docs/bench/rod_manipulator_regrasp_squeeze.json
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --release-study \
        --output docs/bench/rod_manipulator_release.json
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --demonstrator \
        --output docs/bench/rod_manipulator_demonstrator.json
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --turn-rule \
        --output docs/bench/rod_manipulator_turn_rule.json
``--release-study`` compares ways of letting go of the bar right after the grasp and after a few turn actions;
``--demonstrator`` plays the task's demonstrator (the same script, ``envs/rod_manipulator/scripted.py``) on the
trainer's fixed evaluation episodes; ``--turn-rule`` the graph agent of ``--internal turn`` (the script's turn in every
node, the expert options) with a hand-set rule choosing the options, on the same episodes.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
import warp as wp
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv

wp.config.quiet = True

import cgraph_envs  # noqa: E402
from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator.experts import (  # noqa: E402
    CENTRED_PITCH,
    EXPERT_HOLD,
    SQUEEZE_GRASP,
    expert_table,
    squeeze_action,
)
from cgraph_envs.rod_manipulator.graph_task import make_evaluator_rule  # noqa: E402
from cgraph_envs.rod_manipulator.mdp import XY_SCALE  # noqa: E402
from cgraph_envs.rod_manipulator.scripted import (  # noqa: E402
    BASE,
    LIFT,
    GraspAndTurn,
    fit_tip_map,
    turn_action,
)
from cgraph_envs.rod_manipulator.sim import MM, RodManipulatorParams  # noqa: E402

from cgraph_trl.evaluation import rollout  # noqa: E402
from cgraph_trl.experiments.config import EnvConfig  # noqa: E402
from cgraph_trl.experiments.training import make_env  # noqa: E402
from cgraph_trl.graph import ConfigurationGraph  # noqa: E402
from cgraph_trl.modules.controller import HierarchicalController, one_node_controller  # noqa: E402
from cgraph_trl.trainer import TrainerConfig  # noqa: E402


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
    regrasp: bool = False
    """measure the scripted grasp-turn-regrasp-turn episode instead (see the module docstring)"""
    release_study: bool = False
    """measure instead what letting go does to the bar, after the grasp and after --release-turns turn actions"""
    release_turns: int = 4
    """with --release-study: turn actions (lead 75 deg, radius 21 mm) before the release"""
    regrasp_goal: float = 280.0
    """goal [deg] of the regrasp episodes"""
    regrasp_leads: tuple[float, ...] = (45.0, 60.0, 75.0)
    """leads [deg] of the regrasp episodes' turns"""
    regrasp_radii: tuple[float, ...] = (18.0, 21.0, 24.0)
    """radii [mm] of the regrasp episodes' turns"""
    release_angles: tuple[float, ...] = (110.0, 130.0, 150.0, 170.0)
    """tot_ang [deg] past which the first grasp lets go"""
    regrasp_by: Literal["expert", "squeeze"] = "expert"
    """how the regrasp episodes reconfigure: the authors' code's expert option of the node held at the release (toward
    the goal), or LIFT then the squeeze grasp again from the air"""
    gif: Path | None = None
    """with --regrasp: GIF of world --gif-world's episode (rendered by env.render)"""
    gif_world: int = 0
    """with --gif: the grid index of the world to replay"""
    demonstrator: bool = False
    """measure instead the task's demonstrator (``--collector.warmup demonstrator``) on the trainer's fixed
    evaluation episodes"""
    demonstrator_episodes: int = 100
    """with --demonstrator or --turn-rule: evaluation episodes (the trainer's seed; the recipes' default count)"""
    turn_rule: bool = False
    """measure instead the graph agent of ``--internal turn`` with the hand-set Evaluator rule ``ReconfigureOnce``
    on the trainer's fixed evaluation episodes, one row per --turn-rule-releases angle"""
    turn_rule_releases: tuple[float, ...] = (130.0, 150.0, 170.0)
    """with --turn-rule: the rule's release angles [deg]"""
    substeps: int | None = None
    """the solver's substeps per action (None: the simulator's default; docs/envs/rod_manipulator.md#convergence)"""
    iterations: int | None = None
    """the solver's accuracy (None: the engine's default)"""
    engine: Literal["vbd", "mujoco"] = "vbd"
    """the simulator's engine (docs/envs/rod_manipulator.md#engines)"""

    def solver(self) -> dict[str, int]:
        """The solver settings given, as ``RodManipulatorParams.for_engine`` keywords (and the task's env options)."""
        return {name: value for name, value in (("substeps", self.substeps), ("iterations", self.iterations))
                if value is not None}

    def env(self, num_envs: int, **kwargs) -> RodManipulatorEnv:
        """A ``RodManipulatorEnv`` of ``num_envs`` worlds with these solver settings (seed 0)."""
        params = RodManipulatorParams.for_engine(self.engine, **self.solver())
        return RodManipulatorEnv(num_envs, seed=0, params=params, **kwargs)

    def env_config(self) -> EnvConfig:
        """The recipes' env config with these solver settings as task options."""
        options = {**self.solver(), "engine": self.engine}
        return EnvConfig(options=tuple(f"{name}={value}" for name, value in options.items()))


def measure(config: Config) -> dict:
    """Runs the grid (one world per lead and radius) and returns every world's result and the largest rotation."""
    started = time.perf_counter()
    tip_map = fit_tip_map()
    grid = [(lead, radius) for lead in config.leads for radius in config.radii]
    n = len(grid)
    lead = torch.tensor([g[0] for g in grid], dtype=torch.float64)
    radius = torch.tensor([g[1] for g in grid], dtype=torch.float64)
    env = config.env(n, max_episode_steps=10_000)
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
        "command": "OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py", "config": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()},
        "tip_map": tip_map, "grasp_actions": grasp_actions,
        "largest_single_grasp_rotation_deg": best_world["single_grasp_rotation_deg"],
        "largest_at": {"lead_deg": best_world["lead_deg"], "radius_mm": best_world["radius_mm"],
                       "stop": best_world["stop"]},
        f"largest_within_{config.episode_actions}_actions_deg": best_episode[
            f"within_{config.episode_actions}_actions_deg"],
        "seconds": round(time.perf_counter() - started, 1), "worlds": worlds,
    }


def play_regrasp(env, goal: float, lead, radius, release, tip_map, regrasp: str = "expert",
                 frames: list | None = None) -> dict[str, torch.Tensor]:
    """One episode per world toward ``goal`` [deg] played by the scripted ``GraspAndTurn`` (grasp, turn, regrasp
    ``Config.regrasp_by`` once tot_ang passes ``release`` [deg], turn on; ``lead`` [deg], ``radius`` [mm],
    ``release``: [N] float64). Returns per world the angle and node after every action [N, T], the phase (0 grasp,
    1 turn, 2 regrasp, 3 second turn) of every action, and the actions of the first success and of the first
    divergence (the env resets a diverged world, with a new goal: the bar was thrown out of the scene; -1: none)."""
    n = len(lead)
    script = GraspAndTurn(lead, radius, release, regrasp_by=regrasp, tip_map=tip_map)
    out = env.reset_tensors(goal=torch.full((n,), goal))
    first_success = torch.full((n,), -1, dtype=torch.long)
    first_diverged = torch.full((n,), -1, dtype=torch.long)
    angles, nodes, phases, centres = [], [], [], []
    for action_index in range(env.max_episode_steps):
        decided = script(TensorDict({"observation": out["observation"], "contact": out["contact"]}, [n]))
        out = env.step_tensors(decided["action"])
        if frames is not None:
            frames.append(env.render(0))
        angles.append(out["bar_angle"].flatten().double())
        nodes.append(out["contact"].clone())
        phases.append(decided["script", "phase"])
        centres.append(out["observation"][:, 18:20].double() * XY_SCALE)
        first_diverged = torch.where((first_diverged < 0) & out["diverged"].flatten(), action_index, first_diverged)
        solved = out["success"].flatten() & (first_diverged < 0)  # a diverged world was reset with a new goal
        first_success = torch.where((first_success < 0) & solved, action_index, first_success)
    return {"angle": torch.stack(angles, 1), "node": torch.stack(nodes, 1), "phase": torch.stack(phases, 1),
            "centre": torch.stack(centres, 1), "first_success": first_success, "first_diverged": first_diverged}


def measure_regrasp(config: Config) -> dict:
    """Runs the regrasp grid (one world per lead, radius and release angle); with ``gif``, replays one world alone
    and renders it."""
    started = time.perf_counter()
    tip_map = fit_tip_map()
    grid = [(lead, radius, release) for lead in config.regrasp_leads for radius in config.regrasp_radii
            for release in config.release_angles]
    lead, radius, release = (torch.tensor(column, dtype=torch.float64) for column in zip(*grid, strict=True))
    env = config.env(len(grid))
    trace = play_regrasp(env, config.regrasp_goal, lead, radius, release, tip_map, config.regrasp_by)
    turned = torch.diff(trace["angle"], dim=1, prepend=torch.zeros(len(grid), 1, dtype=torch.float64)).abs()
    before_divergence = torch.arange(turned.shape[1])[None] < torch.where(
        trace["first_diverged"] >= 0, trace["first_diverged"], turned.shape[1])[:, None]
    untouched_turn = torch.where((trace["node"] == 0) & (trace["phase"] == 2) & before_divergence, turned,
                                 0.0).amax(1)
    worlds = []
    for world, (world_lead, world_radius, world_release) in enumerate(grid):
        success_at, diverged_at = int(trace["first_success"][world]), int(trace["first_diverged"][world])
        end = success_at + 1 if success_at >= 0 else diverged_at if diverged_at >= 0 else trace["angle"].shape[1]
        regrasp = (trace["phase"][world, :end] == 2).nonzero().flatten()
        moved = 0.0
        if len(regrasp):
            centre = trace["centre"][world]
            moved = float((centre[int(regrasp[-1])] - centre[max(int(regrasp[0]) - 1, 0)]).norm())
        worlds.append({
            "lead_deg": world_lead, "radius_mm": world_radius, "release_deg": world_release,
            "solved_at_action": success_at + 1 if success_at >= 0 else None,
            "diverged_at_action": diverged_at + 1 if diverged_at >= 0 else None,
            "final_angle_deg": round(float(trace["angle"][world, end - 1]), 2),
            "regrasp_untouched_turn_deg": round(float(untouched_turn[world]), 2),
            "regrasp_bar_moved_mm": round(moved, 1),
            "angle_trace_deg": [round(v, 2) for v in trace["angle"][world, :end].tolist()],
            "node_trace": trace["node"][world, :end].tolist(), "phase_trace": trace["phase"][world, :end].tolist(),
        })
    solved = [w for w in worlds if w["solved_at_action"] is not None]
    if config.gif is not None:
        from cgraph_envs.rod_manipulator.render import write_episode

        shown = worlds[config.gif_world]
        replay = config.env(1)
        frames = [replay.render(0)]
        settings = [torch.tensor([shown[key]], dtype=torch.float64) for key in ("lead_deg", "radius_mm", "release_deg")]
        replayed = play_regrasp(replay, config.regrasp_goal, *settings, tip_map, config.regrasp_by, frames=frames)
        shown["replay_final_angle_deg"] = round(float(replayed["angle"][0, -1]), 2)
        write_episode(frames, config.gif, fps=4.0)
    return {
        "date": time.strftime("%Y-%m-%d"), "machine": platform.platform(), "processor": platform.processor(),
        "command": f"OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --regrasp --regrasp-by "
                   f"{config.regrasp_by}" + "".join(f" --{k} {v}" for k, v in config.solver().items()), "config": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()},
        "tip_map": tip_map, "goal_deg": config.regrasp_goal, "solved_worlds": len(solved), "worlds_run": len(worlds),
        "seconds": round(time.perf_counter() - started, 1), "worlds": worlds,
    }


def _evaluation_header(config: Config, flag: str, started: float) -> dict:
    """What every fixed-episode measurement records about itself (``flag``: its command-line switch)."""
    episodes = "" if config.demonstrator_episodes == Config.demonstrator_episodes else \
        f" --demonstrator-episodes {config.demonstrator_episodes}"
    episodes += "".join(f" --{name} {value}" for name, value in config.solver().items())
    episodes += "" if config.engine == "vbd" else f" --engine {config.engine}"
    return {"date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
            "command": f"OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py {flag}{episodes}",
            "episodes": config.demonstrator_episodes, "eval_seed": TrainerConfig.eval_seed,
            "seconds": round(time.perf_counter() - started, 1)}


def _evaluate(controller, base, task) -> dict:
    """``controller`` on the trainer's fixed evaluation episodes of ``base``: scores, success per goal class and the
    task's episode metrics."""
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer(base.device)))
    scores, episodes, _ = rollout(controller, env, seed=TrainerConfig.eval_seed, max_steps=base.max_episode_steps)
    by_class = {name: float(episodes["success"][mask].float().mean())
                for name, mask in task.goal_classes(episodes["observation"][:, 0]).items() if bool(mask.any())}
    return {**scores, "success_by_goal": by_class, "metrics": task.episode_metrics(episodes)}


def measure_demonstrator(config: Config) -> dict:
    """The task's demonstrator as the one internal agent of a one-node graph, on the trainer's fixed evaluation
    episodes: success rate, per goal class and the task's episode metrics."""
    started = time.perf_counter()
    task = cgraph_envs.make_task("rod_manipulator")
    base = make_env(task, config.env_config(), config.demonstrator_episodes, seed=0)
    controller = one_node_controller(task.demonstrator.make(base), action_spec=base.action_spec)
    scores = _evaluate(controller, base, task)
    return {**_evaluation_header(config, "--demonstrator", started), **scores}


def measure_turn_rule(config: Config) -> dict:
    """The graph agent of ``--internal turn`` with a hand-set rule in the Evaluators' place (``ReconfigureOnce``: the
    approach from node 0, one reconfiguration from a turned grasp past each ``--turn-rule-releases`` angle), on the
    trainer's fixed evaluation episodes: what a learned Evaluator can reach with these agents."""
    started = time.perf_counter()
    task = cgraph_envs.make_task("rod_manipulator")
    rows = []
    for release in config.turn_rule_releases:
        base = make_env(task, config.env_config(), config.demonstrator_episodes, seed=0)
        graph = ConfigurationGraph(task.neighbours, identifier_dim=1, names=task.node_names)
        rule = make_evaluator_rule(base, release=release)  # the task's rule (its warm-up offer) at this release
        controller = HierarchicalController(graph, task.selectors["contact"](base), rule,
                                            [task.internal_agents["turn"].make(base)] * graph.num_nodes,
                                            [task.external_agents["expert"].make(base)] * graph.num_nodes,
                                            action_spec=base.action_spec)
        rows.append({"release_deg": release, **_evaluate(controller, base, task)})
    return {**_evaluation_header(config, "--turn-rule", started), "rows": rows}


RELEASES = {
    "open at the bar": [squeeze_action(0.7, BASE, CENTRED_PITCH)] * 2,
    "unlean, then open": [squeeze_action(0.33, BASE, CENTRED_PITCH, lean=0.1),
                          squeeze_action(0.33, BASE, CENTRED_PITCH)] + [
                          squeeze_action(roll, BASE, CENTRED_PITCH) for roll in (0.45, 0.6, 0.7)],
    "open slowly": [squeeze_action(0.33 + 0.05 * k, BASE, CENTRED_PITCH, lean=max(0.2 - 0.05 * k, 0.0))
                    for k in range(1, 9)],
    "closed pose, lift": list(LIFT),
    "expert option": None,
}
"""Ways of letting go of the bar, each followed by two actions of the open pose lifted to 0 mm. ``"expert option"``:
the authors' code's expert trajectory of the node the bar is held in, toward a larger angle (eight actions)."""


def measure_release(config: Config) -> dict:
    """Per release style (``RELEASES``), right after the squeeze grasp and after ``release_turns`` turn actions: the
    bar's peak angular speed while the fingers let go and how far its centre moved (one world each)."""
    tip_map = fit_tip_map()
    names = list(RELEASES)
    rows = []
    for turns in (0, config.release_turns):
        env = config.env(len(names), max_episode_steps=10_000)
        env.reset_tensors(goal=torch.full((len(names),), 359.0))
        bars = np.arange(len(names)) * env.sim.layout.bodies_per_world + env.sim.layout.bar_body
        for action in SQUEEZE_GRASP:
            out = env.step_tensors(torch.tensor([action] * len(names)))
        for _ in range(turns):
            observation = out["observation"].double()
            out = env.step_tensors(turn_action(observation[:, 18:20] * XY_SCALE,
                                               torch.deg2rad(observation[:, 21] + 75.0),
                                               torch.full((len(names),), 21.0, dtype=torch.float64), tip_map))
        before, start = out["bar_angle"].flatten().clone(), env.sim.state.body_q.numpy()[bars, :3].copy()
        out_node = out["contact"].flatten().clone()
        expert = expert_table()[out["contact"].flatten(), 0].repeat_interleave(EXPERT_HOLD, 1).tolist()
        sequences = [(RELEASES[name] or expert[world]) + [squeeze_action(0.7, -1.0)] * 2
                     for world, name in enumerate(names)]
        peak = np.zeros(len(names))
        for step in range(max(map(len, sequences))):
            action = [sequence[min(step, len(sequence) - 1)] for sequence in sequences]
            out = env.step_tensors(torch.tensor(action))
            peak = np.maximum(peak, np.abs(env.sim.state.body_qd.numpy()[bars, 3:]).max(1))
        moved = np.linalg.norm(env.sim.state.body_q.numpy()[bars, :3] - start, axis=1) / MM
        for world, name in enumerate(names):
            rows.append({"turn_actions": turns, "release": name, "node": int(out_node[world]),
                         "angle_before_deg": round(float(before[world]), 1),
                         "angle_after_deg": round(float(out["bar_angle"][world]), 1),
                         "peak_angular_speed_rad_s": round(float(peak[world]), 1),
                         "bar_moved_mm": round(float(moved[world]), 1)})
    return {"date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
            "command": "OMP_NUM_THREADS=1 python recipes/studies/measure_rod_single_grasp.py --release-study",
            "rows": rows}


def print_table(columns: list[str], rows: list[list]) -> None:
    """A markdown table; a column title ending in ":" is left-aligned (text), the others right-aligned."""
    print("| " + " | ".join(title.rstrip(":") for title in columns) + " |")
    print("|" + "".join("---|" if title.endswith(":") else "---:|" for title in columns))
    for row in rows:
        print("| " + " | ".join(str(cell) for cell in row) + " |")


def main(config: Config) -> dict:
    if config.turn_rule:
        result = measure_turn_rule(config)
        print_table(["release [deg]", "success", *result["rows"][0]["success_by_goal"], "beyond one grasp",
                     "reconfigurations per solved episode"],
                    [[f"{row['release_deg']:.0f}", f"{row['success_rate']:.2f}",
                      *(f"{v:.2f}" for v in row["success_by_goal"].values()),
                      f"{row['metrics']['success_beyond_single_grasp']:.2f}",
                      f"{row['metrics'].get('reconfigurations_per_solved_episode', 0.0):.2f}"]
                     for row in result["rows"]])
        _write(result, config.output)
        return result
    if config.demonstrator:
        result = measure_demonstrator(config)
        print(json.dumps({k: v for k, v in result.items() if k != "metrics"}, indent=1))
        print(json.dumps(result["metrics"], indent=1))
        _write(result, config.output)
        return result
    if config.release_study:
        result = measure_release(config)
        print_table(["turn actions", "node", "release:", "bar angle before -> after [deg]:",
                     "peak angular speed [rad/s]", "bar moved [mm]"],
                    [[row["turn_actions"], row["node"], row["release"],
                      f"{row['angle_before_deg']} -> {row['angle_after_deg']}", row["peak_angular_speed_rad_s"],
                      row["bar_moved_mm"]] for row in result["rows"]])
        _write(result, config.output)
        return result
    if config.regrasp:
        result = measure_regrasp(config)
        print_table(["lead [deg]", "radius [mm]", "release [deg]", "solved at action", "diverged at action",
                     "final angle [deg]", "largest untouched turn in the regrasp [deg]",
                     "bar moved in the regrasp [mm]"],
                    [[f"{w['lead_deg']:.0f}", f"{w['radius_mm']:.0f}", f"{w['release_deg']:.0f}",
                      w["solved_at_action"] or "-", w["diverged_at_action"] or "-", f"{w['final_angle_deg']:.1f}",
                      f"{w['regrasp_untouched_turn_deg']:.1f}", f"{w['regrasp_bar_moved_mm']:.1f}"]
                     for w in result["worlds"]])
        print(f"goal {result['goal_deg']:.0f} deg solved by {result['solved_worlds']} of {result['worlds_run']} "
              f"scripted regrasp episodes ({result['seconds']} s)")
        _write(result, config.output)
        return result
    result = measure(config)
    key = f"within_{config.episode_actions}_actions_deg"
    print(f"tip map: {result['tip_map']}")
    print_table(["lead [deg]", "radius [mm]", "single-grasp rotation [deg]",
                 f"within {config.episode_actions} actions [deg]", "largest step [deg]", "stop:"],
                [[f"{w['lead_deg']:.0f}", f"{w['radius_mm']:.0f}", f"{w['single_grasp_rotation_deg']:.1f}",
                  f"{w[key]:.1f}", f"{w['largest_step_deg']:.1f}", w["stop"]] for w in result["worlds"]])
    print(f"largest single-grasp rotation: {result['largest_single_grasp_rotation_deg']:.1f} deg at "
          f"{result['largest_at']}; within {config.episode_actions} actions: {result['largest_' + key]:.1f} deg "
          f"({result['seconds']} s)")
    _write(result, config.output)
    return result


def _write(result: dict, output: Path | None) -> None:
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Config))
