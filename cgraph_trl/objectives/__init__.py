"""Losses: stacked SAC (and discrete SAC for categorical Evaluators) with neighbour bootstrapping, and the supervised
Selector."""

from __future__ import annotations

from cgraph_trl.objectives.capture import CudaGraphUpdater
from cgraph_trl.objectives.sac import StackedCategoricalSACLoss, StackedSACLoss, StackedSACUpdater, soft_update
from cgraph_trl.objectives.selector import SelectorLoss, SelectorReport, train_selector

__all__ = [
    "CudaGraphUpdater",
    "SelectorLoss",
    "SelectorReport",
    "StackedCategoricalSACLoss",
    "StackedSACLoss",
    "StackedSACUpdater",
    "soft_update",
    "train_selector",
]
