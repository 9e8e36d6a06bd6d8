"""Stacked tanh-Gaussian actors, twin critics and their collection policies."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch.distributions import Independent, Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.sac import (
    GoalConditionedSACPolicy,
    NodeSACPolicy,
    StackedTanhGaussianActor,
    StackedTwinQ,
    tanh_gaussian_sample,
)


def test_tanh_gaussian_log_prob_matches_torch_transformed_distribution():
    """log pi of u = tanh(z) equals TransformedDistribution(Normal, TanhTransform).log_prob(u) (1e-4)."""
    torch.manual_seed(0)
    mu = torch.randn(64, 3)
    log_std = torch.empty(64, 3).uniform_(-1.5, 0.5)
    u, z, log_prob = tanh_gaussian_sample(mu, log_std)
    reference = Independent(TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()]), 1)
    assert torch.equal(u, torch.tanh(z))
    torch.testing.assert_close(log_prob, reference.log_prob(u), atol=1e-4, rtol=0)


def test_mask_leaves_masked_dimensions_out_of_log_prob():
    """With a mask, log pi sums the real dimensions only, whatever the masked dimensions' parameters are."""
    torch.manual_seed(0)
    mu, log_std = torch.randn(8, 3), torch.empty(8, 3).uniform_(-1.0, 0.0)
    mask = torch.tensor([True, True, False])
    torch.manual_seed(1)
    u, _, log_prob = tanh_gaussian_sample(mu, log_std, mask=mask)
    per_dim = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()]).log_prob(u)
    torch.testing.assert_close(log_prob, per_dim[:, :2].sum(-1), atol=1e-4, rtol=0)
    mu[:, 2], log_std[:, 2] = 50.0, -7.0
    torch.manual_seed(1)
    _, _, changed = tanh_gaussian_sample(mu, log_std, mask=mask)
    torch.testing.assert_close(changed, log_prob)


def test_actor_clamps_log_std_and_deterministic_is_tanh_mu():
    """log_std is clamped to [-20, 2]; the deterministic action is tanh(mu)."""
    torch.manual_seed(0)
    actor = StackedTanhGaussianActor(2, 4, 2, num_cells=16, depth=2)
    with torch.no_grad():
        actor.net.biases[-1][..., 2:] += 100.0
    x = torch.randn(2, 5, 4)
    mu, log_std = actor.distribution_params(x)
    assert torch.all(log_std == 2.0)
    action, log_prob = actor(x, deterministic=True)
    torch.testing.assert_close(action, torch.tanh(mu))
    assert log_prob.shape == (2, 5)
    sampled, _ = actor(x)
    assert sampled.shape == (2, 5, 2) and sampled.abs().max() <= 1.0


def test_twin_q_critics_are_independent_stacks():
    """Q_{m,k} is stack m*K+k of the 2K-stack MLP; shared and per-stack inputs agree."""
    torch.manual_seed(0)
    critic = StackedTwinQ(3, 4, 2, num_cells=16, depth=2)
    obs, act = torch.randn(6, 4), torch.rand(6, 2)
    q = critic(obs, act)
    assert q.shape == (2, 3, 6)
    raw = critic.net(torch.cat([obs, act], -1))[..., 0]
    torch.testing.assert_close(q, raw.view(2, 3, 6))
    torch.testing.assert_close(critic(obs.expand(3, 6, 4), act.expand(3, 6, 2)), q)
    torch.testing.assert_close(critic(obs, act.expand(3, 6, 2)), q)
    assert not torch.allclose(q[0], q[1])


def _node_batch(num_envs: int, obs_dim: int) -> TensorDict:
    return TensorDict(
        {"observation": torch.randn(num_envs, obs_dim), "node": torch.tensor([0, 2, 1, 2, 0, 1])[:num_envs]},
        [num_envs],
    )


def test_node_policy_uses_each_envs_node_and_exploration_type():
    """NodeSACPolicy: row n acts with stack node[n]; DETERMINISTIC gives tanh(mu), RANDOM samples."""
    torch.manual_seed(0)
    actor = StackedTanhGaussianActor(3, 4, 1, num_cells=16, depth=2)
    policy = NodeSACPolicy(actor)
    td = _node_batch(6, 4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td.clone())
    mu, _ = actor.distribution_params(td["observation"])
    expected = torch.stack([torch.tanh(mu[node, n]) for n, node in enumerate(td["node"].tolist())])
    torch.testing.assert_close(out["action"], expected)
    assert out["action_log_prob"].shape == (6,)
    with set_exploration_type(ExplorationType.RANDOM):
        first, second = policy(td.clone())["action"], policy(td.clone())["action"]
    assert not torch.allclose(first, second)
    torch.testing.assert_close(policy(td.clone())["action"], expected)  # default outside a context: deterministic


def test_goal_conditioned_policy_appends_goal_code():
    """The external policy acts on [observation | goal_code(goal, node)] with the node's stack."""
    torch.manual_seed(0)
    for mode in ("paper", "one_hot"):
        graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=5, goal_code_mode=mode)
        actor = StackedTanhGaussianActor(3, 4 + graph.goal_code_dim, 1, num_cells=16, depth=2)
        policy = GoalConditionedSACPolicy(actor, graph)
        td = _node_batch(4, 4)  # nodes 0, 2, 1, 2
        td["option", "goal"] = torch.tensor([1, 1, 2, 1])
        out = policy(td.clone())
        code = graph.goal_code(td["option", "goal"], td["node"])
        mu, _ = actor.distribution_params(torch.cat([td["observation"], code], -1))
        expected = torch.stack([torch.tanh(mu[node, n]) for n, node in enumerate(td["node"].tolist())])
        torch.testing.assert_close(out["action"], expected)
        assert policy.in_keys == ["observation", "node", ("option", "goal")]
