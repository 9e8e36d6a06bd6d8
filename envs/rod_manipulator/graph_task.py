"""RodManipulator described to the kit: its graph, the collision Selector, exploration, expert options and goal classes.

Five nodes, one per contact configuration of the two fingers on the bar (docs/envs/rod_manipulator.md,
"Contact-configuration nodes"): 0 no useful contact, 1 and 2 finger 0 on the +n side (cross / no cross), 3 and 4
finger 0 on the -n side, with the reference's directed graph [[0, 4], [1, 4], [2], [3, 2], [4]]. The Selector is the
simulated contact label (a collision test, not learned); the external agents offered are the reference's expert
trajectories, played from the node and the direction (toward the goal) at their start.
"""

from __future__ import annotations

import dataclasses

import torch

from cgraph_trl.modules.expert import ExpertTrajectoryAgent
from cgraph_trl.modules.selector import LabelSelector
from cgraph_trl.task import AgentOffer, GraphTask, UniformExploration

from .experts import EXPERT_HOLD, direction, expert_table

__all__ = ["RodManipulatorOptions", "make_task"]

NEIGHBOURS = ((0, 4), (1, 4), (2,), (3, 2), (4,))
NODE_NAMES = ("none", "cross_f1_top", "nocross_f1_top", "cross_f2_top", "nocross_f2_top")
GOAL_CLASSES = ((0.0, 90.0), (90.0, 180.0), (180.0, 270.0), (270.0, 360.0))
"""Goal ranges [deg] of the per-class success rates; the last one is beyond any single grasp's turn."""


@dataclasses.dataclass(frozen=True)
class RodManipulatorOptions:
    """Environment options of the RodManipulator task (``--env.options key=value``)."""

    reference_floor_grouping: bool = False
    """the reference's collision groups: the floor does not collide with finger 1
    (docs/envs/rod_manipulator.md#collision-groups)"""


def make_env(num_envs: int, *, device: str | torch.device = "cpu", seed: int | None = None,
             features: frozenset[str] = frozenset(), reference_floor_grouping: bool = False):
    """A batched ``RodManipulatorEnv``. Feature ``"reset_nonfinite"`` is accepted: this env always resets and flags
    a diverged world inside the step."""
    from .env import RodManipulatorEnv
    from .sim import RodManipulatorParams

    unknown = set(features) - {"reset_nonfinite"}
    if unknown:
        raise ValueError(f"RodManipulator offers the env feature 'reset_nonfinite' only, got {sorted(unknown)}")
    params = RodManipulatorParams(finger1_floor_contact=not reference_floor_grouping)
    return RodManipulatorEnv(num_envs, device=device, seed=seed, params=params, on_diverged="reset")


def contact_selector(env) -> LabelSelector:
    """The contact-configuration node computed from the simulated finger-bar contacts."""
    return LabelSelector("contact", num_nodes=len(NEIGHBOURS))


def make_expert_agent(env) -> ExpertTrajectoryAgent:
    """The reference's expert trajectories (four waypoints, each held two actions), on the env's device."""
    return ExpertTrajectoryAgent(expert_table(len(NEIGHBOURS)), hold=EXPERT_HOLD,
                                 direction_fn=direction).to(env.device)


def goal_classes(observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """The goal's range (read from the observation at reset, its last entry [deg])."""
    goal = observation[:, 22]
    return {f"{low:.0f}-{high:.0f}": (goal >= low) & (goal < high) for low, high in GOAL_CLASSES}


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
        external_agents={"expert": AgentOffer(make=make_expert_agent,
                                              description="the reference's expert reconfiguration trajectories")},
        goal_classes=goal_classes,
        showcase_classes=("270-360",),
        episode_positions=episode_positions,
        positions_label="angle [deg]",
        env_options=RodManipulatorOptions,
        defaults={"selector": "contact", "internal": "sac", "external": "expert", "total_frames": 200_000},
        gym_id="cgraph/RodManipulator-v0",
        docs="docs/envs/rod_manipulator.md",
    )
