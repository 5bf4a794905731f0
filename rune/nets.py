"""Stacked MLPs: several same-shaped networks evaluated as one batched matrix product per layer."""

from __future__ import annotations

import itertools
import math
from typing import Literal

import torch
from torch import nn

Init = Literal["linear", "orthogonal"]
"""How weights start: `linear` is `nn.Linear`'s default (uniform in +-1/sqrt(fan_in), biases too);
`orthogonal` is pytorch_sac's `weight_init` (orthogonal weights of gain 1, zero biases)."""

INITS: tuple[Init, ...] = ("linear", "orthogonal")


def _orthogonal(rows: int, cols: int, generator: torch.Generator) -> torch.Tensor:
    """A (rows, cols) matrix with orthonormal rows or columns, as `nn.init.orthogonal_` draws it."""
    return nn.init.orthogonal_(torch.empty(rows, cols), generator=generator)


class StackedMLP(nn.Module):
    """`n` independent MLPs of one shape whose forward pass is one `baddbmm` per layer.

    Input is `(n, batch, in_dim)` (or `(batch, in_dim)`, shared by all members); output is
    `(n, batch, out_dim)`. Used for SAC's twin critics and the reward-model ensemble, where a loop
    over members would pay Python and dispatch overhead once per member per layer.
    """

    def __init__(
        self,
        n: int,
        in_dim: int,
        hidden: int,
        out_dim: int,
        n_hidden_layers: int,
        generator: torch.Generator,
        activation: str = "relu",
        init: Init = "linear",
        hidden_dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        if init not in INITS:
            raise ValueError(f"unknown init {init!r}: choose one of {', '.join(INITS)}")
        dims = [in_dim] + [hidden] * n_hidden_layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            if init == "orthogonal":
                weight = torch.stack([_orthogonal(fan_out, fan_in, generator).T for _ in range(n)])
                bias = torch.zeros(n, 1, fan_out)
            else:
                # nn.Linear's default init (kaiming-uniform with a=sqrt(5)), drawn from our generator.
                bound = 1.0 / math.sqrt(fan_in)
                weight = (torch.rand(n, fan_in, fan_out, generator=generator) * 2 - 1) * bound
                bias = (torch.rand(n, 1, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(weight.contiguous()))
            self.biases.append(nn.Parameter(bias))
        self.n = n
        self.activation = activation
        self.hidden_dtype = hidden_dtype

    def _act(self, x: torch.Tensor) -> torch.Tensor:
        # In place: the layer's fresh output is not needed by its own backward, only the activation's.
        if self.activation == "leaky_relu":
            return torch.nn.functional.leaky_relu_(x)
        return x.relu_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply every member: `(n, B, in)` or shared `(B, in)` to `(n, B, out)`, float32.

        With a `hidden_dtype` of bfloat16 every layer but the last multiplies in bfloat16 (weights
        stay float32, cast on the way; activations and their gradients are bfloat16), and the last
        layer takes its input back to float32, so outputs keep float32's resolution.
        """
        if x.dim() == 2:
            x = x.expand(self.n, *x.shape)  # a view: every member reads the same rows
        last = len(self.weights) - 1
        low = self.hidden_dtype != torch.float32
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if low and i < last:
                dtype = self.hidden_dtype
                x = torch.baddbmm(bias.to(dtype), x.to(dtype), weight.to(dtype))
            else:
                x = torch.baddbmm(bias, x.float(), weight)
            if i < last:
                x = self._act(x)
        return x
