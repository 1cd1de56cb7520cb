"""Refuting a conjunction of rows on a box by a convex combination of their linear upper bounds.

A group of spec rows is unsafe where every row is >= 0. With sound linear upper bounds ``u_i(x) >= r_i(x)`` on a box,
the group is refuted on a single row when some ``u_i < 0`` on the whole box. That misses boxes that the rows cover
only together (in one part of the box row 1 is negative, in the other row 2: a forbidden action beaten by "left" in
one half of the box and by "right" in the other). For any weights
``lam >= 0`` summing to 1, ``sum_i lam_i u_i(x) < 0`` at every ``x`` of the box means some ``r_i(x) < 0`` at every
``x``: the group is refuted. The best weights solve ``min_lam max_x sum_i lam_i u_i(x)``, which by LP duality equals
``max_x min_i u_i(x)``: exactly what the rows' linear bounds can refute. A few steps of exponentiated gradient pick
the weights; soundness never depends on them, only on the final float64 evaluation and its rounding bound.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crop_verify.bounds.rounding import gamma

STEPS = 24
"""Exponentiated-gradient steps on the weights (the objective is convex and piecewise linear in them)."""
RATE = 1.0
"""The step, in units of the spread of the rows' values at the current maximiser."""


def combined_maximum(coef: Tensor, offset: Tensor, lam: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Upper bound of ``max_x sum_i lam_i (coef_i . x + offset_i)`` over the box ``[lo, hi]``, sound in float64, and
    the corner that attains it (before rounding).

    ``coef`` (N, R, d), ``offset`` (N, R), ``lam`` (N, R) non-negative, ``lo``/``hi`` (N, d).
    """
    a = (lam.unsqueeze(-1) * coef).sum(1)
    corner = torch.where(a >= 0, hi, lo)
    value = (a * corner).sum(-1) + (lam * offset).sum(-1)
    rows, d = coef.shape[1], coef.shape[2]
    scale = torch.maximum(lo.abs(), hi.abs())
    size = (lam.unsqueeze(-1) * coef.abs()).sum(1)
    error = 2 * gamma(2 * (rows + d) + 4) * ((size * scale).sum(-1) + (lam * offset.abs()).sum(-1))
    return value + error, corner


def _feasible(coef: Tensor, offset: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """(N,) whether the box centre or a row's own maximising corner has every upper bound >= 0: then no weights
    refute the group, and the optimisation is skipped."""
    corners = torch.where(coef >= 0, hi.unsqueeze(1), lo.unsqueeze(1))  # (N, R, d): each row's maximiser
    points = torch.cat([((lo + hi) / 2).unsqueeze(1), corners], 1)
    values = torch.einsum("nrd,npd->npr", coef, points) + offset.unsqueeze(1)
    return (values.amin(-1) >= 0).any(-1)


def refuted(coef: Tensor, offset: Tensor, lo: Tensor, hi: Tensor, steps: int = STEPS) -> Tensor:
    """(N,) whether some convex combination of the upper bounds ``coef_i . x + offset_i`` ((N, R, d), (N, R)) is
    negative on the whole box ``[lo, hi]`` (N, d): then at every point of the box some row is negative."""
    out = torch.zeros(offset.shape[0], dtype=torch.bool)
    todo = (~_feasible(coef, offset, lo, hi)).nonzero().squeeze(1)
    if todo.numel() == 0:
        return out
    coef, offset, lo, hi = coef[todo], offset[todo], lo[todo], hi[todo]
    n, rows = offset.shape
    lam = torch.full((n, rows), 1.0 / rows, dtype=coef.dtype)
    for _ in range(steps):
        value, corner = combined_maximum(coef, offset, lam, lo, hi)
        rows_at = torch.einsum("nrd,nd->nr", coef, corner) + offset  # the subgradient: each row at the maximiser
        # Refuted (a combination negative on the box), or never refutable (a point of the box where every upper
        # bound is >= 0): either way its search is over, and it leaves the batch.
        ended = (value < 0) | (rows_at.amin(-1) >= 0)
        out[todo[value < 0]] = True
        if bool(ended.any()):
            keep = ~ended
            todo, coef, offset, lo, hi = todo[keep], coef[keep], offset[keep], lo[keep], hi[keep]
            lam, rows_at = lam[keep], rows_at[keep]
            if todo.numel() == 0:
                return out
        spread = (rows_at.amax(-1) - rows_at.amin(-1)).clamp(min=torch.finfo(coef.dtype).tiny)
        lam = lam * torch.exp(-RATE * (rows_at - rows_at.amin(-1, keepdim=True)) / spread.unsqueeze(-1))
        lam = lam / lam.sum(-1, keepdim=True)
    value, _ = combined_maximum(coef, offset, lam, lo, hi)
    out[todo[value < 0]] = True
    return out


def refuted_groups(upper_A: Tensor, upper_c: Tensor, lo: Tensor, hi: Tensor, groups: int, rows: int,
                   candidates: Tensor) -> Tensor:
    """(B, G) the groups among ``candidates`` (B, G) that a convex combination of their rows' linear upper bounds
    (``upper_A`` (B, G * R, d), ``upper_c`` (B, G * R), sound on the box ``[lo, hi]`` (B, d) or on part of it)
    refutes on the whole box (``refuted``)."""
    out = torch.zeros_like(candidates)
    if rows < 2:
        return out
    k, g = candidates.nonzero(as_tuple=True)
    if k.numel():
        batch = upper_A.shape[0]
        cut = refuted(upper_A.view(batch, groups, rows, -1)[k, g], upper_c.view(batch, groups, rows)[k, g],
                      lo[k], hi[k])
        out[k[cut], g[cut]] = True
    return out
