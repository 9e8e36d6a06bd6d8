"""SelectorLoss (cross-entropy on logits) and train_selector on CartStemContact geometric labels."""

from __future__ import annotations

import time

import pytest
import torch
from cgraph_envs.cart_stem_contact.mdp import config_rule
from torch.nn import functional as F

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.selector import AttentionSelector
from cgraph_trl.objectives.selector import SelectorLoss, train_selector

CART_STEM = [[0, 1], [0, 1, 2], [1, 2]]




def sample_observations(num: int, generator: torch.Generator) -> torch.Tensor:
    """CartStemContact-like observations [x_cart, x_tip, x_left, x_right, 2, 1, 2, x_goal] (cm)."""
    u = torch.rand(num, 4, generator=generator)
    x_left, x_right = -6 + 2 * u[:, 0], 4 + 2 * u[:, 1]
    x_cart = (x_left - 1) + (x_right - x_left + 2) * u[:, 2]
    x_goal = x_left + (x_right - x_left) * u[:, 3]
    sizes = torch.tensor([2.0, 1.0, 2.0]).expand(num, 3)
    return torch.cat([torch.stack([x_cart, x_cart, x_left, x_right], -1), sizes, x_goal[:, None]], -1)


def test_selector_loss_is_cross_entropy_on_logits():
    """The loss is -mean log softmax(logits)[label] (no double softmax)."""
    torch.manual_seed(0)
    selector = AttentionSelector(ConfigurationGraph(CART_STEM, identifier_dim=8), 8, num_cells=16)
    obs, labels = torch.randn(10, 8), torch.randint(3, (10,))
    logits = selector.logits(obs)
    expected = -torch.log_softmax(logits, -1)[torch.arange(10), labels].mean()
    torch.testing.assert_close(SelectorLoss(selector)(obs, labels), expected)
    assert not torch.allclose(expected, F.cross_entropy(torch.softmax(logits, -1), labels))


def test_train_selector_learns_geometric_rule(single_thread):
    """train_selector reaches >= 99% held-out accuracy on the paper's rule, with disjoint balanced splits."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    obs = sample_observations(30_000, gen)
    labels = config_rule(obs)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=16)
    selector = AttentionSelector(graph, 8, num_cells=64)
    identifiers_before = graph.identifiers.detach().clone()
    start = time.perf_counter()
    report = train_selector(selector, obs, labels, batch_size=256, lr=3e-3, max_epochs=30, target_accuracy=0.995,
                            seed=0)
    elapsed = time.perf_counter() - start
    print(f"selector: test {report.test_accuracy:.4f}, val {report.val_accuracy:.4f}, "
          f"per class {report.per_class_test_accuracy}, epochs {report.epochs}, sizes {report.sizes}, "
          f"{elapsed:.1f} s")
    assert report.test_accuracy >= 0.99 and min(report.per_class_test_accuracy) >= 0.98
    splits = [set(report.train_index.tolist()), set(report.val_index.tolist()), set(report.test_index.tolist())]
    assert not (splits[0] & splits[1]) and not (splits[0] & splits[2]) and not (splits[1] & splits[2])
    kept = torch.cat([report.train_index, report.val_index, report.test_index])
    smallest = int(torch.bincount(labels).min())
    assert torch.bincount(labels[kept]).tolist() == [smallest] * 3
    for split in (report.train_index, report.val_index, report.test_index):  # every split balanced, not just all
        counts = torch.bincount(labels[split], minlength=3).double()
        assert float((counts.max() - counts.min()) / counts.mean()) < 0.06, counts.tolist()
    assert report.sizes["test"] == round(0.2 * 3 * smallest)
    assert int(report.confusion_matrix.sum()) == report.sizes["test"]
    assert not torch.equal(graph.identifiers.detach(), identifiers_before)  # identifiers trained by the same loss
    predicted = selector.logits(obs[report.val_index]).argmax(-1)
    assert float((predicted == labels[report.val_index]).double().mean()) == pytest.approx(report.val_accuracy)


def test_train_selector_rejects_bad_data():
    """Labels outside the nodes, mismatched shapes or a missing class (with balancing) raise ValueError."""
    selector = AttentionSelector(ConfigurationGraph(CART_STEM, identifier_dim=4), 8, num_cells=8)
    obs = torch.randn(50, 8)
    with pytest.raises(ValueError, match="labels must be node indices"):
        train_selector(selector, obs, torch.full((50,), 3))
    with pytest.raises(ValueError, match="observations"):
        train_selector(selector, obs, torch.zeros(49, dtype=torch.int64))
    with pytest.raises(ValueError, match="balancing"):
        train_selector(selector, obs, torch.zeros(50, dtype=torch.int64))
