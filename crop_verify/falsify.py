"""Counterexample search: uniform samples of a property's box, then gradient steps from the best of them.

It looks for points whose outputs reach the property's unsafe region, fast, so that properties that fail end in
milliseconds before any verification starts. Each clause of the region is attacked on its own (a max over clauses
would follow one clause's gradient only): the ``starts`` samples closest to satisfying the clause descend a
soft-min of its rows with Adam, in the box's unit coordinates. Nothing found proves nothing; what is found is a
candidate that the caller checks (e.g. with onnxruntime) before it reports it.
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
    """Budget of the search: ``samples`` uniform points, then ``steps`` Adam steps (rate ``lr`` in unit
    coordinates) from the ``starts`` best samples of each clause."""

    samples: int = 4096
    steps: int = 40
    starts: int = 32
    lr: float = 0.003
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("samples", "steps", "starts"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"search options: {key!r} must be a non-negative integer, got {value!r}")
        if not isinstance(self.lr, float) or not self.lr > 0:
            raise ValueError(f"search options: 'lr' must be a positive number, got {self.lr!r}")


def unsafe_margin(outputs: torch.Tensor, spec: torch.Tensor, offset: torch.Tensor, member: torch.Tensor
                  ) -> torch.Tensor:
    """How far each row of ``outputs`` (N, m) is inside the unsafe region, per clause (N, C): the minimum of the
    clause's rows ``spec @ y + offset``; a point is unsafe exactly when some clause's value is ``>= 0``.
    ``member`` (R, C) maps rows to clauses."""
    rows = outputs @ spec.T + offset
    return torch.where(member.T.unsqueeze(0), rows.unsqueeze(1), torch.inf).amin(-1)


def find_counterexamples(net: Network, prop: Property, options: SearchOptions = SearchOptions(),
                         limit: int = 16, time_limit: float = math.inf) -> np.ndarray:
    """Up to ``limit`` points (k, n) of ``prop``'s box whose float64 outputs are unsafe, deepest inside first;
    the gradient steps stop after ``time_limit`` seconds from the call."""
    deadline = time.perf_counter() + time_limit
    spec_np, offset_np, clause = prop.region(net.output_size).matrices()
    if spec_np.size == 0:
        return np.array([prop.lower])
    spec, offset = torch.from_numpy(spec_np.reshape(-1, net.output_size)), torch.from_numpy(offset_np)
    clauses = int(clause.max()) + 1
    member = torch.zeros(len(clause), clauses, dtype=torch.bool)
    member[torch.arange(len(clause)), torch.from_numpy(clause)] = True
    model = net.to_torch(torch.float64)
    lower, upper = torch.tensor(prop.lower, dtype=torch.float64), torch.tensor(prop.upper, dtype=torch.float64)
    gen = torch.Generator().manual_seed(options.seed)
    u = torch.cat([torch.full((1, len(prop.lower)), 0.5, dtype=torch.float64),
                   torch.rand(options.samples, len(prop.lower), generator=gen, dtype=torch.float64)])
    with torch.no_grad():
        score = torch.cat([unsafe_margin(model(lower + (upper - lower) * part), spec, offset, member)
                           for part in u.split(CHUNK)])
    found = [(u, score.amax(-1))]
    if options.steps and options.starts and not bool((score >= 0).any()):
        for c in range(clauses):
            found.extend(_descend(model, u[score[:, c].topk(min(options.starts, len(u))).indices], c, lower, upper,
                                  spec, offset, member, options, deadline))
            if bool((found[-1][1] >= 0).any()):
                break
    points = torch.cat([p for p, _ in found])
    scores = torch.cat([s for _, s in found])
    unsafe = scores >= 0
    order = scores[unsafe].argsort(descending=True)[:limit]
    return (lower + (upper - lower) * points[unsafe][order]).numpy()


def _descend(model: torch.nn.Module, u: torch.Tensor, clause: int, lower: torch.Tensor, upper: torch.Tensor,
             spec: torch.Tensor, offset: torch.Tensor, member: torch.Tensor, options: SearchOptions,
             deadline: float) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Adam on a soft-min of ``clause``'s rows from the unit points ``u``; every iterate with its region margin."""
    rows = member[:, clause]
    u = u.clone().requires_grad_(True)
    opt = torch.optim.Adam([u], lr=options.lr)
    visited = []
    for _ in range(options.steps):
        values = model(lower + (upper - lower) * u) @ spec.T + offset
        with torch.no_grad():
            inside = torch.where(member.T.unsqueeze(0), values.unsqueeze(1), torch.inf).amin(-1).amax(-1)
            visited.append((u.detach().clone(), inside))
            if bool((inside >= 0).any()) or time.perf_counter() > deadline:
                break
        own = values[:, rows]
        temperature = 1e-3 * own.detach().abs().mean().clamp(min=1e-12)
        loss = (temperature * torch.logsumexp(-own / temperature, -1)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            u.clamp_(0, 1)
    return visited
