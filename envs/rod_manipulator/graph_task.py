"""RodManipulator described to the kit: its graph, the collision Selector, exploration, expert options and goal classes.

Five nodes, one per contact configuration of the two fingers on the bar (docs/envs/rod_manipulator.md,
"Contact-configuration nodes"): 0 no useful contact, 1 and 2 finger 0 on the +n side (cross / no cross), 3 and 4
finger 0 on the -n side, with the authors' code's directed graph [[0, 4], [1, 4], [2], [3, 2], [4]]. The Selector is the
simulated contact label (a collision test, not learned); the external agents offered are the authors' code's expert
trajectories, played from the node and the direction (toward the goal) at their start.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Literal

import torch

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.expert import ExpertTrajectoryAgent
from cgraph_trl.modules.selector import LabelSelector
from cgraph_trl.task import AgentOffer, GraphTask, RecipeDefaults, UniformExploration

from .experts import EXPERT_HOLD, direction, expert_table
from .mdp import OBSERVATION_DIM, SUCCESS_TOLERANCE, fingers_lifted
from .scripted import ReconfigureOnce, make_demonstrator, make_turn_agent
from .study_methods import STUDY_METHODS

__all__ = ["METRIC_NAMES", "SINGLE_GRASP_ROTATION", "RodManipulatorOptions", "episode_metrics", "make_task",
           "turning_phases"]

NEIGHBOURS = ((0, 4), (1, 4), (2,), (3, 2), (4,))
NODE_NAMES = ("none", "cross_f1_top", "nocross_f1_top", "cross_f2_top", "nocross_f2_top")
GOAL_CLASSES = ((0.0, 90.0), (90.0, 180.0), (180.0, 270.0), (270.0, 360.0))
"""Goal ranges [deg] of the per-class success rates; the last one is beyond any single grasp's turn."""
SINGLE_GRASP_ROTATION = 206.5
"""The largest bar rotation [deg] one grasp gives on this simulator; goals from this plus the 5-degree tolerance up
need more than one grasp. How it was found: docs/envs/rod_manipulator.md#limitations."""
OBSERVATION_SCALE = (1.0,) * (OBSERVATION_DIM - 2) + (1.0 / 180.0, 1.0 / 180.0)
"""What the learned networks multiply the observation by: the positions are of order 1 already, tot_ang and the goal
(degrees, up to several hundred) come down to the same order (docs/method.md#decision-7-observation-scale)."""
TURN_THRESHOLD = 10.0
"""A contact phase (between two lifts) turns the bar when tot_ang changes by at least this [deg] across it."""


@dataclasses.dataclass(frozen=True)
class RodManipulatorOptions:
    """Environment options of the RodManipulator task (``--env.options key=value``)."""

    reference_floor_grouping: bool = False
    """the authors' code's collision groups: the floor does not collide with finger 1
    (docs/envs/rod_manipulator.md#collision-groups)"""
    distance_term: bool = True
    """the reward's distance term reward_dist / 4 (the authors' code's reward has it; false: 3 reward_ang alone)"""
    clip_angle_reward: bool = False
    """reward_ang clipped at -1, the untouched bar's value (not the authors' code's: turning the bar the wrong way then
    costs no more than not touching it)"""
    start: Literal["rest", "grasped"] = "rest"
    """where episodes start: "rest" (the paper's task) or "grasped", the fingers already holding the bar after the
    checks' squeeze grasp, tot_ang counted from there (a curriculum and a diagnosis, not the paper's task)"""
    substeps: int | None = None
    """solver substeps per action, the time step being 0.1 s / substeps (None: ``RodManipulatorParams``' default;
    docs/envs/rod_manipulator.md#convergence gives the settings that converge and their cost)"""
    iterations: int | None = None
    """the solver's accuracy: VBD iterations per substep or MuJoCo's iteration cap (None: the engine's default)"""
    engine: Literal["vbd", "mujoco"] = "vbd"
    """the simulator's engine: Newton's VBD or MuJoCo Warp (docs/envs/rod_manipulator.md#engines)"""
    contact_tolerance: float | None = None
    """the contact label's band: a finger-bar gap below this [mm] counts as contact (None:
    ``RodManipulatorParams.contact_tolerance``, 0.5; the authors' SOFA scene counts constraint rows up to its 5 mm
    alarm distance)"""


def make_env(num_envs: int, *, device: str | torch.device = "cpu", seed: int | None = None,
             features: frozenset[str] = frozenset(), blocks: int = 1, reference_floor_grouping: bool = False,
             distance_term: bool = True, clip_angle_reward: bool = False,
             start: Literal["rest", "grasped"] = "rest", substeps: int | None = None, iterations: int | None = None,
             engine: Literal["vbd", "mujoco"] = "vbd", contact_tolerance: float | None = None):
    """A batched ``RodManipulatorEnv``. Feature ``"reset_nonfinite"`` is accepted: this env always resets and flags
    a diverged world inside the step. ``engine``, ``substeps`` / ``iterations``: the solver's, None keeping the
    engine's default."""
    from .env import RodManipulatorEnv
    from .sim import RodManipulatorParams

    unknown = set(features) - {"reset_nonfinite"}
    if unknown:
        raise ValueError(f"RodManipulator offers the env feature 'reset_nonfinite' only, got {sorted(unknown)}")
    params = RodManipulatorParams.for_engine(engine, finger1_floor_contact=not reference_floor_grouping,
                                             substeps=substeps, iterations=iterations,
                                             contact_tolerance=contact_tolerance)
    return RodManipulatorEnv(num_envs, device=device, seed=seed, blocks=blocks, params=params, on_diverged="reset",
                             distance_term=distance_term, clip_angle_reward=clip_angle_reward, start=start)


def contact_selector(env) -> LabelSelector:
    """The contact-configuration node computed from the simulated finger-bar contacts."""
    return LabelSelector("contact", num_nodes=len(NEIGHBOURS))


RULE_RELEASE = 150.0
"""tot_ang [deg] from which the Evaluator rule reconfigures a turned grasp (chosen by the release-angle table of
docs/envs/rod_manipulator.md, "The turn as internal agent, and a hand-set Evaluator rule")."""


def make_evaluator_rule(env, *, release: float = RULE_RELEASE) -> ReconfigureOnce:
    """The hand-set Evaluator rule (approach from node 0, one reconfiguration past ``release`` toward goals beyond
    one grasp), for the warm-up's Evaluator demonstrations (``--collector.warmup rule``) and as the baseline a
    learned Evaluator is measured against."""
    graph = ConfigurationGraph(NEIGHBOURS, identifier_dim=1)
    return ReconfigureOnce(graph.neighbour_index, graph.neighbour_mask, release).to(env.device)


def make_expert_agent(env) -> ExpertTrajectoryAgent:
    """The authors' code's expert trajectories (four waypoints, each held two actions), on the env's device."""
    return ExpertTrajectoryAgent(expert_table(len(NEIGHBOURS)), hold=EXPERT_HOLD,
                                 direction_fn=direction).to(env.device)


def goal_classes(observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """The goal's range (read from the observation at reset, its last entry [deg])."""
    goal = observation[:, 22]
    return {f"{low:.0f}-{high:.0f}": (goal >= low) & (goal < high) for low, high in GOAL_CLASSES}


def _episode_states(episodes: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Every episode's observations before each action and after its last one, [E, T + 1, 23], and the mask of the
    states that belong to it (the first length + 1; the trace of a finished episode goes on in lock-step)."""
    observation = episodes["observation"]
    length = episodes["length"].long()
    steps = torch.arange(observation.shape[1] + 1)
    states = torch.cat([observation, observation[:, -1:]], dim=1).clone()
    states[torch.arange(len(length)), length] = episodes["final_observation"]
    return states, steps[None] <= length[:, None]


def turning_phases(states: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Contact phases that turned the bar, per episode [E] (int64).

    A state is *lifted* when both fingers' tip effectors are more than ``LIFT_CLEARANCE`` above the bar's top face
    (the fingers are clear of the bar: at rest, and in the lift of every expert trajectory). A contact phase is a run
    of states that are not lifted, between the lifted (or first / last) states around it; it turns the bar when
    tot_ang differs by at least ``TURN_THRESHOLD`` between those two states. Read from observations alone, so it
    applies to any agent (the SAC baseline has no contact nodes in its trace).

    Args:
        states: Observations [E, S, 23] (``_episode_states``).
        valid: The episode's states [E, S] (a prefix).
    """
    lifted = fingers_lifted(states) | ~valid
    angle = states[..., 21]
    count = torch.zeros(states.shape[0], dtype=torch.long)
    last = valid.sum(-1) - 1
    opened = angle[:, 0].clone()  # tot_ang where the current phase began (the lifted state before it)
    in_phase = ~lifted[:, 0]
    for step in range(1, states.shape[1]):
        starting = ~in_phase & ~lifted[:, step]
        opened = torch.where(starting, angle[:, step - 1], opened)
        in_phase = in_phase | starting
        ending = in_phase & (lifted[:, step] | (last == step))
        count += (ending & ((angle[:, step] - opened).abs() >= TURN_THRESHOLD)).long()
        in_phase = in_phase & ~ending
    return count


def episode_metrics(episodes: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """The task's evaluation quantities (``eval/<name>``), from the rollout trace.

    ``abs_error`` and ``abs_error/<class>``: mean |goal - final tot_ang| [deg], overall and per goal class;
    ``angle_reached``: mean over episodes of the largest |tot_ang| reached, ``angle_reached_max`` the largest of all;
    ``options_per_episode`` / ``options_per_solved_episode``: options started (rising edges of ``in_option``);
    ``reconfigurations_per_episode`` / ``..._per_solved_episode``: contact phases that turned the bar, minus one
    (:func:`turning_phases`: a grasp that turned the bar, both fingers lifted clear, another grasp that turned it);
    ``success_beyond_single_grasp``: the success rate on goals of at least ``SINGLE_GRASP_ROTATION`` + 5 degrees.
    Rates over an empty set are left out (TensorBoard takes finite numbers only).
    """
    states, valid = _episode_states(episodes)
    goal = episodes["observation"][:, 0, 22]
    final = episodes["final_observation"][:, 21]
    error = (goal - final).abs()
    solved = episodes["success"].bool()
    out = {"abs_error": float(error.mean())}
    for name, mask in goal_classes(episodes["observation"][:, 0]).items():
        if bool(mask.any()):
            out[f"abs_error/{name}"] = float(error[mask].mean())
    reached = torch.where(valid, states[..., 21].abs(), 0.0).amax(-1)
    out.update(angle_reached=float(reached.mean()), angle_reached_max=float(reached.max()))
    in_option = episodes["in_option"].bool() & valid[:, :-1]
    previous = torch.cat([torch.zeros_like(in_option[:, :1]), in_option[:, :-1]], dim=1)
    options = (in_option & ~previous).sum(-1).float()
    reconfigurations = (turning_phases(states, valid) - 1).clamp(min=0).float()
    out.update(options_per_episode=float(options.mean()),
               reconfigurations_per_episode=float(reconfigurations.mean()))
    if bool(solved.any()):
        out.update(options_per_solved_episode=float(options[solved].mean()),
                   reconfigurations_per_solved_episode=float(reconfigurations[solved].mean()))
    beyond = goal >= SINGLE_GRASP_ROTATION + SUCCESS_TOLERANCE
    if bool(beyond.any()):
        out["success_beyond_single_grasp"] = float(solved[beyond].float().mean())
    return out


METRIC_NAMES = ("abs_error", *(f"abs_error/{low:.0f}-{high:.0f}" for low, high in GOAL_CLASSES), "angle_reached",
                "angle_reached_max", "options_per_episode", "options_per_solved_episode",
                "reconfigurations_per_episode", "reconfigurations_per_solved_episode",
                "success_beyond_single_grasp")
"""The names :func:`episode_metrics` returns (TensorBoard's first screen charts them)."""


def episode_positions(observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """The cumulative bar angle and the goal along an episode [deg]."""
    return {"bar_angle": observation[:, 21], "goal": observation[:, 22]}


def make_task() -> GraphTask:
    """The RodManipulator graph task."""
    return GraphTask(
        name="rod_manipulator",
        make_env=make_env,
        neighbours=NEIGHBOURS,
        node_names=NODE_NAMES,
        selectors={"contact": contact_selector},
        label_keys={"accuracy": "contact"},
        selector_label_key="contact",
        exploration=UniformExploration(),
        internal_agents={"turn": AgentOffer(make=make_turn_agent, description="the demonstrator's scripted turn "
                                            "(the fingers led round the bar toward the goal), stateless")},
        external_agents={"expert": AgentOffer(make=make_expert_agent,
                                              description="the authors' code's expert reconfiguration trajectories")},
        demonstrator=AgentOffer(make=make_demonstrator, description="scripted squeeze grasp and turn, with one "
                                "reconfiguration by the expert option toward goals beyond one grasp"),
        evaluator_rule=AgentOffer(make=make_evaluator_rule, description="approach from no contact, one "
                                  "reconfiguration past 150 degrees toward goals beyond one grasp"),
        goal_classes=goal_classes,
        showcase_classes=("270-360",),
        episode_metrics=episode_metrics,
        metric_names=METRIC_NAMES,
        episode_positions=episode_positions,
        positions_label="angle [deg]",
        env_options=RodManipulatorOptions,
        observation_scale=OBSERVATION_SCALE,
        defaults=RecipeDefaults(selector="contact", internal="sac", external="expert", total_frames=200_000,
                                sac_total_frames=200_000),
        methods=STUDY_METHODS,
        gym_id="cgraph/RodManipulator-v0",
        docs="docs/envs/rod_manipulator.md",
    )
