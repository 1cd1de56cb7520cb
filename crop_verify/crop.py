"""CROP: Collection and Refinement of Online Properties (Marzari et al., ICRA 2023, Sec. III).

On every step with cost > 0, a property is generated from the state ``s_{t-1}`` and action ``a_{t-1}`` that led to
it: the box ``[x_i - eps, x_i]`` for every input (clipped to the observation bounds), forbidding ``a_{t-1}``. It is
compared with the episode buffer's candidates (``CropRule.match``):

- ``"action"`` (the default): every property that forbids the same action;
- ``"contains"``: Alg. 1 line 6 as written, only those properties forbidding the same action whose box contains
  ``s_{t-1}``.

Two properties are *not similar* iff some input ``i`` has either interval inside ``psi`` and the Moore lower bound of
``|P_i - P'_i|`` (the gap between the intervals, 0 when they overlap) exceeds ``beta``. The new property is merged
(minimum lower, maximum upper) into the first similar candidate, or else added. The buffer is emptied at the start of
every episode; every buffer's final properties are kept in an archive with their provenance.

The paper's Algorithm 1, read literally, loops over the (initially empty) candidates and so never adds a property;
both readings add unless a similar candidate exists. With ``"contains"`` a candidate's box already holds ``s_{t-1}``,
so a merge extends it by at most ``eps`` below the state and the similarity test rarely matters: boxes stay small
and many more are kept. docs/training.md gives the measured difference and the protocol's choice.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from crop_verify.properties import Property, PropertySet
from crop_verify.registry import CROP_BETA, CROP_EPS, CROP_MATCH, CROP_PSI, CROP_PSI_INPUTS
from crop_verify.registry import CROP_MATCHES as MATCHES


@dataclass(frozen=True)
class CropRule:
    """The generation and similarity parameters; ``psi_inputs`` are the inputs where ``psi`` applies (lidar);
    ``match`` which buffer properties a new one is compared with (``MATCHES``, see the module docstring)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    eps: float = CROP_EPS
    beta: float = CROP_BETA
    psi: tuple[float, float] = CROP_PSI
    psi_inputs: tuple[int, ...] = CROP_PSI_INPUTS
    match: str = CROP_MATCH

    def __post_init__(self) -> None:
        if self.match not in MATCHES:
            raise ValueError(f"CROP: match must be one of {list(MATCHES)}, got {self.match!r}")
        if len(self.low) != len(self.high):
            raise ValueError(f"CROP: low has {len(self.low)} values, high has {len(self.high)}")
        if not self.eps >= 0 or not self.beta >= 0:
            raise ValueError(f"CROP: eps and beta must be >= 0, got {self.eps} and {self.beta}")
        if not self.psi[0] <= self.psi[1]:
            raise ValueError(f"CROP: psi must be an interval [lo, hi] with lo <= hi, got {list(self.psi)}")
        if any(not 0 <= i < len(self.low) for i in self.psi_inputs):
            raise ValueError(f"CROP: psi_inputs {list(self.psi_inputs)} out of range for {len(self.low)} inputs")

    @cached_property
    def psi_mask(self) -> np.ndarray:
        mask = np.zeros(len(self.low), dtype=bool)
        mask[list(self.psi_inputs)] = True
        return mask

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``low`` and ``high`` as arrays, made once: ``generate`` runs on every unsafe step."""
        return np.asarray(self.low), np.asarray(self.high)

    def generate(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box ``[x - eps, x]`` of a state, clipped to the observation bounds."""
        x = np.asarray(state, dtype=np.float64)
        low, high = self.bounds
        return np.clip(x - self.eps, low, high), np.clip(x, low, high)

    def not_similar(self, lower: np.ndarray, upper: np.ndarray, lowers: np.ndarray, uppers: np.ndarray) -> np.ndarray:
        """For one box (n,) against boxes (K, n): True where the pair is *not* similar (bool (K,))."""
        lo, hi = self.psi

        def inside(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return (a >= lo) & (b <= hi)

        gap = np.maximum(0.0, np.maximum(lowers - upper, lower - uppers))
        in_psi = (inside(lower, upper) | inside(lowers, uppers)) & self.psi_mask
        return np.any(in_psi & (gap > self.beta), axis=-1)


@dataclass
class CropBuffer:
    """One episode's properties: boxes, forbidden action, provenance, and a stamp per box version.

    A property gets a new stamp from ``clock`` when it is added and when a merge changes its box, so a stamp names
    one box.
    """

    rule: CropRule
    clock: Iterator[int] = field(default_factory=itertools.count)
    lower: list[np.ndarray] = field(default_factory=list)
    upper: list[np.ndarray] = field(default_factory=list)
    action: list[int] = field(default_factory=list)
    stamp: list[int] = field(default_factory=list)
    provenance: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.action)

    def add(self, state: np.ndarray, action: int, provenance: dict[str, Any]) -> int:
        """Generate a property from ``(state, action)``, merge it or add it; return the index it landed at."""
        lower, upper = self.rule.generate(state)
        same = [j for j, a in enumerate(self.action) if a == action]
        if self.rule.match == "contains":
            x = np.asarray(state, dtype=np.float64)
            same = [j for j in same if np.all(self.lower[j] <= x) and np.all(x <= self.upper[j])]
        if same:
            differs = self.rule.not_similar(lower, upper, np.stack([self.lower[j] for j in same]),
                                            np.stack([self.upper[j] for j in same]))
            similar = [j for j, d in zip(same, differs) if not d]
            if similar:
                j = similar[0]
                merged_lower, merged_upper = np.minimum(self.lower[j], lower), np.maximum(self.upper[j], upper)
                if not (np.array_equal(merged_lower, self.lower[j]) and np.array_equal(merged_upper, self.upper[j])):
                    self.lower[j], self.upper[j], self.stamp[j] = merged_lower, merged_upper, next(self.clock)
                self.provenance[j]["merges"] += 1
                return j
        self.lower.append(lower)
        self.upper.append(upper)
        self.action.append(int(action))
        self.stamp.append(next(self.clock))
        values = np.asarray(state, dtype=np.float64).tolist()
        self.provenance.append({**provenance, "state": values, "action": int(action), "merges": 0})
        return len(self) - 1

    def reset(self) -> None:
        for items in (self.lower, self.upper, self.action, self.stamp, self.provenance):
            items.clear()


@dataclass
class CropArchive:
    """Every property CROP collected: the final content of every episode buffer, in order."""

    lower: list[np.ndarray] = field(default_factory=list)
    upper: list[np.ndarray] = field(default_factory=list)
    action: list[int] = field(default_factory=list)
    provenance: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.action)

    def extend(self, part: CropBuffer | CropArchive) -> None:
        """Append the properties of a buffer or of another archive."""
        self.lower.extend(part.lower)
        self.upper.extend(part.upper)
        self.action.extend(part.action)
        self.provenance.extend(part.provenance)

    def to_property_set(self, input_size: int, num_actions: int, input_names: tuple[str, ...] | None = None,
                        action_names: tuple[str, ...] | None = None) -> PropertySet:
        """The archive as a version-1 property set (source "crop"), named ``crop_000000``, ``crop_000001``, ..."""
        props = []
        for k, (lo, hi, a, prov) in enumerate(zip(self.lower, self.upper, self.action, self.provenance)):
            what = action_names[a] if action_names else f"action {a}"
            props.append(Property(
                name=f"crop_{k:06d}", lower=tuple(lo.tolist()), upper=tuple(hi.tolist()), forbidden_actions=(a,),
                description=f"CROP: never {what} near the unsafe state of episode {prov.get('episode')}, "
                            f"step {prov.get('step')} ({prov['merges']} merges)",
                source="crop", provenance=prov))
        return PropertySet(input_size, num_actions, tuple(props), input_names, action_names)

    def state_dict(self) -> dict[str, Any]:
        return {"lower": np.array(self.lower), "upper": np.array(self.upper),
                "action": np.array(self.action, dtype=np.int64), "provenance": list(self.provenance)}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> CropArchive:
        return cls(list(state["lower"]), list(state["upper"]), [int(a) for a in state["action"]],
                   list(state["provenance"]))


@dataclass
class CropCollector:
    """CROP over a vector of environments: one buffer per environment and the shared archive.

    The trainer-agnostic core of Alg. 1: ``step`` takes one step of every environment (the states ``s_{t-1}`` the
    actions were taken in, the actions, the step's costs) and ``end_episode`` an episode's end. The collector numbers
    episodes (run-wide, in the order they start), their steps (1-based) and env steps, which go into every property's
    provenance; ``observe`` adds one unsafe step with a provenance of the caller's.
    """

    rule: CropRule
    num_envs: int
    archive: CropArchive = field(default_factory=CropArchive)
    buffers: list[CropBuffer] = field(init=False)
    episode: np.ndarray = field(init=False)
    length: np.ndarray = field(init=False)
    started: int = field(init=False)
    env_steps: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        clock = itertools.count()
        self.buffers = [CropBuffer(self.rule, clock) for _ in range(self.num_envs)]
        self._restart(0)

    def _restart(self, started: int) -> None:
        """New episodes in every environment, numbered from ``started``."""
        self.episode = np.arange(started, started + self.num_envs)
        self.length = np.zeros(self.num_envs, dtype=np.int64)
        self.started = started + self.num_envs

    def step(self, states: np.ndarray, actions: np.ndarray, costs: np.ndarray,
             stepped: np.ndarray | None = None) -> np.ndarray:
        """One step of every environment (of those where ``stepped``, bool (N,), is True): from ``states`` (N, n)
        with ``actions`` (N,), whose steps cost ``costs`` (N,). A property is made from every step with cost > 0;
        return those environments' indices, ascending."""
        stepped = np.ones(self.num_envs, dtype=bool) if stepped is None else np.asarray(stepped, dtype=bool)
        self.length += stepped
        rank = np.cumsum(stepped)
        unsafe = np.flatnonzero(stepped & (np.asarray(costs) > 0))
        for i in unsafe:
            self.observe(int(i), states[i], int(actions[i]), {"episode": int(self.episode[i]),
                         "step": int(self.length[i]), "env_steps": self.env_steps + int(rank[i])})
        self.env_steps += int(stepped.sum())
        return unsafe

    def observe(self, env: int, state: np.ndarray, action: int, provenance: dict[str, Any]) -> int:
        """An unsafe step of environment ``env`` reached from ``(state, action)``; return the property's index."""
        return self.buffers[env].add(state, action, {**provenance, "env_index": int(env)})

    def end_episode(self, env: int) -> None:
        """Archive environment ``env``'s buffer and empty it for the next episode."""
        self.archive.extend(self.buffers[env])
        self.buffers[env].reset()
        self.episode[env], self.length[env] = self.started, 0
        self.started += 1

    def end_all(self) -> None:
        for env in range(self.num_envs):
            self.end_episode(env)

    def live_size(self) -> int:
        return sum(len(b) for b in self.buffers)

    def collected(self) -> CropArchive:
        """Every property so far: the archive, then the live buffers' (episodes in progress), as a new archive (its
        provenances copied: a live property's merge count still changes)."""
        out = CropArchive()
        for part in (self.archive, *self.buffers):
            out.extend(part)
        out.provenance = [dict(p) for p in out.provenance]
        return out

    def state_dict(self) -> dict[str, Any]:
        """Archive, live buffers and counters (a resumed run archives the live buffers: its episodes restart)."""
        live = CropArchive()
        for b in self.buffers:
            live.extend(b)
        return {"archive": self.archive.state_dict(), "live": live.state_dict(), "started": self.started,
                "env_steps": self.env_steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.archive = CropArchive.from_state_dict(state["archive"])
        self.archive.extend(CropArchive.from_state_dict(state["live"]))
        for b in self.buffers:
            b.reset()
        self._restart(int(state["started"]))
        self.env_steps = int(state["env_steps"])
