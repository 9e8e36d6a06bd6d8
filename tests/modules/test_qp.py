"""ProxSuite QP internal agent: closed form and scipy agreement, active bounds, fallbacks, the cart adapter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear

from cgraph_trl.modules.qp import QPInternalAgent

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


def test_the_torch_backend_matches_the_closed_form_and_proxsuite():
    """backend="torch" (projected Newton in torch): 1,000 1-D QPs within 1e-6 of the closed form, and 500 QPs each of
    m = 3, p = 2 (a near-singular Hessian: rank 2 plus eps) and m = 4, p = 6 within 1e-6 of ProxSuite, none falling
    back."""
    rng = np.random.default_rng(0)
    n = 1000
    y0, goal, s = rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-1.5, 1.5, n)
    lower, upper = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    agent = QPInternalAgent(eps=EPS, backend="torch")
    u = agent(torch.tensor(y0)[:, None], torch.tensor(s)[:, None, None], torch.tensor(goal)[:, None],
              torch.tensor(lower)[:, None], torch.tensor(upper)[:, None])
    assert np.abs(u[:, 0].numpy() - closed_form(y0, s, goal, lower, upper)).max() < 1e-6
    for m, p in ((3, 2), (4, 6)):
        problem = (torch.tensor(rng.normal(size=(500, p))), torch.tensor(rng.normal(size=(500, p, m))),
                   torch.tensor(rng.normal(size=(500, p)) * 3), -torch.tensor(rng.uniform(0.1, 1.0, (500, m))),
                   torch.tensor(rng.uniform(0.1, 1.0, (500, m))))
        reference = QPInternalAgent(eps=EPS)(*problem)
        torch_agent = QPInternalAgent(eps=EPS, backend="torch")
        torch.testing.assert_close(torch_agent(*problem), reference, atol=1e-6, rtol=0)
        assert int(torch_agent.fallbacks) == 0
    assert int(agent.fallbacks) == 0


def test_the_torch_backend_falls_back_where_proxsuite_does():
    """NaN data and an empty box: the same fallback flags and clamped zero moves as ProxSuite's, counted."""
    y0 = torch.tensor([[0.0], [float("nan")], [0.0], [0.0]], dtype=torch.float64)
    s = torch.ones(4, 1, 1, dtype=torch.float64)
    goal = torch.ones(4, 1, dtype=torch.float64)
    lower = torch.tensor([[-1.0], [-1.0], [0.5], [0.2]], dtype=torch.float64)
    upper = torch.tensor([[1.0], [1.0], [-0.5], [1.0]], dtype=torch.float64)
    reference, agent = QPInternalAgent(eps=EPS), QPInternalAgent(eps=EPS, backend="torch")
    expected = reference(y0, s, goal, lower, upper)
    u = agent(y0, s, goal, lower, upper)
    assert agent.last_fallback.tolist() == reference.last_fallback.tolist() == [False, True, True, False]
    assert int(agent.fallbacks) == 2 and torch.isfinite(u).all()
    torch.testing.assert_close(u, expected, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="backend must be one of"):
        QPInternalAgent(backend="cvxpy")
