"""Supervised training of the attention Selector on labelled states.

Fixes two bugs of the authors' code (docs/method.md#decision-2-known-bugs-are-fixed): the cross-entropy is taken on the
logits (the authors' code applied it to softmax outputs, a double softmax), and the data is shuffled once and cut into
disjoint train / validation / test splits (the authors' code reshuffled train and validation independently, so they
overlapped).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from cgraph_trl.modules.selector import AttentionSelector

__all__ = ["SelectorLoss", "SelectorReport", "train_selector"]

_EVAL_CHUNK = 16384
"""Rows per forward pass when scoring whole splits (bounds memory on large datasets)."""


class SelectorLoss(nn.Module):
    """Cross-entropy of the Selector's attention logits against node labels.

    The gradient reaches the encoder F and the graph identifiers (paper mode: one learned h_i per node).

    Args:
        selector: The attention Selector.
    """

    def __init__(self, selector: AttentionSelector) -> None:
        super().__init__()
        self.selector = selector

    def forward(self, observation: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy, a scalar, for observations [B, obs] and int64 labels [B]."""
        return F.cross_entropy(self.selector.logits(observation), label)


@dataclass
class SelectorReport:
    """Outcome of :func:`train_selector` (accuracies are fractions in [0, 1], of the best-validation weights).

    Attributes:
        train_accuracy: Accuracy on the training split.
        val_accuracy: Best validation accuracy.
        test_accuracy: Accuracy on the held-out test split.
        per_class_test_accuracy: Test accuracy of each true class, [num_nodes].
        confusion_matrix: Test counts, row = true node, column = predicted node, int64 [num_nodes, num_nodes].
        train_index: Rows of the given data in the training split, int64.
        val_index: Rows in the validation split, int64.
        test_index: Rows in the test split, int64.
        epochs: Epochs run.
        best_epoch: Epoch (1-based) whose weights were kept.
    """

    train_accuracy: float
    val_accuracy: float
    test_accuracy: float
    per_class_test_accuracy: list[float]
    confusion_matrix: torch.Tensor
    train_index: torch.Tensor
    val_index: torch.Tensor
    test_index: torch.Tensor
    epochs: int
    best_epoch: int

    @property
    def sizes(self) -> dict[str, int]:
        """Number of samples per split."""
        return {"train": len(self.train_index), "val": len(self.val_index), "test": len(self.test_index)}


def train_selector(
    selector: AttentionSelector,
    observations: torch.Tensor,
    labels: torch.Tensor,
    *,
    batch_size: int = 64,
    lr: float = 1e-4,
    max_epochs: int = 100,
    val_fraction: float = 0.2,
    test_fraction: float = 0.2,
    balance: bool = True,
    seed: int = 0,
    target_accuracy: float | None = None,
    progress: bool = False,
) -> SelectorReport:
    """Train the Selector (encoder and identifiers) by cross-entropy, keeping the best-validation weights.

    The classes are first balanced to the smallest one (``balance``), then the kept rows are shuffled once and cut
    into disjoint test, validation and training splits. Each epoch runs over the training split in shuffled
    minibatches with Adam and ends with a validation pass; training stops after ``max_epochs`` or once the validation
    accuracy reaches ``target_accuracy``. The selector ends with the best-validation weights.

    Args:
        selector: The attention Selector to train in place.
        observations: States, float [M, obs_dim].
        labels: Node labels, int64 [M] in [0, num_nodes).
        batch_size: Minibatch size (the authors' code: 64).
        lr: Adam learning rate (the authors' code: 1e-4).
        max_epochs: Upper bound on epochs.
        val_fraction: Fraction of the kept rows used for validation.
        test_fraction: Fraction of the kept rows held out for the final test.
        balance: Keep the same number of rows of every class (the smallest class's count), as the authors' code.
        seed: Seed of the split and minibatch order (a private generator; the global RNG is untouched).
        target_accuracy: Stop early once validation accuracy reaches it.
        progress: Show a progress bar over epochs.

    Returns:
        The :class:`SelectorReport`.

    Raises:
        ValueError: On mismatched shapes, labels outside the graph's nodes, bad fractions or a split left empty.
    """
    num_nodes = selector.graph.num_nodes
    if observations.dim() != 2 or labels.shape != observations.shape[:1]:
        raise ValueError(
            f"train_selector needs observations [M, obs] and labels [M], got {tuple(observations.shape)} and "
            f"{tuple(labels.shape)}."
        )
    labels = labels.long()
    if labels.numel() == 0 or bool((labels < 0).any()) or bool((labels >= num_nodes).any()):
        raise ValueError(f"train_selector: labels must be node indices in [0, {num_nodes}).")
    if not (0.0 < val_fraction < 1.0 and 0.0 < test_fraction < 1.0 and val_fraction + test_fraction < 1.0):
        raise ValueError(f"train_selector: bad fractions val={val_fraction}, test={test_fraction}.")

    generator = torch.Generator().manual_seed(seed)
    kept = torch.randperm(len(labels), generator=generator)
    if balance:
        kept = _balanced(kept, labels.cpu()[kept], num_nodes)
        # Balancing keeps the large classes' first rows, which bunch at the front: shuffle again so that every split
        # gets every class in the same proportion.
        kept = kept[torch.randperm(len(kept), generator=generator)]
    num_test = int(round(test_fraction * len(kept)))
    num_val = int(round(val_fraction * len(kept)))
    test_index, val_index, train_index = kept.split([num_test, num_val, len(kept) - num_test - num_val])
    if min(len(test_index), len(val_index), len(train_index)) == 0:
        raise ValueError(f"train_selector: {len(kept)} usable rows leave a split empty.")

    device = selector.graph.identifiers.device
    observations, labels = observations.to(device), labels.to(device)
    loss_fn = SelectorLoss(selector)
    optimizer = torch.optim.Adam(selector.parameters(), lr=lr)
    best_accuracy, best_epoch, best_state = -1.0, 0, copy.deepcopy(selector.state_dict())
    epoch = 0
    for epoch in tqdm(range(1, max_epochs + 1), desc="selector", disable=not progress):
        order = train_index[torch.randperm(len(train_index), generator=generator)].to(device)
        for rows in order.split(batch_size):
            loss = loss_fn(observations[rows], labels[rows])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        accuracy = _accuracy(selector, observations[val_index.to(device)], labels[val_index.to(device)])
        if accuracy > best_accuracy:
            best_accuracy, best_epoch, best_state = accuracy, epoch, copy.deepcopy(selector.state_dict())
        if target_accuracy is not None and accuracy >= target_accuracy:
            break
    selector.load_state_dict(best_state)

    test_rows = test_index.to(device)
    predicted = _predict(selector, observations[test_rows])
    confusion = torch.zeros(num_nodes * num_nodes, dtype=torch.int64, device=device)
    confusion.index_add_(0, labels[test_rows] * num_nodes + predicted, torch.ones_like(predicted))
    confusion = confusion.view(num_nodes, num_nodes).cpu()
    per_class = confusion.diag().double() / confusion.sum(dim=1).clamp(min=1).double()
    return SelectorReport(
        train_accuracy=_accuracy(selector, observations[train_index.to(device)], labels[train_index.to(device)]),
        val_accuracy=best_accuracy,
        test_accuracy=float(confusion.diag().sum()) / len(test_index),
        per_class_test_accuracy=per_class.tolist(),
        confusion_matrix=confusion,
        train_index=train_index,
        val_index=val_index,
        test_index=test_index,
        epochs=epoch,
        best_epoch=best_epoch,
    )


def _balanced(order: torch.Tensor, labels: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Keep, in the given order, the first l rows of each class, l = the smallest class count."""
    counts = torch.bincount(labels, minlength=num_nodes)
    smallest = int(counts.min())
    if smallest == 0:
        raise ValueError(f"train_selector: class counts {counts.tolist()}; balancing needs every node labelled.")
    by_class = torch.argsort(labels, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(labels)
    rank[by_class] = torch.arange(len(labels)) - starts[labels[by_class]]
    return order[rank < smallest]


@torch.no_grad()
def _predict(selector: AttentionSelector, observations: torch.Tensor) -> torch.Tensor:
    """argmax-logit node of each row, int64 [M]."""
    return torch.cat([selector.logits(chunk).argmax(dim=-1) for chunk in observations.split(_EVAL_CHUNK)])


def _accuracy(selector: AttentionSelector, observations: torch.Tensor, labels: torch.Tensor) -> float:
    """Fraction of rows whose predicted node equals the label."""
    return float((_predict(selector, observations) == labels).double().mean())
