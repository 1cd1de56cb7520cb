"""The networks the verifier reasons about: affine layers with an activation between them, in float64.

``Network(weights, biases, activations)`` computes ``W_L act_{L-1}(... act_1(W_1 x + b_1) ...) + b_L``: an
element-wise activation after every layer but the last, ``activations[i]`` after layer ``i``, one of
``ACTIVATIONS``. Without ``activations`` every one is a ReLU. Input normalisation and other affine
pre-processing are folded into the first layer by the ONNX loader, so this is the whole model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

ACTIVATIONS = ("relu", "tanh", "sigmoid")

_NUMPY: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda h: np.maximum(h, 0.0),
    "tanh": np.tanh,
    "sigmoid": lambda h: 0.5 * (1.0 + np.tanh(0.5 * h)),  # = 1 / (1 + exp(-h)), without overflow
}
_TORCH: dict[str, type[torch.nn.Module]] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "sigmoid": torch.nn.Sigmoid}
_PASSIVE = (torch.nn.Identity, torch.nn.Flatten, torch.nn.Dropout)  # identities on a batch of vectors (eval mode)
FORWARD_ROWS = 32_768  # rows per pass of ``forward``: measured 2x faster than one pass over 670,000 rows


@dataclass(frozen=True)
class Network:
    """A feed-forward network; ``weights[i]`` has shape (out, in), ``biases[i]`` shape (out,).

    ``activations`` has one name per hidden layer (``len(weights) - 1``); left empty it means all ReLU, so
    ``Network(weights, biases)`` is the ReLU network it always was.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...] = ()
    execution_error: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None
    """How far the model's own floating-point execution (as onnxruntime runs the ONNX graph it came from) can be from
    this network in exact arithmetic, per layer: ``(E_k, e_k)`` with ``|computed z_k - (W_k a + b_k)| <= E_k |a| +
    e_k`` for the computed inputs ``a`` of the layer (``onnx_io`` derives them from the graph's operations and
    precision; None for a network that did not come from a graph)."""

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
        activations = tuple(self.activations) or ("relu",) * (len(weights) - 1)
        if len(activations) != len(weights) - 1:
            raise ValueError(f"network: {len(activations)} activations for {len(weights) - 1} hidden layers")
        unknown = sorted(set(activations) - set(ACTIVATIONS))
        if unknown:
            raise ValueError(f"network: unknown activation {unknown[0]!r}; expected one of {', '.join(ACTIVATIONS)}")
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "biases", biases)
        object.__setattr__(self, "activations", activations)
        if self.execution_error is not None:
            errors = tuple((np.asarray(m, dtype=np.float64), np.asarray(v, dtype=np.float64).reshape(-1))
                           for m, v in self.execution_error)
            if len(errors) != len(weights) or any(m.shape != w.shape or v.shape != (w.shape[0],) or
                                                  (m < 0).any() or (v < 0).any() for (m, v), w in
                                                  zip(errors, weights)):
                raise ValueError("network: execution_error needs one non-negative (matrix, vector) pair per layer, "
                                 "shaped as its weights and biases")
            object.__setattr__(self, "execution_error", errors)

    def float32_error(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """``execution_error``, or for a network that did not come from a graph that of the plain chain of float32
        Gemm and activation layers it would be exported as (``onnx_io.network_to_onnx``)."""
        if self.execution_error is not None:
            return self.execution_error
        from crop_verify import execution

        out, p = [], execution.FLOAT32
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            start = execution.exact(w.shape[1], w.shape[1]) if i == 0 else execution.activation_output(
                self.activations[i - 1], w.shape[1], p)
            out.append(execution.product(w, b, np.eye(w.shape[1]), np.zeros(w.shape[1]), *start, p))
        return tuple(out)

    @property
    def input_size(self) -> int:
        return self.weights[0].shape[1]

    @property
    def output_size(self) -> int:
        return self.weights[-1].shape[0]

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        return (self.input_size, *(w.shape[0] for w in self.weights))

    @property
    def is_relu(self) -> bool:
        """Every hidden activation is a ReLU (the network is piecewise linear)."""
        return all(a == "relu" for a in self.activations)

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Outputs for a batch ``x`` of shape (..., input_size), in float64."""
        h = np.asarray(x, dtype=np.float64)
        if h.ndim == 2 and len(h) > FORWARD_ROWS:
            return np.concatenate([self.forward(h[i:i + FORWARD_ROWS]) for i in range(0, len(h), FORWARD_ROWS)])
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < len(self.activations):
                h = _NUMPY[self.activations[i]](h)
        return h

    def to_torch(self, dtype: torch.dtype = torch.float64) -> torch.nn.Sequential:
        """The same function as a ``torch.nn.Sequential`` of Linear and activation modules."""
        layers: list[torch.nn.Module] = []
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            lin = torch.nn.Linear(w.shape[1], w.shape[0], dtype=dtype)
            with torch.no_grad():
                lin.weight.copy_(torch.tensor(w))
                lin.bias.copy_(torch.tensor(b))
            layers.append(lin)
            if i < len(self.activations):
                layers.append(_TORCH[self.activations[i]]())
        return torch.nn.Sequential(*layers).requires_grad_(False)

    @classmethod
    def from_torch(cls, module: torch.nn.Module) -> Network:
        """Extract a network from a module whose leaf modules, in order, are Linear, activation, ..., Linear.

        The activations are ``nn.ReLU``, ``nn.Tanh`` and ``nn.Sigmoid``; ``nn.Identity``, ``nn.Flatten`` and
        ``nn.Dropout`` are skipped. The order of registration is taken as the order of evaluation, so a module
        whose ``forward`` does something else must be checked by its caller (``onnx_io.export_onnx`` does).
        """
        layers: list[tuple[np.ndarray, np.ndarray]] = []
        activations: list[str] = []
        for name, m in module.named_modules():
            if isinstance(m, torch.nn.Linear):
                if len(layers) > len(activations):
                    raise ValueError(f"network: Linear {name!r} follows another Linear without an activation")
                w = m.weight.detach().double().cpu().numpy()
                b = np.zeros(w.shape[0]) if m.bias is None else m.bias.detach().double().cpu().numpy()
                layers.append((w, b))
            elif type(m) in _TORCH.values():
                kind = next(k for k, t in _TORCH.items() if type(m) is t)
                if len(layers) != len(activations) + 1:
                    raise ValueError(f"network: activation {name!r} ({type(m).__name__}) does not follow a Linear")
                activations.append(kind)
            elif isinstance(m, _PASSIVE) or next(m.children(), None) is not None:
                continue
            else:
                raise ValueError(f"network: unsupported module {name!r} ({type(m).__name__}); only Linear, ReLU, "
                                 "Tanh, Sigmoid, Identity, Flatten and Dropout")
        if not layers or len(activations) == len(layers):
            raise ValueError("network: the module must start and end with a Linear layer")
        return cls.from_layers(layers, activations)

    @classmethod
    def from_layers(cls, layers: Sequence[tuple[np.ndarray, np.ndarray]], activations: Sequence[str] = (),
                    execution_error: Sequence[tuple[np.ndarray, np.ndarray]] | None = None) -> Network:
        """A network from ``(weight, bias)`` pairs and the activations between them (default: all ReLU)."""
        return cls(tuple(w for w, _ in layers), tuple(b for _, b in layers), tuple(activations),
                   None if execution_error is None else tuple(execution_error))


def random_network(sizes: Sequence[int], seed: int = 0, scale: float = 1.0,
                   activations: Sequence[str] = ()) -> Network:
    """A random network with He-style initialisation (ReLU unless ``activations`` says otherwise); for tests."""
    rng = np.random.default_rng(seed)
    weights, biases = [], []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        weights.append(rng.normal(0.0, scale * np.sqrt(2.0 / n_in), size=(n_out, n_in)))
        biases.append(rng.normal(0.0, 0.1 * scale, size=n_out))
    return Network(tuple(weights), tuple(biases), tuple(activations))
