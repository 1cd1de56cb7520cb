"""Interval bound propagation (IBP): both ends of every layer of a batch of boxes from one matrix product per layer."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds.activations import ACTIVATIONS
from crop_verify.bounds.net import BoundNet, drift


@dataclass(frozen=True)
class IntervalBounds:
    """Bounds on a batch of B boxes: spec rows ``lower <= f <= upper`` (B, m), pre-activations per hidden layer."""

    lower: Tensor
    upper: Tensor
    pre_lower: tuple[Tensor, ...]
    pre_upper: tuple[Tensor, ...]


def ibp(net: BoundNet, lower: Tensor, upper: Tensor) -> IntervalBounds:
    """Interval bound propagation: ``[lo, hi] @ [[W+, W-], [W-, W+]]^T + b -+ err`` gives both ends of a layer in
    one product (the rounding margin is in the bias), clipped to the root bounds."""
    bounds = torch.cat([lower, upper], dim=1)
    pre_lower, pre_upper = [], []
    last = len(net.weights) - 1
    for i, (mat, bias, (clip_lo, clip_hi)) in enumerate(zip(net.interval_weights, net.interval_biases,
                                                           net.interval_clip)):
        z = torch.addmm(bias, bounds, mat)
        n = z.shape[1] // 2
        if net.drift_matrix[i] is not None:
            moved = drift(net, i, bounds[:, :bounds.shape[1] // 2], bounds[:, bounds.shape[1] // 2:])
            z = z + torch.cat([-moved, moved], 1)
        z = z.clamp_(min=clip_lo, max=clip_hi)
        if i == last:
            return IntervalBounds(z[:, :n], z[:, n:], tuple(pre_lower), tuple(pre_upper))
        pre_lower.append(z[:, :n])
        pre_upper.append(z[:, n:])
        act = ACTIVATIONS[net.activations[i]]
        bounds = act.value(z) if act.piecewise_linear else torch.cat(act.interval(z[:, :n], z[:, n:]), 1)
    raise AssertionError("unreachable")


def clip(net: BoundNet, k: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound bounds of layer ``k`` intersected with the root bounds (also sound), which bounds every magnitude."""
    return torch.maximum(lo, net.root_lower[k]), torch.minimum(hi, net.root_upper[k])


def interval_layer(net: BoundNet, k: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound IBP bounds of layer ``k``'s pre-activations from those of layer ``k - 1``, clipped to the root."""
    a_lo, a_hi = ACTIVATIONS[net.activations[k - 1]].interval(lo, hi)
    center = torch.addmm(net.biases[k], (a_lo + a_hi) / 2, net.weights[k].T)
    rad = ((a_hi - a_lo) / 2) @ net.abs_weights[k].T + net.interval_error[k] + drift(net, k, a_lo, a_hi)
    return clip(net, k, center - rad, center + rad)


def sensitivity(net: BoundNet, pre_upper: tuple[Tensor, ...]) -> Tensor:
    """Upper bounds (B, m, d) on |d f_r / d u_j| over each box, from IBP's pre-activation bounds (dead ReLUs cut)."""
    coef = net.abs_weights[-1].unsqueeze(0)
    for j in range(len(pre_upper) - 1, -1, -1):
        slope = ACTIVATIONS[net.activations[j]].slope_bound(pre_upper[j]).to(coef.dtype)
        coef = (coef * slope.unsqueeze(1)) @ net.abs_weights[j]
    return coef.expand(pre_upper[0].shape[0] if pre_upper else 1, -1, -1)


