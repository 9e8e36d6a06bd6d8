"""The RodManipulator grasp measurements (recipes/studies/measure_rod_single_grasp.py) on the real simulator: how to
let go of the bar, and a reconfiguration by the expert option that reaches 280 degrees."""

from __future__ import annotations

import pytest
from recipe_loader import load_recipe


@pytest.fixture(scope="module")
def recipe():
    return load_recipe("studies/measure_rod_single_grasp.py")


def test_letting_go_leaves_the_bar_in_place_after_the_grasp_and_when_lifted_in_the_closed_pose(recipe):
    """Right after the squeeze grasp every release style leaves the bar where it is (the expert option turns it in
    place); after four fast turn actions lifting the fingers in the closed pose still does
    (docs/envs/rod_manipulator.md#limitations: opening them flings it)."""
    rows = recipe.measure_release(recipe.Config(release_turns=4))["rows"]
    assert {row["release"] for row in rows} == set(recipe.RELEASES)
    for row in rows:
        if row["turn_actions"] == 0:
            assert row["bar_moved_mm"] < 1.0, row
            assert row["peak_angular_speed_rad_s"] < 1.0 or row["release"] == "expert option", row  # it turns it
    lift = next(row for row in rows if row["turn_actions"] == 4 and row["release"] == "closed pose, lift")
    assert lift["angle_before_deg"] > 90.0, lift  # the turn did turn the bar
    assert lift["bar_moved_mm"] < 20.0 and abs(lift["angle_after_deg"] - lift["angle_before_deg"]) < 30.0, lift


def test_the_expert_option_reconfigures_the_grasp_and_the_bar_turns_on_to_280_degrees(recipe):
    """One scripted episode (squeeze grasp, turn past 150 degrees, the reference's expert option of the held node,
    turn on with the fingers on the other faces): the phases follow in order, the expert lifts the fingers (node 0)
    and lands them in node 2 (the graph's edge 3 -> 2) without moving the bar, and the 280-degree goal is solved
    within the episode."""
    settings = {"regrasp": True, "regrasp_leads": (75.0,), "regrasp_radii": (21.0,), "release_angles": (150.0,)}
    world = recipe.measure_regrasp(recipe.Config(**settings))["worlds"][0]
    phases, nodes = world["phase_trace"], world["node_trace"]
    assert phases[: len(recipe.SQUEEZE_GRASP)] == [0] * len(recipe.SQUEEZE_GRASP)
    assert all(later >= earlier for earlier, later in zip(phases, phases[1:], strict=False)) and 3 in phases
    reconfiguring = [node for node, phase in zip(nodes, phases, strict=True) if phase == 2]
    assert nodes[phases.index(2) - 1] == 3 and 0 in reconfiguring and nodes[phases.index(3)] == 2, (nodes, phases)
    assert world["regrasp_bar_moved_mm"] < 5.0 and world["diverged_at_action"] is None
    assert world["solved_at_action"] is not None and world["solved_at_action"] <= 30
    assert abs(world["final_angle_deg"] - 280.0) < 5.0


def test_first_layer_share_splits_the_goal_entry_from_the_positions():
    """recipes/studies/measure_rod_inputs.py's split on a known layer: goal row 0.1 and goal 300 give |pre-activation|
    30 per unit; positions all 1 and position rows 0.01 give 0.21 per unit."""
    import torch

    share = load_recipe("studies/measure_rod_inputs.py").first_layer_share
    weight = torch.full((23, 2), 0.01)
    weight[21] = 5.0  # tot_ang's row is left out of both sums
    weight[22] = 0.1
    observation = torch.ones(4, 23)
    observation[:, 22] = 300.0
    goal, positions = share(weight, observation)
    assert goal == pytest.approx(30.0) and positions == pytest.approx(0.21)
