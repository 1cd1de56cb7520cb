"""The run directory of a training run (docs/architecture.md, "Files a training run writes").

``config.json`` (every option), ``metrics.csv`` (one row per update), ``checkpoint.pt`` (atomic), and at the end
``policy.onnx``, ``properties.json`` and the ``done`` marker. A resumed run truncates ``metrics.csv`` to the rows of
its last checkpoint, so rows are neither lost nor duplicated. ``RunDir`` is a context manager that locks the folder:
a second trainer on the same directory is refused instead of interleaving rows with the first.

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
    read_document,
    remove_stale_tmp,
)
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
)
from crop_verify.rl.config import TrainConfig
from crop_verify.rl.ppo import DIAGNOSTIC_COLUMNS, METRIC_COLUMNS, Trainer

DONE = DONE_FILE
_ARRAY_TAG = "__ndarray__"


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
    what_to_do = "delete it to start this run over with --resume, or restore a good copy"
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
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

    def __enter__(self) -> RunDir:
        """Lock the directory for this process (``InUseError`` if another holds it) and drop stale temporaries."""
        self._stack.enter_context(locked_dir(self.path, "training run"))
        remove_stale_tmp(self.path)
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()

    @property
    def finished(self) -> bool:
        return (self.path / DONE).exists()

    def _content(self) -> list[Path]:
        return list(self.path.iterdir()) if self.path.is_dir() else []

    def prepare(self, config: TrainConfig, resume: bool) -> dict[str, Any] | None:
        """Start a new run or reopen this one; return the checkpoint to resume from (None: from scratch).

        Raises ``RunError`` for a directory holding another run (a different config), an unfinished run of the
        same config without ``resume``, other files, or a checkpoint or metrics file that is corrupt or does not
        match the other. A finished run is left as it is (check ``finished``).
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
            state = self._load_checkpoint() if self.checkpoint_file.exists() else None
            self._truncate_metrics(state["update"] if state else 0)
            return state
        if self._content():
            raise RunError(f"{self.path} is not empty and holds no training run")
        atomic_write_json(self.config_file, document(TRAIN_CONFIG_FORMAT, DOCUMENT_VERSION, wanted))
        self._truncate_metrics(0)
        return None

    def _load_checkpoint(self) -> dict[str, Any]:
        return read_checkpoint(self.checkpoint_file)

    def restore(self, trainer: Trainer, state: dict[str, Any]) -> None:
        """Load a checkpoint from ``prepare`` into ``trainer``; one that does not fit raises ``RunError``."""
        try:
            trainer.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
            raise RunError(f"{self.checkpoint_file}: does not fit this run ({type(exc).__name__}: "
                           f"{str(exc)[:120]}); delete it to start this run over with --resume") from None

    def _truncate_metrics(self, updates: int) -> None:
        """Keep the rows of updates 1..``updates``; fewer complete rows than that (a truncated file) raise.

        A file written before the ``DIAGNOSTIC_COLUMNS`` existed keeps its rows with those cells empty, under the
        current header.
        """
        rows, header = [], []
        if self.metrics_file.exists():
            with self.metrics_file.open(newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                rows = [r for r in reader if r.get("update", "").isdigit() and int(r["update"]) <= updates]
                header = reader.fieldnames or []
        required = [c for c in METRIC_COLUMNS if c in header or c not in DIAGNOSTIC_COLUMNS]
        complete = [r for r in rows if None not in r and all(r.get(c) is not None for c in required)]
        if [int(r["update"]) for r in complete] != list(range(1, updates + 1)):
            raise RunError(f"{self.metrics_file}: holds {len(complete)} complete rows of the {updates} updates in "
                           f"{self.checkpoint_file.name} (truncated or edited); restore it, or delete {self.path} "
                           f"to train this run again")
        out = io.StringIO()
        writer = csv.DictWriter(out, METRIC_COLUMNS, restval="", lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(complete)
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
