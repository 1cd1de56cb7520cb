"""The process runner: every run's steps as subprocesses, ``jobs`` runs at once, locally or as Ray tasks.

Each step runs in its own process group that dies with the runner (``_die_with_parent``); Ctrl-C or SIGTERM stops
them all (``_stop_process``). The trainer's output is staged beside the run dir while it runs (the trainer starts only
in an empty dir) and then appended to ``train.log``; the wall time of each step is summed in ``timing.json``. The
runner writes ``experiment.json`` (the config and the command) first and ``summary.json`` (the outcomes) last.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crop_verify.backend import check_backend, map_jobs
from crop_verify.errors import ConfigError
from crop_verify.experiment.config import ExperimentConfig, config_from_dict, is_number
from crop_verify.experiment.plan import (
    POST_STEPS,
    Run,
    derive_cost_limits,
    is_complete,
    output_ok,
    plan_runs,
    train_args,
)
from crop_verify.io import atomic_write_json, document, locked_dir, read_document, remove_stale_tmp
from crop_verify.progress import Progress
from crop_verify.registry import (
    CONFIG_FILE,
    CONSTRAINED_METHOD,
    COST_LIMITS_FILE,
    COST_LIMITS_FORMAT,
    DOCUMENT_VERSION,
    EXPERIMENT_FILE,
    EXPERIMENT_FORMAT,
    FINISHED_FILES,
    METRICS_FILE,
    PENALTY_METHODS,
    SUMMARY_FILE,
    SUMMARY_FORMAT,
    TIMING_FILE,
    TIMING_FORMAT,
    TRAIN_LOG,
    is_finished,
)

TRAIN_COMMAND = (sys.executable, "-m", "crop_verify", "train", "--quiet")
POST_COMMAND = (sys.executable, "-m", "crop_verify.experiment")
"""The post-training steps' command (``crop_verify.experiment.steps``), followed by ``STEP RUN_DIR EXPERIMENT_JSON``."""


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
    if not isinstance(seconds, dict) or not all(is_number(v) for v in seconds.values()):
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
        self.train_only: frozenset[Run] = frozenset()  # runs whose post-training steps wait (outcome "trained")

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
        if run in self.train_only:
            return Outcome(run, "trained", seconds=time.monotonic() - start)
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
    of an env without a configured cost limit start after every other run's training: the penalty-based runs then
    set the limit (``derive_cost_limits``), recorded in ``cost_limits.json`` and reused when the experiment is
    resumed, and their verification and evaluation run beside LPPO's training.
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
    """Every run through ``map_jobs``: when LPPO's cost limits derive from the penalty-based runs, those are trained
    first, then LPPO trains while they are verified and evaluated."""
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
                           dict(runner.cost_limits), runner.train_only).execute

    def failed(run: Run, exc: BaseException) -> Outcome:
        return Outcome(run, "failed", "runner", f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}")

    def record(outcome: Outcome) -> Outcome:
        on_steps(outcome.run, config.steps)
        if outcome.status == "trained":  # half done: its post-training steps come in the second pass
            return outcome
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
    # the limits need only the penalty runs' training: their verification and evaluation wait for the second pass,
    # beside LPPO's training, so that no core waits for them
    runner.train_only = frozenset(r for r in runs if r.method in PENALTY_METHODS and r.env in {d.env for d in derived})
    try:
        first = each([r for r in runs if r not in derived])
        outcomes = [o for o in first if o.status != "trained"]
        runner.train_only = frozenset()
        if derived:
            limits_file = runs_dir / COST_LIMITS_FILE
            limits_record = derive_cost_limits(config, runs)
            if limits_file.exists():  # limits already given to lppo runs stay as recorded
                old = read_document(limits_file, COST_LIMITS_FORMAT, DOCUMENT_VERSION, ConfigError)
                limits_record["envs"].update(old.get("envs", {}))
            atomic_write_json(limits_file, limits_record)
            runner.cost_limits = {env: float(v["limit"]) for env, v in limits_record["envs"].items()}
            outcomes += each(derived + [o.run for o in first if o.status == "trained"])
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
    train_only: frozenset[Run] = frozenset()

    def execute(self, run: Run) -> Outcome:
        runner = _Runner(self.config, self.experiment_file, self.train_command or TRAIN_COMMAND,
                         self.post_command or POST_COMMAND, 1, lambda r, steps: None,
                         self.cwd if os.path.isdir(self.cwd) else None)
        runner.cost_limits = dict(self.cost_limits)
        remote = Run(run.method, run.env, run.seed, Path(self.cwd, run.dir) if not run.dir.is_absolute() else run.dir)
        runner.train_only = frozenset([remote]) if run in self.train_only else frozenset()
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

