"""StackedMLP: equivalence with K separate MLPs, initialisation, and per-sample stack gathering."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from cgraph_trl.modules.stacked import StackedMLP, gather_stacks


def _mlp(in_features: int, out_features: int, hidden: int, depth: int) -> nn.Sequential:
    widths = [in_features] + [hidden] * depth
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(widths[-1], out_features))


def test_stacked_equals_separate_mlps():
    """Stack k of from_modules computes mlps[k] (1e-6), on per-stack and on shared batches."""
    torch.manual_seed(0)
    mlps = [_mlp(7, 3, 32, 3) for _ in range(4)]
    stacked = StackedMLP.from_modules(mlps)
    x = torch.randn(4, 10, 7)
    expected = torch.stack([mlp(x[k]) for k, mlp in enumerate(mlps)])
    torch.testing.assert_close(stacked(x), expected, atol=1e-6, rtol=0)
    shared = torch.randn(10, 7)
    expected = torch.stack([mlp(shared) for mlp in mlps])
    torch.testing.assert_close(stacked(shared), expected, atol=1e-6, rtol=0)


def test_init_matches_nn_linear_distribution():
    """Each layer's weights and biases are uniform in +-1/sqrt(fan_in) (nn.Linear's default), independent per stack."""
    torch.manual_seed(0)
    stacked = StackedMLP(3, 64, 10, num_cells=256, depth=2)
    assert [tuple(w.shape) for w in stacked.weights] == [(3, 64, 256), (3, 256, 256), (3, 256, 10)]
    assert [tuple(b.shape) for b in stacked.biases] == [(3, 1, 256), (3, 1, 256), (3, 1, 10)]
    for weight, bias in zip(stacked.weights, stacked.biases, strict=True):
        bound = 1.0 / math.sqrt(weight.shape[1])
        assert weight.abs().max() <= bound and bias.abs().max() <= bound
        # uniform(-b, b) has std b / sqrt(3) and fills the whole interval
        assert abs(weight.std().item() / (bound / math.sqrt(3)) - 1.0) < 0.03
        assert weight.abs().max() > 0.99 * bound
    assert not torch.equal(stacked.weights[1][0], stacked.weights[1][1])


def test_gather_stacks_picks_each_samples_stack():
    """gather_stacks(values, index)[s] = values[index[s], s], checked against a per-sample loop for flat and 2-D sample
    shapes, with and without feature dims; the values encode (stack, sample, feature) as 100 k + 10 a + b + f / 10,
    so a pick of the wrong stack, sample or feature shows as a wrong number."""
    values = torch.randn(3, 5, 2)
    index = torch.tensor([2, 0, 1, 1, 0])
    expected = torch.stack([values[index[s], s] for s in range(5)])
    assert torch.equal(gather_stacks(values, index), expected)
    stacks, rows, cols, features = 3, 2, 4, 3
    code = (100.0 * torch.arange(stacks).view(-1, 1, 1, 1) + 10.0 * torch.arange(rows).view(1, -1, 1, 1)
            + torch.arange(cols).view(1, 1, -1, 1) + 0.1 * torch.arange(features).view(1, 1, 1, -1))
    index = torch.tensor([[0, 2, 1, 2], [1, 1, 0, 0]])
    for values in (code, code[..., 0]):  # [K, 2, 4, 3] and [K, 2, 4]
        picked = gather_stacks(values, index)
        assert picked.shape == values.shape[1:]
        for a in range(rows):
            for b in range(cols):
                assert torch.equal(picked[a, b], values[index[a, b], a, b]), (a, b)
    picked = gather_stacks(code, index)
    torch.testing.assert_close(picked, 100.0 * index[..., None] + code[0], atol=1e-4, rtol=0)


def test_bad_input_shapes_raise():
    """A batch whose stack count or width does not match raises ValueError."""
    stacked = StackedMLP(2, 4, 1, num_cells=8)
    with pytest.raises(ValueError, match="expects input"):
        stacked(torch.randn(3, 5, 4))
    with pytest.raises(ValueError, match="input features"):
        stacked(torch.randn(5, 3))
    with pytest.raises(ValueError, match="does not match"):
        gather_stacks(torch.randn(2, 5, 1), torch.zeros(4, dtype=torch.int64))


def test_input_scale_multiplies_the_leading_inputs_and_stays_out_of_the_state_dict():
    """input_scale = (a, b) on 4 inputs: the network on x equals the unscaled one on (a x0, b x1, x2, x3); the scale is
    a fixed, unsaved buffer (an unscaled state dict loads), and zero or too many values are refused."""
    torch.manual_seed(0)
    scaled = StackedMLP(2, 4, 3, num_cells=8, depth=2, input_scale=(0.5, 1.0 / 180.0))
    plain = StackedMLP(2, 4, 3, num_cells=8, depth=2)
    plain.load_state_dict(scaled.state_dict())
    assert "input_scale" not in scaled.state_dict()
    x = torch.randn(2, 5, 4) * torch.tensor([1.0, 300.0, 1.0, 1.0])
    expected = plain(x * torch.tensor([0.5, 1.0 / 180.0, 1.0, 1.0]))
    torch.testing.assert_close(scaled(x), expected)
    assert not torch.allclose(plain(x), expected)
    with pytest.raises(ValueError, match="input_scale"):
        StackedMLP(2, 4, 3, num_cells=8, input_scale=(1.0, 0.0))
    with pytest.raises(ValueError, match="input_scale"):
        StackedMLP(2, 4, 3, num_cells=8, input_scale=(1.0,) * 5)


def test_layer_norm_normalises_hidden_layers_and_bounds_the_output():
    """layer_norm=True: stack k computes Linear - LayerNorm (no affine) - ReLU per hidden layer of the same weights
    (1e-5), the state dict is unchanged, and the output stays within the output layer's bound
    sum|w_last| sqrt(h) + |b_last| however large the input, where the plain network's grows with it."""
    torch.manual_seed(0)
    normed = StackedMLP(3, 5, 2, num_cells=16, depth=2, layer_norm=True)
    plain = StackedMLP(3, 5, 2, num_cells=16, depth=2)
    plain.load_state_dict(normed.state_dict())
    assert normed.state_dict().keys() == plain.state_dict().keys()
    x = torch.randn(3, 7, 5)
    for k in range(3):
        h = x[k]
        for layer in range(2):
            h = torch.relu(nn.functional.layer_norm(h @ normed.weights[layer][k] + normed.biases[layer][k], (16,)))
        torch.testing.assert_close(normed(x)[k], h @ normed.weights[2][k] + normed.biases[2][k], atol=1e-5, rtol=0)
    with torch.no_grad():
        bound = normed.weights[2].abs().sum(dim=1) * 16 ** 0.5 + normed.biases[2].abs().squeeze(1)  # [K, out]
        for scale in (1.0, 1e3, 1e6):
            assert bool((normed(x * scale).abs() <= bound[:, None, :] + 1e-4).all()), scale
        assert float(plain(x * 1e6).abs().max()) > 1e3 * float(bound.max())
