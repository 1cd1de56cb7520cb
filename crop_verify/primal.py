"""Candidate counterexamples from bounds, as alpha-beta-CROWN checks its bounds' primal points.

A bounded box (or ReLU-split domain) proposes the corner that maximises the linear upper bound of its worst clause's
binding row. Where the network is nearly affine on the box, that corner is nearly the clause's maximiser, so a
search looking for a proof finds the violations that gradient attacks miss. Candidates are only candidates: checked
here in the float64 network, then confirmed by the caller on the model as given.
"""

from __future__ import annotations

import torch
from torch import Tensor

from crop_verify.bounds import DTYPE, BoundNet, LinearBounds


def candidates(b: LinearBounds, groups: int, rows: int, lo: Tensor | float = 0.0, hi: Tensor | float = 1.0
               ) -> Tensor:
    """Per box ``[lo, hi]`` (unit coordinates, (B, d) or scalars) the corner (B, d) that maximises the linear upper
    bound of its worst clause's binding row (the clause closest to unsafe, its row with the lowest upper bound)."""
    batch = b.upper.shape[0]
    upper = b.upper.view(batch, groups, rows)
    clause = upper.amin(-1).argmax(-1)
    row = upper[torch.arange(batch), clause].argmin(-1)
    coef = b.upper_A[torch.arange(batch), clause * rows + row]
    return torch.where(coef > 0, torch.as_tensor(hi, dtype=DTYPE), torch.as_tensor(lo, dtype=DTYPE))


def unsafe(net: BoundNet, u: Tensor, groups: int, rows: int) -> Tensor:
    """Which points of ``u`` (N, d) have every spec row >= 0 in some clause in the float64 network: (N,) bool."""
    return (net.forward(u).view(len(u), groups, rows) >= 0).all(-1).any(-1)


def unsafe_points(net: BoundNet, u: Tensor, groups: int, rows: int) -> Tensor:
    """The points of ``u`` (N, d) that ``unsafe`` keeps."""
    return u[unsafe(net, u, groups, rows)]
