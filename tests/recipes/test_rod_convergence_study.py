"""recipes/studies/rod_convergence.py: its settings, its batched action sequences and one cheap real setting."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams
from recipe_loader import load_recipe

study = load_recipe("studies/rod_convergence.py", "rod_convergence")


def test_settings_parse_and_bad_ones_are_named():
    """The study's settings are ``RodManipulatorParams.from_setting``'s: VBD by default, an engine prefix, a
    tolerance suffix; each printed back as it was read."""
    fine = RodManipulatorParams.from_setting("20x40")
    assert (fine.engine, fine.substeps, fine.iterations) == ("vbd", 20, 40)
    mujoco = RodManipulatorParams.from_setting("mujoco:100x400@1e-10")
    assert (mujoco.engine, mujoco.substeps, mujoco.iterations, mujoco.tolerance) == ("mujoco", 100, 400, 1e-10)
    for text in ("20x40", "mujoco:100x400@1e-10"):
        assert RodManipulatorParams.from_setting(text).setting == text
    for bad, message in (("20", "SUBSTEPSxITERATIONS"), ("fine", "SUBSTEPSxITERATIONS"),
                         ("mujoco:50x100@tight", "SUBSTEPSxITERATIONS"), ("0x5", "substeps must be a positive"),
                         ("10x-1", "iterations must be a positive"), ("physx:10x5", "engine must be one of")):
        with pytest.raises(ValueError, match=message):
            RodManipulatorParams.from_setting(bad)


def test_every_world_plays_its_sequence_with_bounded_jitter():
    """World 0 of each block plays its sequence exactly, the others within the jitter on the frame angles only, and
    every sequence is padded (and held) with its last action."""
    names, worlds, jitter, hold = ["grasp_turn", "expert_after_approach"], 3, 1e-6, 2
    actions = study.batched_actions(names, hold, worlds, jitter)
    steps = max(len(study.SEQUENCES[name]) for name in names) + hold
    assert actions.shape == (steps, len(names) * worlds, 9)
    for k, name in enumerate(names):
        sequence = torch.tensor(study.SEQUENCES[name])
        block = actions[:, k * worlds:(k + 1) * worlds]
        assert torch.equal(block[:len(sequence), 0], sequence)
        assert torch.equal(block[len(sequence):, 0], sequence[-1].expand(steps - len(sequence), 9))
        shift = block - block[:, :1]
        assert shift[..., :8].abs().max() <= jitter and shift[..., :8].abs().max() > 0
        assert torch.equal(shift[..., 8], torch.zeros_like(shift[..., 8]))


@pytest.mark.slow
def test_the_grasp_turns_the_bar_each_way_at_the_defaults():
    """The squeeze grasp and turn ends clockwise-negative and the turn back positive, by more than 10 degrees, at
    every setting of the study (docs/envs/rod_manipulator.md#convergence); here at the defaults, with no world
    diverged and the fingers pressing the bar."""
    config = study.Config(sequences=["grasp_turn", "grasp_turn_back"], jitter_worlds=2, hold=0)
    result = study.run_setting("10x5", config)
    turn, back = result["grasp_turn"], result["grasp_turn_back"]
    assert turn["final_angle"] < -10.0 and back["final_angle"] > 10.0
    assert turn["diverged"] == back["diverged"] == 0
    assert turn["penetration"]["finger-bar"] > 0.0
    assert len(turn["angles"]) == len(study.SEQUENCES["grasp_turn"])


@pytest.mark.heavy
def test_the_recommended_setting_is_converged():
    """At 100 substeps x 40 iterations the squeeze grasp's turns each way end within 1 degree and 1 mm of a solve
    with half the time step and twice the iterations, and 1e-6 of action noise moves them by less than 0.5 degree
    (docs/envs/rod_manipulator.md#convergence; minutes on a CPU)."""
    config = study.Config(sequences=["grasp_turn", "grasp_turn_back"], jitter_worlds=2)
    coarse, fine = study.run_setting("100x40", config), study.run_setting("200x80", config)
    for name in config.sequences:
        assert coarse[name]["final_angle"] == pytest.approx(fine[name]["final_angle"], abs=1.0)
        assert coarse[name]["centre"] == pytest.approx(fine[name]["centre"], abs=1.0)
        assert coarse[name]["spread"] < 0.5 and coarse[name]["diverged"] == 0
