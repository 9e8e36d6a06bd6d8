"""CartStemContactGymEnv (Gymnasium face): checker, registration, info, options, episode limits, bad input."""

from __future__ import annotations

import math
import subprocess
import sys

import cgraph_envs
import gymnasium as gym
import numpy as np
import pytest
from cgraph_envs.cart_stem_contact.gym import CartStemContactGymEnv
from gymnasium.utils.env_checker import check_env

gym.register_envs(cgraph_envs)


def test_check_env_passes_without_warnings():
    """Gymnasium's check_env accepts the env, render included (warnings are errors in this suite)."""
    check_env(gym.make("cgraph/CartStemContact-v0", render_mode="rgb_array").unwrapped)


def test_gym_make_after_import():
    """`import cgraph_envs; gym.make("cgraph/CartStemContact-v0")` gives the env."""
    env = gym.make("cgraph/CartStemContact-v0")
    assert isinstance(env.unwrapped, CartStemContactGymEnv)
    assert env.observation_space.shape == (8,) and env.action_space.shape == (1,)


@pytest.mark.slow
def test_gym_make_with_module_prefix_and_no_import():
    """`gym.make("cgraph_envs:cgraph/CartStemContact-v0")` works in a fresh interpreter with no import first."""
    code = ("import gymnasium as gym; env = gym.make('cgraph_envs:cgraph/CartStemContact-v0'); "
            "obs, info = env.reset(seed=0); print(type(env.unwrapped).__name__, obs.shape)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.split() == ["CartStemContactGymEnv", "(8,)"]


def test_info_holds_the_contract_entries():
    """info has tip (x, z), nodes from base to tip, contact, config_rule, max_move and success, typed as promised."""
    env = CartStemContactGymEnv()
    obs, info = env.reset(seed=0)
    for current in (info, env.step(np.array([0.3], dtype=np.float32))[4]):
        assert set(current) == {"tip", "nodes", "contact", "config_rule", "max_move", "success"}
        assert current["tip"].shape == (2,) and current["nodes"].shape == (21, 2)
        assert isinstance(current["contact"], int) and isinstance(current["config_rule"], int)
        assert isinstance(current["max_move"], float) and isinstance(current["success"], bool)
        np.testing.assert_array_equal(current["nodes"][-1], current["tip"])
    assert obs.dtype == np.float32
    assert info["nodes"][0, 1] == 0.0 and info["nodes"][-1, 1] == pytest.approx(30.0, abs=1e-4)
    assert info["nodes"][0, 0] == obs[0] and info["tip"][0] == obs[1]


def test_reset_options_pin_the_scene():
    """options x_left, x_right, x_cart, x_goal appear in the observation; an unknown option raises."""
    env = CartStemContactGymEnv()
    obs, info = env.reset(seed=1, options={"x_left": -5.5, "x_right": 4.5, "x_cart": 0.5, "x_goal": -1.0})
    assert obs.tolist() == [0.5, 0.5, -5.5, 4.5, 2.0, 1.0, 2.0, -1.0]
    assert info["max_move"] == pytest.approx(6.5)
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"goal": 1.0})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"x_goal": math.nan})


def test_truncated_after_30_actions_and_terminated_on_success():
    """An unreachable goal truncates after exactly 30 actions; a goal under the tip terminates at once."""
    env = CartStemContactGymEnv()
    env.reset(seed=0, options={"x_goal": 50.0})
    flags = [env.step(np.zeros(1, dtype=np.float32))[2:4] for _ in range(30)]
    assert flags[:29] == [(False, False)] * 29 and flags[29] == (False, True)
    _, info = env.reset(options={"x_cart": 1.0, "x_goal": 1.0})
    _, reward, terminated, truncated, info = env.step(np.array([1.0 / info["max_move"]], dtype=np.float32))
    assert terminated and not truncated and info["success"] and reward == pytest.approx(0.0, abs=1e-4)


def test_same_seed_same_episode():
    """reset(seed=s) followed by the same actions repeats the episode bit for bit."""
    env = CartStemContactGymEnv(reset_mode="sofagym2022")
    actions = np.random.default_rng(0).uniform(-1, 1, size=(30, 1)).astype(np.float32)
    episodes = []
    for _ in range(2):
        obs, _ = env.reset(seed=42)
        episodes.append([obs] + [env.step(action)[0] for action in actions])
    np.testing.assert_array_equal(np.stack(episodes[0]), np.stack(episodes[1]))
    assert episodes[0][0][7] == 7.0  # sofagym2022: the first episode after seeding uses the default goal x = 7


def test_bad_actions():
    """A NaN action raises ValueError and leaves the state; an out-of-range action is clipped."""
    env = CartStemContactGymEnv()
    obs, info = env.reset(seed=3)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match="one value"):
        env.step(np.zeros(2, dtype=np.float32))
    np.testing.assert_array_equal(env.batched_env.beam_nodes()[0].numpy(), info["nodes"])
    clipped = env.step(np.array([7.0], dtype=np.float32))[0]
    env.reset(seed=3)
    np.testing.assert_array_equal(env.step(np.array([1.0], dtype=np.float32))[0], clipped)


def test_render_rgb_array():
    """render() gives an RGB uint8 frame with render_mode="rgb_array" and None without a render mode."""
    env = CartStemContactGymEnv(render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    plain = CartStemContactGymEnv()
    plain.reset(seed=0)
    assert plain.render() is None
