"""ProxSuite QP internal agent: closed form and scipy agreement, active bounds, fallbacks, the cart adapter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear
from tensordict import TensorDict

from cgraph_trl.modules.qp import CartStemContactQPAgent, QPInternalAgent

EPS = 1e-3


def closed_form(y0, s, goal, lower, upper, eps=EPS):
    """u* = clip(S (y_goal - y0) / (S^2 + eps), bounds): the exact 1-D solution."""
    return np.clip(s * (goal - y0) / (s**2 + eps), lower, upper)


def test_one_dimensional_matches_closed_form_batch_of_1000():
    """1,000 random 1-D QPs solved in one call agree with the closed form to 1e-6, many with an active bound."""
    rng = np.random.default_rng(0)
    n = 1000
    y0, goal = rng.uniform(-10, 10, n), rng.uniform(-10, 10, n)
    s = rng.uniform(-1.5, 1.5, n)
    lower, upper = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    agent = QPInternalAgent(eps=EPS)
    u = agent(torch.tensor(y0)[:, None], torch.tensor(s)[:, None, None], torch.tensor(goal)[:, None],
              torch.tensor(lower)[:, None], torch.tensor(upper)[:, None])
    expected = closed_form(y0, s, goal, lower, upper)
    assert u.shape == (n, 1) and u.dtype == torch.float64
    assert np.abs(u[:, 0].numpy() - expected).max() < 1e-6
    at_bound = np.isclose(expected, lower) | np.isclose(expected, upper)
    assert 100 < at_bound.sum() < n  # both regimes are exercised
    assert int(agent.fallbacks) == 0 and not agent.last_fallback.any()


def test_multi_dimensional_matches_scipy():
    """m = 3, p = 2 box-constrained QPs agree with scipy's lsq_linear on the equivalent stacked least squares."""
    rng = np.random.default_rng(1)
    n, p, m = 20, 2, 3
    s = rng.normal(size=(n, p, m))
    y0, goal = rng.normal(size=(n, p)), rng.normal(size=(n, p)) * 3
    lower, upper = -rng.uniform(0.2, 1.0, (n, m)), rng.uniform(0.2, 1.0, (n, m))
    u = QPInternalAgent(eps=EPS)(*(torch.tensor(x) for x in (y0, s, goal, lower, upper))).numpy()
    active = 0
    for k in range(n):
        # 0.5||y0 + S u - g||^2 + 0.5 eps ||u||^2 = 0.5 || [S; sqrt(eps) I] u - [g - y0; 0] ||^2
        a = np.vstack([s[k], np.sqrt(EPS) * np.eye(m)])
        b = np.concatenate([goal[k] - y0[k], np.zeros(m)])
        ref = lsq_linear(a, b, bounds=(lower[k], upper[k]), tol=1e-12, method="bvls").x
        np.testing.assert_allclose(u[k], ref, atol=1e-6)
        active += int(np.isclose(ref, lower[k]).any() or np.isclose(ref, upper[k]).any())
    assert active > 5


def test_unsolvable_problems_fall_back_and_are_counted():
    """NaN data, an empty box and a solver stopped at max_iter give the clamped zero move and are counted."""
    agent = QPInternalAgent(eps=EPS)
    y0 = torch.tensor([[0.0], [float("nan")], [0.0], [0.0]], dtype=torch.float64)
    s = torch.ones(4, 1, 1, dtype=torch.float64)
    goal = torch.ones(4, 1, dtype=torch.float64)
    lower = torch.tensor([[-1.0], [-1.0], [0.5], [0.2]], dtype=torch.float64)
    upper = torch.tensor([[1.0], [1.0], [-0.5], [1.0]], dtype=torch.float64)
    u = agent(y0, s, goal, lower, upper)
    assert agent.last_fallback.tolist() == [False, True, True, False] and int(agent.fallbacks) == 2
    assert u[:, 0].tolist() == pytest.approx([1 / (1 + EPS), 0.0, 0.0, 1 / (1 + EPS)], abs=1e-6)
    assert torch.isfinite(u).all()
    stopped = QPInternalAgent(eps=EPS, max_iter=1)
    u = stopped(torch.zeros(1, 2), torch.tensor([[[1.0, 0.5], [0.3, 2.0]]]), torch.tensor([[4.0, -3.0]]),
                torch.tensor([[0.2, -1.0]]), torch.tensor([[1.0, 1.0]]))
    assert stopped.last_fallback.tolist() == [True] and int(stopped.fallbacks) == 1
    torch.testing.assert_close(u, torch.tensor([[0.2, 0.0]]))  # zero move projected onto the box


def test_bad_shapes_are_rejected():
    """Inconsistent shapes and a non-positive regularisation raise ValueError."""
    with pytest.raises(ValueError, match="y_goal"):
        QPInternalAgent()(torch.zeros(2, 1), torch.ones(2, 1, 1), torch.zeros(3, 1), torch.zeros(2, 1),
                          torch.ones(2, 1))
    with pytest.raises(ValueError, match="eps"):
        QPInternalAgent(eps=0.0)


def cart_td(x_cart, x_tip, x_goal, sensitivity, max_move):
    n = len(x_cart)
    observation = torch.zeros(n, 8)
    observation[:, 0], observation[:, 1], observation[:, 7] = (torch.tensor(v) for v in (x_cart, x_tip, x_goal))
    observation[:, 2], observation[:, 3], observation[:, 4:7] = -6.0, 6.0, torch.tensor([2.0, 1.0, 2.0])
    return TensorDict({"observation": observation, "tip_sensitivity": torch.tensor(sensitivity)[:, None],
                       "max_move": torch.tensor(max_move)[:, None]}, batch_size=[n])


def test_cart_adapter_bounds_and_action():
    """The cart move is the 1-D QP under |u| <= 0.6 cm and |x_cart + u| <= max_move; action = (x_cart + u) / M."""
    agent = CartStemContactQPAgent()
    assert agent.max_step == pytest.approx(0.6)
    td = agent(cart_td(x_cart=[0.0, 0.0, 7.8, 2.0, 9.0], x_tip=[1.0, 1.0, 7.0, 2.0, 9.0],
                       x_goal=[1.1, -5.0, 10.0, 1.0, 0.0], sensitivity=[1.0, 0.8, 1.0, 0.0, 1.0],
                       max_move=[8.0, 8.0, 8.0, 8.0, 8.0]))
    u = [
        0.1 / (1 + EPS),  # free move, inside both bounds
        -0.6,  # speed limit active
        0.2,  # cart range active: x_cart + u <= 8
        0.0,  # no sensitivity: nothing to gain
        -0.6,  # cart beyond the range: full-speed move back
    ]
    x_cart = torch.tensor([0.0, 0.0, 7.8, 2.0, 9.0])
    expected = ((x_cart + torch.tensor(u)) / 8.0).clamp(-1, 1)
    torch.testing.assert_close(td["action"][:, 0], expected, atol=1e-6, rtol=0)
    assert td["action"].shape == (5, 1) and int(agent.solver.fallbacks) == 0


def test_cart_adapter_reduces_tip_error_in_the_environment():
    """From a free-space start, QP actions drive |x_tip - x_goal| to the success radius in the Warp simulator."""
    env_module = pytest.importorskip("cgraph_envs.cart_stem_contact.env")
    env = env_module.CartStemContactEnv(4, linearisation=True, seed=0)
    goals = torch.tensor([2.5, -2.5, 1.0, -1.5])
    pins = {"x_left": torch.full((4,), -6.0), "x_right": torch.full((4,), 6.0), "x_cart": torch.zeros(4),
            "x_goal": goals}
    out = env.reset_tensors(pins=pins)
    agent = CartStemContactQPAgent()
    error0 = (out["observation"][:, 1] - goals).abs()
    errors = []
    for _ in range(20):
        td = agent(TensorDict({key: out[key] for key in agent.in_keys}, batch_size=[4]))
        out = env.step_tensors(td["action"])
        errors.append((out["observation"][:, 1] - goals).abs())
    errors = torch.stack(errors)
    assert (out["contact"] == 1).all()  # stayed in free space
    assert (errors[-1] < 0.15).all() and (errors[-1] < 0.1 * error0).all()
    assert int(agent.solver.fallbacks) == 0
