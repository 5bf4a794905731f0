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


Norm = Literal["none", "layer", "batch-renorm"]
"""Normalisation inside a `StackedMLP`: `layer` is LayerNorm after every hidden layer's linear map,
before its activation; `batch-renorm` is batch renormalisation before every linear map, the input's
included (sb3-contrib's CrossQ critic)."""

NORMS: tuple[Norm, ...] = ("none", "layer", "batch-renorm")


class StackedLayerNorm(nn.Module):
    """LayerNorm over the last dimension, with an affine map of its own for each of `n` members."""

    def __init__(self, n: int, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, dim))
        self.bias = nn.Parameter(torch.zeros(n, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(n, B, dim)` normalised per row, then scaled and shifted per member."""
        x = nn.functional.layer_norm(x, x.shape[-1:])
        return torch.addcmul(self.bias, x, self.weight)


class StackedBatchRenorm(nn.Module):
    """Batch renormalisation (Ioffe 2017) of `n` members at once, statistics per member over the batch.

    Follows sb3-contrib's `BatchRenorm` (CrossQ's layer): in training mode it normalises with the
    batch's statistics for the first `warmup_steps` calls, then with the running ones corrected
    towards the batch's (r clipped to [1/3, 3], d to [-5, 5]), and moves the running statistics
    by `momentum`; in eval mode it uses the running statistics only.
    """

    running_mean: torch.Tensor
    running_var: torch.Tensor
    steps: torch.Tensor

    def __init__(
        self, n: int, dim: int, momentum: float = 0.01, eps: float = 1e-3, warmup_steps: int = 100_000
    ) -> None:
        super().__init__()
        self.register_buffer("running_mean", torch.zeros(n, 1, dim))
        self.register_buffer("running_var", torch.ones(n, 1, dim))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        self.scale = nn.Parameter(torch.ones(n, 1, dim))
        self.bias = nn.Parameter(torch.zeros(n, 1, dim))
        self.momentum, self.eps, self.warmup_steps = momentum, eps, warmup_steps
        self.r_max, self.d_max = 3.0, 5.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise `(n, B, dim)` over B."""
        running_mean, running_var = self.running_mean, self.running_var
        if self.training:
            mean, var = x.mean(1, keepdim=True), x.var(1, keepdim=True)
            if int(self.steps) > self.warmup_steps:
                running_std = (running_var + self.eps).sqrt()
                r = ((var + self.eps).sqrt() / running_std).detach().clamp(1 / self.r_max, self.r_max)
                d = ((mean - running_mean) / running_std).detach().clamp(-self.d_max, self.d_max)
                mean, var = mean - d * var.sqrt() / r, var / r.square()
            with torch.no_grad():
                running_mean.lerp_(x.mean(1, keepdim=True), self.momentum)
                running_var.lerp_(x.var(1, keepdim=True), self.momentum)
                self.steps += 1
        else:
            mean, var = running_mean, running_var
        return torch.addcmul(self.bias, (x - mean) * (var + self.eps).rsqrt(), self.scale)


def set_batch_statistics(module: nn.Module, x: torch.Tensor) -> None:
    """Set every `StackedBatchRenorm` in `module` to the statistics of `x`'s forward pass in
    training mode (each layer's running mean and variance become its batch's, not a blend with
    them), then put `module` back in eval mode."""
    layers = [m for m in module.modules() if isinstance(m, StackedBatchRenorm)]
    momenta = [layer.momentum for layer in layers]
    for layer in layers:
        layer.momentum = 1.0
    module.train()
    try:
        with torch.no_grad():
            module(x)
    finally:
        module.eval()
        for layer, momentum in zip(layers, momenta, strict=True):
            layer.momentum = momentum


class NormalisedMLP(nn.Module):
    """`n` stacked MLPs like `StackedMLP`'s, with a `norm` layer in each (see `Norm`), float32."""

    def __init__(
        self,
        n: int,
        in_dim: int,
        hidden: int,
        out_dim: int,
        n_hidden_layers: int,
        generator: torch.Generator,
        norm: Norm,
        init: Init = "orthogonal",
    ) -> None:
        super().__init__()
        if norm not in NORMS:
            raise ValueError(f"unknown norm {norm!r}: choose one of {', '.join(NORMS)}")
        self.layers = StackedMLP(n, in_dim, hidden, out_dim, n_hidden_layers, generator, init=init)
        dims = [in_dim] + [hidden] * n_hidden_layers
        norms: list[nn.Module]
        if norm == "layer":
            norms = [StackedLayerNorm(n, hidden) for _ in range(n_hidden_layers)]
        elif norm == "batch-renorm":
            norms = [StackedBatchRenorm(n, dim) for dim in dims]
        else:
            norms = []
        self.norms = nn.ModuleList(norms)
        self.norm = norm
        self.n = n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(n, B, in)` or shared `(B, in)` to `(n, B, out)`."""
        if x.dim() == 2:
            x = x.expand(self.n, *x.shape)
        weights, biases = self.layers.weights, self.layers.biases
        last = len(weights) - 1
        for i, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            if self.norm == "batch-renorm":
                x = self.norms[i](x)
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                if self.norm == "layer":
                    x = self.norms[i](x)
                x = x.relu()
        return x


class StackedSimba(nn.Module):
    """SimBa's network (Lee et al., ICLR 2025) for `n` members: a linear map into `hidden` units,
    `blocks` residual blocks `x + W2 relu(W1 LayerNorm(x))` with `4 * hidden` inner units, a final
    LayerNorm, and a linear map out. Weights start orthogonal (SimBa's reference uses orthogonal
    for the outer maps and He-normal inside the blocks)."""

    def __init__(
        self, n: int, in_dim: int, hidden: int, out_dim: int, blocks: int, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.embed = StackedMLP(n, in_dim, hidden, hidden, 0, generator, init="orthogonal")
        self.blocks = nn.ModuleList(
            StackedMLP(n, hidden, 4 * hidden, hidden, 1, generator, init="orthogonal") for _ in range(blocks)
        )
        self.block_norms = nn.ModuleList(StackedLayerNorm(n, hidden) for _ in range(blocks))
        self.out_norm = StackedLayerNorm(n, hidden)
        self.head = StackedMLP(n, hidden, hidden, out_dim, 0, generator, init="orthogonal")
        self.n = n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(n, B, in)` or shared `(B, in)` to `(n, B, out)`."""
        x = self.embed(x)
        for block, norm in zip(self.blocks, self.block_norms, strict=True):
            x = x + block(norm(x))
        return self.head(self.out_norm(x))


class RunningNorm(nn.Module):
    """Observations standardised by running statistics of every batch seen so far (SimBa's RSNorm).

    `update` merges a batch's mean and variance into the running ones exactly (Chan et al.'s
    parallel formula); `forward` applies them, so the same input maps the same way until the next
    update.
    """

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, dim: int, eps: float = 1e-8) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.eps = eps

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold a batch `(B, dim)` into the statistics."""
        n, total = x.shape[0], float(self.count)
        mean, var = x.mean(0), x.var(0, unbiased=False)
        merged = total + n
        delta = mean - self.mean
        self.var.copy_((self.var * total + var * n + delta.square() * total * n / merged) / merged)
        self.mean.add_(delta * (n / merged))
        self.count.fill_(merged)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`x` standardised (unchanged before the first update)."""
        return (x - self.mean) * (self.var + self.eps).rsqrt()
