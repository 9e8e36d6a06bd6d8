"""StackedSACLoss and StackedSACUpdater: equivalence with hand-written SAC and torchrl, neighbour bootstrapping,
the ready mask and a learning check."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.evaluator import StackedEvaluatorActor, StackedEvaluatorCritic
from cgraph_trl.modules.sac import StackedTanhGaussianActor, StackedTwinQ
from cgraph_trl.modules.stacked import StackedMLP
from cgraph_trl.objectives.sac import StackedAdam, StackedSACLoss, StackedSACUpdater, soft_update

OBS, ACT, CELLS = 5, 2, 32


def unstack(stacked: StackedMLP, k: int) -> nn.Sequential:
    """Stack k as a plain nn.Sequential of nn.Linear and ReLU (a copy)."""
    layers: list[nn.Module] = []
    for layer, (weight, bias) in enumerate(zip(stacked.weights, stacked.biases, strict=True)):
        linear = nn.Linear(weight.shape[1], weight.shape[2])
        linear.weight.data.copy_(weight[k].T)
        linear.bias.data.copy_(bias[k, 0])
        layers += [linear] + ([nn.ReLU()] if layer < len(stacked.weights) - 1 else [])
    return nn.Sequential(*layers)


def make_batch(num_stacks: int, batch: int, *, action=None, seed: int = 0) -> TensorDict:
    """A random stacked batch [K, B] with some terminal transitions and random next nodes."""
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(num_stacks, batch, OBS, generator=gen),
            "action": torch.rand(num_stacks, batch, ACT, generator=gen) * 2 - 1 if action is None else action,
            "reward": torch.randn(num_stacks, batch, 1, generator=gen),
            ("next", "observation"): torch.randn(num_stacks, batch, OBS, generator=gen),
            ("next", "done"): torch.rand(num_stacks, batch, 1, generator=gen) < 0.3,
            ("next", "node"): torch.randint(num_stacks, (num_stacks, batch), generator=gen),
        },
        [num_stacks, batch],
    )


def make_loss(num_stacks: int = 1, **kwargs) -> StackedSACLoss:
    actor = StackedTanhGaussianActor(num_stacks, OBS, ACT, num_cells=CELLS, depth=2)
    critic = StackedTwinQ(num_stacks, OBS, ACT, num_cells=CELLS, depth=2)
    return StackedSACLoss(actor, critic, **kwargs)


class HandSAC:
    """A straightforward single-agent SAC on separate nn.Sequential networks (the reference's formulas)."""

    def __init__(self, loss: StackedSACLoss, gamma: float) -> None:
        self.actor = unstack(loss.actor.net, 0)
        self.q = [unstack(loss.critic.net, m) for m in range(2)]
        self.q_target = [unstack(loss.target_critic.net, m) for m in range(2)]
        self.log_alpha = loss.log_alpha.detach().clone().requires_grad_(True)
        self.target_entropy = -float(ACT)
        self.gamma = gamma

    def sample(self, obs):
        mu, log_std = self.actor(obs).chunk(2, -1)
        std = log_std.clamp(-20, 2).exp()
        z = mu + std * torch.randn_like(mu)
        log_prob = torch.distributions.Normal(mu, std).log_prob(z) - 2 * (
            torch.log(torch.tensor(2.0)) - z - F.softplus(-2 * z))
        return torch.tanh(z), log_prob.sum(-1)

    def critic_loss(self, b):
        with torch.no_grad():
            next_obs = b["next", "observation"][0]
            a2, logp2 = self.sample(next_obs)
            x2 = torch.cat([next_obs, a2], -1)
            q2 = torch.min(self.q_target[0](x2), self.q_target[1](x2))[:, 0]
            y = b["reward"][0, :, 0] + self.gamma * (~b["next", "done"][0, :, 0]).float() * (
                q2 - self.log_alpha.exp() * logp2)
        x = torch.cat([b["observation"][0], b["action"][0]], -1)
        return F.mse_loss(self.q[0](x)[:, 0], y) + F.mse_loss(self.q[1](x)[:, 0], y)

    def actor_alpha_loss(self, b):
        obs = b["observation"][0]
        a, logp = self.sample(obs)
        x = torch.cat([obs, a], -1)
        q = torch.min(self.q[0](x), self.q[1](x))[:, 0]
        loss_actor = (self.log_alpha.exp().detach() * logp - q).mean()
        loss_alpha = -(self.log_alpha * (logp + self.target_entropy).detach()).mean()
        return loss_actor, loss_alpha


def test_single_agent_loss_equals_hand_written_sac():
    """K=1, no bootstrapping: loss values equal a hand-written SAC on nn.Sequential copies (1e-5)."""
    torch.manual_seed(0)
    loss = make_loss(gamma=0.9)
    hand = HandSAC(loss, gamma=0.9)
    batch = make_batch(1, 16)
    torch.manual_seed(1)
    out = loss(batch)
    torch.manual_seed(1)
    loss_q = hand.critic_loss(batch)
    loss_actor, loss_alpha = hand.actor_alpha_loss(batch)
    torch.testing.assert_close(out["loss_qvalue"][0], loss_q, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["loss_actor"][0], loss_actor, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["loss_alpha"][0], loss_alpha, atol=1e-5, rtol=1e-5)


def test_updater_steps_equal_hand_written_sac_steps():
    """Two updater steps (critic step, then actor and alpha with the new critic, then Polyak) equal the hand SAC."""
    torch.manual_seed(0)
    loss = make_loss(gamma=0.99)
    hand = HandSAC(loss, gamma=0.99)
    updater = StackedSACUpdater(loss, actor_lr=1e-3, critic_lr=2e-3, alpha_lr=3e-3, tau=0.1)
    critic_params = [p for q in hand.q for p in q.parameters()]
    opt_q = torch.optim.Adam(critic_params, lr=2e-3)
    opt_pi = torch.optim.Adam(hand.actor.parameters(), lr=1e-3)
    opt_alpha = torch.optim.Adam([hand.log_alpha], lr=3e-3)
    for step in range(2):
        batch = make_batch(1, 16, seed=step)
        torch.manual_seed(10 + step)
        updater.update(batch)
        torch.manual_seed(10 + step)
        opt_q.zero_grad()
        hand.critic_loss(batch).backward()
        opt_q.step()
        loss_actor, loss_alpha = hand.actor_alpha_loss(batch)
        opt_pi.zero_grad()
        opt_alpha.zero_grad()
        (loss_actor + loss_alpha).backward()
        opt_pi.step()
        opt_alpha.step()
        for target, source in zip(hand.q_target, hand.q, strict=True):
            for pt, ps in zip(target.parameters(), source.parameters(), strict=True):
                pt.data.mul_(0.9).add_(0.1 * ps.data)
    for m in range(2):
        for mine, theirs in ((loss.critic.net, hand.q[m]), (loss.target_critic.net, hand.q_target[m])):
            for a, b in zip(unstack(mine, m).parameters(), theirs.parameters(), strict=True):
                torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    for a, b in zip(unstack(loss.actor.net, 0).parameters(), hand.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loss.log_alpha.detach(), hand.log_alpha.detach(), atol=1e-6, rtol=0)


class _LocScale(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, observation):
        mu, log_std = self.net(observation).chunk(2, -1)
        return mu, log_std.clamp(-20, 2).exp()


class _QNet(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, observation, action):
        return self.net(torch.cat([observation, action], -1))


def test_matches_torchrl_sac_loss():
    """K=1: loss_qvalue, loss_actor, loss_alpha equal torchrl's SACLoss (l2, same nets, same noise) to 1e-4."""
    torch.manual_seed(0)
    loss = make_loss(gamma=0.99, target_entropy=-float(ACT))
    actor_module = TensorDictModule(_LocScale(unstack(loss.actor.net, 0)), ["observation"], ["loc", "scale"])
    actor = ProbabilisticActor(
        actor_module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True, spec=Bounded(-1.0, 1.0, (ACT,)),
    )
    qvalue = ValueOperator(_QNet(unstack(loss.critic.net, 0)), in_keys=["observation", "action"])
    reference = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=1.0,
                        target_entropy=-float(ACT))
    with torch.no_grad():
        for params, stacked in ((reference.qvalue_network_params, loss.critic.net),
                                (reference.target_qvalue_network_params, loss.target_critic.net)):
            for m in range(2):
                for name, value in unstack(stacked, m).named_parameters():
                    layer, kind = name.split(".")
                    params["module", "net", layer, kind][m].copy_(value)
    batch = make_batch(1, 32)
    flat = TensorDict(
        {
            "observation": batch["observation"][0], "action": batch["action"][0],
            ("next", "observation"): batch["next", "observation"][0], ("next", "reward"): batch["reward"][0],
            ("next", "done"): batch["next", "done"][0], ("next", "terminated"): batch["next", "done"][0],
        },
        [32],
    )
    torch.manual_seed(1)
    ours = loss(batch)
    torch.manual_seed(1)
    theirs = reference(flat)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
        torch.testing.assert_close(ours[key][0], theirs[key], atol=1e-4, rtol=1e-4)


def bootstrap_noise(path: str, next_node: torch.Tensor, action_dim: int) -> torch.Tensor:
    """The N(0, 1) draw behind each sample's a', [K, B, action_dim], drawn as the loss's path draws it.

    "dense" draws [K, K B] (stack j on every flat sample i B + b); "sparse" draws [K, B + width] (stack j on its B own
    rows, then on the boundary samples bootstrapping from it in row-major order). The caller sets the seed.
    """
    num_stacks, batch_size = next_node.shape
    position = torch.empty(num_stacks, batch_size, dtype=torch.long)
    filled = [batch_size] * num_stacks
    for i in range(num_stacks):
        for b in range(batch_size):
            j = int(next_node[i, b])
            if path == "dense":
                position[i, b] = i * batch_size + b
            elif j == i:
                position[i, b] = b
            else:
                position[i, b] = filled[j]
                filled[j] += 1
    width = num_stacks * batch_size if path == "dense" else max(filled)
    return torch.randn(num_stacks, width, action_dim)[next_node, position]


def boundary_batch(num_stacks: int, batch_size: int) -> TensorDict:
    """make_batch whose next nodes are the own node except on some boundary samples (all stacks receive some)."""
    batch = make_batch(num_stacks, batch_size)
    assert bool((batch["next", "node"] != torch.arange(num_stacks)[:, None]).any())
    assert set(batch["next", "node"][batch["next", "node"] != torch.arange(num_stacks)[:, None]].tolist()) == {0, 1, 2}
    return batch


@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_neighbour_bootstrap_target_matches_per_sample_loop(path):
    """y = r + gamma (1-d)(min Qbar_j(s', a') - alpha_i log pi_j(a'|s')), a' ~ pi_j, j = next node: per-sample loop."""
    torch.manual_seed(0)
    num_stacks, batch_size, gamma = 3, 6, 0.97
    loss = make_loss(num_stacks, gamma=gamma, neighbour_bootstrap=True, bootstrap=path)
    assert loss.bootstrap_path() == path
    with torch.no_grad():
        loss.log_alpha.copy_(torch.tensor([0.1, -0.3, 0.5]))
        for weight in loss.target_critic.net.weights:
            weight.add_(0.05 * torch.randn_like(weight))  # targets differ from the online critics
    batch = boundary_batch(num_stacks, batch_size)
    torch.manual_seed(5)
    target = loss.target_value(batch)
    torch.manual_seed(5)
    noise = bootstrap_noise(path, batch["next", "node"], ACT)
    actors = [unstack(loss.actor.net, j) for j in range(num_stacks)]
    critics = [[unstack(loss.target_critic.net, m * num_stacks + j) for m in range(2)] for j in range(num_stacks)]
    expected = torch.empty(num_stacks, batch_size)
    with torch.no_grad():
        for i in range(num_stacks):
            for b in range(batch_size):
                j = int(batch["next", "node"][i, b])
                s2 = batch["next", "observation"][i, b]
                mu, log_std = actors[j](s2).chunk(2, -1)
                std = log_std.clamp(-20, 2).exp()
                z = mu + std * noise[i, b]
                a2 = torch.tanh(z)
                log_prob = (torch.distributions.Normal(mu, std).log_prob(z) - torch.log1p(-a2.pow(2))).sum()
                x = torch.cat([s2, a2])
                q2 = torch.min(critics[j][0](x), critics[j][1](x))[0]
                alpha_i = loss.log_alpha[i].exp()
                not_done = 1.0 - float(batch["next", "done"][i, b, 0])
                expected[i, b] = batch["reward"][i, b, 0] + gamma * not_done * (q2 - alpha_i * log_prob)
    torch.testing.assert_close(target, expected, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_evaluator_neighbour_bootstrap_matches_per_sample_loop(path):
    """Evaluators: V(s') = min Qbar_j(s', p') - alpha_i log pi_j(p'|s'), p' = softmax(tanh z) on N_j, per sample."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
    actor = StackedEvaluatorActor(graph, OBS, num_cells=CELLS, depth=2)
    loss = StackedSACLoss(actor, StackedEvaluatorCritic(graph, OBS, num_cells=CELLS, depth=2),
                          neighbour_bootstrap=True, bootstrap=path)
    with torch.no_grad():
        loss.log_alpha.copy_(torch.tensor([0.2, -0.4, 0.3]))
    batch = boundary_batch(3, 6)
    torch.manual_seed(3)
    value = loss.next_value(batch)
    torch.manual_seed(3)
    noise = bootstrap_noise(path, batch["next", "node"], graph.max_degree)
    expected = torch.empty(3, 6)
    with torch.no_grad():
        for i in range(3):
            for b in range(6):
                j = int(batch["next", "node"][i, b])
                s2 = batch["next", "observation"][i, b]
                mu, log_std = (param[j, 0] for param in actor.distribution_params(s2[None]))
                mask = graph.neighbour_mask[j]
                z = mu + log_std.exp() * noise[i, b]
                density = torch.distributions.Normal(mu, log_std.exp()).log_prob(z) - torch.log1p(-torch.tanh(z) ** 2)
                probs = torch.softmax(torch.tanh(z).masked_fill(~mask, -torch.inf), dim=-1)
                q2 = loss.target_critic(s2[None], probs[None]).amin(dim=0)[j, 0]
                expected[i, b] = q2 - loss.log_alpha[i].exp() * density[mask].sum()
    torch.testing.assert_close(value, expected, atol=1e-4, rtol=1e-4)


def test_sparse_and_dense_bootstrap_agree_without_noise():
    """With sigma ~ 0 and alpha ~ 0 (no randomness left) the sparse and dense targets agree (1e-6), boundary or not."""
    torch.manual_seed(0)
    loss = make_loss(3, neighbour_bootstrap=True, bootstrap="dense")
    with torch.no_grad():
        loss.actor.net.weights[-1][:, :, ACT:] = 0.0
        loss.actor.net.biases[-1][:, :, ACT:] = -30.0  # log_std clamped to -20
        loss.log_alpha.fill_(-40.0)
    sparse = copy.deepcopy(loss)
    sparse.bootstrap = "sparse"
    batch = boundary_batch(3, 40)
    dense_value = loss.next_value(batch)
    torch.testing.assert_close(sparse.next_value(batch), dense_value, atol=1e-6, rtol=0)
    own = make_loss(3)  # the same networks without bootstrapping, for the samples that stay
    own.load_state_dict(loss.state_dict())
    stays = batch["next", "node"] == torch.arange(3)[:, None]
    torch.testing.assert_close(dense_value[stays], own.next_value(batch)[stays], atol=1e-6, rtol=0)
    assert not torch.allclose(dense_value[~stays], own.next_value(batch)[~stays], atol=1e-3)


def test_sparse_bootstrap_without_boundary_samples_is_the_own_target():
    """No boundary sample: the sparse target equals the non-bootstrapped one bitwise (same draws, same pass)."""
    torch.manual_seed(0)
    loss = make_loss(3, neighbour_bootstrap=True, bootstrap="sparse")
    own = make_loss(3)
    own.load_state_dict(loss.state_dict())
    batch = make_batch(3, 8)
    batch["next", "node"] = torch.arange(3)[:, None].expand(3, 8).clone()
    torch.manual_seed(2)
    sparse_target = loss.target_value(batch)
    torch.manual_seed(2)
    assert torch.equal(sparse_target, own.target_value(batch))


def test_bootstrap_path_choice():
    """"auto" is sparse on the CPU and dense on CUDA; without bootstrapping it is "none"; unknown paths raise."""
    loss = make_loss(2, neighbour_bootstrap=True)
    assert (loss.bootstrap, loss.bootstrap_path(), loss.bootstrap_path("cuda")) == ("auto", "sparse", "dense")
    assert make_loss(2, bootstrap="dense").bootstrap_path() == "none"
    with pytest.raises(ValueError, match="bootstrap must be one of"):
        make_loss(2, neighbour_bootstrap=True, bootstrap="boundary")


def test_discount_exponent_gives_smdp_bootstrap():
    """With a discount_exponent n (router "smdp" mode) the bootstrap is gamma^n; without it, gamma^1."""
    torch.manual_seed(0)
    gamma = 0.9
    loss = make_loss(2, gamma=gamma)
    batch = make_batch(2, 5)
    batch["next", "done"] = torch.zeros(2, 5, 1, dtype=torch.bool)
    torch.manual_seed(1)
    one_step = loss.target_value(batch)
    exponent = torch.randint(1, 6, (2, 5, 1))
    batch["discount_exponent"] = exponent
    torch.manual_seed(1)
    smdp = loss.target_value(batch)
    reward = batch["reward"].squeeze(-1)
    value = (one_step - reward) / gamma
    torch.testing.assert_close(smdp, reward + gamma ** exponent.squeeze(-1).float() * value, atol=1e-5, rtol=1e-5)


def test_ready_mask_leaves_stack_bitwise_unchanged():
    """A stack with ready False keeps its actor, critics, target critics and temperature bitwise after updates."""
    torch.manual_seed(0)
    loss = make_loss(3, neighbour_bootstrap=True)
    updater = StackedSACUpdater(loss, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3)
    before = copy.deepcopy(loss.state_dict())
    ready = torch.tensor([True, False, True])
    for step in range(3):
        batch = make_batch(3, 8, seed=step)
        batch["observation"][1] = float("nan")  # the unready stack's (garbage) rows must not matter
        metrics = updater.update(batch, ready)
    assert metrics["loss_qvalue"][1] == 0 and metrics["loss_actor"][1] == 0 and metrics["loss_qvalue"][0] > 0
    after = loss.state_dict()
    for name, value in before.items():
        if name == "target_entropy":
            continue
        stacks = [1, 4] if name.startswith(("critic", "target_critic")) else [1]  # critic m of node k: m*K + k
        changed = [0, 2] if stacks == [1] else [0, 2, 3, 5]
        for k in stacks:
            assert torch.equal(after[name][k], value[k]), name
        assert all(not torch.equal(after[name][k], value[k]) for k in changed), name


def test_stacked_adam_late_agent_matches_fresh_adam():
    """An agent first ready at step 4 follows a fresh torch Adam from then on (own step count); others are Adam."""
    torch.manual_seed(0)
    param = nn.Parameter(torch.randn(4, 3))  # 2 agents x 2 rows: row r belongs to agent r mod 2
    optimizer = StackedAdam([param], 2, lr=1e-2)
    early = nn.Parameter(param.detach()[[0, 2]].clone())
    late = nn.Parameter(param.detach()[[1, 3]].clone())
    reference = [torch.optim.Adam([early], lr=1e-2), torch.optim.Adam([late], lr=1e-2)]
    for step in range(8):
        grad = torch.randn(4, 3)
        ready = torch.tensor([True, step >= 3])
        if not ready[1]:
            grad[[1, 3]] = float("nan")  # not-ready agents are skipped whatever their gradient
        param.grad = grad
        optimizer.step(ready)
        for agent, (rows, copy_) in enumerate((([0, 2], early), ([1, 3], late))):
            if ready[agent]:
                copy_.grad = grad[rows]
                reference[agent].step()
        torch.testing.assert_close(param.detach()[[0, 2]], early.detach(), atol=1e-6, rtol=0)
        torch.testing.assert_close(param.detach()[[1, 3]], late.detach(), atol=1e-6, rtol=0)
    assert optimizer.steps.tolist() == [8.0, 5.0]


def test_updater_resumes_from_state_dicts():
    """Loss and updater state dicts restore a run exactly: the next update matches bitwise."""
    torch.manual_seed(0)
    loss = make_loss(3, neighbour_bootstrap=True)
    resumed_loss = copy.deepcopy(loss)
    updater = StackedSACUpdater(loss, actor_lr=1e-3)
    ready = torch.tensor([True, False, True])
    updater.update(make_batch(3, 8, seed=0), ready)
    resumed_loss.load_state_dict(copy.deepcopy(loss.state_dict()))
    resumed = StackedSACUpdater(resumed_loss, actor_lr=1e-3)
    resumed.load_state_dict(copy.deepcopy(updater.state_dict()))
    for run in (updater, resumed):
        torch.manual_seed(7)
        run.update(make_batch(3, 8, seed=1))
    for (name, a), b in zip(loss.state_dict().items(), resumed_loss.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_evaluator_agents_share_the_loss():
    """The README's default Evaluators (p = softmax(tanh z), SAC) go through the same loss, and one update does what
    SAC's steps do: p lies on each node's simplex (|N_i| entries >= 0 summing to 1, zero padding); the target entropy
    is -|N_i|; the critic step descends (the critic loss on the same batch and draws is lower after it); and each
    node's log alpha moves by Adam's first step, -alpha_lr sign(entropy - target entropy) (the temperature loss's
    gradient is entropy - target), so a sign error in the temperature loss fails here."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
    actor = StackedEvaluatorActor(graph, OBS, num_cells=CELLS, depth=2)
    loss = StackedSACLoss(actor, StackedEvaluatorCritic(graph, OBS, num_cells=CELLS, depth=2),
                          neighbour_bootstrap=True)
    assert loss.target_entropy.tolist() == [-2.0, -3.0, -2.0]
    probs, _ = actor(torch.randn(3, 8, OBS))
    for node, size in enumerate((2, 3, 2)):
        assert bool((probs[node, :, :size] >= 0).all()) and bool((probs[node, :, size:] == 0).all())
        torch.testing.assert_close(probs[node, :, :size].sum(-1), torch.ones(8), atol=1e-6, rtol=0)
    batch = make_batch(3, 8, action=probs.detach())
    alpha_lr = 3e-4
    updater = StackedSACUpdater(loss, critic_lr=1e-3, alpha_lr=alpha_lr)
    log_alpha = loss.log_alpha.detach().clone()
    torch.manual_seed(5)
    before = loss.qvalue_loss(batch, None).detach()
    torch.manual_seed(5)
    metrics = updater.update(batch)
    torch.manual_seed(5)
    after = loss.qvalue_loss(batch, None).detach()
    assert metrics.batch_size == (3,)
    assert all(bool(torch.isfinite(metrics[key]).all()) for key in metrics.keys())
    torch.testing.assert_close(metrics["loss_qvalue"], before, atol=1e-6, rtol=1e-6)
    assert bool((after < before).all()), (before, after)
    gap = metrics["entropy"] - loss.target_entropy
    assert bool((gap.abs() > 1e-3).all())  # a clear sign
    torch.testing.assert_close(loss.log_alpha.detach() - log_alpha, -alpha_lr * gap.sign(), atol=1e-8, rtol=1e-3)
    assert graph.identifiers.grad is None  # the Evaluator reads the identifiers detached


def test_soft_update_and_bad_inputs():
    """soft_update is target <- (1 - tau) target + tau source; bad batches and mismatched critics raise."""
    source, target = nn.Linear(3, 2), nn.Linear(3, 2)
    expected = 0.75 * target.weight.detach() + 0.25 * source.weight.detach()
    soft_update(target, source, 0.25)
    torch.testing.assert_close(target.weight.detach(), expected)
    loss = make_loss(2)
    with pytest.raises(ValueError, match=r"batch of size \[2, B\]"):
        loss(make_batch(3, 4))
    with pytest.raises(ValueError, match="ready"):
        loss(make_batch(2, 4), torch.tensor([True]))
    with pytest.raises(ValueError, match="does not match"):
        StackedSACLoss(loss.actor, StackedTwinQ(3, OBS, ACT, num_cells=8))




def test_huber_critic_loss_is_the_squared_error_below_delta_and_linear_above():
    """critic_loss="huber": per agent, the mean over the batch of 2 Huber_delta(Q_m - y) summed over the twins, from
    the same target y as the squared error (recomputed here by hand on the loss's own target_value); a delta of
    infinity gives the squared error exactly; bad settings are refused."""
    torch.manual_seed(0)
    mse, huber = make_loss(2, gamma=0.9), make_loss(2, gamma=0.9, critic_loss="huber", huber_delta=0.3)
    huber.load_state_dict(mse.state_dict())
    batch = make_batch(2, 64)
    torch.manual_seed(1)
    target = huber.target_value(batch)  # the actor's draw of a' is the only randomness in it
    q_value = huber.critic(batch["observation"], batch["action"])
    error = (q_value - target).abs()
    assert bool((error < 0.3).any()) and bool((error > 0.3).any())  # both branches are exercised
    expected = torch.where(error < 0.3, error.pow(2), 2 * 0.3 * error - 0.3**2).mean(-1).sum(0)
    torch.manual_seed(1)
    torch.testing.assert_close(huber.qvalue_loss(batch), expected, atol=1e-6, rtol=1e-6)
    torch.manual_seed(1)
    squared = mse.qvalue_loss(batch)
    huber.huber_delta = float("inf")
    torch.manual_seed(1)
    torch.testing.assert_close(huber.qvalue_loss(batch), squared, atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match=r"critic_loss must be one of \('mse', 'huber'\), got 'l1'"):
        make_loss(critic_loss="l1")
    with pytest.raises(ValueError, match="huber_delta must be > 0, got 0"):
        make_loss(critic_loss="huber", huber_delta=0)


def test_stacks_learn_their_own_bandit_optimum(single_thread):
    """1-step bandit, reward -(a - a*_k)^2 with a different a*_k per stack: each tanh(mu_k) reaches a*_k (0.05)."""
    torch.manual_seed(0)
    optimum = torch.tensor([-0.5, 0.1, 0.6])
    actor = StackedTanhGaussianActor(3, 1, 1, num_cells=32, depth=2)
    loss = StackedSACLoss(actor, StackedTwinQ(3, 1, 1, num_cells=32, depth=2), alpha_init=0.05)
    updater = StackedSACUpdater(loss, actor_lr=3e-3, critic_lr=3e-3, alpha_lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(400):
        action = torch.rand(3, 64, 1, generator=gen) * 2 - 1
        batch = TensorDict(
            {
                "observation": torch.zeros(3, 64, 1), "action": action,
                "reward": -(action - optimum[:, None, None]) ** 2,
                ("next", "observation"): torch.zeros(3, 64, 1), ("next", "done"): torch.ones(3, 64, 1, dtype=bool),
            },
            [3, 64],
        )
        updater.update(batch)
    greedy, _ = actor(torch.zeros(1, 1), deterministic=True)
    print(f"bandit: greedy actions {greedy[:, 0, 0].tolist()}, optima {optimum.tolist()}")
    assert torch.allclose(greedy[:, 0, 0], optimum, atol=0.05), greedy[:, 0, 0]


def test_behaviour_cloning_fits_each_nodes_actor_to_its_demonstrated_actions_and_leaves_the_rest():
    """Node 0's buffer holds a = clip(0.8 s_0, -1, 1) in both action entries, node 1's a = -0.5; node 2's too few to be
    ready. After cloning, each ready node's deterministic action is within 0.05 of its demonstrations on new states;
    node 2's actor and every critic are bitwise unchanged; the Evaluator kind is refused."""
    from cgraph_trl.agents import SACSettings, clone_behaviour, make_sac_agent_kind

    torch.manual_seed(0)
    graph = ConfigurationGraph([[0], [1], [2]], identifier_dim=2)
    settings = SACSettings(num_cells=64, depth=2, batch_size=64)
    kind, _ = make_sac_agent_kind("internal", graph, obs_dim=OBS, action_dim=ACT, settings=settings)

    def demonstrations(node: int, count: int) -> TensorDict:
        observation = torch.rand(count, OBS) * 2 - 1
        action = (0.8 * observation[:, :1]).clamp(-1, 1).expand(-1, ACT) if node == 0 else \
            torch.full((count, ACT), -0.5)
        return TensorDict({"observation": observation, "action": action, "reward": torch.zeros(count, 1),
                           "node": torch.full((count,), node),
                           "next": {"observation": observation, "done": torch.zeros(count, 1, dtype=torch.bool),
                                    "node": torch.full((count,), node)}}, [count])

    for node, count in ((0, 2000), (1, 2000), (2, 10)):
        kind.buffers.extend(demonstrations(node, count))
    actor, critic = kind.updater.loss.actor, kind.updater.loss.critic
    before_actor = [p.detach().clone() for p in actor.parameters()]
    before_critic = [p.detach().clone() for p in critic.parameters()]
    first, last = clone_behaviour(kind, 600, lr=3e-3)
    assert (last[:2] < 0.1 * first[:2]).all() and last[2] == 0
    states = torch.rand(200, OBS) * 2 - 1
    with torch.no_grad():
        action, _ = actor(states.expand(3, -1, -1), deterministic=True)
    assert (action[0] - (0.8 * states[:, :1]).expand(-1, ACT)).abs().mean() < 0.05
    assert (action[1] + 0.5).abs().mean() < 0.05
    for old, new in zip(before_actor, actor.parameters(), strict=True):  # leading dimension: the node
        assert torch.equal(old[2], new.detach()[2]) and not torch.equal(old[0], new.detach()[0])
    for old, new in zip(before_critic, critic.parameters(), strict=True):
        assert torch.equal(old, new)
    evaluator, _ = make_sac_agent_kind("evaluator", ConfigurationGraph([[0, 1], [1]], identifier_dim=2),
                                       obs_dim=OBS, action_dim=ACT, settings=settings)
    with pytest.raises(ValueError, match="evaluator"):
        clone_behaviour(evaluator, 1, lr=1e-3)
    with pytest.raises(ValueError, match="positive integer"):
        clone_behaviour(kind, 0, lr=1e-3)


@pytest.mark.parametrize(("name", "policy"), [("internal", "reference"), ("external", "reference"),
                                              ("evaluator", "reference"), ("evaluator", "categorical")])
def test_critic_layer_norm_reaches_every_critic_and_no_actor(name, policy):
    """SACSettings(critic_layer_norm=True), as `--network.critic-layer-norm` sets it: the kind's critics and target
    critics normalise their hidden layers, its actor does not; the default leaves every network plain."""
    from cgraph_trl.agents import EvaluatorSettings, SACSettings, make_sac_agent_kind
    from cgraph_trl.experiments.config import BufferConfig, NetworkConfig, OptimConfig, sac_settings

    graph = ConfigurationGraph([[0, 1], [0, 1]], identifier_dim=2)
    settings = sac_settings(NetworkConfig(num_cells=8, depth=1, critic_layer_norm=True), OptimConfig(lr=1e-3),
                            BufferConfig(batch_size=4))
    for layer_norm, chosen in ((True, settings), (False, SACSettings(num_cells=8, depth=1))):
        kind, _ = make_sac_agent_kind(name, graph, obs_dim=OBS, action_dim=ACT, settings=chosen,
                                      evaluator=EvaluatorSettings(policy=policy))
        loss = kind.updater.loss
        nets = {"critic": loss.critic.net, "target": loss.target_critic.net}
        assert {key: net.layer_norm for key, net in nets.items()} == {"critic": layer_norm, "target": layer_norm}
        actor_mlps = [module for module in loss.actor.modules() if isinstance(module, StackedMLP)]
        assert actor_mlps and not any(mlp.layer_norm for mlp in actor_mlps)
