"""Data: transition routing into per-node buffers and the per-node replay buffers themselves."""

from __future__ import annotations

from cgraph_trl.data.buffers import NodeReplayBuffers
from cgraph_trl.data.router import (
    COUNTER_NAMES,
    OPTION_DISCOUNT_MODES,
    PENALTY_MODES,
    RoutedTransitions,
    TransitionRouter,
)

__all__ = [
    "COUNTER_NAMES",
    "OPTION_DISCOUNT_MODES",
    "PENALTY_MODES",
    "NodeReplayBuffers",
    "RoutedTransitions",
    "TransitionRouter",
]
