"""Safety properties: "in this box of observations, never decide a forbidden action", or, in general, "never reach
this unsafe output region" (a disjunction of conjunctions of linear inequalities over the outputs).

A property set is a JSON document (format ``crop-verify/properties``, version 1, see docs/properties.md).
Everything is validated here, at the boundary; the rest of the package trusts a loaded ``PropertySet``.
"""

from __future__ import annotations

import json
import math
import operator
from collections import Counter
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.errors import InputError
from crop_verify.io import UNSAFE_CHARS, atomic_write_text, check_header, parse_json, read_text
from crop_verify.limits import MAX_DATA_BYTES, MAX_NESTING, MAX_SPEC_NUMBERS
from crop_verify.shipped import resolve_properties

FORMAT = "crop-verify/properties"
VERSION = 1
DECISIONS = ("argmax", "argmin")
SOURCES = ("hardcoded", "crop")


class PropertyError(InputError):
    """A property or property set is malformed; the message names the property and the field."""


@dataclass(frozen=True)
class LinearConstraint:
    """sum_i coefficients[i] * y_i + constant >= 0 (non-strict: ties are unsafe)."""

    coefficients: tuple[float, ...]
    constant: float = 0.0

    def __post_init__(self) -> None:
        coefficients = _floats(self.coefficients, "'coefficients'")
        if not coefficients:
            raise PropertyError("'coefficients' must list one number per output, got none")
        (constant,) = _floats((self.constant,), "'constant'")
        object.__setattr__(self, "coefficients", coefficients)
        object.__setattr__(self, "constant", constant)


@dataclass(frozen=True)
class OutputRegion:
    """The unsafe outputs: some clause (a conjunction of constraints) holds entirely.

    An empty clause always holds (so the whole region does); at least one constraint must fix the output count.
    """

    clauses: tuple[tuple[LinearConstraint, ...], ...]

    def __post_init__(self) -> None:
        if isinstance(self.clauses, (str, bytes)) or not isinstance(self.clauses, Iterable):
            raise PropertyError("'clauses' must be a list of clauses")
        clauses = []
        for c, clause in enumerate(self.clauses):
            if isinstance(clause, (str, bytes)) or not isinstance(clause, Iterable):
                raise PropertyError(f"clause {c} must be a list of linear constraints")
            clause = tuple(clause)
            if not all(isinstance(k, LinearConstraint) for k in clause):
                raise PropertyError(f"clause {c} must hold only LinearConstraint values")
            clauses.append(clause)
        if not clauses:
            raise PropertyError("an unsafe region needs at least one clause")
        sizes = sorted({len(k.coefficients) for clause in clauses for k in clause})
        if not sizes:
            raise PropertyError("every clause is empty, so the output count is unknown; write the always-true "
                                "constraint with zero coefficients instead")
        if len(sizes) > 1:
            raise PropertyError(f"constraints have different numbers of coefficients {sizes}")
        object.__setattr__(self, "clauses", tuple(clauses))

    @property
    def num_outputs(self) -> int:
        """The number of outputs ``m`` every constraint is over."""
        return next(len(k.coefficients) for clause in self.clauses for k in clause)

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(spec (R, m) float64, offset (R,) float64, clause (R,) int64): row r holds when spec[r] @ y + offset[r] >= 0;
        a point is unsafe iff for some clause c every row with clause[r] == c holds."""
        rows = [(k, c) for c, clause in enumerate(self.clauses) for k in clause]
        spec = np.array([k.coefficients for k, _ in rows], dtype=np.float64)
        offset = np.array([k.constant for k, _ in rows], dtype=np.float64)
        return spec, offset, np.array([c for _, c in rows], dtype=np.int64)

    def holds(self, outputs: np.ndarray) -> np.ndarray:
        """Whether each row of ``outputs`` (N, m) lies in the unsafe region, (N,) bool, by the rule of ``matrices``."""
        outputs = np.asarray(outputs, dtype=np.float64)
        if outputs.ndim != 2 or outputs.shape[1] != self.num_outputs:
            raise ValueError(f"outputs must have shape (N, {self.num_outputs}), got {outputs.shape}")
        spec, offset, clause = self.matrices()
        failed = (outputs @ spec.T + offset < 0).astype(np.int64)
        member = np.zeros((len(clause), len(self.clauses)), dtype=np.int64)
        member[np.arange(len(clause)), clause] = 1
        return np.any(failed @ member == 0, axis=1)


@dataclass(frozen=True)
class Property:
    """One safety property: a box ``lower <= x <= upper`` in which the outputs must stay out of an unsafe region.

    Either ``forbidden_actions`` (with ``decision``): a point violates the property when the network's decision
    (argmax of the outputs, or argmin) is one of them, ties included; or ``unsafe``, a general ``OutputRegion``
    (``forbidden_actions`` is then ``()``). ``region`` gives both as an ``OutputRegion``.
    """

    name: str
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    forbidden_actions: tuple[int, ...] = ()
    decision: str = "argmax"
    description: str = ""
    source: str = "hardcoded"
    provenance: Mapping[str, Any] = field(default_factory=dict)
    unsafe: OutputRegion | None = None

    def __post_init__(self) -> None:
        where = f"property {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise PropertyError("property: 'name' must be a non-empty string")
        check_name(self.name, "property: 'name'")
        lower = _floats(self.lower, f"{where}: 'lower'")
        upper = _floats(self.upper, f"{where}: 'upper'")
        if len(lower) != len(upper):
            raise PropertyError(f"{where}: 'lower' has {len(lower)} values but 'upper' has {len(upper)}")
        if any(map(operator.gt, lower, upper)):
            i = next(i for i, (lo, hi) in enumerate(zip(lower, upper)) if lo > hi)
            raise PropertyError(f"{where}: lower[{i}] = {lower[i]} is greater than upper[{i}] = {upper[i]}")
        actions = tuple(self.forbidden_actions)
        if self.unsafe is not None:
            if not isinstance(self.unsafe, OutputRegion):
                raise PropertyError(f"{where}: 'unsafe' must be an OutputRegion")
            if actions:
                raise PropertyError(f"{where}: give exactly one of 'forbidden_actions' and 'unsafe', not both")
            if self.decision != "argmax":
                raise PropertyError(f"{where}: 'decision' applies to 'forbidden_actions' only, not to 'unsafe'")
        else:
            if not actions or not all(isinstance(a, (int, np.integer)) and not isinstance(a, bool) for a in actions):
                raise PropertyError(f"{where}: 'forbidden_actions' must be a non-empty list of action indices "
                                    "(or give 'unsafe')")
            if len(set(actions)) != len(actions):
                raise PropertyError(f"{where}: 'forbidden_actions' has repeated actions {list(actions)}")
        if self.decision not in DECISIONS:
            raise PropertyError(f"{where}: 'decision' must be one of {list(DECISIONS)}, got {self.decision!r}")
        if self.source not in SOURCES:
            raise PropertyError(f"{where}: 'source' must be one of {list(SOURCES)}, got {self.source!r}")
        if not isinstance(self.description, str):
            raise PropertyError(f"{where}: 'description' must be a string")
        check_encodable(self.description, f"{where}: 'description'")
        if not isinstance(self.provenance, Mapping):
            raise PropertyError(f"{where}: 'provenance' must be an object")
        check_provenance(self.provenance, f"{where}: 'provenance'")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "forbidden_actions", tuple(int(a) for a in actions))

    @property
    def input_size(self) -> int:
        return len(self.lower)

    def region(self, num_outputs: int) -> OutputRegion:
        """The unsafe outputs as an ``OutputRegion`` over ``num_outputs`` outputs.

        For forbidden actions F with argmax: one clause per k in F, ``y_k - y_j >= 0`` for every j not in F
        (ties unsafe); argmin negates the outputs. With every action forbidden the region always holds: one clause
        with the single constraint ``0 >= 0``.
        """
        where = f"property {self.name!r}"
        if self.unsafe is not None:
            if self.unsafe.num_outputs != num_outputs:
                raise PropertyError(f"{where}: 'unsafe' is over {self.unsafe.num_outputs} outputs, not {num_outputs}")
            return self.unsafe
        bad = [a for a in self.forbidden_actions if not 0 <= a < num_outputs]
        if bad:
            raise PropertyError(f"{where}: 'forbidden_actions' {bad} out of range for {num_outputs} actions")
        check_region_size(len(self.forbidden_actions), num_outputs - len(self.forbidden_actions), num_outputs, where)
        allowed = [j for j in range(num_outputs) if j not in self.forbidden_actions]
        if not allowed:
            return OutputRegion(((LinearConstraint((0.0,) * num_outputs),),))
        sign = 1.0 if self.decision == "argmax" else -1.0
        clauses = []
        for k in self.forbidden_actions:
            clause = []
            for j in allowed:
                coefficients = [0.0] * num_outputs
                coefficients[k], coefficients[j] = sign, -sign
                clause.append(LinearConstraint(tuple(coefficients)))
            clauses.append(tuple(clause))
        return OutputRegion(tuple(clauses))

    def contains(self, x: Sequence[float]) -> bool:
        """Whether the point ``x`` lies in the property's box (bounds included)."""
        x = np.asarray(x, dtype=np.float64)
        return bool(np.all(x >= np.asarray(self.lower)) and np.all(x <= np.asarray(self.upper)))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "lower": list(self.lower), "upper": list(self.upper)}
        if self.unsafe is None:
            out.update(forbidden_actions=list(self.forbidden_actions), decision=self.decision)
        else:
            out["unsafe"] = region_to_dict(self.unsafe)
        out.update(description=self.description, source=self.source)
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
        duplicates = sorted(n for n, count in Counter(p.name for p in self.properties).items() if count > 1)
        if duplicates:
            raise PropertyError(f"property set: property names must be unique, repeated: {duplicates}")
        for key, size in (("input_names", self.input_size), ("action_names", self.num_actions)):
            value = getattr(self, key)
            if value is None:
                continue
            value = tuple(value)
            if len(value) != size or not all(isinstance(v, str) for v in value):
                raise PropertyError(f"property set: '{key}' must be a list of {size} strings")
            for i, v in enumerate(value):
                check_name(v, f"property set: {key}[{i}]")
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
            if p.unsafe is not None and p.unsafe.num_outputs != self.num_actions:
                raise PropertyError(f"property {p.name!r}: 'unsafe' constraints have {p.unsafe.num_outputs} "
                                    f"coefficients, but num_actions is {self.num_actions}")

    def __len__(self) -> int:
        return len(self.properties)

    def __iter__(self):
        return iter(self.properties)

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of every box, float64 arrays of shape (len(self), input_size)."""
        lower = np.array([p.lower for p in self.properties], dtype=np.float64).reshape(-1, self.input_size)
        upper = np.array([p.upper for p in self.properties], dtype=np.float64).reshape(-1, self.input_size)
        return lower, upper

    @property
    def general(self) -> bool:
        """Whether some property has a general ``unsafe`` region rather than forbidden actions."""
        return any(p.unsafe is not None for p in self.properties)

    def forbidden_mask(self) -> np.ndarray:
        """Boolean array (len(self), num_actions): True where the action is forbidden by that property.

        Only forbidden-action properties have one (CROP, the training penalties); a general property raises.
        """
        mask = np.zeros((len(self.properties), self.num_actions), dtype=bool)
        for i, p in enumerate(self.properties):
            if p.unsafe is not None:
                raise PropertyError(f"property {p.name!r}: has a general 'unsafe' region, not forbidden actions; "
                                    "this use needs forbidden-action properties")
            mask[i, list(p.forbidden_actions)] = True
        return mask

    def decisions(self) -> np.ndarray:
        """Boolean array (len(self),): True where the property's decision is argmin (False for general regions)."""
        return np.array([p.decision == "argmin" for p in self.properties], dtype=bool)

    def regions(self) -> tuple[OutputRegion, ...]:
        """Every property's unsafe outputs as an ``OutputRegion`` (``Property.region``)."""
        return tuple(p.region(self.num_actions) for p in self.properties)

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


_PROPERTY_KEYS = {"name", "lower", "upper", "forbidden_actions", "decision", "description", "source", "provenance",
                  "unsafe"}
_SET_KEYS = {"format", "version", "input_size", "num_actions", "input_names", "action_names", "properties"}


def _floats(values: Any, where: str) -> tuple[float, ...]:
    """``values`` as a tuple of finite floats; anything else raises ``PropertyError`` naming the first bad entry."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise PropertyError(f"{where} must be a list of numbers")
    values = tuple(values)
    if set(map(type, values)) <= {float, int}:  # JSON's numbers: checked at once, the loop below only names a fault
        try:
            out = tuple(map(float, values))
            if all(map(math.isfinite, out)):
                return out
        except OverflowError:
            pass
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PropertyError(f"{where}[{i}] is not a number: {v!r}"[:200])
        try:
            value = float(v)
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):
            raise PropertyError(f"{where}[{i}] is not finite: {v!r}"[:200])
        out.append(value)
    return tuple(out)


def check_name(text: str, where: str) -> None:
    """Refuse a name that is not printable on one line (a control character, line separator, bidirectional
    override or lone surrogate): names become table rows, file names and CSV columns."""
    bad = UNSAFE_CHARS.search(text)
    if bad is not None:
        raise PropertyError(f"{where} {text!r} holds the unprintable character U+{ord(bad.group()):04X} at "
                            f"{bad.start()}"[:300])


def check_encodable(text: str, where: str) -> None:
    """Refuse text with a lone surrogate (JSON's ``"\\ud800"``): it cannot be written as UTF-8 or printed."""
    if text.isascii():
        return
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise PropertyError(f"{where} holds a lone surrogate U+{ord(text[exc.start]):04X} at {exc.start}, which "
                            "is not text") from None


def check_provenance(data: Mapping[str, Any], where: str) -> None:
    """Require every key of the provenance (nested objects included) to be a string and every string in it
    (keys and values) to be encodable, at most ``MAX_NESTING`` levels deep; walked without recursion."""
    todo: list[tuple[Any, int]] = [(data, 1)]
    while todo:
        value, depth = todo.pop()
        if depth > MAX_NESTING:
            raise PropertyError(f"{where} is nested more than {MAX_NESTING} levels deep")
        if isinstance(value, (int, float, bool)) or value is None:
            continue
        if isinstance(value, str):
            check_encodable(value, where)
        elif isinstance(value, (dict, Mapping)):
            for key, item in value.items():
                if not isinstance(key, str):
                    raise PropertyError(f"{where} has a key {key!r} that is not a string")
                check_encodable(key, where)
                todo.append((item, depth + 1))
        elif isinstance(value, (list, tuple)):
            todo.extend((item, depth + 1) for item in value)


def check_region_size(clauses: int, rows: int, outputs: int, where: str) -> None:
    """Refuse, before it is built, an unsafe region of ``clauses`` clauses of ``rows`` constraints over ``outputs``
    outputs with more than ``MAX_SPEC_NUMBERS`` coefficients in all."""
    if clauses * max(rows, 1) * outputs > MAX_SPEC_NUMBERS:
        raise PropertyError(f"{where}: its unsafe region would have {clauses} clauses of {rows} constraints over "
                            f"{outputs} outputs, more than the {MAX_SPEC_NUMBERS:,} coefficients supported")


def region_to_dict(region: OutputRegion) -> dict[str, Any]:
    """The JSON form of an unsafe region: ``{"any": [{"all": [{"coefficients": [...], "constant": c}]}]}``."""
    return {"any": [{"all": [{"coefficients": list(k.coefficients), "constant": k.constant} for k in clause]}
                    for clause in region.clauses]}


def _keys(data: Any, where: str, required: set[str], optional: Collection[str] = ()) -> None:
    if not isinstance(data, Mapping):
        raise PropertyError(f"{where} must be an object")
    unknown = sorted(set(data) - set(required) - set(optional))
    if unknown:
        raise PropertyError(f"{where}: unknown keys {unknown}")
    missing = sorted(required - set(data))
    if missing:
        raise PropertyError(f"{where}: missing keys {missing}")


def region_from_dict(data: Any, where: str = "unsafe") -> OutputRegion:
    """Build an ``OutputRegion`` from its JSON form (``region_to_dict``); errors name the clause and constraint."""
    _keys(data, where, {"any"})
    if not isinstance(data["any"], list) or not data["any"]:
        raise PropertyError(f"{where}.any must be a non-empty list of clauses")
    clauses = []
    for c, clause in enumerate(data["any"]):
        at = f"{where}.any[{c}]"
        _keys(clause, at, {"all"})
        if not isinstance(clause["all"], list):
            raise PropertyError(f"{at}.all must be a list of constraints")
        constraints = []
        for r, item in enumerate(clause["all"]):
            _keys(item, f"{at}.all[{r}]", {"coefficients"}, {"constant"})
            try:
                constraints.append(LinearConstraint(item["coefficients"], item.get("constant", 0.0)))
            except PropertyError as exc:
                raise PropertyError(f"{at}.all[{r}]: {exc}") from None
        clauses.append(tuple(constraints))
    try:
        return OutputRegion(tuple(clauses))
    except PropertyError as exc:
        raise PropertyError(f"{where}: {exc}") from None


def property_from_dict(data: Any, index: int = 0) -> Property:
    """Build a ``Property`` from its JSON object, rejecting unknown or missing keys."""
    if not isinstance(data, Mapping):
        raise PropertyError(f"properties[{index}]: must be an object")
    name = data.get("name", f"properties[{index}]")
    label = f"property {name!r}"
    unknown = sorted(set(data) - _PROPERTY_KEYS)
    if unknown:
        raise PropertyError(f"{label}: unknown keys {unknown}")
    missing = sorted({"name", "lower", "upper"} - set(data))
    if missing:
        raise PropertyError(f"{label}: missing keys {missing}")
    if ("forbidden_actions" in data) == ("unsafe" in data):
        raise PropertyError(f"{label}: give exactly one of 'forbidden_actions' and 'unsafe'")
    if "unsafe" in data and "decision" in data:
        raise PropertyError(f"{label}: 'decision' applies to 'forbidden_actions' only, not to 'unsafe'")
    unsafe = region_from_dict(data["unsafe"], f"{label}: unsafe") if "unsafe" in data else None
    forbidden = data.get("forbidden_actions", ())
    try:
        return Property(
            name=data["name"],
            lower=data["lower"],
            upper=data["upper"],
            forbidden_actions=forbidden if isinstance(forbidden, list) else (),
            decision=data.get("decision", "argmax"),
            description=data.get("description", ""),
            source=data.get("source", "hardcoded"),
            provenance=data.get("provenance", {}),
            unsafe=unsafe,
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
    """Read and validate a property-set JSON file, or the shipped set of a bare name (``hardcoded``); every problem
    raises ``PropertyError`` with one clear line."""
    path = resolve_properties(path, PropertyError)
    data = parse_json(read_text(path, PropertyError, MAX_DATA_BYTES), path, PropertyError)
    try:
        return property_set_from_dict(data)
    except PropertyError as exc:
        raise PropertyError(f"{path}: {exc}") from None


def load_property_file(path: str | Path) -> PropertySet:
    """A property set from a version-1 JSON file, or from a VNN-LIB query (``.vnnlib``: one property per input box,
    named after the file, sizes from its declarations)."""
    if Path(path).suffix.lower() == ".vnnlib":
        from crop_verify.vnnlib import read_vnnlib  # vnnlib builds on this module

        return read_vnnlib(path).property_set()
    return load_properties(path)


def save_properties(props: PropertySet, path: str | Path) -> None:
    """Write a property set as version-1 JSON, atomically."""
    atomic_write_text(path, json.dumps(props.to_dict(), indent=1) + "\n")
