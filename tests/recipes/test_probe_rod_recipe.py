"""The grasp-and-turn sensitivity probe (recipes/studies/probe_rod_turn_sensitivity.py) on the real simulator, CPU: the
offsets it draws and where the fingers close on the bar (the reference point of the CUDA agreement test)."""

from __future__ import annotations

import torch
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN
from recipe_loader import load_recipe


def test_the_jitter_spares_world_0_and_the_base_and_stays_within_its_scale():
    probe = load_recipe("studies/probe_rod_turn_sensitivity.py")
    offsets = probe.cpu_jitter(5, 1e-6)
    assert offsets.shape == (5, 9) and (offsets[0] == 0).all() and (offsets[:, 8] == 0).all()
    assert (offsets[1:, :8] != 0).all() and offsets.abs().max() <= 1e-6
    torch.testing.assert_close(probe.cpu_jitter(5, 1e-6), offsets, atol=0, rtol=0)  # seeded


def test_the_fingers_close_on_the_bar_at_the_grasps_sixth_action_and_the_turn_drags_it_round():
    """Two worlds, one shifted by 1e-6: both close on the bar at the same action (index 5, a grasp node, the bar
    turned by a few degrees), keep it to the end and end the turn more than 10 degrees below the grasp's end."""
    probe = load_recipe("studies/probe_rod_turn_sensitivity.py")
    outputs = probe.grasp_then_turn("cpu", probe.cpu_jitter(2, 1e-6))
    assert len(outputs) == len(SQUEEZE_GRASP) + len(SQUEEZE_TURN)
    assert probe.first_grasp(outputs).tolist() == [5, 5]
    assert 0.5 < outputs[5]["bar_angle"][0].item() < 5.0
    assert probe.keeps_the_bar(outputs[-1]).all()
    grasp_end = outputs[len(SQUEEZE_GRASP) - 1]["bar_angle"].reshape(-1)
    assert (outputs[-1]["bar_angle"].reshape(-1) < grasp_end - 10.0).all()
