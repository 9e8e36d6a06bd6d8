"""The Gymnasium face of RodManipulator: registration, check_env, options, info, bad input and divergence."""

from __future__ import annotations

import subprocess
import sys

import cgraph_envs
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env


@pytest.fixture(scope="module")
def env():
    """One Gymnasium env shared by the tests of this file."""
    env = gym.make(cgraph_envs.ROD_MANIPULATOR_ID, render_mode="rgb_array", width=96, height=72)
    yield env
    env.close()


@pytest.mark.slow
def test_the_id_is_registered_on_import():
    """Importing cgraph_envs registers cgraph/RodManipulator-v0; without the import the module-prefixed id works."""
    assert "cgraph/RodManipulator-v0" in gym.registry
    code = ("import gymnasium as gym; env = gym.make('cgraph_envs:cgraph/RodManipulator-v0'); "
            "print(env.observation_space.shape, env.action_space.shape)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
    assert result.stdout.strip().splitlines()[-1] == "(23,) (9,)"


def test_check_env_is_clean(env):
    """Gymnasium's check_env passes (warnings are errors in this test suite). Its steps take actions from the action
    space, seeded here: about 1 in 40 uniform first actions makes the simulation diverge (a known limitation,
    docs/envs/rod_manipulator.md), which is not what this interface check is about."""
    env.unwrapped.action_space.seed(0)
    check_env(env.unwrapped, skip_render_check=False)


def test_reset_pins_the_goal_and_info_holds_the_contract_keys(env):
    """options={"goal": degrees} pins the goal; info holds contact, bar_angle, goal and success. The step takes the
    zero action (fingers straight, base at mid height), not a sample of the action space: a sample depended on the
    draws of the tests before (run alone, an unseeded one made the simulation diverge about 1 run in 40)."""
    observation, info = env.reset(seed=3, options={"goal": 123.0})
    assert observation.shape == (23,) and observation.dtype == np.float32
    assert observation[22] == 123.0 and info == {"contact": 0, "bar_angle": 0.0, "goal": 123.0, "success": False}
    observation, reward, terminated, truncated, info = env.step(np.zeros(9, dtype=np.float32))
    assert set(info) == {"contact", "bar_angle", "goal", "success"} and isinstance(reward, float)
    assert not terminated and not truncated


def test_seeded_goals_repeat(env):
    """The same seed gives the same sampled goal."""
    first = env.reset(seed=11)[1]["goal"]
    assert env.reset(seed=11)[1]["goal"] == first and 1 <= first <= 359


def test_bad_input_raises_value_error(env):
    """Unknown options, bad goals, wrong action sizes and NaN actions raise ValueError; a NaN changes nothing."""
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"x_goal": 1.0})
    with pytest.raises(ValueError, match="one finite number"):
        env.reset(options={"goal": float("nan")})
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        env.step(np.zeros(8, dtype=np.float32))
    before = env.unwrapped.batched_env.sim.state.body_q.numpy().copy()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(9, np.nan, dtype=np.float32))
    assert np.array_equal(before, env.unwrapped.batched_env.sim.state.body_q.numpy())


def test_a_diverged_simulation_raises(env):
    """The single env has no batch to reset inside: a diverged simulation raises RuntimeError."""
    env.reset(seed=0)
    sim = env.unwrapped.batched_env.sim
    poses = sim.state.body_q.numpy()
    poses[sim.layout.bar_body, 1] = np.nan
    sim.state.body_q.assign(poses)
    with pytest.raises(RuntimeError, match="diverged"):
        env.step(np.zeros(9, dtype=np.float32))
    env.reset(seed=0)


def test_render_gives_an_rgb_array(env):
    """render_mode="rgb_array" returns a uint8 frame of the requested size."""
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (72, 96, 3) and frame.dtype == np.uint8
