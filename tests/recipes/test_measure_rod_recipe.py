"""The RodManipulator grasp measurements (recipes/measure_rod_single_grasp.py) on the real simulator: how to let go
of the bar, and the scripted regrasp episode's bookkeeping."""

from __future__ import annotations

import pytest
from recipe_loader import load_recipe


@pytest.fixture(scope="module")
def recipe():
    return load_recipe("measure_rod_single_grasp.py")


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


def test_the_regrasp_episode_records_its_phases_in_order(recipe):
    """One scripted regrasp episode: 30 actions, phases 0 -> 1 -> 2 (-> 3) never going back, the first grasp of the
    squeeze grasp's length, and a solved or diverged action only inside the episode."""
    config = recipe.Config(regrasp=True, regrasp_leads=(75.0,), regrasp_radii=(21.0,), release_angles=(150.0,))
    world = recipe.measure_regrasp(config)["worlds"][0]
    phases = world["phase_trace"]
    assert phases[: len(recipe.SQUEEZE_GRASP)] == [0] * len(recipe.SQUEEZE_GRASP)
    assert all(later >= earlier for earlier, later in zip(phases, phases[1:], strict=False)) and 2 in phases
    for key in ("solved_at_action", "diverged_at_action"):
        assert world[key] is None or 1 <= world[key] <= 30
