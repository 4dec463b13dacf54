"""Torch networks used in training and their frozen NumPy copies used for prediction."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch
from threadpoolctl import ThreadpoolController
from torch import nn

from moe.scaling import Standardizer

#: Negative slope of the hidden-layer LeakyReLU (paper / authors' code).
LEAKY_SLOPE = 0.2

#: NumPy prediction of a batch runs in row blocks of this size on one BLAS thread: a block's
#: activations stay in cache, and a multithreaded BLAS on blocks this small, or on a busy
#: machine, is slower than one thread (up to 100x when other processes hold the cores).
CHUNK_ROWS = 64


@functools.cache
def _blas() -> ThreadpoolController:
    """The BLAS libraries NumPy uses (found once; selecting them costs microseconds later)."""
    return ThreadpoolController().select(user_api="blas")


class MLP(nn.Module):
    """Fully connected net ``sizes[0] -> ... -> sizes[-1]``; LeakyReLU(0.2) after hidden layers.

    The forward pass calls the functional ops directly rather than one submodule per layer,
    which cuts the per-step overhead of these small networks on CPU.

    Args:
        sizes: Layer sizes ``(n_in, *hidden, n_out)``.
    """

    def __init__(self, sizes: Sequence[int]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            nn.Linear(n_in, n_out) for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(n, sizes[0])`` to ``(n, sizes[-1])``."""
        *hidden, last = self.layers
        for layer in hidden:
            x = nn.functional.leaky_relu(
                nn.functional.linear(x, layer.weight, layer.bias), LEAKY_SLOPE
            )
        return nn.functional.linear(x, last.weight, last.bias)


class ScaledMLP(nn.Module):
    """An MLP between standardised spaces, exposed as a map from raw inputs to raw outputs.

    Individual training fits ``self.net`` directly on pre-standardised tensors; coupled training
    calls ``forward`` on raw inputs so experts with different scalers can be blended.

    Args:
        sizes: Layer sizes ``(n_features, *hidden, n_outputs)``.
        in_scaler: Input standardiser (fitted on the data this network learns from).
        out_scaler: Output standardiser, or ``None`` for a classifier (outputs are logits).
    """

    def __init__(
        self, sizes: Sequence[int], in_scaler: Standardizer, out_scaler: Standardizer | None
    ) -> None:
        super().__init__()
        self.sizes = tuple(int(s) for s in sizes)
        self.in_scaler = in_scaler
        self.out_scaler = out_scaler
        self.net = MLP(self.sizes)
        self.register_buffer("in_mean", torch.as_tensor(in_scaler.mean, dtype=torch.float32))
        self.register_buffer("in_scale", torch.as_tensor(in_scaler.scale, dtype=torch.float32))
        if out_scaler is not None:
            self.register_buffer("out_mean", torch.as_tensor(out_scaler.mean, dtype=torch.float32))
            self.register_buffer(
                "out_scale", torch.as_tensor(out_scaler.scale, dtype=torch.float32)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map raw inputs ``(n, n_features)`` to raw outputs or logits ``(n, sizes[-1])``."""
        y = self.net((x - self.in_mean) / self.in_scale)
        if self.out_scaler is None:
            return y
        return y * self.out_scale + self.out_mean


class Mixture(nn.Module):
    """Gate plus experts trained through the blended output (coupled training and retraining).

    Args:
        gate: Classifier producing logits ``(n, n_experts)``.
        experts: Regressors producing raw outputs ``(n, n_outputs)``.
        target_scaler: Standardiser of the whole output set; the loss is taken in its space.
        eps: Softmax temperature: weights are ``softmax(logits / eps)``.
        hard: Use the one-hot argmax of the logits as weights and freeze the gate (no gradient
            flows through an argmax), i.e. the paper's "argmax" retraining.
    """

    def __init__(
        self,
        gate: ScaledMLP,
        experts: Sequence[ScaledMLP],
        target_scaler: Standardizer,
        *,
        eps: float = 1.0,
        hard: bool = False,
    ) -> None:
        super().__init__()
        self.gate = gate
        self.experts = nn.ModuleList(experts)
        self.target_scaler = target_scaler
        self.eps = eps
        self.hard = hard
        gate.requires_grad_(not hard)
        self.register_buffer("t_mean", torch.as_tensor(target_scaler.mean, dtype=torch.float32))
        self.register_buffer("t_scale", torch.as_tensor(target_scaler.scale, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Blend the experts for raw inputs ``(n, n_features)``; returns standardised ``(n, m)``."""
        logits = self.gate(x)
        if self.hard:
            weights = nn.functional.one_hot(logits.argmax(dim=1), len(self.experts))
            weights = weights.to(x.dtype)
        else:
            weights = torch.softmax(logits / self.eps, dim=1)
        outputs = torch.stack([expert(x) for expert in self.experts], dim=1)  # (n, k, m)
        blended = (weights.unsqueeze(-1) * outputs).sum(dim=1)
        return (blended - self.t_mean) / self.t_scale


class FrozenMLP:
    """Float64 NumPy copy of a :class:`ScaledMLP` for fast, torch-free prediction.

    The input and output standardisation is folded into the first and last affine layers, so a
    query costs one matmul, one bias add and one LeakyReLU per layer.

    Args:
        module: The trained network.
    """

    def __init__(self, module: ScaledMLP) -> None:
        linears = list(module.net.layers)
        weights = [lin.weight.detach().double().numpy().T.copy() for lin in linears]  # (in, out)
        biases = [lin.bias.detach().double().numpy().copy() for lin in linears]
        mean, scale = module.in_scaler.mean, module.in_scaler.scale
        # ((x - mean) / scale) @ W + b  ==  x @ (W / scale[:, None]) + (b - (mean / scale) @ W)
        biases[0] = biases[0] - (mean / scale) @ weights[0]
        weights[0] = weights[0] / scale[:, None]
        if module.out_scaler is not None:
            # (h @ W + b) * s + m  ==  h @ (W * s) + (b * s + m)
            out_mean, out_scale = module.out_scaler.mean, module.out_scaler.scale
            weights[-1] = weights[-1] * out_scale
            biases[-1] = biases[-1] * out_scale + out_mean
        self.layers = list(zip(weights, biases, strict=True))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Evaluate on ``x`` of shape ``(n, n_features)``; returns ``(n, n_outputs)`` float64."""
        if len(x) <= CHUNK_ROWS:
            return self._forward(x)
        out = np.empty((len(x), self.layers[-1][0].shape[1]))
        with _blas().limit(limits=1):
            for start in range(0, len(x), CHUNK_ROWS):
                out[start : start + CHUNK_ROWS] = self._forward(x[start : start + CHUNK_ROWS])
        return out

    def _forward(self, x: np.ndarray) -> np.ndarray:
        *hidden, (w_out, b_out) = self.layers
        for w, b in hidden:
            x = x @ w
            x += b
            np.maximum(x, LEAKY_SLOPE * x, out=x)  # LeakyReLU for a slope in (0, 1)
        out = x @ w_out
        out += b_out
        return out
