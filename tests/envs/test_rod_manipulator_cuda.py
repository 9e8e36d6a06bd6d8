"""RodManipulator on a CUDA device: the CUDA-graph replay of an action, the physics checks that matter most (rest
state, a squeezing grasp that lands in a two-finger node and turns the bar), agreement with the CPU, bad input,
partial resets, divergence handling and torchrl's spec check. Skipped without CUDA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cgraph_envs import RodManipulatorEnv
from cgraph_envs.rod_manipulator.experts import CENTRED_PITCH, SQUEEZE_GRASP, squeeze_action
from torchrl.envs.utils import check_env_specs

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]

DEVICE = "cuda:0"
REST = [0.0] * 8 + [-1.0]
TURN = tuple(squeeze_action(0.33, 0.5, CENTRED_PITCH + swing, lean=0.2) for swing in (0.1, 0.2, 0.3))


def _play(env, actions) -> list[dict[str, torch.Tensor]]:
    """Every world of ``env`` plays the same action sequence."""
    return [env.step_tensors(torch.tensor([action] * env.num_envs, dtype=torch.float32, device=env.device))
            for action in actions]


def test_a_cuda_env_replays_each_action_as_a_cuda_graph():
    """On CUDA the action's substeps are captured once and replayed; capture=False launches them one by one; both
    give the same observations (same kernels in the same order) over a grasp and a turn."""
    captured = RodManipulatorEnv(2, device=DEVICE, seed=0)
    launched = RodManipulatorEnv(2, device=DEVICE, seed=0, capture=False)
    assert captured.sim._graph is not None and launched.sim._graph is None
    outputs = []
    for env in (captured, launched):
        env.reset_tensors(goal=torch.tensor([90.0, 180.0], device=DEVICE))
        outputs.append(torch.stack([o["observation"] for o in _play(env, SQUEEZE_GRASP + TURN)]))
    torch.testing.assert_close(outputs[0], outputs[1], atol=1e-4, rtol=0)


def test_rest_state_and_a_turning_grasp_on_cuda():
    """The rest state (bar centre at -142.5 mm within 0.5 mm, reward -3) and the squeeze grasp (a two-finger node,
    then the bar dragged round by more than 10 degrees by friction) hold on the GPU as on the CPU."""
    env = RodManipulatorEnv(1, device=DEVICE, seed=0)
    env.reset_tensors(goal=torch.tensor([90.0], device=DEVICE))
    rest = _play(env, [REST])[-1]
    assert env.sim.bar_markers.numpy()[0, 1] == pytest.approx([0.0, 0.0, -142.5], abs=0.5)
    assert rest["reward"].item() == pytest.approx(-3.0, abs=1e-6)
    grasp = _play(env, SQUEEZE_GRASP)[-1]
    assert grasp["contact"].item() in (1, 2)
    turn = _play(env, TURN)
    assert turn[-1]["bar_angle"].item() < grasp["bar_angle"].item() - 10.0
    assert all(o["contact"].item() in (1, 2, 3, 4) for o in turn)


def _grasp_then_turn(device: str, offsets: torch.Tensor) -> tuple[dict, dict]:
    """Every world plays the squeeze grasp then the turn, world k's actions shifted by ``offsets[k]``; returns the
    outputs at the end of the grasp and at the end of the turn."""
    env = RodManipulatorEnv(offsets.shape[0], device=device, seed=0)
    env.reset_tensors(goal=torch.full((env.num_envs,), 90.0, device=device))
    offsets = offsets.to(device)
    outputs = [env.step_tensors(torch.tensor([action] * env.num_envs, dtype=torch.float32, device=device) + offsets)
               for action in SQUEEZE_GRASP + TURN]
    return outputs[len(SQUEEZE_GRASP) - 1], outputs[-1]


def test_cpu_and_cuda_agree_on_a_grasp_and_turn():
    """The GPU runs the CPU's model. The grasp is well conditioned: the same node and bar angle within 0.1 degree on
    both devices. The turn from it is not (the grasp sits on the node 1 / node 2 boundary): an action changed by
    1e-6 moves the final bar angle by degrees on the CPU, and identical CUDA worlds differ by the order of their
    atomic sums. So every CUDA world's turned angle must lie within the spread of CPU worlds whose actions differ by
    at most 1e-6 (widened by 1 degree), every world keeps the bar, and the fingers agree within 1 mm."""
    jitter = torch.zeros(16, 9)
    jitter[1:, :8] = 1e-6 * (2 * torch.rand(15, 8, generator=torch.Generator().manual_seed(0)) - 1)
    cpu_grasp, cpu_turn = _grasp_then_turn("cpu", jitter)
    gpu_grasp, gpu_turn = _grasp_then_turn(DEVICE, torch.zeros(8, 9))

    assert gpu_grasp["contact"].reshape(-1).tolist() == [cpu_grasp["contact"].reshape(-1)[0].item()] * 8
    grasp_angle = cpu_grasp["bar_angle"].reshape(-1)[0]
    torch.testing.assert_close(gpu_grasp["bar_angle"].reshape(-1).cpu(), grasp_angle.expand(8), atol=0.1, rtol=0)
    for turn in (cpu_turn, gpu_turn):
        assert ((turn["contact"] >= 1) & (turn["contact"] <= 4)).all(), "a world lost the bar in the turn"
    torch.testing.assert_close(gpu_turn["observation"][0, :21].cpu() * 150.0, cpu_turn["observation"][0, :21] * 150.0,
                               atol=1.0, rtol=0)
    cpu_angles, gpu_angles = cpu_turn["bar_angle"].reshape(-1), gpu_turn["bar_angle"].reshape(-1).cpu()
    assert cpu_angles.max() - cpu_angles.min() < 15.0, "the CPU spread is no longer a small band"
    assert (gpu_angles < grasp_angle - 10.0).all(), "a CUDA world did not turn the bar"
    assert (gpu_angles >= cpu_angles.min() - 1.0).all() and (gpu_angles <= cpu_angles.max() + 1.0).all(), (
        f"CUDA angles {gpu_angles.tolist()} outside the CPU band [{cpu_angles.min():.2f}, {cpu_angles.max():.2f}]")


def test_bad_input_partial_reset_and_divergence_on_cuda():
    """A NaN action raises ValueError naming the world; a partial reset leaves the other worlds' outputs as they
    were; a world made non-finite is flagged and reset, with finite outputs."""
    env = RodManipulatorEnv(3, device=DEVICE, seed=0)
    env.reset_tensors()
    generator = torch.Generator().manual_seed(1)
    for _ in range(2):
        env.step_tensors((torch.rand(3, 9, generator=generator) * 2 - 1).to(DEVICE))
    action = torch.zeros(3, 9, device=DEVICE)
    action[2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"environment\(s\) \[2\]"):
        env.step_tensors(action)
    before = env.sim.state.body_q.numpy().reshape(3, -1).copy()
    env.reset_tensors(torch.tensor([False, True, False], device=DEVICE))
    after = env.sim.state.body_q.numpy().reshape(3, -1)
    assert np.array_equal(before[[0, 2]], after[[0, 2]])
    poses = env.sim.state.body_q.numpy()
    poses[env.sim.layout.bar_body, 0] = np.nan  # world 0's bar
    env.sim.state.body_q.assign(poses)
    out = env.step_tensors(torch.zeros(3, 9, device=DEVICE))
    assert out["diverged"][:, 0].tolist() == [True, False, False]
    for key in ("observation", "reward", "bar_angle"):
        assert torch.isfinite(out[key]).all(), key


def test_specs_pass_torchrl_check_on_cuda():
    """torchrl's check_env_specs on the CUDA env: every tensor on the env's device, shapes and dtypes as declared."""
    env = RodManipulatorEnv(2, device=DEVICE, seed=0)
    check_env_specs(env)
    out = env.rand_step(env.reset())
    assert all(value.device == env.device for value in out.values(True, True))
