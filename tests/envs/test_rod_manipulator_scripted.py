"""The scripted RodManipulator controller (envs/rod_manipulator/scripted.py): its phases, its tip map, and the
task's demonstrator on the real simulator's fixed evaluation episodes."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP
from cgraph_envs.rod_manipulator.scripted import TIP_MAP, GraspAndTurn, fit_tip_map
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
    recipe = load_recipe("measure_rod_single_grasp.py")
    result = recipe.measure_demonstrator(recipe.Config(demonstrator=True, demonstrator_episodes=24))
    assert result["success_rate"] >= 0.6, result
    assert result["metrics"]["reconfigurations_per_solved_episode"] > 0.0, result["metrics"]
    assert result["metrics"]["options_per_episode"] == 0.0  # the script plays the expert table itself
