"""Per-node replay buffers, sampled together as one stacked batch [num_nodes, batch_size] for the stacked losses.

One torchrl ``ReplayBuffer`` per node (one FIFO of ``capacity`` transitions each, as the authors' code's per-agent
deques of 1e6), each with its own ``torch.Generator`` so that a checkpoint restores the sampling stream exactly.

Sampling is uniform *with* replacement within a batch (torchrl's ``RandomSampler``); the authors' code draws without
replacement (``random.sample``). With buffers much larger than a batch (an agent is only updated once its buffer holds
more than ``batch_size`` transitions) the two differ only by the rare duplicate, and sampling with replacement keeps
every node's batch the same size, so the node batches stack.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from cgraph_trl.checkpoint import restore_generator

__all__ = ["NodeReplayBuffers"]

_STORAGES = ("lazy_tensor",)


class NodeReplayBuffers:
    """One uniform replay buffer per node, filled from flat transitions and sampled as [num_nodes, batch_size].

    Args:
        num_nodes: Number of nodes (one buffer each).

    Keyword Args:
        capacity: Transitions kept per node (oldest overwritten first).
        batch_size: Transitions sampled per node and call.
        device: Device of the storages and samples.
        storage: Storage kind; only "lazy_tensor" (torchrl ``LazyTensorStorage``: allocated on the first extend, from
            the first transition's keys and shapes).
        seed: Seed of the per-node generators (node k uses seed + k); by default drawn from torch's global generator,
            so that ``torch.manual_seed`` fixes it.

    Example:
        >>> buffers = NodeReplayBuffers(3, capacity=1000, batch_size=4)
        >>> buffers.extend(routed.internal)  # doctest: +SKIP
        >>> batch, ready = buffers.sample()  # batch: [3, 4]; ready: [3] bool  # doctest: +SKIP
    """

    def __init__(
        self,
        num_nodes: int,
        *,
        capacity: int = 1_000_000,
        batch_size: int = 128,
        device: torch.device | str | None = None,
        storage: str = "lazy_tensor",
        seed: int | None = None,
    ) -> None:
        for name, value in (("num_nodes", num_nodes), ("capacity", capacity), ("batch_size", batch_size)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if storage not in _STORAGES:
            raise ValueError(f"storage must be one of {_STORAGES}, got {storage!r}.")
        self.num_nodes = num_nodes
        self.capacity = capacity
        self.batch_size = batch_size
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self._generators = [torch.Generator(device=self.device).manual_seed(seed + node) for node in range(num_nodes)]
        self.buffers = [
            ReplayBuffer(storage=LazyTensorStorage(capacity, device=self.device), sampler=RandomSampler(),
                         batch_size=batch_size, generator=generator)
            for generator in self._generators
        ]

    def __len__(self) -> int:
        """Total number of stored transitions, all nodes together."""
        return sum(len(buffer) for buffer in self.buffers)

    def lengths(self) -> torch.Tensor:
        """Stored transitions per node, int64 [num_nodes]."""
        return torch.tensor([len(buffer) for buffer in self.buffers], dtype=torch.long)

    def ready(self) -> torch.Tensor:
        """Nodes holding more than ``batch_size`` transitions (the authors' code's update condition), bool
        [num_nodes]."""
        return self.lengths() > self.batch_size

    def extend(self, transitions: TensorDictBase) -> None:
        """Appends flat transitions [M] to the buffer of their owner ``transitions["node"]`` (M may be 0)."""
        if transitions.batch_dims != 1:
            raise ValueError(f"extend expects flat transitions of batch size [M], got {list(transitions.batch_size)}.")
        node = transitions.get("node")
        if node.shape != transitions.batch_size:
            raise ValueError(f"'node' must have shape {list(transitions.batch_size)}, got {list(node.shape)}.")
        if node.numel() == 0:
            return
        node = node.to(self.device)
        if bool(((node < 0) | (node >= self.num_nodes)).any()):
            raise ValueError(f"'node' values must lie in [0, {self.num_nodes}).")
        transitions = transitions.to(self.device)
        counts = torch.bincount(node, minlength=self.num_nodes).tolist()
        for owner, count in enumerate(counts):
            if count:
                self.buffers[owner].extend(transitions[node == owner])

    def sample(self) -> tuple[TensorDictBase, torch.Tensor]:
        """Draws ``batch_size`` transitions per node, uniformly with replacement.

        Returns:
            The stacked batch, TensorDict [num_nodes, batch_size], and ``ready`` [num_nodes] bool (more than
            ``batch_size`` transitions stored). A node that is not ready still gets a full batch: repeated draws from
            what it holds, or zeros (with the other nodes' keys and shapes) if it is empty.

        Raises:
            ValueError: If every buffer is empty.
        """
        return self._draw(self.batch_size)

    def sample_rounds(self, rounds: int) -> tuple[TensorDictBase, torch.Tensor]:
        """``rounds`` batches at once, TensorDict [rounds, num_nodes, batch_size], and ``ready`` [num_nodes]: the
        distribution of ``rounds`` calls of :meth:`sample` (uniform with replacement, independent draws), with one
        draw per node instead of one per node and round (what bounds a CUDA-graph update loop otherwise).

        Raises:
            ValueError: If every buffer is empty, or ``rounds`` is not a positive integer.
        """
        if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
            raise ValueError(f"rounds must be a positive integer, got {rounds!r}.")
        batch, ready = self._draw(rounds * self.batch_size)
        return batch.reshape(self.num_nodes, rounds, self.batch_size).transpose(0, 1), ready

    def _draw(self, size: int) -> tuple[TensorDictBase, torch.Tensor]:
        """``size`` transitions per node, stacked [num_nodes, size] (zeros for an empty node), and ``ready``."""
        lengths = self.lengths()
        if int(lengths.sum()) == 0:
            raise ValueError("NodeReplayBuffers.sample: every buffer is empty.")
        samples = [buffer.sample(size) if len(buffer) else None for buffer in self.buffers]
        template = next(sample for sample in samples if sample is not None)
        batch = torch.stack([sample if sample is not None else template.clone().zero_() for sample in samples], dim=0)
        return batch, lengths.to(self.device) > self.batch_size

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Contents (only the filled part, in storage order), writer cursors and generator states of every node."""
        nodes = []
        for buffer, generator in zip(self.buffers, self._generators, strict=True):
            length = len(buffer)
            data = buffer.storage.get(torch.arange(length)).clone() if length else None
            nodes.append({"data": data, "writer": buffer.writer.state_dict(), "generator": generator.get_state()})
        return {"num_nodes": self.num_nodes, "capacity": self.capacity, "batch_size": self.batch_size, "nodes": nodes}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` output into these (empty or not) buffers: the next sample is the saved one's.

        Raises:
            ValueError: If num_nodes or capacity differ.
        """
        for name in ("num_nodes", "capacity"):
            if state_dict[name] != getattr(self, name):
                raise ValueError(f"NodeReplayBuffers.load_state_dict: {name} is {state_dict[name]}, these buffers "
                                 f"have {getattr(self, name)}.")
        for buffer, generator, node in zip(self.buffers, self._generators, state_dict["nodes"], strict=True):
            buffer.empty()
            if node["data"] is not None:
                buffer.extend(node["data"].to(self.device))
            buffer.writer.load_state_dict(node["writer"])
            restore_generator(generator, node["generator"])
