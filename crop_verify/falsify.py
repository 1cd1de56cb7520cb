"""Counterexample search: uniform samples of a property's box, then projected gradient ascent from many starts.

It looks for points whose outputs reach the property's unsafe region, fast, so that properties that fail end in
milliseconds to seconds before any verification starts, at any input dimension. The samples pick the starts:
for every clause of the region the ``starts`` samples closest to satisfying it, plus as many fresh uniform points;
then all starts take signed-gradient steps (PGD on the box, the L-infinity attack of the adversarial-robustness
literature) on their own clause's margin, the minimum of its rows, in one batched float32 pass per step. The step
size decays from ``lr`` of the box's width to a hundredth of it over a round; rounds repeat with new starts until a
point is found, ``rounds`` is reached or the time is up. Nothing found proves nothing; what is found is a candidate
that the caller checks (e.g. with onnxruntime) before it reports it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from crop_verify.network import Network
from crop_verify.properties import Property

CHUNK = 1 << 16  # sampled points per forward pass


@dataclass(frozen=True)
class SearchOptions:
    """Budget of the search: ``samples`` uniform points, then up to ``rounds`` rounds of ``steps`` PGD steps from
    up to ``starts`` points per clause (half the best samples, half fresh; fewer where a step of them all would
    cost more than ``step_cost`` multiply-adds), the first step ``lr`` times the box's width. Large first steps
    explore: on ACAS Xu N1_9 property 7 (a violating region of about 1e-6 of the box) 20 steps from 1024 starts at
    lr 0.3 found a witness for 6 seeds of 6 within 0.6 s, 100 steps at lr 0.05 for none in 8 s."""

    samples: int = 4096
    steps: int = 20
    starts: int = 32
    lr: float = 0.3
    rounds: int = 1
    seed: int = 0
    step_cost: float = 2e8

    def __post_init__(self) -> None:
        for key in ("samples", "steps", "starts", "rounds"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"search options: {key!r} must be a non-negative integer, got {value!r}")
        for key in ("lr", "step_cost"):
            value = getattr(self, key)
            if not isinstance(value, float) or not value > 0:
                raise ValueError(f"search options: {key!r} must be a positive number, got {value!r}")


def unsafe_margin(outputs: torch.Tensor, spec: torch.Tensor, offset: torch.Tensor, member: torch.Tensor
                  ) -> torch.Tensor:
    """How far each row of ``outputs`` (N, m) is inside the unsafe region, per clause (N, C): the minimum of the
    clause's rows ``spec @ y + offset``; a point is unsafe exactly when some clause's value is ``>= 0``.
    ``member`` (R, C) maps rows to clauses."""
    rows = outputs @ spec.T + offset
    return torch.where(member.T.unsqueeze(0), rows.unsqueeze(1), torch.inf).amin(-1)


def find_counterexamples(net: Network, prop: Property, options: SearchOptions = SearchOptions(),
                         limit: int = 16, time_limit: float = math.inf, float32: bool = False) -> np.ndarray:
    """Up to ``limit`` points (k, n) of ``prop``'s box whose outputs are unsafe in float64 (with ``float32``, also
    those unsafe only in the attack's float32 arithmetic, as a float32 model may be), deepest inside first; the
    gradient rounds stop after ``time_limit`` seconds from the call."""
    deadline = time.perf_counter() + time_limit
    spec_np, offset_np, clause = prop.region(net.output_size).matrices()
    spec64, offset64 = torch.from_numpy(spec_np.reshape(-1, net.output_size)), torch.from_numpy(offset_np)
    clauses = int(clause.max()) + 1
    member = torch.zeros(len(clause), clauses, dtype=torch.bool)
    member[torch.arange(len(clause)), torch.from_numpy(clause)] = True
    model64 = net.to_torch(torch.float64)
    lower, upper = torch.tensor(prop.lower, dtype=torch.float64), torch.tensor(prop.upper, dtype=torch.float64)
    gen = torch.Generator().manual_seed(options.seed)
    u = torch.cat([torch.full((1, len(prop.lower)), 0.5, dtype=torch.float64),
                   torch.rand(options.samples, len(prop.lower), generator=gen, dtype=torch.float64)])
    with torch.no_grad():
        score = torch.cat([unsafe_margin(model64(lower + (upper - lower) * part), spec64, offset64, member)
                           for part in u.split(CHUNK)])
    found = [u[score.amax(-1) >= 0]]
    per_point = sum(w.size for w in net.weights)
    starts = max(16, min(options.starts, int(options.step_cost / (clauses * per_point))))
    if not len(found[0]) and options.steps and options.starts:
        attack = _Attack(net, spec64, offset64, member, lower, upper, options)
        for r in range(options.rounds):
            blocks, targets = [], []
            for c in range(clauses):
                fresh = starts if r else starts // 2
                best = [] if r else [u[score[:, c].topk(min(starts - fresh, len(u))).indices]]
                block = torch.cat([*best, torch.rand(fresh, len(prop.lower), generator=gen, dtype=torch.float64)])
                blocks.append(block)
                targets.append(torch.full((len(block),), c))
            found.append(attack.run(torch.cat(blocks), torch.cat(targets), deadline))
            if len(found[-1]) or time.perf_counter() > deadline:
                break
    points = torch.cat(found)
    if not len(points):
        return np.zeros((0, len(prop.lower)))
    x = lower + (upper - lower) * points
    with torch.no_grad():
        depth = unsafe_margin(model64(x), spec64, offset64, member).amax(-1)
    keep = depth >= 0  # checked again in float64: the attack ran in float32
    if float32:
        keep = torch.ones_like(keep)
    order = depth[keep].argsort(descending=True)[:limit]
    return x[keep][order].numpy()


class _Attack:
    """Batched PGD on the unit cube of a box: every start ascends its target clause's margin in float32."""

    def __init__(self, net: Network, spec: torch.Tensor, offset: torch.Tensor, member: torch.Tensor,
                 lower: torch.Tensor, upper: torch.Tensor, options: SearchOptions) -> None:
        self.model = net.to_torch(torch.float32)
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.spec, self.offset = spec.float(), offset.float()
        self.rows = member.T  # (C, R)
        self.lower, self.width = lower.float(), (upper - lower).float()
        self.options = options

    def run(self, u: torch.Tensor, targets: torch.Tensor, deadline: float) -> torch.Tensor:
        """The unit points (k, n) of the iterates found unsafe in float32 (empty if none), from starts ``u``."""
        steps = self.options.steps
        u = u.float().clone()
        own = self.rows[targets]  # (N, R): the rows of each start's clause
        for t in range(steps):
            u.requires_grad_(True)
            values = (self.model(self.lower + self.width * u) @ self.spec.T + self.offset)
            margin = torch.where(own, values, torch.inf).amin(-1)
            inside = torch.where(self.rows.unsqueeze(0), values.unsqueeze(1), torch.inf).amin(-1).amax(-1)
            hit = inside >= 0
            if bool(hit.any()):
                return u.detach()[hit].double()
            if time.perf_counter() > deadline:
                break
            (grad,) = torch.autograd.grad(margin.sum(), u)
            step = self.options.lr * (0.01 ** (t / max(steps - 1, 1)))
            with torch.no_grad():
                u = (u.detach() + step * grad.sign()).clamp_(0.0, 1.0)
        return torch.zeros(0, u.shape[1], dtype=torch.float64)
