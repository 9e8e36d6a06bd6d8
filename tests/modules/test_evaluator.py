"""Stacked Evaluator: attention over neighbour keys, masking of padded slots, collection policy."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.evaluator import EvaluatorPolicy, StackedEvaluatorActor
from cgraph_trl.modules.sac import tanh_gaussian_sample

CART_STEM = [[0, 1], [0, 1, 2], [1, 2]]
ROD = [[0, 4], [1, 4], [2], [3, 2], [4]]


def test_logits_match_hand_attention():
    """mu = Q_mu H_i^T / sqrt(d), log sigma = clamp(Q_sigma H_i^T), H_i = identifiers of N_i in slot order."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    evaluator = StackedEvaluatorActor(graph, 8, num_cells=16, depth=2)
    obs = torch.randn(5, 8)
    mu, log_std = evaluator.distribution_params(obs)
    q = evaluator.net(obs)
    for node in range(3):
        keys = torch.stack([graph.identifiers[j] for j in graph.neighbour_index[node].tolist()]).detach()
        torch.testing.assert_close(mu[node], q[node, :, :6] @ keys.T / math.sqrt(6))
        torch.testing.assert_close(log_std[node], (q[node, :, 6:] @ keys.T).clamp(-20, 2))
    probs, _ = evaluator(obs, deterministic=True)
    for node in range(3):
        degree = int(graph.degree[node])
        torch.testing.assert_close(probs[node, :, :degree], torch.softmax(mu[node, :, :degree], -1))


def test_padding_gets_zero_probability_and_no_log_prob():
    """Padded slots have p = 0, p sums to 1 over real slots, log pi is the tanh-Gaussian of the real slots only."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    evaluator = StackedEvaluatorActor(graph, 8, num_cells=16, depth=2)
    obs = torch.randn(7, 8)
    torch.manual_seed(3)
    probs, log_prob = evaluator(obs)
    assert torch.all(probs[0, :, 2] == 0) and torch.all(probs[2, :, 2] == 0) and torch.all(probs[1] > 0)
    torch.testing.assert_close(probs.sum(-1), torch.ones(3, 7))
    mu, log_std = evaluator.distribution_params(obs)
    torch.manual_seed(3)
    u, _, expected = tanh_gaussian_sample(mu, log_std, mask=graph.neighbour_mask[:, None, :])
    torch.testing.assert_close(log_prob, expected)
    masked_u = u.masked_fill(~graph.neighbour_mask[:, None, :], -math.inf)
    torch.testing.assert_close(probs, torch.softmax(masked_u, -1))
    # node 0 by hand over its two real slots (the padded third slot's draw plays no part)
    noise = (torch.atanh(u[0, :, :2].clamp(-1 + 1e-6, 1 - 1e-6)) - mu[0, :, :2]) / log_std[0, :, :2].exp()
    by_hand = (-0.5 * noise**2 - log_std[0, :, :2] - 0.5 * math.log(2 * math.pi)
               - torch.log1p(-u[0, :, :2] ** 2)).sum(-1)
    torch.testing.assert_close(log_prob[0], by_hand, atol=1e-3, rtol=1e-4)


def test_degree_one_nodes_always_stay():
    """In the Rod graph, nodes 2 and 4 (degree 1) choose themselves with p = 1, sampled or deterministic."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(ROD, identifier_dim=10)
    evaluator = StackedEvaluatorActor(graph, 23, num_cells=16, depth=2)
    policy = EvaluatorPolicy(evaluator)
    node = torch.tensor([2, 4] * 50)
    td = TensorDict({"observation": 10 * torch.randn(100, 23), "node": node}, [100])
    for exploration in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(exploration):
            out = policy(td.clone())
        assert torch.all(out["evaluator", "slot"] == 0) and torch.equal(out["evaluator", "goal"], node)
        assert torch.all(out["evaluator", "probs"][:, 0] == 1) and torch.all(out["evaluator", "probs"][:, 1] == 0)


def test_policy_writes_choice_of_each_envs_node():
    """EvaluatorPolicy: probs of the env's node, slot = argmax p, goal = neighbour_index[node, slot]."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    evaluator = StackedEvaluatorActor(graph, 8, num_cells=16, depth=2)
    policy = EvaluatorPolicy(evaluator)
    td = TensorDict({"observation": torch.randn(30, 8), "node": torch.randint(3, (30,))}, [30])
    out = policy(td.clone())  # deterministic outside a context
    probs, _ = evaluator(td["observation"], deterministic=True)
    for n, node in enumerate(td["node"].tolist()):
        torch.testing.assert_close(out["evaluator", "probs"][n], probs[node, n])
        slot = int(probs[node, n].argmax())
        assert out["evaluator", "slot"][n] == slot
        assert out["evaluator", "goal"][n] == graph.neighbours_of(node)[slot]
    assert out["evaluator", "log_prob"].shape == (30,)
    assert set(policy.out_keys) == {("evaluator", k) for k in ("probs", "slot", "goal", "log_prob")}


def test_key_modes():
    """"identifiers" keys follow the graph (detached); "fixed_random" keys are a saved buffer ignoring the graph."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    shared = StackedEvaluatorActor(graph, 8, num_cells=16, depth=2)
    fixed = StackedEvaluatorActor(graph, 8, num_cells=16, depth=2, keys="fixed_random")
    obs = torch.randn(4, 8)
    before_shared, before_fixed = shared.distribution_params(obs)[0], fixed.distribution_params(obs)[0]
    with torch.no_grad():
        graph.identifiers.mul_(2.0)
    assert not torch.allclose(shared.distribution_params(obs)[0], before_shared)
    torch.testing.assert_close(fixed.distribution_params(obs)[0], before_fixed)
    assert "fixed_keys" in fixed.state_dict()
    shared.distribution_params(obs)[0].sum().backward()
    assert graph.identifiers.grad is None
    assert {id(p) for p in shared.policy_parameters()} == {id(p) for p in shared.net.parameters()}
    assert shared.default_target_entropy().tolist() == [-2.0, -3.0, -2.0]
