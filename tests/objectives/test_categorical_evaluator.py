"""Categorical Evaluators and their discrete SAC loss: sampling, the critic's reading of the choice, the expected
soft values with neighbour bootstrapping (against per-sample loops), and a bandit with a closed-form soft optimum."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cgraph_trl.agents import EvaluatorSettings, SACSettings, make_sac_agent_kind
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.evaluator import (
    EvaluatorPolicy,
    StackedCategoricalEvaluatorActor,
    StackedCategoricalEvaluatorCritic,
    StackedEvaluatorActor,
    StackedEvaluatorCritic,
)
from cgraph_trl.objectives.sac import StackedCategoricalSACLoss, StackedSACUpdater

CART_STEM = [[0, 1], [0, 1, 2], [1, 2]]
OBS, CELLS = 5, 32


def make_loss(path: str = "dense") -> StackedCategoricalSACLoss:
    graph = ConfigurationGraph(CART_STEM, identifier_dim=8)
    return StackedCategoricalSACLoss(StackedCategoricalEvaluatorActor(graph, OBS, num_cells=CELLS, depth=2),
                                     StackedCategoricalEvaluatorCritic(graph, OBS, num_cells=CELLS, depth=2),
                                     neighbour_bootstrap=True, bootstrap=path)


def test_choices_are_sampled_from_softmax_of_the_attention_logits():
    """pi_i = softmax(Q H_i^T / sqrt(d)) on the real slots; 40,000 draws match it (0.01), never on the padding; the
    action is one-hot, its log-probability log pi(slot); deterministic takes the most probable slot."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    actor = StackedCategoricalEvaluatorActor(graph, 8, num_cells=16, depth=2)
    obs = torch.randn(8)
    probs, log_probs = actor.distribution(obs[None])
    query = actor.net(obs[None])
    for node in range(3):
        keys = graph.identifiers.detach()[graph.neighbour_index[node]]
        degree = int(graph.degree[node])
        expected = torch.softmax((query[node, 0] @ keys.T / math.sqrt(6))[:degree], -1)
        torch.testing.assert_close(probs[node, 0, :degree], expected)
        assert torch.all(probs[node, 0, degree:] == 0) and torch.all(log_probs[node, 0, degree:] == 0)
    choice, log_prob = actor(obs.expand(40_000, -1))
    assert torch.all(choice.sum(-1) == 1) and torch.all((choice == 0) | (choice == 1))
    torch.testing.assert_close(choice.mean(1), probs[:, 0], atol=0.01, rtol=0)
    torch.testing.assert_close(log_prob, (choice * log_probs).sum(-1))
    greedy, _ = actor(obs[None], deterministic=True)
    assert torch.equal(greedy[:, 0].argmax(-1), probs[:, 0].argmax(-1))


def test_policy_and_degree_one_nodes():
    """Through EvaluatorPolicy the choice is the sampled slot (slot = argmax of the one-hot); a node of degree 1 always
    stays, with entropy target 0; the default target is half of log |N_i|; a fraction outside [0, 1) is refused."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0, 4], [1, 4], [2], [3, 2], [4]], identifier_dim=10)
    actor = StackedCategoricalEvaluatorActor(graph, 23, num_cells=16, depth=2)
    node = torch.arange(5).repeat(40)
    with set_exploration_type(ExplorationType.RANDOM):
        out = EvaluatorPolicy(actor)(TensorDict({"observation": torch.randn(200, 23), "node": node}, [200]))
    slot = out["evaluator", "slot"]
    assert torch.equal(out["evaluator", "probs"].argmax(-1), slot)
    assert torch.all(slot[(node == 2) | (node == 4)] == 0)
    torch.testing.assert_close(actor.default_target_entropy(),
                               0.5 * torch.tensor([2.0, 2.0, 1.0, 2.0, 1.0]).log())
    with pytest.raises(ValueError, match="target_entropy_fraction"):
        StackedCategoricalEvaluatorActor(graph, 23, target_entropy_fraction=1.0)


def test_critic_reads_the_value_of_the_chosen_slot():
    """forward(s, a) = Q(s, .) at argmax a, for one-hot choices and for the warm-up's soft p alike, per stack."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=6)
    critic = StackedCategoricalEvaluatorCritic(graph, OBS, num_cells=16, depth=2)
    obs = torch.randn(3, 7, OBS)
    soft = torch.softmax(torch.randn(3, 7, 3), -1)
    values = critic.slot_values(obs)
    picked = critic(obs, soft)
    for m in range(2):
        for k in range(3):
            for b in range(7):
                assert picked[m, k, b] == values[m, k, b, int(soft[k, b].argmax())]
    shared = critic.slot_values(obs[0])
    torch.testing.assert_close(shared[:, 0], values[:, 0])


def boundary_batch(seed: int = 0) -> TensorDict:
    """A [3, 6] Evaluator batch whose next nodes cross to every neighbour, some transitions terminal."""
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(3, 6, OBS, generator=gen),
            "action": torch.nn.functional.one_hot(torch.randint(2, (3, 6), generator=gen), 3).float(),
            "reward": torch.randn(3, 6, 1, generator=gen),
            ("next", "observation"): torch.randn(3, 6, OBS, generator=gen),
            ("next", "done"): torch.rand(3, 6, 1, generator=gen) < 0.3,
            ("next", "node"): torch.tensor([[0, 1, 0, 1, 0, 0], [1, 0, 2, 1, 1, 2], [2, 1, 2, 2, 1, 2]]),
        },
        [3, 6],
    )


@pytest.mark.parametrize("twins", ["min", "mean"])
@pytest.mark.parametrize("backup_entropy", [True, False])
@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_target_is_the_expected_soft_value_of_the_next_nodes_choice(path, backup_entropy, twins):
    """y = r + gamma (1 - done) sum_a pi_j(a|s') (min_m Qbar_{m,j}(s', a) - alpha_i log pi_j(a|s')), sample by sample,
    j the next node (without the alpha term when backup_entropy is False; the twins' mean in place of their minimum
    with target_twins="mean"): no draw, so the dense and the sparse paths give the same numbers."""
    torch.manual_seed(0)
    loss = make_loss(path)
    loss.backup_entropy = backup_entropy
    loss.target_twins = twins
    with torch.no_grad():
        loss.log_alpha.copy_(torch.tensor([0.2, -0.4, 0.3]))
    batch = boundary_batch()
    target = loss.target_value(batch)
    expected = torch.empty(3, 6)
    with torch.no_grad():
        for i in range(3):
            for b in range(6):
                j = int(batch["next", "node"][i, b])
                s2 = batch["next", "observation"][i, b][None]
                degree = int(loss.actor.graph.degree[j])
                probs, log_probs = (x[j, 0, :degree] for x in loss.actor.distribution(s2))
                twin_values = loss.target_critic.slot_values(s2)[:, j, 0, :degree]
                q2 = twin_values.amin(0) if twins == "min" else twin_values.mean(0)
                value = (probs * (q2 - backup_entropy * loss.log_alpha[i].exp() * log_probs)).sum()
                not_done = 1.0 - float(batch["next", "done"][i, b, 0])
                expected[i, b] = batch["reward"][i, b, 0] + 0.99 * not_done * value
    torch.testing.assert_close(target, expected, atol=1e-5, rtol=1e-5)


def test_actor_loss_is_the_expectation_over_the_choice_and_leaves_the_critics_alone():
    """loss_actor_i = mean_b sum_a pi (alpha_i log pi - min_m Q_m); the entropy estimate is -sum pi log pi; backward
    gives the critics no gradient; loss_alpha = -log alpha_i mean(sum pi log pi + target_i)."""
    torch.manual_seed(0)
    loss = make_loss()
    batch = boundary_batch(1)
    loss_actor, loss_alpha, entropy = loss.actor_losses(batch)
    probs, log_probs = loss.actor.distribution(batch["observation"])
    q = loss.critic.slot_values(batch["observation"]).amin(0)
    alpha = loss.log_alpha.exp()[:, None, None]
    torch.testing.assert_close(loss_actor, (probs * (alpha * log_probs - q)).sum(-1).mean(-1))
    torch.testing.assert_close(entropy, -(probs * log_probs).sum(-1).mean(-1))
    torch.testing.assert_close(loss_alpha, -loss.log_alpha * (-entropy + loss.target_entropy))
    assert torch.all(entropy >= 0) and torch.all(entropy <= loss.actor.graph.degree.float().log() + 1e-6)
    loss_actor.sum().backward()
    assert all(p.grad is None for p in loss.critic.parameters())
    assert all(p.grad is not None for p in loss.actor.policy_parameters())


def test_wrong_networks_and_options_are_refused():
    """The discrete loss needs the categorical actor and critic; the reference Evaluator is named in the error; an
    unknown way of combining the twins is named too."""
    graph = ConfigurationGraph(CART_STEM, identifier_dim=8)
    with pytest.raises(TypeError, match="StackedEvaluatorActor"):
        StackedCategoricalSACLoss(StackedEvaluatorActor(graph, OBS, num_cells=8),
                                  StackedEvaluatorCritic(graph, OBS, num_cells=8))
    with pytest.raises(ValueError, match="EvaluatorSettings.policy"):
        make_sac_agent_kind("evaluator", graph, obs_dim=OBS, action_dim=1, evaluator=EvaluatorSettings("gaussian"))
    with pytest.raises(ValueError, match="needs policy='categorical'"):
        EvaluatorSettings("reference", target_twins="mean")
    with pytest.raises(ValueError, match="critic_loss='huber' needs policy='categorical'"):
        EvaluatorSettings("reference", critic_loss="huber")
    kind, _ = make_sac_agent_kind("evaluator", graph, obs_dim=OBS, action_dim=1,
                                  evaluator=EvaluatorSettings("categorical", critic_loss="huber", huber_delta=2.5))
    assert (kind.updater.loss.critic_loss, kind.updater.loss.huber_delta) == ("huber", 2.5)
    with pytest.raises(ValueError, match="target_twins must be one of"):
        StackedCategoricalSACLoss(StackedCategoricalEvaluatorActor(graph, OBS, num_cells=8),
                                  StackedCategoricalEvaluatorCritic(graph, OBS, num_cells=8), target_twins="max")


def test_contextual_bandit_reaches_the_soft_optimum(single_thread):
    """One-step choices of a 2-slot node, reward 1 for the slot that matches the sign of s, 0 for the other, alpha
    fixed at 0.5: the soft-optimal policy is softmax(r / alpha), pi(right) = 1 / (1 + e^-2) = 0.881, in both contexts
    (0.03), and the critic learns Q = r (0.05). The kind is built by make_sac_agent_kind, as the recipes build it."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0, 1], [1]], identifier_dim=8)
    settings = SACSettings(num_cells=32, depth=2, actor_lr=3e-3, critic_lr=3e-3, alpha_lr=0.0, batch_size=128)
    kind, _ = make_sac_agent_kind("evaluator", graph, obs_dim=1, action_dim=1, settings=settings,
                                  evaluator=EvaluatorSettings("categorical"))
    loss = kind.updater.loss
    assert isinstance(loss, StackedCategoricalSACLoss)
    with torch.no_grad():
        loss.log_alpha.fill_(math.log(0.5))
    gen = torch.Generator().manual_seed(0)
    for _ in range(600):
        sign = torch.randint(2, (2, 128, 1), generator=gen).float() * 2 - 1
        slot = torch.randint(2, (2, 128), generator=gen)
        slot[1] = 0
        reward = (slot == (sign[..., 0] > 0).long()).float()[..., None]
        batch = TensorDict({
            "observation": sign, "action": torch.nn.functional.one_hot(slot, 2).float(), "reward": reward,
            ("next", "observation"): sign, ("next", "done"): torch.ones(2, 128, 1, dtype=torch.bool),
            ("next", "node"): torch.arange(2)[:, None].expand(2, 128)}, [2, 128])
        kind.updater.update(batch)
    states = torch.tensor([[-1.0], [1.0]])
    probs, _ = loss.actor.distribution(states)
    right = torch.stack([probs[0, 0, 0], probs[0, 1, 1]])
    soft_optimum = 1.0 / (1.0 + math.exp(-2.0))
    print(f"bandit: pi(right) {right.tolist()}, soft optimum {soft_optimum:.3f}")
    torch.testing.assert_close(right, torch.full((2,), soft_optimum), atol=0.03, rtol=0)
    q = loss.critic.slot_values(states)[:, 0]
    torch.testing.assert_close(q, torch.tensor([[1.0, 0.0], [0.0, 1.0]]).expand(2, 2, 2), atol=0.05, rtol=0)
    assert torch.equal(probs[1, :, 0], torch.ones(2))  # node 1 has one slot


def test_updater_steps_the_categorical_kind_and_zeroes_unready_nodes():
    """A StackedSACUpdater step on the discrete loss changes the ready nodes' actors and leaves an unready one
    bitwise unchanged (its metrics zero), as for the reference kinds."""
    torch.manual_seed(0)
    loss = make_loss("sparse")
    updater = StackedSACUpdater(loss, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3)
    before = [p.detach().clone() for p in loss.actor.policy_parameters()]
    ready = torch.tensor([True, False, True])
    metrics = updater.update(boundary_batch(2), ready)
    after = list(loss.actor.policy_parameters())
    assert all(torch.equal(b[1], a[1]) for b, a in zip(before, after, strict=True))
    assert not all(torch.equal(b[0], a[0]) for b, a in zip(before, after, strict=True))
    assert metrics["loss_actor"][1] == 0 and torch.all(torch.isfinite(metrics["loss_qvalue"]))


def stay_or_leave_batch(gen: torch.Generator, size: int = 128) -> TensorDict:
    """Node 0 of the graph [[0, 1], [1]] chooses between staying (reward 0, the same state again) and leaving
    (reward -1, terminal); node 1's rows are terminal zeros. Slots uniform at random: the targets are expectations
    over the current policy, so any behaviour policy serves."""
    slot = torch.randint(2, (2, size), generator=gen)
    slot[1] = 0
    leave = slot == 1
    return TensorDict({
        "observation": torch.zeros(2, size, 1), "action": torch.nn.functional.one_hot(slot, 2).float(),
        "reward": -leave.float()[..., None], ("next", "observation"): torch.zeros(2, size, 1),
        ("next", "done"): (leave | (torch.arange(2)[:, None] == 1))[..., None],
        ("next", "node"): torch.zeros(2, size, dtype=torch.long)}, [2, size])


@pytest.mark.parametrize("backup_entropy", [False, True])
def test_staying_node_keeps_a_bounded_temperature_only_without_the_entropy_backup(single_thread, backup_entropy):
    """A node that should mostly stay, at target entropy 0.5 log 2 (pi(leave) = 0.110). Without the temperature term
    in the target the fixed point is known: Q(leave) = -1, Q(stay) = gamma pi_l Q_l / (1 - gamma pi_s) = -0.916, and
    alpha = (Q_s - Q_l) / log(pi_s / pi_l) = 0.040. With it, staying also collects alpha H each step it lasts, about
    gamma alpha H / (1 - gamma pi_s) = 2.9 alpha, more than the log(pi_s / pi_l) alpha = 2.09 alpha the policy's
    spread allows: no fixed point, alpha keeps rising (RodManipulator's node 3 did;
    docs/method.md#decision-10-categorical-evaluator)."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0, 1], [1]], identifier_dim=8)
    loss = StackedCategoricalSACLoss(StackedCategoricalEvaluatorActor(graph, 1, num_cells=32, depth=2),
                                     StackedCategoricalEvaluatorCritic(graph, 1, num_cells=32, depth=2),
                                     backup_entropy=backup_entropy)
    updater = StackedSACUpdater(loss, actor_lr=3e-3, critic_lr=3e-3, alpha_lr=1e-2, tau=0.05)
    gen = torch.Generator().manual_seed(0)
    for _ in range(1500):
        metrics = updater.update(stay_or_leave_batch(gen))
    alpha = float(metrics["alpha"][0])
    with torch.no_grad():
        q = loss.critic.slot_values(torch.zeros(1, 1)).amin(0)[0, 0]
        probs, _ = loss.actor.distribution(torch.zeros(1, 1))
    print(f"backup_entropy={backup_entropy}: alpha {alpha:.3f}, Q {q.tolist()}, pi {probs[0, 0].tolist()}")
    if backup_entropy:
        assert alpha > 10.0 and float(q[0]) > 10.0  # from 1, rising: staying's soft value outgrows every reward
    else:
        torch.testing.assert_close(q, torch.tensor([-0.916, -1.0]), atol=0.03, rtol=0)
        assert abs(float(probs[0, 0, 1]) - 0.110) < 0.03 and abs(alpha - 0.040) < 0.015
