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
times its |coefficient| in those bounds. Children start their optimisation from their parent's slopes and split
terms (``bounds.linear.optimise``'s ``warm``), and keep their parent's upper bounds where those are lower (a child's
domain lies in its parent's). ``GroupSearch`` proves a property's clauses one at a time, one ``ReluSearch`` each.

Every bounded domain also proposes a counterexample (``primal.candidates``): a corner of the box, which need not
satisfy the domain's phases. Candidates are only candidates: the caller confirms them on the model as given.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from crop_verify.bounds import DTYPE, BoundNet, LinearBounds, conjunction, crown, outward_float32
from crop_verify.bounds.linear import ALPHA_LR, Warm, optimise
from crop_verify.primal import candidates, unsafe_points

BATCH = 128
"""Domains split per step (each gives two children, bounded in one call)."""
MAX_DOMAINS = 200_000
BOUND_COLUMNS = 6
"""The pool's columns before the optional warm-start ones: states, badness, pick, pre-activation lower and upper
bounds, the rows' upper bounds."""
WARM_BYTES = 2 << 30
"""The open domains' stored slopes and betas at most (float16: 2 kB a domain and spec row on MNIST 256x2, 6 kB on
256x6): beyond it the search goes on without them, each child starting from CROWN's slopes and zero betas."""
ITERATIONS = 5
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
    """A domain's hidden pre-activation bounds (B, total), for its children (``outward_float32``)."""
    return outward_float32(torch.cat(b.pre_lower, 1), torch.cat(b.pre_upper, 1))


def bound_domains(net: BoundNet, states: Tensor, iterations: int = ITERATIONS, lr: float = ALPHA_LR,
                  parent: tuple[Tensor, Tensor] | None = None, warm: Warm | None = None
                  ) -> tuple[LinearBounds, Warm | None]:
    """Bounds of the domains ``states`` (B, total): alpha-CROWN's slopes and beta-CROWN's split terms of the
    output rows optimised for ``iterations`` steps from ``warm`` (their parents'; default CROWN's slopes and zero
    betas), plain CROWN with the phases' bounds fixed if 0; the hidden layers by CROWN from ``parent``'s bounds
    (the root: alpha-CROWN on every layer). Also the parameters the steps ended with, for the children."""
    ones = torch.ones(len(states), net.input_size, dtype=DTYPE)
    known = _known(net, states, parent)
    if not iterations:
        return crown(net, torch.zeros_like(ones), ones, known), None
    return optimise(net, torch.zeros_like(ones), ones, known, iterations=iterations, lr=lr,
                    phases=_phases(net, states), hidden=parent is None, upper_only=parent is not None, warm=warm)


def assess(b: LinearBounds, groups: int, rows: int) -> tuple[Tensor, Tensor, Tensor]:
    """Per domain: safe (every clause has a row certainly below 0, or a convex combination of its rows' upper
    bounds below 0 on the box, ``bounds.conjunction``; or the domain is empty), the rows still undecided (B, m), and
    how far it is from safe (the largest over clauses of the clause's best row's upper bound)."""
    batch = b.upper.shape[0]
    empty = torch.zeros(batch, dtype=torch.bool)
    for lo, hi in zip(b.pre_lower, b.pre_upper):
        empty |= (lo > hi).any(-1)
    upper = b.upper.view(batch, groups, rows)
    row_false = upper < 0
    group_false = row_false.any(-1)
    ones = torch.ones(batch, b.upper_A.shape[-1], dtype=DTYPE)  # the bounds hold on the domain, a part of the box
    group_false |= conjunction.refuted_groups(b.upper_A, b.upper_c, torch.zeros_like(ones), ones, groups, rows,
                                              ~group_false & ~empty[:, None])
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
    the largest ``gap x sum |coefficient|`` over the undecided rows' upper bounds, among unsplit neurons; where
    every unstable one has coefficient 0 there (a later ReLU's slope 0 hides it from the rows), the widest gap."""
    m = need.shape[1]
    scores = []
    for gap, coef in zip(b.gap, b.relu_coef):
        weight = torch.einsum("bm,bmn->bn", need.to(DTYPE), coef[:, m:].abs())
        scores.append(gap * weight)
    score = torch.cat(scores, -1)
    score = torch.where((states == 0) & (score > 0), score, -1.0)
    gaps = torch.cat(b.gap, -1)
    widest = torch.where((states == 0) & (gaps > 0), gaps, -1.0)
    best = torch.where(score.amax(-1) > 0, score.argmax(-1), widest.argmax(-1))
    return torch.where(widest.amax(-1) > 0, best, -1)


class _Pool:
    """The open domains, one row per domain in each column's buffer; the buffers grow by doubling, so that taking
    the worst domains and adding their children cost what they move, not a copy of the whole pool per step."""

    def __init__(self, columns: tuple[Tensor, ...]) -> None:
        self.buffers, self.n = [c.clone() for c in columns], len(columns[0])

    def __len__(self) -> int:
        return self.n

    def column(self, i: int) -> Tensor:
        return self.buffers[i][: self.n]

    @property
    def width(self) -> int:
        return len(self.buffers)

    def nbytes(self, first: int = 0) -> int:
        return sum(b[: self.n].numel() * b.element_size() for b in self.buffers[first:])

    def take(self, idx: Tensor) -> tuple[Tensor, ...]:
        """Remove the domains ``idx`` (distinct) and return their rows; the last rows fill the holes."""
        out = tuple(b[idx] for b in self.buffers)
        k, n = len(idx), self.n
        taken = torch.zeros(n, dtype=torch.bool)
        taken[idx] = True
        holes = idx[idx < n - k]
        movers = torch.arange(n - k, n)[~taken[n - k:]]
        for b in self.buffers:
            b[holes] = b[movers]
        self.n = n - k
        return out

    def add(self, columns: tuple[Tensor, ...]) -> None:
        k = len(columns[0])
        if self.n + k > len(self.buffers[0]):
            size = max(2 * len(self.buffers[0]), self.n + k)
            grown = []
            for b in self.buffers:
                g = b.new_empty((size, *b.shape[1:]))
                g[: self.n] = b[: self.n]
                grown.append(g)
            self.buffers = grown
        for b, c in zip(self.buffers, columns):
            b[self.n: self.n + k] = c
        self.n += k

    def drop(self, first: int) -> None:
        """Drop the columns from ``first`` on."""
        self.buffers = self.buffers[:first]


class ReluSearch:
    """A resumable branch and bound over ReLU phases: ``run`` searches until every domain is safe, a candidate
    counterexample is found, its time is up or more than ``max_domains`` are open, and a later ``run`` goes on from
    the open domains (``root``: the root domain's bounds, if already computed, e.g. by alpha-CROWN)."""

    def __init__(self, net: BoundNet, groups: int, rows: int, iterations: int = ITERATIONS,
                 root: LinearBounds | None = None, batch: int = BATCH, max_domains: int = MAX_DOMAINS,
                 root_warm: Warm | None = None) -> None:
        self.net, self.groups, self.rows = net, groups, rows
        self.iterations, self.batch, self.max_domains = iterations, batch, max_domains
        self.seconds, self.domains, self.final = 0.0, 0, None
        self.root, self.root_warm = root, root_warm
        self.warm = True  # children start from their parents' parameters while the pool's copies fit WARM_BYTES
        self.pool: _Pool | None = None
        """``BOUND_COLUMNS``, then (while ``warm``) the output rows' slopes and betas (B, rows, hidden neurons) in
        float16."""

    def _result(self, proved: bool, stop: str, start: float, witnesses: Tensor | None = None) -> SplitResult:
        self.seconds += time.perf_counter() - start
        open_ = 0 if self.pool is None else len(self.pool)
        result = SplitResult(proved, stop, self.domains, open_, self.seconds, witnesses)
        if stop in ("proved", "counterexample", "stuck"):
            self.final = result
        return result

    def _add(self, b: LinearBounds, states: Tensor, warm: Warm | None, parent: tuple[Tensor, ...] | None = None
             ) -> Tensor | None:
        """Assess the bounded domains ``states`` (``warm``: the parameters their bounds ended with; ``parent``:
        their parents' pre-activation and row upper bounds): their unsafe candidates if any, else None with the
        unsafe ones (after the stuck domains' rescue) added to the pool."""
        net, groups, rows = self.net, self.groups, self.rows
        self.domains += len(states)
        if parent is not None:  # a child's domain lies in its parent's: the parent's upper bounds hold on it too
            b = dataclasses.replace(b, upper=torch.minimum(b.upper, parent[2]))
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
            again, _ = bound_domains(net, states[stuck], STUCK_ITERATIONS * 4 ** rescue, STUCK_LR,
                                     (parent[0][stuck], parent[1][stuck]))
            again = dataclasses.replace(again, upper=torch.minimum(again.upper, b.upper[stuck]))
            safe[stuck], need[stuck], badness[stuck] = assess(again, groups, rows)
        stuck = ~safe & (pick < 0)
        if bool(stuck.any()):  # the search ends here: a last look for a counterexample near these domains' corners
            found = unsafe_points(net, ascend(net, corners[stuck], groups, rows), groups, rows)
            if len(found):
                return found
        new = (states[~safe], badness[~safe], pick[~safe], *(t[~safe] for t in _keep(b)), b.upper[~safe])
        if self.warm and warm is not None:
            m = b.upper.shape[1]
            new += tuple(t[-m:].transpose(0, 1)[~safe].half() for t in warm)  # the upper rows' (the root has both)
        if self.pool is None:
            self.pool = _Pool(new)
        else:
            if len(new) < self.pool.width:  # bounds without parameters (nothing optimised): none kept from here on
                self.warm = False
                self.pool.drop(len(new))
            self.pool.add(new[: self.pool.width])
        if self.pool.width > BOUND_COLUMNS and self.pool.nbytes(BOUND_COLUMNS) > WARM_BYTES:
            self.warm = False
            self.pool.drop(BOUND_COLUMNS)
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
                b, warm = ((self.root, self.root_warm) if self.root is not None
                           else bound_domains(net, states, iterations))
                self.root = self.root_warm = None  # the pool holds what the search needs of them
                found = self._add(b, states, warm)
                if found is not None:
                    return self._result(False, "counterexample", start, found)
            while len(self.pool):
                if bool((self.pool.column(2) < 0).any()):
                    return self._result(False, "stuck", start)
                if len(self.pool) > self.max_domains:
                    return self._result(False, "domains", start)
                k = min(self.batch, len(self.pool))
                states, _, picks, *rest = self.pool.take(torch.topk(self.pool.column(1), k).indices)
                parent = tuple(torch.cat([t] * 2) for t in rest[:3])
                warm = tuple(torch.cat([t] * 2).transpose(0, 1) for t in rest[3:]) or None
                children = torch.cat([states, states])
                split = torch.cat([picks, picks])
                children[torch.arange(2 * k), split] = torch.cat([torch.ones(k, dtype=torch.int8),
                                                                   -torch.ones(k, dtype=torch.int8)])
                b, warm = bound_domains(net, children, iterations, parent=parent[:2], warm=warm)
                found = self._add(b, children, warm, parent)
                if found is not None:
                    return self._result(False, "counterexample", start, found)
                if len(self.pool) and time.perf_counter() - start > time_limit:
                    return self._result(False, "time", start)
        return self._result(True, "proved", start)


def rows_of(b: LinearBounds, rows: Tensor) -> LinearBounds:
    """The bounds of the spec rows ``rows`` (indices) alone: sound for them, as every row's bound stands apart."""
    m = b.upper.shape[1]
    both = torch.cat([rows, rows + m])
    return dataclasses.replace(b, lower=b.lower[:, rows], upper=b.upper[:, rows], lower_A=b.lower_A[:, rows],
                               lower_c=b.lower_c[:, rows], upper_A=b.upper_A[:, rows], upper_c=b.upper_c[:, rows],
                               relu_coef=tuple(c[:, both] for c in b.relu_coef))


class GroupSearch:
    """The property's clauses proved one at a time, each by its own ``ReluSearch`` on a network whose spec holds
    that clause's rows alone: the property holds when no clause is reachable, and the branching of each search
    then serves one clause instead of all (on MNIST 256x2 prop_3_0.03, 8 of 9 clauses proved in 57 s, against no
    domain of the joint search in 50 s). The clause the root bounds leave furthest from safe goes first: a
    counterexample, if any, is most likely there. Resumable like ``ReluSearch``."""

    def __init__(self, searches: list[tuple[float, ReluSearch]]) -> None:
        self.searches = [s for _, s in sorted(searches, key=lambda pair: -pair[0])]
        self.proved: list[ReluSearch] = []
        self.last: SplitResult | None = None  # the last run's end, where it proved not every clause

    @classmethod
    def create(cls, root: LinearBounds, warm: Warm | None, groups: int, rows: int,
               clause_net: Callable[[Tensor], BoundNet]) -> GroupSearch:
        """One search per clause that the root bounds ``root`` of every row (and ``warm``, the parameters they
        ended with, both rows' sides) leave open; ``clause_net(rows)`` is the network whose spec holds those rows."""
        m = root.upper.shape[1]
        searches = []
        for g in (~(root.upper.view(groups, rows) < 0).any(-1)).nonzero().flatten().tolist():
            own = torch.arange(g * rows, (g + 1) * rows)
            b = rows_of(root, own)
            start = None if warm is None else tuple(t[torch.cat([own, own + m])] for t in warm)
            searches.append((float(assess(b, 1, rows)[2][0]),
                             ReluSearch(clause_net(own), 1, rows, root=b, root_warm=start)))
        return cls(searches)

    def run(self, time_limit: float) -> SplitResult:
        """Search the open clauses in turn for at most ``time_limit`` more seconds in all."""
        start = time.perf_counter()
        result = None
        while self.searches:
            result = self.searches[0].run(max(time_limit - (time.perf_counter() - start), 0.0))
            if not result.proved:
                break
            self.proved.append(self.searches.pop(0))
        every = self.proved + self.searches
        domains = sum(s.domains for s in every)
        seconds = sum(s.seconds for s in every)
        if result is None or result.proved:
            return SplitResult(True, "proved", domains, 0, seconds)
        self.last = result
        return dataclasses.replace(result, domains=domains, seconds=seconds,
                                   open=sum(len(s.pool) for s in self.searches if s.pool is not None))

    def status(self) -> str:
        """Where the search stands, in words (for a ``timeout`` answer)."""
        total = len(self.proved) + len(self.searches)
        text = f"{len(self.proved)} of {total} open clauses proved"
        if self.searches and self.last is not None:
            text += f"; the next stopped ({self.last.stop}) after {self.last.domains} domains, {self.last.open} open"
        return text


def prove(net: BoundNet, groups: int, rows: int, time_limit: float, iterations: int = ITERATIONS,
          root: LinearBounds | None = None, batch: int = BATCH, max_domains: int = MAX_DOMAINS,
          root_warm: Warm | None = None) -> SplitResult:
    """One ``ReluSearch`` run of ``time_limit`` seconds."""
    return ReluSearch(net, groups, rows, iterations, root, batch, max_domains, root_warm).run(time_limit)
