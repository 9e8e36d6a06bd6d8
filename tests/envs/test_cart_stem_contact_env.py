"""CartStemContactEnv (TorchRL face): specs, seeding, transitions, partial resets, bad input, state, rendering."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.mdp import compute_reward, config_rule
from cgraph_envs.cart_stem_contact.render import render_frame
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cgraph_trl.views import write_episode

SIM_ARRAYS = ("base_x", "theta", "target_x", "obstacle_x", "nodes", "contact", "nonfinite")


def _sim_arrays(env: CartStemContactEnv) -> dict[str, np.ndarray]:
    return {name: getattr(env.sim, name).numpy().copy() for name in SIM_ARRAYS}


def _pinned_reset(env: CartStemContactEnv, **values: list[float]) -> TensorDict:
    pins = {key: torch.tensor(value, dtype=torch.float32) for key, value in values.items()}
    return env.reset(TensorDict(pins, batch_size=env.batch_size))


def _random_actions(num_steps: int, num_envs: int, seed: int) -> torch.Tensor:
    return torch.rand(num_steps, num_envs, 1, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize("options", [{}, {"linearisation": True, "on_nonfinite": "reset", "reset_mode": "sofagym2022"}])
def test_check_env_specs(options):
    """TorchRL's check_env_specs accepts the env, with and without the optional outputs."""
    check_env_specs(CartStemContactEnv(3, seed=0, **options))


def test_output_keys_shapes_and_dtypes():
    """Every contract key is present with the documented shape and dtype."""
    env = CartStemContactEnv(2, seed=0, linearisation=True)
    out = env.rand_step(env.reset())["next"]
    expected = {"observation": ((2, 8), torch.float32), "reward": ((2, 1), torch.float32),
                "done": ((2, 1), torch.bool), "terminated": ((2, 1), torch.bool), "truncated": ((2, 1), torch.bool),
                "contact": ((2,), torch.int64), "config_rule": ((2,), torch.int64), "tip": ((2, 2), torch.float32),
                "success": ((2, 1), torch.bool), "max_move": ((2, 1), torch.float32),
                "tip_sensitivity": ((2, 1), torch.float32)}  # fmt: skip
    for key, (shape, dtype) in expected.items():
        assert out[key].shape == shape and out[key].dtype == dtype, key


def test_same_seed_same_episode_bit_for_bit():
    """Two envs with the same seed and actions produce identical rollouts (CPU)."""
    actions = _random_actions(35, 4, seed=1)
    rollouts = []
    for _ in range(2):
        env = CartStemContactEnv(4, seed=123, reset_mode="sofagym2022")
        td = env.reset()
        steps = []
        for action in actions:
            td["action"] = action
            out, td = env.step_and_maybe_reset(td)
            steps.append(out["next"].clone())
        rollouts.append(torch.stack(steps))
    assert (rollouts[0] == rollouts[1]).all()
    other = CartStemContactEnv(4, seed=124).reset()["observation"]
    assert not torch.equal(other, rollouts[0][0]["observation"])


def test_blocks_draw_the_same_scenes_as_an_env_of_one_block():
    """With blocks=3 every block of the batch draws, reset after reset, the scenes of a 4-env env with the same seed
    (what a stacked run's evaluation relies on); a blocks that does not divide num_envs is refused by name."""
    single, blocked = CartStemContactEnv(4, seed=5), CartStemContactEnv(12, seed=5, blocks=3)
    for _ in range(3):
        expected, out = single.reset_tensors(), blocked.reset_tensors()
        for key in ("observation", "max_move"):
            assert torch.equal(out[key].view(3, 4, -1), expected[key].expand(3, 4, -1)), key
    with pytest.raises(ValueError, match="blocks must be a positive int dividing num_envs=12"):
        CartStemContactEnv(12, blocks=5)


def test_reward_termination_truncation_follow_their_formulas():
    """Reward, success, terminated and truncated match the task formulas at every step; truncation after 30."""
    env = CartStemContactEnv(8, seed=3)
    td = env.reset()
    for step, action in enumerate(_random_actions(30, 8, seed=2), start=1):
        td["action"] = action
        out = env.step(td)["next"]
        obs, max_move = out["observation"], out["max_move"][:, 0]
        x_tip, x_goal = obs[:, 1], obs[:, 7]
        assert torch.equal(out["reward"][:, 0], compute_reward(x_tip, x_goal, max_move))
        assert torch.equal(out["tip"][:, 0], x_tip)
        assert torch.equal(out["success"][:, 0], (x_tip - x_goal).abs() < 0.15)
        assert torch.equal(out["terminated"], out["success"])
        assert bool((out["truncated"] == (step == 30)).all())
        assert torch.equal(out["done"], out["terminated"] | out["truncated"])
        assert torch.equal(out["config_rule"], config_rule(obs))
        td = out.clone()
    assert bool((out["reward"] < -0.01).any())  # the comparisons above were on non-trivial rewards


def test_success_terminates():
    """A straight beam whose tip sits on the goal and holds still succeeds and terminates on the first step."""
    env = CartStemContactEnv(2, seed=0)
    td = _pinned_reset(env, x_left=[-5.0, -5.0], x_right=[5.0, 5.0], x_cart=[0.5, 0.5], x_goal=[0.5, 3.0])
    td["action"] = torch.tensor([[0.5], [0.5]]) / td["max_move"]
    out = env.step(td)["next"]
    assert out["terminated"][:, 0].tolist() == [True, False]
    assert out["reward"][0, 0].item() == pytest.approx(0.0, abs=1e-4)
    assert out["reward"][1, 0].item() == pytest.approx(-2.5 / 6.0, abs=1e-4)


def test_partial_reset_leaves_other_envs_untouched():
    """A "_reset" mask resets only its envs: the others keep every simulator bit and every output."""
    env = CartStemContactEnv(4, seed=7)
    td = env.reset()
    for action in _random_actions(5, 4, seed=3):
        td["action"] = action
        td = env.step(td)["next"].clone()
    before, outputs_before = _sim_arrays(env), td.clone()
    td["_reset"] = torch.tensor([[False], [True], [False], [True]])
    after_td = env.reset(td)
    after = _sim_arrays(env)
    keep = [0, 2]
    for name in SIM_ARRAYS:
        assert np.array_equal(before[name][keep], after[name][keep]), name
    for key in ("observation", "tip", "contact", "max_move"):
        assert torch.equal(after_td[key][keep], outputs_before[key][keep]), key
    assert not np.array_equal(before["obstacle_x"][[1, 3]], after["obstacle_x"][[1, 3]])
    assert not after_td["done"][[1, 3]].any()


def test_episode_counter_is_per_env():
    """After a partial reset, the reset env truncates 30 actions later than the others."""
    env = CartStemContactEnv(2, seed=0, max_episode_steps=3)
    td = env.reset()
    td["action"] = torch.zeros(2, 1)
    env.step(td)
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    truncations = [env.step(td)["next", "truncated"][:, 0].tolist() for _ in range(3)]
    assert truncations == [[False, False], [False, True], [True, True]]


@pytest.mark.parametrize("shape", [(2, 2), (3, 1), (2, 1, 1)])
def test_wrongly_shaped_action_raises_naming_the_expected_shape(shape):
    """An action batch of the wrong shape raises ValueError naming the key and the shape [num_envs, 1], not a
    reshape error from deep inside, and leaves the state unchanged."""
    env = CartStemContactEnv(2, seed=0)
    env.reset()
    before = _sim_arrays(env)
    with pytest.raises(ValueError, match=r"'action' must have shape \[2, 1\]"):
        env.step_tensors(torch.zeros(shape))
    if shape[0] == 2:  # the TorchRL face, with a batch the tensordict accepts
        with pytest.raises(ValueError, match=r"'action' must have shape \[2, 1\]"):
            env.step(TensorDict({"action": torch.zeros(shape)}, batch_size=[2]))
    after = _sim_arrays(env)
    for name in SIM_ARRAYS:
        assert np.array_equal(before[name], after[name]), name


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_action_raises_and_changes_nothing(bad):
    """A NaN or infinite action raises ValueError naming the env, and no state changes."""
    env = CartStemContactEnv(3, seed=0)
    td = env.reset()
    before = _sim_arrays(env)
    td["action"] = torch.tensor([[0.1], [bad], [0.2]])
    with pytest.raises(ValueError, match=r"\[1\]"):
        env.step(td)
    after = _sim_arrays(env)
    for name in SIM_ARRAYS:
        assert np.array_equal(before[name], after[name]), name
    td["action"] = torch.zeros(3, 1)
    assert env.step(td)["next", "truncated"].sum() == 0  # the counter did not advance either


def test_out_of_range_actions_are_clipped():
    """An action beyond [-1, 1] gives bit for bit the transition of the bound."""
    results = []
    for action in (torch.tensor([[4.0], [-9.0]]), torch.tensor([[1.0], [-1.0]])):
        env = CartStemContactEnv(2, seed=5)
        td = env.reset()
        td["action"] = action
        results.append(env.step(td)["next"]["observation"])
    assert torch.equal(results[0], results[1])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.int64])
def test_an_action_of_another_dtype_steps_as_its_float32_cast(dtype):
    """The TorchRL face casts the action to float32 (the simulator's dtype), as RodManipulator does: a float64,
    float16 or integer action gives bit for bit the transition of the same values cast to float32 (the same
    computation after the cast), where a float64 tensor once reached Warp and raised its RuntimeError."""
    values = torch.tensor([[0.1], [-0.7], [1.0]], dtype=torch.float64)
    action = values.round() if dtype == torch.int64 else values  # integers: -1, 0 or 1
    results = []
    for given in (action.to(dtype), action.to(dtype).to(torch.float32)):
        env = CartStemContactEnv(3, seed=5)
        td = env.reset()
        td["action"] = given
        outputs = env.step(td)["next"]
        results.append((outputs["observation"], outputs["reward"]))
    assert results[0][0].dtype == torch.float32
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])
    moved = results[1][0][:, 0] - CartStemContactEnv(3, seed=5).reset()["observation"][:, 0]
    assert bool((moved.abs() > 0).any())  # the actions moved the cart: the comparison is not of two still states


def test_pinned_reset_options():
    """Pinned x_left, x_right, x_cart, x_goal are used; NaN samples; crossed obstacles raise."""
    env = CartStemContactEnv(2, seed=0)
    td = _pinned_reset(env, x_left=[-5.5, math.nan], x_right=[4.5, 5.0], x_cart=[0.25, math.nan], x_goal=[1.0, -2.0])
    obs = td["observation"]
    assert obs[0, [0, 1, 2, 3, 7]].tolist() == [0.25, 0.25, -5.5, 4.5, 1.0]
    assert obs[1, 3].item() == 5.0 and obs[1, 7].item() == -2.0 and -6.0 <= obs[1, 2].item() <= -4.0
    assert td["max_move"][0, 0].item() == pytest.approx(6.5)
    with pytest.raises(ValueError, match="x_left < x_right"):
        _pinned_reset(env, x_left=[1.0, -5.0], x_right=[0.0, 5.0])


def test_simulated_contact_and_rule_label_when_pushed_into_an_obstacle():
    """Driving the cart left past the inner corner bends the beam: contact 0 and rule label 0, tip to the right."""
    env = CartStemContactEnv(1, seed=0, linearisation=True)
    td = _pinned_reset(env, x_left=[-6.0], x_right=[6.0], x_cart=[0.0], x_goal=[0.0])
    assert td["contact"].tolist() == [1] and td["config_rule"].tolist() == [1]
    assert td["tip_sensitivity"][0, 0].item() == pytest.approx(1.0, abs=1e-5)
    td["action"] = torch.tensor([[-1.0]])
    for _ in range(12):
        td = env.step(td)["next"].clone()
        td["action"] = torch.tensor([[-1.0]])
    x_cart, x_tip = td["observation"][0, 0].item(), td["observation"][0, 1].item()
    assert x_cart <= -6.0 + 2.828 and td["config_rule"].tolist() == [0]
    assert td["contact"].tolist() == [0]
    assert x_tip > x_cart + 1.0
    assert td["tip_sensitivity"][0, 0].item() < 0.0  # bent around the corner, the tip moves against the base


def test_nonfinite_simulation_raises_by_default_and_resets_on_request():
    """A diverging env raises RuntimeError naming it, or with on_nonfinite="reset" is reset and flagged."""
    for policy in ("raise", "reset"):
        env = CartStemContactEnv(3, seed=0, on_nonfinite=policy)
        td = env.reset()
        force = env._warp.view("tip_force")  # an external tip load of NaN makes env 1's next action diverge
        force[1] = math.nan
        td["action"] = torch.zeros(3, 1)
        if policy == "raise":
            with pytest.raises(RuntimeError, match=r"\[1\]"):
                env.step(td)
            continue
        out = env.step(td)["next"]
        assert out["nonfinite"][:, 0].tolist() == [False, True, False]
        assert out["truncated"][:, 0].tolist() == [False, True, False]
        assert bool(torch.isfinite(out["observation"]).all()) and bool(torch.isfinite(out["reward"]).all())


def test_save_and_restore_state_round_trip():
    """restore_state brings back the saved envs bit for bit, only where masked."""
    env = CartStemContactEnv(3, seed=0)
    td = env.reset()
    saved, saved_arrays = env.save_state(), _sim_arrays(env)
    for action in _random_actions(4, 3, seed=9):
        td["action"] = action
        td = env.step(td)["next"].clone()
    moved = _sim_arrays(env)
    env.restore_state(saved, mask=torch.tensor([True, False, True]))
    restored = _sim_arrays(env)
    for name in SIM_ARRAYS:
        assert np.array_equal(restored[name][[0, 2]], saved_arrays[name][[0, 2]]), name
        assert np.array_equal(restored[name][1], moved[name][1]), name


def test_render_and_write_episode(tmp_path):
    """env.render() draws the beam, obstacles and goal as an RGB frame; write_episode writes a readable GIF."""
    env = CartStemContactEnv(2, seed=0)
    env.reset()
    frame = env.render(1, width=240, height=200)
    assert frame.shape == (200, 240, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10  # not a blank picture
    path = write_episode([frame, render_frame(env.beam_nodes()[0].numpy(), np.array([-5.0, 5.0]), 0.0,
                                              width=240, height=200)], tmp_path / "episode.gif")
    import imageio.v3 as iio

    assert iio.imread(path, index=None).shape[:3] == (2, 200, 240)
    with pytest.raises(ValueError, match="finite"):
        render_frame(np.full((21, 2), np.nan), np.array([-5.0, 5.0]), 0.0)


def test_render_frame_paints_known_colours_at_known_places():
    """The cart box, the beam and an obstacle appear at the pixels their coordinates map to."""
    nodes = np.stack([np.zeros(21), np.linspace(0.0, 30.0, 21)], axis=-1)
    frame = render_frame(nodes, np.array([-6.0, 6.0]), 3.0, width=350, height=350)  # 10 px per cm, x from -17.5
    scale, x_min, z_max = 10.0, -17.5, 32.5

    def pixel(x: float, z: float) -> np.ndarray:
        return frame[int((z_max - z) * scale), int((x - x_min) * scale)]

    assert pixel(-4.0, 0.0).tolist() == [70, 70, 70]  # cart box
    assert pixel(0.0, 20.0).tolist() == [31, 119, 180]  # beam
    assert pixel(-6.0, 12.0).tolist() == [150, 160, 175]  # left diamond centre
    assert pixel(11.0, 5.0).tolist() == [250, 250, 247]  # background (off the 5 cm grid lines)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_an_action_on_another_device_is_moved_to_the_envs():
    """An action on the CPU for a CUDA env, or on CUDA for a CPU env, is moved to the env's device (documented in
    step_tensors): the transition equals the one of the action given on the env's own device."""
    action = torch.tensor([[0.4], [-0.6]])
    for env_device, other in (("cpu", "cuda:0"), ("cuda:0", "cpu")):
        results = []
        for given in (action.to(other), action.to(env_device)):
            env = CartStemContactEnv(2, device=env_device, seed=3)
            td = env.reset()
            td["action"] = given
            results.append(env.step(td)["next", "observation"])
        assert results[0].device == env.device
        assert torch.equal(results[0], results[1]), env_device


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_and_cuda_agree():
    """The same pinned scene and actions give the same observations on CPU and CUDA (float32 tolerance)."""
    pins = {"x_left": [-5.5, -4.5], "x_right": [5.0, 4.2], "x_cart": [0.0, 1.0], "x_goal": [1.0, -3.0]}
    actions = _random_actions(10, 2, seed=4)
    observations = []
    for device in ("cpu", "cuda:0"):
        env = CartStemContactEnv(2, device=device, seed=0)
        td = env.reset(TensorDict({k: torch.tensor(v) for k, v in pins.items()}, batch_size=[2], device=device))
        for action in actions:
            td["action"] = action.to(device)
            td = env.step(td)["next"].clone()
        observations.append(td["observation"].cpu())
    torch.testing.assert_close(observations[0], observations[1], atol=1e-3, rtol=0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_seed_draws_the_same_episodes_on_cpu_and_cuda():
    """The reset generator lives on the CPU whatever the env's device, so a seed fixes one set of scenes (fixed
    evaluation episodes included): three rounds of resets agree between the devices to float32 rounding."""
    rounds = []
    for device in ("cpu", "cuda:0"):
        env = CartStemContactEnv(64, device=device, seed=1_000_003)
        rounds.append(torch.stack([torch.cat([out["observation"], out["max_move"]], dim=-1).cpu()
                                   for out in (env.reset_tensors() for _ in range(3))]))
    torch.testing.assert_close(rounds[0], rounds[1], atol=1e-5, rtol=0)
