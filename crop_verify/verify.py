"""Certified violation bounds: branch and bound over input boxes, anytime, with exact volume accounting.

The property's box is mapped onto the unit cube of its free dimensions (``bounds.BoundNet``) and bisected at
midpoints, each box on its own dimension, so every box is a dyadic box of volume exactly ``2^-depth``. The boxes
with the most undecided volume are bounded first, in fixed-size chunks. A box is violating when some forbidden
action certainly beats every allowed one, safe when every forbidden action is certainly beaten; an undecided box
gets partial credit from the volumes of the half-spaces where its linear bounds are non-negative, which is exact
where the network is affine on the box. Decided volume is counted exactly (integers per depth), partial credit
in float64 rounded down, so the reported ``[lower_pct, upper_pct]`` always contains the true violation.
docs/verifier.md describes the algorithm and the soundness argument.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from fractions import Fraction

import numpy as np
import torch
from torch import Tensor

from crop_verify import primal
from crop_verify.bounds import (
    DTYPE,
    RULES,
    UNIT,
    BoundNet,
    IntervalBounds,
    conjunction,
    decide_boxes,
    exact_share_possible,
    gamma,
    halfspace_share,
    outward_float32,
    refine,
    slabs,
)
from crop_verify.branching import split_dims
from crop_verify.errors import InputError
from crop_verify.network import Network
from crop_verify.properties import Property
from crop_verify.registry import Status, Stop
from crop_verify.verify_options import VerifyOptions

WITNESS_FIRST = 4096.0
"""Added to the priority (log2 of a box's undecided volume minus its depth, above -4000 in the few dimensions input
splitting works in) of the boxes known to hold violating points when a witness is wanted: they come first."""
CLOSE_GAP = 1e-6  # an undecided box whose certified share is known to within this is not split further
MIN_WIDTH = 2.0 ** -52  # narrower unit-coordinate sides are not split (keeps every midpoint exact)
MAX_WITNESSES = 200_000
MAX_CANDIDATES = 64  # unsafe primal corners kept per batch of a decision run
KNOWN_BYTES = 6 << 30  # boxes keep their pre-activation bounds for their children if this many bytes suffice
SLAB_ROUNDS = 4
"""Times a box's kept part is cut and bounded again in one step (``bounds.slabs``; measured on ACAS Xu N4_2
property 2: a third of the open boxes cut, then a quarter of those, then a quarter again)."""
SHARE_KS = (1, 4, 8)  # half-space volumes: numbers of coefficients handled exactly (measured: k = 8 pays off)

Progress = Callable[[float, float], None]


@dataclass(frozen=True)
class VerificationResult:
    """Certified bounds on the violation percentage of one property, and how the search ended.

    ``status`` is "exact" when no box is left undecided (``upper_pct - lower_pct`` is then rounding-level, at
    most 1e-4 points), else "bounded". ``split_counts`` (n,) counts the splits per input dimension;
    ``stats`` holds further counters (decided, closed, evicted and open boxes, largest depth). A decision run
    (``stop_at_violation``) with a linear rule also keeps ``candidates``: input points, each the primal corner of
    an undecided box (``primal.candidates``), unsafe in the float64 network but not certified; it stops at them.
    """

    name: str
    lower_pct: float
    upper_pct: float
    status: str
    stop: str
    boxes: int
    seconds: float
    bounds: str
    violating_boxes: np.ndarray | None = None
    split_counts: np.ndarray | None = None
    stats: Mapping[str, int] = field(default_factory=dict)
    candidates: np.ndarray | None = None


class _Ledger:
    """Certified volumes (shares of the box) as exact rationals.

    Decided boxes are counted per depth (exact); partial credits are float sums rounded down by their error.
    """

    def __init__(self) -> None:
        self.counts = {"violating": np.zeros(0, dtype=np.int64), "safe": np.zeros(0, dtype=np.int64)}
        self.credit = {"violating": Fraction(0), "safe": Fraction(0)}

    def add_boxes(self, kind: str, depth: np.ndarray) -> None:
        if depth.size:
            counts = np.bincount(depth)
            old = self.counts[kind]
            size = max(old.size, counts.size)
            self.counts[kind] = np.pad(old, (0, size - old.size)) + np.pad(counts, (0, size - counts.size))

    def add_credit(self, kind: str, value: np.ndarray) -> None:
        self.credit[kind] += rounded_down_sum(value)

    def total(self, kind: str, frontier: Fraction = Fraction(0)) -> Fraction:
        counts = self.counts[kind]
        top = counts.size - 1
        exact = Fraction(sum(int(c) << (top - d) for d, c in enumerate(counts) if c), 1 << max(top, 0))
        return exact + self.credit[kind] + frontier


def rounded_down_sum(values: np.ndarray | Tensor) -> Fraction:
    """A rational lower bound on the exact sum of non-negative floats (0 stays exactly 0)."""
    values = values.numpy() if isinstance(values, Tensor) else np.asarray(values)
    n = values.size
    total = float(values.sum()) if n else 0.0
    if total == 0:
        return Fraction(0)
    down = Fraction(total) * (1 - Fraction(2 * (n + 2), 2 ** 53)) - Fraction(n, 2 ** 1074)
    return max(down, Fraction(0))


def _pct(q: Fraction, up: bool) -> float:
    """100 q as a float rounded outward."""
    exact = 100 * q
    value = float(exact)
    if up and Fraction(value) < exact:
        value = math.nextafter(value, math.inf)
    if not up and Fraction(value) > exact:
        value = math.nextafter(value, -math.inf)
    return min(max(value, 0.0), 100.0)


class _Frontier:
    """The open boxes, in a pool of slots reused as boxes leave; the most undecided are taken first.

    With ``known > 0`` each box also keeps that many float32 numbers: its hidden layers' pre-activation bounds,
    rounded outwards, which its children start from (``bounds.crown``'s ``known``)."""

    def __init__(self, d: int, capacity: int, limit: int, known: int = 0) -> None:
        self.d, self.limit, self.known = d, limit, known
        self.n = 0
        self.free = torch.empty(0, dtype=torch.int64)
        self._allocate(capacity)

    def _allocate(self, capacity: int) -> None:
        old = getattr(self, "lo", None)
        shapes = {"lo": (self.d,), "hi": (self.d,), "vlo": (), "vsafe": (), "prio": ()}
        for name, shape in shapes.items():
            new = torch.zeros((capacity, *shape), dtype=DTYPE)
            if old is not None:
                new[: self.n] = getattr(self, name)[: self.n]
            setattr(self, name, new)
        for name in ("depth", "dim"):
            new = torch.zeros(capacity, dtype=torch.int64)
            if old is not None:
                new[: self.n] = getattr(self, name)[: self.n]
            setattr(self, name, new)
        new = torch.zeros((capacity, self.known), dtype=torch.float32)
        if old is not None:
            new[: self.n] = self.pre[: self.n]
        self.pre = new
        self.capacity = capacity

    @property
    def alive(self) -> int:
        return self.n - self.free.numel()

    def push(self, lo: Tensor, hi: Tensor, depth: Tensor, dim: Tensor, vlo: Tensor, vsafe: Tensor,
             prio: Tensor, pre: Tensor) -> None:
        k = lo.shape[0]
        reuse = min(k, self.free.numel())
        extra = k - reuse
        if self.n + extra > self.capacity:
            self._allocate(min(max(2 * self.capacity, self.n + extra), self.limit))
        slots = torch.cat([self.free[:reuse], torch.arange(self.n, self.n + extra)])
        self.free = self.free[reuse:]
        self.n += extra
        self.lo[slots], self.hi[slots], self.depth[slots], self.dim[slots] = lo, hi, depth, dim
        self.vlo[slots], self.vsafe[slots], self.prio[slots] = vlo, vsafe, prio
        if self.known:
            self.pre[slots] = pre

    def take(self, k: int, largest: bool = True) -> tuple[Tensor, ...]:
        """Remove the k boxes of largest (or smallest) priority; returns lo, hi, depth, dim, vlo, vsafe, pre."""
        prio = self.prio[: self.n]
        if not largest:
            prio = torch.where(torch.isinf(prio), math.inf, prio)
        idx = torch.topk(prio, k, largest=largest, sorted=False).indices
        out = (self.lo[idx], self.hi[idx], self.depth[idx], self.dim[idx], self.vlo[idx], self.vsafe[idx],
               self.pre[idx])
        self.vlo[idx] = 0.0
        self.vsafe[idx] = 0.0
        self.prio[idx] = -math.inf
        self.free = torch.cat([self.free, idx])
        return out

    def credits(self) -> tuple[Fraction, Fraction]:
        return rounded_down_sum(self.vlo[: self.n]), rounded_down_sum(self.vsafe[: self.n])


@dataclass
class _Assessment:
    """What the driver needs to know about a batch of bounded boxes (all (B,) tensors)."""

    verdict: Tensor  # 1 violating, 2 safe, 0 undecided
    share_lo: Tensor
    share_hi: Tensor
    closable: Tensor
    dim: Tensor
    splittable: Tensor
    known: Tensor  # (B, known) float32 pre-activation bounds rounded outwards, or (B, 0)
    candidate: Tensor  # (B,) bool: undecided, and its primal corner is unsafe in the float64 network
    corner: Tensor  # (B, d) that corner in decision runs (``stop_at_violation``), else (B, 0)
    levels: Tensor  # (B,) int64: halvings certified safe (``bounds.slabs``), 0 for decided boxes
    kept_lo: Tensor  # (B, d) the box's part left after those cuts
    kept_hi: Tensor


class BoxSearch:
    """One property's branch and bound over input boxes, resumable: ``run`` searches for a time and a later ``run``
    goes on from the open boxes (``vnncomp.solve`` keeps one between its verification slices)."""

    def __init__(self, net: BoundNet, groups: int, rows: int, options: VerifyOptions, name: str = "") -> None:
        self.net, self.groups, self.rows, self.options, self.name = net, groups, rows, options, name
        # a decision run on CROWN refines the boxes CROWN nearly decides by alpha-CROWN (bounds.refine)
        self.refine = refine.Refiner(net, groups, rows) if options.stop_at_violation and options.bounds == "crown" \
            and net.piecewise_linear else None
        self.d = net.input_size
        self.ledger = _Ledger()
        hidden = [w.shape[0] for w in net.weights[:-1]]
        self.rule = RULES[options.bounds]
        self.known = 2 * sum(hidden) if self.rule.uses_known and \
            8 * sum(hidden) * options.max_boxes <= KNOWN_BYTES else 0
        self.splits = np.cumsum([0, *hidden, *hidden])
        self.frontier = _Frontier(self.d, min(options.max_boxes, (1 << 22) // max(self.known, 64)),
                                  options.max_boxes, self.known)
        self.root_width = torch.from_numpy(net.width[net.free].copy())
        self.split_counts = torch.zeros(self.d, dtype=torch.int64)
        self.boxes = 0
        self.lower, self.upper = Fraction(0), Fraction(1)
        self.complete = True
        self.stats = {"violating_boxes": 0, "safe_boxes": 0, "closed_boxes": 0, "evicted_boxes": 0, "max_depth": 0,
                      "cut_boxes": 0, "safe_slabs": 0}
        self.witnesses: list[Tensor] = []
        self.witnesses_dropped = 0
        self.candidates: list[Tensor] = []  # unit points unsafe in the float64 network, for the caller to confirm

    @classmethod
    def create(cls, net: Network, prop: Property, options: VerifyOptions, spec: Spec) -> BoxSearch:
        """The search of ``prop`` on ``net``, whose spec rows ``spec`` are known (``_spec``)."""
        bnet = BoundNet.from_network(net, np.array(prop.lower), np.array(prop.upper), spec.matrix, spec.offset,
                                     options.semantics)
        return cls(bnet, spec.groups, spec.rows, options, prop.name)

    def run(self, time_limit: float, progress: Progress | None = None, first_pass_only: bool = False,
            start: float | None = None) -> VerificationResult:
        """Search for ``time_limit`` seconds from ``start`` (default: now), or only the root's bounding pass; the
        result is the whole search's so far (candidates: this run's only)."""
        start = time.perf_counter() if start is None else start
        options, frontier = self.options, self.frontier
        stop = Stop.INTERRUPT if first_pass_only else None
        last_report = start
        self.candidates = []  # those of an earlier run were returned with it
        try:
            with torch.inference_mode():
                if self.boxes == 0:
                    self.start()
                rate = self.boxes / max(time.perf_counter() - start, 1e-6)  # pessimistic: includes the set-up
                while stop is None:
                    lower_pct, upper_pct = _pct(self.lower, False), _pct(self.upper, True)
                    now = time.perf_counter()
                    if progress is not None and now - last_report >= 0.1:
                        progress(lower_pct, upper_pct)
                        last_report = now
                    if frontier.alive == 0:
                        stop = Stop.DECIDED if self.complete else Stop.EXHAUSTED
                    elif options.stop_at_violation and (self.stats["violating_boxes"] or self.candidates):
                        stop = Stop.VIOLATION
                    elif lower_pct > 0 and upper_pct - lower_pct <= options.tolerance_pct:
                        stop = Stop.TOLERANCE
                    elif now - start >= time_limit:
                        stop = Stop.TIME
                    else:
                        most = int(min(rate * (time_limit - (now - start)) / 2, options.batch_size))
                        before = self.boxes
                        self.step(most)
                        rate = (self.boxes - before) / max(time.perf_counter() - now, 1e-6)
        except KeyboardInterrupt:
            stop = Stop.INTERRUPT
        lower_pct, upper_pct = _pct(self.lower, False), _pct(self.upper, True)
        if progress is not None:
            progress(lower_pct, upper_pct)
        return self._result(stop, lower_pct, upper_pct, start)

    def _result(self, stop: str, lower_pct: float, upper_pct: float, start: float) -> VerificationResult:
        bnet, frontier = self.net, self.frontier
        exact = frontier.alive == 0 and self.complete
        split_counts = np.zeros(bnet.x0.shape[0], dtype=np.int64)
        split_counts[bnet.free] = self.split_counts.numpy()
        stats = dict(self.stats, open_boxes=frontier.alive, witnesses_dropped=self.witnesses_dropped,
                     undecided_unstable_relus=self.undecided_unstable_relus())
        points = bnet.to_input(torch.cat(self.candidates).numpy()) if self.candidates else None
        return VerificationResult(self.name, lower_pct, upper_pct, Status.EXACT if exact else Status.BOUNDED, stop,
                                  self.boxes, time.perf_counter() - start, self.options.bounds,
                                  self.witness_boxes() if self.options.witnesses else None, split_counts, stats,
                                  points)

    def start(self) -> None:
        zeros = torch.zeros(1, self.d, dtype=DTYPE)
        self._process(zeros, torch.ones(1, self.d, dtype=DTYPE), torch.zeros(1, dtype=torch.int64),
                      torch.zeros(1, 0, dtype=torch.float32))

    def step(self, most: int) -> None:
        """Split up to ``most`` of the most undecided open boxes (at most half a batch) and bound the halves."""
        options, frontier = self.options, self.frontier
        k = max(1, min(frontier.alive, options.batch_size // 2, most))
        overflow = frontier.alive + k - options.max_boxes
        if overflow > 0:
            self._evict(overflow)
            k = min(frontier.alive, k)
        lo, hi, depth, dim, _, _, pre = frontier.take(k)
        rows = torch.arange(k)
        mid = (lo[rows, dim] + hi[rows, dim]) / 2
        left_hi, right_lo = hi.clone(), lo.clone()
        left_hi[rows, dim] = mid
        right_lo[rows, dim] = mid
        self.split_counts += torch.bincount(dim, minlength=self.d)
        self._process(torch.cat([lo, right_lo]), torch.cat([left_hi, hi]), torch.cat([depth, depth]) + 1,
                      torch.cat([pre, pre]))

    def _evict(self, count: int) -> None:
        """Close the least undecided open boxes at their partial credit (the frontier is at its cap)."""
        _, _, _, _, vlo, vsafe, _ = self.frontier.take(count, largest=False)
        self.ledger.add_credit("violating", vlo)
        self.ledger.add_credit("safe", vsafe)
        self.stats["evicted_boxes"] += count
        self.complete = False

    def _process(self, lo: Tensor, hi: Tensor, depth: Tensor, known: Tensor, rounds: int = 0) -> None:
        """Bound the boxes ``lo, hi`` (their parents' pre-activation bounds ``known``, or none) and file them; an
        undecided box with safe slabs (``bounds.slabs``) is filed as those slabs and its kept part, bounded again
        (up to ``SLAB_ROUNDS`` times)."""
        chunk, total = self.rule.chunk, lo.shape[0]
        group = chunk if self.refine is None else max(chunk, self.refine.boxes_per_call)  # refined together
        parts = []
        for first in range(0, total, group):
            spans = [slice(i, min(i + chunk, first + group)) for i in range(first, min(first + group, total), chunk)]
            bounds = [self.rule.bound(self.net, lo[c], hi[c], self._unpack(known[c]) if known.shape[1] else None)
                      for c in spans]
            if self.refine is not None:
                bounds = self.refine(bounds, [lo[c] for c in spans], [hi[c] for c in spans])
            parts += [self._assess(lo[c], hi[c], b) for c, b in zip(spans, bounds)]
        a = _Assessment(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(_Assessment)))
        self.boxes += lo.shape[0]
        self.stats["max_depth"] = max(self.stats["max_depth"], int(depth.max()))
        depth_np = depth.numpy()
        violating, safe = a.verdict == 1, a.verdict == 2
        self.ledger.add_boxes("violating", depth_np[violating.numpy()])
        self.ledger.add_boxes("safe", depth_np[safe.numpy()])
        self.stats["violating_boxes"] += int(violating.sum())
        self.stats["safe_boxes"] += int(safe.sum())
        if self.options.witnesses and violating.any():
            self._keep_witnesses(lo[violating], hi[violating])
        undecided = a.verdict == 0
        if bool(a.candidate.any()):
            self.candidates.append(a.corner[a.candidate][:MAX_CANDIDATES])
        scale = torch.ldexp(torch.ones_like(a.share_lo), -depth)
        vlo, vsafe = a.share_lo * scale, (1 - a.share_hi) * scale
        close = undecided & (a.closable | ~a.splittable)
        if close.any():
            self.ledger.add_credit("violating", vlo[close])
            self.ledger.add_credit("safe", vsafe[close])
            self.stats["closed_boxes"] += int(close.sum())
            if bool((a.share_hi - a.share_lo > CLOSE_GAP)[close].any()):
                self.complete = False  # "exact" promises every closed box's share to within CLOSE_GAP
        keep = undecided & ~close
        cut = keep & (a.levels > 0) if rounds < SLAB_ROUNDS else torch.zeros_like(keep)
        keep &= ~cut
        if keep.any():
            gap = (a.share_hi - a.share_lo)[keep]
            prio = torch.log2(gap) - depth[keep].to(DTYPE)
            if self.options.stop_at_violation:  # boxes known to hold violating points first: a witness is near
                prio = torch.where(a.share_lo[keep] > 0, prio + WITNESS_FIRST, prio)
            self.frontier.push(lo[keep], hi[keep], depth[keep], a.dim[keep], vlo[keep], vsafe[keep], prio,
                               a.known[keep])
        if cut.any():
            self._cut(a.kept_lo[cut], a.kept_hi[cut], depth[cut], a.levels[cut], a.known[cut], rounds)
        self._update()

    def _cut(self, kept_lo: Tensor, kept_hi: Tensor, depth: Tensor, total: Tensor, known: Tensor, rounds: int
             ) -> None:
        """File the safe slabs of boxes at ``depth`` cut by ``total`` halvings (dyadic boxes at depths ``depth + 1
        .. depth + total``) and bound their kept parts again."""
        first = torch.repeat_interleave(total.cumsum(0) - total, total)
        piece = torch.repeat_interleave(depth, total) + torch.arange(int(total.sum())) - first + 1
        self.ledger.add_boxes("safe", piece.numpy())
        self.stats["cut_boxes"] += len(kept_lo)
        self.stats["safe_slabs"] += len(piece)
        self._process(kept_lo, kept_hi, depth + total, known, rounds + 1)

    def _keep_witnesses(self, lo: Tensor, hi: Tensor) -> None:
        room = MAX_WITNESSES - sum(w.shape[0] for w in self.witnesses)
        self.witnesses_dropped += max(0, lo.shape[0] - room)
        if room > 0:
            self.witnesses.append(torch.stack([lo[:room], hi[:room]], dim=1))

    def _update(self) -> None:
        """Recompute the certified bounds; keep the best seen (each one is sound, so their intersection is)."""
        vlo, vsafe = self.frontier.credits()
        lower = self.ledger.total("violating", vlo)
        upper = 1 - self.ledger.total("safe", vsafe)
        self.lower, self.upper = max(self.lower, lower), min(self.upper, upper)
        if self.lower > self.upper:
            raise RuntimeError(f"verifier: certified lower {float(self.lower)} exceeds upper {float(self.upper)}")

    def _assess(self, lo: Tensor, hi: Tensor, b: IntervalBounds) -> _Assessment:
        """Classify a chunk of boxes by their bounds ``b``; shares, closability and split dimension for undecided
        ones."""
        net, options = self.net, self.options
        batch, groups, rows = lo.shape[0], self.groups, self.rows
        row_true, row_false = b.lower >= 0, b.upper < 0  # sound bounds; ties (a row exactly 0) are unsafe
        t3, f3 = row_true.view(batch, groups, rows), row_false.view(batch, groups, rows)
        group_false = f3.any(-1)
        if self.rule.linear:  # groups that their rows refute only together
            open_groups = ~group_false & ~t3.all(-1).any(-1, keepdim=True)
            group_false |= conjunction.refuted_groups(b.upper_A, b.upper_c, lo, hi, groups, rows, open_groups)
        violating, safe = t3.all(-1).any(-1), group_false.all(-1)
        undecided = ~(violating | safe)
        need3 = undecided[:, None, None] & ~group_false[:, :, None] & ~t3 & ~f3
        need = need3.reshape(batch, -1)
        p_lo, p_hi = row_true.to(DTYPE), (~row_false).to(DTYPE)
        width = hi - lo
        stable = torch.full((batch,), net.piecewise_linear)  # affine on the box: only ReLUs, each one stable
        for pl, pu in zip(b.pre_lower, b.pre_upper):
            stable &= ((pl >= 0) | (pu <= 0)).all(-1)
        exact = torch.zeros(batch, dtype=torch.bool)
        if self.rule.linear and bool(need.any()) and not options.stop_at_violation:  # a count is sought
            i, r = need.nonzero(as_tuple=True)
            low_coef, high_coef = b.lower_A[i, r] * width[i], b.upper_A[i, r] * width[i]
            low_offset = _rebase(b.lower_A[i, r], b.lower_c[i, r], lo[i], hi[i], -1.0)
            high_offset = _rebase(b.upper_A[i, r], b.upper_c[i, r], lo[i], hi[i], 1.0)
            p_lo[i, r] = halfspace_share(low_coef, low_offset, SHARE_KS, "lower")[0]
            p_hi[i, r] = halfspace_share(high_coef, high_offset, SHARE_KS, "upper")[1]
            ok = exact_share_possible(low_coef, SHARE_KS) & exact_share_possible(high_coef, SHARE_KS)
            exact[i] = True
            exact[i[~ok]] = False
        p_hi.view(batch, groups, rows)[group_false] = 0.0  # a refuted group has no violating share, whatever its rows
        share_lo, share_hi = _combine(p_lo.view(batch, groups, rows), p_hi.view(batch, groups, rows), need3)
        single = need.sum(-1) == 1
        # A share known to within CLOSE_GAP closes the box; but while nothing violating is certified, the
        # property may still be proved to hold (upper exactly 0), so a box that may be safe is split instead.
        known = (share_hi - share_lo <= CLOSE_GAP) | (stable & single & exact)
        closable = known & ((share_lo > 0) | (self.lower > 0))
        splittable = width >= MIN_WIDTH
        dim = split_dims(options.branching, net, b, need, width, splittable, self.root_width)
        candidate, corner = torch.zeros(batch, dtype=torch.bool), torch.zeros(batch, 0, dtype=DTYPE)
        if options.stop_at_violation and self.rule.linear:  # a proof is sought: propose a counterexample too
            corner = primal.candidates(b, groups, rows, lo, hi)
            candidate = undecided & primal.unsafe(net, corner, groups, rows)
        kept_lo, kept_hi, levels = lo, hi, torch.zeros(batch, dtype=torch.int64)
        if self.rule.linear and bool(undecided.any()):
            kept_lo, kept_hi, levels = slabs.cut_boxes(b.upper_A, b.upper_c, lo, hi, groups, rows,
                                                       undecided[:, None] & ~group_false, MIN_WIDTH)
        return _Assessment(torch.where(violating, 1, torch.where(safe, 2, 0)), share_lo, share_hi, closable, dim,
                           splittable.any(-1), self._pack(b) if self.known else torch.zeros(batch, 0), candidate,
                           corner, levels, kept_lo, kept_hi)

    def _pack(self, b) -> Tensor:
        """Hidden pre-activation bounds as float32 (B, known), rounded outwards (``outward_float32``)."""
        return torch.cat(outward_float32(torch.cat(b.pre_lower, 1), torch.cat(b.pre_upper, 1)), 1)

    def _unpack(self, known: Tensor) -> tuple[tuple[Tensor, Tensor], ...]:
        """Per hidden layer (lower, upper) float64 bounds from ``_pack``'s layout."""
        values, cut, layers = known.to(DTYPE), self.splits, (len(self.splits) - 1) // 2
        return tuple((values[:, cut[k]:cut[k + 1]], values[:, cut[layers + k]:cut[layers + k + 1]])
                     for k in range(layers))

    def undecided_unstable_relus(self) -> float | None:
        """The median, over the volume the open boxes leave undecided, of their numbers of unstable ReLUs (from
        the pre-activation bounds they keep); None when nothing is open or the rule keeps no bounds."""
        f = self.frontier
        live = torch.isfinite(f.prio[: f.n]) & (f.prio[: f.n] > -math.inf)
        if not self.known or not bool(live.any()):
            return None
        half = self.known // 2
        pre = f.pre[: f.n][live]
        unstable = ((pre[:, :half] < 0) & (pre[:, half:] > 0)).sum(1).double()
        weight = (torch.ldexp(torch.ones_like(f.vlo[: f.n][live]), -f.depth[: f.n][live])
                  - f.vlo[: f.n][live] - f.vsafe[: f.n][live]).clamp(min=0)
        order = unstable.argsort()
        cumulative = weight[order].cumsum(0)
        return float(unstable[order][int(torch.searchsorted(cumulative, cumulative[-1] / 2))])

    def witness_boxes(self) -> np.ndarray:
        """The certified violating boxes kept, in input space: (k, 2, n) rows of lower and upper bounds.

        Mapped from unit coordinates in float64, so a face may move by a rounding error; inputs the network
        ignores span their whole range."""
        n = self.net.x0.shape[0]
        if not self.witnesses:
            return np.zeros((0, 2, n))
        unit = torch.cat(self.witnesses).numpy()
        out = np.empty((unit.shape[0], 2, n))
        out[:, 0], out[:, 1] = self.net.to_input(unit[:, 0]), self.net.to_input(unit[:, 1])
        ignored = np.setdiff1d(np.flatnonzero(self.net.width > 0), self.net.free)
        out[:, 1, ignored] = self.net.x0[ignored] + self.net.width[ignored]
        return out


def _rebase(coef: Tensor, offset: Tensor, lo: Tensor, hi: Tensor, side: float) -> Tensor:
    """The offset of ``coef . u + offset`` written over ``t`` in [0, 1]^d (``u = lo + (hi - lo) t``), moved by
    its rounding bound towards ``side`` (-1 for a lower bound, +1 for an upper one), so the half-space stays sound."""
    value = offset + (coef * lo).sum(-1)
    error = 2 * gamma(2 * coef.shape[-1] + 4) * (offset.abs() + (coef.abs() * hi).sum(-1))
    return value + side * error


def _combine(p_lo: Tensor, p_hi: Tensor, need: Tensor) -> tuple[Tensor, Tensor]:
    """Box shares from row shares (B, G, J): a group is a conjunction of rows, the violation a union of groups.

    Conjunction: lower by Bonferroni (1 - sum of complements), upper by the minimum; union: lower by the maximum,
    upper by the sum. A single active row passes through exactly; sums of several get a rounding margin.
    """
    active = need.sum(-1)
    rows = p_lo.shape[-1]
    bonferroni = (1 - (1 - p_lo).sum(-1) - 2 * (rows + 2) * UNIT).clamp(min=0)
    group_lo = torch.where(active > 1, bonferroni, p_lo.amin(-1))
    group_hi = p_hi.amin(-1)
    several = (group_hi > 0).sum(-1) > 1
    box_hi = (group_hi.sum(-1) * torch.where(several, 1 + 2 * (p_hi.shape[1] + 2) * UNIT, 1.0)).clamp(max=1)
    return group_lo.amax(-1), box_hi


def verify_property(net: Network, prop: Property, options: VerifyOptions = VerifyOptions(),
                    progress: Progress | None = None) -> VerificationResult:
    """Certified bounds on the share of ``prop``'s box (in %) where ``net`` decides a forbidden action.

    Runs until nothing is undecided, the gap is within ``options.tolerance_pct`` (and the lower bound is above 0:
    a run never stops at [0, small] short of proving 0), the time limit, or Ctrl-C (stop "interrupt"). Every
    stop returns sound bounds.
    """
    return _verify(net, prop, options, progress, first_pass_only=False)


Finished = Callable[[int, VerificationResult], None]
FIRST_SHARE = 1 / 3  # of a --total-time budget, spread evenly over the open properties before the widest get the rest


def verify_properties(net: Network, props: Iterable[Property], options: VerifyOptions = VerifyOptions(),
                      progress: Progress | None = None, total_time: float | None = None,
                      on_result: Finished | None = None) -> list[VerificationResult]:
    """``verify_property`` for each property, reporting each result to ``on_result(index, result)`` as it is known
    (again when a later run refines it); after a Ctrl-C the rest get only their first bounding pass.

    Forbidden-action properties are first bounded together in one batched pass (``bounds.decide_boxes``): the
    many small boxes of a collected set mostly end there, exactly 0 or 100 %. With ``total_time`` (seconds for
    the whole set) the open properties share it: first an equal part of a third of it each, then the rest goes to
    the widest intervals first (each run at most ``options.time_limit``; both runs' intervals are intersected).
    """
    props = list(props)
    results: list[VerificationResult | None] = [None] * len(props)
    deadline = None if total_time is None else time.perf_counter() + total_time

    def finish(i: int, result: VerificationResult) -> None:
        results[i] = result
        if on_result is not None:
            on_result(i, result)

    for i, result in _decide_together(net, props, options):
        finish(i, result)
    todo = [i for i, r in enumerate(results) if r is None]
    interrupted = False
    share = None if deadline is None else FIRST_SHARE * total_time / max(len(todo), 1)
    for i in todo:
        limit = options.time_limit if share is None else max(min(options.time_limit, share), 1e-3)
        result = _verify(net, props[i], replace(options, time_limit=limit), progress, first_pass_only=interrupted)
        interrupted = interrupted or result.stop == Stop.INTERRUPT
        finish(i, result)
    if deadline is not None:
        widest = sorted((i for i in todo if results[i].status != Status.EXACT),
                        key=lambda i: results[i].upper_pct - results[i].lower_pct, reverse=True)
        for k, i in enumerate(widest):
            left = deadline - time.perf_counter()
            if interrupted or left <= 0.05:
                break
            limit = min(options.time_limit, left / (len(widest) - k) * 2, left)
            again = _verify(net, props[i], replace(options, time_limit=limit), progress, first_pass_only=False)
            interrupted = again.stop == Stop.INTERRUPT
            finish(i, _better(results[i], again))
    return [r for r in results if r is not None]


def _better(first: VerificationResult, second: VerificationResult) -> VerificationResult:
    """Two sound runs of one property: the intersection of their intervals, with the later run's account."""
    lower, upper = max(first.lower_pct, second.lower_pct), min(first.upper_pct, second.upper_pct)
    return replace(second, lower_pct=lower, upper_pct=upper, seconds=first.seconds + second.seconds,
                   boxes=first.boxes + second.boxes,
                   status=Status.EXACT if Status.EXACT in (first.status, second.status) else second.status)


def _decide_together(net: Network, props: list[Property], options: VerifyOptions
                     ) -> list[tuple[int, VerificationResult]]:
    """Exact results for the forbidden-action properties that one batched CROWN pass over all their boxes decides
    (never violating: 0 %, always violating: 100 %); worth it only for sets of several properties."""
    index = [i for i, p in enumerate(props) if p.unsafe is None and p.input_size == net.input_size]
    if len(index) < 2 or not RULES[options.bounds].linear:
        return []
    start = time.perf_counter()
    lower = np.array([props[i].lower for i in index])
    upper = np.array([props[i].upper for i in index])
    forbidden = np.zeros((len(index), net.output_size), dtype=bool)
    argmin = np.array([props[i].decision == "argmin" for i in index])
    for row, i in enumerate(index):
        if any(not 0 <= a < net.output_size for a in props[i].forbidden_actions):
            return []
        forbidden[row, list(props[i].forbidden_actions)] = True
    out = []
    for decision in (False, True):
        rows = np.flatnonzero(argmin == decision)
        if not len(rows):
            continue
        errors = net.float32_error()  # negating the outputs is exact: the same rounding
        model = net if not decision else Network(net.weights[:-1] + (-net.weights[-1],),
                                                 net.biases[:-1] + (-net.biases[-1],), net.activations, errors)
        safe, violated = decide_boxes(model, lower[rows], upper[rows], forbidden[rows], semantics=options.semantics)
        out.extend((row, bool(bad)) for row, ok, bad in zip(rows, safe, violated) if ok or bad)
    seconds = (time.perf_counter() - start) / max(len(out), 1)
    results = []
    for row, bad in out:
        prop, pct = props[index[row]], 100.0 if bad else 0.0
        boxes = None
        if options.witnesses:
            boxes = np.stack([prop.lower, prop.upper])[None] if bad else np.zeros((0, 2, net.input_size))
        results.append((index[row], VerificationResult(prop.name, pct, pct, Status.EXACT, Stop.DECIDED, 1, seconds,
                                                       options.bounds, boxes, np.zeros(net.input_size, np.int64),
                                                       {"violating_boxes": int(bad), "safe_boxes": int(not bad)})))
    return results


def _verify(net: Network, prop: Property, options: VerifyOptions, progress: Progress | None,
            first_pass_only: bool) -> VerificationResult:
    start = time.perf_counter()
    if prop.input_size != net.input_size:
        raise InputError(f"property {prop.name!r} has {prop.input_size} inputs, the network {net.input_size}")
    spec = _spec(net, prop, options.semantics)
    if not isinstance(spec, Spec):
        pct, boxes = (100.0 if spec else 0.0), None
        if options.witnesses:
            boxes = np.stack([prop.lower, prop.upper])[None] if spec else np.zeros((0, 2, net.input_size))
        return VerificationResult(prop.name, pct, pct, Status.EXACT, Stop.DECIDED, 0, time.perf_counter() - start,
                                  options.bounds, boxes, np.zeros(net.input_size, dtype=np.int64), {})
    return BoxSearch.create(net, prop, options, spec).run(options.time_limit, progress, first_pass_only, start)


@dataclass(frozen=True)
class Spec:
    """A property's unsafe region as ``groups`` conjunctions of ``rows`` rows each (``matrix @ y + offset >= 0``),
    row ``g * rows + j`` being row ``j`` of group ``g``; shorter groups repeat a row of their own."""

    matrix: np.ndarray
    offset: np.ndarray
    groups: int
    rows: int


def _spec(net: Network, prop: Property, semantics: str = "float64") -> Spec | bool:
    """The property's spec rows, grouped; ``True`` when every point is unsafe, ``False`` when none is.

    A row whose coefficients on the last hidden layer are exactly zero is a constant, decided in exact rational
    arithmetic: one that holds drops out of its group, one that fails removes its group. Only in the float64
    semantics: in float32 a constant in exact arithmetic can still round to a tie (``y1 = x + 1e-10``), so such a
    row stays a row, bounded with its rounding like every other.
    """
    region = prop.region(net.output_size)
    matrix, offset, clause = region.matrices()
    matrix = matrix.reshape(-1, net.output_size)
    groups: list[list[int]] = [[] for _ in region.clauses]
    for r, c in enumerate(clause):
        groups[c].append(r)
    candidates = np.flatnonzero(np.all(matrix @ net.weights[-1] == 0, axis=1)) if semantics == "float64" else []
    constant = {int(r): _constant_row(net, matrix[r], offset[r]) for r in candidates}
    kept = []
    for rows in groups:
        if any(constant.get(r) is False for r in rows):
            continue
        rows = [r for r in rows if r not in constant]
        if not rows:
            return True
        kept.append(rows)
    if not kept:
        return False
    width = max(len(rows) for rows in kept)
    order = [rows[min(j, len(rows) - 1)] for rows in kept for j in range(width)]
    return Spec(matrix[order], offset[order], len(kept), width)


def _constant_row(net: Network, row: np.ndarray, offset: float) -> bool | None:
    """Whether ``row @ y + offset >= 0`` for every input, if the row is exactly constant; else None."""
    w, b = net.weights[-1], net.biases[-1]
    coef = [Fraction(float(c)) for c in row]
    if any(sum(c * Fraction(float(w[i, j])) for i, c in enumerate(coef) if c) != 0 for j in range(w.shape[1])):
        return None
    return sum((c * Fraction(float(b[i])) for i, c in enumerate(coef) if c), Fraction(offset)) >= 0
