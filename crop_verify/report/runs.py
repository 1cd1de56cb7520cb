"""The runs: what each run dir ``RUNS/<env>/<method>/seed<k>/`` recorded (``load_runs``), and the per-run numbers
that tables, checks and claims share (a metric at convergence, an evaluation metric, certified sums)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.errors import InputError
from crop_verify.experiment import read_timing
from crop_verify.io import read_csv, read_document
from crop_verify.registry import (
    CONFIG_FILE,
    DOCUMENT_VERSION,
    ENVS,
    EVALUATION_FILE,
    EVALUATION_FORMAT,
    METHODS,
    METRICS_FILE,
    TIMING_FILE,
    TRAIN_CONFIG_FORMAT,
    TRAINING_EVALUATION_FILE,
    VERIFICATION_FILE,
    is_finished,
    verification_file,
)
from crop_verify.results import load_results


class ReportError(InputError):
    """The runs dir holds nothing to report on, a file of it is malformed, or an option is out of range."""


# ppo_violation's training violation is measured on the hard-coded properties, everyone else's on CROP's collected
# ones: the two numbers are not the same quantity, so that metric is not compared across them.
INCOMPARABLE = {"mean_violation": ("ppo_violation",)}


def comparable_methods(methods: Sequence[str], metric: str) -> list[str]:
    """The methods whose ``metric`` measures the same quantity (see ``INCOMPARABLE``)."""
    return [m for m in methods if m not in INCOMPARABLE.get(metric, ())]


TRAIN_METRICS = {"success_rate": "success rate", "mean_episode_cost": "cost per episode",
                 "mean_violation": "violation (%)"}
EVAL_METRICS = {"eval_success_rate": "success rate", "mean_collisions": "collisions", "mean_cost": "steps in contact",
                "pinned_rate": "pinned share", "sampled_success_rate": "success rate, sampled",
                "sampled_mean_cost": "steps in contact, sampled", "sampled_pinned_rate": "pinned share, sampled",
                "mean_violation_pct": "violation per unsafe step (%)"}
"""Table II's columns: the greedy (argmax) episodes, the headline, then the same episodes with sampled actions."""
PAPER_EVAL_METRICS = {"mean_episode_violation": "violation per episode"}
"""Evaluation metrics kept only to set the paper's Table II beside ours: the per-episode sum of CROP's violation is
close to the steps in contact for any greedy policy (evaluate.py), so Table II and the claims do not count it."""
HIGHER_IS_BETTER = {"success_rate", "successes", "eval_success_rate", "sampled_success_rate"}
EVAL_FIELDS = {"eval_success_rate": "success_rate", "sampled_success_rate": "sampled.success_rate",
               "sampled_mean_cost": "sampled.mean_cost", "sampled_pinned_rate": "sampled.pinned_rate"}
"""Where an evaluation metric is in ``evaluation.json`` when not under its own name (``a.b``: key ``b`` of ``a``)."""


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_evaluation(doc: Mapping[str, Any], path: Path) -> Mapping[str, Any]:
    """``doc`` if the fields of an ``evaluation.json`` that the report reads are of their kind, else
    ``ReportError`` naming the file: ``env`` a string; every metric (``EVAL_FIELDS``), ``episodes`` and the pinned
    rule numbers; ``sampled`` an object; ``ci95`` intervals pairs of numbers; ``per_episode`` lists."""
    def require(ok: bool, what: str) -> None:
        if not ok:
            raise ReportError(f"{path}: {what}")

    require(isinstance(doc.get("env"), str), "'env' must name the evaluation env")
    require(isinstance(doc.get("sampled", {}), Mapping), "'sampled' must be an object")
    for name in (*EVAL_METRICS, *PAPER_EVAL_METRICS, "episodes", "pinned_steps", "pinned_radius"):
        field_name = EVAL_FIELDS.get(name, name)
        value = _evaluation_field(doc, name)
        require(value is None or _number(value), f"'{field_name}' must be a number, got {value!r}"[:200])
    for summary in (doc, doc.get("sampled", {})):
        intervals = summary.get("ci95", {})
        require(isinstance(intervals, Mapping) and all(
            isinstance(v, list) and len(v) == 2 and all(map(_number, v)) for v in intervals.values()),
            "'ci95' must map each metric to its interval [low, high]")
    per = doc.get("per_episode", {})
    require(isinstance(per, Mapping) and all(isinstance(v, list) for v in per.values())
            and ("seed" not in per or len(per["seed"]) == len(per.get("success", ()))),
            "'per_episode' must map each field to a list, one entry per episode")
    return doc


def _evaluation_field(evaluation: Mapping[str, Any] | None, metric: str) -> Any:
    """The stored value of an evaluation metric (``EVAL_FIELDS``), None where it is absent."""
    node: Any = evaluation
    for key in EVAL_FIELDS.get(metric, metric).split("."):
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


def evaluation_value(evaluation: Mapping[str, Any] | None, metric: str) -> float | None:
    """An evaluation metric of one run's ``evaluation.json`` (``EVAL_FIELDS``), None where it is absent."""
    value = _evaluation_field(evaluation, metric)
    return None if value is None else float(value)


@dataclass(frozen=True)
class RunRecord:
    """What one run dir recorded; ``metrics`` maps a metrics.csv column to its values (NaN where empty)."""

    method: str
    env: str
    seed: int
    dir: Path
    done: bool
    metrics: Mapping[str, np.ndarray] = field(default_factory=dict)
    verification: Mapping[str, Any] | None = None
    evaluation: Mapping[str, Any] | None = None
    timing: Mapping[str, float] = field(default_factory=dict)
    also_verification: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Results documents of further property sets (``verification_<name>.json``), by set name."""
    training_evaluation: Mapping[str, Any] | None = None
    """The same evaluation episodes on the run's training env (``evaluation_training.json``)."""


def env_id(key: str) -> str:
    return next((e for e in ENVS if e.rsplit("/", 1)[-1] == key), key)


def short_env(env: str) -> str:
    """``crop_verify/FixedObstacles-v0`` -> ``FixedObstacles``."""
    return env.rsplit("/", 1)[-1].split("-v")[0]


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """A metrics.csv as column -> values (NaN where a cell is empty or not a number); an unreadable or malformed
    file raises ``ReportError`` naming it."""
    header, rows = read_csv(path, ReportError)
    if not rows:
        return {}

    def number(v: str | None) -> float:
        try:
            return float(v) if v not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {key: np.array([number(r.get(key)) for r in rows]) for key in header}


def _check_rows(run: Path, metrics: Mapping[str, np.ndarray]) -> None:
    """Refuse a finished run whose metrics.csv does not hold one row per update its config.json trained (cut short
    or edited): every number at convergence would silently come from other updates."""
    config = run / CONFIG_FILE
    if not config.is_file():
        return
    options = read_document(config, TRAIN_CONFIG_FORMAT, DOCUMENT_VERSION, ReportError, legacy=True)
    try:
        updates = -(-int(options["steps"]) // (int(options["num_envs"]) * int(options["num_steps"])))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return  # a config without the rollout sizes (written by hand or by another tool): nothing to compare
    rows = len(next(iter(metrics.values()), ()))
    if rows != updates:
        raise ReportError(f"{run / METRICS_FILE}: holds {rows} rows, but the finished run trained {updates} updates "
                          f"({CONFIG_FILE}); restore it, or train the run again")


def load_runs(runs_dir: str | Path) -> list[RunRecord]:
    """Every run dir under ``runs_dir`` (``<env>/<method>/seed<k>``), in method, env, seed order; a malformed
    ``evaluation.json`` or ``timing.json`` raises ``ReportError`` naming it (``verification.json``:
    ``ResultsError``)."""
    runs = []
    for path in sorted(Path(runs_dir).glob("*/*/seed*")):
        if not path.is_dir() or not path.name[4:].isdigit():
            continue
        env, method, seed = env_id(path.parent.parent.name), path.parent.name, int(path.name[4:])
        metrics = read_metrics(path / METRICS_FILE) if (path / METRICS_FILE).exists() else {}
        done = is_finished(path)
        if done:
            _check_rows(path, metrics)
        verification = load_results(path / VERIFICATION_FILE) if (path / VERIFICATION_FILE).exists() else None
        evaluation, training_evaluation = (
            check_evaluation(read_document(path / f, EVALUATION_FORMAT, DOCUMENT_VERSION, ReportError, legacy=True),
                             path / f) if (path / f).exists() else None
            for f in (EVALUATION_FILE, TRAINING_EVALUATION_FILE))
        timing = read_timing(path / TIMING_FILE, ReportError) if (path / TIMING_FILE).exists() else {}
        also = {f.stem.removeprefix("verification_"): load_results(f)
                for f in sorted(path.glob(verification_file("*")))}
        runs.append(RunRecord(method, env, seed, path, done, metrics, verification, evaluation, timing, also,
                              training_evaluation))
    methods, envs = {m: i for i, m in enumerate(METHODS)}, {e: i for i, e in enumerate(ENVS)}
    return sorted(runs, key=lambda r: (methods.get(r.method, len(methods)), r.method, envs.get(r.env, len(envs)),
                                       r.env, r.seed))


def ordered(values: Sequence[str], reference: Sequence[str]) -> list[str]:
    return sorted(set(values), key=lambda v: (reference.index(v) if v in reference else len(reference), v))


def complete(runs: Sequence[RunRecord]) -> list[RunRecord]:
    return [r for r in runs if r.done]


def select(runs: Sequence[RunRecord], env: str, method: str) -> list[RunRecord]:
    return [r for r in runs if r.env == env and r.method == method]


def on_set(runs: Sequence[RunRecord], set_name: str) -> list[RunRecord]:
    """The runs with the results of the further property set ``set_name`` (``verification_<name>.json``) as their
    verification, so that every per-run number reads that set; ``""``: the main set, the runs as they are."""
    if not set_name:
        return list(runs)
    return [replace(r, verification=r.also_verification.get(set_name)) for r in runs]


def _verified_rows(runs: Sequence[RunRecord], prop: str | Sequence[str] | None) -> list[list[Mapping[str, Any]]]:
    """Per run that verified every property named (``prop``: one name, several, or ``None`` for all), its rows."""
    names = [prop] if isinstance(prop, str) else prop
    chosen = []
    for r in runs:
        if r.verification is None:
            continue
        rows = [row for row in r.verification["results"] if names is None or row["name"] in names]
        if rows and (names is None or len(rows) == len(names)):
            chosen.append(rows)
    return chosen


def verification_values(runs: Sequence[RunRecord], prop: str | Sequence[str] | None
                        ) -> tuple[list[float], list[float]]:
    """Per run: the certified midpoint of property ``prop`` and its width; for several names (or ``None``: all
    properties) their sums, over runs that verified every one of them."""
    chosen = _verified_rows(runs, prop)
    return ([sum(row["violation_pct"] for row in rows) for rows in chosen],
            [sum(row["violation_upper_pct"] - row["violation_lower_pct"] for row in rows) for rows in chosen])


def sampled_values(runs: Sequence[RunRecord], prop: str | Sequence[str] | None) -> list[float]:
    """Per run: the sampled estimate (%) of property ``prop`` that the verification recorded beside its certified
    interval; for several names (or ``None``: all properties) their sum, over runs that estimated every one."""
    return [sum(row["sampled_violation_pct"] for row in rows) for rows in _verified_rows(runs, prop)
            if all(row.get("sampled_violation_pct") is not None for row in rows)]


def final_value(run: RunRecord, column: str, fraction: float) -> float:
    """Mean of ``column`` over the last ``fraction`` of the run's updates (at least one), NaN if absent."""
    values = run.metrics.get(column)
    if values is None or not len(values):
        return math.nan
    k = max(1, int(math.ceil(len(values) * fraction)))
    tail = values[-k:]
    return float(np.nanmean(tail)) if np.isfinite(tail).any() else math.nan


def metric_values(runs: Sequence[RunRecord], metric: str, fraction: float) -> list[float]:
    """Per run: a training metric at convergence, an evaluation metric, ``certified_sum`` (Table I's SUM) or
    ``sampled_sum`` (the same SUM of the sampled estimates)."""
    if metric == "certified_sum":
        return verification_values(runs, None)[0]
    if metric == "sampled_sum":
        return sampled_values(runs, None)
    if metric in EVAL_METRICS or metric in PAPER_EVAL_METRICS:
        return [v for v in (evaluation_value(r.evaluation, metric) for r in runs) if v is not None]
    return [v for v in (final_value(r, metric, fraction) for r in runs) if not math.isnan(v)]


def property_names(runs: Sequence[RunRecord]) -> list[str]:
    names: list[str] = []
    for r in runs:
        for row in (r.verification or {}).get("results", []):
            if row["name"] not in names:
                names.append(row["name"])
    return names
