"""Bound rules as the branch-and-bound driver sees them (``RULES``), and ``decide_boxes``, which composes them on
many boxes of one network at once (the trainer's penalties and the verifier's first pass over a property set)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from crop_verify.bounds.interval import IntervalBounds, ibp
from crop_verify.bounds.linear import alpha_crown, crown
from crop_verify.bounds.net import BoundNet
from crop_verify.network import Network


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


COUNTING_ITERATIONS = 5
"""alpha-CROWN's steps per chunk of boxes when it is the search's rule: every box of a counting search is bounded
once, so a few steps, from CROWN's slopes, are what pays."""

RULES = {
    "ibp": BoundRule("ibp", lambda net, lower, upper, known: ibp(net, lower, upper), linear=False,
                     uses_known=False, chunk=4096),
    "crown": BoundRule("crown", crown, linear=True, uses_known=True, chunk=256),
    "alpha-crown": BoundRule("alpha-crown", lambda net, lower, upper, known: alpha_crown(
        net, lower, upper, known, iterations=COUNTING_ITERATIONS), linear=True, uses_known=True, chunk=64),
}
"""By the names of ``registry.BOUNDS``."""


DECIDE_RULES = ("ibp", "crown")
"""The rules ``decide_boxes`` applies in turn, each only to the boxes the ones before leave undecided: intervals (a
fifth of CROWN's cost) on every box, then CROWN (never looser: it intersects its own bounds with the intervals)."""


def decide_boxes(net: Network, lower: np.ndarray, upper: np.ndarray, forbidden: np.ndarray,
                 rules: tuple[str, ...] = DECIDE_RULES, semantics: str = "float64") -> tuple[np.ndarray, np.ndarray]:
    """Boxes (R, n) on which the argmax is certainly never (``safe``) or always (``violated``) a forbidden action
    (``forbidden`` (R, A) bool), ties unsafe: sound bounds on every pairwise difference ``y_j - y_k`` at once, for a
    batch of boxes of one network (one ``BoundNet`` over their hull), from the ``rules`` in turn (``RULES``, each in
    its own chunks), each on the boxes still undecided, in ``semantics`` (``BoundNet.from_network``; the trainer's
    penalty decides boxes for its float32 samples, where float64 bounds decide exactly as often as it matters).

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
    bnet = BoundNet.from_network(net, lower.min(0), upper.max(0), eye[first] - eye[second], semantics=semantics)
    free, width = bnet.free, bnet.width[bnet.free]
    # unit coordinates of each box inside the hull, rounded outwards so each unit box covers its box
    u_lo = torch.from_numpy(np.clip(np.nextafter((lower[:, free] - bnet.x0[free]) / width, -np.inf), 0, 1))
    u_hi = torch.from_numpy(np.clip(np.nextafter((upper[:, free] - bnet.x0[free]) / width, np.inf), 0, 1))
    low = np.full((count, actions, actions), -np.inf)  # low[r, j, k] <= y_j - y_k on box r (0 on the diagonal)
    low[:, np.arange(actions), np.arange(actions)] = 0.0
    open_ = np.arange(count)
    with torch.inference_mode():
        for name in rules:
            rule = RULES[name]
            for i in range(0, len(open_), rule.chunk):
                rows = open_[i:i + rule.chunk]
                bounds = rule.bound(bnet, u_lo[rows], u_hi[rows], None)
                low[rows[:, None], first, second] = np.maximum(low[rows[:, None], first, second],
                                                               bounds.lower.numpy())
                low[rows[:, None], second, first] = np.maximum(low[rows[:, None], second, first],
                                                               -bounds.upper.numpy())
            open_ = np.flatnonzero(~np.logical_or(*_decisions(low, forbidden)))
    return _decisions(low, forbidden)


def _decisions(low: np.ndarray, forbidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``safe`` and ``violated`` (R,) from lower bounds ``low`` (R, A, A) of ``y_j - y_k`` (see ``decide_boxes``)."""
    allowed = ~forbidden
    safe = (((low > 0) | ~forbidden[:, None, :]).all(2) & allowed).any(1)
    violated = (((low >= 0) | ~allowed[:, None, :]).all(2) & forbidden).any(1)
    return safe, violated


