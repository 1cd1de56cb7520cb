"""How far a graph's floating-point execution can be from the network it computes in exact arithmetic.

The verifier's "float32" semantics (``registry.SEMANTICS``) verifies the model as onnxruntime runs it, not only the
real-valued network extracted from it (docs/verifier.md, "Which arithmetic"): a constructed Gemm with ``y1 = x +
1e-10`` proves ``y0 < y1`` in real arithmetic while float32 computes a tie at every input. Each operation of the
graph is charged its rounding, as a bound ``E @ |a| + e`` on the distance of the computed value from the exact one
(``a``: the layer's input, as computed), composed along the graph by one rule per operation (Higham, Accuracy and
Stability of Numerical Algorithms, ch. 3). The assumptions, which hold for onnxruntime's CPU kernels:

- every operation runs in the graph's precision (float32 for a float32 input), rounding to nearest;
- an inner product of ``n`` terms plus a bias, in any order and with or without fused multiply-adds, is within
  ``gamma_(n+2) (|W| |x| + |b|)`` of the exact value; an element-wise add, multiply or divide within one unit
  roundoff of the exact result;
- ReLU is exact; tanh and sigmoid are within ``TRANSCENDENTAL_ULPS`` units of roundoff of the exact value;
- values flushed to zero or rounded in the subnormal range lose at most ``tiny`` per operation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRANSCENDENTAL_ULPS = 4
"""Units of roundoff of a tanh or sigmoid value (onnxruntime's vectorised kernels are within 1-2)."""


@dataclass(frozen=True)
class Precision:
    """The arithmetic a graph runs in: unit roundoff and the absolute loss of one operation near zero."""

    name: str
    unit: float
    tiny: float

    def gamma(self, n: int) -> float:
        """Higham's ``gamma_n = n u / (1 - n u)``."""
        return n * self.unit / (1 - n * self.unit)


FLOAT32 = Precision("float32", 2.0 ** -24, 2.0 ** -126)
FLOAT64 = Precision("float64", 2.0 ** -53, 2.0 ** -1022)
FLOAT16 = Precision("float16", 2.0 ** -11, 2.0 ** -14)


def exact(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray]:
    """No error yet (the layer's input as the graph received or computed it)."""
    return np.zeros((n_out, n_in)), np.zeros(n_out)


def elementwise(A: np.ndarray, c: np.ndarray, E: np.ndarray, e: np.ndarray, p: Precision,
                ops: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The error after ``ops`` roundings of every element of the value ``A a + c``, which already carries ``(E, e)``:
    each rounding moves the computed value by at most ``u`` times its magnitude, ``<= |A| |a| + |c| + E |a| + e``."""
    g = p.gamma(ops)
    return E + g * (np.abs(A) + E), e + g * (np.abs(c) + e) + ops * p.tiny


def scaled(k: np.ndarray, E: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An error ``(E, e)`` carried through an exact element-wise multiplication by ``k``."""
    k = np.abs(k)
    return E * k[:, None], e * k


def product(W: np.ndarray, bias: np.ndarray | None, A: np.ndarray, c: np.ndarray, E: np.ndarray, e: np.ndarray,
            p: Precision, extra: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The error of ``W x + bias`` for ``x = A a + c`` computed with error ``(E, e)``: the input's error through
    ``|W|``, plus the inner products' rounding, ``gamma_(m+2+extra) |W| |x|`` and the bias's, with ``|x| <= |A| |a| +
    |c| + E |a| + e`` (``extra`` roundings for Gemm's alpha and beta)."""
    aw = np.abs(W)
    g = p.gamma(W.shape[1] + 2 + extra)
    b = np.zeros(W.shape[0]) if bias is None else np.abs(bias)
    return aw @ E + g * (aw @ (np.abs(A) + E)), aw @ e + g * (aw @ (np.abs(c) + e) + b) + (W.shape[1] + 2) * p.tiny


def activation_output(kind: str, n: int, p: Precision) -> tuple[np.ndarray, np.ndarray]:
    """The error of an activation's computed output relative to the exact activation of the computed input, as
    the next layer's starting error (per unit of its input; ReLU: none; tanh and sigmoid: a few ulps of values at
    most 1)."""
    if kind == "relu":
        return np.zeros((n, n)), np.zeros(n)
    return np.zeros((n, n)), np.full(n, TRANSCENDENTAL_ULPS * p.unit + p.tiny)


def layer_perturbation(E: np.ndarray, e: np.ndarray, magnitude: np.ndarray) -> np.ndarray:
    """The bound (n_k,) on a layer's computed pre-activations' distance from the exact function of its computed
    inputs, for inputs of at most ``magnitude`` (n_{k-1},) in absolute value."""
    return E @ magnitude + e
