"""Safe slabs: the end slices of a box on which the rows' linear upper bounds refute every open group.

A group of spec rows is unsafe only where each of its rows is >= 0. Row ``j``'s sound linear upper bound
``u_j(x) = a_j . x + c_j`` has its maximum ``top_j`` over the box at a corner; moving coordinate ``i`` away from that
corner by ``t`` lowers it by ``|a_ji| t``. So wherever ``x_i`` is more than ``top_j / |a_ji|`` from the corner's
end of side ``i``, ``u_j < 0``: the group cannot be reached there. Cut at a power of two of the side, the removed
slice and the kept box stay dyadic (``2^-k`` of the side, ``k`` "levels"), so the search's exact volume accounting
by depth still holds: the removed part of a box at depth ``D`` cut by ``K`` levels in all is ``K`` dyadic boxes, at
depths ``D + 1 .. D + K``, each certified safe, and the kept box is at depth ``D + K``. Cuts in several dimensions
hold together, as each slice is certified on the whole box. Measured on ACAS Xu N4_2 property 2 after 15 s of
input splitting: a third of the open boxes lose at least half their volume this way, and two thirds of those are
decided when their kept box is bounded again (docs/verifier.md, "Safe slabs").
"""

from __future__ import annotations

import torch
from torch import Tensor

from crop_verify.bounds.rounding import gamma

MAX_LEVELS = 30
"""Halvings of one side at most per cut (the kept side must stay wide enough for exact midpoints)."""


def safe_levels(coef: Tensor, offset: Tensor, lo: Tensor, hi: Tensor, groups: int, rows: int, open_groups: Tensor,
                min_width: float) -> tuple[Tensor, Tensor]:
    """Per box and dimension (B, d): how many halvings ``k`` of the side may be cut away, certified free of every
    open group's unsafe points, and from which end (True: the low end goes, the top ``2^-k`` of the side is kept).

    ``coef`` (B, m, d) and ``offset`` (B, m) are the rows' sound linear upper bounds on the boxes ``lo, hi`` (B, d),
    ``m = groups x rows``; ``open_groups`` (B, groups) marks the groups not yet refuted (a refuted group constrains
    nothing; a box without an open group gets no cut, as it is safe already). Sound in float64: every comparison
    carries the rounding bound of the maximum it uses, and a cut is kept only if it passes in the rounded-up
    direction.
    """
    batch, m, d = coef.shape
    width = hi - lo
    corner = torch.maximum(coef * lo[:, None], coef * hi[:, None])  # (B, m, d): each term's maximum
    scale = torch.maximum(lo.abs(), hi.abs())[:, None] * coef.abs()
    top = corner.sum(-1) + offset
    top = top + 2 * gamma(2 * (d + 1) + 4) * (scale.sum(-1) + offset.abs())  # (B, m), rounded up
    reach = coef.abs() * width[:, None]  # (B, m, d): how far u_j falls across the whole side
    positive = top > 0  # a row whose top is <= 0 refutes its group on the whole box: no cut needed
    ratio = torch.where(positive[..., None] & (reach > 0), reach / top[..., None], 0.0)
    levels = torch.floor(torch.log2(ratio.clamp(min=1.0))).clamp(max=MAX_LEVELS)
    # The cut holds where the kept part still reaches top: reach 2^-k (1 - 2^-50) >= top (the product's rounding).
    holds = torch.ldexp(reach, -levels.to(torch.int64)) * (1 - 2.0 ** -50) >= top[..., None]
    levels = torch.where(holds, levels, levels - 1).clamp(min=0)
    room = torch.floor(torch.log2(width / min_width)).clamp(min=0)  # halvings that keep the side >= min_width
    levels = torch.minimum(levels, room[:, None])
    low_end = coef > 0  # u_j grows with x_i: the low end of side i goes
    per_group = lambda side: torch.where(side, levels, 0.0).view(batch, groups, rows, d).amax(2)  # noqa: E731
    low, high = per_group(low_end), per_group(coef < 0)  # (B, groups, d): each group's best cut from either end
    closed = ~open_groups[..., None]
    low = torch.where(closed, torch.inf, low).amin(1)
    high = torch.where(closed, torch.inf, high).amin(1)
    any_open = open_groups.any(-1, keepdim=True)
    low, high = torch.where(any_open, low, 0.0), torch.where(any_open, high, 0.0)
    cut_low = low >= high
    return torch.where(cut_low, low, high).to(torch.int64), cut_low


def cut_boxes(coef: Tensor, offset: Tensor, lo: Tensor, hi: Tensor, groups: int, rows: int, open_groups: Tensor,
              min_width: float) -> tuple[Tensor, Tensor, Tensor]:
    """The kept boxes (B, d) after ``safe_levels``'s cuts, and the halvings cut in all (B,): a box's removed part is
    that many dyadic boxes, each certified free of every open group. (Cutting the kept box again with the same
    bounds gains nothing: a cut keeps the end where its row is largest, so no row's maximum falls; measured on ACAS
    Xu N4_2 property 2, the same boxes to the last.)"""
    levels, cut_low = safe_levels(coef, offset, lo, hi, groups, rows, open_groups, min_width)
    kept = torch.ldexp(hi - lo, -levels)
    return torch.where(cut_low, hi - kept, lo), torch.where(cut_low, hi, lo + kept), levels.sum(-1)
