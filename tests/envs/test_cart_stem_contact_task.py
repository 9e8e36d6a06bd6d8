"""Task logic of CartStemContact (pure torch): reset distribution, action scaling, reward, success and rule label."""

from __future__ import annotations

import math

import pytest
import torch
from cgraph_envs.cart_stem_contact.mdp import (
    FIRST_LAGGED_GOAL_X,
    OBSTACLE_HALF_DIAGONAL,
    SUCCESS_DISTANCE,
    action_to_command,
    compute_reward,
    compute_success,
    config_rule,
    make_observation,
    sample_reset,
)

NUM_DRAWS = 200_000


def _draw(mode: str, *, seed: int = 0, num: int = NUM_DRAWS, lagged=None, pins=None):
    generator = torch.Generator().manual_seed(seed)
    lagged = torch.full((num,), FIRST_LAGGED_GOAL_X) if lagged is None else lagged
    return sample_reset(generator, num, mode=mode, lagged_goal_x=lagged, pins=pins)


def _fraction(flags: torch.Tensor) -> float:
    return flags.float().mean().item()


def test_sofagym2022_start_statistics_match_reference():
    """The sign-flip clamp gives the reference's 26.4 % point mass, 4.8 % beyond b1, 3.7 % in the right obstacle."""
    scene = _draw("sofagym2022")
    x0 = scene.x_cart
    assert x0.min().item() >= -3.0 and x0.max().item() <= 3.0
    # 200k draws: a proportion's standard error is <= 0.11 %; the tolerances are about 4 of them.
    assert _fraction(x0 == scene.x_left + 3.0) == pytest.approx(0.264, abs=0.004)
    assert _fraction(x0 > scene.x_right - 3.0) == pytest.approx(0.048, abs=0.003)
    assert _fraction(x0 > scene.x_right - OBSTACLE_HALF_DIAGONAL) == pytest.approx(0.037, abs=0.003)
    assert _fraction(x0 > scene.x_right - OBSTACLE_HALF_DIAGONAL - 0.3) == pytest.approx(0.057, abs=0.003)


def test_fixed_start_goal_and_max_move_ranges():
    """Fixed mode starts in [x_left + 3, x_right - 3]; goals lie 0-3.5 cm inside a centre, 80.8 % behind it."""
    scene = _draw("fixed")
    assert bool((scene.x_cart >= scene.x_left + 3.0).all()) and bool((scene.x_cart <= scene.x_right - 3.0).all())
    assert bool((scene.x_left >= -6.0).all() & (scene.x_left <= -4.0).all())
    assert bool((scene.x_right >= 4.0).all() & (scene.x_right <= 6.0).all())
    left_goal = scene.x_goal - scene.x_left
    right_goal = scene.x_right - scene.x_goal
    offset = torch.where(left_goal < right_goal, left_goal, right_goal)
    assert offset.min().item() >= 0.0 and offset.max().item() <= 3.5 + 1e-6
    assert _fraction(offset < OBSTACLE_HALF_DIAGONAL) == pytest.approx(0.808, abs=0.004)
    assert _fraction(left_goal < right_goal) == pytest.approx(0.5, abs=0.005)
    assert scene.max_move.min().item() >= 5.0 and scene.max_move.max().item() <= 7.0
    assert scene.max_move.mean().item() == pytest.approx(6.333, abs=0.01)  # E[max(|low - 1|, high + 1)] = 19/3
    assert torch.equal(scene.max_move, torch.maximum((scene.x_left - 1).abs(), scene.x_right + 1))


def test_sofagym2022_goal_lag():
    """The goal used is the one drawn at the previous reset (7 at first): offsets span [-1.9, 5.5], 9.5 % beyond."""
    first = _draw("sofagym2022")
    assert bool((first.x_goal == FIRST_LAGGED_GOAL_X).all())
    second = sample_reset(torch.Generator().manual_seed(1), NUM_DRAWS, mode="sofagym2022",
                          lagged_goal_x=first.sampled_goal_x)
    assert torch.equal(second.x_goal, first.sampled_goal_x)
    drawn_on_left = first.sampled_goal_x < 0.5 * (first.x_left + first.x_right)
    offset = torch.where(drawn_on_left, second.x_goal - second.x_left, second.x_right - second.x_goal)
    # Exact support [-2, 5.5] (obstacle shifts of up to 2 cm on top of [0, 3.5]); the reference's MC saw [-1.9, 5.5].
    assert offset.min().item() >= -2.0 and offset.max().item() <= 5.5
    assert offset.min().item() < -1.5 and offset.max().item() > 5.0
    assert _fraction(offset < 0.0) == pytest.approx(0.095, abs=0.004)


def test_fixed_mode_has_no_goal_lag():
    """In fixed mode the goal used is the goal drawn at the same reset."""
    scene = _draw("fixed", num=1000)
    assert torch.equal(scene.x_goal, scene.sampled_goal_x)


def test_same_seed_same_draw_and_different_seed_differs():
    """A seeded generator fixes every draw bit for bit."""
    a, b, c = _draw("fixed", seed=5, num=64), _draw("fixed", seed=5, num=64), _draw("fixed", seed=6, num=64)
    assert torch.equal(a.x_cart, b.x_cart) and torch.equal(a.x_goal, b.x_goal)
    assert not torch.equal(a.x_cart, c.x_cart)


def test_pins_replace_draws_and_feed_the_derived_values():
    """Pinned obstacles drive start, goal and M; NaN pins sample; pinned x_cart / x_goal are used as given."""
    num = 10_000
    pins = {"x_left": torch.full((num,), -5.0), "x_right": torch.where(torch.arange(num) % 2 == 0, 4.5, math.nan)}
    scene = _draw("fixed", num=num, pins=pins)
    assert bool((scene.x_left == -5.0).all())
    assert bool((scene.x_right[0::2] == 4.5).all()) and bool((scene.x_right[1::2] != 4.5).all())
    assert bool((scene.x_cart >= -2.0).all() & (scene.x_cart <= scene.x_right - 3.0).all())
    assert torch.allclose(scene.max_move[0::2], torch.full((num // 2,), 6.0))
    pinned = _draw("sofagym2022", num=4, pins={"x_cart": torch.tensor(0.25), "x_goal": torch.tensor(1.5)})
    assert bool((pinned.x_cart == 0.25).all()) and bool((pinned.x_goal == 1.5).all())


def test_bad_pins_raise():
    """Unknown names, infinite values and wrong sizes are rejected."""
    with pytest.raises(ValueError, match="unknown"):
        _draw("fixed", num=2, pins={"x_middle": torch.zeros(2)})
    with pytest.raises(ValueError, match="finite"):
        _draw("fixed", num=2, pins={"x_goal": torch.tensor([0.0, math.inf])})
    with pytest.raises(ValueError, match="values"):
        _draw("fixed", num=2, pins={"x_goal": torch.zeros(3)})
    with pytest.raises(ValueError, match="mode"):
        _draw("sofagym", num=2)


def test_action_to_command_clips_scales_and_rejects_non_finite():
    """Command = clip(a, -1, 1) * M; a NaN or inf action raises naming the environment indices."""
    max_move = torch.tensor([5.0, 6.0, 7.0])
    command = action_to_command(torch.tensor([[0.5], [3.0], [-2.0]]), max_move)
    assert torch.equal(command, torch.tensor([2.5, 6.0, -7.0]))
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        action_to_command(torch.tensor([[math.nan], [0.0], [-math.inf]]), max_move)


def test_reward_and_success_formulas():
    """Reward max(-M, -|x_tip - x_goal|) / M, clipped at -1; success strictly below 0.15 cm."""
    x_goal = torch.zeros(4)
    x_tip = torch.tensor([0.0, 3.0, -20.0, 0.1])
    max_move = torch.full((4,), 6.0)
    assert torch.allclose(compute_reward(x_tip, x_goal, max_move), torch.tensor([0.0, -0.5, -1.0, -0.1 / 6]))
    assert compute_success(torch.tensor([0.0, 0.1499, 0.1501, -0.1]), torch.zeros(4)).tolist() == [
        True, True, False, True]
    assert SUCCESS_DISTANCE == 0.15


def test_observation_layout():
    """The observation is [x_cart, x_tip, x_left, x_right, 2, 1, 2, x_goal]."""
    obs = make_observation(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([[-5.0, 5.0]]), torch.tensor([3.0]))
    assert obs.tolist() == [[1.0, 2.0, -5.0, 5.0, 2.0, 1.0, 2.0, 3.0]]


def test_config_rule_boundaries_are_non_strict_and_ordered():
    """Label 0 up to x_left + 2.828 inclusive, 2 from x_right - 2.828 inclusive, 0 wins when both hold."""
    margin = torch.tensor(OBSTACLE_HALF_DIAGONAL, dtype=torch.float32)
    x_left, x_right = torch.tensor(-5.0), torch.tensor(5.0)
    x_cart = torch.stack([x_left + margin, torch.nextafter(x_left + margin, torch.tensor(9.0)), torch.tensor(0.0),
                          torch.nextafter(x_right - margin, torch.tensor(-9.0)), x_right - margin])
    obs = make_observation(x_cart, x_cart, torch.tensor([[-5.0, 5.0]]).expand(5, 2), torch.zeros(5))
    assert config_rule(obs).tolist() == [0, 1, 1, 1, 2]
    narrow = make_observation(torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([[-2.0, 2.0]]), torch.zeros(1))
    assert config_rule(narrow).tolist() == [0]  # both conditions hold: the left one is checked first
    assert config_rule(obs).dtype == torch.int64


def test_config_rule_on_a_boundary_does_not_depend_on_the_last_bit_of_a_square_root():
    """Regression (a fresh Intel AVX-512 VM labelled [1, 1, 1, 1, 1, 0, 2, 0]): states exactly on a boundary, in
    float64, get the non-strict labels on every CPU. The margin is the obstacles' own half-diagonal (a Python float,
    correctly rounded), not torch.sqrt of the observation, whose last bit differs between CPUs; adding it to x_left
    is one IEEE addition, the same everywhere."""
    half = 0.5 * math.sqrt(4.0**2 + 4.0**2)

    def obs(x_cart: float, x_left: float = -5.0, x_right: float = 5.0) -> list[float]:
        return [x_cart, x_cart, x_left, x_right, 2.0, 1.0, 2.0, 0.0]

    states = torch.tensor([obs(-5.0 + half), obs(-5.0 + half + 1e-3), obs(0.0), obs(5.0 - half - 1e-3),
                           obs(5.0 - half), obs(-7.0), obs(7.0), obs(-1.5, x_left=-4.0, x_right=4.0)],
                          dtype=torch.float64)
    assert config_rule(states).tolist() == [0, 1, 1, 1, 2, 0, 2, 0]
    assert config_rule(states[None]).shape == (1, 8)


def test_one_half_diagonal_everywhere():
    """The rule's default margin is the simulator's obstacle half-diagonal, and the env's label uses the env's own
    parameter: an env with smaller obstacles labels with its smaller margin."""
    import dataclasses

    from cgraph_envs import CartStemContactEnv
    from cgraph_envs.cart_stem_contact.sim import CartStemContactParams

    assert OBSTACLE_HALF_DIAGONAL == CartStemContactParams().obstacle_half_diagonal
    small = dataclasses.replace(CartStemContactParams(), obstacle_half_diagonal=2.0)
    env = CartStemContactEnv(1, seed=0, params=small)
    pins = {"x_left": torch.tensor([-6.0]), "x_right": torch.tensor([6.0]), "x_cart": torch.tensor([-3.5])}
    out = env.reset_tensors(pins=pins)  # 2.5 cm from the left centre: inside 2.828, outside 2.0
    assert out["config_rule"].tolist() == [1]
    assert config_rule(out["observation"]).tolist() == [0]


def test_episode_metrics_split_the_free_goal_failures_by_contact():
    """Four hand-made episodes (obstacles at -5 and 5 cm): a solved free goal whose trace goes on past its end, a
    free goal missed without contact, one missed after two options and touching the left obstacle, a solved goal
    behind the left obstacle reached through the right one after one option. The configurations are the env's
    config_rule labels (the node argument of a graph under the rule Selector; a SAC baseline's node is its run), so
    the controller's node does not enter."""
    from cgraph_envs.cart_stem_contact.graph_task import METRIC_NAMES, episode_metrics

    def observation(x_tip, x_goal):
        return [0.0, x_tip, -5.0, 5.0, 2.0, 1.0, 2.0, x_goal]

    goals, final_tips = [0.0, 1.0, -1.0, -4.0], [0.05, 1.5, 1.0, -4.1]
    start = torch.tensor([observation(0.0, goal) for goal in goals])
    episodes = {
        "observation": start[:, None].expand(4, 3, 8),
        "final_observation": torch.tensor([observation(x, goal) for x, goal in zip(final_tips, goals, strict=True)]),
        "config_rule": torch.tensor([[1, 1, 0], [1, 1, 1], [1, 0, 1], [1, 2, 2]]),  # 0 after episode 0's end
        "node": torch.zeros(4, 3, dtype=torch.long),  # a one-node SAC graph's
        "in_option": torch.tensor([[False, False, True], [False] * 3, [True, False, True], [True, True, False]]),
        "length": torch.tensor([2.0, 3.0, 3.0, 3.0]),
        "success": torch.tensor([True, False, False, True]),
    }
    metrics = episode_metrics(episodes)
    assert set(metrics) <= set(METRIC_NAMES) and "final_error/behind_right" not in metrics
    assert metrics["free_goals/failed_without_contact"] == pytest.approx(1 / 3)
    assert metrics["free_goals/failed_after_contact"] == pytest.approx(1 / 3)
    assert metrics["free_goals/error_failed_without_contact"] == pytest.approx(0.5)
    assert metrics["final_error/free"] == pytest.approx((0.05 + 0.5 + 2.0) / 3, rel=1e-6)
    assert metrics["contact_share/free"] == pytest.approx(1 / 9)
    assert metrics["final_error/behind_left"] == pytest.approx(0.1, rel=1e-5)
    assert metrics["contact_share/behind_left"] == pytest.approx(2 / 3)
    assert metrics["options_per_episode/free"] == pytest.approx(2 / 3)  # two in episode 2, none in 0 (after its end)
    assert metrics["options_per_episode/behind_left"] == 1.0  # one option of two actions
