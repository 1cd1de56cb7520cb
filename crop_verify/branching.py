"""Branching rules: which input dimension each undecided box is bisected on. Pure functions of a bound batch.

``widest`` takes the largest side in input units (a baseline); ``influence`` the side times the |coefficient| of
the undecided rows' linear bounds (or, for interval bounds, a sensitivity bound); ``smart`` adds to influence each
unstable ReLU's relaxation gap times its |coefficient| in those rows' bounds, credited to the input dimensions by
their share of that neuron's pre-activation range. docs/verifier.md explains why the last term matters.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crop_verify.bounds import DTYPE, BoundNet, IntervalBounds, LinearBounds, sensitivity


def relu_credit(net: BoundNet, b: LinearBounds, rows: Tensor, width: Tensor) -> Tensor:
    """Per box and dimension (B, d): each unstable ReLU's gap, weighted by its |coefficient| in the bounds of
    ``rows`` (B, 2m: lower then upper bounds), spread over the dimensions by their share of its pre-activation
    range (|coefficient| x side)."""
    radius = width / 2
    credit = torch.zeros_like(width)
    abs_w0 = net.abs_weights[0]
    for k, (gap, coef) in enumerate(zip(b.gap, b.relu_coef)):
        score = gap * torch.einsum("br,brn->bn", rows, coef.abs())
        if k == 0:
            norm = radius @ abs_w0.T
            credit += radius * (torch.where(norm > 0, score / norm, 0.0) @ abs_w0)
        else:
            spread = b.pre_spread[k]
            norm = spread.sum(-1)
            credit += torch.einsum("bn,bnd->bd", torch.where(norm > 0, score / norm, 0.0), spread)
    return credit


def split_dims(rule: str, net: BoundNet, b: IntervalBounds, need: Tensor, width: Tensor, splittable: Tensor,
               root_width: Tensor) -> Tensor:
    """The dimension (B,) to bisect each box on by branching ``rule``, never an unsplittable one.

    ``need`` (B, m) marks the rows still undecided on each box, ``width`` (B, d) its sides in unit coordinates,
    ``root_width`` (d,) the root box's sides in input units. Boxes without an informative score fall back to
    the widest side.
    """
    if width.shape[1] == 0:
        return torch.zeros(width.shape[0], dtype=torch.int64)
    widest = torch.where(splittable, width * root_width, -1.0)
    if rule == "widest" or not bool(need.any()):
        return widest.argmax(-1)
    rows = need.to(DTYPE)
    if isinstance(b, LinearBounds):
        score = torch.einsum("bm,bmd->bd", rows, b.lower_A.abs() + b.upper_A.abs()) * width
        if rule == "smart":
            score = score + relu_credit(net, b, torch.cat([rows, rows], -1), width)
    else:
        score = torch.einsum("bm,bmd->bd", rows, sensitivity(net, b.pre_upper)) * width
    score = torch.where(splittable, score, -1.0)
    return torch.where(score.amax(-1) > 0, score.argmax(-1), widest.argmax(-1))
