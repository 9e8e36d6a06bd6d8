"""RodManipulator's expert options driven by the kit's controller on the real simulator (no mock).

The HierarchicalController runs with the task's collision Selector (the simulated contact node), the task's expert
external agent, a scripted internal agent (the checks' squeeze grasp, then a scripted turn of the grasped bar) and an
Evaluator stub that stays until told to move, then picks the node's neighbour: the fixed-length expert option it
starts is committed (it crosses "no contact" in its lift) and must end in the node the graph's edge names. Also: the
task's episode metrics on a synthetic trace (regrasps counted from the observations)."""

from __future__ import annotations

import math

import pytest
import torch
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, squeeze_action
from cgraph_envs.rod_manipulator.graph_task import (
    SINGLE_GRASP_ROTATION,
    episode_metrics,
    make_task,
    turning_phases,
)
from cgraph_envs.rod_manipulator.mdp import XY_SCALE
from cgraph_envs.rod_manipulator.scripted import TIP_MAP, ReconfigureOnce, turn_action
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import HierarchicalController

TURN_LEAD, TURN_RADIUS = 60.0, 18.0
"""The scripted turn (recipes/studies/measure_rod_single_grasp.py's best lead [deg] and radius [mm])."""


class MoveWhenTold(TensorDictModuleBase):
    """An Evaluator stub: slot 0 (stay) until ``move[env]`` is set, then slot 1 (the first neighbour) where the node
    has one."""

    def __init__(self, graph: ConfigurationGraph, num_envs: int) -> None:
        super().__init__()
        self.neighbour_index, self.neighbour_mask = graph.neighbour_index, graph.neighbour_mask
        self.move = torch.zeros(num_envs, dtype=torch.bool)
        self.in_keys = ["node"]
        self.out_keys = [("evaluator", "probs"), ("evaluator", "slot"), ("evaluator", "goal"),
                         ("evaluator", "log_prob")]

    def forward(self, td):
        node = td.get("node")
        slot = (self.move & self.neighbour_mask[node, 1]).long()
        td.set(("evaluator", "probs"), torch.nn.functional.one_hot(slot, self.neighbour_index.shape[1]).float())
        td.set(("evaluator", "slot"), slot)
        td.set(("evaluator", "goal"), self.neighbour_index[node, slot])
        td.set(("evaluator", "log_prob"), torch.zeros(node.shape))
        return td


class ScriptedInternal(TensorDictModuleBase):
    """The internal agent of every node: the squeeze grasp (one action per call), then, in the envs whose ``turn``
    is set, the scripted turn (the fingers' lower ends led round the bar centre), else the grasp's last pose."""

    def __init__(self, num_envs: int) -> None:
        super().__init__()
        self.calls = 0
        self.turn = torch.zeros(num_envs, dtype=torch.bool)
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td):
        observation = td.get("observation").double()
        grasp = torch.tensor(SQUEEZE_GRASP[min(self.calls, len(SQUEEZE_GRASP) - 1)]).expand(len(observation), 9)
        turn = turn_action(observation[:, 18:20] * XY_SCALE, torch.deg2rad(observation[:, 21] + TURN_LEAD),
                           torch.full((len(observation),), TURN_RADIUS, dtype=torch.float64), TIP_MAP)
        action = torch.where(self.turn[:, None] & (self.calls >= len(SQUEEZE_GRASP)), turn, grasp.float())
        td.set("action", action)
        self.calls += 1
        return td


def _rig(num_envs: int, goals: list[float]):
    task = make_task()
    base = task.make_env(num_envs, seed=0)
    graph = ConfigurationGraph(task.neighbours, identifier_dim=4, names=task.node_names)
    evaluator, internal = MoveWhenTold(graph, num_envs), ScriptedInternal(num_envs)
    expert = task.external_agents["expert"].make(base)
    controller = HierarchicalController(graph, task.selectors["contact"](base), evaluator, [internal] * 5,
                                        [expert] * 5, action_spec=base.action_spec)
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer()))
    td = env.reset()
    for key, value in base.reset_tensors(goal=torch.tensor(goals)).items():  # pin the goals (the primer's keys stay)
        td.set(key, value)
    return controller, evaluator, internal, env, td


def _step(controller, env, td):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = controller(td)
    record = {"node": td["node"].clone(), "active": td["option", "active"].clone(),
              "start": td["option", "start_node"].clone(), "goal": td["option", "goal"].clone()}
    td = env.step(td)
    return step_mdp(td), record


def _option_outcomes(records, next_nodes):
    """Per env: (start node, goal node, node the option ended in, its length) of the first option run."""
    outcomes = []
    for env_index in range(len(next_nodes[0])):
        active = [r["active"][env_index].item() for r in records]
        if True not in active:
            outcomes.append(None)
            continue
        first = active.index(True)
        last = first
        while last + 1 < len(active) and active[last + 1]:
            last += 1
        outcomes.append((records[first]["start"][env_index].item(), records[first]["goal"][env_index].item(),
                         next_nodes[last][env_index].item(), last - first + 1))
    return outcomes


@pytest.mark.slow
def test_expert_options_change_the_node_as_the_graph_says():
    """Three worlds driven by the controller with the collision Selector:
    - world 0 (goal -30: direction -1) starts without contact: the Evaluator moves at once, the approach option
      (0 -> 4) plays and ends in node 4;
    - world 1 squeezes the bar (node 1, "cross, finger 1 on top"), then moves: the option 1 -> 4 lifts the fingers
      (node 0 on the way), swaps their sides and ends in node 4;
    - world 2 squeezes the bar and turns it past 90 degrees, where the same grasp reads node 3 (the bar's ends swap
      their x order), then moves: the option 3 -> 2 ends in node 2.
    Each option is committed: it runs through node 0 and ends at its goal node within its 8 actions."""
    controller, evaluator, internal, env, td = _rig(3, [-30.0, 280.0, 280.0])
    internal.turn[2] = True
    evaluator.move[0] = True
    records, next_nodes = [], []
    for step in range(60):
        if step == len(SQUEEZE_GRASP):
            assert td["contact"][1].item() == 1, "the squeeze grasp lands in node 1"
            evaluator.move[1] = True
        if not evaluator.move[2] and td["contact"][2].item() == 3 and td["bar_angle"][2].item() > 95.0:
            internal.turn[2], evaluator.move[2] = False, True
        td, record = _step(controller, env, td)
        records.append(record)
        next_nodes.append(td["contact"].clone())
        if all(_option_outcomes(records, next_nodes)) and not any(r for r in td["option", "active"].tolist()):
            break
    outcomes = _option_outcomes(records, next_nodes)
    assert outcomes[0] is not None and outcomes[0][:3] == (0, 4, 4) and outcomes[0][3] <= 8, outcomes
    assert outcomes[1] is not None and outcomes[1][:3] == (1, 4, 4) and outcomes[1][3] <= 8, outcomes
    assert outcomes[2] is not None and outcomes[2][:3] == (3, 2, 2) and outcomes[2][3] <= 8, outcomes
    # the reconfigurations are committed: they pass through "no contact" (the lift) and keep playing
    for world in (1, 2):
        active_nodes = [r["node"][world].item() for r in records if r["active"][world]]
        assert 0 in active_nodes[1:], active_nodes
    assert controller.options_reached_goal.item() >= 3  # (a world that loses its grasp later may start another)


@pytest.mark.slow
def test_turn_agent_and_expert_options_solve_one_grasp_and_one_reconfiguration():
    """The task's ``turn`` internal agent (the demonstrator's turn, stateless) in every node, the expert options, the
    collision Selector, and the hand-set rule ``ReconfigureOnce`` in the Evaluators' place: approach from node 0,
    reconfigure once from node 3 past 150 degrees toward a goal beyond one grasp. A 150-degree goal is solved with the
    approach alone; 280 degrees (beyond the 206.5 of one grasp) by the approach, the turn, the option 3 -> 2 (lifting
    through node 0) and the turn on the other faces, within the episode's 30 actions."""
    task = make_task()
    base = task.make_env(2, seed=0)
    graph = ConfigurationGraph(task.neighbours, identifier_dim=4, names=task.node_names)
    controller = HierarchicalController(graph, task.selectors["contact"](base),
                                        ReconfigureOnce(graph.neighbour_index, graph.neighbour_mask, 150.0),
                                        [task.internal_agents["turn"].make(base)] * 5,
                                        [task.external_agents["expert"].make(base)] * 5, action_spec=base.action_spec)
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer()))
    td = env.reset()
    for key, value in base.reset_tensors(goal=torch.tensor([150.0, 280.0])).items():
        td.set(key, value)
    records, solved_at = [], [None, None]
    for step in range(base.max_episode_steps):
        td, record = _step(controller, env, td)
        records.append(record)
        for world in range(2):
            if solved_at[world] is None and bool(td["success"][world]):
                solved_at[world] = step
    assert solved_at[0] is not None and solved_at[1] is not None, solved_at
    option_starts = [[r["start"][w].item() for r in records[:solved_at[w] + 1] if r["active"][w]] for w in range(2)]
    assert set(option_starts[0]) == {0}, option_starts  # the approach only
    assert set(option_starts[1]) == {0, 3}, option_starts  # the approach, then the reconfiguration 3 -> 2
    in_regrasp = [(r["node"][1].item(), r["goal"][1].item()) for r in records if r["active"][1] and r["start"][1] == 3]
    assert (0, 2) in in_regrasp, in_regrasp  # it lifts through node 0 toward node 2
    assert records[solved_at[1]]["node"][1].item() in (2, 3), "the second grasp, on the other faces"


def _trace(angles: list[float], lifted: list[bool], goal: float = 280.0) -> dict[str, torch.Tensor]:
    """A one-episode rollout trace with the given tot_ang and lift state at each of its states (the last one is the
    state after the last action)."""
    states = torch.zeros(len(angles), 23)
    states[:, 20] = -142.5 / 150.0
    states[:, [2, 11]] = torch.tensor([[-120.0 if up else -148.0] * 2 for up in lifted]) / 150.0
    states[:, 21], states[:, 22] = torch.tensor(angles), goal
    return {"observation": states[None, :-1], "final_observation": states[None, -1],
            "in_option": torch.zeros(1, len(angles) - 1, dtype=torch.bool), "node": torch.zeros(1, len(angles) - 1),
            "length": torch.tensor([len(angles) - 1.0]), "success": torch.tensor([abs(goal - angles[-1]) < 5])}


def test_regrasps_are_turning_phases_between_lifts():
    """Grasp-turn, lift, grasp-turn counts one reconfiguration; a lift around a phase that does not turn the bar, or
    a single long turn, counts none; the phases are read from the fingers' height over the bar's top."""
    up, down = True, False
    one = _trace([0, 0, 30, 90, 90, 90, 150, 278], [up, down, down, down, up, down, down, down])
    assert turning_phases(*_episode(one)).item() == 2
    metrics = episode_metrics(one)
    assert metrics["reconfigurations_per_episode"] == 1.0 and metrics["reconfigurations_per_solved_episode"] == 1.0
    assert metrics["abs_error"] == pytest.approx(2.0) and metrics["angle_reached_max"] == pytest.approx(278.0)
    assert metrics["success_beyond_single_grasp"] == 1.0 and 280 >= SINGLE_GRASP_ROTATION + 5
    idle = _trace([0, 0, 3, 3, 5, 5], [up, down, down, up, down, down])
    assert episode_metrics(idle)["reconfigurations_per_episode"] == 0.0
    single = _trace([0, 0, 50, 100, 150], [up, down, down, down, down], goal=150.0)
    assert episode_metrics(single)["reconfigurations_per_episode"] == 0.0
    assert "success_beyond_single_grasp" not in episode_metrics(single)


def _episode(trace):
    from cgraph_envs.rod_manipulator.graph_task import _episode_states

    return _episode_states(trace)


def test_options_are_counted_by_their_starts():
    """Options per episode are the rising edges of in_option within the episode."""
    trace = _trace([0.0] * 9, [True] * 9)
    trace["in_option"][0] = torch.tensor([False, True, True, False, True, True, True, False])
    assert episode_metrics(trace)["options_per_episode"] == 2.0
    assert math.isfinite(episode_metrics(trace)["abs_error/270-360"])


def test_the_reward_without_its_distance_term():
    """distance_term=false drops reward_dist: at rest (sensors 28.5 mm from the axis) both rewards are -3; with the
    fingers lifted only the reference reward is lower."""
    task = make_task()
    with_term = task.make_env(1, seed=0)
    without = task.make_env(1, seed=0, distance_term=False)
    lift = torch.tensor([squeeze_action(0.7, -1.0)])
    for env in (with_term, without):
        env.reset_tensors(goal=torch.tensor([90.0]))
    rewards = [env.step_tensors(lift)["reward"].item() for env in (with_term, without)]
    assert rewards[1] == pytest.approx(-3.0, abs=1e-5) and rewards[0] < -3.0 - 0.01


def test_the_approach_lands_in_mirror_nodes_for_the_two_directions():
    """From rest the approach (node 0's row) ends in node 4 toward a smaller angle (dir -1) and in its mirror image,
    node 2, toward a larger one (dir +1), turning the bar by opposite angles (docs/envs/rod_manipulator.md#expert-
    trajectories: the graph's edge 0 -> 4 is the option's target in both cases)."""
    from cgraph_envs.rod_manipulator.experts import EXPERT_HOLD, direction, expert_table

    env = make_task().make_env(2, seed=0)
    out = env.reset_tensors(goal=torch.tensor([90.0, -30.0]))
    plan = expert_table()[torch.zeros(2, dtype=torch.long), direction(out["observation"])]
    for action in plan.repeat_interleave(EXPERT_HOLD, 1).unbind(1):
        out = env.step_tensors(action)
    assert out["contact"].flatten().tolist() == [2, 4]
    turned = out["bar_angle"].flatten()
    assert turned[0] > 5.0 and turned[1] < -5.0 and abs(turned[0] + turned[1]) < 2.0, turned
