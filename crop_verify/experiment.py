"""Multi-seed experiments: every (method, env, seed) trained in its own process, then verified and evaluated.

A config (TOML or JSON, see docs/experiments.md) is validated into a frozen ``ExperimentConfig``. ``run_experiment``
lays the runs out as ``RUNS/<env>/<method>/seed<k>/``, trains up to ``jobs`` of them at once (each a
``crop-verify train`` subprocess, with ``--resume`` when the run dir holds a started run), then, per final policy, runs
the verifier and the evaluation as subprocesses of this module (``python -m crop_verify.experiment verify|evaluate``),
which write ``verification.json`` and ``evaluation.json`` next to the run. Finished steps are skipped on a rerun; a
failing step is logged in the run dir and does not stop the other runs. The trainer starts only in an empty dir, so
its output goes to ``seed<k>.train.log`` beside the run dir while it runs and is then appended to ``train.log``.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from crop_verify.backend import check_backend, map_jobs
from crop_verify.errors import ConfigError, InputError
from crop_verify.io import (
    UNSAFE_CHARS,
    atomic_write_json,
    document,
    locked_dir,
    parse_json,
    read_csv,
    read_document,
    read_text,
    remove_stale_tmp,
)
from crop_verify.limits import MAX_EPISODES, MAX_SAMPLES, MAX_SEED, MAX_SEEDS
from crop_verify.progress import Progress
from crop_verify.registry import (
    CONFIG_FILE,
    CONSTRAINED_METHOD,
    COST_LIMITS_FILE,
    COST_LIMITS_FORMAT,
    DOCUMENT_VERSION,
    ENVS,
    EVALUATION_ENV,
    EVALUATION_FILE,
    EXPERIMENT_FILE,
    EXPERIMENT_FORMAT,
    FINISHED_FILES,
    METHODS,
    METRICS_FILE,
    PENALTY_METHODS,
    POLICY_FILE,
    SUMMARY_FILE,
    SUMMARY_FORMAT,
    TIMING_FILE,
    TIMING_FORMAT,
    TRAIN_LOG,
    VERIFICATION_FILE,
    is_finished,
    verification_file,
)
from crop_verify.rl.config import config_from_options, option_kinds
from crop_verify.shipped import resolve_properties
from crop_verify.verify_options import SAMPLES, VerifyOptions

_DEFAULTS = VerifyOptions()

CONVERGENCE_FRACTION = 0.1
"""A run's cost at convergence: the mean of ``mean_episode_cost`` over the last 10 % of its updates."""
TRAIN_COMMAND = (sys.executable, "-m", "crop_verify", "train", "--quiet")
POST_COMMAND = (sys.executable, "-m", "crop_verify.experiment")
POST_STEPS = {"verify": VERIFICATION_FILE, "evaluate": EVALUATION_FILE}

Scalar = str | int | float | bool


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _is_seed(v: Any) -> bool:
    return _is_int(v) and 0 <= v <= MAX_SEED


def _check_options(options: Any, where: str) -> dict[str, Scalar]:
    _require(isinstance(options, Mapping), f"'{where}' must be a table of option = value")
    for key, value in options.items():
        _require(isinstance(value, (str, int, float, bool)), f"'{where}.{key}' must be a string, number or boolean")
    return dict(options)


@dataclass(frozen=True)
class VerificationOptions:
    """How each final policy is verified: certified bounds per property, plus the sampled estimate beside them.
    ``also``: further property sets verified the same way, each into ``verification_<name>.json`` (its own Table I),
    e.g. the prior-work set beside the hard-coded one."""

    properties: str = "hardcoded"
    time_limit: float = _DEFAULTS.time_limit
    tolerance: float = _DEFAULTS.tolerance_pct
    bounds: str = _DEFAULTS.bounds
    semantics: str = _DEFAULTS.semantics
    samples: int = SAMPLES
    seed: int = 0
    also: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _require(isinstance(self.properties, str) and bool(self.properties),
                 "'verification.properties' must be a file path or a shipped set's name")
        _require(isinstance(self.also, (list, tuple)) and all(isinstance(a, str) and a for a in self.also)
                 and len({set_key(a) for a in self.also} | {set_key(self.properties)}) == len(self.also) + 1,
                 "'verification.also' must be a list of further property sets with distinct names")
        object.__setattr__(self, "also", tuple(self.also))
        _require(_is_int(self.samples) and 1 <= self.samples <= MAX_SAMPLES,
                 f"'verification.samples' must be a positive integer of at most {MAX_SAMPLES:,}, got "
                 f"{self.samples!r}")
        _require(_is_seed(self.seed), f"'verification.seed' must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        try:
            self.verify_options()
        except InputError as exc:  # "verify options: 'tolerance_pct' must ..." -> "'verification.tolerance' must ..."
            keys = {f.name: VerifyOptions.key(f) for f in VerifyOptions.user_fields()}
            message = re.sub(r"'(\w+)'", lambda m: f"'verification.{keys.get(m.group(1), m.group(1))}'",
                             str(exc).removeprefix("verify options: "), count=1)
            raise ConfigError(message) from None

    def verify_options(self) -> VerifyOptions:
        """The verifier's options of these settings (``VerifyOptions`` validates them: one set of rules)."""
        return VerifyOptions.from_user({"time_limit": self.time_limit, "tolerance": self.tolerance,
                                        "bounds": self.bounds, "semantics": self.semantics})


@dataclass(frozen=True)
class EvaluationOptions:
    """How each final policy is evaluated: episodes on an env unseen in training, violation on a property set."""

    env: str = EVALUATION_ENV
    episodes: int = 10
    seed: int = 1000
    properties: str = "hardcoded"

    def __post_init__(self) -> None:
        _require(self.env in ENVS, f"'evaluation.env' must be one of {list(ENVS)}, got {self.env!r}")
        _require(_is_int(self.episodes) and 1 <= self.episodes <= MAX_EPISODES,
                 f"'evaluation.episodes' must be a positive integer of at most {MAX_EPISODES:,}, got "
                 f"{self.episodes!r}")
        _require(_is_int(self.seed) and 0 <= self.seed <= MAX_SEED - MAX_EPISODES,
                 f"'evaluation.seed' must be an integer in [0, {MAX_SEED - MAX_EPISODES}], got {self.seed!r}")
        _require(isinstance(self.properties, str) and bool(self.properties),
                 "'evaluation.properties' must be a file path or a shipped set's name")


@dataclass(frozen=True)
class ExperimentConfig:
    """Every (method, env, seed) of the grid trained for ``steps`` env steps, then verified and evaluated."""

    name: str
    methods: tuple[str, ...]
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    cost_limits: Mapping[str, float] = field(default_factory=dict)
    train_options: Mapping[str, Scalar] = field(default_factory=dict)
    method_options: Mapping[str, Mapping[str, Scalar]] = field(default_factory=dict)
    verification: VerificationOptions = field(default_factory=VerificationOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)

    def __post_init__(self) -> None:
        _require(isinstance(self.name, str) and self.name not in ("", ".", "..") and not set(self.name) & set("/\\")
                 and UNSAFE_CHARS.search(self.name) is None,
                 f"'name' must be a folder name (not '.' or '..', no '/', '\\' or control characters), got "
                 f"{self.name!r}"[:300])
        for key, allowed in (("methods", METHODS), ("envs", ENVS)):
            values = getattr(self, key)
            _require(isinstance(values, (list, tuple)) and bool(values), f"'{key}' must be a non-empty list")
            bad = [v for v in values if v not in allowed]
            _require(not bad, f"'{key}': unknown {bad}, expected some of {list(allowed)}")
            _require(len(set(values)) == len(values), f"'{key}' has repeated entries {list(values)}")
            object.__setattr__(self, key, tuple(values))
        seeds = self.seeds
        if _is_int(seeds):
            _require(1 <= seeds <= MAX_SEEDS, f"'seeds' must be a positive count of at most {MAX_SEEDS:,} or a list "
                     f"of seeds, got {seeds!r}")
            seeds = tuple(range(seeds))
        _require(isinstance(seeds, (list, tuple)) and 1 <= len(seeds) <= MAX_SEEDS and all(map(_is_seed, seeds)),
                 f"'seeds' must be a positive count or a list of at most {MAX_SEEDS:,} integers in [0, {MAX_SEED}], "
                 f"got {seeds!r}"[:300])
        _require(len(set(seeds)) == len(seeds), f"'seeds' has repeated entries {list(seeds)}")
        object.__setattr__(self, "seeds", tuple(seeds))
        _require(_is_int(self.steps) and self.steps >= 1, f"'steps' must be a positive integer, got {self.steps!r}")
        _require(isinstance(self.cost_limits, Mapping), "'cost_limits' must be a table of env = limit")
        for env, limit in self.cost_limits.items():
            _require(env in self.envs, f"'cost_limits': {env!r} is not one of the experiment's envs")
            _require(_is_number(limit) and limit >= 0, f"'cost_limits.\"{env}\"' must be a non-negative number")
        if CONSTRAINED_METHOD in self.methods and any(e not in self.cost_limits for e in self.envs):
            _require(any(m in PENALTY_METHODS for m in self.methods),
                     f"'cost_limits': {CONSTRAINED_METHOD} needs a cost limit per env, or one of "
                     f"{list(PENALTY_METHODS)} to set it")
        object.__setattr__(self, "cost_limits", dict(self.cost_limits))
        object.__setattr__(self, "train_options", _check_options(self.train_options, "train_options"))
        _require(isinstance(self.method_options, Mapping), "'method_options' must be a table of method = options")
        for method, options in self.method_options.items():
            _require(method in self.methods, f"'method_options': {method!r} is not one of the experiment's methods")
            _check_options(options, f"method_options.{method}")
        object.__setattr__(self, "method_options", {m: dict(o) for m, o in self.method_options.items()})
        for method in self.methods:
            _check_train_options(self, method)
        _require(isinstance(self.verification, VerificationOptions), "'verification' must be a table")
        _require(isinstance(self.evaluation, EvaluationOptions), "'evaluation' must be a table")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out.update(methods=list(self.methods), envs=list(self.envs), seeds=list(self.seeds))
        return out

    def options_of(self, method: str) -> dict[str, Scalar]:
        """The trainer options of ``method``'s runs: ``train_options`` overridden by its ``method_options``."""
        return {**self.train_options, **self.method_options.get(method, {})}


def _check_train_options(config: ExperimentConfig, method: str) -> None:
    """Validate ``method``'s trainer options as ``crop-verify train`` will (names, types, ranges), so that a typo
    fails when the config is loaded, not in every run."""
    kinds = option_kinds()
    options = config.options_of(method)
    where = f"method_options.{method}" if config.method_options.get(method) else "train_options"
    unknown = sorted(set(options) - set(kinds))
    _require(not unknown, f"'{where}': unknown trainer options {unknown} (crop-verify train --help lists them)")
    values: dict[str, Any] = {}
    for key, value in options.items():
        kind = kinds[key][0]
        if kind is bool:
            _require(isinstance(value, bool), f"'{where}.{key}' must be true or false, got {value!r}")
            values[key] = value
            continue
        try:
            values[key] = str(value) if kind in (tuple, str) else kind(str(value))
        except ValueError:
            raise ConfigError(f"'{where}.{key}' must be {'an integer' if kind is int else 'a number'}, "
                              f"got {value!r}") from None
    if method == CONSTRAINED_METHOD and config.envs[0] in config.cost_limits:
        values.setdefault("cost_limit", config.cost_limits[config.envs[0]])
    try:
        config_from_options(config.envs[0], method, config.steps, 0, values)
    except ConfigError as exc:
        raise ConfigError(f"'{where}': {exc}") from None


def _table(data: Any, cls: type, where: str) -> Any:
    _require(isinstance(data, Mapping), f"'{where}' must be a table")
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    _require(not unknown, f"'{where}': unknown keys {unknown}, expected some of {sorted(known)}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise ConfigError(f"'{where}': {exc}") from None


def config_from_dict(data: Any) -> ExperimentConfig:
    """Validate a config document (the parsed TOML or JSON) into an ``ExperimentConfig``."""
    _require(isinstance(data, Mapping), "the config must be a table")
    data = dict(data)
    known = set(ExperimentConfig.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    _require(not unknown, f"unknown keys {unknown}, expected some of {sorted(known)}")
    missing = sorted({"name", "methods", "envs", "seeds", "steps"} - set(data))
    _require(not missing, f"missing keys {missing}")
    data["verification"] = _table(data.get("verification", {}), VerificationOptions, "verification")
    data["evaluation"] = _table(data.get("evaluation", {}), EvaluationOptions, "evaluation")
    return ExperimentConfig(**data)


def load_config(path: str | Path, check_files: bool = True) -> ExperimentConfig:
    """Read a TOML (``.toml``) or JSON config; every problem raises ``ConfigError`` with one line.

    Property sets are files relative to the working directory or shipped sets by bare name (``hardcoded``); with
    ``check_files`` they must exist.
    """
    path = Path(path)
    text = read_text(path, ConfigError)
    if path.suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: malformed TOML ({exc})") from None
        except RecursionError:
            raise ConfigError(f"{path}: malformed TOML (nested too deeply to read)") from None
        except ValueError as exc:  # an integer of more digits than int() converts
            raise ConfigError(f"{path}: malformed TOML ({str(exc).splitlines()[0][:200]})") from None
    else:
        data = parse_json(text, path, ConfigError)
    try:
        config = config_from_dict(data)
        if check_files:
            hardcoded = [(f"options of {m}: hardcoded", config.options_of(m)["hardcoded"]) for m in config.methods
                         if "hardcoded" in config.options_of(m)]
            also = [("verification.also", file) for file in config.verification.also]
            for where, file in (("verification.properties", config.verification.properties),
                                ("evaluation.properties", config.evaluation.properties), *also, *hardcoded):
                _require(resolve_properties(file, ConfigError).is_file(), f"'{where}': no such file {file!r}")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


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


@dataclass(frozen=True)
class Outcome:
    """What happened to one run: ``complete`` (this time), ``skipped`` (already complete) or ``failed``."""

    run: Run
    status: str
    stage: str = ""
    message: str = ""
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.run.method, "env": self.run.env, "seed": self.run.seed, "dir": str(self.run.dir),
                "status": self.status, "stage": self.stage, "message": self.message, "seconds": self.seconds}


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


def _last_env_steps(metrics: Path) -> int:
    """``env_steps`` of the last complete row of a metrics.csv, 0 when there is none yet."""
    if not metrics.is_file():  # not yet written (or not a file this runner would read)
        return 0
    try:
        with metrics.open("rb") as f:
            header = f.readline().decode().strip().split(",")
            f.seek(max(0, metrics.stat().st_size - 4096))
            lines = f.read().decode(errors="replace").split("\n")
        row = lines[-2].split(",") if len(lines) >= 2 else []
        return int(float(row[header.index("env_steps")])) if len(row) == len(header) else 0
    except (OSError, ValueError, IndexError):
        return 0


def _log_tail(log: Path, lines: int = 3) -> str:
    """The last ``lines`` lines a step printed (not the runner's ``#`` lines), joined on one line."""
    try:
        text = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return ""
    printed = [line.strip() for line in text if line.strip() and not line.startswith("# ")]
    return " | ".join(printed[-lines:])


def _add_seconds(run: Run, step: str, seconds: float) -> None:
    """Add a step's wall time to ``run/timing.json`` (summed over attempts), once the run dir exists."""
    path = run.dir / TIMING_FILE
    if not run.dir.is_dir():
        return
    try:
        timing = read_timing(path)
    except ConfigError:
        timing = {}  # none yet, or corrupt: the times of this attempt on
    timing[step] = timing.get(step, 0.0) + seconds
    atomic_write_json(path, document(TIMING_FORMAT, DOCUMENT_VERSION, {"seconds": timing}))


def read_timing(path: Path, error: type[Exception] = ConfigError) -> dict[str, float]:
    """Wall seconds per step of a run's ``timing.json``; a file without a header (written before version 1) is the
    mapping itself. A missing or malformed file raises ``error`` with one line."""
    doc = read_document(path, TIMING_FORMAT, DOCUMENT_VERSION, error, legacy=True)
    seconds = doc.get("seconds") if "format" in doc else doc
    if not isinstance(seconds, dict) or not all(_is_number(v) for v in seconds.values()):
        raise error(f"{path}: 'seconds' must map each step to its wall seconds")
    return dict(seconds)


_EXIT_LINE = re.compile(r"^# exit status -?\d+ after (\d+(?:\.\d*)?) s$", re.MULTILINE)


def _adopt_staged_log(run: Run, staged: Path) -> None:
    """Finish the bookkeeping a runner killed right after a trainer ended left undone: a log still staged beside
    the run dir is appended to ``train.log`` and the train time of each attempt that ended in it (its ``# exit
    status`` lines) is added to ``timing.json``. A log without such a line (the trainer died with its runner) is
    left for the next attempt to continue, unless the run is finished."""
    if not staged.is_file() or not run.dir.is_dir():
        return
    text = staged.read_text(encoding="utf-8", errors="replace")
    seconds = [float(s) for s in _EXIT_LINE.findall(text)]
    if seconds or is_finished(run.dir):
        _keep_log(staged, run.dir / TRAIN_LOG)
        if seconds:
            _add_seconds(run, "train", sum(seconds))


def _keep_log(staged: Path, log: Path) -> Path:
    """Append the staged log to ``log`` once the run dir exists (the trainer wants an empty dir to start in)."""
    if not log.parent.is_dir():
        return staged
    with log.open("a", encoding="utf-8") as out:
        out.write(staged.read_text(encoding="utf-8", errors="replace"))
    staged.unlink()
    return log


def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the child killed (SIGTERM) when its parent dies, on Linux (prctl PR_SET_PDEATHSIG):
    a SIGKILLed runner leaves no trainer behind to race its restart. None where prctl is missing."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(1, signal.SIGTERM, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the signal was armed
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


def _stop_process(proc: subprocess.Popen) -> None:
    """Terminate the process group of ``proc`` (its own, see ``_Runner._call``); kill it after 10 s."""
    for sig, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


class _Runner:
    """Runs the steps of many runs in threads, each step a subprocess; stops them all on ``stop``.

    Every step runs in its own process group (a Ctrl-C meant for the runner reaches it through the runner, which
    stops the whole group) and dies with the runner (``_die_with_parent``). ``cwd`` is where steps run.
    """

    def __init__(self, config: ExperimentConfig, experiment_file: Path, train_command: Sequence[str],
                 post_command: Sequence[str], threads_per_job: int, on_steps: Callable[[Run | None, int], None],
                 cwd: str | None = None, on_phase: Callable[[Run, str, float | None], None] | None = None):
        self.config, self.experiment_file, self.cwd = config, experiment_file, cwd
        self.train_command, self.post_command = list(train_command), list(post_command)
        self.env = {**os.environ}
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            self.env.setdefault(var, str(threads_per_job))
        self.on_steps = on_steps
        self.on_phase = on_phase or (lambda run, step, seconds: None)  # a step starts (None) and ends (its seconds)
        self.stop = threading.Event()
        self.cost_limits: dict[str, float] = {}

    def _call(self, command: list[str], log: Path, run: Run | None = None) -> int:
        """Run ``command``, its output into ``log``; ``run`` (training) reports its env steps as they grow."""
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("a", encoding="utf-8") as out:
            out.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%S')} $ {subprocess.list2cmdline(command)}\n")
            out.flush()
            began = time.monotonic()
            proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=self.env, cwd=self.cwd,
                                    start_new_session=True, preexec_fn=_die_with_parent())
            while True:
                try:
                    rc = proc.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    if self.stop.is_set():
                        _stop_process(proc)
                        out.write("# stopped by the runner\n")
                        return proc.wait()
                    if run is not None:
                        self.on_steps(run, _last_env_steps(run.dir / METRICS_FILE))
                    else:
                        self.on_steps(None, 0)  # nothing to count: the progress line is still due
            out.write(f"# exit status {rc} after {time.monotonic() - began:.3f} s\n")
        return rc

    def execute(self, run: Run) -> Outcome:
        start = time.monotonic()
        staged = run.dir.with_name(f"{run.dir.name}.train.log")
        _adopt_staged_log(run, staged)
        if is_complete(run):
            return Outcome(run, "skipped")
        if not is_finished(run.dir):
            resume = (run.dir / CONFIG_FILE).exists()
            began = time.monotonic()
            if run.method == CONSTRAINED_METHOD and run.env not in {**self.config.cost_limits, **self.cost_limits}:
                return Outcome(run, "failed", "train", "no cost limit: no penalty-based run of this env finished")
            self.on_phase(run, "train", None)
            rc = self._call(self.train_command + train_args(self.config, run, resume, self.cost_limits), staged, run)
            self.on_phase(run, "train", time.monotonic() - began)
            log = _keep_log(staged, run.dir / TRAIN_LOG)  # first: a log still staged holds an unrecorded time
            _add_seconds(run, "train", time.monotonic() - began)
            if self.stop.is_set():
                return Outcome(run, "failed", "train", "interrupted", time.monotonic() - start)
            if rc != 0 or not is_finished(run.dir):
                why = f"exit status {rc}" if rc else \
                    f"the trainer exited without writing {' and '.join(FINISHED_FILES)}"
                return Outcome(run, "failed", "train", f"{why}; see {log}: {_log_tail(log)}",
                               time.monotonic() - start)
        self.on_steps(run, self.config.steps)
        remove_stale_tmp(run.dir)  # the trainer has finished; only this runner writes here now
        for step, file in POST_STEPS.items():
            log = run.dir / f"{step}.log"
            if output_ok(run.dir / file):
                continue
            if (run.dir / file).exists():
                (run.dir / file).replace(run.dir / f"{file}.corrupt")
                with log.open("a", encoding="utf-8") as out:
                    out.write(f"# {file} was unreadable; moved to {file}.corrupt and redone\n")
            began = time.monotonic()
            self.on_phase(run, step, None)
            rc = self._call(self.post_command + [step, str(run.dir), str(self.experiment_file)], log)
            self.on_phase(run, step, time.monotonic() - began)
            _add_seconds(run, step, time.monotonic() - began)
            if self.stop.is_set():
                return Outcome(run, "failed", step, "interrupted", time.monotonic() - start)
            if rc != 0 or not (run.dir / file).exists():
                return Outcome(run, "failed", step, f"exit status {rc}; see {log}: {_log_tail(log)}",
                               time.monotonic() - start)
        return Outcome(run, "complete", seconds=time.monotonic() - start)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_experiment(config: ExperimentConfig, runs_dir: str | Path, jobs: int | None = None,
                   command: str = "", progress: bool = True, train_command: Sequence[str] | None = None,
                   post_command: Sequence[str] | None = None, backend: str = "local",
                   address: str | None = None) -> list[Outcome]:
    """Train, verify and evaluate every run of ``config`` under ``runs_dir``, ``jobs`` at once (default: cores).

    Writes ``experiment.json`` (the config and ``command``) first and ``summary.json`` (the outcomes) last. LPPO runs
    of an env without a configured cost limit start after every other run: the penalty-based runs then set the
    limit (``derive_cost_limits``), recorded in ``cost_limits.json`` and reused when the experiment is resumed.
    ``runs_dir`` is locked for the call: a second runner on it raises ``InUseError``.
    ``backend`` ``ray`` runs each run as a Ray task (``address``: the cluster; see ``crop_verify.backend``) with the
    same skip, resume and failure rules; ``jobs`` then caps the runs in flight (default: as many as Ray schedules).
    Ctrl-C or SIGTERM stops the running steps (their processes are terminated) and raises ``KeyboardInterrupt``.
    ``train_command`` and ``post_command`` replace the trainer and the post-training steps (tests use fakes).
    """
    began = time.monotonic()
    runs_dir = Path(runs_dir)
    if jobs is not None and jobs < 1:
        raise ValueError(f"jobs must be positive, got {jobs}")
    check_backend(backend, address)  # before the runs dir is touched
    if backend == "local":
        jobs = jobs or os.cpu_count() or 1
    with locked_dir(runs_dir, "experiment runner"):
        remove_stale_tmp(runs_dir)
        experiment_file = runs_dir / EXPERIMENT_FILE
        if experiment_file.exists() and read_experiment(experiment_file)[0] != config:
            raise ConfigError(f"{runs_dir} holds runs of a different config; choose another --out")
        atomic_write_json(experiment_file, document(EXPERIMENT_FORMAT, DOCUMENT_VERSION, {
            "command": command, "cwd": os.getcwd(), "config": config.to_dict()}))
        runs = plan_runs(config, runs_dir)
        with Progress(len(runs) * config.steps, config.name, "step", unit_scale=True, enabled=progress) as bar:
            outcomes = _run_all(config, runs, runs_dir, experiment_file, bar, progress, jobs, backend, address,
                                train_command, post_command)
        atomic_write_json(runs_dir / SUMMARY_FILE, document(SUMMARY_FORMAT, DOCUMENT_VERSION, {
            "jobs": jobs, "backend": backend, "wall_seconds": time.monotonic() - began,
            "outcomes": [o.to_dict() for o in outcomes]}))
    return outcomes


def _run_all(config: ExperimentConfig, runs: list[Run], runs_dir: Path, experiment_file: Path, bar: Progress,
             progress: bool, jobs: int | None, backend: str, address: str | None,
             train_command: Sequence[str] | None, post_command: Sequence[str] | None) -> list[Outcome]:
    """Every run through ``map_jobs``: the penalty-based ones first when LPPO's cost limits derive from them."""
    done_steps: dict[Run, int] = {}
    lock = threading.Lock()
    counts = {"complete": 0, "skipped": 0, "failed": 0}
    local = backend == "local"
    threads = max(1, (os.cpu_count() or 1) // jobs) if local and jobs else 1

    running: dict[str, int] = {}  # runs in each step (train, verify, evaluate) now

    def on_steps(run: Run | None, steps: int) -> None:
        with lock:
            if run is None:
                bar.update(0)
                return
            steps = min(config.steps, max(steps, done_steps.get(run, 0)))
            bar.update(steps - done_steps.get(run, 0))
            done_steps[run] = steps

    def show() -> None:
        now = " ".join(f"{step}:{n}" for step, n in running.items() if n)
        bar.set_postfix({**counts, **({"now": now} if now else {})})

    def on_phase(run: Run, step: str, seconds: float | None) -> None:
        """The steps running now beside the counts, and a line as a post-training step ends: the bar counts
        training steps only."""
        with lock:
            running[step] = running.get(step, 0) + (1 if seconds is None else -1)
            show()
            if seconds is not None and step != "train" and progress:
                bar.write(f"{run.label}: {step} done in {seconds:.0f} s")

    runner = _Runner(config, experiment_file, train_command or TRAIN_COMMAND, post_command or POST_COMMAND,
                     threads, on_steps, on_phase=on_phase)

    def executor() -> Callable[[Run], Outcome]:
        if local:
            return runner.execute
        # a Ray task carries plain data only and builds its runner on the worker (its python, its environment)
        return _RemoteRuns(config, experiment_file.resolve(), train_command, post_command, os.getcwd(),
                           dict(runner.cost_limits)).execute

    def failed(run: Run, exc: BaseException) -> Outcome:
        return Outcome(run, "failed", "runner", f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}")

    def record(outcome: Outcome) -> Outcome:
        on_steps(outcome.run, config.steps)
        with lock:
            counts[outcome.status] += 1
            show()
            if progress and outcome.status == "failed":
                bar.write(f"failed: {outcome.run.label} ({outcome.stage}): {outcome.message}")
        return outcome

    def each(batch: list[Run]) -> list[Outcome]:
        return [record(o) for o in map_jobs(executor(), batch, backend, address, jobs, on_error=failed,
                                            on_stop=runner.stop.set, num_cpus=threads)]

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
    derived = [r for r in runs if r.method == CONSTRAINED_METHOD and r.env not in config.cost_limits]
    try:
        outcomes = each([r for r in runs if r not in derived])
        if derived:
            limits_file = runs_dir / COST_LIMITS_FILE
            limits_record = derive_cost_limits(config, runs)
            if limits_file.exists():  # limits already given to lppo runs stay as recorded
                old = read_document(limits_file, COST_LIMITS_FORMAT, DOCUMENT_VERSION, ConfigError)
                limits_record["envs"].update(old.get("envs", {}))
            atomic_write_json(limits_file, limits_record)
            runner.cost_limits = {env: float(v["limit"]) for env, v in limits_record["envs"].items()}
            outcomes += each(derived)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return sorted(outcomes, key=lambda o: runs.index(o.run))


@dataclass(frozen=True)
class _RemoteRuns:
    """What a Ray task needs to execute one run: plain, picklable data; the runner is built on the worker, so its
    commands use the worker's python and environment. Paths are absolute (a file system shared by every node)."""

    config: ExperimentConfig
    experiment_file: Path
    train_command: Sequence[str] | None
    post_command: Sequence[str] | None
    cwd: str
    cost_limits: dict[str, float] = field(default_factory=dict)

    def execute(self, run: Run) -> Outcome:
        runner = _Runner(self.config, self.experiment_file, self.train_command or TRAIN_COMMAND,
                         self.post_command or POST_COMMAND, 1, lambda r, steps: None,
                         self.cwd if os.path.isdir(self.cwd) else None)
        runner.cost_limits = dict(self.cost_limits)
        remote = Run(run.method, run.env, run.seed, Path(self.cwd, run.dir) if not run.dir.is_absolute() else run.dir)
        outcome = runner.execute(remote)
        return Outcome(run, outcome.status, outcome.stage, outcome.message, outcome.seconds)


def format_summary(outcomes: Sequence[Outcome]) -> str:
    """One line of counts, then one line per failed run."""
    n = {s: sum(o.status == s for o in outcomes) for s in ("complete", "skipped", "failed")}
    lines = [f"{n['complete'] + n['skipped']}/{len(outcomes)} runs complete "
             f"({n['complete']} this time, {n['skipped']} already), {n['failed']} failed"]
    lines += [f"  failed {o.run.label} at {o.stage}: {o.message}" for o in outcomes if o.status == "failed"]
    return "\n".join(lines)


def read_experiment(path: str | Path) -> tuple[ExperimentConfig, str]:
    """The config and the command recorded in an ``experiment.json``."""
    path = Path(path)
    try:
        data = read_document(path, EXPERIMENT_FORMAT, DOCUMENT_VERSION, ConfigError)
        return config_from_dict(data["config"]), data.get("command", "")
    except (KeyError, TypeError, ConfigError) as exc:
        raise ConfigError(f"{path}: not a readable experiment record ({exc}); move it away, or use another runs "
                          f"dir") from None


def set_key(ref: str) -> str:
    """The name of a property set in file names: ``prior_work`` for ``prior_work`` or ``path/prior_work.json``."""
    return Path(ref).stem


def verify_run(run: Path, config: ExperimentConfig) -> None:
    """Certified bounds, with the sampled estimate beside them, of the verification properties on the run's policy.

    Each set of ``verification.also`` is written first, as ``run/verification_<name>.json``, then the main set as
    ``run/verification.json`` (the results document), unless interrupted; so a ``verification.json`` means the step
    is complete. The verifier is imported here, in the step's own process, so the runner itself stays light.
    """
    for ref in config.verification.also:
        _verify_set(run, config, ref, run / verification_file(set_key(ref)))
    _verify_set(run, config, config.verification.properties, run / POST_STEPS["verify"])


def _verify_set(run: Path, config: ExperimentConfig, ref: str, out: Path) -> None:
    """``verify_run`` for one property set ``ref``, written to ``out``."""
    from crop_verify.pipeline import verify_model
    from crop_verify.properties import load_properties
    from crop_verify.results import save_results

    v = config.verification
    options = v.verify_options()
    result = verify_model(run / POLICY_FILE, load_properties(ref), ref, options, samples=v.samples, seed=v.seed)
    if result.interrupted:
        raise KeyboardInterrupt
    save_results(result.document, out)


def evaluate_run(run: Path, config: ExperimentConfig) -> None:
    """Evaluation episodes of the run's policy on the evaluation env, written as ``run/evaluation.json``."""
    from crop_verify.evaluate import evaluate_policy

    ev = config.evaluation
    result = evaluate_policy(run / POLICY_FILE, ev.env, ev.episodes, ev.seed, ev.properties)
    atomic_write_json(run / POST_STEPS["evaluate"], {**result, "properties_file": ev.properties})


def _main(argv: Sequence[str]) -> int:
    """``python -m crop_verify.experiment verify|evaluate RUN_DIR EXPERIMENT_JSON``: one post-training step."""
    if len(argv) != 3 or argv[0] not in POST_STEPS:
        print(f"usage: python -m crop_verify.experiment {'|'.join(POST_STEPS)} RUN_DIR EXPERIMENT_JSON",
              file=sys.stderr)
        return 2
    from crop_verify.runtime import configure_process

    configure_process()
    step, run = argv[0], Path(argv[1])
    config, _ = read_experiment(argv[2])
    (verify_run if step == "verify" else evaluate_run)(run, config)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
