"""Per-node MLPs with stacked parameters: K independent networks evaluated in one batched matmul per layer.

One network per node (or per node and critic) would cost a Python loop over nodes in every forward and loss; with
stacked weights [K, in, out] every layer is one ``torch.baddbmm`` whatever K is, and the K networks stay independent
(no parameter is shared between stacks, so the gradient of a sum of per-stack losses is each stack's own gradient).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["StackedMLP", "gather_stacks"]


class StackedMLP(nn.Module):
    """K independent MLPs Linear(in, h) - act - [Linear(h, h) - act] * (depth - 1) - Linear(h, out).

    Layer l holds ``weights[l]`` of shape [K, in_l, out_l] and ``biases[l]`` of shape [K, 1, out_l]. Each stack is
    initialised like ``nn.Linear``'s default: weight and bias uniform in +-1/sqrt(in_l).

    Args:
        num_stacks: K, the number of independent networks.
        in_features: Input width.
        out_features: Output width.
        num_cells: Hidden width h.
        depth: Number of hidden layers (3 in the authors' code: Linear-ReLU x 3, then the output Linear).
        activation: Hidden activation class, instantiated once.
        input_scale: Fixed multipliers of the first ``len(input_scale)`` input entries (the rest are kept), applied
            before the first layer; not trained and not in the state dict (docs/method.md#decision-7-observation-scale).
        layer_norm: Normalise every hidden layer's pre-activations over its features (zero mean, unit variance, no
            learned scale or shift, so the state dict is the same) before the activation
            (docs/method.md#decision-14-critic-layer-normalisation).

    Example:
        >>> mlp = StackedMLP(3, 8, 2, num_cells=16)
        >>> mlp(torch.randn(3, 5, 8)).shape  # each stack on its own batch
        torch.Size([3, 5, 2])
        >>> mlp(torch.randn(5, 8)).shape  # every stack on the same batch
        torch.Size([3, 5, 2])
    """

    def __init__(
        self,
        num_stacks: int,
        in_features: int,
        out_features: int,
        *,
        num_cells: int = 512,
        depth: int = 3,
        activation: type[nn.Module] = nn.ReLU,
        input_scale: Sequence[float] | None = None,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("num_stacks", num_stacks), ("in_features", in_features), ("out_features", out_features),
                            ("num_cells", num_cells)):
            if value < 1:
                raise ValueError(f"StackedMLP: {name} must be >= 1, got {value}.")
        if depth < 0:
            raise ValueError(f"StackedMLP: depth must be >= 0, got {depth}.")
        self.num_stacks = num_stacks
        self.in_features = in_features
        self.out_features = out_features
        widths = [in_features] + [num_cells] * depth + [out_features]
        shapes = zip(widths[:-1], widths[1:], strict=True)
        self.weights = nn.ParameterList([nn.Parameter(torch.empty(num_stacks, a, b)) for a, b in shapes])
        self.biases = nn.ParameterList([nn.Parameter(torch.empty(num_stacks, 1, fan_out)) for fan_out in widths[1:]])
        self.activation = activation()
        self.layer_norm = layer_norm
        self.input_scale: torch.Tensor | None
        if input_scale is None:
            self.input_scale = None
        else:
            scale = torch.as_tensor(input_scale, dtype=torch.get_default_dtype()).flatten()
            if scale.numel() > in_features or not bool(torch.isfinite(scale).all()) or bool((scale == 0).any()):
                raise ValueError(f"StackedMLP: input_scale must hold at most in_features={in_features} finite, "
                                 f"non-zero values, got {scale.tolist()}.")
            padded = torch.ones(in_features)
            padded[: scale.numel()] = scale
            self.register_buffer("input_scale", padded, persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Draw every stack's weights like ``nn.Linear.reset_parameters`` (uniform in +-1/sqrt(fan_in))."""
        with torch.no_grad():
            for weight, bias in zip(self.weights, self.biases, strict=True):
                bound = 1.0 / math.sqrt(weight.shape[1])
                weight.uniform_(-bound, bound)
                bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Evaluate the K networks.

        Args:
            x: Either [K, B, in_features] (stack k on its own batch x[k]) or [B, in_features] (every stack on the
                same batch, without copying it).

        Returns:
            Outputs of shape [K, B, out_features].
        """
        if x.dim() == 2:
            x = x.expand(self.num_stacks, *x.shape)
        elif x.dim() != 3 or x.shape[0] != self.num_stacks:
            raise ValueError(
                f"StackedMLP expects input [{self.num_stacks}, B, {self.in_features}] or [B, {self.in_features}], "
                f"got {tuple(x.shape)}."
            )
        if x.shape[-1] != self.in_features:
            raise ValueError(f"StackedMLP expects {self.in_features} input features, got {x.shape[-1]}.")
        if self.input_scale is not None:
            x = x * self.input_scale
        last = len(self.weights) - 1
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if layer != last:
                x = self.activation(nn.functional.layer_norm(x, x.shape[-1:]) if self.layer_norm else x)
        return x

    @classmethod
    def from_modules(cls, mlps: Sequence[nn.Sequential], *, activation: type[nn.Module] = nn.ReLU) -> StackedMLP:
        """Stack K MLPs of identical architecture (``nn.Linear`` layers separated by activations), copying weights.

        Used to check the stacked computation against separate networks and to start from existing ones (e.g.
        torchrl's ``MLP``).

        Args:
            mlps: K sequential networks whose ``nn.Linear`` layers have the same shapes.
            activation: The hidden activation the networks use.

        Returns:
            A StackedMLP whose stack k computes ``mlps[k]``.
        """
        layers = [[m for m in mlp.modules() if isinstance(m, nn.Linear)] for mlp in mlps]
        if not layers or not layers[0]:
            raise ValueError("from_modules needs at least one network with nn.Linear layers.")
        shapes = [[tuple(linear.weight.shape) for linear in linears] for linears in layers]
        if any(shape != shapes[0] for shape in shapes):
            raise ValueError(f"from_modules: networks differ in layer shapes: {shapes}.")
        first = layers[0]
        hidden = {linear.out_features for linear in first[:-1]}
        if len(hidden) > 1 or any(linear.in_features != first[i].out_features for i, linear in enumerate(first[1:])):
            raise ValueError(f"from_modules: hidden layers must share one width, got {shapes[0]}.")
        stacked = cls(
            len(mlps),
            first[0].in_features,
            first[-1].out_features,
            num_cells=hidden.pop() if hidden else 1,
            depth=len(first) - 1,
            activation=activation,
        )
        with torch.no_grad():
            for layer, (weight, bias) in enumerate(zip(stacked.weights, stacked.biases, strict=True)):
                weight.copy_(torch.stack([linears[layer].weight.T for linears in layers]))
                bias.copy_(torch.stack([linears[layer].bias[None] for linears in layers]))
        return stacked


def gather_stacks(values: torch.Tensor, stack_index: torch.Tensor) -> torch.Tensor:
    """Pick each sample's own stack from an all-stacks evaluation.

    Args:
        values: Outputs of every stack on every sample, shape [K, *S, *F] (e.g. ``StackedMLP`` on a flat batch).
        stack_index: The stack of each sample, int64 in [0, K), shape [*S].

    Returns:
        ``values[stack_index[s], s]`` for every sample s, shape [*S, *F].
    """
    if values.shape[1 : 1 + stack_index.dim()] != stack_index.shape:
        raise ValueError(
            f"gather_stacks: index shape {tuple(stack_index.shape)} does not match values {tuple(values.shape)}."
        )
    trailing = values.dim() - 1 - stack_index.dim()
    index = stack_index.reshape(1, *stack_index.shape, *([1] * trailing)).expand(1, *values.shape[1:])
    return values.gather(0, index).squeeze(0)
