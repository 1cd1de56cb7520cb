"""alpha-CROWN on the boxes CROWN nearly decides: what a decision search spends on the boxes it would split.

A clause group (the rows of one conjunction of the unsafe region) is refuted on a box as soon as one of its rows is
certainly negative there. Where CROWN leaves a group open but one of its rows' upper bounds is within 0.3 of its
range above 0 (the last of ``BANDS``), the box's rows get their ReLU lower slopes optimised (``linear.optimise``,
upper bounds only, from the CROWN bounds of the same box), all such boxes of a search step in one optimisation, in
the bands that pay in the search. On ACAS Xu N4_2 property 2 the proof then takes 8,478 boxes instead of 70,600. The
optimised bounds are sound whatever the optimisation reached (see ``optimise``), and they replace CROWN's only where
tighter.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from crop_verify.bounds.linear import LinearBounds, optimise
from crop_verify.bounds.net import BoundNet

BANDS = (0.02, 0.05, 0.1, 0.2, 0.3)
"""Upper edges of the bands of ``nearness``: a box's smallest open-group row upper bound as a share of that row's
CROWN range ``upper - lower`` (a box above the last edge is never refined)."""
MIN_RATE = 0.2
PROBE = 64
EXPLORE = 8
MEMORY = 0.9
"""A band is refined in full while at least ``MIN_RATE`` of its refined boxes end safe (a rate over the search's
steps so far, each step's weight ``MEMORY`` times the next one's, judged once ``PROBE`` boxes weigh in), else one box
in ``EXPLORE`` (so that the rate follows the search as its boxes shrink). Measured (share of refined boxes that end
safe, by band): ACAS Xu N4_2 property 2 0.99 / 0.89 / 0.77 / 0.46 / 0.24, where refining every band proves it with
7,622 boxes instead of 70,600 (0.1 of the range alone: 41,052); N3_3 property 2 0.86 / 0.55 / 0.30 / 0.04 / 0.00,
where the last two bands cost more than the splits they save; N1_1 property 6 0.09-0.17 in every band."""
MIN_BOXES = 16
"""Fewer boxes to refine in a step are left to splitting: an optimisation costs about 50 ms however few its boxes (on
ACAS Xu: 54 ms for 1 box, 93 ms for 64, against 9 and 20 ms for CROWN)."""
GROUP_BYTES = 256 << 20
"""About the memory the CROWN bounds of the boxes refined together may take (``Refiner.boxes_per_call``): a whole
search step of ACAS Xu's boxes (4,096 of 40 kB), fewer of wider networks'."""
ITERATIONS = 10
"""alpha-CROWN steps (N4_2 property 2, every open box refined: 5 steps 20,554 boxes, 10 steps 7,565, 20 steps 6,733;
the time least at 10)."""


def nearness(b: LinearBounds, groups: int, rows: int) -> Tensor:
    """Per box (B,): the smallest ``upper / (upper - lower)`` over the rows of the groups no row refutes; +inf for
    boxes with no such group or certified violating."""
    batch = b.upper.shape[0]
    upper, lower = b.upper.view(batch, groups, rows), b.lower.view(batch, groups, rows)
    share = torch.nan_to_num(upper / (upper - lower), nan=torch.inf)  # 0 / 0: a row known exactly
    share = share.masked_fill((upper < 0).any(-1, keepdim=True), torch.inf)
    violating = (lower >= 0).all(-1).any(-1)
    return share.amin(-1).amin(-1).masked_fill(violating, torch.inf)


class Refiner:
    """alpha-CROWN for one decision search, on the bands of nearness that have paid in it so far."""

    def __init__(self, net: BoundNet, groups: int, rows: int) -> None:
        self.net, self.groups, self.rows = net, groups, rows
        neurons, m = sum(w.shape[0] for w in net.weights[:-1]), net.weights[-1].shape[0]
        self.boxes_per_call = max(1, GROUP_BYTES // (8 * neurons * (2 * m + net.input_size + 6)))
        """Boxes whose CROWN bounds are held at once for one call (each holds ``relu_coef``, ``pre_spread`` and a
        few more per neuron)."""
        self.refined = torch.zeros(len(BANDS), dtype=torch.float64)
        self.safe = torch.zeros(len(BANDS), dtype=torch.float64)

    def _band(self, b: LinearBounds) -> Tensor:
        """Per box its band (an index into ``BANDS``), -1 where it is not to be refined."""
        band = torch.bucketize(nearness(b, self.groups, self.rows), torch.tensor(BANDS, dtype=b.upper.dtype),
                               right=True)
        paying = torch.cat([(self.refined < PROBE) | (self.safe >= MIN_RATE * self.refined), torch.tensor([False])])
        explore = (band < len(BANDS)) & (torch.arange(band.shape[0]) % EXPLORE == 0)
        return torch.where(paying[band] | explore, band, -1)

    def __call__(self, bounds: list[LinearBounds], lows: list[Tensor], highs: list[Tensor]) -> list[LinearBounds]:
        """The CROWN bounds ``bounds`` of the chunks of boxes ``lows, highs`` with the upper bounds and upper linear
        functions of the boxes to refine replaced by alpha-CROWN's where tighter, row by row."""
        self.refined *= MEMORY
        self.safe *= MEMORY
        bands = [self._band(b) for b in bounds]
        picks = [(band >= 0).nonzero().squeeze(1) for band in bands]
        if sum(p.numel() for p in picks) < MIN_BOXES:
            return bounds
        lo = torch.cat([low[p] for low, p in zip(lows, picks)])
        hi = torch.cat([high[p] for high, p in zip(highs, picks)])
        known = tuple((torch.cat([b.pre_lower[k][p] for b, p in zip(bounds, picks)]),
                       torch.cat([b.pre_upper[k][p] for b, p in zip(bounds, picks)]))
                      for k in range(len(bounds[0].pre_lower)))
        tight, _ = optimise(self.net, lo, hi, known, ITERATIONS, hidden=False, upper_only=True)
        out, start = [], 0
        for b, p, band in zip(bounds, picks, bands):
            upper, upper_a, upper_c = (t[start:start + p.numel()] for t in (tight.upper, tight.upper_A, tight.upper_c))
            start += p.numel()
            better = upper < b.upper[p]
            refined = replace(b, upper=b.upper.index_put((p,), torch.minimum(upper, b.upper[p])),
                              upper_A=b.upper_A.index_put((p,), torch.where(better[..., None], upper_a, b.upper_A[p])),
                              upper_c=b.upper_c.index_put((p,), torch.where(better, upper_c, b.upper_c[p])))
            safe = (refined.upper[p].view(-1, self.groups, self.rows) < 0).any(-1).all(-1)
            self.refined += torch.bincount(band[p], minlength=len(BANDS))
            self.safe += torch.bincount(band[p][safe], minlength=len(BANDS))
            out.append(refined)
        return out
