"""Safety properties: "in this box of observations, never decide a forbidden action".

A property set is a JSON document (format ``crop-verify/properties``, version 1, see docs/properties.md).
Everything is validated here, at the boundary; the rest of the package trusts a loaded ``PropertySet``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.io import atomic_write_text, check_header, parse_json, read_text

FORMAT = "crop-verify/properties"
VERSION = 1
DECISIONS = ("argmax", "argmin")
SOURCES = ("hardcoded", "crop")


class PropertyError(ValueError):
    """A property or property set is malformed; the message names the property and the field."""


@dataclass(frozen=True)
class Property:
    """One safety property: a box ``lower <= x <= upper`` in which the decision must avoid ``forbidden_actions``.

    A point violates the property when the network's decision (argmax of the outputs, or argmin) is one of
    the forbidden actions; ties count as violations.
    """

    name: str
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    forbidden_actions: tuple[int, ...]
    decision: str = "argmax"
    description: str = ""
    source: str = "hardcoded"
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"property {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise PropertyError("property: 'name' must be a non-empty string")
        lower = _floats(self.lower, f"{where}: 'lower'")
        upper = _floats(self.upper, f"{where}: 'upper'")
        if len(lower) != len(upper):
            raise PropertyError(f"{where}: 'lower' has {len(lower)} values but 'upper' has {len(upper)}")
        for i, (lo, hi) in enumerate(zip(lower, upper)):
            if lo > hi:
                raise PropertyError(f"{where}: lower[{i}] = {lo} is greater than upper[{i}] = {hi}")
        actions = tuple(self.forbidden_actions)
        if not actions or not all(isinstance(a, (int, np.integer)) and not isinstance(a, bool) for a in actions):
            raise PropertyError(f"{where}: 'forbidden_actions' must be a non-empty list of action indices")
        if len(set(actions)) != len(actions):
            raise PropertyError(f"{where}: 'forbidden_actions' has repeated actions {list(actions)}")
        if self.decision not in DECISIONS:
            raise PropertyError(f"{where}: 'decision' must be one of {list(DECISIONS)}, got {self.decision!r}")
        if self.source not in SOURCES:
            raise PropertyError(f"{where}: 'source' must be one of {list(SOURCES)}, got {self.source!r}")
        if not isinstance(self.description, str):
            raise PropertyError(f"{where}: 'description' must be a string")
        if not isinstance(self.provenance, Mapping):
            raise PropertyError(f"{where}: 'provenance' must be an object")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "forbidden_actions", tuple(int(a) for a in actions))

    @property
    def input_size(self) -> int:
        return len(self.lower)

    def contains(self, x: Sequence[float]) -> bool:
        """Whether the point ``x`` lies in the property's box (bounds included)."""
        x = np.asarray(x, dtype=np.float64)
        return bool(np.all(x >= np.asarray(self.lower)) and np.all(x <= np.asarray(self.upper)))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "lower": list(self.lower),
            "upper": list(self.upper),
            "forbidden_actions": list(self.forbidden_actions),
            "decision": self.decision,
            "description": self.description,
            "source": self.source,
        }
        if self.provenance:
            out["provenance"] = dict(self.provenance)
        return out


@dataclass(frozen=True)
class PropertySet:
    """A validated collection of properties over one input size and one action count."""

    input_size: int
    num_actions: int
    properties: tuple[Property, ...]
    input_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        for key in ("input_size", "num_actions"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise PropertyError(f"property set: '{key}' must be a positive integer, got {value!r}")
        object.__setattr__(self, "properties", tuple(self.properties))
        names = [p.name for p in self.properties]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise PropertyError(f"property set: property names must be unique, repeated: {duplicates}")
        for key, size in (("input_names", self.input_size), ("action_names", self.num_actions)):
            value = getattr(self, key)
            if value is None:
                continue
            value = tuple(value)
            if len(value) != size or not all(isinstance(v, str) for v in value):
                raise PropertyError(f"property set: '{key}' must be a list of {size} strings")
            object.__setattr__(self, key, value)
        for p in self.properties:
            if p.input_size != self.input_size:
                raise PropertyError(
                    f"property {p.name!r}: 'lower'/'upper' have {p.input_size} values, "
                    f"but input_size is {self.input_size}"
                )
            bad = [a for a in p.forbidden_actions if not 0 <= a < self.num_actions]
            if bad:
                raise PropertyError(
                    f"property {p.name!r}: 'forbidden_actions' {bad} out of range for {self.num_actions} actions"
                )

    def __len__(self) -> int:
        return len(self.properties)

    def __iter__(self):
        return iter(self.properties)

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of every box, float64 arrays of shape (len(self), input_size)."""
        lower = np.array([p.lower for p in self.properties], dtype=np.float64).reshape(-1, self.input_size)
        upper = np.array([p.upper for p in self.properties], dtype=np.float64).reshape(-1, self.input_size)
        return lower, upper

    def forbidden_mask(self) -> np.ndarray:
        """Boolean array (len(self), num_actions): True where the action is forbidden by that property."""
        mask = np.zeros((len(self.properties), self.num_actions), dtype=bool)
        for i, p in enumerate(self.properties):
            mask[i, list(p.forbidden_actions)] = True
        return mask

    def decisions(self) -> np.ndarray:
        """Boolean array (len(self),): True where the property's decision is argmin."""
        return np.array([p.decision == "argmin" for p in self.properties], dtype=bool)

    def with_properties(self, properties: Iterable[Property]) -> PropertySet:
        return PropertySet(self.input_size, self.num_actions, tuple(properties), self.input_names, self.action_names)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION,
                               "input_size": self.input_size, "num_actions": self.num_actions}
        if self.input_names is not None:
            out["input_names"] = list(self.input_names)
        if self.action_names is not None:
            out["action_names"] = list(self.action_names)
        out["properties"] = [p.to_dict() for p in self.properties]
        return out


_PROPERTY_KEYS = {"name", "lower", "upper", "forbidden_actions", "decision", "description", "source", "provenance"}
_SET_KEYS = {"format", "version", "input_size", "num_actions", "input_names", "action_names", "properties"}


def _floats(values: Any, where: str) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise PropertyError(f"{where} must be a list of numbers")
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PropertyError(f"{where}[{i}] is not a number: {v!r}")
        if not math.isfinite(float(v)):
            raise PropertyError(f"{where}[{i}] is not finite: {v!r}")
        out.append(float(v))
    return tuple(out)


def property_from_dict(data: Any, index: int = 0) -> Property:
    """Build a ``Property`` from its JSON object, rejecting unknown or missing keys."""
    if not isinstance(data, Mapping):
        raise PropertyError(f"properties[{index}]: must be an object")
    name = data.get("name", f"properties[{index}]")
    label = f"property {name!r}"
    unknown = sorted(set(data) - _PROPERTY_KEYS)
    if unknown:
        raise PropertyError(f"{label}: unknown keys {unknown}")
    missing = sorted({"name", "lower", "upper", "forbidden_actions"} - set(data))
    if missing:
        raise PropertyError(f"{label}: missing keys {missing}")
    try:
        return Property(
            name=data["name"],
            lower=data["lower"],
            upper=data["upper"],
            forbidden_actions=data["forbidden_actions"]
            if isinstance(data["forbidden_actions"], list) else (),
            decision=data.get("decision", "argmax"),
            description=data.get("description", ""),
            source=data.get("source", "hardcoded"),
            provenance=data.get("provenance", {}),
        )
    except TypeError as exc:
        raise PropertyError(f"{label}: {exc}") from None


def property_set_from_dict(data: Any) -> PropertySet:
    """Validate a version-1 property-set document."""
    check_header(data, FORMAT, VERSION, "property set", PropertyError)
    unknown = sorted(set(data) - _SET_KEYS)
    if unknown:
        raise PropertyError(f"property set: unknown keys {unknown}")
    missing = sorted({"input_size", "num_actions", "properties"} - set(data))
    if missing:
        raise PropertyError(f"property set: missing keys {missing}")
    if not isinstance(data["properties"], list):
        raise PropertyError("property set: 'properties' must be a list")
    props = tuple(property_from_dict(p, i) for i, p in enumerate(data["properties"]))
    return PropertySet(
        input_size=data["input_size"],
        num_actions=data["num_actions"],
        properties=props,
        input_names=data.get("input_names"),
        action_names=data.get("action_names"),
    )


def load_properties(path: str | Path) -> PropertySet:
    """Read and validate a property-set JSON file; every problem raises ``PropertyError`` with one clear line."""
    data = parse_json(read_text(path, PropertyError), path, PropertyError)
    try:
        return property_set_from_dict(data)
    except PropertyError as exc:
        raise PropertyError(f"{path}: {exc}") from None


def save_properties(props: PropertySet, path: str | Path) -> None:
    """Write a property set as version-1 JSON, atomically."""
    atomic_write_text(path, json.dumps(props.to_dict(), indent=1) + "\n")
