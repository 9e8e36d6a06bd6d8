"""``pin_goals``: both environments play goals of one's choice (recipes/evaluate.py --goal) with the rest of each
episode drawn as usual, refuse goals outside the range their reset draws, and drop the pins on ``pin_goals(None)``."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs import CartStemContactEnv, RodManipulatorEnv
from cgraph_envs.cart_stem_contact import mdp as cart_mdp
from cgraph_envs.rod_manipulator.env import PIN_GOAL_KEY

NAN = float("nan")


def test_cart_pinned_goals_replace_only_the_goal_of_every_later_reset():
    """Pinned goals (NaN: drawn) replace observation entry 7 and the reward's goal of every reset, the obstacles and
    the start drawn as the unpinned env draws them; a partial reset keeps them; None brings the draws back."""
    env = CartStemContactEnv(3, seed=0)
    env.set_seed(5)
    drawn = [env.reset()["observation"].clone() for _ in range(2)]
    env.set_seed(5)
    env.pin_goals([-4.5, NAN, 2.0])
    for expected in drawn:
        observation = env.reset()["observation"]
        assert torch.equal(observation[:, :7], expected[:, :7])
        assert observation[:, 7].tolist() == [-4.5, expected[1, 7].item(), 2.0]
        assert torch.equal(env.episode_goals(), observation[:, 7])
    reset = env.reset().clone()
    reset.set("_reset", torch.tensor([[True], [False], [False]]))
    assert env.reset(reset)["observation"][0, 7].item() == -4.5
    env.pin_goals(None)
    env.set_seed(5)
    assert torch.equal(env.reset()["observation"], drawn[0])


def test_cart_a_goal_the_reset_pins_comes_before_the_pinned_one():
    env = CartStemContactEnv(2, seed=0)
    env.pin_goals(3.0)  # one value: every environment
    observation = env.reset_tensors(pins={"x_goal": torch.tensor([NAN, -1.0])})["observation"]
    assert observation[:, 7].tolist() == [3.0, -1.0]


def test_cart_goals_outside_the_drawn_range_are_refused_by_name():
    env = CartStemContactEnv(2, seed=0)
    assert CartStemContactEnv.GOAL_RANGE == cart_mdp.GOAL_RANGE == (-6.0, 6.0)
    with pytest.raises(ValueError, match=r"goals \[7.0\] lie outside \[-6, 6\] cm"):
        env.pin_goals([7.0, 0.0])
    with pytest.raises(ValueError, match="expected 1 or num_envs=2"):
        env.pin_goals([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="outside"):
        env.pin_goals(float("inf"))


def test_the_drawn_goals_lie_in_the_stated_range():
    """GOAL_RANGE is the span of sample_reset's goals (10,000 draws)."""
    sample = cart_mdp.sample_reset(torch.Generator().manual_seed(0), 10_000, mode="fixed",
                                    lagged_goal_x=torch.zeros(10_000))
    low, high = cart_mdp.GOAL_RANGE
    assert low <= float(sample.x_goal.min()) < low + 0.1 and high - 0.1 < float(sample.x_goal.max()) <= high


def test_rod_pinned_goals_set_every_later_reset():
    """RodManipulator: pinned goals (NaN: drawn) are the episodes' goals, the "pinned_goal" reset entry comes first,
    goals outside [1, 359] degrees are refused, and None brings the draws back."""
    env = RodManipulatorEnv(2, seed=0)
    env.set_seed(3)
    drawn = env.reset()["goal"].clone()
    env.set_seed(3)
    env.pin_goals([280.0, NAN])
    goal = env.reset()["goal"][:, 0]
    assert goal.tolist() == [280.0, drawn[1, 0].item()] and torch.equal(env.episode_goals(), goal)
    td = env.reset().clone()
    td.set(PIN_GOAL_KEY, torch.tensor([NAN, 45.0]))
    assert env.reset(td)["goal"][:, 0].tolist() == [280.0, 45.0]
    with pytest.raises(ValueError, match=r"lie outside \[1, 359\] deg"):
        env.pin_goals([0.5, 400.0])
    env.pin_goals(None)
    env.set_seed(3)
    assert torch.equal(env.reset()["goal"], drawn)
