"""The networks the verifier reasons about: affine layers with ReLU between them, in float64.

``Network(weights, biases)`` computes ``W_L relu(... relu(W_1 x + b_1) ...) + b_L``: a ReLU after every
layer but the last. Input normalisation and other affine pre-processing are folded into the first layer
by the ONNX loader, so this is the whole model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Network:
    """A feed-forward ReLU network; ``weights[i]`` has shape (out, in), ``biases[i]`` shape (out,)."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        weights = tuple(np.array(w, dtype=np.float64) for w in self.weights)
        biases = tuple(np.array(b, dtype=np.float64).reshape(-1) for b in self.biases)
        if not weights or len(weights) != len(biases):
            raise ValueError("network: need one bias per weight matrix and at least one layer")
        for i, (w, b) in enumerate(zip(weights, biases)):
            if w.ndim != 2 or w.shape[0] != b.shape[0]:
                raise ValueError(f"network: layer {i} has weight shape {w.shape} and bias shape {b.shape}")
            if i and w.shape[1] != weights[i - 1].shape[0]:
                raise ValueError(
                    f"network: layer {i} takes {w.shape[1]} inputs, layer {i - 1} gives {weights[i - 1].shape[0]}"
                )
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise ValueError(f"network: layer {i} has non-finite parameters")
            w.setflags(write=False)
            b.setflags(write=False)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "biases", biases)

    @property
    def input_size(self) -> int:
        return self.weights[0].shape[1]

    @property
    def output_size(self) -> int:
        return self.weights[-1].shape[0]

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        return (self.input_size, *(w.shape[0] for w in self.weights))

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Outputs for a batch ``x`` of shape (..., input_size), in float64."""
        h = np.asarray(x, dtype=np.float64)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < last:
                h = np.maximum(h, 0.0)
        return h

    def to_torch(self, dtype: torch.dtype = torch.float64) -> torch.nn.Sequential:
        """The same function as a ``torch.nn.Sequential`` of Linear and ReLU modules."""
        layers: list[torch.nn.Module] = []
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            lin = torch.nn.Linear(w.shape[1], w.shape[0], dtype=dtype)
            with torch.no_grad():
                lin.weight.copy_(torch.tensor(w))
                lin.bias.copy_(torch.tensor(b))
            layers.append(lin)
            if i < len(self.weights) - 1:
                layers.append(torch.nn.ReLU())
        return torch.nn.Sequential(*layers).requires_grad_(False)

    @classmethod
    def from_torch(cls, module: torch.nn.Module) -> Network:
        """Extract a network from a module made of ``nn.Linear`` and ``nn.ReLU`` layers, alternating."""
        linears = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
        return cls.from_layers([(lin.weight.detach().double().cpu().numpy(),
                                 lin.bias.detach().double().cpu().numpy()) for lin in linears])

    @classmethod
    def from_layers(cls, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> Network:
        return cls(tuple(w for w, _ in layers), tuple(b for _, b in layers))


def random_network(sizes: Sequence[int], seed: int = 0, scale: float = 1.0) -> Network:
    """A random ReLU network with He-style initialisation; used by tests and benchmarks."""
    rng = np.random.default_rng(seed)
    weights, biases = [], []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        weights.append(rng.normal(0.0, scale * np.sqrt(2.0 / n_in), size=(n_out, n_in)))
        biases.append(rng.normal(0.0, 0.1 * scale, size=n_out))
    return Network(tuple(weights), tuple(biases))
