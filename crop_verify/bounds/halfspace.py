"""Rigorous volumes of half-spaces of the unit cube: the share of a box where a linear bound is non-negative, which
gives an undecided box partial credit (exact where the network is affine on the box)."""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from crop_verify.bounds.rounding import DTYPE, UNIT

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
    x = (tp.unsqueeze(-1) - corner).clamp_(min=0)
    weights = torch.where(valid, signs, 0.0)  # (N, 1, 2^k): each vertex's sign, 0 where it is not a vertex
    alternating = (_power(x, kr.unsqueeze(-1), k) * weights).sum(-1)
    denom = _FACTORIALS[kr.long()] * torch.where(active, a, 1.0).prod(-1, keepdim=True)
    cdf = alternating / denom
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
    with a relative error below k units of roundoff either way. ``x`` may be overwritten."""
    if not bool((exponent == k).all()):
        return x.pow(exponent)
    if k and k & (k - 1) == 0:  # a power of two: square in place
        while k > 1:
            x.mul_(x)
            k >>= 1
        return x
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


SIDES = ("both", "lower", "upper")
"""Which bounds ``halfspace_share`` tightens: both, or only the lower (upper) one, at half the cost."""


def halfspace_share(coef: Tensor, offset: Tensor, ks: tuple[int, ...] = (1, 4, 8), side: str = "both"
                    ) -> tuple[Tensor, Tensor]:
    """Rigorous bounds [lo, hi] on the share of the unit cube [0,1]^d where ``coef . t + offset >= 0``.

    For each k in ``ks``, the k largest coefficients are handled exactly by inclusion-exclusion; the sum rho of
    the other terms is bounded two ways, keeping the tightest result: by its range [0, R] (sound by
    monotonicity), and by its sub-Gaussian tails around R/2, P(|rho - R/2| >= s) <= exp(-6 s^2 / sum a_j^2) each
    side (a uniform on [0, a] has E exp(l (U - a/2)) = sinh(x)/x <= exp(x^2/6), x = l a / 2), which wins when
    many small coefficients remain; the largest k tries only the range and the deviation that was best for the
    previous k (any deviation is valid; this only saves work). ``coef`` (N, d), ``offset`` (N,). Exact (up to
    rounding) when at most ``max(ks)`` coefficients are nonzero. ``side`` "lower" ("upper") tightens only that
    bound, the costly part of the work (the other stays the sound 0/1 range bound): the counting search needs the
    lower share of a lower linear bound and the upper share of an upper one, never the other two.
    """
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    want_lo, want_hi = side != "upper", side != "lower"
    d = coef.shape[1]
    a = coef.abs()
    tau = -(offset + coef.clamp(max=0).sum(-1))
    total = a.sum(-1)
    lo = (tau <= 0).to(DTYPE)
    hi = (tau <= total * (1 + (d + 4) * 2 * UNIT)).to(DTYPE)
    open_rows = (lo != hi).nonzero().squeeze(1)  # the others are decided by the range: share exactly 0 or 1
    if d == 0 or open_rows.numel() == 0:
        return lo, hi
    lo[open_rows], hi[open_rows] = _tightened(a[open_rows], tau[open_rows], ks, want_lo, want_hi)
    return lo, hi


def _tightened(a: Tensor, tau: Tensor, ks: tuple[int, ...], want_lo: bool, want_hi: bool) -> tuple[Tensor, Tensor]:
    """``halfspace_share``'s bounds for rows that the range leaves open (``0 < tau < total``), from the absolute
    coefficients ``a`` (N, d) and the threshold ``tau`` (N,) on ``sum_j a_j t_j``."""
    d = a.shape[1]
    lo, hi = torch.zeros_like(tau), torch.ones_like(tau)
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
            base = tau - rest / 2
            thresholds = ([base + shift_lo] if want_lo else []) + ([base - shift_hi] if want_hi else [])
            t_lo, t_hi = _uniform_sum_tail(top, torch.cat(thresholds, -1))
            t_lo, t_hi = t_lo[:, :c] - fail_lo, t_hi[:, -c:] + fail_hi
            if c == shift.shape[1]:
                zero = torch.zeros_like(tau, dtype=torch.int64)
                pick_lo = torch.cat([zero, t_lo.argmax(-1, keepdim=True)], -1)
                pick_hi = torch.cat([zero, t_hi.argmin(-1, keepdim=True)], -1)
            t_lo, t_hi = t_lo.amax(-1), t_hi.amin(-1)
        else:
            t_lo, t_hi = (t[:, 0] for t in _uniform_sum_tail(top, tau))
        if want_lo:
            lo = torch.maximum(lo, t_lo)
        if want_hi:
            hi = torch.minimum(hi, t_hi)
    return lo, hi


def exact_share_possible(coef: Tensor, ks: tuple[int, ...] = (1, 4, 8)) -> Tensor:
    """Whether ``halfspace_share`` handles every nonzero coefficient of a row exactly (N,)."""
    return (coef != 0).sum(-1) <= max(ks)

