"""CROWN: linear bounds on every spec row of a batch of boxes by back-substitution through the activations'
linear relaxations, every intermediate layer bounded by CROWN too (and by IBP), each bound sound in float64."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds.activations import ACTIVATIONS, Relaxation, relaxation_gap
from crop_verify.bounds.interval import IntervalBounds, clip, interval_layer
from crop_verify.bounds.net import BoundNet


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


def _unstable_rows(net: BoundNet, k: int, relax: list[Relaxation], lo: Tensor, hi: Tensor, zc0: Tensor,
                   radius: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """CROWN bounds for the neurons of layer ``k`` that the interval bounds ``lo, hi`` (B, n) leave unstable.

    A stable neuron's relaxation is exact whatever its bounds, so only the unstable ones need the costly
    back-substitution: each box gathers its own (padded to the chunk's largest count). Returns the tightened
    bounds and the per-dimension spread (B, n, d) of the neurons bounded (zero for the others).
    """
    batch, d = radius.shape
    unstable = ACTIVATIONS[net.activations[k]].inexact(lo, hi)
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
        lo0, hi0 = clip(net, 0, zc0 - zr0, zc0 + zr0)
        c_lo, c_hi = b0 - net.interval_error[0], b0 + net.interval_error[0]
        return LinearBounds(lo0, hi0, (), (), w0.expand(batch, -1, -1), c_lo.expand(batch, -1),
                            w0.expand(batch, -1, -1), c_hi.expand(batch, -1), (), (), ())
    lo0, hi0 = clip(net, 0, zc0 - zr0, zc0 + zr0)
    if known is not None:
        lo0, hi0 = torch.maximum(lo0, known[0][0]), torch.minimum(hi0, known[0][1])
    pre_lower, pre_upper = [lo0], [hi0]
    spreads: list[Tensor | None] = [None]
    relax = [ACTIVATIONS[net.activations[0]].relaxation(lo0, hi0)]
    for k in range(1, last):
        lo, hi = interval_layer(net, k, pre_lower[-1], pre_upper[-1])
        if known is not None:
            lo, hi = torch.maximum(lo, known[k][0]), torch.minimum(hi, known[k][1])
        unstable = int(ACTIVATIONS[net.activations[k]].inexact(lo, hi).sum(-1).max())
        if k == 1 and ACTIVATIONS[net.activations[0]].piecewise_linear and 2 * unstable > lo.shape[1]:
            crown_lo, crown_hi, spread = _first_layer_rows(net, relax[0], zc0, radius)
            lo, hi, spread = torch.maximum(lo, crown_lo.T), torch.minimum(hi, crown_hi.T), spread.transpose(0, 1)
        else:
            lo, hi, spread = _unstable_rows(net, k, relax, lo, hi, zc0, radius)
        pre_lower.append(lo)
        pre_upper.append(hi)
        spreads.append(spread)
        relax.append(ACTIVATIONS[net.activations[k]].relaxation(lo, hi))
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
    ilo, ihi = interval_layer(net, last, pre_lower[-1], pre_upper[-1])
    return LinearBounds(
        lower=torch.maximum(bound[:m].T, ilo), upper=torch.minimum(-bound[m:].T, ihi),
        pre_lower=tuple(pre_lower), pre_upper=tuple(pre_upper),
        lower_A=coef[:m].transpose(0, 1), lower_c=offset[:m].T,
        upper_A=-coef[m:].transpose(0, 1), upper_c=-offset[m:].T,
        pre_spread=tuple(spreads), relu_coef=tuple(c.transpose(0, 1) for c in relu_coef[::-1]),
        gap=tuple(relaxation_gap(r, lo, hi) for r, lo, hi in zip(relax, pre_lower, pre_upper)))


