"""How to verify, defined once: the verifier's options with their defaults, validation and help, read by the
verifier, the ``crop-verify verify`` command (its options are generated from these fields) and the experiment's
``[verification]`` table. Importing this module imports neither torch nor numpy's heavy users.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any

from crop_verify.errors import InputError
from crop_verify.limits import MAX_SECONDS
from crop_verify.registry import (
    BOUNDS,
    BRANCHINGS,
    DEFAULT_BOUNDS,
    DEFAULT_BRANCHING,
    DEFAULT_SEMANTICS,
    SEMANTICS,
)

SAMPLES = 10_000
"""Uniform points per property for the sampled estimate reported beside the certified bounds."""
CHECK_POINTS = 64
"""Random points per property box at which the extracted network is checked against onnxruntime."""


def _user(help: str, key: str | None = None, choices: tuple[str, ...] | None = None) -> dict[str, Any]:
    """A user-facing option: its help, its name on the command line and in configs (default: the field's), and
    its choices."""
    return {"help": help, "key": key, "choices": choices}


@dataclass(frozen=True)
class VerifyOptions:
    """How to verify: bound rule, split-dimension rule, arithmetic and the anytime stop rules. (torch's thread count
    is the process's: ``runtime.configure_process``.)"""

    time_limit: float = field(default=60.0, metadata=_user("Seconds per property."))
    tolerance_pct: float = field(default=0.01, metadata=_user(
        "Stop when upper - lower is at most this many percentage points.", key="tolerance"))
    bounds: str = field(default=DEFAULT_BOUNDS, metadata=_user(
        "Interval bounds, CROWN-style linear bounds, or those with optimised ReLU slopes (alpha-CROWN; slower per "
        "box).", choices=BOUNDS))
    branching: str = field(default=DEFAULT_BRANCHING, metadata=_user(
        "How each box picks its split dimension.", choices=BRANCHINGS))
    semantics: str = field(default=DEFAULT_SEMANTICS, metadata=_user(
        "float32: the model as onnxruntime runs it (every layer's float32 rounding bounded); float64: the extracted "
        "network in exact arithmetic.", choices=SEMANTICS))
    batch_size: int = field(default=4096, metadata=_user("Boxes bounded per batch."))
    max_boxes: int = field(default=2_000_000, metadata=_user("Open boxes kept at most (memory cap)."))
    witnesses: bool = False
    stop_at_violation: bool = False  # stop as soon as one box is certified violating everywhere (a witness)

    def __post_init__(self) -> None:
        for name, choices in (("bounds", BOUNDS), ("branching", BRANCHINGS), ("semantics", SEMANTICS)):
            value = getattr(self, name)
            if value not in choices:
                raise InputError(f"verify options: {name!r} must be one of {list(choices)}, got {value!r}")
        if not _real(self.tolerance_pct) or not 0 <= self.tolerance_pct <= 100:
            raise InputError(f"verify options: 'tolerance_pct' must be in [0, 100] percentage points, "
                             f"got {self.tolerance_pct!r}")
        if not _real(self.time_limit) or not math.isfinite(self.time_limit) or not 0 < self.time_limit <= MAX_SECONDS:
            raise InputError(f"verify options: 'time_limit' must be a positive, finite number of seconds (at most "
                             f"{MAX_SECONDS:g}), got {self.time_limit!r}")
        for key, low in (("batch_size", 2), ("max_boxes", 1)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"verify options: {key!r} must be an integer >= {low}, got {value!r}")
        if self.max_boxes < self.batch_size:
            raise InputError(f"verify options: 'max_boxes' ({self.max_boxes}) must be at least 'batch_size' "
                             f"({self.batch_size})")
        for key in ("witnesses", "stop_at_violation"):
            if not isinstance(getattr(self, key), bool):
                raise InputError(f"verify options: {key!r} must be true or false, got {getattr(self, key)!r}")

    @staticmethod
    def user_fields() -> list[Field]:
        """The options a user sets (command line, experiment configs), in order."""
        return [f for f in fields(VerifyOptions) if "help" in f.metadata]

    @staticmethod
    def key(f: Field) -> str:
        """A user field's name on the command line (``--`` + dashes) and in configs."""
        return f.metadata["key"] or f.name

    @classmethod
    def from_user(cls, values: dict[str, Any], **internal: Any) -> VerifyOptions:
        """Options from user keys (``key``): None keeps a default; unknown keys raise ``InputError``."""
        by_key = {cls.key(f): f.name for f in cls.user_fields()}
        unknown = sorted(set(values) - set(by_key))
        if unknown:
            raise InputError(f"verify options: unknown {unknown}, expected some of {sorted(by_key)}")
        return cls(**{by_key[k]: v for k, v in values.items() if v is not None}, **internal)

    @staticmethod
    def default(f: Field) -> Any:
        return None if f.default is MISSING else f.default


def _real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
