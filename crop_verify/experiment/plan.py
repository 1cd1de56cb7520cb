"""The runs of an experiment: their dirs (``RUNS/<env>/<method>/seed<k>/``), the trainer's arguments of each, when a
run is complete, and LPPO's cost limits derived from the penalty-based runs' costs at convergence."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crop_verify.errors import ConfigError, InputError
from crop_verify.experiment.config import ExperimentConfig, Scalar
from crop_verify.io import document, parse_json, read_csv, read_text
from crop_verify.registry import (
    CONSTRAINED_METHOD,
    COST_LIMITS_FORMAT,
    DOCUMENT_VERSION,
    EVALUATION_FILE,
    METRICS_FILE,
    PENALTY_METHODS,
    TRAINING_EVALUATION_FILE,
    VERIFICATION_FILE,
    is_finished,
)

CONVERGENCE_FRACTION = 0.1
"""A run's cost at convergence: the mean of ``mean_episode_cost`` over the last 10 % of its updates."""
POST_STEPS = {"verify": VERIFICATION_FILE, "evaluate": EVALUATION_FILE, "evaluate_training": TRAINING_EVALUATION_FILE}
"""The post-training steps of every run and the file each writes into the run dir: certified bounds, evaluation on
the evaluation env, and the same episodes on the run's training env (in distribution: what the policy learned, apart
from how it generalises)."""


def env_key(env: str) -> str:
    """The run-dir name of an env id: ``crop_verify/FixedObstacles-v0`` -> ``FixedObstacles-v0``."""
    return env.rsplit("/", 1)[-1]


@dataclass(frozen=True)
class Run:
    """One (method, env, seed) of an experiment and its run dir."""

    method: str
    env: str
    seed: int
    dir: Path

    @property
    def label(self) -> str:
        return f"{self.method}/{env_key(self.env)}/seed{self.seed}"


def run_dir(runs_dir: str | Path, env: str, method: str, seed: int) -> Path:
    return Path(runs_dir) / env_key(env) / method / f"seed{seed}"


def plan_runs(config: ExperimentConfig, runs_dir: str | Path) -> list[Run]:
    """The runs of the grid, seeds outermost so that early results cover every method and env."""
    return [Run(m, e, s, run_dir(runs_dir, e, m, s)) for s in config.seeds for e in config.envs for m in config.methods]


def _flags(options: Mapping[str, Scalar]) -> list[str]:
    """Trainer options as command-line flags; booleans are the trainer's ``--x/--no-x`` switches."""
    out = []
    for key, value in options.items():
        name = key.replace("_", "-")
        if isinstance(value, bool):
            out.append(f"--{name}" if value else f"--no-{name}")
        else:
            out += [f"--{name}", str(value)]
    return out


def train_args(config: ExperimentConfig, run: Run, resume: bool,
               cost_limits: Mapping[str, float] | None = None) -> list[str]:
    """The trainer's arguments for ``run`` (after the train command itself); ``resume`` for a started run; lppo's
    limit from ``config.cost_limits``, else from ``cost_limits`` (the ones derived by ``derive_cost_limits``)."""
    args = ["--env", run.env, "--method", run.method, "--steps", str(config.steps), "--seed", str(run.seed),
            "--out", str(run.dir)]
    if run.method == CONSTRAINED_METHOD:
        args += ["--cost-limit", str({**(cost_limits or {}), **config.cost_limits}[run.env])]
    args += _flags(config.train_options) + _flags(config.method_options.get(run.method, {}))
    return args + (["--resume"] if resume else [])



def converged_cost(metrics: Path) -> float:
    """Mean ``mean_episode_cost`` over the last ``CONVERGENCE_FRACTION`` of a metrics.csv's updates (NaN if none);
    an unreadable file or a cell that is not a number raises ``ConfigError`` naming it."""
    try:
        values = [float(row["mean_episode_cost"]) for row in read_csv(metrics, ConfigError)[1]
                  if row.get("mean_episode_cost")]
    except (ValueError, TypeError):
        raise ConfigError(f"{metrics}: 'mean_episode_cost' holds a value that is not a number") from None
    tail = values[-max(1, math.ceil(len(values) * CONVERGENCE_FRACTION)):]
    return sum(tail) / len(tail) if tail else math.nan


def derive_cost_limits(config: ExperimentConfig, runs: Sequence[Run]) -> dict[str, Any]:
    """LPPO's cost limit per env without a configured one: the average cost at convergence of the penalty-based
    baselines, the mean over those methods of their mean over finished seeds. The record written to
    ``cost_limits.json``."""
    envs: dict[str, Any] = {}
    for env in (e for e in config.envs if e not in config.cost_limits):
        methods = {}
        for m in (m for m in config.methods if m in PENALTY_METHODS):
            costs = [c for r in runs if r.env == env and r.method == m and is_finished(r.dir)
                     for c in [converged_cost(r.dir / METRICS_FILE)] if math.isfinite(c)]
            if costs:
                methods[m] = {"mean": sum(costs) / len(costs), "seeds": len(costs)}
        if methods:
            envs[env] = {"limit": sum(v["mean"] for v in methods.values()) / len(methods), "methods": methods}
    return document(COST_LIMITS_FORMAT, DOCUMENT_VERSION, {
        "rule": "mean over the penalty-based methods of their mean cost per episode at convergence (last "
                f"{CONVERGENCE_FRACTION:.0%} of updates) over seeds", "envs": envs})


def output_ok(path: Path) -> bool:
    """True when a post-training step's output is a readable JSON object; a truncated or corrupt one is not, so
    its step is redone."""
    try:
        return isinstance(parse_json(read_text(path, InputError), path, InputError), dict)
    except InputError:
        return False


def is_complete(run: Run) -> bool:
    return is_finished(run.dir) and all(output_ok(run.dir / f) for f in POST_STEPS.values())
