"""Selectors: attention logits and outputs, the CartStemContact geometric rule, rule-based selectors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.selector import (
    AttentionSelector,
    BlockSelector,
    ContactLabelSelector,
    RuleSelector,
    cart_stem_contact_rule,
)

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


def _obs(x_cart: float, x_left: float = -5.0, x_right: float = 5.0) -> list[float]:
    return [x_cart, x_cart, x_left, x_right, 2.0, 1.0, 2.0, 0.0]


def test_cart_stem_contact_rule_known_answers():
    """Node 0 iff x_cart <= x_left + 2 sqrt(2), node 2 iff x_cart >= x_right - 2 sqrt(2) (non-strict), else 1."""
    half = 0.5 * math.sqrt(4.0**2 + 4.0**2)
    obs = torch.tensor(
        [_obs(-5.0 + half), _obs(-5.0 + half + 1e-3), _obs(0.0), _obs(5.0 - half - 1e-3), _obs(5.0 - half),
         _obs(-7.0), _obs(7.0), _obs(-1.5, x_left=-4.0, x_right=4.0)],
        dtype=torch.float64,
    )
    assert cart_stem_contact_rule(obs).tolist() == [0, 1, 1, 1, 2, 0, 2, 0]
    assert cart_stem_contact_rule(obs[None]).shape == (1, 8)


def test_rule_and_contact_selectors_write_one_hot():
    """RuleSelector applies its function; ContactLabelSelector copies the contact label; probs are one-hot."""
    td = TensorDict({"observation": torch.tensor([_obs(-4.0), _obs(0.0), _obs(4.0)]),
                     "contact": torch.tensor([2, 1, 0])}, [3])
    out = RuleSelector(cart_stem_contact_rule, in_keys=["observation"], num_nodes=3)(td.clone())
    assert out["node"].tolist() == [0, 1, 2] and torch.equal(out["node_probs"], torch.eye(3))
    out = ContactLabelSelector()(td.clone())
    assert out["node"].tolist() == [2, 1, 0] and torch.equal(out["node_probs"], torch.eye(3).flip(0))


def test_block_selector_offsets_each_block_into_its_runs_nodes():
    """Two runs of the three-node rule: envs 0-1 keep nodes 0-2, envs 2-3 get 3-5; a flattened [N, T] batch is
    labelled by its environment's block; probabilities are one-hot over all six nodes."""
    rule = RuleSelector(cart_stem_contact_rule, in_keys=["observation"], num_nodes=3)
    selector = BlockSelector(rule, groups=2)
    obs = torch.tensor([[-4.0, -4.0, -5.0, 5.0, 2.0, 1.0, 2.0, 0.0],   # at the left obstacle: node 0
                        [0.0, 0.0, -5.0, 5.0, 2.0, 1.0, 2.0, 0.0]])   # free: node 1
    td = selector(TensorDict({"observation": obs.repeat(2, 1)}, [4]))
    assert td["node"].tolist() == [0, 1, 3, 4] and selector.num_nodes == 6
    assert torch.equal(td["node_probs"], torch.nn.functional.one_hot(td["node"], 6).float())
    steps = TensorDict({"observation": obs[:, None].expand(2, 5, 8).repeat(2, 1, 1)}, [4, 5])
    flat = selector(steps.reshape(-1))
    assert flat["node"].view(4, 5).tolist() == [[0] * 5, [1] * 5, [3] * 5, [4] * 5]
    with pytest.raises(ValueError, match="a batch of 3 environments does not split into 2 runs"):
        selector(TensorDict({"observation": obs[:1].repeat(3, 1)}, [3]))
