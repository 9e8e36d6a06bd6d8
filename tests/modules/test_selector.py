"""Selectors: attention logits and outputs, rule and label selectors, stacked-run blocks."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.selector import AttentionSelector, BlockSelector, LabelSelector, RuleSelector

CART_STEM = [[0, 1], [0, 1, 2], [1, 2]]


def test_attention_matches_hand_computation():
    """logits = F(s) h^T / sqrt(d); node_probs = softmax(logits); node = argmax; shapes and dtypes."""
    torch.manual_seed(0)
    graph = ConfigurationGraph(CART_STEM, identifier_dim=8)
    selector = AttentionSelector(graph, 8, num_cells=16)
    obs = torch.randn(6, 8)
    out = selector(TensorDict({"observation": obs}, [6]))
    keys = selector.encoder(obs)
    logits = torch.stack([torch.stack([keys[n] @ graph.identifiers[i] / math.sqrt(8) for i in range(3)])
                          for n in range(6)])
    torch.testing.assert_close(selector.logits(obs), logits)
    torch.testing.assert_close(out["node_probs"], torch.softmax(logits, -1))
    assert out["node"].dtype == torch.int64 and out["node"].shape == (6,)
    assert torch.equal(out["node"], logits.argmax(-1))
    assert any(p is graph.identifiers for p in selector.parameters())


def _left_of(threshold: float):
    """A rule: node 0 where the first entry lies at or below ``threshold``, else node 1."""
    return lambda obs: torch.where(obs[..., 0] <= threshold, 0, 1)


def test_rule_and_label_selectors_write_one_hot():
    """RuleSelector applies its function; LabelSelector copies the env's label; probs are one-hot."""
    obs = torch.tensor([[-4.0], [0.0], [4.0]])
    td = TensorDict({"observation": obs, "contact": torch.tensor([2, 1, 0])}, [3])
    three = RuleSelector(lambda o: torch.bucketize(o[:, 0], torch.tensor([-1.0, 1.0])), in_keys=["observation"],
                         num_nodes=3)
    out = three(td.clone())
    assert out["node"].tolist() == [0, 1, 2] and torch.equal(out["node_probs"], torch.eye(3))
    out = LabelSelector("contact", num_nodes=3)(td.clone())
    assert out["node"].tolist() == [2, 1, 0] and torch.equal(out["node_probs"], torch.eye(3).flip(0))
    assert LabelSelector("contact", num_nodes=3).in_keys == ["contact"]


def test_block_selector_offsets_each_block_into_its_runs_nodes():
    """Two runs of a three-node rule: envs 0-1 keep nodes 0-2, envs 2-3 get 3-5; a flattened [N, T] batch is
    labelled by its environment's block; probabilities are one-hot over all six nodes."""
    rule = RuleSelector(_left_of(-2.0), in_keys=["observation"], num_nodes=3)
    selector = BlockSelector(rule, stack=2)
    obs = torch.tensor([[-4.0, -4.0, -5.0, 5.0, 2.0, 1.0, 2.0, 0.0],   # node 0
                        [0.0, 0.0, -5.0, 5.0, 2.0, 1.0, 2.0, 0.0]])   # node 1
    td = selector(TensorDict({"observation": obs.repeat(2, 1)}, [4]))
    assert td["node"].tolist() == [0, 1, 3, 4] and selector.num_nodes == 6
    assert torch.equal(td["node_probs"], torch.nn.functional.one_hot(td["node"], 6).float())
    steps = TensorDict({"observation": obs[:, None].expand(2, 5, 8).repeat(2, 1, 1)}, [4, 5])
    flat = selector(steps.reshape(-1))
    assert flat["node"].view(4, 5).tolist() == [[0] * 5, [1] * 5, [3] * 5, [4] * 5]
    with pytest.raises(ValueError, match="a batch of 3 environments does not split into 2 runs"):
        selector(TensorDict({"observation": obs[:1].repeat(3, 1)}, [3]))
