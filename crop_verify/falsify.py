"""Counterexample search: uniform samples of a property's box, then projected signed-gradient steps.

It looks for points whose outputs reach the property's unsafe region, fast, so that properties that fail end in
milliseconds before any verification starts. Nothing found proves nothing; what is found is a candidate that the
caller checks (e.g. with onnxruntime) before it reports it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from crop_verify.network import Network
from crop_verify.properties import Property


@dataclass(frozen=True)
class SearchOptions:
    """Budget of the search: ``samples`` uniform points, then ``steps`` gradient steps from the ``starts`` best."""

    samples: int = 4096
    steps: int = 30
    starts: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("samples", "steps", "starts"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"search options: {key!r} must be a non-negative integer, got {value!r}")


def unsafe_margin(outputs: torch.Tensor, spec: torch.Tensor, offset: torch.Tensor, member: torch.Tensor
                  ) -> torch.Tensor:
    """How far each row of ``outputs`` (N, m) is inside the unsafe region: ``max over clauses of min over their
    rows of (spec @ y + offset)``; ``>= 0`` exactly when the point is unsafe. ``member`` (R, C) maps rows to
    clauses."""
    rows = outputs @ spec.T + offset
    inside = torch.where(member.T.unsqueeze(0), rows.unsqueeze(1), torch.inf).amin(-1)
    return inside.amax(-1)


def find_counterexamples(net: Network, prop: Property, options: SearchOptions = SearchOptions(),
                         limit: int = 16) -> np.ndarray:
    """Up to ``limit`` points (k, n) of ``prop``'s box whose float64 outputs are unsafe, deepest inside first."""
    spec_np, offset_np, clause = prop.region(net.output_size).matrices()
    if spec_np.size == 0:
        return np.array([prop.lower])
    spec, offset = torch.from_numpy(spec_np.reshape(-1, net.output_size)), torch.from_numpy(offset_np)
    member = torch.zeros(len(clause), int(clause.max()) + 1, dtype=torch.bool)
    member[torch.arange(len(clause)), torch.from_numpy(clause)] = True
    model = net.to_torch(torch.float64)
    lower, upper = torch.tensor(prop.lower, dtype=torch.float64), torch.tensor(prop.upper, dtype=torch.float64)
    gen = torch.Generator().manual_seed(options.seed)
    x = lower + (upper - lower) * torch.rand(options.samples, len(prop.lower), generator=gen, dtype=torch.float64)
    x = torch.cat([((lower + upper) / 2).unsqueeze(0), x])
    with torch.no_grad():
        score = unsafe_margin(model(x), spec, offset, member)
    found = [(x, score)]
    if options.steps and options.starts and not bool((score >= 0).any()):
        x = x[score.topk(min(options.starts, len(score))).indices].clone()
        step = (upper - lower) / 4
        for _ in range(options.steps):
            x.requires_grad_(True)
            margin = unsafe_margin(model(x), spec, offset, member)
            (grad,) = torch.autograd.grad(margin.sum(), x)
            with torch.no_grad():
                found.append((x.detach().clone(), margin.detach()))
                x = torch.minimum(torch.maximum(x + step * grad.sign(), lower), upper)
            step = step * 0.8
        with torch.no_grad():
            found.append((x, unsafe_margin(model(x), spec, offset, member)))
    points = torch.cat([p for p, _ in found])
    scores = torch.cat([s for _, s in found])
    unsafe = scores >= 0
    order = scores[unsafe].argsort(descending=True)[:limit]
    return points[unsafe][order].numpy()
