"""SAC for K stacked agents of one kind, with the authors' code's neighbour bootstrapping.

One loss serves the internal agents (continuous actions), the external agents (observation [s | goal code], no
bootstrapping) and the Evaluators (action p on the padded simplex): the actors share one interface
(:mod:`cgraph_trl.modules.sac`). Batches are TensorDicts of batch size [K, B], row k sampled from agent k's buffer.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from cgraph_trl.modules.sac import StackedTwinQ
from cgraph_trl.modules.stacked import gather_stacks

__all__ = [
    "BOOTSTRAP_PATHS",
    "CRITIC_LOSSES",
    "StackedAdam",
    "StackedCategoricalSACLoss",
    "StackedSACLoss",
    "StackedSACUpdater",
    "TARGET_TWINS",
    "soft_update",
]

TARGET_TWINS = ("min", "mean")
"""How the twin target critics combine in the bootstrap. "min": clipped double Q (SAC's, the authors' code's), a
pessimism of |Qbar_1 - Qbar_2| / 2 per bootstrap that compounds along the discounted horizon, so it is largest where
the twins disagree most; "mean": their average, without that term (docs/method.md#decision-11-twin-mean-target)."""

CRITIC_LOSSES = ("mse", "huber")
"""How the critics fit their target y. "mse": (Q - y)^2 (SAC's, the authors' code's); "huber": 2 Huber_delta(Q - y), the
same below ``huber_delta`` and 2 delta |Q - y| - delta^2 above it, so a sample's pull on the critic is bounded: a
few huge errors (heavy-tailed rewards, a target that has run away) cannot dominate the fit (DQN's error clipping;
docs/method.md#decision-13-huber-critic-loss)."""

BOOTSTRAP_PATHS = ("auto", "dense", "sparse")
"""How the neighbour-bootstrapped target is computed. "dense": every stack on all K B next states, then a gather
(static shapes, K times a plain target's work; what CUDA-graph capture needs). "sparse": one own-stack pass, the
other stacks only on the boundary samples (j != i), scattered in (data-dependent shapes and host syncs: eager only,
about (1 + boundary fraction) times a plain target's work). "auto": sparse on the CPU, where the update is FLOP-bound,
dense on CUDA, where it is launch-bound and may be captured."""


class StackedSACLoss(nn.Module):
    """SAC losses of K independent agents, computed for all of them at once.

    The critic target, the actor and temperature losses and the neighbour bootstrap (a sample of agent i with next
    node j bootstraps from node j's actor and target critics, node i's temperature) are docs/method.md#sac-update and
    docs/method.md#neighbour-bootstrapping. Each loss is [K], a mean over each agent's batch (their sum keeps each
    agent's gradient its own); ``ready`` [K] bool zeroes the losses of agents whose buffer is not ready.

    Args:
        actor: A stacked actor (StackedTanhGaussianActor or StackedEvaluatorActor; the categorical Evaluators
            take :class:`StackedCategoricalSACLoss`).
        critic: The matching StackedTwinQ (observation_dim = actor input, action_dim = actor action_dim).
        target_entropy: Per-agent target entropy [K] or one float; "auto" takes ``actor.default_target_entropy()``
            (-action_dim, or -|N_i| for Evaluators).
        gamma: Discount of the bootstrap.
        neighbour_bootstrap: Bootstrap from the next node's agent (internal agents, Evaluators).
        bootstrap: One of :data:`BOOTSTRAP_PATHS` ("auto": sparse on the CPU, dense on CUDA); used only with
            ``neighbour_bootstrap``; both give the same targets. Never "sparse" under CUDA-graph capture.
        alpha_init: Initial temperature (log alpha starts at log alpha_init; the authors' code: 1).
        backup_entropy: Keep the temperature term in the critic target (soft values, SAC's and the authors' code's);
            False drops it (y = r + gamma (1 - done) min_m Qbar): the critics learn the policy's plain values and the
            entropy only regularises the actor (docs/method.md#decision-10-categorical-evaluator).
        target_twins: One of :data:`TARGET_TWINS`: how the twin target critics combine in the bootstrap (written
            the min in docs/method.md#sac-update; the actor loss keeps the minimum of the online critics either way).
        critic_loss: One of :data:`CRITIC_LOSSES` (MSE in docs/method.md#sac-update).
        huber_delta: The Huber loss's delta (> 0), used with ``critic_loss="huber"``.

    Example:
        >>> from cgraph_trl.modules.sac import StackedTanhGaussianActor
        >>> actor = StackedTanhGaussianActor(3, 8, 1, num_cells=16)
        >>> loss = StackedSACLoss(actor, StackedTwinQ(3, 8, 1, num_cells=16), neighbour_bootstrap=True)
        >>> batch = TensorDict({
        ...     "observation": torch.randn(3, 4, 8), "action": torch.rand(3, 4, 1), "reward": torch.randn(3, 4, 1),
        ...     ("next", "observation"): torch.randn(3, 4, 8), ("next", "done"): torch.zeros(3, 4, 1, dtype=torch.bool),
        ...     ("next", "node"): torch.randint(3, (3, 4))}, [3, 4])
        >>> loss(batch)["loss_qvalue"].shape
        torch.Size([3])
    """

    @dataclass
    class _AcceptedKeys:
        """Batch entries read by the loss (override with :meth:`set_keys`).

        Attributes:
            observation: s [K, B, obs].
            action: a [K, B, A] (p for Evaluators).
            reward: r [K, B, 1] (option returns for Evaluator option transitions).
            next_observation: s' [K, B, obs].
            done: Terminal flag [K, B, 1] (False on time-outs).
            next_node: j [K, B] int64, read only with neighbour bootstrapping.
            discount_exponent: n [K, B, 1] of an option transition's bootstrap gamma^n (the router's "smdp" mode);
                optional, gamma^1 where absent.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        next_observation: NestedKey = ("next", "observation")
        done: NestedKey = ("next", "done")
        next_node: NestedKey = ("next", "node")
        discount_exponent: NestedKey = "discount_exponent"

    def __init__(
        self,
        actor: nn.Module,
        critic: StackedTwinQ,
        *,
        target_entropy: float | torch.Tensor | str = "auto",
        gamma: float = 0.99,
        neighbour_bootstrap: bool = False,
        bootstrap: str = "auto",
        alpha_init: float = 1.0,
        backup_entropy: bool = True,
        target_twins: str = "min",
        critic_loss: str = "mse",
        huber_delta: float = 1.0,
    ) -> None:
        super().__init__()
        if bootstrap not in BOOTSTRAP_PATHS:
            raise ValueError(f"bootstrap must be one of {BOOTSTRAP_PATHS}, got {bootstrap!r}.")
        if target_twins not in TARGET_TWINS:
            raise ValueError(f"target_twins must be one of {TARGET_TWINS}, got {target_twins!r}.")
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(f"critic_loss must be one of {CRITIC_LOSSES}, got {critic_loss!r}.")
        if not huber_delta > 0:
            raise ValueError(f"huber_delta must be > 0, got {huber_delta}.")
        if critic.num_stacks != actor.num_stacks or critic.action_dim != actor.action_dim:
            raise ValueError(
                f"critic ({critic.num_stacks} stacks, action_dim {critic.action_dim}) does not match actor "
                f"({actor.num_stacks} stacks, action_dim {actor.action_dim})."
            )
        if critic.observation_dim != actor.in_features:
            raise ValueError(f"critic observation_dim {critic.observation_dim} != actor input {actor.in_features}.")
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init}.")
        self.actor = actor
        self.critic = critic
        self.target_critic = copy.deepcopy(critic).requires_grad_(False)
        self.num_stacks = actor.num_stacks
        self.gamma = gamma
        self.neighbour_bootstrap = neighbour_bootstrap
        self.bootstrap = bootstrap
        self.backup_entropy = backup_entropy
        self.target_twins = target_twins
        self.critic_loss, self.huber_delta = critic_loss, float(huber_delta)
        if isinstance(target_entropy, str):
            if target_entropy != "auto":
                raise ValueError(f"target_entropy must be a number, a tensor or 'auto', got {target_entropy!r}.")
            target_entropy = actor.default_target_entropy()
        target_entropy = torch.as_tensor(target_entropy, dtype=torch.get_default_dtype())
        self.register_buffer("target_entropy", target_entropy.expand(self.num_stacks).clone())
        self.log_alpha = nn.Parameter(torch.full((self.num_stacks,), float(torch.tensor(alpha_init).log())))
        self.tensor_keys = self._AcceptedKeys()

    def set_keys(self, **keys: NestedKey) -> StackedSACLoss:
        """Rename batch entries, e.g. ``loss.set_keys(reward=("option", "return"))``; returns self."""
        self.tensor_keys = dataclasses.replace(self.tensor_keys, **keys)
        return self

    def _check_batch(self, batch: TensorDictBase) -> None:
        """Fail clearly on a batch that is not [K, B]."""
        if batch.batch_dims != 2 or batch.batch_size[0] != self.num_stacks:
            raise ValueError(f"StackedSACLoss expects a batch of size [{self.num_stacks}, B], got {batch.batch_size}.")

    def ready_mask(self, ready: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        """ready as bool [K] (all True when None)."""
        if ready is None:
            return torch.ones(self.num_stacks, dtype=torch.bool, device=like.device)
        if ready.shape != (self.num_stacks,):
            raise ValueError(f"ready must have shape [{self.num_stacks}], got {tuple(ready.shape)}.")
        return ready.to(device=like.device, dtype=torch.bool)

    def bootstrap_path(self, device: torch.device | str | None = None) -> str:
        """The target computation used for batches on ``device`` (default: the loss's): "none", "dense" or "sparse"."""
        if not self.neighbour_bootstrap:
            return "none"
        if self.bootstrap != "auto":
            return self.bootstrap
        device = self.log_alpha.device if device is None else torch.device(device)
        return "dense" if device.type == "cuda" else "sparse"

    @torch.no_grad()
    def next_value(self, batch: TensorDictBase) -> torch.Tensor:
        """Soft value min_m Qbar_{m,j}(s', a') - alpha_i log pi_j(a'|s') of every sample (without the temperature term
        when ``backup_entropy`` is False), shape [K, B]."""
        next_observation = batch.get(self.tensor_keys.next_observation)
        path = self.bootstrap_path(next_observation.device)
        if path == "dense":
            q_value, log_prob = self._dense_neighbour_value(next_observation, batch.get(self.tensor_keys.next_node))
        elif path == "sparse":
            q_value, log_prob = self._sparse_neighbour_value(next_observation, batch.get(self.tensor_keys.next_node))
        else:
            q_value, log_prob = self.next_value_terms(next_observation)
        return q_value - self.log_alpha.exp()[:, None] * log_prob if self.backup_entropy else q_value

    def combine_twins(self, target_values: torch.Tensor) -> torch.Tensor:
        """The twin target critics' values [2, ...] combined as ``target_twins`` says, [...]."""
        return target_values.amin(dim=0) if self.target_twins == "min" else target_values.mean(dim=0)

    def next_value_terms(self, next_observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(min_m Qbar_m(s', a'), log pi(a'|s')) of each stack on its input, each [K, B']: a' ~ pi(s'), one draw (the
        twins combined by :meth:`combine_twins`)."""
        action, log_prob = self.actor(next_observation)
        return self.combine_twins(self.target_critic(next_observation, action)), log_prob

    def _dense_neighbour_value(
        self, next_observation: torch.Tensor, next_node: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(min_m Qbar_{m,j}(s', a'), log pi_j(a'|s')), each [K, B]: every stack on all K B samples, then a gather."""
        num_stacks, batch_size = next_node.shape
        q_value, log_prob = self.next_value_terms(next_observation.reshape(num_stacks * batch_size, -1))
        next_node = next_node.reshape(num_stacks * batch_size)
        q_value = gather_stacks(q_value, next_node).view(num_stacks, batch_size)
        return q_value, gather_stacks(log_prob, next_node).view(num_stacks, batch_size)

    def _sparse_neighbour_value(
        self, next_observation: torch.Tensor, next_node: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`_dense_neighbour_value`, evaluating stack j only on its own samples and those bootstrapping on it.

        Stack j's input is its B own next states followed by the boundary samples (i, b) with next node j != i, in
        row-major (i, b) order, zero-padded to the largest such count; one stacked pass of the actor and the target
        critics on [K, B + width] gives every value, and the boundary ones replace the own-stack values of their
        samples. Boolean indexing makes the shapes data-dependent, so this path cannot be CUDA-graph captured.
        """
        if next_observation.is_cuda and torch.cuda.is_current_stream_capturing():
            raise RuntimeError('bootstrap="sparse" has data-dependent shapes and cannot be captured; use "dense".')
        num_stacks, batch_size = next_node.shape
        own = torch.arange(num_stacks, device=next_node.device)[:, None]
        rows, cols = (next_node != own).nonzero(as_tuple=True)  # boundary samples, row-major
        stack = next_node[rows, cols]
        order = torch.argsort(stack, stable=True)  # grouped by the stack they bootstrap from, row-major within
        rows, cols, stack = rows[order], cols[order], stack[order]
        counts = torch.bincount(stack, minlength=num_stacks)
        slot = torch.arange(stack.numel(), device=stack.device) - (counts.cumsum(0) - counts)[stack]
        width = int(counts.max()) if stack.numel() else 0
        boundary = next_observation.new_zeros(num_stacks, width, next_observation.shape[-1])
        boundary[stack, slot] = next_observation[rows, cols]
        q_value, log_prob = self.next_value_terms(torch.cat([next_observation, boundary], dim=1))
        index, boundary_index = (rows, cols), (stack, batch_size + slot)
        q_value = q_value[:, :batch_size].index_put(index, q_value[boundary_index])
        return q_value, log_prob[:, :batch_size].index_put(index, log_prob[boundary_index])

    @torch.no_grad()
    def target_value(self, batch: TensorDictBase) -> torch.Tensor:
        """Critic target y = r + gamma (1 - done) V(s'), shape [K, B]."""
        reward = batch.get(self.tensor_keys.reward).squeeze(-1)
        not_done = (~batch.get(self.tensor_keys.done).squeeze(-1)).to(reward.dtype)
        exponent = batch.get(self.tensor_keys.discount_exponent, None)
        discount = self.gamma if exponent is None else self.gamma ** exponent.squeeze(-1).to(reward.dtype)
        return reward + discount * not_done * self.next_value(batch)

    def qvalue_loss(self, batch: TensorDictBase, ready: torch.Tensor | None = None) -> torch.Tensor:
        """Per-agent critic loss MSE(Q_1, y) + MSE(Q_2, y) (or the Huber form, ``critic_loss``), shape [K] (zero where
        not ready)."""
        self._check_batch(batch)
        target = self.target_value(batch)
        q_value = self.critic(batch.get(self.tensor_keys.observation), batch.get(self.tensor_keys.action))
        if self.critic_loss == "huber":
            error = torch.nn.functional.huber_loss(q_value, target.expand_as(q_value), reduction="none",
                                                   delta=self.huber_delta) * 2.0
        else:
            error = (q_value - target).pow(2)
        loss = error.mean(dim=-1).sum(dim=0)
        return torch.where(self.ready_mask(ready, loss), loss, torch.zeros_like(loss))

    def actor_losses(
        self, batch: TensorDictBase, ready: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-agent actor and temperature losses and entropy estimates, each [K] (losses zero where not ready).

        The actor loss gives the critics no gradient (:meth:`actor_loss_terms`).
        """
        self._check_batch(batch)
        loss_actor, log_prob = self.actor_loss_terms(batch.get(self.tensor_keys.observation))
        loss_actor = loss_actor.mean(dim=-1)
        loss_alpha = -(self.log_alpha[:, None] * (log_prob.detach() + self.target_entropy[:, None])).mean(dim=-1)
        ready = self.ready_mask(ready, loss_actor)
        zero = torch.zeros_like(loss_actor)
        return torch.where(ready, loss_actor, zero), torch.where(ready, loss_alpha, zero), -log_prob.detach().mean(-1)

    def actor_loss_terms(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample actor loss alpha log pi(a~|s) - min_m Q_m(s, a~), a~ ~ pi(s) reparameterised, and log pi(a~|s),
        each [K, B]. The critics are evaluated with detached parameters, so the loss gives them no gradient."""
        action, log_prob = self.actor(observation)
        frozen = {name: param.detach() for name, param in self.critic.named_parameters()}
        q_value = torch.func.functional_call(self.critic, frozen, (observation, action)).amin(dim=0)
        return self.log_alpha.exp().detach()[:, None] * log_prob - q_value, log_prob

    def cloning_loss(self, batch: TensorDictBase, ready: torch.Tensor | None = None) -> torch.Tensor:
        """Per-agent behaviour-cloning loss [K]: the mean squared distance between the actor's deterministic action
        tanh(mu) and the stored action (zero where not ready). Only the mean is fitted: the actor's spread, and so
        its exploration, is SAC's to set."""
        self._check_batch(batch)
        action, _ = self.actor(batch.get(self.tensor_keys.observation), deterministic=True)
        loss = (action - batch.get(self.tensor_keys.action)).pow(2).sum(-1).mean(-1)
        return torch.where(self.ready_mask(ready, loss), loss, torch.zeros_like(loss))

    def forward(self, batch: TensorDictBase, ready: torch.Tensor | None = None) -> TensorDict:
        """All per-agent losses at the current parameters (torchrl's SACLoss convention), as a TensorDict [K].

        Entries: loss_qvalue, loss_actor, loss_alpha, alpha, entropy. Sum the losses for one joint backward; the
        :class:`StackedSACUpdater` instead steps the critics first, as the authors' code does.
        """
        loss_qvalue = self.qvalue_loss(batch, ready)
        loss_actor, loss_alpha, entropy = self.actor_losses(batch, ready)
        return TensorDict(
            {
                "loss_qvalue": loss_qvalue,
                "loss_actor": loss_actor,
                "loss_alpha": loss_alpha,
                "alpha": self.log_alpha.exp().detach(),
                "entropy": entropy,
            },
            batch_size=[self.num_stacks],
        )


class StackedCategoricalSACLoss(StackedSACLoss):
    """Discrete SAC (Christodoulou 2019) for the categorical Evaluators, with the same neighbour bootstrapping.

    The loss takes expectations over the known choice distribution where :class:`StackedSACLoss` draws samples, in
    the critic target and in the actor loss; the critic loss is the parent's, on Q at the stored choice (the formulas
    and why: docs/method.md#decision-10-categorical-evaluator). Arguments are :class:`StackedSACLoss`'s, with a
    ``StackedCategoricalEvaluatorActor`` and a ``StackedCategoricalEvaluatorCritic``.

    Example:
        >>> from cgraph_trl.graph import ConfigurationGraph
        >>> from cgraph_trl.modules.evaluator import (
        ...     StackedCategoricalEvaluatorActor, StackedCategoricalEvaluatorCritic)
        >>> graph = ConfigurationGraph([[0, 1], [1]], identifier_dim=8)
        >>> loss = StackedCategoricalSACLoss(StackedCategoricalEvaluatorActor(graph, 4, num_cells=16),
        ...                                  StackedCategoricalEvaluatorCritic(graph, 4, num_cells=16),
        ...                                  neighbour_bootstrap=True)
        >>> [round(value, 4) for value in loss.target_entropy.tolist()]  # half of log 2; node 1 has one slot
        [0.3466, 0.0]
    """

    def __init__(self, actor: nn.Module, critic: nn.Module, **kwargs) -> None:
        if not (hasattr(actor, "distribution") and hasattr(critic, "slot_values")):
            raise TypeError("StackedCategoricalSACLoss needs a categorical actor (with distribution()) and critic "
                            f"(with slot_values()), got {type(actor).__name__} and {type(critic).__name__}.")
        super().__init__(actor, critic, **kwargs)

    def next_value_terms(self, next_observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sum_a pi_j min_m Qbar_{m,j}(s', a), sum_a pi_j log pi_j) of each stack on its input, each [K, B'] (the twins
        combined by :meth:`combine_twins`)."""
        probs, log_probs = self.actor.distribution(next_observation)
        q_value = self.combine_twins(self.target_critic.slot_values(next_observation))
        return (probs * q_value).sum(-1), (probs * log_probs).sum(-1)

    def actor_loss_terms(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sum_a pi (alpha log pi - min_m Q_m(s, a)) and the negative entropy sum_a pi log pi, each [K, B]."""
        probs, log_probs = self.actor.distribution(observation)
        with torch.no_grad():
            q_value = self.critic.slot_values(observation).amin(dim=0)
        alpha = self.log_alpha.exp().detach()[:, None, None]
        return (probs * (alpha * log_probs - q_value)).sum(-1), (probs * log_probs).sum(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float, ready: torch.Tensor | None = None) -> None:
    """Polyak averaging target <- (1 - tau) target + tau source, on all parameters at once (``torch._foreach``).

    Args:
        target: The target network, updated in place.
        source: The online network of the same structure.
        tau: Averaging coefficient.
        ready: Optional bool [K] for stacked networks (leading dimension a multiple of K, row r belonging to agent
            r mod K): rows of agents with ready False are left bitwise unchanged.
    """
    targets, sources = list(target.parameters()), list(source.parameters())
    if ready is None:
        torch._foreach_lerp_(targets, sources, tau)
        return
    weight = tau * ready.to(targets[0].dtype)
    weights = [weight.repeat(p.shape[0] // ready.numel()).view((-1,) + (1,) * (p.dim() - 1)) for p in targets]
    torch._foreach_lerp_(targets, sources, weights)


class StackedAdam:
    """Adam over stacked parameters with one step count per agent, so K stacked agents behave as K optimisers.

    ``torch.optim.Adam`` keeps one step count per tensor: an agent whose first update comes late would get Adam's
    bias correction of the other agents' step count, i.e. first steps several times larger than a fresh optimiser
    gives. Here row r of a parameter belongs to agent r mod K (critics stack 2K rows: critic m of agent k is row
    m K + k), each agent has its own step count, and agents with ``ready`` False are skipped entirely (moments and
    parameters untouched, even if their gradient is not finite). The formulas are torch.optim.Adam's.

    Args:
        params: Parameters whose leading dimension is a multiple of K.
        num_stacks: K.
        lr: Learning rate.
        betas: Moment decay rates.
        eps: Denominator offset.
    """

    def __init__(
        self,
        params: Iterable[nn.Parameter],
        num_stacks: int,
        *,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        for param in self.params:
            if param.dim() == 0 or param.shape[0] % num_stacks:
                raise ValueError(f"StackedAdam: parameter {tuple(param.shape)} is not stacked on {num_stacks}.")
        self.num_stacks = num_stacks
        self.lr, self.betas, self.eps = lr, betas, eps
        device = self.params[0].device
        self.steps = torch.zeros(num_stacks, device=device)
        self.exp_avg = [torch.zeros_like(param) for param in self.params]
        self.exp_avg_sq = [torch.zeros_like(param) for param in self.params]

    def zero_grad(self) -> None:
        """Drop the gradients."""
        for param in self.params:
            param.grad = None

    @torch.no_grad()
    def step(self, ready: torch.Tensor) -> None:
        """One Adam step of the agents with ``ready`` True (bool [K]); parameters without gradient are skipped.

        The arithmetic runs on all parameters at once (``torch._foreach``); only the final masked writes are per
        tensor.
        """
        indices = [i for i, param in enumerate(self.params) if param.grad is not None]
        if not indices:
            return
        params = [self.params[i] for i in indices]
        grads = [param.grad for param in params]
        exp_avgs = [self.exp_avg[i] for i in indices]
        exp_avg_sqs = [self.exp_avg_sq[i] for i in indices]
        beta1, beta2 = self.betas
        self.steps += ready
        steps = self.steps.clamp(min=1.0)  # agents never stepped are masked out below
        per_agent = (ready, self.lr / (1.0 - beta1**steps), (1.0 - beta2**steps).sqrt())
        by_layout = {}  # per-agent values repeated over a parameter's rows, keyed by (stacking factor, rank)
        for param in params:
            layout = (param.shape[0] // self.num_stacks, param.dim())
            if layout not in by_layout:
                shape = (-1,) + (1,) * (param.dim() - 1)
                by_layout[layout] = [value.repeat(layout[0]).view(shape) for value in per_agent]
        mask, step_size, bias_correction2_sqrt = zip(
            *[by_layout[(param.shape[0] // self.num_stacks, param.dim())] for param in params], strict=True
        )
        new_avgs = torch._foreach_lerp(exp_avgs, grads, 1.0 - beta1)
        new_avg_sqs = torch._foreach_mul(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(new_avg_sqs, grads, grads, value=1.0 - beta2)
        denoms = torch._foreach_sqrt(new_avg_sqs)
        torch._foreach_div_(denoms, list(bias_correction2_sqrt))
        torch._foreach_add_(denoms, self.eps)
        updates = torch._foreach_div(new_avgs, denoms)
        torch._foreach_mul_(updates, list(step_size))
        for param, exp_avg, exp_avg_sq, new_avg, new_avg_sq, update, keep in zip(
            params, exp_avgs, exp_avg_sqs, new_avgs, new_avg_sqs, updates, mask, strict=True
        ):
            exp_avg.copy_(torch.where(keep, new_avg, exp_avg))
            exp_avg_sq.copy_(torch.where(keep, new_avg_sq, exp_avg_sq))
            param.sub_(torch.where(keep, update, 0.0))

    def state_dict(self) -> dict:
        """Step counts and moments."""
        return {"steps": self.steps.clone(), "exp_avg": [m.clone() for m in self.exp_avg],
                "exp_avg_sq": [v.clone() for v in self.exp_avg_sq]}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` saved."""
        self.steps.copy_(state["steps"])
        for mine, saved in zip(self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"], strict=True):
            mine.copy_(saved)


class StackedSACUpdater:
    """One SAC gradient step of all K agents of a StackedSACLoss, with the authors' code's order and optimisers.

    Each :meth:`update`: (1) one Adam step of the critics on the critic loss; (2) one Adam step of the actors and of
    the temperatures on the actor and temperature losses (with the freshly updated critics, as the authors' code does);
    (3) Polyak update of the target critics. The optimisers are :class:`StackedAdam`: each agent has its own step
    count, and agents with ``ready`` False are left bitwise unchanged (parameters, moments, target critics), exactly
    as K separate agents of which only the ready ones are updated.

    Args:
        loss: The stacked loss (owns actor, critic, target critic and log alpha).
        actor_lr: Adam learning rate of the actors.
        critic_lr: Adam learning rate of the critics.
        alpha_lr: Adam learning rate of log alpha (the authors' code: 1e-4 internal and external agents, 3e-4
            Evaluators).
        tau: Polyak coefficient of the target critics.
    """

    def __init__(
        self,
        loss: StackedSACLoss,
        *,
        actor_lr: float = 1e-4,
        critic_lr: float = 1e-4,
        alpha_lr: float = 1e-4,
        tau: float = 0.005,
    ) -> None:
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {tau}.")
        self.loss = loss
        self.tau = tau
        k = loss.num_stacks
        self.critic_optimizer = StackedAdam(loss.critic.parameters(), k, lr=critic_lr)
        self.actor_optimizer = StackedAdam(loss.actor.policy_parameters(), k, lr=actor_lr)
        self.alpha_optimizer = StackedAdam([loss.log_alpha], k, lr=alpha_lr)

    def update(self, batch: TensorDictBase, ready: torch.Tensor | None = None) -> TensorDict:
        """One gradient step of every agent; returns the per-agent metrics (TensorDict [K], detached).

        Args:
            batch: TensorDict [K, B], row k sampled from agent k's buffer.
            ready: bool [K], agents to update (default all).
        """
        ready = self.loss.ready_mask(ready, self.loss.log_alpha)
        loss_qvalue = self.loss.qvalue_loss(batch, ready)
        self.critic_optimizer.zero_grad()
        loss_qvalue.sum().backward()
        self.critic_optimizer.step(ready)

        loss_actor, loss_alpha, entropy = self.loss.actor_losses(batch, ready)
        self.actor_optimizer.zero_grad()
        self.alpha_optimizer.zero_grad()
        (loss_actor.sum() + loss_alpha.sum()).backward()
        self.actor_optimizer.step(ready)
        self.alpha_optimizer.step(ready)

        soft_update(self.loss.target_critic, self.loss.critic, self.tau, ready)
        return TensorDict(
            {
                "loss_qvalue": loss_qvalue.detach(),
                "loss_actor": loss_actor.detach(),
                "loss_alpha": loss_alpha.detach(),
                "alpha": self.loss.log_alpha.exp().detach(),
                "entropy": entropy,
            },
            batch_size=[self.loss.num_stacks],
        )

    def state_dict(self) -> dict:
        """Optimiser states (the networks and temperatures are in ``loss.state_dict()``)."""
        return {
            "critic": self.critic_optimizer.state_dict(),
            "actor": self.actor_optimizer.state_dict(),
            "alpha": self.alpha_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore the optimiser states saved by :meth:`state_dict`."""
        self.critic_optimizer.load_state_dict(state["critic"])
        self.actor_optimizer.load_state_dict(state["actor"])
        self.alpha_optimizer.load_state_dict(state["alpha"])
