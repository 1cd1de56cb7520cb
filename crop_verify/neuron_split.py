"""Branch and bound over ReLU phases, for the decision problem where the input is too wide to split (MNIST's 784).

A domain is the property's whole input box with some ReLUs fixed active (pre-activation >= 0) or inactive (<= 0).
Its bounds are alpha-CROWN's with each fixed neuron's pre-activation bounds clamped at 0, so its relaxation is
exact (passed to the bound rule as known pre-activation bounds), plus beta-CROWN's Lagrangian terms for the split
constraints, optimised with the slopes (``bounds.linear._split_terms``). That is sound for the domain: every
relaxation used holds on the inputs that satisfy the domain's phases, each split term is <= 0 there, and a bound
minimised over the whole box is a bound over that subset. Without the split terms ("bound fixing") the search
barely converges: on 2-input networks of 20 ReLUs it proved none of 12 true properties in 5 s. A domain whose
bounds contradict (a lower bound above an upper one in some layer) holds no input. The two phases of a neuron
cover its domain, so when every leaf is safe the property holds (``unsat``). The neuron to split is the one whose
relaxation costs the undecided rows' upper bounds the most, BaBSR's estimate: its triangle relaxation's intercept
times its |coefficient| in those bounds.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds import DTYPE, BoundNet, LinearBounds, alpha_crown, crown
from crop_verify.bounds.linear import ALPHA_LR

BATCH = 32
"""Domains split per step (each gives two children, bounded in one call)."""
MAX_DOMAINS = 200_000
ITERATIONS = 10
"""alpha-beta-CROWN steps per batch of children."""
STUCK_ITERATIONS, STUCK_LR, STUCK_ROUNDS = 100, 0.5, 3
"""For a domain with no unstable ReLU left to split, the network is affine on it and only the split terms can close
its gap (their optimum is the linear program's): measured on 2-input networks, 10 steps left such domains at
+0.02..0.18, 50 steps at lr 0.1 proved them, 200 at lr 0.5 by a wide margin (empty domains); a few need more, so
up to ``STUCK_ROUNDS`` rounds of 4 times as many steps each."""


@dataclass(frozen=True)
class SplitResult:
    """How the search ended: ``proved`` when every domain is safe; ``stop`` is "proved", "time", "stuck" (an
    undecided domain with no unstable ReLU left to split) or "domains" (more than ``MAX_DOMAINS`` open)."""

    proved: bool
    stop: str
    domains: int
    open: int
    seconds: float


def _phases(net: BoundNet, states: Tensor) -> tuple[Tensor, ...]:
    """The domains' phases (B, total) split per hidden layer."""
    cuts = [0, *itertools.accumulate(w.shape[0] for w in net.weights[:-1])]
    return tuple(states[:, a:b] for a, b in zip(cuts[:-1], cuts[1:]))


def _known(net: BoundNet, states: Tensor, parent: tuple[Tensor, Tensor] | None = None
           ) -> tuple[tuple[Tensor, Tensor], ...]:
    """Per hidden layer the pre-activation bounds of the domains: those its phases impose (0 below for active, 0
    above for inactive neurons, unbounded elsewhere) intersected with its parent's (``parent``: lower and upper
    bounds (B, total) of every hidden neuron, sound on the parent's domain and so on the child's)."""
    lo = torch.where(states > 0, 0.0, -math.inf).to(DTYPE)
    hi = torch.where(states < 0, 0.0, math.inf).to(DTYPE)
    if parent is not None:
        lo, hi = torch.maximum(lo, parent[0].to(DTYPE)), torch.minimum(hi, parent[1].to(DTYPE))
    return tuple(zip(_phases(net, lo), _phases(net, hi)))


def _keep(b: LinearBounds) -> tuple[Tensor, Tensor]:
    """A domain's hidden pre-activation bounds as float32, rounded outwards so they stay sound, for its children."""
    lo, hi = torch.cat(b.pre_lower, 1), torch.cat(b.pre_upper, 1)
    lo32, hi32 = lo.float(), hi.float()
    lo32 = torch.where(lo32.double() > lo, torch.nextafter(lo32, torch.tensor(-math.inf)), lo32)
    hi32 = torch.where(hi32.double() < hi, torch.nextafter(hi32, torch.tensor(math.inf)), hi32)
    return lo32, hi32


def bound_domains(net: BoundNet, states: Tensor, iterations: int = ITERATIONS, lr: float = ALPHA_LR,
                  parent: tuple[Tensor, Tensor] | None = None) -> LinearBounds:
    """Bounds of the domains ``states`` (B, total): alpha-CROWN's slopes and beta-CROWN's split terms of the
    output rows optimised for ``iterations`` steps (plain CROWN with the phases' bounds fixed if 0), the hidden
    layers by CROWN from ``parent``'s bounds (the root: alpha-CROWN on every layer)."""
    ones = torch.ones(len(states), net.input_size, dtype=DTYPE)
    known = _known(net, states, parent)
    if not iterations:
        return crown(net, torch.zeros_like(ones), ones, known)
    return alpha_crown(net, torch.zeros_like(ones), ones, known, iterations=iterations, lr=lr,
                       phases=_phases(net, states), hidden=parent is None, upper_only=parent is not None)


def assess(b: LinearBounds, groups: int, rows: int) -> tuple[Tensor, Tensor, Tensor]:
    """Per domain: safe (every clause has a row certainly below 0, or the domain is empty), the rows still
    undecided (B, m), and how far it is from safe (the largest over clauses of the clause's best row's upper bound)."""
    batch = b.upper.shape[0]
    empty = torch.zeros(batch, dtype=torch.bool)
    for lo, hi in zip(b.pre_lower, b.pre_upper):
        empty |= (lo > hi).any(-1)
    upper = b.upper.view(batch, groups, rows)
    row_false = upper < 0
    group_false = row_false.any(-1)
    safe = group_false.all(-1) | empty
    need = (~group_false[:, :, None] & ~row_false).reshape(batch, -1) & ~safe[:, None]
    badness = torch.where(safe, -math.inf, upper.amin(-1).amax(-1))
    return safe, need, badness


def pick_neurons(b: LinearBounds, need: Tensor, states: Tensor) -> Tensor:
    """The neuron (index into the concatenated hidden layers) to split in each domain (-1 where none is unstable):
    the largest ``gap x sum |coefficient|`` over the undecided rows' upper bounds, among unsplit neurons."""
    m = need.shape[1]
    scores = []
    for gap, coef in zip(b.gap, b.relu_coef):
        weight = torch.einsum("bm,bmn->bn", need.to(DTYPE), coef[:, m:].abs())
        scores.append(gap * weight)
    score = torch.cat(scores, -1)
    score = torch.where((states == 0) & (score > 0), score, -1.0)
    best = score.argmax(-1)
    return torch.where(score.amax(-1) > 0, best, -1)


def prove(net: BoundNet, groups: int, rows: int, time_limit: float, iterations: int = ITERATIONS,
          root: LinearBounds | None = None, batch: int = BATCH, max_domains: int = MAX_DOMAINS) -> SplitResult:
    """Search ReLU phases until every domain is safe, ``time_limit`` seconds pass or more than ``max_domains`` are
    open (``root``: the root domain's bounds, if already computed, e.g. by alpha-CROWN)."""
    start = time.perf_counter()
    total = sum(w.shape[0] for w in net.weights[:-1])
    with torch.inference_mode():
        states = torch.zeros(1, total, dtype=torch.int8)
        b = root if root is not None else bound_domains(net, states, iterations)
        safe, need, badness = assess(b, groups, rows)
        domains = 1
        pool_states, pool_bad = states[~safe], badness[~safe]
        pool_pick = pick_neurons(b, need, states)[~safe]
        pool_lo, pool_hi = (t[~safe] for t in _keep(b))
        while len(pool_states):
            if bool((pool_pick < 0).any()):
                return SplitResult(False, "stuck", domains, len(pool_states), time.perf_counter() - start)
            if time.perf_counter() - start > time_limit:
                return SplitResult(False, "time", domains, len(pool_states), time.perf_counter() - start)
            if len(pool_states) > max_domains:
                return SplitResult(False, "domains", domains, len(pool_states), time.perf_counter() - start)
            k = min(batch, len(pool_states))
            top = torch.topk(pool_bad, k).indices
            keep = torch.ones(len(pool_states), dtype=torch.bool)
            keep[top] = False
            parents, picks = pool_states[top], pool_pick[top]
            bounds = (torch.cat([pool_lo[top]] * 2), torch.cat([pool_hi[top]] * 2))
            children = torch.cat([parents, parents])
            rows_ = torch.arange(2 * k)
            children[rows_, torch.cat([picks, picks])] = torch.cat([torch.ones(k, dtype=torch.int8),
                                                                     -torch.ones(k, dtype=torch.int8)])
            b = bound_domains(net, children, iterations, parent=bounds)
            domains += 2 * k
            safe, need, badness = assess(b, groups, rows)
            pick = pick_neurons(b, need, children)
            for rescue in range(STUCK_ROUNDS):  # nothing left to split: optimise the split terms much further
                stuck = ~safe & (pick < 0)
                if not bool(stuck.any()):
                    break
                again = bound_domains(net, children[stuck], STUCK_ITERATIONS * 4 ** rescue, STUCK_LR,
                                      (bounds[0][stuck], bounds[1][stuck]))
                safe[stuck], need[stuck], badness[stuck] = assess(again, groups, rows)
            pool_states = torch.cat([pool_states[keep], children[~safe]])
            pool_bad = torch.cat([pool_bad[keep], badness[~safe]])
            pool_pick = torch.cat([pool_pick[keep], pick[~safe]])
            kept_lo, kept_hi = _keep(b)
            pool_lo = torch.cat([pool_lo[keep], kept_lo[~safe]])
            pool_hi = torch.cat([pool_hi[keep], kept_hi[~safe]])
    return SplitResult(True, "proved", domains, 0, time.perf_counter() - start)
