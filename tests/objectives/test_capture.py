"""CUDA-graph replay of the stacked SAC update (GPU only)."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from cgraph_trl.modules.sac import StackedTanhGaussianActor, StackedTwinQ
from cgraph_trl.objectives import CudaGraphUpdater, StackedSACLoss, StackedSACUpdater

pytestmark = pytest.mark.gpu
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def make_batch(k: int, b: int, device: str) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(k, b, 8),
            "action": torch.rand(k, b, 1) * 2 - 1,
            "reward": torch.randn(k, b, 1),
            ("next", "observation"): torch.randn(k, b, 8),
            ("next", "done"): torch.rand(k, b, 1) < 0.1,
            ("next", "node"): torch.randint(k, (k, b)),
        },
        [k, b],
    ).to(device)


@cuda
def test_capture_is_side_effect_free_and_replays_the_eager_update():
    """Capturing leaves the parameters untouched; a replay equals an eager update with the same RNG state."""
    torch.manual_seed(0)
    k, device = 3, "cuda:0"
    loss = StackedSACLoss(StackedTanhGaussianActor(k, 8, 1, num_cells=32), StackedTwinQ(k, 8, 1, num_cells=32),
                          neighbour_bootstrap=True).to(device)
    eager = StackedSACUpdater(copy.deepcopy(loss))
    captured_updater = StackedSACUpdater(loss)
    before = copy.deepcopy(loss.state_dict())
    captured = CudaGraphUpdater(captured_updater, make_batch(k, 16, device))
    for name, value in loss.state_dict().items():
        assert torch.equal(value, before[name]), name

    ready = torch.tensor([True, False, True], device=device)
    for _ in range(3):
        batch = make_batch(k, 16, device)
        state = torch.cuda.get_rng_state(device)
        eager_metrics = eager.update(batch, ready)
        torch.cuda.set_rng_state(state, device)
        replay_metrics = captured.update(batch, ready).clone()
        torch.testing.assert_close(replay_metrics["loss_qvalue"], eager_metrics["loss_qvalue"], rtol=1e-4, atol=1e-5)
    for (name, mine), theirs in zip(loss.state_dict().items(), eager.loss.state_dict().values(), strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-4, atol=1e-5, msg=name)
    assert torch.equal(loss.state_dict()["actor.net.weights.0"][1], before["actor.net.weights.0"][1])  # not ready
