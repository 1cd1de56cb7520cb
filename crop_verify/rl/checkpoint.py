"""The run directory of a training run (docs/architecture.md, "Files a training run writes").

``config.json`` (every option), ``metrics.csv`` (one row per update), ``checkpoint.pt`` (atomic), and at the end
``policy.onnx``, ``properties.json`` and the ``done`` marker. A resumed run truncates ``metrics.csv`` to the rows of
its last checkpoint, so rows are neither lost nor duplicated, and only once the checkpoint has been loaded into the
trainer: a checkpoint that does not fit leaves every file as it was. A run whose checkpoint is missing although its
rows show one was written is refused, not restarted. ``RunDir`` is a context manager that locks the folder: a second
trainer on the same directory is refused instead of interleaving rows with the first.

Checkpoints hold tensors and JSON-able values only and are read with ``torch.load(weights_only=True)``, so a
crafted file cannot run code; numpy arrays of the trainer's state travel as tagged tensors.
"""

from __future__ import annotations

import csv
import io
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crop_verify.envs.navigation import ACTION_NAMES, OBSERVATION_NAMES
from crop_verify.errors import InputError
from crop_verify.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    document,
    locked_dir,
    read_bytes,
    read_csv,
    read_document,
    remove_stale_tmp,
)
from crop_verify.limits import MAX_DATA_BYTES
from crop_verify.onnx_io import export_onnx
from crop_verify.properties import save_properties
from crop_verify.registry import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    DOCUMENT_VERSION,
    DONE_FILE,
    METRICS_FILE,
    POLICY_FILE,
    PROPERTIES_FILE,
    TRAIN_CONFIG_FORMAT,
    is_finished,
)
from crop_verify.rl.config import TrainConfig
from crop_verify.rl.ppo import DIAGNOSTIC_COLUMNS, METRIC_COLUMNS, Trainer

DONE = DONE_FILE
_ARRAY_TAG = "__ndarray__"
START_OVER = f"delete it and {METRICS_FILE} to train this run again from update 0"


class RunError(InputError):
    """The output directory cannot hold this run; the message says why in one line."""


def encode_state(value: Any) -> Any:
    """``value`` with numpy arrays as tagged tensors and numpy scalars as Python numbers, for a weights-only file.

    Anything that is not a tensor, an array, a number, a string, None or a list, tuple or str-keyed dict of those
    raises ``TypeError``: such a value could not be read back without unpickling code.
    """
    if isinstance(value, torch.Tensor) or value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray):
        return {_ARRAY_TAG: torch.from_numpy(np.ascontiguousarray(value)).clone()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return type(value)(encode_state(v) for v in value)
    if isinstance(value, dict) and all(isinstance(k, (str, int)) for k in value):
        return {k: encode_state(v) for k, v in value.items()}
    raise TypeError(f"cannot checkpoint a {type(value).__name__}")


def decode_state(value: Any) -> Any:
    """The inverse of ``encode_state``."""
    if isinstance(value, dict):
        if set(value) == {_ARRAY_TAG}:
            return value[_ARRAY_TAG].numpy()
        return {k: decode_state(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(decode_state(v) for v in value)
    return value


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The trainer state in a ``checkpoint.pt``, read weights-only; a corrupt or foreign file raises ``RunError``."""
    what_to_do = f"restore a good copy, or {START_OVER}"
    data = read_bytes(path, RunError, MAX_DATA_BYTES)
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError) for bad files
        reason = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
        raise RunError(f"{path}: not a readable checkpoint ({reason}); {what_to_do}") from None
    update = state.get("update") if isinstance(state, dict) else None
    if not isinstance(update, int) or isinstance(update, bool) or update < 0:
        raise RunError(f"{path}: not a checkpoint of this trainer; {what_to_do}")
    return decode_state(state)


def read_config(path: Path) -> dict[str, Any]:
    """The options of a run's ``config.json`` (``TrainConfig.to_dict``), without its header; a file without one
    (written before version 1) is the options themselves. A malformed file raises ``RunError`` with one line."""
    doc = read_document(path, TRAIN_CONFIG_FORMAT, DOCUMENT_VERSION, RunError, legacy=True)
    return {k: v for k, v in doc.items() if k not in ("format", "version")}


class RunDir:
    """Reading and writing one run directory; ``with RunDir(path) as run`` holds its lock."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config_file = self.path / CONFIG_FILE
        self.metrics_file = self.path / METRICS_FILE
        self.checkpoint_file = self.path / CHECKPOINT_FILE
        self._stack = ExitStack()
        self._kept: list[dict[str, Any]] = []  # the rows ``restore`` keeps, checked by ``prepare``

    def __enter__(self) -> RunDir:
        """Lock the directory for this process (``InUseError`` if another holds it) and drop stale temporaries."""
        self._stack.enter_context(locked_dir(self.path, "training run"))
        remove_stale_tmp(self.path)
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()

    @property
    def finished(self) -> bool:
        """Whether the run is finished (``registry.is_finished``: a ``done`` marker alone is not enough)."""
        return is_finished(self.path)

    def _content(self) -> list[Path]:
        return list(self.path.iterdir()) if self.path.is_dir() else []

    def prepare(self, config: TrainConfig, resume: bool) -> dict[str, Any] | None:
        """Start a new run or reopen this one; return the checkpoint to resume from (None: from scratch).

        Raises ``RunError`` for a directory holding another run (a different config), an unfinished run of the
        same config without ``resume``, other files, a checkpoint or metrics file that is corrupt or does not
        match the other, or a missing checkpoint where the metrics show one was written. A finished run is left as
        it is (check ``finished``). Nothing is changed before ``restore`` has loaded the checkpoint: its rows are
        only checked here.
        """
        wanted = config.to_dict()
        if self.config_file.exists():
            held = read_config(self.config_file)
            differ = sorted(k for k in set(wanted) | set(held) if wanted.get(k) != held.get(k))
            if differ:
                raise RunError(f"{self.path} holds another run (different {', '.join(differ)}); "
                               f"use another --out or the same options")
            if self.finished:
                return None
            if not resume:
                raise RunError(f"{self.path} holds an unfinished run with these options; pass --resume to continue")
            if self.checkpoint_file.exists():
                state = self._load_checkpoint()
                self._kept = self._metric_rows(state["update"])
                return state
            written = self._metric_rows(None)
            if len(written) >= config.checkpoint_every:
                raise RunError(f"{self.checkpoint_file}: missing, but {self.metrics_file.name} holds {len(written)} "
                               f"updates and a checkpoint is written every {config.checkpoint_every}; restore it, or "
                               f"delete {self.metrics_file.name} too to train this run again from update 0")
            self._write_metrics([])  # killed before its first checkpoint: those rows are trained again
            return None
        if self._content():
            raise RunError(f"{self.path} is not empty and holds no training run")
        atomic_write_json(self.config_file, document(TRAIN_CONFIG_FORMAT, DOCUMENT_VERSION, wanted))
        self._write_metrics([])
        return None

    def _load_checkpoint(self) -> dict[str, Any]:
        return read_checkpoint(self.checkpoint_file)

    def restore(self, trainer: Trainer, state: dict[str, Any]) -> None:
        """Load a checkpoint from ``prepare`` into ``trainer``, then keep the rows of its updates in metrics.csv;
        one that does not fit raises ``RunError`` and changes no file."""
        try:
            trainer.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as exc:
            raise RunError(f"{self.checkpoint_file}: does not fit this run ({type(exc).__name__}: "
                           f"{' '.join(str(exc).split())[:120]}); {START_OVER}") from None
        self._write_metrics(self._kept)

    def _metric_rows(self, updates: int | None) -> list[dict[str, Any]]:
        """The complete rows of updates 1..``updates`` (``None``: every complete row from update 1 on, in order); a
        file with fewer than ``updates`` of them (truncated or edited) raises ``RunError``. Reads only.

        A file written before the ``DIAGNOSTIC_COLUMNS`` existed has its rows with those cells empty.
        """
        header, rows = read_csv(self.metrics_file, RunError) if self.metrics_file.exists() else ([], [])
        required = [c for c in METRIC_COLUMNS if c in header or c not in DIAGNOSTIC_COLUMNS]
        complete = []
        for r in rows:  # the rows 1, 2, ... while they are complete
            if r.get("update") != str(len(complete) + 1) or None in r or any(r.get(c) is None for c in required):
                break
            complete.append(r)
        if updates is None:
            return complete
        if len(complete) < updates:
            raise RunError(f"{self.metrics_file}: holds {len(complete)} complete rows of the {updates} updates in "
                           f"{self.checkpoint_file.name} (truncated or edited); restore it, or delete {self.path} "
                           f"to train this run again")
        return complete[:updates]

    def _write_metrics(self, rows: list[dict[str, Any]]) -> None:
        """Rewrite metrics.csv atomically: the current header and ``rows`` (a missing cell left empty)."""
        out = io.StringIO()
        writer = csv.DictWriter(out, METRIC_COLUMNS, restval="", lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.metrics_file, out.getvalue())

    def append(self, row: dict[str, Any]) -> None:
        with self.metrics_file.open("a", newline="", encoding="utf-8") as f:
            csv.writer(f, lineterminator="\n").writerow(
                [format(row[k], ".6g") if isinstance(row[k], float) else row[k] for k in METRIC_COLUMNS])

    def save_checkpoint(self, trainer: Trainer) -> None:
        buffer = io.BytesIO()
        torch.save(encode_state(trainer.state_dict()), buffer)
        atomic_write_bytes(self.checkpoint_file, buffer.getvalue())

    def finish(self, trainer: Trainer) -> None:
        """Write ``policy.onnx`` (the actor), ``properties.json`` (every CROP property) and the ``done`` marker."""
        export_onnx(trainer.agent.actor, self.path / POLICY_FILE, trainer.obs_size)
        trainer.collector.end_all()
        names = ((OBSERVATION_NAMES, ACTION_NAMES)
                 if (trainer.obs_size, trainer.num_actions) == (len(OBSERVATION_NAMES), len(ACTION_NAMES))
                 else (None, None))
        archive = trainer.collector.archive.to_property_set(trainer.obs_size, trainer.num_actions, *names)
        save_properties(archive, self.path / PROPERTIES_FILE)
        atomic_write_text(self.path / DONE, time.strftime("%Y-%m-%dT%H:%M:%SZ\n", time.gmtime()))
