"""Sampled violation: the share of uniform points of a property's box where the policy decides a forbidden action.

This is the estimator training uses (the paper's Sec. II-B) and the decision rule shared by the whole package:
with outputs ``y`` and forbidden set ``F``, a point violates iff ``max_{k in F} y_k >= max_{j not in F} y_j``
(ties violate); for ``argmin`` the rule applies to ``-y``. A set with general unsafe regions (``OutputRegion``)
is evaluated through ``Regions``, the regions' matrices stacked: a point violates iff every constraint of some
clause holds. All properties of a set are evaluated in one batched forward pass over shared unit points scaled into
every box.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from crop_verify.network import Network
from crop_verify.properties import OutputRegion, PropertySet

Policy = Callable[[torch.Tensor], torch.Tensor]


def violates(outputs: torch.Tensor, forbidden: torch.Tensor, argmin: torch.Tensor | bool = False) -> torch.Tensor:
    """True where the decision on ``outputs`` (..., A) is a forbidden action (``forbidden`` bool (..., A)).

    ``argmin`` (bool, or a bool tensor broadcastable to ``outputs.shape[:-1]``) selects the argmin decision.
    For finite outputs, an empty forbidden set never violates and a set of all actions always does.
    """
    if isinstance(argmin, torch.Tensor):
        outputs = torch.where(argmin.unsqueeze(-1), -outputs, outputs)
    elif argmin:
        outputs = -outputs
    neg_inf = torch.tensor(-math.inf, dtype=outputs.dtype, device=outputs.device)
    best_allowed = torch.where(forbidden, neg_inf, outputs).amax(dim=-1)
    if bool((forbidden.sum(dim=-1) == 1).all()):  # one forbidden action (CROP's): read it instead of a max
        index = forbidden.to(torch.int8).argmax(dim=-1, keepdim=True)
        return outputs.gather(-1, index.expand(*outputs.shape[:-1], 1)).squeeze(-1) >= best_allowed
    worst_forbidden = torch.where(forbidden, outputs, neg_inf).amax(dim=-1)
    return worst_forbidden >= best_allowed


@dataclass(frozen=True)
class Regions:
    """The unsafe output regions of P properties as tensors: every ``OutputRegion.matrices``, padded and stacked.

    ``spec`` (P, R, A) and ``offset`` (P, R): row r holds when ``spec[p, r] @ y + offset[p, r] >= 0`` (padding rows
    are ``0 >= 0``); ``member`` (P, R, C): 1 where row r belongs to clause c; ``valid`` (P, C): clause c exists.
    A point violates property p iff some valid clause has no failing row (an empty clause always holds).
    """

    spec: torch.Tensor
    offset: torch.Tensor
    member: torch.Tensor
    valid: torch.Tensor

    @classmethod
    def stack(cls, regions: Sequence[OutputRegion], dtype: torch.dtype, device: torch.device | str = "cpu"
              ) -> Regions:
        """The regions of P properties over the same outputs, in ``dtype`` on ``device``."""
        if not regions or len({r.num_outputs for r in regions}) != 1:
            raise ValueError("need at least one region, all over the same number of outputs")
        parts = [r.matrices() for r in regions]
        rows = max(len(offset) for _, offset, _ in parts)
        clauses = max(len(r.clauses) for r in regions)
        spec = np.zeros((len(regions), rows, regions[0].num_outputs))
        offset = np.zeros((len(regions), rows))
        member = np.zeros((len(regions), rows, clauses))
        valid = np.zeros((len(regions), clauses), dtype=bool)
        for p, (region, (s, o, c)) in enumerate(zip(regions, parts)):
            spec[p, : len(o)], offset[p, : len(o)] = s, o
            member[p, np.arange(len(o)), c] = 1.0
            valid[p, : len(region.clauses)] = True
        return cls(*(torch.as_tensor(a, dtype=dtype, device=device) for a in (spec, offset, member)),
                   torch.as_tensor(valid, device=device))

    def __len__(self) -> int:
        return self.spec.shape[0]

    @property
    def num_outputs(self) -> int:
        return self.spec.shape[2]

    def rows(self, rows: slice) -> Regions:
        """The regions of the properties ``rows``."""
        return Regions(self.spec[rows], self.offset[rows], self.member[rows], self.valid[rows])

    def holds(self, outputs: torch.Tensor) -> torch.Tensor:
        """True where ``outputs`` (P, s, A) of property p lie in its unsafe region; shape (P, s)."""
        dtype = outputs.dtype
        values = torch.einsum("psa,pra->psr", outputs, self.spec.to(dtype)) + self.offset.to(dtype)[:, None, :]
        failed = torch.einsum("psr,prc->psc", (values < 0).to(dtype), self.member.to(dtype))
        return ((failed == 0) & self.valid[:, None, :]).any(dim=-1)


Unsafe = torch.Tensor | Regions


def _batches(policy: Policy, lower: torch.Tensor, upper: torch.Tensor, forbidden: Unsafe, samples: int,
             generator: torch.Generator | None, argmin: torch.Tensor | None,
             chunk_points: int) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yield ``(rows, x, mask)``: points ``x`` (p, s, n) of the properties ``rows`` and where they violate (p, s).

    ``forbidden`` is a bool mask (P, A) of forbidden actions (with ``argmin``), or ``Regions`` (``argmin`` unused).
    The unit points are shared by all properties; they are drawn in chunks of at most ``chunk_points`` samples.
    """
    if lower.ndim != 2 or lower.shape != upper.shape:
        raise ValueError(f"lower and upper must both have shape (P, n), got {tuple(lower.shape)}, {tuple(upper.shape)}")
    general = isinstance(forbidden, Regions)
    if general and len(forbidden) != lower.shape[0]:
        raise ValueError(f"regions must hold P = {lower.shape[0]} properties, got {len(forbidden)}")
    if not general and (forbidden.ndim != 2 or forbidden.shape[0] != lower.shape[0]):
        raise ValueError(f"forbidden must have shape (P, A) with P = {lower.shape[0]}, got {tuple(forbidden.shape)}")
    if samples < 1 or chunk_points < 1:
        raise ValueError(f"samples and chunk_points must be positive, got {samples} and {chunk_points}")
    props, n = lower.shape
    outputs = forbidden.num_outputs if general else forbidden.shape[1]
    if not general:
        forbidden = forbidden.to(device=lower.device, dtype=torch.bool)
    if argmin is not None:
        argmin = argmin.to(device=lower.device, dtype=torch.bool)
    width = upper - lower
    per_chunk = min(samples, chunk_points)
    rows_per_chunk = max(1, chunk_points // per_chunk)
    for start in range(0, samples, per_chunk):
        u = torch.rand(min(per_chunk, samples - start), n, generator=generator, dtype=lower.dtype,
                       device=lower.device)
        for r in range(0, props, rows_per_chunk):
            rows = slice(r, min(props, r + rows_per_chunk))
            x = torch.addcmul(lower[rows, None, :], width[rows, None, :], u)
            y = policy(x.reshape(-1, n))
            if y.ndim != 2 or y.shape[1] != outputs:
                raise ValueError(f"the policy gives outputs of shape {tuple(y.shape)}, expected (points, {outputs})")
            y = y.reshape(x.shape[0], x.shape[1], -1)
            if general:
                yield rows, x, forbidden.rows(rows).holds(y)
                continue
            flip = None if argmin is None else argmin[rows, None]
            yield rows, x, violates(y, forbidden[rows, None, :], False if flip is None else flip)


@torch.no_grad()
def violation_counts(policy: Policy, lower: torch.Tensor, upper: torch.Tensor, forbidden: Unsafe,
                     samples: int, generator: torch.Generator | None = None, argmin: torch.Tensor | None = None,
                     chunk_points: int = 1 << 20) -> torch.Tensor:
    """Number of violating points (int64, shape (P,)) among ``samples`` uniform points of each box.

    ``lower``/``upper`` (P, n) are in the policy's dtype and device, ``forbidden`` (P, A) bool with ``argmin`` (P,)
    bool, or ``Regions`` for general unsafe regions.
    The same unit points are scaled into every box (dimensions of zero width are fixed values); the forward pass is
    one batch of P * samples points, split only when that exceeds ``chunk_points``.
    """
    counts = torch.zeros(lower.shape[0], dtype=torch.int64, device=lower.device)
    for rows, _, mask in _batches(policy, lower, upper, forbidden, samples, generator, argmin, chunk_points):
        counts[rows] += mask.sum(dim=1)
    return counts


@torch.no_grad()
def counterexamples(policy: Policy, lower: torch.Tensor, upper: torch.Tensor, forbidden: Unsafe,
                    samples: int, generator: torch.Generator | None = None, argmin: torch.Tensor | None = None,
                    limit: int = 10, chunk_points: int = 1 << 20) -> list[np.ndarray]:
    """Up to ``limit`` violating sampled points per property (float64 arrays (k, n)), same draws as the counts."""
    found: list[list[np.ndarray]] = [[] for _ in range(lower.shape[0])]
    for rows, x, mask in _batches(policy, lower, upper, forbidden, samples, generator, argmin, chunk_points):
        for i, (points, hit) in enumerate(zip(x, mask), start=rows.start):
            have = sum(len(p) for p in found[i])
            if have < limit:
                found[i].append(points[hit][: limit - have].double().cpu().numpy())
    n = lower.shape[1]
    return [np.concatenate(f, axis=0) if f else np.zeros((0, n)) for f in found]


@dataclass(frozen=True)
class Estimate:
    """A sampled violation: ``violations`` of ``samples`` points, in percent with a Wilson 95 % interval."""

    violations: int
    samples: int
    pct: float
    ci95_pct: tuple[float, float]


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for ``k`` successes in ``n`` trials, as fractions in [0, 1]."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def as_policy(model: Network | torch.nn.Module) -> tuple[Policy, torch.dtype, torch.device]:
    """A callable policy for a ``Network`` (float64 torch) or a module, with the dtype and device of its inputs."""
    if isinstance(model, Network):
        return model.to_torch(torch.float64), torch.float64, torch.device("cpu")
    param = next(iter(model.parameters()), None)
    if param is None:
        return model, torch.get_default_dtype(), torch.device("cpu")
    return model, param.dtype, param.device


def property_tensors(props: PropertySet, dtype: torch.dtype, device: torch.device | str = "cpu"
                     ) -> tuple[torch.Tensor, torch.Tensor, Unsafe, torch.Tensor]:
    """``lower``, ``upper`` (P, n), the unsafe outputs and ``argmin`` (P,) of a property set as tensors.

    The unsafe outputs are the forbidden mask (P, A) when every property has forbidden actions, else ``Regions``
    of every property (forbidden actions through ``Property.region``, the same rule).
    """
    lower, upper = props.boxes()
    unsafe = Regions.stack(props.regions(), dtype, device) if props.general else \
        torch.as_tensor(props.forbidden_mask(), device=device)
    return (torch.as_tensor(lower, dtype=dtype, device=device), torch.as_tensor(upper, dtype=dtype, device=device),
            unsafe, torch.as_tensor(props.decisions(), device=device))


def to_estimates(counts: torch.Tensor | np.ndarray, samples: int) -> list[Estimate]:
    """``Estimate`` records from violation counts of ``samples`` points each."""
    out = []
    for k in np.asarray(torch.as_tensor(counts).cpu()).tolist():
        low, high = wilson_interval(int(k), samples)
        out.append(Estimate(int(k), samples, 100.0 * k / samples, (100.0 * low, 100.0 * high)))
    return out


def estimate_properties(model: Network | torch.nn.Module, props: PropertySet, samples: int = 10_000,
                        seed: int = 0) -> list[Estimate]:
    """Sampled violation of every property of ``props``, ``samples`` uniform points each, seeded."""
    if not len(props):
        return []
    policy, dtype, device = as_policy(model)
    generator = torch.Generator(device=device).manual_seed(seed)
    lower, upper, forbidden, argmin = property_tensors(props, dtype, device)
    counts = violation_counts(policy, lower, upper, forbidden, samples, generator, argmin)
    return to_estimates(counts, samples)
