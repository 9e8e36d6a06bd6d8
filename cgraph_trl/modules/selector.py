"""Selectors: which node (configuration space) each environment is in.

The learned :class:`AttentionSelector` attends from an encoding of the state to the node identifiers (paper Eq.
attention); :class:`RuleSelector` wraps any batched labelling function (an environment's geometric rule) and
:class:`LabelSelector` reads a label the environment computes (its simulated contacts), so that a hand-written
labeller plugs in where the learned one would. Environment packages offer theirs through their task description.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from cgraph_trl.graph import ConfigurationGraph

__all__ = ["AttentionSelector", "BlockSelector", "LabelSelector", "RuleSelector"]


class AttentionSelector(TensorDictModuleBase):
    """Learned Selector: logits = F(s) h^T / sqrt(d) over the nodes, node = argmax.

    F is an MLP obs -> d (the keys of paper Eq. attention); the graph's identifiers h [num_nodes, d] are the queries
    and are trained with F by :class:`~cgraph_trl.objectives.selector.SelectorLoss` (paper mode).

    Args:
        graph: The configuration graph (its identifiers are registered as this module's parameters too).
        obs_dim: Observation width.
        num_cells: Hidden width of F.
        depth: Hidden layers of F.
        observation_key: Input observation [N, obs_dim].
        node_key: Output node [N] int64.
        probs_key: Output node probabilities [N, num_nodes].

    Example:
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
        >>> selector = AttentionSelector(graph, 8, num_cells=16)
        >>> selector.logits(torch.randn(5, 8)).shape
        torch.Size([5, 3])
    """

    def __init__(
        self,
        graph: ConfigurationGraph,
        obs_dim: int,
        *,
        num_cells: int = 256,
        depth: int = 3,
        observation_key: NestedKey = "observation",
        node_key: NestedKey = "node",
        probs_key: NestedKey = "node_probs",
    ) -> None:
        super().__init__()
        self.graph = graph
        self.encoder = MLP(
            in_features=obs_dim, out_features=graph.identifier_dim, num_cells=[num_cells] * depth,
            activation_class=nn.ReLU,
        )
        self.scale = 1.0 / math.sqrt(graph.identifier_dim)
        self.observation_key = observation_key
        self.node_key = node_key
        self.probs_key = probs_key
        self.in_keys = [observation_key]
        self.out_keys = [node_key, probs_key]

    @property
    def num_nodes(self) -> int:
        """Number of nodes (the graph's), as every Selector exposes."""
        return self.graph.num_nodes

    def logits(self, observation: torch.Tensor) -> torch.Tensor:
        """Attention logits F(s) h^T / sqrt(d), shape [*B, num_nodes], for observations [*B, obs_dim]."""
        return self.encoder(observation) @ self.graph.identifiers.T * self.scale

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the node (argmax) and the softmax probabilities."""
        logits = self.logits(tensordict.get(self.observation_key))
        tensordict.set(self.node_key, logits.argmax(dim=-1))
        tensordict.set(self.probs_key, torch.softmax(logits, dim=-1))
        return tensordict


class RuleSelector(TensorDictModuleBase):
    """A Selector given by a batched labelling function of tensordict entries.

    Args:
        fn: Called as ``fn(*[tensordict[key] for key in in_keys])``; returns node labels int64 [N] in [0, num_nodes).
        in_keys: The entries ``fn`` reads.
        num_nodes: Number of nodes (width of the one-hot probabilities).
        node_key: Output node [N] int64.
        probs_key: Output one-hot probabilities [N, num_nodes].

    Example:
        >>> from tensordict import TensorDict
        >>> sign = RuleSelector(lambda obs: (obs[:, 0] > 0).long(), in_keys=["observation"], num_nodes=2)
        >>> sign(TensorDict({"observation": torch.tensor([[-1.0], [2.0]])}, [2]))["node"].tolist()
        [0, 1]
    """

    def __init__(
        self,
        fn: Callable[..., torch.Tensor],
        *,
        in_keys: Sequence[NestedKey],
        num_nodes: int,
        node_key: NestedKey = "node",
        probs_key: NestedKey = "node_probs",
    ) -> None:
        super().__init__()
        if not callable(fn):
            raise TypeError(f"RuleSelector needs a callable, got {fn!r}.")
        self.fn = fn
        self.num_nodes = num_nodes
        self.node_key = node_key
        self.probs_key = probs_key
        self.in_keys = list(in_keys)
        self.out_keys = [node_key, probs_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the rule's node and its one-hot probabilities."""
        node = self.fn(*(tensordict.get(key) for key in self.in_keys)).long()
        tensordict.set(self.node_key, node)
        tensordict.set(self.probs_key, nn.functional.one_hot(node, self.num_nodes).float())
        return tensordict


class BlockSelector(TensorDictModuleBase):
    """Selector of stacked runs (independent runs in one batch, e.g. seeds): run g owns nodes [g L, (g + 1) L).

    The batch's leading dimension holds ``stack`` contiguous blocks of environments, one per run (a flattened
    [N, T] batch too, being environment-major); ``inner`` labels each state with its run-local node in [0, L), and
    this module offsets it to ``block * L + local``, so that the graph is the runs' disjoint union and every run keeps
    to its own agents. See ``GraphTrainer(stack=...)``.

    Args:
        inner: The run's own Selector (writes ``node`` [*B] in [0, L)); reads and writes the same keys as this one.
        stack: Number of stacked runs.

    Example:
        >>> from tensordict import TensorDict
        >>> one_node = RuleSelector(lambda obs: torch.zeros(obs.shape[:-1]), in_keys=["observation"], num_nodes=1)
        >>> BlockSelector(one_node, stack=2)(TensorDict({"observation": torch.zeros(4, 8)}, [4]))["node"].tolist()
        [0, 0, 1, 1]
    """

    def __init__(self, inner: TensorDictModuleBase, *, stack: int) -> None:
        super().__init__()
        if isinstance(stack, bool) or not isinstance(stack, int) or stack < 1:
            raise ValueError(f"stack must be a positive integer, got {stack!r}")
        self.inner = inner
        self.stack = stack
        self.nodes_per_run = int(inner.num_nodes)
        self.num_nodes = stack * self.nodes_per_run
        self.node_key, self.probs_key = inner.node_key, inner.probs_key
        self.in_keys = list(inner.in_keys)
        self.out_keys = [self.node_key, self.probs_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the run-offset node and the probabilities over all runs' nodes (zero outside the own run's)."""
        size = tensordict.batch_size[0]
        if size % self.stack:
            raise ValueError(f"BlockSelector: a batch of {size} environments does not split into {self.stack} runs")
        self.inner(tensordict)
        local, local_probs = tensordict.get(self.node_key), tensordict.get(self.probs_key)
        block = torch.arange(size, device=local.device) * self.stack // size
        block = block.view((size,) + (1,) * (local.dim() - 1)).expand_as(local)
        probs = local_probs.new_zeros(*local.shape, self.stack, self.nodes_per_run)
        probs.scatter_(-2, block[..., None, None].expand(*local.shape, 1, self.nodes_per_run),
                       local_probs.unsqueeze(-2))
        tensordict.set(self.node_key, block * self.nodes_per_run + local)
        tensordict.set(self.probs_key, probs.flatten(-2))
        return tensordict


def _label_is_node(label: torch.Tensor) -> torch.Tensor:
    """An environment label that already is the node index."""
    return label


class LabelSelector(RuleSelector):
    """Selector reading a node label the environment computes itself (e.g. from its simulated contacts: the
    collision-test Selector).

    Args:
        label_key: Input label [N] int64 in [0, num_nodes).
        num_nodes: Number of nodes.
        node_key: Output node [N] int64.
        probs_key: Output one-hot probabilities [N, num_nodes].

    Example:
        >>> from tensordict import TensorDict
        >>> selector = LabelSelector("contact", num_nodes=3)
        >>> selector(TensorDict({"contact": torch.tensor([2, 0])}, [2]))["node"].tolist()
        [2, 0]
    """

    def __init__(
        self,
        label_key: NestedKey,
        *,
        num_nodes: int,
        node_key: NestedKey = "node",
        probs_key: NestedKey = "node_probs",
    ) -> None:
        super().__init__(_label_is_node, in_keys=[label_key], num_nodes=num_nodes, node_key=node_key,
                         probs_key=probs_key)
