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

Every bounded domain also proposes a counterexample (``primal.candidates``): a corner of the box, which need not
satisfy the domain's phases. Candidates are only candidates: the caller confirms them on the model as given.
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
from crop_verify.primal import candidates, unsafe_points

BATCH = 32
"""Domains split per step (each gives two children, bounded in one call)."""
MAX_DOMAINS = 200_000
ITERATIONS = 10
"""alpha-beta-CROWN steps per batch of children."""
ASCENT_STEPS = 20
"""Gradient steps that polish the candidates of domains that cannot be split further (``ascend``)."""
STUCK_ITERATIONS, STUCK_LR, STUCK_ROUNDS = 100, 0.5, 3
"""For a domain with no unstable ReLU left to split, the network is affine on it and only the split terms can close
its gap (their optimum is the linear program's): measured on 2-input networks, 10 steps left such domains at
+0.02..0.18, 50 steps at lr 0.1 proved them, 200 at lr 0.5 by a wide margin (empty domains); a few need more, so
up to ``STUCK_ROUNDS`` rounds of 4 times as many steps each."""


@dataclass(frozen=True)
class SplitResult:
    """How the search ended: ``proved`` when every domain is safe; ``stop`` is "proved", "time", "stuck" (an
    undecided domain with no unstable ReLU left to split), "domains" (more than ``MAX_DOMAINS`` open) or
    "counterexample" (a domain's candidate is unsafe in the float64 network: ``witnesses``, unit points (k, d))."""

    proved: bool
    stop: str
    domains: int
    open: int
    seconds: float
    witnesses: Tensor | None = None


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


def ascend(net: BoundNet, u: Tensor, groups: int, rows: int, steps: int = ASCENT_STEPS) -> Tensor:
    """``u`` (N, d) after ``steps`` signed-gradient steps up the float64 network's best clause margin, in the unit
    cube (the first of a tenth of its width, decaying to a two-hundredth): candidates polished where the corner
    was not enough."""
    with torch.inference_mode(False), torch.enable_grad():
        u = u.clone()
        for t in range(steps):
            u.requires_grad_(True)
            margin = net.forward(u).view(len(u), groups, rows).amin(-1).amax(-1)
            (grad,) = torch.autograd.grad(margin.sum(), u)
            with torch.no_grad():
                u = (u + 0.1 * 0.05 ** (t / max(steps - 1, 1)) * grad.sign()).clamp_(0.0, 1.0)
    return u.detach()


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


class ReluSearch:
    """A resumable branch and bound over ReLU phases: ``run`` searches until every domain is safe, a candidate
    counterexample is found, its time is up or more than ``max_domains`` are open, and a later ``run`` goes on from
    the open domains (``root``: the root domain's bounds, if already computed, e.g. by alpha-CROWN)."""

    def __init__(self, net: BoundNet, groups: int, rows: int, iterations: int = ITERATIONS,
                 root: LinearBounds | None = None, batch: int = BATCH, max_domains: int = MAX_DOMAINS) -> None:
        self.net, self.groups, self.rows = net, groups, rows
        self.iterations, self.batch, self.max_domains = iterations, batch, max_domains
        self.seconds, self.domains, self.final = 0.0, 0, None
        self.root = root
        self.pool: tuple[Tensor, ...] | None = None  # states, badness, pick, pre-activation lower and upper bounds

    def _result(self, proved: bool, stop: str, start: float, witnesses: Tensor | None = None) -> SplitResult:
        self.seconds += time.perf_counter() - start
        open_ = 0 if self.pool is None else len(self.pool[0])
        result = SplitResult(proved, stop, self.domains, open_, self.seconds, witnesses)
        if stop in ("proved", "counterexample", "stuck"):
            self.final = result
        return result

    def _add(self, b: LinearBounds, states: Tensor, keep: tuple[Tensor, ...] | None = None,
             parent: tuple[Tensor, Tensor] | None = None) -> Tensor | None:
        """Assess the bounded domains ``states``: their unsafe candidates if any, else None with the unsafe ones
        (after the stuck domains' rescue) added to the pool beside ``keep``, the pool's untouched rest."""
        net, groups, rows = self.net, self.groups, self.rows
        self.domains += len(states)
        safe, need, badness = assess(b, groups, rows)
        corners = candidates(b, groups, rows)
        found = unsafe_points(net, corners[~safe], groups, rows)
        if len(found):
            return found
        pick = pick_neurons(b, need, states)
        for rescue in range(STUCK_ROUNDS if parent is not None else 0):  # nothing left to split: optimise the
            stuck = ~safe & (pick < 0)                                     # split terms much further
            if not bool(stuck.any()):
                break
            again = bound_domains(net, states[stuck], STUCK_ITERATIONS * 4 ** rescue, STUCK_LR,
                                  (parent[0][stuck], parent[1][stuck]))
            safe[stuck], need[stuck], badness[stuck] = assess(again, groups, rows)
        stuck = ~safe & (pick < 0)
        if bool(stuck.any()):  # the search ends here: a last look for a counterexample near these domains' corners
            found = unsafe_points(net, ascend(net, corners[stuck], groups, rows), groups, rows)
            if len(found):
                return found
        new = (states[~safe], badness[~safe], pick[~safe], *(t[~safe] for t in _keep(b)))
        self.pool = new if keep is None else tuple(torch.cat([a, b_]) for a, b_ in zip(keep, new))
        return None

    def run(self, time_limit: float) -> SplitResult:
        """Search for at most ``time_limit`` more seconds (at least one batch); a finished search returns its end."""
        if self.final is not None:
            return self.final
        start = time.perf_counter()
        net, iterations = self.net, self.iterations
        with torch.inference_mode():
            if self.pool is None:
                states = torch.zeros(1, sum(w.shape[0] for w in net.weights[:-1]), dtype=torch.int8)
                b = self.root if self.root is not None else bound_domains(net, states, iterations)
                self.root = None  # the pool holds what the search needs of it
                found = self._add(b, states)
                if found is not None:
                    return self._result(False, "counterexample", start, found)
            while len(self.pool[0]):
                states, bad, picks, lo, hi = self.pool
                if bool((picks < 0).any()):
                    return self._result(False, "stuck", start)
                if len(states) > self.max_domains:
                    return self._result(False, "domains", start)
                k = min(self.batch, len(states))
                top = torch.topk(bad, k).indices
                rest = torch.ones(len(states), dtype=torch.bool)
                rest[top] = False
                parent = (torch.cat([lo[top]] * 2), torch.cat([hi[top]] * 2))
                children = torch.cat([states[top], states[top]])
                split = torch.cat([picks[top], picks[top]])
                children[torch.arange(2 * k), split] = torch.cat([torch.ones(k, dtype=torch.int8),
                                                                   -torch.ones(k, dtype=torch.int8)])
                b = bound_domains(net, children, iterations, parent=parent)
                found = self._add(b, children, tuple(t[rest] for t in self.pool), parent)
                if found is not None:
                    return self._result(False, "counterexample", start, found)
                if len(self.pool[0]) and time.perf_counter() - start > time_limit:
                    return self._result(False, "time", start)
        return self._result(True, "proved", start)


def prove(net: BoundNet, groups: int, rows: int, time_limit: float, iterations: int = ITERATIONS,
          root: LinearBounds | None = None, batch: int = BATCH, max_domains: int = MAX_DOMAINS) -> SplitResult:
    """One ``ReluSearch`` run of ``time_limit`` seconds."""
    return ReluSearch(net, groups, rows, iterations, root, batch, max_domains).run(time_limit)
