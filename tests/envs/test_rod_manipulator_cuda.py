"""RodManipulator on a CUDA device: the CUDA-graph replay of an action, the physics checks that matter most (rest
state, a squeezing grasp that lands in a two-finger node and turns the bar), agreement with the CPU, bad input,
partial resets, divergence handling and torchrl's spec check. Skipped without CUDA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cgraph_envs import RodManipulatorEnv
from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP, SQUEEZE_TURN
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams
from recipe_loader import load_recipe
from torchrl.envs.utils import check_env_specs

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]

DEVICE = "cuda:0"
REST = [0.0] * 8 + [-1.0]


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
        outputs.append(torch.stack([o["observation"] for o in _play(env, SQUEEZE_GRASP + SQUEEZE_TURN)]))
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
    turn = _play(env, SQUEEZE_TURN)
    assert turn[-1]["bar_angle"].item() < grasp["bar_angle"].item() - 10.0
    assert all(o["contact"].item() in (1, 2, 3, 4) for o in turn)


def test_cpu_and_cuda_agree_on_a_grasp_and_turn():
    """The GPU runs the CPU's model. Up to the fingers closing on the bar the motion is well conditioned: both devices
    close on it at the same action, in the same node, with the bar angle within 0.1 degree. From there it is not (the
    grasp sits on the node 1 / node 2 boundary): actions changed by 1e-6 move the final bar angle by degrees on the
    CPU, and identical CUDA worlds differ by the order of their atomic sums (docs/envs/rod_manipulator.md). So every
    CUDA world must keep the bar, turn it by more than 10 degrees in the turn, and end within the spread of CPU worlds
    whose actions differ by at most 1e-6 (widened by 1 degree); the fingers agree within 1 mm."""
    probe = load_recipe("studies/probe_rod_turn_sensitivity.py")
    cpu = probe.grasp_then_turn("cpu", probe.cpu_jitter(16, 1e-6))
    gpu = probe.grasp_then_turn(DEVICE, torch.zeros(8, 9))

    touch = probe.first_grasp(cpu)[0].item()
    assert touch > 0 and (probe.first_grasp(gpu).cpu() == touch).all()
    assert gpu[touch]["contact"].reshape(-1).tolist() == [cpu[touch]["contact"].reshape(-1)[0].item()] * 8
    touch_angle = cpu[touch]["bar_angle"].reshape(-1)[0]
    torch.testing.assert_close(gpu[touch]["bar_angle"].reshape(-1).cpu(), touch_angle.expand(8), atol=0.1, rtol=0)

    gpu_grasp, (cpu_turn, gpu_turn) = gpu[len(SQUEEZE_GRASP) - 1], (cpu[-1], gpu[-1])
    for turn in (cpu_turn, gpu_turn):
        assert probe.keeps_the_bar(turn).all(), "a world lost the bar in the turn"
    torch.testing.assert_close(gpu_turn["observation"][0, :21].cpu() * 150.0, cpu_turn["observation"][0, :21] * 150.0,
                               atol=1.0, rtol=0)
    cpu_angles, gpu_angles = cpu_turn["bar_angle"].reshape(-1), gpu_turn["bar_angle"].reshape(-1).cpu()
    assert cpu_angles.max() - cpu_angles.min() < 15.0, "the CPU spread is no longer a small band"
    assert (gpu_angles < gpu_grasp["bar_angle"].reshape(-1).cpu() - 10.0).all(), "a CUDA world did not turn the bar"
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


def test_a_seed_draws_the_same_goals_on_cpu_and_cuda():
    """The goal generator lives on the CPU whatever the env's device, so a seed fixes one set of goals (the fixed
    evaluation episodes included) on both devices."""
    goals = [torch.stack([env.reset_tensors()["goal"].cpu() for _ in range(3)])
             for env in (RodManipulatorEnv(50, device=device, seed=1_000_003) for device in ("cpu", DEVICE))]
    assert torch.equal(goals[0], goals[1])


MUJOCO = RodManipulatorParams.for_engine("mujoco")


def _angles_and_centres(device: str, capture: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The MuJoCo engine's bar angle [deg] and centre [mm] after each action of the grasp and turn, one world."""
    env = RodManipulatorEnv(1, device=device, seed=0, params=MUJOCO, capture=capture)
    env.reset_tensors(goal=torch.tensor([90.0], device=device))
    angles, centres = [], []
    for out in _play(env, SQUEEZE_GRASP + SQUEEZE_TURN):
        angles.append(out["bar_angle"].item())
        centres.append(env.sim.bar_markers.numpy()[0, 1].copy())
    return np.array(angles), np.array(centres)


def test_mujoco_cpu_and_cuda_agree_at_every_step_of_the_grasp_and_turn():
    """The converged engine gives the CPU's scripted episode on CUDA: after every action the bar angle within 1 degree
    and its centre within 1 mm (the issue's goal), the CUDA graph replay and the launched kernels within 0.01 degree,
    and the turn at its converged -41.2 degrees."""
    cpu_angles, cpu_centres = _angles_and_centres("cpu")
    cuda_angles, cuda_centres = _angles_and_centres(DEVICE)
    launched_angles, _ = _angles_and_centres(DEVICE, capture=False)
    assert np.abs(cuda_angles - cpu_angles).max() < 1.0
    assert np.abs(cuda_centres - cpu_centres).max() < 1.0
    assert np.abs(launched_angles - cuda_angles).max() < 0.01
    assert cuda_angles[-1] == pytest.approx(-41.2, abs=0.5)


def test_mujoco_specs_pass_torchrl_check_on_cuda():
    check_env_specs(RodManipulatorEnv(2, device=DEVICE, seed=0, params=MUJOCO))
