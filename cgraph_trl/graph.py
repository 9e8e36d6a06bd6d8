"""The configuration graph: nodes, node identifiers and padded neighbourhood tensors.

Every per-node component (Selector, Evaluator, internal and external agents, losses) reads its neighbourhood from the
tensors built here once, so that batched code indexes, masks and gathers instead of looping over nodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Integral

import torch
from torch import nn

__all__ = ["GOAL_CODE_MODES", "ConfigurationGraph"]

GOAL_CODE_MODES = ("paper", "one_hot")
"""How a goal node is encoded for goal-conditioned (external) agents: "paper" uses the goal's identifier h_g
(detached), "one_hot" the one-hot of the goal's local slot in the start node's neighbourhood (the authors' code)."""


class ConfigurationGraph(nn.Module):
    """A directed graph of configuration spaces with one learned identifier per node.

    Node i's neighbourhood N_i always contains i. Its local order (the "slots") puts i first, then the other neighbours
    in the order given, as the authors' code's breadth-first search does: node 1 of ``[[0, 1], [0, 1, 2], [1, 2]]`` has
    the order ``[1, 0, 2]``. A node list that omits the node itself is accepted and the node is added in slot 0.

    Buffers (move with ``.to(device)``):
        neighbour_index: Global node of each local slot, int64, shape [num_nodes, max_degree]; padding repeats slot 0
            (the node itself) so that any gather stays in range.
        neighbour_mask: True on real slots, bool, shape [num_nodes, max_degree].
        degree: |N_i| (the node itself included), int64, shape [num_nodes].
        slot_of: Local slot of node j in N_i (-1 where j is not a neighbour of i), int64, [num_nodes, num_nodes].
        edges: Directed edges i -> j with i != j, int64, shape [num_edges, 2].

    Parameters:
        identifiers: h_i, float32, shape [num_nodes, identifier_dim], initialised N(0, I). Trained by the Selector loss;
            the Evaluator and the external agents read them detached.

    Args:
        neighbours: For each node, the nodes it can move to (its own index optional).
        identifier_dim: Dimension d of the identifiers h_i.
        names: Optional human-readable node names (default "0", "1", ...), used in logs.
        goal_code_mode: One of :data:`GOAL_CODE_MODES`; fixes :meth:`goal_code` for every user of the graph (policies
            and relabelling must agree).

    Example:
        >>> graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8)
        >>> graph.neighbour_index.tolist()
        [[0, 1, 0], [1, 0, 2], [2, 1, 2]]
        >>> graph.degree.tolist()
        [2, 3, 2]
    """

    def __init__(
        self,
        neighbours: Sequence[Sequence[int]],
        *,
        identifier_dim: int = 64,
        names: Sequence[str] | None = None,
        goal_code_mode: str = "paper",
    ) -> None:
        super().__init__()
        orders = _local_orders(neighbours)
        num_nodes = len(orders)
        if isinstance(identifier_dim, bool) or not isinstance(identifier_dim, Integral) or identifier_dim < 1:
            raise ValueError(f"identifier_dim must be a positive integer, got {identifier_dim!r}.")
        if goal_code_mode not in GOAL_CODE_MODES:
            raise ValueError(f"goal_code_mode must be one of {GOAL_CODE_MODES}, got {goal_code_mode!r}.")
        if names is None:
            names = [str(node) for node in range(num_nodes)]
        if isinstance(names, str) or len(names) != num_nodes or not all(isinstance(n, str) for n in names):
            raise ValueError(f"names must be a sequence of {num_nodes} strings, got {names!r}.")
        self.names = tuple(names)
        self.identifier_dim = int(identifier_dim)
        self.goal_code_mode = goal_code_mode
        self.max_degree = max(len(order) for order in orders)

        padded = [order + [order[0]] * (self.max_degree - len(order)) for order in orders]
        degree = torch.tensor([len(order) for order in orders], dtype=torch.int64)
        slot_of = torch.full((num_nodes, num_nodes), -1, dtype=torch.int64)
        for node, order in enumerate(orders):
            slot_of[node, order] = torch.arange(len(order))
        edges = [(node, other) for node, order in enumerate(orders) for other in order[1:]]
        self.register_buffer("neighbour_index", torch.tensor(padded, dtype=torch.int64))
        self.register_buffer("neighbour_mask", torch.arange(self.max_degree) < degree[:, None])
        self.register_buffer("degree", degree)
        self.register_buffer("slot_of", slot_of)
        self.register_buffer("edges", torch.tensor(edges, dtype=torch.int64).reshape(-1, 2))
        self.identifiers = nn.Parameter(torch.randn(num_nodes, self.identifier_dim))

    @property
    def num_nodes(self) -> int:
        """Number of nodes."""
        return self.neighbour_index.shape[0]

    @property
    def goal_code_dim(self) -> int:
        """Width of :meth:`goal_code`: identifier_dim ("paper") or max_degree ("one_hot")."""
        return self.identifier_dim if self.goal_code_mode == "paper" else self.max_degree

    def neighbours_of(self, node: int) -> list[int]:
        """Global nodes of N_node in local slot order (slot 0 is the node itself)."""
        return self.neighbour_index[node, : int(self.degree[node])].tolist()

    def goal_code(self, goal: torch.Tensor, node: torch.Tensor | None = None) -> torch.Tensor:
        """Encode goal nodes for goal-conditioned agents, batched.

        Args:
            goal: Global goal nodes, int64, any shape [*B].
            node: Start nodes, int64, shape [*B]; required in "one_hot" mode, where the code is the goal's local slot.

        Returns:
            Float codes of shape [*B, goal_code_dim]: h_goal detached ("paper") or the one-hot of the goal's slot in
            N_node padded to max_degree ("one_hot").

        Raises:
            ValueError: In "one_hot" mode, if ``node`` is missing or a goal is not a neighbour of its start node.
        """
        if self.goal_code_mode == "paper":
            return self.identifiers.detach()[goal]
        if node is None:
            raise ValueError("goal_code in 'one_hot' mode needs the start node of each goal.")
        slot = self.slot_of[node, goal]
        if bool((slot < 0).any()):
            raise ValueError("goal_code: some goals are not neighbours of their start node.")
        return nn.functional.one_hot(slot, self.max_degree).to(self.identifiers.dtype)

    def repeated(self, stack: int) -> ConfigurationGraph:
        """This graph once per run of a stack (``stack`` stacked runs: independent runs in one batch, see
        :class:`~cgraph_trl.modules.selector.BlockSelector`), disjoint in one graph: run c holds nodes [c L, (c + 1) L),
        named ``run_<c>/<name>``, with this graph's goal-code mode and a copy of its identifiers (a Selector trained on
        this graph keeps its meaning in every run). A stack of one is this graph itself.

        Example:
            >>> ConfigurationGraph([[0, 1], [1, 0]], identifier_dim=2).repeated(2).neighbour_index.tolist()
            [[0, 1], [1, 0], [2, 3], [3, 2]]
        """
        if isinstance(stack, bool) or not isinstance(stack, Integral) or stack < 1:
            raise ValueError(f"stack must be a positive integer, got {stack!r}.")
        if stack == 1:
            return self
        size = self.num_nodes
        union = ConfigurationGraph(
            [[run * size + other for other in self.neighbours_of(node)] for run in range(stack)
             for node in range(size)], identifier_dim=self.identifier_dim,
            names=[f"run_{run}/{name}" for run in range(stack) for name in self.names],
            goal_code_mode=self.goal_code_mode).to(self.identifiers.device)
        with torch.no_grad():
            union.identifiers.copy_(self.identifiers.repeat(stack, 1))
        return union

    def extra_repr(self) -> str:
        """Show the neighbourhoods in slot order."""
        hoods = ", ".join(f"{self.names[i]}: {self.neighbours_of(i)}" for i in range(self.num_nodes))
        return f"num_nodes={self.num_nodes}, identifier_dim={self.identifier_dim}, neighbours={{{hoods}}}"


def _local_orders(neighbours: Sequence[Sequence[int]]) -> list[list[int]]:
    """Validate the neighbour lists and return each node's local slot order (the node itself first)."""
    if isinstance(neighbours, str | bytes) or not isinstance(neighbours, Sequence) or len(neighbours) == 0:
        raise ValueError(f"neighbours must be a non-empty sequence of per-node sequences, got {neighbours!r}.")
    num_nodes = len(neighbours)
    orders = []
    for node, entries in enumerate(neighbours):
        if isinstance(entries, str | bytes) or not isinstance(entries, Sequence):
            raise ValueError(f"node {node}: neighbours must be a sequence of node indices, got {entries!r}.")
        if len(entries) == 0:
            raise ValueError(f"node {node}: empty neighbour list; list at least the node itself.")
        for entry in entries:
            if isinstance(entry, bool) or not isinstance(entry, Integral):
                raise ValueError(f"node {node}: neighbour {entry!r} is not an integer node index.")
            if not 0 <= entry < num_nodes:
                raise ValueError(f"node {node}: neighbour {entry} is not a node (valid: 0..{num_nodes - 1}).")
        if len(set(entries)) != len(entries):
            raise ValueError(f"node {node}: duplicate neighbours in {list(entries)}.")
        orders.append([node] + [int(entry) for entry in entries if entry != node])
    return orders
