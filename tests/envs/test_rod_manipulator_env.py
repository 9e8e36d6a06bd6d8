"""RodManipulatorEnv contract: specs, keys, the reset state, goals, bad input, partial resets, exact save / restore,
divergence handling and rendering."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cgraph_envs import RodManipulatorEnv
from cgraph_envs.rod_manipulator.env import PIN_GOAL_KEY
from cgraph_envs.rod_manipulator.experts import CENTRED_PITCH, squeeze_action
from torchrl.envs.utils import check_env_specs

NUM_ENVS = 3


@pytest.fixture(scope="module")
def env():
    """One batched env shared by the tests of this file (each test starts with a full reset)."""
    env = RodManipulatorEnv(NUM_ENVS, seed=0)
    yield env


def _actions(seed: int, steps: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return [torch.rand(NUM_ENVS, 9, generator=generator) * 2 - 1 for _ in range(steps)]


def _sim_arrays(env) -> dict[str, np.ndarray]:
    return {name: array.numpy().copy() for name, array in env.save_state()["sim"].arrays.items()}


def test_specs_pass_torchrl_check(env):
    """torchrl's check_env_specs runs a rollout against the declared specs without complaint."""
    env.reset()
    check_env_specs(env)


def test_outputs_have_the_contract_keys_shapes_and_dtypes(env):
    """observation [N, 23] f32, reward [N, 1], done flags [N, 1] bool, contact [N] i64, bar_angle / goal [N, 1] f32,
    success / diverged [N, 1] bool."""
    env.reset()
    out = env.rand_step(env.reset())["next"]
    expected = {"observation": ((NUM_ENVS, 23), torch.float32), "reward": ((NUM_ENVS, 1), torch.float32),
                "done": ((NUM_ENVS, 1), torch.bool), "terminated": ((NUM_ENVS, 1), torch.bool),
                "truncated": ((NUM_ENVS, 1), torch.bool), "success": ((NUM_ENVS, 1), torch.bool),
                "contact": ((NUM_ENVS,), torch.int64), "bar_angle": ((NUM_ENVS, 1), torch.float32),
                "goal": ((NUM_ENVS, 1), torch.float32), "diverged": ((NUM_ENVS, 1), torch.bool)}
    for key, (shape, dtype) in expected.items():
        assert tuple(out[key].shape) == shape and out[key].dtype == dtype, key
    assert env.max_episode_steps == 30


def test_reset_observation_is_the_reference_one(env):
    """At reset: effectors (0.2, 0, -0.8), (0.2, 0, -0.738), (0.2, 0, -0.677) and mirrored, the settled bar centre
    at z / 150 = -0.95, tot_ang 0, the goal last; no contact, nothing done."""
    out = env.reset()
    observation = out["observation"][0]
    reference = [0.2, 0.0, -0.8, 0.2, 0.0, -0.7385, 0.2, 0.0, -0.6769, -0.2, 0.0, -0.8, -0.2, 0.0, -0.7385, -0.2,
                 0.0, -0.6769, 0.0, 0.0, -0.95, 0.0]
    assert observation[:22].tolist() == pytest.approx(reference, abs=5e-4)
    assert observation[22] == out["goal"][0, 0]
    assert out["contact"].tolist() == [0] * NUM_ENVS
    assert not out["done"].any()


def test_goals_are_seeded_and_can_be_pinned(env):
    """Goals are integers in [1, 359] repeated by the same seed; a "pinned_goal" entry pins them (NaN: sample)."""
    env.set_seed(7)
    first = env.reset()["goal"].clone()
    env.set_seed(7)
    assert torch.equal(env.reset()["goal"], first)
    assert torch.all((first >= 1) & (first <= 359) & (first == first.round()))
    td = env.reset().clone()
    td.set(PIN_GOAL_KEY, torch.tensor([90.0, float("nan"), 280.0]))
    goal = env.reset(td)["goal"][:, 0]
    assert goal[0].item() == 90.0 and goal[2].item() == 280.0 and 1 <= goal[1].item() <= 359
    with pytest.raises(ValueError, match="finite and non-zero"):
        env.reset_tensors(goal=torch.tensor([0.0, 10.0, 20.0]))


def test_blocks_draw_the_goals_of_an_env_of_one_block(env):
    """With blocks=2 both halves of a 6-env batch draw, reset after reset, the goals of the 3-env env with the same
    seed; a blocks that does not divide num_envs is refused by name."""
    blocked = RodManipulatorEnv(2 * NUM_ENVS, blocks=2)
    env.set_seed(11)
    blocked.set_seed(11)
    for _ in range(3):
        expected, goals = env.reset_tensors()["goal"], blocked.reset_tensors()["goal"]
        assert torch.equal(goals.view(2, NUM_ENVS), expected.view(1, NUM_ENVS).expand(2, NUM_ENVS))
    with pytest.raises(ValueError, match="blocks must be a positive int dividing num_envs=6"):
        RodManipulatorEnv(6, blocks=4)


def test_nan_action_raises_and_changes_nothing(env):
    """A NaN or infinite action raises ValueError naming the environment, before any state changes."""
    env.reset()
    env.step_tensors(torch.zeros(NUM_ENVS, 9))
    before = _sim_arrays(env)
    action = torch.zeros(NUM_ENVS, 9)
    action[1, 3] = float("inf")
    with pytest.raises(ValueError, match=r"environment\(s\) \[1\]"):
        env.step_tensors(action)
    after = _sim_arrays(env)
    assert all(np.array_equal(before[name], after[name]) for name in before)


def test_wrongly_shaped_action_names_the_expected_shape(env):
    """An action that is not [num_envs, 9] raises ValueError naming the key and the expected shape."""
    env.reset()
    with pytest.raises(ValueError, match=r"'action' must have shape \[num_envs, 9\] = \[3, 9\], got \[3, 4\]"):
        env.step_tensors(torch.zeros(NUM_ENVS, 4))


def test_an_action_of_another_dtype_steps_as_its_float32_cast(env):
    """A float64 action is cast to float32 (check_action), as CartStemContact does: it drives the simulator bit for
    bit as the same values cast to float32 (the same computation after the cast)."""
    env.reset()
    start = env.save_state()
    action = torch.rand(NUM_ENVS, 9, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 2 - 1
    wide = env.step_tensors(action)
    env.restore_state(start)
    narrow = env.step_tensors(action.to(torch.float32))
    assert wide["observation"].dtype == torch.float32
    assert torch.equal(wide["observation"], narrow["observation"]) and torch.equal(wide["reward"], narrow["reward"])


def test_out_of_range_actions_are_clipped(env):
    """An action of 3 drives the simulator exactly as an action of 1."""
    env.reset()
    start = env.save_state()
    big = env.step_tensors(torch.full((NUM_ENVS, 9), 3.0))["observation"]
    env.restore_state(start)
    one = env.step_tensors(torch.ones(NUM_ENVS, 9))["observation"]
    assert torch.equal(big, one)


def test_partial_reset_leaves_the_other_envs_untouched(env):
    """Resetting env 1 restores its settled state and leaves every bit of envs 0 and 2 as it was."""
    env.reset()
    for action in _actions(1, 3):
        env.step_tensors(action)
    before = _sim_arrays(env)
    out = env.reset_tensors(torch.tensor([False, True, False]))
    after = _sim_arrays(env)
    for name, array in before.items():
        if name.startswith(("contacts.", "matcher.", "solver._prev")):  # the shared contact buffer
            continue
        per_env_before = array.reshape(NUM_ENVS, -1)
        per_env_after = after[name].reshape(NUM_ENVS, -1)
        assert np.array_equal(per_env_before[[0, 2]], per_env_after[[0, 2]]), name
    fresh = env.reset_tensors()
    assert torch.equal(out["observation"][1, :22], fresh["observation"][1, :22])


def test_state_dict_resumes_exactly(env):
    """A run restored from state_dict() continues bit for bit as the uninterrupted one (goals included)."""
    env.reset()
    actions = _actions(2, 10)
    for action in actions[:3]:
        env.step_tensors(action)
    saved = env.state_dict()
    reference = [env.step_tensors(action) for action in actions[3:7]]
    for action in actions[7:]:
        env.step_tensors(action)
    env.load_state_dict(saved)
    replay = [env.step_tensors(action) for action in actions[3:7]]
    for a, b in zip(reference, replay, strict=True):
        assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["reward"], b["reward"])
    env.load_state_dict(saved)
    goals = env.reset()["goal"].clone()
    env.load_state_dict(saved)
    assert torch.equal(env.reset()["goal"], goals)


def test_episodes_truncate_after_max_episode_steps():
    """truncated (not terminated) after max_episode_steps actions; the counter restarts at reset."""
    env = RodManipulatorEnv(1, seed=0, max_episode_steps=2)
    env.reset_tensors(goal=torch.tensor([180.0]))
    rest = torch.tensor([[0.0] * 8 + [-1.0]])
    assert not env.step_tensors(rest)["truncated"].item()
    out = env.step_tensors(rest)
    assert out["truncated"].item() and not out["terminated"].item() and out["done"].item()
    env.reset_tensors()
    assert not env.step_tensors(rest)["truncated"].item()


def test_a_diverged_world_is_flagged_and_reset(env):
    """A world whose state turns non-finite is reported (diverged, truncated), reset inside the step, and no NaN
    reaches the outputs; the other worlds go on."""
    env.reset()
    poses = env.sim.state.body_q.numpy()
    poses[env.sim.layout.bodies_per_world + env.sim.layout.bar_body, 0] = np.nan  # world 1's bar
    env.sim.state.body_q.assign(poses)
    out = env.step_tensors(torch.zeros(NUM_ENVS, 9))
    assert out["diverged"][:, 0].tolist() == [False, True, False]
    assert out["truncated"][1].item() and not out["truncated"][0].item()
    for key in ("observation", "reward", "bar_angle"):
        assert torch.isfinite(out[key]).all(), key
    assert out["observation"][1, 18:21].tolist() == pytest.approx([0.0, 0.0, -0.95], abs=5e-4)


def test_a_diverged_world_raises_when_asked():
    """With on_diverged="raise" the step raises RuntimeError naming the world."""
    env = RodManipulatorEnv(2, seed=0, on_diverged="raise")
    poses = env.sim.state.body_q.numpy()
    poses[env.sim.layout.bar_body, 2] = np.inf
    env.sim.state.body_q.assign(poses)
    with pytest.raises(RuntimeError, match=r"environment\(s\) \[0\] diverged"):
        env.step_tensors(torch.zeros(2, 9))


def test_render_returns_an_rgb_frame(env):
    """render(env_index) draws a uint8 [H, W, 3] picture with the fingers, the bar and the floor in it."""
    env.reset()
    frame = env.render(2, width=160, height=120)
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20
    with pytest.raises(ValueError, match="env_index"):
        env.render(NUM_ENVS)


def test_a_grasped_start_holds_the_bar_and_resets_to_the_grasp():
    """start="grasped": every episode begins in a grasp node with tot_ang 0; holding the grasp pose keeps the
    contact, swinging it turns the bar, and a partial reset brings back the grasped state, not the rest state."""
    env = RodManipulatorEnv(2, seed=0, start="grasped")
    out = env.reset_tensors()
    assert ((out["contact"] >= 1) & (out["contact"] <= 4)).all()
    assert torch.equal(out["bar_angle"], torch.zeros(2, 1))
    grasped = out["observation"].clone()
    swing = [squeeze_action(0.33, 0.5, CENTRED_PITCH + s, lean=0.2) for s in (0.0, 0.1, 0.2, 0.3)]
    for action in swing:
        out = env.step_tensors(torch.tensor(action).expand(2, -1))
        assert (out["contact"] >= 1).all()
    assert (out["bar_angle"].abs() > 5.0).all()
    out = env.reset_tensors(torch.tensor([True, False]))
    assert torch.allclose(out["observation"][0, :22], grasped[0, :22], atol=1e-5)
    assert out["bar_angle"][0].item() == 0.0 and out["bar_angle"][1].item() != 0.0
    with pytest.raises(ValueError, match="start must be one of"):
        RodManipulatorEnv(1, start="held")
