"""The scripted RodManipulator controller (envs/rod_manipulator/scripted.py): its phases, its tip map, and the
task's demonstrator on the real simulator's fixed evaluation episodes."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP
from cgraph_envs.rod_manipulator.scripted import (
    TIP_MAP,
    GraspAndTurn,
    ReconfigureOnce,
    ScriptedTurn,
    fit_tip_map,
    held_faces,
)
from recipe_loader import load_recipe
from tensordict import TensorDict


def _step(script: GraspAndTurn, angle: list[float], goal: list[float], is_init: list[bool] | None = None):
    n = len(angle)
    observation = torch.zeros(n, 23)
    observation[:, 21], observation[:, 22] = torch.tensor(angle), torch.tensor(goal)
    td = TensorDict({"observation": observation, "contact": torch.full((n,), 3)}, [n])
    if is_init is not None:
        td["is_init"] = torch.tensor(is_init).unsqueeze(-1)
    out = script(td)
    return out["action"], out["script", "phase"]


def test_the_script_grasps_turns_reconfigures_toward_far_goals_and_restarts_with_an_episode():
    """Eight grasp actions, then the turn; past the release angle the world whose goal is beyond regrasp_above plays
    the expert option (eight actions) and turns on, the other keeps turning; a new episode restarts the grasp."""
    script = GraspAndTurn(75.0, 21.0, 130.0, regrasp_above=200.0)
    for step in range(len(SQUEEZE_GRASP)):
        action, phase = _step(script, [0.0, 0.0], [280.0, 150.0])
        assert phase.tolist() == [0, 0]
        torch.testing.assert_close(action, torch.tensor([SQUEEZE_GRASP[step]] * 2))
    _, phase = _step(script, [10.0, 10.0], [280.0, 150.0])
    assert phase.tolist() == [1, 1]
    phases = [_step(script, [140.0, 140.0], [280.0, 150.0])[1].tolist() for _ in range(9)]
    assert phases[:8] == [[2, 1]] * 8 and phases[8] == [3, 1]
    action, phase = _step(script, [150.0, 150.0], [280.0, 150.0], is_init=[False, True])
    assert phase.tolist() == [3, 0] and torch.equal(action[1], torch.tensor(SQUEEZE_GRASP[0]))
    assert bool(((action >= -1.0) & (action <= 1.0)).all())


def test_the_script_rejects_bad_settings_and_observations():
    with pytest.raises(ValueError, match="regrasp_by"):
        GraspAndTurn(75.0, 21.0, 130.0, regrasp_by="twist")
    with pytest.raises(ValueError, match="lead must be finite"):
        GraspAndTurn(float("nan"), 21.0, 130.0)
    with pytest.raises(ValueError, match=r"observations \[N, 23\]"):
        GraspAndTurn(75.0, 21.0, 130.0)(TensorDict({"observation": torch.zeros(2, 5),
                                                    "contact": torch.zeros(2, dtype=torch.long)}, [2]))


def _finger_at(bearing_deg: list[float], angle: list[float]) -> torch.Tensor:
    """Observations with the bar centre at (10, -5) mm, tot_ang ``angle`` and finger 0's lower end 21 mm from the
    centre at ``bearing_deg`` (the turn's convention: 0 is +y, 90 is +x)."""
    bearing = torch.deg2rad(torch.tensor(bearing_deg, dtype=torch.float64))
    observation = torch.zeros(len(bearing_deg), 23, dtype=torch.float64)
    observation[:, 18:20] = torch.tensor([0.10, -0.05], dtype=torch.float64)
    observation[:, 0:2] = observation[:, 18:20] + 0.21 * torch.stack([torch.sin(bearing), torch.cos(bearing)], -1)
    observation[:, 21], observation[:, 22] = torch.tensor(angle, dtype=torch.float64), 300.0
    return observation


def test_the_faces_held_are_read_from_finger_0_about_the_bar():
    """Finger 0 at the bar's turned +y face, or up to the turn's lead ahead of it: 0; at the opposite face (after a
    reconfiguration), or a lead ahead of that: 180; the window follows tot_ang through whole turns."""
    lead = torch.tensor(75.0, dtype=torch.float64)
    cases = {(0.0, 0.0): 0, (75.0, 0.0): 0, (180.0, 0.0): 180, (255.0, 0.0): 180, (130.0, 100.0): 0,
             (280.0, 100.0): 180, (400.0 - 360.0, 400.0): 0, (220.0, 400.0): 180, (-20.0, 0.0): 0}
    observation = _finger_at([bearing for bearing, _ in cases], [angle for _, angle in cases])
    assert held_faces(observation, lead).tolist() == [float(v) for v in cases.values()]


def test_the_turn_agent_leads_the_held_faces_and_rejects_bad_input():
    """Stateless, the turn agent commands what the script commands in its turn phase where finger 0 holds the +y face,
    and in its second turn (the bar angle less 180) where it holds the other one; bad settings and shapes raise."""
    observation = _finger_at([30.0, 210.0], [50.0, 50.0]).float()
    action = ScriptedTurn(75.0, 21.0, near_goal_lead=(90.0, 40.0))(TensorDict({"observation": observation}, [2]))
    scripted = []
    for release, calls in ((1000.0, len(SQUEEZE_GRASP) + 1), (10.0, len(SQUEEZE_GRASP) + 10)):
        script = GraspAndTurn(75.0, 21.0, release, near_goal_lead=(90.0, 40.0))  # never / at once past release
        for _ in range(calls):
            out = script(TensorDict({"observation": observation, "contact": torch.full((2,), 3)}, [2]))
        scripted.append(out)
    assert scripted[0]["script", "phase"].tolist() == [1, 1] and scripted[1]["script", "phase"].tolist() == [3, 3]
    torch.testing.assert_close(action["action"][0], scripted[0]["action"][0])
    torch.testing.assert_close(action["action"][1], scripted[1]["action"][1])
    assert not torch.allclose(scripted[0]["action"][1], scripted[1]["action"][1])  # the faces matter
    with pytest.raises(ValueError, match="radius must be finite"):
        ScriptedTurn(75.0, float("inf"))
    with pytest.raises(ValueError, match=r"observations \[N, 23\]"):
        ScriptedTurn(75.0, 21.0)(TensorDict({"observation": torch.zeros(2, 9)}, [2]))


def test_the_turn_agent_waits_with_lifted_fingers_on_the_simulator():
    """At rest (both fingers clear of the bar) the turn agent holds the rest pose: five actions leave the state as
    it was, without a diverged world (the turn's lowered fingers would land on the bar's top face and press it into
    the floor, which the simulator flags as diverged and resets)."""
    from cgraph_envs import RodManipulatorEnv

    env = RodManipulatorEnv(2, seed=0)
    out = env.reset_tensors(goal=torch.tensor([30.0, 300.0]))
    rest = out["observation"].clone()
    turn = ScriptedTurn(75.0, 21.0)
    for _ in range(5):
        out = env.step_tensors(turn(TensorDict({"observation": out["observation"]}, [2]))["action"])
        assert not bool(out["diverged"].any())
    torch.testing.assert_close(out["observation"], rest, atol=1e-4, rtol=0.0)
    assert out["reward"].flatten().tolist() == pytest.approx([-3.0, -3.0], abs=1e-4)


def test_the_recorded_tip_map_is_the_simulators():
    """The demonstrator's hard-coded tip map agrees with a fresh fit on the simulator (within 1 % and 0.2 mm)."""
    fitted = fit_tip_map()
    assert fitted["k_x"] == pytest.approx(TIP_MAP["k_x"], rel=0.01)
    assert fitted["k_y"] == pytest.approx(TIP_MAP["k_y"], rel=0.01)
    assert fitted["y_0"] == pytest.approx(TIP_MAP["y_0"], abs=0.2)
    assert fitted["max_residual_mm"] < 1.5


def test_the_demonstrator_solves_most_evaluation_goals_and_reconfigures_for_the_far_ones():
    """On the trainer's first 24 fixed evaluation episodes the task's demonstrator solves at least 60 % (0.79
    measured on the AMD VM; 0.76 on 100 episodes, docs/results.md) and its solved episodes include reconfigurations."""
    recipe = load_recipe("studies/measure_rod_single_grasp.py")
    result = recipe.measure_demonstrator(recipe.Config(demonstrator=True, demonstrator_episodes=24))
    assert result["success_rate"] >= 0.6, result
    assert result["metrics"]["reconfigurations_per_solved_episode"] > 0.0, result["metrics"]
    assert result["metrics"]["options_per_episode"] == 0.0  # the script plays the expert table itself


def test_the_turn_agent_with_the_hand_set_rule_solves_most_evaluation_goals_through_options():
    """The graph agent of ``--internal turn`` with ``ReconfigureOnce`` (release 150 degrees) in the Evaluators' place,
    on the same 24 episodes: at least 60 % solved (0.81 on 100 episodes, docs/results.md), at least one option per
    episode on average (the approach), and the far goals solved by reconfiguring."""
    recipe = load_recipe("studies/measure_rod_single_grasp.py")
    result = recipe.measure_turn_rule(recipe.Config(turn_rule=True, turn_rule_releases=(150.0,),
                                                    demonstrator_episodes=24))
    (row,) = result["rows"]
    assert row["success_rate"] >= 0.6, row
    assert row["metrics"]["options_per_episode"] >= 1.0, row["metrics"]
    assert row["metrics"]["reconfigurations_per_solved_episode"] > 0.0, row["metrics"]
    assert row["metrics"]["success_beyond_single_grasp"] >= 0.5, row["metrics"]


def test_the_hand_set_rule_approaches_reconfigures_in_its_window_and_refuses_a_bad_window():
    """From node 0 the rule takes the approach; from node 3 it reconfigures only toward a goal beyond one grasp and
    with tot_ang in [release, regrasp_above); nodes without an edge out stay."""
    from cgraph_trl.graph import ConfigurationGraph

    graph = ConfigurationGraph([[0, 4], [1, 4], [2], [3, 2], [4]], identifier_dim=1)
    rule = ReconfigureOnce(graph.neighbour_index, graph.neighbour_mask, 150.0)
    node = torch.tensor([0, 3, 3, 3, 3, 2, 1])
    observation = torch.zeros(7, 23)
    observation[:, 21] = torch.tensor([0.0, 160.0, 140.0, 160.0, 250.0, 160.0, 199.0])
    observation[:, 22] = torch.tensor([100.0, 280.0, 280.0, 150.0, 280.0, 280.0, 300.0])
    out = rule(TensorDict({"node": node, "observation": observation}, [7]))
    assert out["evaluator", "goal"].tolist() == [4, 2, 3, 3, 3, 2, 4]
    torch.testing.assert_close(out["evaluator", "probs"].sum(-1), torch.ones(7))
    with pytest.raises(ValueError, match="release"):
        ReconfigureOnce(graph.neighbour_index, graph.neighbour_mask, 250.0)
