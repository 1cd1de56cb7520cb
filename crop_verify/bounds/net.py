"""``BoundNet``: a network prepared for bounding, with a spec folded into its last layer, the input box mapped onto
the unit cube of its free dimensions, and the rounding margins of every layer (docs/verifier.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from crop_verify import execution
from crop_verify.bounds.activations import ACTIVATIONS
from crop_verify.bounds.rounding import DTYPE, UNIT, gamma
from crop_verify.network import Network

MAGNITUDE_SLACK = 2.0 ** -40
"""Relative slack on the activation magnitudes the margins are computed from: far above the float64 rounding of the
bounds they come from (a few units of 2^-53), so the magnitudes stay upper bounds."""


@dataclass(frozen=True)
class BoundNet:
    """A network over unit coordinates ``u`` in [0, 1]^d: ``x = x0 + P u`` folded into the first layer.

    ``free`` are the input dimensions that ``u`` spans (width > 0 and used by the first layer); the others are
    fixed at ``x0``. The last layer computes the spec rows ``spec @ y + offset``.

    Soundness in float64: ``root_lower``/``root_upper`` are sound bounds of every layer's pre-activations on the
    whole unit cube, and every bound on a sub-box is clipped to them, so the magnitudes entering any computation
    are known in advance. From them, ``interval_error[k]`` (n_k,) bounds the rounding of one interval pass of layer
    ``k`` (input and spec folds included), and ``crown_scale[k]`` (n_k,) weighs the magnitude of a CROWN
    back-substitution coefficient on hidden layer ``k`` into that bound's margin (``gamma`` times the sum);
    ``last_fold`` (m,) is the rounding of the spec fold. ``interval_clip`` holds the root bounds twice over, to
    clip the (lower | upper) halves of an interval pass in one operation.
    """

    weights: tuple[Tensor, ...]
    biases: tuple[Tensor, ...]
    activations: tuple[str, ...]
    abs_weights: tuple[Tensor, ...]
    interval_weights: tuple[Tensor, ...]
    interval_biases: tuple[Tensor, ...]
    free: np.ndarray
    x0: np.ndarray
    width: np.ndarray
    root_lower: tuple[Tensor, ...]
    root_upper: tuple[Tensor, ...]
    interval_error: tuple[Tensor, ...]
    crown_scale: tuple[Tensor, ...]
    interval_clip: tuple[tuple[Tensor, Tensor], ...]
    last_fold: Tensor
    gamma: float
    drift_matrix: tuple[Tensor | None, ...]
    drift_offset: tuple[Tensor | None, ...]
    """The float32 semantics' execution drift of layers 1..L as ``|a| @ drift_matrix[k].T + drift_offset[k]``
    for a box whose layer-``k`` inputs are at most ``|a|`` (``drift``); the last layer's carried through
    ``|spec|``. None for layer 0 (its drift, from the input box, is in ``interval_error[0]``) and in the float64
    semantics. Computed per box, from its own bounds: the root box's magnitudes on ACAS Xu reach 1e4 in the fifth
    layer, where the outputs are about 0.02."""

    @classmethod
    def from_network(cls, net: Network, lower: np.ndarray, upper: np.ndarray, spec: np.ndarray | None = None,
                     offset: np.ndarray | None = None, semantics: str = "float64") -> BoundNet:
        """Fold the box ``[lower, upper]`` (input space) and the spec rows ``spec @ y + offset`` into ``net``; with
        ``semantics="float32"`` every bound also covers the model's float32 execution (``Network.float32_error``)."""
        lower = np.asarray(lower, dtype=np.float64).reshape(-1)
        upper = np.asarray(upper, dtype=np.float64).reshape(-1)
        if lower.shape != upper.shape or lower.shape[0] != net.input_size or np.any(lower > upper):
            raise ValueError(f"box of {lower.shape[0]} inputs does not fit a network of {net.input_size} inputs")
        width = upper - lower
        free = np.flatnonzero((width > 0) & np.any(net.weights[0] != 0, axis=0))
        weights = [np.array(w) for w in net.weights]
        biases = [np.array(b) for b in net.biases]
        biases[0] = biases[0] + weights[0] @ lower
        weights[0] = weights[0][:, free] * width[free]
        layers = len(weights)
        g = gamma(2 * (max(max(w.shape) for w in weights) + len(free) + layers + (0 if spec is None else
                                                                                  net.output_size)) + 16)
        # the rounding of the box fold: |W0 (x0 + width u) + b0 - (W0' u + b0')| on the unit cube
        folds = [np.zeros(w.shape[0]) for w in weights]
        folds[0] = 2 * (2 * UNIT * np.abs(weights[0]).sum(1)
                        + g * (np.abs(net.biases[0]) + np.abs(net.weights[0]) @ np.abs(lower)))
        spec_abs = None
        if spec is not None:
            spec = np.asarray(spec, dtype=np.float64).reshape(-1, net.output_size)
            offset = np.zeros(spec.shape[0]) if offset is None else np.asarray(offset, dtype=np.float64).reshape(-1)
            if offset.shape[0] != spec.shape[0]:
                raise ValueError(f"{offset.shape[0]} offsets for {spec.shape[0]} spec rows")
            spec_abs = (np.abs(spec), np.abs(weights[-1]), np.abs(biases[-1]), np.abs(offset), folds[-1])
            biases[-1] = spec @ biases[-1] + offset
            weights[-1] = spec @ weights[-1]
        ws = tuple(torch.from_numpy(np.ascontiguousarray(w)) for w in weights)
        bs = tuple(torch.from_numpy(b) for b in biases)
        interval = tuple(torch.cat([torch.cat([w.clamp(min=0).T, w.clamp(max=0).T], 1),
                                    torch.cat([w.clamp(max=0).T, w.clamp(min=0).T], 1)]) for w in ws)
        drift = _drift(net, lower, upper, spec, semantics)
        base = dict(weights=ws, biases=bs, activations=net.activations, abs_weights=tuple(w.abs() for w in ws),
                    interval_weights=interval, free=free, x0=lower, width=width, gamma=g,
                    **_drift_terms(net, spec, semantics))

        def build(lo: list[Tensor], hi: list[Tensor]) -> BoundNet:
            errors, scales, last_fold = _margins(ws, bs, net.activations, lo, hi, folds, spec_abs, g, drift)
            return cls(**base, interval_biases=tuple(torch.cat([b - e, b + e]) for b, e in zip(bs, errors)),
                       root_lower=tuple(lo), root_upper=tuple(hi), interval_error=errors, crown_scale=scales,
                       interval_clip=tuple((torch.cat([a, a]), torch.cat([b, b])) for a, b in zip(lo, hi)),
                       last_fold=last_fold)

        # Margins from a sound interval pass on the root box; CROWN on the root tightens the root bounds, and the
        # margins are recomputed from the tighter magnitudes (every later bound is clipped to these root bounds).
        bnet = build(*_root_interval(ws, bs, net.activations, folds, spec_abs, g, drift))
        from crop_verify.bounds.linear import crown  # the rule tightens the net it is defined on

        if len(free):
            with torch.inference_mode():
                ones = torch.ones(1, len(free), dtype=DTYPE)
                root = crown(bnet, torch.zeros_like(ones), ones)
            # clones are ordinary tensors, which alpha-CROWN's autograd may use (inference tensors may not)
            bnet = build([*(p[0].clone() for p in root.pre_lower), root.lower[0].clone()],
                         [*(p[0].clone() for p in root.pre_upper), root.upper[0].clone()])
        return bnet

    @property
    def input_size(self) -> int:
        return self.weights[0].shape[1]

    @property
    def output_size(self) -> int:
        return self.weights[-1].shape[0]

    def to_input(self, u: np.ndarray) -> np.ndarray:
        """Input-space points (..., n) of unit coordinates ``u`` (..., d); fixed dimensions at ``x0``."""
        u = np.asarray(u, dtype=np.float64)
        x = np.broadcast_to(self.x0, (*u.shape[:-1], self.x0.shape[0])).copy()
        x[..., self.free] = self.x0[self.free] + self.width[self.free] * u
        return x

    @property
    def piecewise_linear(self) -> bool:
        """Whether every activation is a ReLU, so the network is affine on a box where every neuron is stable."""
        return all(ACTIVATIONS[a].piecewise_linear for a in self.activations)

    def forward(self, u: Tensor) -> Tensor:
        """Spec rows at unit points ``u`` (N, d): the plain float64 forward pass, for tests."""
        h = u
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = ACTIVATIONS[self.activations[i]].value(h)
        return h


def cast(value: Any, dtype: torch.dtype) -> Any:
    """``value`` with every floating-point tensor in it (through dataclasses such as ``BoundNet``, tuples and lists)
    in ``dtype``; the rest as is. A float32 copy is for alpha-CROWN's optimisation steps, which only choose slopes:
    every bound it reports is computed on the float64 network."""
    if isinstance(value, Tensor):
        return value.to(dtype) if value.is_floating_point() else value
    if isinstance(value, (tuple, list)):
        return type(value)(cast(v, dtype) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: cast(getattr(value, f.name), dtype)
                                             for f in dataclasses.fields(value) if f.init})
    return value


def _last_fold(spec_abs: tuple[np.ndarray, ...] | None, folds: list[np.ndarray], a_prev: np.ndarray,
               g: float) -> np.ndarray:
    """Fold error of the last layer: that of the spec ``S (W a + b) + o`` folded in, for activations of magnitude
    ``a_prev``, plus the box fold's error carried through ``S`` when the network has one layer."""
    if spec_abs is None:
        return folds[-1]
    s, w, b, o, fold = spec_abs
    return 2 * g * (s @ (w @ a_prev + b) + o) + s @ fold


Drift = Callable[[int, np.ndarray], np.ndarray] | None
"""Layer ``k``'s execution drift (its pre-activations' or, for the last layer, the spec rows') for inputs of the
given magnitudes; None in the float64 semantics."""


def drift(net: BoundNet, k: int, a_lo: Tensor, a_hi: Tensor) -> Tensor | float:
    """Layer ``k``'s execution drift (B, n_k) on boxes whose inputs to the layer lie in ``[a_lo, a_hi]`` (B, n_{k-1}):
    0 where there is none to add (layer 0, whose drift is in the margins, and the float64 semantics)."""
    matrix = net.drift_matrix[k]
    if matrix is None:
        return 0.0
    return torch.addmm(net.drift_offset[k], torch.maximum(a_lo.abs(), a_hi.abs()), matrix.T)


def _drift_terms(net: Network, spec: np.ndarray | None, semantics: str) -> dict[str, tuple[Tensor | None, ...]]:
    """``BoundNet``'s per-box drift of layers 1..L (``drift``) in the float32 semantics; Nones in the float64 one."""
    layers = len(net.weights)
    if semantics == "float64":
        return {"drift_matrix": (None,) * layers, "drift_offset": (None,) * layers}
    errors = net.float32_error()
    matrices, offsets = [None], [None]
    for k in range(1, layers):
        E, e = errors[k]
        if k == layers - 1 and spec is not None:
            E, e = np.abs(spec) @ E, np.abs(spec) @ e
        matrices.append(torch.from_numpy(np.ascontiguousarray(E)))
        offsets.append(torch.from_numpy(np.ascontiguousarray(e)))
    return {"drift_matrix": tuple(matrices), "drift_offset": tuple(offsets)}


def _drift(net: Network, lower: np.ndarray, upper: np.ndarray, spec: np.ndarray | None, semantics: str) -> Drift:
    """The float32 semantics' per-layer drift at the root box's magnitudes, for the root interval pass, and layer
    0's for the margins (``Network.float32_error`` at the layer's input magnitudes; the first layer's are the input
    box's, in input space; the last layer's drift is carried through ``|spec|``)."""
    if semantics == "float64":
        return None
    if semantics != "float32":
        raise ValueError(f"semantics must be float32 or float64, got {semantics!r}")
    errors, box = net.float32_error(), np.maximum(np.abs(lower), np.abs(upper))
    last = len(errors) - 1

    def drift(k: int, magnitude: np.ndarray) -> np.ndarray:
        moved = execution.layer_perturbation(*errors[k], box if k == 0 else magnitude)
        return np.abs(spec) @ moved if k == last and spec is not None else moved

    return drift


def _root_interval(ws: tuple[Tensor, ...], bs: tuple[Tensor, ...], activations: tuple[str, ...],
                   folds: list[np.ndarray], spec_abs: tuple[np.ndarray, ...] | None, g: float, drift: Drift
                   ) -> tuple[list[Tensor], list[Tensor]]:
    """Sound interval bounds of every layer on the whole unit cube, each layer widened by its rounding bound."""
    lo_in, hi_in = np.zeros(ws[0].shape[1]), np.ones(ws[0].shape[1])
    lows, highs = [], []
    for k, (w, b) in enumerate(zip(ws, bs)):
        w, b = w.numpy(), b.numpy()
        a = np.maximum(np.abs(lo_in), np.abs(hi_in))
        fold = _last_fold(spec_abs, folds, a, g) if k == len(ws) - 1 else folds[k]
        err = 4 * g * (np.abs(w) @ a + np.abs(b)) + fold + (0.0 if drift is None else drift(k, a))
        centre, radius = w @ ((lo_in + hi_in) / 2) + b, np.abs(w) @ ((hi_in - lo_in) / 2)
        lo, hi = centre - radius - err, centre + radius + err
        lows.append(torch.from_numpy(lo))
        highs.append(torch.from_numpy(hi))
        if k < len(ws) - 1:
            lo_in, hi_in = (t.numpy() for t in ACTIVATIONS[activations[k]].interval(lows[-1], highs[-1]))
    return lows, highs


def _margins(ws: tuple[Tensor, ...], bs: tuple[Tensor, ...], activations: tuple[str, ...], lo: list[Tensor],
             hi: list[Tensor], folds: list[np.ndarray], spec_abs: tuple[np.ndarray, ...] | None, g: float,
             drift: Drift) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...], Tensor]:
    """Per-layer rounding bounds from the root magnitudes (see ``BoundNet``): interval errors, CROWN scales and the
    spec-fold error of the last layer; the first layer's execution drift (the input box's) in its interval error
    and, divided by the ``8 g`` a CROWN margin weighs a scale with (``linear._margin``), in its scale. The other
    layers' drift is added per box (``drift``)."""
    errors, scales = [], []
    a_prev = torch.ones(ws[0].shape[1], dtype=DTYPE)
    last = len(ws) - 1
    for k, (w, b) in enumerate(zip(ws, bs)):
        terms = w.abs() @ a_prev + b.abs()
        shift = torch.from_numpy(drift(0, a_prev.numpy())) if drift is not None and k == 0 else 0.0
        fold = torch.from_numpy(_last_fold(spec_abs, folds, a_prev.numpy(), g) if k == last else folds[k])
        if k == last:
            fold = fold + shift
        errors.append(4 * g * terms + fold + (shift if k < last else 0.0))
        if k < last:
            act = ACTIVATIONS[activations[k]]
            scale = terms + 6 * torch.maximum(lo[k].abs(), hi[k].abs()) + fold + act.intercept_scale
            scales.append(scale + shift / (8 * g) if isinstance(shift, Tensor) else scale)
            a_lo, a_hi = act.interval(lo[k], hi[k])
            a_prev = torch.maximum(a_lo.abs(), a_hi.abs()) * (1 + MAGNITUDE_SLACK)
    return tuple(errors), tuple(scales), fold


