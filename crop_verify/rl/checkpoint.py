"""The run directory of a training run (docs/architecture.md, "Files a training run writes").

``config.json`` (every option), ``metrics.csv`` (one row per update), ``checkpoint.pt`` (atomic), and at the end
``policy.onnx``, ``properties.json`` and the ``done`` marker. A resumed run truncates ``metrics.csv`` to the rows of
its last checkpoint, so rows are neither lost nor duplicated.
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path
from typing import Any

import torch

from crop_verify.envs.navigation import ACTION_NAMES, OBSERVATION_NAMES
from crop_verify.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from crop_verify.onnx_io import export_onnx
from crop_verify.properties import save_properties
from crop_verify.rl.config import TrainConfig
from crop_verify.rl.ppo import METRIC_COLUMNS, Trainer

DONE = "done"


class RunError(ValueError):
    """The output directory cannot hold this run; the message says why in one line."""


class RunDir:
    """Reading and writing one run directory."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config_file = self.path / "config.json"
        self.metrics_file = self.path / "metrics.csv"
        self.checkpoint_file = self.path / "checkpoint.pt"

    @property
    def finished(self) -> bool:
        return (self.path / DONE).exists()

    def prepare(self, config: TrainConfig, resume: bool) -> dict[str, Any] | None:
        """Start a new run or reopen this one; return the checkpoint to resume from (None: from scratch).

        Raises ``RunError`` for a directory holding another run (a different config), an unfinished run of the
        same config without ``resume``, or other files. A finished run is left as it is (check ``finished``).
        """
        wanted = config.to_dict()
        if self.config_file.exists():
            try:
                held = json.loads(self.config_file.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError) as exc:
                raise RunError(f"{self.config_file}: unreadable ({exc})") from None
            differ = sorted(k for k in set(wanted) | set(held) if wanted.get(k) != held.get(k))
            if differ:
                raise RunError(f"{self.path} holds another run (different {', '.join(differ)}); "
                               f"use another --out or the same options")
            if self.finished:
                return None
            if not resume:
                raise RunError(f"{self.path} holds an unfinished run with these options; pass --resume to continue")
            state = torch.load(self.checkpoint_file, weights_only=False) if self.checkpoint_file.exists() else None
            self._truncate_metrics(state["update"] if state else 0)
            return state
        if self.path.exists() and any(self.path.iterdir()):
            raise RunError(f"{self.path} is not empty and holds no training run")
        atomic_write_json(self.config_file, wanted)
        self._truncate_metrics(0)
        return None

    def _truncate_metrics(self, updates: int) -> None:
        rows = []
        if self.metrics_file.exists():
            with self.metrics_file.open(newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f) if r.get("update", "").isdigit() and int(r["update"]) <= updates]
        out = io.StringIO()
        writer = csv.DictWriter(out, METRIC_COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.metrics_file, out.getvalue())

    def append(self, row: dict[str, Any]) -> None:
        with self.metrics_file.open("a", newline="", encoding="utf-8") as f:
            csv.writer(f, lineterminator="\n").writerow(
                [format(row[k], ".6g") if isinstance(row[k], float) else row[k] for k in METRIC_COLUMNS])

    def save_checkpoint(self, trainer: Trainer) -> None:
        buffer = io.BytesIO()
        torch.save(trainer.state_dict(), buffer)
        atomic_write_bytes(self.checkpoint_file, buffer.getvalue())

    def finish(self, trainer: Trainer) -> None:
        """Write ``policy.onnx`` (the actor), ``properties.json`` (every CROP property) and the ``done`` marker."""
        export_onnx(trainer.agent.actor, self.path / "policy.onnx", trainer.obs_size)
        trainer.collector.end_all()
        names = ((OBSERVATION_NAMES, ACTION_NAMES)
                 if (trainer.obs_size, trainer.num_actions) == (len(OBSERVATION_NAMES), len(ACTION_NAMES))
                 else (None, None))
        archive = trainer.collector.archive.to_property_set(trainer.obs_size, trainer.num_actions, *names)
        save_properties(archive, self.path / "properties.json")
        atomic_write_text(self.path / DONE, time.strftime("%Y-%m-%dT%H:%M:%SZ\n", time.gmtime()))
