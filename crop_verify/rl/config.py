"""Every hyper-parameter of a training run, in one frozen, validated dataclass (CleanRL-style, visible in one place).

Defaults are the protocol's configuration (experiments/paper.toml): CleanRL's ppo.py (128 steps per env and rollout,
lr 2.5e-4, 4 epochs x 4 minibatches, gamma 0.99, GAE lambda 0.95, clip 0.2, entropy 0.01, value 0.5, grad norm 0.5)
with 16 envs instead of 4 (one actor call and one lidar scan serve all 16: the trainer runs near the env's own speed)
and a constant learning rate (a run of budget B is the first B steps of a longer one, so a pilot's curve says where
training converges; docs/training.md), the networks of the CROP paper (actor and critic, two hidden layers of 64
ReLU units) and the paper's CROP settings (beta 0.1, m = 10,000 points).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from crop_verify.errors import ConfigError
from crop_verify.limits import MAX_ENVS, MAX_LAYERS, MAX_ROLLOUT, MAX_SAMPLES, MAX_UNITS
from crop_verify.registry import (
    COST_LIMITS,
    CROP_BETA,
    CROP_EPS,
    CROP_MATCH,
    CROP_MATCHES,
    CROP_PSI,
    CROP_PSI_INPUTS,
    CROP_SAMPLES,
    DEFAULT_COST_LIMIT,
    METHODS,
)


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``cost_limit=None`` resolves to the environment's default (``COST_LIMITS``)."""

    env: str
    method: str = "ppo"
    steps: int = 1_000_000
    seed: int = 0
    # rollout
    num_envs: int = 16
    num_steps: int = 128
    # PPO
    learning_rate: float = 2.5e-4
    anneal_lr: bool = False
    gamma: float = 0.99
    gae_lambda: float = 0.95
    update_epochs: int = 4
    num_minibatches: int = 4
    clip_coef: float = 0.2
    clip_vloss: bool = True
    norm_adv: bool = True
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    # penalties (shaped into the reward before GAE): ppo_cost subtracts cost_coef * cost, ppo_violation and
    # ppo_crop subtract violation_coef * violation, the violation a fraction in [0, 1]
    cost_coef: float = 1.0
    violation_coef: float = 1.0
    samples: int = CROP_SAMPLES
    hardcoded: str = "hardcoded"
    # CROP
    crop_eps: float = CROP_EPS
    crop_beta: float = CROP_BETA
    crop_psi: tuple[float, float] = CROP_PSI
    crop_psi_inputs: tuple[int, ...] = CROP_PSI_INPUTS
    # which buffer properties a new one is compared with: "action" (same forbidden action) or "contains" (also a box
    # containing s_{t-1}, Alg. 1 line 6 as written); docs/training.md says which the protocol uses and why
    crop_match: str = CROP_MATCH
    monitor_violation: bool = False
    # LPPO: once per rollout, one Adam step (lr lagrange_lr) raising lambda while the mean episode cost exceeds
    # cost_limit and lowering it below, then lambda clamped at 0 (rl/penalties.py, Lagrange)
    lagrange_init: float = 0.001
    lagrange_lr: float = 0.035
    cost_limit: float | None = None
    # bookkeeping
    metrics_window: int = 20
    checkpoint_every: int = 10
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        positive = ("steps", "num_envs", "num_steps", "update_epochs", "num_minibatches", "samples",
                    "metrics_window", "checkpoint_every", "torch_threads")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        for name, value, limit in (("num_envs", self.num_envs, MAX_ENVS), ("samples", self.samples, MAX_SAMPLES),
                                   ("num_envs * num_steps", self.batch_size, MAX_ROLLOUT)):
            if value > limit:
                raise ConfigError(f"{name} must be at most {limit:,}, got {value:,}")
        if self.batch_size % self.num_minibatches:
            raise ConfigError(f"num_minibatches ({self.num_minibatches}) must divide num_envs * num_steps "
                              f"({self.batch_size})")
        for name, lo, hi in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
            if not lo <= getattr(self, name) <= hi:
                raise ConfigError(f"{name} must be in [{lo}, {hi}], got {getattr(self, name)}")
        for name in ("learning_rate", "clip_coef", "max_grad_norm"):
            if not _finite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be a positive number, got {getattr(self, name)}")
        for name in ("ent_coef", "vf_coef", "cost_coef", "violation_coef", "crop_eps", "crop_beta",
                     "lagrange_init", "lagrange_lr"):
            if not _finite(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"{name} must be a non-negative number, got {getattr(self, name)}")
        if self.cost_limit is not None and not _finite(self.cost_limit):
            raise ConfigError(f"cost_limit must be a number, got {self.cost_limit}")
        if not 0 < len(self.hidden) <= MAX_LAYERS or any(not isinstance(h, int) or not 0 < h <= MAX_UNITS
                                                         for h in self.hidden):
            raise ConfigError(f"hidden must be a list of at most {MAX_LAYERS} layer sizes in [1, {MAX_UNITS}], got "
                              f"{list(self.hidden)}"[:300])
        if len(self.crop_psi) != 2 or not self.crop_psi[0] <= self.crop_psi[1]:
            raise ConfigError(f"crop_psi must be an interval lo,hi with lo <= hi, got {list(self.crop_psi)}")
        if self.crop_match not in CROP_MATCHES:
            raise ConfigError(f"crop_match must be one of {', '.join(CROP_MATCHES)}, got {self.crop_match!r}")
        if any(not isinstance(i, int) or i < 0 for i in self.crop_psi_inputs):
            raise ConfigError(f"crop_psi_inputs must be input indices, got {list(self.crop_psi_inputs)}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_updates(self) -> int:
        """PPO updates: ``steps`` rounded up to whole rollouts."""
        return -(-self.steps // self.batch_size)

    @property
    def resolved_cost_limit(self) -> float:
        return self.cost_limit if self.cost_limit is not None else COST_LIMITS.get(self.env, DEFAULT_COST_LIMIT)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["cost_limit"] = self.resolved_cost_limit
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build a config from JSON-like values (lists for tuples), rejecting unknown keys."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"unknown options {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def option_kinds() -> dict[str, tuple[type, Any]]:
    """Command-line options: field name -> (value type, default); ``tuple`` is a comma-separated list.

    ``env``, ``method``, ``steps`` and ``seed`` are left out: the command names them itself.
    """
    return {f.name: (float if f.default is None else type(f.default), f.default)
            for f in dataclasses.fields(TrainConfig) if f.name not in ("env", "method", "steps", "seed")}


def config_from_options(env: str, method: str, steps: int, seed: int, options: dict[str, Any]) -> TrainConfig:
    """A config from command-line values: ``None`` keeps the default, lists are comma-separated strings."""
    values: dict[str, Any] = {"env": env, "method": method, "steps": steps, "seed": seed}
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for name, value in options.items():
        if value is None:
            continue
        if isinstance(defaults[name], tuple):
            kind = type(defaults[name][0])
            try:
                value = tuple(kind(v) for v in str(value).split(",") if v.strip())
            except ValueError:
                raise ConfigError(f"{name} must be a comma-separated list of {kind.__name__}s, got {value!r}") from None
        values[name] = value
    return TrainConfig(**values)
