"""CUDA-graph capture of a stacked SAC update: one replay instead of hundreds of kernel launches.

An eager update of 3x512 networks is bound by Python and kernel launches on a GPU (docs/benchmarks.md).
:class:`StackedSACUpdater` has no host syncs and no
data-dependent shapes, so its whole update (forward, backward, Adam, Polyak) can be captured once and replayed on
fresh batches copied into static input tensors.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase

from cgraph_trl.objectives.sac import StackedSACUpdater

__all__ = ["CudaGraphUpdater"]


class CudaGraphUpdater:
    """Replays a captured :meth:`StackedSACUpdater.update` on new batches of the same shape.

    Capture needs a few eager warm-up updates on a side stream; they run on the example batch and are undone (the
    loss and optimiser states are restored afterwards), so wrapping an updater does not change what it learns.

    Args:
        updater: The updater to capture; its loss must live on a CUDA device.
        example_batch: A batch [K, B] with the keys, shapes and dtypes of every later batch.
        warmup: Eager updates before capture (PyTorch asks for a few to settle lazy state).

    Example:
        >>> graph_updater = CudaGraphUpdater(updater, buffers.sample()[0])  # doctest: +SKIP
        >>> metrics = graph_updater.update(buffers.sample()[0], ready)  # doctest: +SKIP
    """

    def __init__(self, updater: StackedSACUpdater, example_batch: TensorDictBase, *, warmup: int = 3) -> None:
        device = updater.loss.log_alpha.device
        if device.type != "cuda":
            raise ValueError(f"CudaGraphUpdater needs a CUDA loss, got device {device}.")
        self.updater = updater
        self.static_batch = example_batch.to(device).clone()
        self.static_ready = torch.ones(updater.loss.num_stacks, dtype=torch.bool, device=device)
        saved_loss = copy.deepcopy(updater.loss.state_dict())
        saved_optim = copy.deepcopy(updater.state_dict())
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(warmup):
                updater.update(self.static_batch, self.static_ready)
        torch.cuda.current_stream(device).wait_stream(side)
        self._zero_grads()
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.static_metrics = updater.update(self.static_batch, self.static_ready)
        # The capture recorded the kernels without running them; restore the pre-warm-up state.
        updater.loss.load_state_dict(saved_loss)
        updater.load_state_dict(saved_optim)

    def _zero_grads(self) -> None:
        """Gradients set to None, so the captured backward allocates them from the graph's pool."""
        for optimizer in (self.updater.critic_optimizer, self.updater.actor_optimizer, self.updater.alpha_optimizer):
            optimizer.zero_grad()

    def update(self, batch: TensorDictBase, ready: torch.Tensor | None = None) -> TensorDict:
        """One captured gradient step of every agent on ``batch`` ([K, B], same keys/shapes as the example).

        Returns the per-agent metrics; they live in static tensors overwritten by the next replay (clone to keep).
        """
        if batch.batch_size != self.static_batch.batch_size:
            raise ValueError(f"batch size {batch.batch_size} differs from the captured {self.static_batch.batch_size}.")
        self.static_batch.update_(batch)
        if ready is None:
            self.static_ready.fill_(True)
        else:
            self.static_ready.copy_(ready)
        self.graph.replay()
        return self.static_metrics
