"""CROWN: linear bounds on every spec row of a batch of boxes by back-substitution through the activations'
linear relaxations, every intermediate layer bounded by CROWN too (and by IBP), each bound sound in float64."""

from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds.activations import ACTIVATIONS, Relaxation, relaxation_gap
from crop_verify.bounds.interval import IntervalBounds, clip, interval_layer
from crop_verify.bounds.net import BoundNet, cast, drift
from crop_verify.bounds.rounding import DTYPE
from crop_verify.optim import Adam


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


def _margin(net: BoundNet, magnitude: Tensor, bias: Tensor, fold: Tensor | float = 0.0) -> Tensor:
    """The rounding margin of CROWN bounds whose back-substitution coefficients weigh ``magnitude`` (sum over
    layers of ``|coefficient| . crown_scale``), on a layer with bias ``bias`` and fold error ``fold``."""
    return 2 * net.gamma * (4 * magnitude + bias.abs()) + fold


def _first_layer_rows(net: BoundNet, relax: Relaxation, zc0: Tensor, radius: Tensor, own: Tensor | float = 0.0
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
    margin = _margin(net, aw @ net.crown_scale[0], b).unsqueeze(1) + (own.T if isinstance(own, Tensor) else own)
    lower = base + qz + w.clamp(max=0) @ t.T - spread.sum(-1) - margin
    upper = base - qz + w.clamp(min=0) @ t.T + upper_coef.abs_().sum(-1) + margin
    return lower, upper, spread


def _substitute(net: BoundNet, coef: Tensor, offset: Tensor, magnitude: Tensor, relax: list[Relaxation], top: int,
                relu_coefs: list[Tensor] | None = None, beta: tuple[Tensor | None, ...] | None = None,
                drifts: tuple[Tensor | float, ...] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Back-substitute linear lower bounds ``coef . a_top + offset`` ((R, B, n), (R, B)) through the relaxed
    ReLUs of layers ``top .. 0``; returns the coefficient on the pre-activations of layer 0, the offset (without
    layer 0's bias) and ``magnitude`` (R, B) plus each layer's ``|coef| . crown_scale`` (for the margin). Appends
    the coefficient met at each ReLU to ``relu_coefs`` (deepest first). ``beta[j]`` (R, B, n_j), where given, is
    added to the coefficient on layer ``j``'s pre-activations (beta-CROWN's split terms, see ``_split_terms``);
    ``drifts[j]`` (B, n_j), where a tensor, is layer ``j``'s execution drift on each box (``net.drift``), charged
    at ``|coef|`` (the coefficient on the activation bounds the one on the pre-activation it moves)."""
    for j in range(top, -1, -1):
        alpha, s, t, t_low = relax[j]
        if relu_coefs is not None:
            relu_coefs.append(coef)
        size = coef.abs()
        magnitude = magnitude + size @ net.crown_scale[j]
        if drifts is not None and isinstance(drifts[j], Tensor):
            offset = offset - (size * drifts[j]).sum(-1)
        neg = coef.clamp(max=0)
        offset = offset + (neg * t).sum(-1)
        if t_low is not None:
            pos = coef.clamp(min=0)
            offset = offset + (pos * t_low).sum(-1)
        coef = torch.addcmul(coef * alpha, neg, s - alpha)
        if beta is not None and beta[j] is not None:
            coef = coef + beta[j]
            magnitude = magnitude + (beta[j].abs() * net.crown_scale[j]).sum(-1)
        if j:
            offset = offset + coef @ net.biases[j]
            coef = (coef.reshape(-1, coef.shape[-1]) @ net.weights[j]).view(coef.shape[0], coef.shape[1], -1)
    return coef, offset, magnitude


def _layer_drift(drifts: tuple[Tensor | float, ...], k: int) -> Tensor | None:
    """Layer ``k``'s drift (B, n_k) (``net.drift``), or None where there is none."""
    return drifts[k] if len(drifts) > k and isinstance(drifts[k], Tensor) else None


def _per_row(relax: list[Relaxation], drifts: tuple[Tensor | float, ...], box: Tensor
             ) -> tuple[list[Relaxation], tuple[Tensor | float, ...] | None]:
    """Each row's own box's relaxations and drifts (row ``i`` of each tensor is box ``box[i]``'s), gathered in one
    indexing of all of them side by side."""
    parts = [t for r in relax for t in r if t is not None] + [t for t in drifts if isinstance(t, Tensor)]
    rows = iter(torch.cat(parts, 1)[box].split([t.shape[1] for t in parts], 1))
    row_relax = [tuple(None if t is None else next(rows) for t in r) for r in relax]
    row_drifts = tuple(next(rows) if isinstance(t, Tensor) else t for t in drifts)
    return row_relax, (row_drifts or None)


def _unstable_rows(net: BoundNet, k: int, relax: list[Relaxation], lo: Tensor, hi: Tensor, zc0: Tensor,
                   radius: Tensor, drifts: tuple[Tensor | float, ...] = ()) -> tuple[Tensor, Tensor, Tensor]:
    """CROWN bounds for the neurons of layer ``k`` that the interval bounds ``lo, hi`` (B, n) leave unstable.

    A stable neuron's relaxation is exact whatever its bounds, so only the unstable ones need the costly
    back-substitution. They are back-substituted as one flat batch of (box, neuron) rows, each with its own box's
    relaxations, so no box pays for another's count (padding every box to the largest count cost 1.8-3.2x the rows
    on ACAS Xu). Returns the tightened bounds and the per-dimension spread (B, n, d) of the neurons bounded (zero
    for the others).
    """
    batch, d = radius.shape
    unstable = ACTIVATIONS[net.activations[k]].inexact(lo, hi)
    spread = torch.zeros(batch, lo.shape[1], d, dtype=lo.dtype)
    box, neuron = unstable.nonzero(as_tuple=True)
    if box.numel() == 0:
        return lo, hi, spread
    rows = net.weights[k][neuron]
    bias = net.biases[k][neuron]
    row_relax, row_drifts = _per_row(relax[:k], drifts[:k], box)
    zero = torch.zeros(2, box.numel(), dtype=lo.dtype)
    coef, offset, magnitude = _substitute(net, torch.stack([rows, -rows]), torch.stack([bias, -bias]), zero,
                                          row_relax, k - 1, drifts=row_drifts)
    x = (coef.reshape(-1, coef.shape[-1]) @ net.weights[0]).view(2, -1, d).mul_(radius[box])
    bound = offset + (coef * zc0[box]).sum(-1)
    own_drift = 0.0 if (own := _layer_drift(drifts, k)) is None else own[box, neuron]
    bound = bound - _margin(net, magnitude, bias.expand(2, -1), own_drift)
    low_spread = x[0].abs_()
    lo, hi = lo.clone(), hi.clone()
    lo[box, neuron] = torch.maximum(bound[0] - low_spread.sum(-1), lo[box, neuron])
    hi[box, neuron] = torch.minimum(x[1].abs_().sum(-1) - bound[1], hi[box, neuron])
    spread[box, neuron] = low_spread
    return lo, hi, spread


@dataclass(frozen=True)
class _Layers:
    """What the output bound of a batch of boxes is built on: the boxes, the first layer at their centres, every
    hidden layer's pre-activation bounds, spreads and relaxation."""

    center: Tensor
    radius: Tensor
    pre_lower: tuple[Tensor, ...]
    pre_upper: tuple[Tensor, ...]
    spreads: tuple[Tensor | None, ...]
    relax: tuple[Relaxation, ...]
    drifts: tuple[Tensor | float, ...] = ()
    """Per layer (B, n_k), its execution drift on each box (``net.drift``; 0.0 where none), the output layer's too."""


def _hidden_layers(net: BoundNet, lower: Tensor, upper: Tensor,
                   known: tuple[tuple[Tensor, Tensor], ...] | None, tighten: bool = True) -> _Layers:
    """Pre-activation bounds of every hidden layer by IBP and CROWN (see ``crown``); ``tighten=False`` keeps IBP's
    intersected with ``known`` (a branch-and-bound child's parent bounds), without CROWN's costly rows."""
    center, radius = (lower + upper) / 2, (upper - lower) / 2
    last = len(net.weights) - 1
    w0, b0 = net.weights[0], net.biases[0]
    zc0, zr0 = torch.addmm(b0, center, w0.T), radius @ net.abs_weights[0].T + net.interval_error[0]
    lo0, hi0 = clip(net, 0, zc0 - zr0, zc0 + zr0)
    if known is not None:
        lo0, hi0 = torch.maximum(lo0, known[0][0]), torch.minimum(hi0, known[0][1])
    pre_lower, pre_upper = [lo0], [hi0]
    spreads: list[Tensor | None] = [None]
    relax = [ACTIVATIONS[net.activations[0]].relaxation(lo0, hi0)]
    drifts: list[Tensor | float] = [0.0]
    for k in range(1, last + 1):
        drifts.append(drift(net, k, *ACTIVATIONS[net.activations[k - 1]].interval(pre_lower[-1], pre_upper[-1])))
        if k == last:
            break
        lo, hi = interval_layer(net, k, pre_lower[-1], pre_upper[-1])
        if known is not None:
            lo, hi = torch.maximum(lo, known[k][0]), torch.minimum(hi, known[k][1])
        unstable = int(ACTIVATIONS[net.activations[k]].inexact(lo, hi).sum(-1).max())
        if not tighten:
            spread = None
        elif k == 1 and ACTIVATIONS[net.activations[0]].piecewise_linear and unstable > TWO_PRODUCT_SHARE * lo.shape[1]:
            crown_lo, crown_hi, spread = _first_layer_rows(net, relax[0], zc0, radius, drifts[1])
            lo, hi, spread = torch.maximum(lo, crown_lo.T), torch.minimum(hi, crown_hi.T), spread.transpose(0, 1)
        else:
            lo, hi, spread = _unstable_rows(net, k, relax, lo, hi, zc0, radius, tuple(drifts))
        pre_lower.append(lo)
        pre_upper.append(hi)
        spreads.append(spread)
        relax.append(ACTIVATIONS[net.activations[k]].relaxation(lo, hi))
    return _Layers(center, radius, tuple(pre_lower), tuple(pre_upper), tuple(spreads), tuple(relax), tuple(drifts))


def _output_bound(net: BoundNet, layers: _Layers, slopes: tuple[Tensor | None, ...] | None = None,
                  beta: tuple[Tensor | None, ...] | None = None, upper_only: bool = False
                  ) -> tuple[Tensor, Tensor, Tensor, list[Tensor]]:
    """Lower bounds (2m, B) of the spec rows and of their negations by back-substitution, with their coefficients
    on the unit input (2m, B, d), offsets (2m, B) and the coefficient met at each ReLU (deepest first); with
    ``upper_only`` of the negations alone (m rows: the upper bounds, all a proof of safety needs).

    ``slopes[j]`` (2m, B, n_j), where given, replaces the lower slope of layer ``j``'s unstable ReLUs for each row:
    any slope in [0, 1] gives a sound bound (alpha-CROWN optimises them). ``beta`` adds beta-CROWN's split terms
    (``_split_terms``)."""
    relax = list(layers.relax)
    if slopes is not None:
        for j, slope in enumerate(slopes):
            if slope is not None:
                alpha, s, t, t_low = relax[j]
                unstable = (layers.pre_lower[j] < 0) & (layers.pre_upper[j] > 0)
                relax[j] = (torch.where(unstable, slope, alpha), s, t, t_low)
    batch, d = layers.center.shape
    last = len(net.weights) - 1
    w, b, w0, b0 = net.weights[last], net.biases[last], net.weights[0], net.biases[0]
    alpha, s, t, t_low = relax[last - 1]
    sides, biases = ([-w], [-b]) if upper_only else ([w, -w], [b, -b])
    rows = torch.cat(sides).unsqueeze(1)
    relu_coef = [rows.expand(-1, batch, -1)]
    magnitude = (rows.squeeze(1).abs() @ net.crown_scale[last - 1]).unsqueeze(1).expand(-1, batch)
    coef = rows * torch.where(rows >= 0, alpha, s)
    if beta is not None and beta[last - 1] is not None:
        coef = coef + beta[last - 1]
        magnitude = magnitude + (beta[last - 1].abs() * net.crown_scale[last - 1]).sum(-1)
    offset = torch.cat(biases).unsqueeze(1) + rows.squeeze(1).clamp(max=0) @ t.T
    if t_low is not None:
        offset = offset + rows.squeeze(1).clamp(min=0) @ t_low.T
    drifts = layers.drifts
    if len(drifts) > last and isinstance(drifts[last], Tensor):  # the output rows' own and the layer below's
        offset = offset - torch.cat([drifts[last].T] * len(sides))
    if len(drifts) > last - 1 and isinstance(drifts[last - 1], Tensor):
        offset = offset - (drifts[last - 1] @ rows.squeeze(1).abs().T).T
    if last > 1:
        offset = offset + coef @ net.biases[last - 1]
        coef = coef @ net.weights[last - 1]
        coef, offset, magnitude = _substitute(net, coef, offset, magnitude, relax, last - 2, relu_coef, beta,
                                              drifts or None)
    offset = offset + coef @ b0
    offset = offset - _margin(net, magnitude, torch.cat([b] * len(sides)).unsqueeze(1),
                              torch.cat([net.last_fold] * len(sides)).unsqueeze(1))
    coef = (coef.reshape(-1, coef.shape[-1]) @ w0).view(coef.shape[0], batch, d)
    bound = (offset + torch.einsum("rbd,bd->rb", coef, layers.center)
             - torch.einsum("rbd,bd->rb", coef.abs(), layers.radius))
    return bound, coef, offset, relu_coef


def _assemble(net: BoundNet, layers: _Layers, bound: Tensor, coef: Tensor, offset: Tensor,
              relu_coef: list[Tensor]) -> LinearBounds:
    """``LinearBounds`` from ``_output_bound``'s rows; from its upper rows alone, the interval bounds stand in for the
    lower side (a constant linear function, sound) and the upper rows' coefficients for both halves."""
    m = net.weights[-1].shape[0]
    ilo, ihi = interval_layer(net, len(net.weights) - 1, layers.pre_lower[-1], layers.pre_upper[-1])
    if bound.shape[0] == m:
        zeros = torch.zeros_like(coef)
        bound, coef = torch.cat([ilo.T, bound]), torch.cat([zeros, coef])
        offset = torch.cat([ilo.T, offset])
        relu_coef = [torch.cat([c, c]) for c in relu_coef]
    return LinearBounds(
        lower=torch.maximum(bound[:m].T, ilo), upper=torch.minimum(-bound[m:].T, ihi),
        pre_lower=layers.pre_lower, pre_upper=layers.pre_upper,
        lower_A=coef[:m].transpose(0, 1), lower_c=offset[:m].T,
        upper_A=-coef[m:].transpose(0, 1), upper_c=-offset[m:].T,
        pre_spread=layers.spreads, relu_coef=tuple(c.transpose(0, 1) for c in relu_coef[::-1]),
        gap=tuple(relaxation_gap(r, lo, hi) for r, lo, hi in zip(layers.relax, layers.pre_lower, layers.pre_upper)))


def crown(net: BoundNet, lower: Tensor, upper: Tensor,
          known: tuple[tuple[Tensor, Tensor], ...] | None = None) -> LinearBounds:
    """CROWN bounds on a batch of boxes, with every intermediate layer bounded by CROWN too (and by IBP).

    ``known`` optionally gives sound pre-activation bounds (B, n_k) of each hidden layer on each box, e.g. those
    of the box it was split from: they are intersected in first, so a neuron already stable there costs nothing.
    """
    batch, d = lower.shape
    if len(net.weights) == 1:
        w0, b0 = net.weights[0], net.biases[0]
        center, radius = (lower + upper) / 2, (upper - lower) / 2
        zc0, zr0 = torch.addmm(b0, center, w0.T), radius @ net.abs_weights[0].T + net.interval_error[0]
        lo0, hi0 = clip(net, 0, zc0 - zr0, zc0 + zr0)
        c_lo, c_hi = b0 - net.interval_error[0], b0 + net.interval_error[0]
        return LinearBounds(lo0, hi0, (), (), w0.expand(batch, -1, -1), c_lo.expand(batch, -1),
                            w0.expand(batch, -1, -1), c_hi.expand(batch, -1), (), (), ())
    layers = _hidden_layers(net, lower, upper, known)
    return _assemble(net, layers, *_output_bound(net, layers))


TWO_PRODUCT_SHARE = 0.5

ALPHA_ITERATIONS = 20
ALPHA_LR = 0.1
"""alpha-CROWN's projected Adam on the ReLU lower slopes: steps and rate (alpha-beta-CROWN's defaults)."""
OPTIMISE_DTYPE = torch.float32
"""The arithmetic of alpha-CROWN's optimisation steps (not of any bound it returns)."""


def _with_slopes(layers: _Layers, j: int, slope: Tensor | None, relax: Relaxation | None = None) -> Relaxation:
    """Layer ``j``'s relaxation with ``slope`` (rows, B, n_j) as the lower slope of its unstable ReLUs."""
    alpha, s, t, t_low = relax if relax is not None else layers.relax[j]
    if slope is None:
        return alpha, s, t, t_low
    unstable = (layers.pre_lower[j] < 0) & (layers.pre_upper[j] > 0)
    return torch.where(unstable, slope, alpha), s, t, t_low


def _rows_bound(net: BoundNet, k: int, relax: list[Relaxation], idx: Tensor, zc0: Tensor, radius: Tensor,
                drifts: tuple[Tensor | float, ...] = ()) -> tuple[Tensor, Tensor]:
    """CROWN lower and upper bounds (B, c) of the pre-activations ``idx`` (B, c) of layer ``k``, back-substituted
    through ``relax`` (per-row slopes allowed); out of place, so gradients flow to the slopes and the bounds."""
    batch, d = radius.shape
    count = idx.shape[1]
    rows = net.weights[k][idx].transpose(0, 1)
    bias = net.biases[k][idx].T
    zero = torch.zeros(2 * count, batch, dtype=zc0.dtype)
    coef, offset, magnitude = _substitute(net, torch.cat([rows, -rows]), torch.cat([bias, -bias]), zero, relax,
                                          k - 1, drifts=drifts or None)
    x = (coef.reshape(-1, coef.shape[-1]) @ net.weights[0]).view(coef.shape[0], batch, d) * radius
    bound = offset + (coef * zc0).sum(-1)
    own = _layer_drift(drifts, k)
    own_drift = 0.0 if own is None else torch.cat([own.gather(1, idx).T] * 2)  # the lower and the upper half
    bound = bound - _margin(net, magnitude, torch.cat([bias, bias]), own_drift)
    spread = x.abs().sum(-1)
    return (bound[:count] - spread[:count]).T, (spread[count:] - bound[count:]).T


class _Slopes:
    """The free lower slopes of alpha-CROWN: for the output rows at every ReLU layer, and for the unstable neurons
    of every hidden layer ``k`` at the ReLU layers below it; initialised to CROWN's adaptive slopes."""

    def __init__(self, net: BoundNet, layers: _Layers, hidden: bool = True, out_rows: int | None = None) -> None:
        relu = [ACTIVATIONS[a].piecewise_linear for a in net.activations]
        unstable = [(lo < 0) & (hi > 0) for lo, hi in zip(layers.pre_lower, layers.pre_upper)]
        self.active = [ok and bool(u.any()) for ok, u in zip(relu, unstable)]
        self.idx: list[Tensor | None] = [None]
        for k in range(1, len(unstable)):
            inexact = ACTIVATIONS[net.activations[k]].inexact(layers.pre_lower[k], layers.pre_upper[k])
            count = int(inexact.sum(-1).max()) if hidden else 0
            self.idx.append(torch.sort((~inexact).to(torch.int8), dim=-1, stable=True).indices[:, :count]
                            if count else None)

        def start(rows: int, j: int) -> torch.nn.Parameter | None:
            return torch.nn.Parameter(layers.relax[j][0].expand(rows, -1, -1).clone()) if self.active[j] else None

        out_rows = out_rows if out_rows is not None else 2 * net.weights[-1].shape[0]
        self.output = [start(out_rows, j) for j in range(len(unstable))]
        self.hidden = [[start(2 * idx.shape[1], j) for j in range(k)] if idx is not None else []
                       for k, idx in enumerate(self.idx)]

    def cast(self, dtype: torch.dtype) -> _Slopes:
        """A copy with the current slopes, detached, in ``dtype``."""
        out = copy.copy(self)
        out.output = [None if p is None else p.detach().to(dtype) for p in self.output]
        out.hidden = [[None if p is None else p.detach().to(dtype) for p in row] for row in self.hidden]
        return out

    def parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in [*self.output, *(p for row in self.hidden for p in row)] if p is not None]

    def project(self) -> None:
        with torch.no_grad():
            for p in self.parameters():
                p.clamp_(0.0, 1.0)


def _optimised_layers(net: BoundNet, layers: _Layers, slopes: _Slopes) -> _Layers:
    """The hidden layers' bounds recomputed with ``slopes`` for their unstable neurons, each intersected with
    ``layers``' (sound bounds of the same boxes)."""
    w0, b0 = net.weights[0], net.biases[0]
    zc0 = torch.addmm(b0, layers.center, w0.T)
    pre_lower, pre_upper = [layers.pre_lower[0]], [layers.pre_upper[0]]
    relax = [layers.relax[0]]
    drifts: list[Tensor | float] = [0.0]
    for k in range(1, len(layers.pre_lower) + 1):
        drifts.append(drift(net, k, *ACTIVATIONS[net.activations[k - 1]].interval(pre_lower[-1], pre_upper[-1])))
        if k == len(layers.pre_lower):
            break
        lo, hi = interval_layer(net, k, pre_lower[-1], pre_upper[-1])
        lo, hi = torch.maximum(lo, layers.pre_lower[k]), torch.minimum(hi, layers.pre_upper[k])
        idx = slopes.idx[k]
        if idx is not None:
            current = _Layers(layers.center, layers.radius, tuple(pre_lower), tuple(pre_upper), (), tuple(relax))
            rows_relax = [_with_slopes(current, j, slopes.hidden[k][j], relax[j]) for j in range(k)]
            c_lo, c_hi = _rows_bound(net, k, rows_relax, idx, zc0, layers.radius, tuple(drifts))
            lo = lo.scatter(1, idx, torch.maximum(c_lo, lo.gather(1, idx)))
            hi = hi.scatter(1, idx, torch.minimum(c_hi, hi.gather(1, idx)))
        pre_lower.append(lo)
        pre_upper.append(hi)
        relax.append(ACTIVATIONS[net.activations[k]].relaxation(lo, hi))
    return _Layers(layers.center, layers.radius, tuple(pre_lower), tuple(pre_upper), layers.spreads, tuple(relax),
                   tuple(drifts))


def _split_terms(phases: tuple[Tensor, ...] | None, betas: list[torch.nn.Parameter | None]
                 ) -> tuple[Tensor | None, ...] | None:
    """beta-CROWN's terms for a domain's fixed ReLUs, per hidden layer (R, B, n_j): ``-beta`` on an active neuron
    (pre-activation >= 0 on the domain), ``+beta`` on an inactive one (<= 0), 0 on the others, ``beta >= 0``. On
    the domain each added term ``+-beta z`` is <= 0, so the bound of the row plus them, taken over the whole box,
    still bounds the row on the domain from below (Lagrangian relaxation of the split constraints)."""
    if phases is None:
        return None
    return tuple(None if b is None else b.clamp(min=0) * (-p.to(b.dtype)) for p, b in zip(phases, betas))


Warm = tuple[Tensor, Tensor]
"""alpha-CROWN's output-row parameters, each (rows, B, hidden neurons of every layer, concatenated): the lower
slopes and the beta split terms, as ``optimise`` ends with them; a branch-and-bound child starts from its parent's."""


def alpha_crown(net: BoundNet, lower: Tensor, upper: Tensor, known: tuple[tuple[Tensor, Tensor], ...] | None = None,
                iterations: int = ALPHA_ITERATIONS, lr: float = ALPHA_LR,
                phases: tuple[Tensor, ...] | None = None, hidden: bool = True, upper_only: bool = False
                ) -> LinearBounds:
    """``optimise``'s bounds (from CROWN's slopes and zero betas)."""
    return optimise(net, lower, upper, known, iterations, lr, phases, hidden, upper_only)[0]


def optimise(net: BoundNet, lower: Tensor, upper: Tensor, known: tuple[tuple[Tensor, Tensor], ...] | None = None,
             iterations: int = ALPHA_ITERATIONS, lr: float = ALPHA_LR,
             phases: tuple[Tensor, ...] | None = None, hidden: bool = True, upper_only: bool = False,
             warm: Warm | None = None) -> tuple[LinearBounds, Warm | None]:
    """CROWN bounds with the lower slope of every unstable ReLU a free parameter in [0, 1], per bound row, box and
    neuron, for the output rows and for every intermediate layer's bounds, optimised jointly by projected Adam on
    the sum of the output rows' bounds (alpha-CROWN). With ``phases`` (per hidden layer (B, n_k): +1 for a ReLU
    fixed active on the box's domain, -1 inactive, 0 free; ``known`` must then clamp their bounds at 0) the output
    rows also get beta-CROWN's split terms (``_split_terms``), optimised with the slopes. Any slope in [0, 1] and any
    beta >= 0 give sound bounds, and the bounds are recomputed with the final parameters and every margin, then
    intersected with CROWN's: soundness never depends on the optimisation having converged. ``hidden=False``
    keeps the intermediate layers' CROWN bounds and optimises the output rows' parameters only (cheaper: for the
    children of a branch and bound, whose ``known`` bounds come from their parent); ``upper_only`` bounds the rows
    from above only (half the work: what proving a property safe needs; the lower side is then IBP's). ``warm``
    starts the output rows' slopes and betas from given values (a parent domain's) instead of CROWN's and 0; the
    parameters the steps end with are returned beside the bounds (None where nothing was optimised)."""
    if len(net.weights) == 1 or not any(ACTIVATIONS[a].piecewise_linear for a in net.activations):
        return crown(net, lower, upper, known), None
    with torch.inference_mode(False), torch.enable_grad():
        lower, upper = lower.clone(), upper.clone()
        known = None if known is None else tuple((lo.clone(), hi.clone()) for lo, hi in known)
        phases = None if phases is None else tuple(p.clone() for p in phases)
        with torch.no_grad():
            layers = _hidden_layers(net, lower, upper, known, tighten=hidden)
            base = _assemble(net, layers, *_output_bound(net, layers, upper_only=upper_only))
        rows = (1 if upper_only else 2) * net.weights[-1].shape[0]
        # the steps run in float32 (twice the multiply-adds per second, half the memory): they only choose the
        # parameters, and the bounds are then recomputed with them in float64 with every margin
        net32, layers32 = cast(net, OPTIMISE_DTYPE), cast(layers, OPTIMISE_DTYPE)
        slopes = _Slopes(net32, layers32, hidden, rows)
        cuts = [0, *itertools.accumulate(w.shape[0] for w in net.weights[:-1])]
        if warm is not None:
            with torch.no_grad():
                for j, p in enumerate(slopes.output):
                    if p is not None:
                        p.copy_(warm[0][..., cuts[j]:cuts[j + 1]].to(OPTIMISE_DTYPE))
        betas = [] if phases is None else [
            torch.nn.Parameter(torch.zeros(rows, *p.shape, dtype=OPTIMISE_DTYPE) if warm is None else
                               warm[1][..., cuts[j]:cuts[j + 1]].to(OPTIMISE_DTYPE).clone())
            if bool((p != 0).any()) else None for j, p in enumerate(phases)]
        params = slopes.parameters() + [b for b in betas if b is not None]
        if not params:
            return base, None

        def bound_with(on: BoundNet, current: _Layers, slopes: _Slopes, betas: list[Tensor | None]
                       ) -> tuple[Tensor, Tensor, Tensor, list[Tensor]]:
            out = tuple(None if p is None else _with_slopes(current, j, p)[0] for j, p in enumerate(slopes.output))
            return _output_bound(on, current, out, _split_terms(phases, betas), upper_only)

        def hidden_layers(on: BoundNet, start: _Layers, slopes: _Slopes) -> _Layers:
            return _optimised_layers(on, start, slopes) if hidden else start

        opt = Adam(params, lr)
        for _ in range(iterations):
            bound = bound_with(net32, hidden_layers(net32, layers32, slopes), slopes, betas)[0]
            opt.step(list(torch.autograd.grad(-bound.sum(), params)))
            slopes.project()
        with torch.no_grad():
            final = slopes.cast(DTYPE)
            final_betas = [None if b is None else b.detach().to(DTYPE) for b in betas]
            current = hidden_layers(net, layers, final)
            optimised = _assemble(net, current, *bound_with(net, current, final, final_betas))
            batch = lower.shape[0]
            ended = tuple(torch.cat([torch.zeros(rows, batch, cuts[j + 1] - cuts[j], dtype=OPTIMISE_DTYPE)
                                     if p is None else p.detach() for j, p in enumerate(group)], -1)
                          for group in (slopes.output, [None] * len(cuts[1:]) if phases is None else betas))
    return LinearBounds(**{**optimised.__dict__, "lower": torch.maximum(optimised.lower, base.lower),
                           "upper": torch.minimum(optimised.upper, base.upper)}), ended
