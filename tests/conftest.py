"""Shared test fixtures."""

from __future__ import annotations

import pytest
import torch


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
    """A heavy test is a slow one too. The default options' ``-m 'not heavy'`` gives way to the inner loop's own
    ``-m "not slow"`` (the last -m wins), which would otherwise run the minutes of the heavy tests."""
    for item in items:
        if item.get_closest_marker("heavy") is not None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def single_thread():
    """Small networks are latency-bound: run them on one intra-op thread (no barrier cost on a busy machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
