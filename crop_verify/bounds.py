"""Bound rules: interval (IBP) and CROWN-style linear bounds on batches of boxes, and half-space volumes.

Everything here works on a ``BoundNet``: a ``Network`` with a spec matrix folded into its last layer and the
input box mapped onto the unit cube of its free dimensions, in float64 torch tensors. A batch of boxes is a pair
``lower, upper`` of shape (B, d) inside [0, 1]^d. Every bound returned is sound in floating point as it stands:
each layer's bounds carry a rounding margin derived from the magnitudes actually computed (docs/verifier.md gives
the argument), so callers compare them with 0 directly. The branch-and-bound driver lives in ``verify.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from crop_verify.network import Network

UNIT = 2.0 ** -53  # unit roundoff of float64
DTYPE = torch.float64


def gamma(n: int) -> float:
    """Higham's ``gamma_n = n u / (1 - n u)``: bounds the relative error of an n-term float64 inner product."""
    return n * UNIT / (1 - n * UNIT)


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

    @classmethod
    def from_network(cls, net: Network, lower: np.ndarray, upper: np.ndarray,
                     spec: np.ndarray | None = None, offset: np.ndarray | None = None) -> BoundNet:
        """Fold the box ``[lower, upper]`` (input space) and the spec rows ``spec @ y + offset`` into ``net``."""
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
        base = dict(weights=ws, biases=bs, activations=net.activations, abs_weights=tuple(w.abs() for w in ws),
                    interval_weights=interval, free=free, x0=lower, width=width, gamma=g)

        def build(lo: list[Tensor], hi: list[Tensor]) -> BoundNet:
            errors, scales, last_fold = _margins(ws, bs, net.activations, lo, hi, folds, spec_abs, g)
            return cls(**base, interval_biases=tuple(torch.cat([b - e, b + e]) for b, e in zip(bs, errors)),
                       root_lower=tuple(lo), root_upper=tuple(hi), interval_error=errors, crown_scale=scales,
                       interval_clip=tuple((torch.cat([a, a]), torch.cat([b, b])) for a, b in zip(lo, hi)),
                       last_fold=last_fold)

        # Margins from a sound interval pass on the root box; CROWN on the root tightens the root bounds, and the
        # margins are recomputed from the tighter magnitudes (every later bound is clipped to these root bounds).
        bnet = build(*_root_interval(ws, bs, net.activations, folds, spec_abs, g))
        if len(free):
            with torch.inference_mode():
                ones = torch.ones(1, len(free), dtype=DTYPE)
                root = crown(bnet, torch.zeros_like(ones), ones)
            bnet = build([*(p[0] for p in root.pre_lower), root.lower[0]],
                         [*(p[0] for p in root.pre_upper), root.upper[0]])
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
        return all(a == "relu" for a in self.activations)

    def forward(self, u: Tensor) -> Tensor:
        """Spec rows at unit points ``u`` (N, d): the plain float64 forward pass, for tests."""
        h = u
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = ACTIVATION[self.activations[i]](h)
        return h


def _last_fold(spec_abs: tuple[np.ndarray, ...] | None, folds: list[np.ndarray], a_prev: np.ndarray,
               g: float) -> np.ndarray:
    """Fold error of the last layer: that of the spec ``S (W a + b) + o`` folded in, for activations of magnitude
    ``a_prev``, plus the box fold's error carried through ``S`` when the network has one layer."""
    if spec_abs is None:
        return folds[-1]
    s, w, b, o, fold = spec_abs
    return 2 * g * (s @ (w @ a_prev + b) + o) + s @ fold


def _root_interval(ws: tuple[Tensor, ...], bs: tuple[Tensor, ...], activations: tuple[str, ...],
                   folds: list[np.ndarray], spec_abs: tuple[np.ndarray, ...] | None, g: float
                   ) -> tuple[list[Tensor], list[Tensor]]:
    """Sound interval bounds of every layer on the whole unit cube, each layer widened by its rounding bound."""
    lo_in, hi_in = np.zeros(ws[0].shape[1]), np.ones(ws[0].shape[1])
    lows, highs = [], []
    for k, (w, b) in enumerate(zip(ws, bs)):
        w, b = w.numpy(), b.numpy()
        a = np.maximum(np.abs(lo_in), np.abs(hi_in))
        fold = _last_fold(spec_abs, folds, a, g) if k == len(ws) - 1 else folds[k]
        err = 4 * g * (np.abs(w) @ a + np.abs(b)) + fold
        centre, radius = w @ ((lo_in + hi_in) / 2) + b, np.abs(w) @ ((hi_in - lo_in) / 2)
        lo, hi = centre - radius - err, centre + radius + err
        lows.append(torch.from_numpy(lo))
        highs.append(torch.from_numpy(hi))
        if k < len(ws) - 1:
            lo_in, hi_in = (t.numpy() for t in _activate(activations[k], lows[-1], highs[-1]))
    return lows, highs


def _margins(ws: tuple[Tensor, ...], bs: tuple[Tensor, ...], activations: tuple[str, ...], lo: list[Tensor],
             hi: list[Tensor], folds: list[np.ndarray], spec_abs: tuple[np.ndarray, ...] | None, g: float
             ) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...], Tensor]:
    """Per-layer rounding bounds from the root magnitudes (see ``BoundNet``): interval errors, CROWN scales and
    the spec-fold error of the last layer."""
    errors, scales = [], []
    a_prev = torch.ones(ws[0].shape[1], dtype=DTYPE)
    last = len(ws) - 1
    for k, (w, b) in enumerate(zip(ws, bs)):
        terms = w.abs() @ a_prev + b.abs()
        fold = torch.from_numpy(_last_fold(spec_abs, folds, a_prev.numpy(), g) if k == last else folds[k])
        errors.append(4 * g * terms + fold)
        if k < last:  # a smooth activation's lines also carry values up to 1 in their intercepts
            smooth = 0.0 if activations[k] == "relu" else 2.0
            scales.append(terms + 6 * torch.maximum(lo[k].abs(), hi[k].abs()) + fold + smooth)
        if k < last:
            a_lo, a_hi = _activate(activations[k], lo[k], hi[k])
            a_prev = torch.maximum(a_lo.abs(), a_hi.abs()) * (1 + 2 ** -40)
    return tuple(errors), tuple(scales), fold


@dataclass(frozen=True)
class IntervalBounds:
    """Bounds on a batch of B boxes: spec rows ``lower <= f <= upper`` (B, m), pre-activations per hidden layer."""

    lower: Tensor
    upper: Tensor
    pre_lower: tuple[Tensor, ...]
    pre_upper: tuple[Tensor, ...]


@dataclass(frozen=True)
class LinearBounds(IntervalBounds):
    """CROWN bounds: also linear functions ``lower_A u + lower_c <= f(u) <= upper_A u + upper_c`` on each box.

    ``lower_A``/``upper_A`` are (B, m, d), ``lower_c``/``upper_c`` (B, m), sound as they stand (their rounding
    margin is already in ``lower_c``/``upper_c``). For the branching heuristics:
    ``pre_spread[k]`` (B, n_k, d) is |input coefficient| x box radius of the lower bound of each pre-activation
    of hidden layer ``k`` (how much each input dimension widens it), except ``pre_spread[0]``, which is None: it
    is ``|W_0| x radius``, cheaper to apply than to store; ``relu_coef[k]`` (B, 2m, n_k) the
    coefficient with which each ReLU of layer ``k`` enters the bound of each spec row (rows ``0..m-1`` from the
    lower bounds, ``m..2m-1`` from the upper bounds, negated); ``gap[k]`` (B, n_k) the height of each ReLU's
    triangle relaxation (0 for stable ReLUs).
    """

    lower_A: Tensor
    lower_c: Tensor
    upper_A: Tensor
    upper_c: Tensor
    pre_spread: tuple[Tensor | None, ...]
    relu_coef: tuple[Tensor, ...]
    gap: tuple[Tensor, ...]


def ibp(net: BoundNet, lower: Tensor, upper: Tensor) -> IntervalBounds:
    """Interval bound propagation: ``[lo, hi] @ [[W+, W-], [W-, W+]]^T + b -+ err`` gives both ends of a layer in
    one product (the rounding margin is in the bias), clipped to the root bounds."""
    bounds = torch.cat([lower, upper], dim=1)
    pre_lower, pre_upper = [], []
    last = len(net.weights) - 1
    for i, (mat, bias, (clip_lo, clip_hi)) in enumerate(zip(net.interval_weights, net.interval_biases,
                                                           net.interval_clip)):
        z = torch.addmm(bias, bounds, mat).clamp_(min=clip_lo, max=clip_hi)
        n = z.shape[1] // 2
        if i == last:
            return IntervalBounds(z[:, :n], z[:, n:], tuple(pre_lower), tuple(pre_upper))
        pre_lower.append(z[:, :n])
        pre_upper.append(z[:, n:])
        kind = net.activations[i]
        bounds = z.clamp(min=0) if kind == "relu" else torch.cat(_activate(kind, z[:, :n], z[:, n:]), 1)
    raise AssertionError("unreachable")


ACTIVATION = {"relu": lambda z: z.clamp(min=0), "tanh": torch.tanh, "sigmoid": torch.sigmoid}
_SLOPE = {"tanh": lambda z: 1 - torch.tanh(z) ** 2, "sigmoid": lambda z: torch.sigmoid(z) * (1 - torch.sigmoid(z))}
_MAX_SLOPE = {"relu": 1.0, "tanh": 1.0, "sigmoid": 0.25}


def _smooth_error(lo: Tensor, hi: Tensor) -> Tensor:
    """A bound on the float64 error of tanh/sigmoid values and of lines through them on [lo, hi] (values are at most
    1 in magnitude, slopes at most 1): a few units of roundoff of ``1 + |lo| + |hi|``, with a wide safety factor."""
    return 64 * UNIT * (1 + lo.abs() + hi.abs())


def _activate(kind: str, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound bounds of ``act(z)`` for ``lo <= z <= hi`` (every activation here is monotone)."""
    if kind == "relu":
        return lo.clamp(min=0), hi.clamp(min=0)
    f = ACTIVATION[kind]
    return f(lo) - _smooth_error(lo, lo), f(hi) + _smooth_error(hi, hi)


Relaxation = tuple[Tensor, Tensor, Tensor, Tensor | None]


def relaxation(lo: Tensor, hi: Tensor, kind: str = "relu") -> Relaxation:
    """Linear bounds ``a_l z + b_l <= act(z) <= a_u z + b_u`` on [lo, hi], returned as ``(a_l, a_u, b_u, b_l)``.

    ReLU: adaptive lower slope (1 iff hi >= -lo) through 0 (``b_l`` is None), upper the chord. Tanh and sigmoid
    (convex below 0, concave above): on a concave piece the chord below and the tangent at the midpoint above, on a
    convex piece the reverse; across 0 two parallel lines of the smallest slope on the interval (an endpoint's),
    through ``(lo, act(lo))`` and ``(hi, act(hi))``: valid since ``act(z) - m z`` is non-decreasing. The smooth
    cases are widened by ``_smooth_error``, so they hold in float64 as computed.
    """
    if kind == "relu":
        unstable = (lo < 0) & (hi > 0)
        alpha = (hi + lo >= 0).to(lo.dtype)
        s = torch.where(unstable, hi / torch.where(unstable, hi - lo, 1.0), (lo >= 0).to(lo.dtype))
        return alpha, s, torch.where(unstable, -s * lo, 0.0), None
    f, df = ACTIVATION[kind], _SLOPE[kind]
    f_lo, f_hi = f(lo), f(hi)
    span = hi - lo
    chord = torch.where(span > 0, (f_hi - f_lo) / torch.where(span > 0, span, 1.0), df(lo))
    mid = (lo + hi) / 2
    tangent = df(mid)
    tangent_b = f(mid) - tangent * mid
    chord_b = f_lo - chord * lo
    low_m = torch.minimum(df(lo), df(hi))
    concave, convex = lo >= 0, hi <= 0
    a_l = torch.where(concave, chord, torch.where(convex, tangent, low_m))
    b_l = torch.where(concave, chord_b, torch.where(convex, tangent_b, f_lo - low_m * lo))
    a_u = torch.where(concave, tangent, torch.where(convex, chord, low_m))
    b_u = torch.where(concave, tangent_b, torch.where(convex, chord_b, f_hi - low_m * hi))
    err = _smooth_error(lo, hi)
    return a_l, a_u, b_u + err, b_l - err


def relaxation_gap(relax: Relaxation, lo: Tensor, hi: Tensor) -> Tensor:
    """The largest distance between the upper and lower lines on [lo, hi] (0 where the relaxation is exact)."""
    a_l, a_u, b_u, b_l = relax
    if b_l is None:
        return b_u
    return torch.maximum((a_u - a_l) * lo + b_u - b_l, (a_u - a_l) * hi + b_u - b_l)


def _margin(net: BoundNet, magnitude: Tensor, bias: Tensor, fold: Tensor | float = 0.0) -> Tensor:
    """The rounding margin of CROWN bounds whose back-substitution coefficients weigh ``magnitude`` (sum over
    layers of ``|coefficient| . crown_scale``), on a layer with bias ``bias`` and fold error ``fold``."""
    return 2 * net.gamma * (4 * magnitude + bias.abs()) + fold


def _clip(net: BoundNet, k: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound bounds of layer ``k`` intersected with the root bounds (also sound), which bounds every magnitude."""
    return torch.maximum(lo, net.root_lower[k]), torch.minimum(hi, net.root_upper[k])


def _first_layer_rows(net: BoundNet, relax: Relaxation, zc0: Tensor, radius: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Lower and upper CROWN bounds (R, B) of the pre-activations of layer 1, and their spread (R, B, d).

    With ``p = (alpha+s)/2``, ``q = (alpha-s)/2``: ``W+ diag(alpha) + W- diag(s) = W diag(p) + |W| diag(q)``, so two
    plain matrix products by row-scaled copies of the first layer give the lower and the upper coefficients
    (``P + Q`` and ``P - Q``), already multiplied by the box radius for concretisation.
    """
    alpha, s, t, _ = relax  # a ReLU layer: no lower intercept
    w, aw, b = net.weights[1], net.abs_weights[1], net.biases[1]
    p, q = (alpha + s) / 2, (alpha - s) / 2
    n0, batch, d = p.shape[1], p.shape[0], radius.shape[1]
    wr = net.weights[0].unsqueeze(1) * radius.unsqueeze(0)
    big_p = (w @ (p.T.contiguous().unsqueeze(-1) * wr).reshape(n0, -1)).view(-1, batch, d)
    big_q = (aw @ (q.T.contiguous().unsqueeze(-1) * wr).reshape(n0, -1)).view(-1, batch, d)
    base = b.unsqueeze(1) + w @ (p * zc0).T
    qz = aw @ (q * zc0).T
    lower_coef = big_p.add_(big_q)
    upper_coef = big_q.mul_(-2).add_(lower_coef)
    spread = lower_coef.abs_()
    margin = _margin(net, aw @ net.crown_scale[0], b).unsqueeze(1)
    lower = base + qz + w.clamp(max=0) @ t.T - spread.sum(-1) - margin
    upper = base - qz + w.clamp(min=0) @ t.T + upper_coef.abs_().sum(-1) + margin
    return lower, upper, spread


def _substitute(net: BoundNet, coef: Tensor, offset: Tensor, magnitude: Tensor, relax: list[Relaxation], top: int,
                relu_coefs: list[Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Back-substitute linear lower bounds ``coef . a_top + offset`` ((R, B, n), (R, B)) through the relaxed
    ReLUs of layers ``top .. 0``; returns the coefficient on the pre-activations of layer 0, the offset (without
    layer 0's bias) and ``magnitude`` (R, B) plus each layer's ``|coef| . crown_scale`` (for the margin). Appends
    the coefficient met at each ReLU to ``relu_coefs`` (deepest first)."""
    for j in range(top, -1, -1):
        alpha, s, t, t_low = relax[j]
        if relu_coefs is not None:
            relu_coefs.append(coef)
        magnitude = magnitude + coef.abs() @ net.crown_scale[j]
        neg = coef.clamp(max=0)
        offset = offset + torch.bmm(neg.transpose(0, 1), t.unsqueeze(-1)).squeeze(-1).T
        if t_low is not None:
            pos = coef.clamp(min=0)
            offset = offset + torch.bmm(pos.transpose(0, 1), t_low.unsqueeze(-1)).squeeze(-1).T
        coef = torch.addcmul(coef * alpha, neg, s - alpha)
        if j:
            offset = offset + coef @ net.biases[j]
            coef = (coef.reshape(-1, coef.shape[-1]) @ net.weights[j]).view(coef.shape[0], coef.shape[1], -1)
    return coef, offset, magnitude


def _inexact(kind: str, lo: Tensor, hi: Tensor) -> Tensor:
    """Neurons whose relaxation on [lo, hi] is not exact: unstable ReLUs; every neuron of a smooth activation."""
    if kind == "relu":
        return (lo < 0) & (hi > 0)
    return torch.ones_like(lo, dtype=torch.bool)


def _unstable_rows(net: BoundNet, k: int, relax: list[Relaxation], lo: Tensor, hi: Tensor, zc0: Tensor,
                   radius: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """CROWN bounds for the neurons of layer ``k`` that the interval bounds ``lo, hi`` (B, n) leave unstable.

    A stable neuron's relaxation is exact whatever its bounds, so only the unstable ones need the costly
    back-substitution: each box gathers its own (padded to the chunk's largest count). Returns the tightened
    bounds and the per-dimension spread (B, n, d) of the neurons bounded (zero for the others).
    """
    batch, d = radius.shape
    unstable = _inexact(net.activations[k], lo, hi)
    count = int(unstable.sum(-1).max())
    spread = torch.zeros(batch, lo.shape[1], d, dtype=lo.dtype)
    if count == 0:
        return lo, hi, spread
    idx = torch.sort((~unstable).to(torch.int8), dim=-1, stable=True).indices[:, :count]
    rows = net.weights[k][idx].transpose(0, 1)
    bias = net.biases[k][idx].T
    zero = torch.zeros(2 * count, batch, dtype=lo.dtype)
    coef, offset, magnitude = _substitute(net, torch.cat([rows, -rows]), torch.cat([bias, -bias]), zero, relax,
                                          k - 1)
    x = (coef.reshape(-1, coef.shape[-1]) @ net.weights[0]).view(coef.shape[0], batch, d).mul_(radius)
    bound = offset + torch.bmm(coef.transpose(0, 1), zc0.unsqueeze(-1)).squeeze(-1).T
    bound = bound - _margin(net, magnitude, torch.cat([bias, bias]))
    low_spread = x[:count].abs_()
    crown_lo = (bound[:count] - low_spread.sum(-1)).T
    crown_hi = (x[count:].abs_().sum(-1) - bound[count:]).T
    lo = lo.scatter(1, idx, torch.maximum(crown_lo, lo.gather(1, idx)))
    hi = hi.scatter(1, idx, torch.minimum(crown_hi, hi.gather(1, idx)))
    spread.scatter_(1, idx.unsqueeze(-1).expand(-1, -1, d), low_spread.transpose(0, 1))
    return lo, hi, spread


def _interval(net: BoundNet, k: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound IBP bounds of layer ``k``'s pre-activations from those of layer ``k - 1``, clipped to the root."""
    a_lo, a_hi = _activate(net.activations[k - 1], lo, hi)
    center = torch.addmm(net.biases[k], (a_lo + a_hi) / 2, net.weights[k].T)
    rad = ((a_hi - a_lo) / 2) @ net.abs_weights[k].T + net.interval_error[k]
    return _clip(net, k, center - rad, center + rad)


def crown(net: BoundNet, lower: Tensor, upper: Tensor,
          known: tuple[tuple[Tensor, Tensor], ...] | None = None) -> LinearBounds:
    """CROWN bounds on a batch of boxes, with every intermediate layer bounded by CROWN too (and by IBP).

    ``known`` optionally gives sound pre-activation bounds (B, n_k) of each hidden layer on each box, e.g. those
    of the box it was split from: they are intersected in first, so a neuron already stable there costs nothing.
    """
    center, radius = (lower + upper) / 2, (upper - lower) / 2
    batch, d = lower.shape
    last = len(net.weights) - 1
    w0, b0 = net.weights[0], net.biases[0]
    zc0, zr0 = torch.addmm(b0, center, w0.T), radius @ net.abs_weights[0].T + net.interval_error[0]
    if last == 0:
        lo0, hi0 = _clip(net, 0, zc0 - zr0, zc0 + zr0)
        c_lo, c_hi = b0 - net.interval_error[0], b0 + net.interval_error[0]
        return LinearBounds(lo0, hi0, (), (), w0.expand(batch, -1, -1), c_lo.expand(batch, -1),
                            w0.expand(batch, -1, -1), c_hi.expand(batch, -1), (), (), ())
    lo0, hi0 = _clip(net, 0, zc0 - zr0, zc0 + zr0)
    if known is not None:
        lo0, hi0 = torch.maximum(lo0, known[0][0]), torch.minimum(hi0, known[0][1])
    pre_lower, pre_upper = [lo0], [hi0]
    spreads: list[Tensor | None] = [None]
    relax = [relaxation(lo0, hi0, net.activations[0])]
    for k in range(1, last):
        lo, hi = _interval(net, k, pre_lower[-1], pre_upper[-1])
        if known is not None:
            lo, hi = torch.maximum(lo, known[k][0]), torch.minimum(hi, known[k][1])
        unstable = int(_inexact(net.activations[k], lo, hi).sum(-1).max())
        if k == 1 and net.activations[0] == "relu" and 2 * unstable > lo.shape[1]:
            crown_lo, crown_hi, spread = _first_layer_rows(net, relax[0], zc0, radius)
            lo, hi, spread = torch.maximum(lo, crown_lo.T), torch.minimum(hi, crown_hi.T), spread.transpose(0, 1)
        else:
            lo, hi, spread = _unstable_rows(net, k, relax, lo, hi, zc0, radius)
        pre_lower.append(lo)
        pre_upper.append(hi)
        spreads.append(spread)
        relax.append(relaxation(lo, hi, net.activations[k]))
    w, b = net.weights[last], net.biases[last]
    alpha, s, t, t_low = relax[last - 1]
    rows = torch.cat([w, -w]).unsqueeze(1)
    relu_coef = [rows.expand(-1, batch, -1)]
    magnitude = (rows.squeeze(1).abs() @ net.crown_scale[last - 1]).unsqueeze(1).expand(-1, batch)
    coef = rows * torch.where(rows >= 0, alpha, s)
    offset = torch.cat([b, -b]).unsqueeze(1) + rows.squeeze(1).clamp(max=0) @ t.T
    if t_low is not None:
        offset = offset + rows.squeeze(1).clamp(min=0) @ t_low.T
    if last > 1:
        offset = offset + coef @ net.biases[last - 1]
        coef = coef @ net.weights[last - 1]
        coef, offset, magnitude = _substitute(net, coef, offset, magnitude, relax, last - 2, relu_coef)
    offset = offset + coef @ b0
    offset = offset - _margin(net, magnitude, torch.cat([b, b]).unsqueeze(1), torch.cat([net.last_fold] * 2)
                              .unsqueeze(1))
    coef = (coef.reshape(-1, coef.shape[-1]) @ w0).view(coef.shape[0], batch, d)
    bound = offset + torch.einsum("rbd,bd->rb", coef, center) - torch.einsum("rbd,bd->rb", coef.abs(), radius)
    m = w.shape[0]
    ilo, ihi = _interval(net, last, pre_lower[-1], pre_upper[-1])
    return LinearBounds(
        lower=torch.maximum(bound[:m].T, ilo), upper=torch.minimum(-bound[m:].T, ihi),
        pre_lower=tuple(pre_lower), pre_upper=tuple(pre_upper),
        lower_A=coef[:m].transpose(0, 1), lower_c=offset[:m].T,
        upper_A=-coef[m:].transpose(0, 1), upper_c=-offset[m:].T,
        pre_spread=tuple(spreads), relu_coef=tuple(c.transpose(0, 1) for c in relu_coef[::-1]),
        gap=tuple(relaxation_gap(r, lo, hi) for r, lo, hi in zip(relax, pre_lower, pre_upper)))


@dataclass(frozen=True)
class BoundRule:
    """A bound rule as the branch-and-bound driver sees it: what it returns and how it wants to be called.

    ``bound(net, lower, upper, known)`` bounds a batch of boxes; ``linear`` says it returns ``LinearBounds``
    (linear functions for half-space credit and influence branching, ReLU coefficients and gaps for smart
    branching); ``uses_known`` that it can start from the parent boxes' pre-activation bounds; ``chunk`` is the
    number of boxes per call that suits the CPU caches.
    """

    name: str
    bound: Callable[[BoundNet, Tensor, Tensor, tuple[tuple[Tensor, Tensor], ...] | None], IntervalBounds]
    linear: bool
    uses_known: bool
    chunk: int


RULES = {
    "ibp": BoundRule("ibp", lambda net, lower, upper, known: ibp(net, lower, upper), linear=False,
                     uses_known=False, chunk=4096),
    "crown": BoundRule("crown", crown, linear=True, uses_known=True, chunk=256),
}


DECIDE_CHUNK = 256  # boxes per CROWN call in decide_boxes (its interval pass takes them all at once)


def decide_boxes(net: Network, lower: np.ndarray, upper: np.ndarray, forbidden: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (R, n) on which the argmax is certainly never (``safe``) or always (``violated``) a forbidden action
    (``forbidden`` (R, A) bool), ties unsafe: the verifier's sound bounds on every pairwise difference ``y_j - y_k``
    at once, for a batch of boxes of one network (one ``BoundNet`` over their hull). Interval bounds go first, on
    every box; CROWN (never looser: it intersects its own bounds with the intervals) only on the boxes they leave
    undecided.

    Only the ``A (A - 1) / 2`` differences with ``j < k`` are bounded: each rule bounds a spec row from below and
    above, and the lower bound of ``y_k - y_j`` is minus the upper bound of ``y_j - y_k`` (the same float
    operations on the negated row), so the other half would be the same bounds at twice the cost."""
    lower, upper = np.atleast_2d(np.asarray(lower, np.float64)), np.atleast_2d(np.asarray(upper, np.float64))
    forbidden = np.atleast_2d(np.asarray(forbidden, bool))
    count, actions = forbidden.shape
    if count == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    first, second = np.triu_indices(actions, k=1)
    eye = np.eye(actions)
    bnet = BoundNet.from_network(net, lower.min(0), upper.max(0), eye[first] - eye[second])
    free, width = bnet.free, bnet.width[bnet.free]
    # unit coordinates of each box inside the hull, rounded outwards so each unit box covers its box
    u_lo = np.clip(np.nextafter((lower[:, free] - bnet.x0[free]) / width, -np.inf), 0, 1)
    u_hi = np.clip(np.nextafter((upper[:, free] - bnet.x0[free]) / width, np.inf), 0, 1)
    low = np.full((count, actions, actions), -np.inf)  # low[r, j, k] <= y_j - y_k on box r (0 on the diagonal)
    low[:, np.arange(actions), np.arange(actions)] = 0.0

    def put(rows: np.ndarray, bounds: IntervalBounds) -> None:
        rows = rows[:, None]
        low[rows, first, second] = np.maximum(low[rows, first, second], bounds.lower.numpy())
        low[rows, second, first] = np.maximum(low[rows, second, first], -bounds.upper.numpy())

    with torch.inference_mode():
        put(np.arange(count), ibp(bnet, torch.from_numpy(u_lo), torch.from_numpy(u_hi)))
        open_ = np.flatnonzero(~np.logical_or(*_decisions(low, forbidden)))
        for i in range(0, len(open_), DECIDE_CHUNK):  # CROWN only where the intervals (a fifth of its cost) fail
            rows = open_[i:i + DECIDE_CHUNK]
            put(rows, crown(bnet, torch.from_numpy(u_lo[rows]), torch.from_numpy(u_hi[rows])))
    return _decisions(low, forbidden)


def _decisions(low: np.ndarray, forbidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``safe`` and ``violated`` (R,) from lower bounds ``low`` (R, A, A) of ``y_j - y_k`` (see ``decide_boxes``)."""
    allowed = ~forbidden
    safe = (((low > 0) | ~forbidden[:, None, :]).all(2) & allowed).any(1)
    violated = (((low >= 0) | ~allowed[:, None, :]).all(2) & forbidden).any(1)
    return safe, violated


def sensitivity(net: BoundNet, pre_upper: tuple[Tensor, ...]) -> Tensor:
    """Upper bounds (B, m, d) on |d f_r / d u_j| over each box, from IBP's pre-activation bounds (dead ReLUs cut)."""
    coef = net.abs_weights[-1].unsqueeze(0)
    for j in range(len(pre_upper) - 1, -1, -1):
        kind = net.activations[j]
        slope = (pre_upper[j] > 0).to(coef.dtype) if kind == "relu" else torch.full_like(pre_upper[j], _MAX_SLOPE[kind])
        coef = (coef * slope.unsqueeze(1)) @ net.abs_weights[j]
    return coef.expand(pre_upper[0].shape[0] if pre_upper else 1, -1, -1)


_FACTORIALS = torch.tensor([float(math.factorial(i)) for i in range(19)], dtype=DTYPE)


@lru_cache(maxsize=16)
def _subsets(k: int) -> tuple[Tensor, Tensor]:
    """All subsets of k dimensions: membership (2^k, k) as float64 and the inclusion-exclusion signs (2^k,)."""
    members = torch.tensor([[(s >> j) & 1 for j in range(k)] for s in range(1 << k)], dtype=DTYPE)
    return members, 1.0 - 2.0 * (members.sum(-1) % 2)


def _uniform_sum_tail(a: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
    """Rigorous bounds on P(sum_j a_j t_j >= tau), t uniform on [0,1]^k, for a (N, k) sorted descending, a_0 = 1.

    ``tau`` is (N, C): C thresholds per row. Inclusion-exclusion over the 2^k vertices, evaluated at
    ``min(tau, sum a - tau)`` (the distribution is symmetric) to limit cancellation, with an explicit bound on
    the rounding error of the alternating sum. Zero coefficients are left out (their subsets get weight 0);
    rows without any give [0, 1].
    """
    k = a.shape[1]
    members, signs = _subsets(k)
    active = a > 0
    kr = active.sum(-1).to(DTYPE).unsqueeze(-1)
    total = a.sum(-1, keepdim=True)
    sym = tau > total / 2
    tp = torch.where(sym, total - tau, tau).clamp(min=-1.0)
    corner = (a @ members.T).unsqueeze(1)
    valid = (((~active).to(DTYPE) @ members.T) == 0).unsqueeze(1)
    x = (tp.unsqueeze(-1) - corner).clamp(min=0)
    terms = torch.where(valid, _power(x, kr.unsqueeze(-1), k) * signs, 0.0)
    denom = _FACTORIALS[kr.long()] * torch.where(active, a, 1.0).prod(-1, keepdim=True)
    cdf = terms.sum(-1) / denom
    e = (2 * k + 8) * UNIT * (tp.abs() + total)
    top = tp.clamp(min=0) + e
    err = 2 * (2 ** k * kr * top.pow((kr - 1).clamp(min=0)) * e
               + (4 ** k + 2 ** k * (kr + 1)) * UNIT * top.pow(kr)) / denom
    err = err * (1 + 64 * UNIT) + 1e-300
    c_lo, c_hi = (cdf - err).clamp(0, 1), (cdf + err).clamp(0, 1)
    lo = torch.where(sym, c_lo, 1 - c_hi)
    hi = torch.where(sym, c_hi, 1 - c_lo)
    none = kr == 0
    return torch.where(none, 0.0, lo), torch.where(none, 1.0, hi)


def _power(x: Tensor, exponent: Tensor, k: int) -> Tensor:
    """``x ** exponent`` for integer exponents <= k; by repeated squaring when every exponent is k (the usual case),
    with a relative error below k units of roundoff either way."""
    if not bool((exponent == k).all()):
        return x.pow(exponent)
    result, base = None, x
    while k:
        if k & 1:
            result = base if result is None else result * base
        k >>= 1
        if k:
            base = base * base
    return torch.ones_like(x) if result is None else result


# Deviations of the rest (in standard deviations) tried by halfspace_share's sub-Gaussian bound.
DEVIATIONS = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)


def halfspace_share(coef: Tensor, offset: Tensor, ks: tuple[int, ...] = (1, 4, 8)) -> tuple[Tensor, Tensor]:
    """Rigorous bounds [lo, hi] on the share of the unit cube [0,1]^d where ``coef . t + offset >= 0``.

    For each k in ``ks``, the k largest coefficients are handled exactly by inclusion-exclusion; the sum rho of
    the other terms is bounded two ways, keeping the tightest result: by its range [0, R] (sound by
    monotonicity), and by its sub-Gaussian tails around R/2, P(|rho - R/2| >= s) <= exp(-6 s^2 / sum a_j^2) each
    side (a uniform on [0, a] has E exp(l (U - a/2)) = sinh(x)/x <= exp(x^2/6), x = l a / 2), which wins when
    many small coefficients remain; the largest k tries only the range and the deviation that was best for the
    previous k (any deviation is valid; this only saves work). ``coef`` (N, d), ``offset`` (N,). Exact (up to
    rounding) when at most ``max(ks)`` coefficients are nonzero.
    """
    n, d = coef.shape
    a = coef.abs()
    tau = -(offset + coef.clamp(max=0).sum(-1))
    total = a.sum(-1)
    lo = (tau <= 0).to(DTYPE)
    hi = (tau <= total * (1 + (d + 4) * 2 * UNIT)).to(DTYPE)
    if d == 0 or n == 0:
        return lo, hi
    a_sorted = a.sort(dim=-1, descending=True).values
    scale = torch.where(a_sorted[:, 0] > 0, a_sorted[:, 0], 1.0).unsqueeze(-1)
    a_sorted = a_sorted / scale
    tau = (tau / scale.squeeze(-1)).unsqueeze(-1)
    inflate = 1 + (d + 4) * 2 * UNIT
    suffix = a_sorted.flip(-1).cumsum(-1).flip(-1) * inflate
    suffix_sq = a_sorted.square().flip(-1).cumsum(-1).flip(-1) * inflate
    deviations = torch.tensor(DEVIATIONS, dtype=DTYPE)
    fail = torch.cat([torch.zeros(1, dtype=DTYPE), torch.exp(-deviations.square() / 2) * (1 + 16 * UNIT)])
    pick_lo = pick_hi = None
    for k in sorted({min(k, d) for k in ks}):
        top = a_sorted[:, :k]
        if k < d:
            rest = suffix[:, k:k + 1]
            shift = torch.cat([rest / 2, deviations * (suffix_sq[:, k:k + 1] / 12).sqrt()], dim=-1)
            fails = fail.expand_as(shift)
            if pick_lo is not None and k == max(ks):
                # the costliest k: only the range bound and the deviation that was best for the previous k
                shift_lo, fail_lo = shift.gather(1, pick_lo), fails.gather(1, pick_lo)
                shift_hi, fail_hi = shift.gather(1, pick_hi), fails.gather(1, pick_hi)
            else:
                shift_lo = shift_hi = shift
                fail_lo = fail_hi = fails
            c = shift_lo.shape[1]
            t_lo, t_hi = _uniform_sum_tail(top, torch.cat([tau - rest / 2 + shift_lo, tau - rest / 2 - shift_hi], -1))
            t_lo, t_hi = t_lo[:, :c] - fail_lo, t_hi[:, c:] + fail_hi
            if c == shift.shape[1]:
                zero = torch.zeros_like(tau, dtype=torch.int64)
                pick_lo = torch.cat([zero, t_lo.argmax(-1, keepdim=True)], -1)
                pick_hi = torch.cat([zero, t_hi.argmin(-1, keepdim=True)], -1)
            t_lo, t_hi = t_lo.amax(-1), t_hi.amin(-1)
        else:
            t_lo, t_hi = (t[:, 0] for t in _uniform_sum_tail(top, tau))
        lo, hi = torch.maximum(lo, t_lo), torch.minimum(hi, t_hi)
    return lo, hi


def exact_share_possible(coef: Tensor, ks: tuple[int, ...] = (1, 4, 8)) -> Tensor:
    """Whether ``halfspace_share`` handles every nonzero coefficient of a row exactly (N,)."""
    return (coef != 0).sum(-1) <= max(ks)

