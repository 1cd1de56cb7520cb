"""VNN-LIB 1.0 as VNN-COMP uses it: read a query into properties, and write one property as a query.

A query declares the inputs ``X_i`` and outputs ``Y_j`` (``Real``), asserts the input box bound by bound and asserts
the *unsafe* output region: a satisfying point is a violation. The subset read here is what the competition's files
use: ``<=`` / ``>=`` between a variable and a number or between two outputs, ``and``, ``or``, several top-level
asserts (a conjunction), ``;`` comments, numbers in any decimal or scientific form (and ``(- c)``). The input
asserts may form a disjunction of boxes (e.g. ACAS Xu property 6): each box becomes one property with the same
unsafe region. Anything else raises ``VnnlibError`` with one line naming the construct and its line.

A region that is exactly the one of a forbidden-action set (``Property.region``) is read back as that set (in the
order of its clauses), argmax preferred where both decisions give the same region (two outputs, or every action
forbidden, read as all actions in ascending order), so JSON -> VNN-LIB -> JSON round-trips. The writer emits the
same subset; it refuses constraints that compare anything other than one output with another output or a number,
which this subset cannot state, and writes an empty clause as ``(<= Y_0 Y_0)`` (read back as ``0 >= 0``).
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from crop_verify.io import read_text, single_line
from crop_verify.limits import MAX_NESTING, MAX_SPEC_NUMBERS
from crop_verify.properties import LinearConstraint, OutputRegion, Property, PropertyError, PropertySet

MAX_CLAUSES = 100_000
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_VARIABLE = re.compile(r"([XY])_(\d+)")
_INDEX = re.compile(r"0|[1-9]\d{0,8}")  # written as the competition writes them: no leading zeros, < 10**9
_IGNORED = ("check-sat", "get-model", "exit")
_UNSUPPORTED = {"<": "strict '<' is not supported (ties are unsafe here: write '<=')",
                ">": "strict '>' is not supported (ties are unsafe here: write '>=')"}


class VnnlibError(PropertyError):
    """A VNN-LIB file outside the supported subset, or malformed; the message names the construct and its line."""


@dataclass(frozen=True)
class VnnlibSpec:
    """A parsed query: its sizes from the declarations and one property per input box (same unsafe region)."""

    name: str
    input_size: int
    output_size: int
    properties: tuple[Property, ...]

    def property_set(self) -> PropertySet:
        """The properties as a set over ``input_size`` inputs and ``output_size`` actions."""
        return PropertySet(self.input_size, self.output_size, self.properties)


class _Atom(NamedTuple):
    text: str
    line: int


class _List(NamedTuple):
    items: tuple[_Atom | _List, ...]
    line: int


class _Bound(NamedTuple):
    """``X_index >= value`` (lower) or ``X_index <= value`` (upper)."""

    index: int
    upper: bool
    value: float


class _Row(NamedTuple):
    """``sum coefficients[j] * Y_j + constant >= 0``, coefficients by output index."""

    coefficients: Mapping[int, float]
    constant: float


def _tokens(text: str) -> Iterator[_Atom]:
    for number, line in enumerate(text.splitlines(), start=1):
        for token in re.findall(r"\(|\)|[^\s()]+", line.split(";", 1)[0]):
            yield _Atom(token, number)


def _sexps(text: str) -> list[_Atom | _List]:
    """The top-level s-expressions of ``text``; unbalanced parentheses raise ``VnnlibError``."""
    stack: list[tuple[list[_Atom | _List], int]] = [([], 0)]
    for token in _tokens(text):
        if token.text == "(":
            if len(stack) > MAX_NESTING:
                raise VnnlibError(f"line {token.line}: parentheses nested more than {MAX_NESTING} deep")
            stack.append(([], token.line))
        elif token.text == ")":
            if len(stack) == 1:
                raise VnnlibError(f"line {token.line}: unbalanced ')'")
            items, line = stack.pop()
            stack[-1][0].append(_List(tuple(items), line))
        else:
            stack[-1][0].append(token)
    if len(stack) > 1:
        raise VnnlibError(f"line {stack[-1][1]}: '(' is never closed")
    return stack[0][0]


def _show(e: _Atom | _List) -> str:
    text = e.text if isinstance(e, _Atom) else "(" + " ".join(_show(i) for i in e.items) + ")"
    return text if len(text) <= 40 else text[:37] + "..."


def _head(e: _List) -> str:
    return e.items[0].text if e.items and isinstance(e.items[0], _Atom) else ""


class _Reader:
    """Declarations and asserts of one query, turned into input boxes and an unsafe output region."""

    def __init__(self) -> None:
        self.declared: dict[str, int] = {}
        self.inputs: set[int] = set()
        self.outputs: set[int] = set()
        self.input_dnfs: list[list[list[_Bound]]] = []
        self.output_dnfs: list[list[list[_Row]]] = []

    def command(self, e: _Atom | _List) -> None:
        if not isinstance(e, _List) or not _head(e):
            raise VnnlibError(f"line {e.line}: expected a command such as (assert ...), got {_show(e)!r}")
        head, args = _head(e), e.items[1:]
        if head == "declare-const":
            self.declare(e, args)
        elif head == "assert":
            if len(args) != 1:
                raise VnnlibError(f"line {e.line}: 'assert' takes one formula, got {len(args)}")
            self.assertion(args[0])
        elif head in _IGNORED and not args:
            return
        else:
            raise VnnlibError(f"line {e.line}: unsupported command {head!r}")

    def declare(self, e: _List, args: Sequence[_Atom | _List]) -> None:
        if len(args) != 2 or not all(isinstance(a, _Atom) for a in args):
            raise VnnlibError(f"line {e.line}: expected (declare-const NAME Real), got {_show(e)!r}")
        name, sort = args[0].text, args[1].text
        match = _VARIABLE.fullmatch(name)
        if match is None:
            raise VnnlibError(f"line {e.line}: variable {_show(args[0])!r} is neither X_<i> (an input) nor Y_<j> "
                              "(an output)")
        if not _INDEX.fullmatch(match.group(2)):
            raise VnnlibError(f"line {e.line}: variable {_show(args[0])!r}: an index is written without leading "
                              "zeros and below 10**9")
        if sort != "Real":
            raise VnnlibError(f"line {e.line}: {name} has sort {sort!r}; only Real is supported")
        if name in self.declared:
            raise VnnlibError(f"line {e.line}: {name} is declared twice")
        index = int(match.group(2))
        self.declared[name] = index
        (self.inputs if match.group(1) == "X" else self.outputs).add(index)

    def assertion(self, formula: _Atom | _List) -> None:
        dnf = self.dnf(formula)
        kinds = {type(a) for clause in dnf for a in clause}
        if len(kinds) > 1 and len(dnf) > 1:
            raise VnnlibError(f"line {formula.line}: an 'or' mixes inputs X and outputs Y; only a disjunction of "
                              "input boxes and an output region stated apart are supported")
        bounds = [[a for a in clause if isinstance(a, _Bound)] for clause in dnf]
        rows = [[a for a in clause if isinstance(a, _Row)] for clause in dnf]
        if _Bound in kinds:
            self.input_dnfs.append(bounds)
        if _Row in kinds:
            self.output_dnfs.append(rows)

    def dnf(self, e: _Atom | _List) -> list[list[_Bound | _Row]]:
        """``e`` as a disjunction (outer list) of conjunctions of comparisons."""
        if not isinstance(e, _List) or not _head(e):
            raise VnnlibError(f"line {e.line}: expected a comparison, 'and' or 'or', got {_show(e)!r}")
        head, args = _head(e), e.items[1:]
        if head in ("and", "or"):
            if not args:
                raise VnnlibError(f"line {e.line}: '({head})' needs at least one operand")
            parts = [self.dnf(a) for a in args]
            if head == "or":
                _check_clauses(sum(len(p) for p in parts), e.line)
                return [clause for part in parts for clause in part]
            return _product(parts, e.line)
        if head in ("<=", ">="):
            if len(args) != 2:
                raise VnnlibError(f"line {e.line}: {head!r} takes two operands, got {len(args)}")
            return [[self.comparison(head, args[0], args[1], e.line)]]
        raise VnnlibError(f"line {e.line}: {_UNSUPPORTED.get(head, f'unsupported operator {head!r}')}")

    def comparison(self, op: str, a: _Atom | _List, b: _Atom | _List, line: int) -> _Bound | _Row:
        """``(op a b)`` as ``big - small >= 0``: an input bound or an output row."""
        big, small = (a, b) if op == ">=" else (b, a)
        terms = [self.term(big), self.term(small)]
        names = [t for t in terms if isinstance(t, str)]
        if not names:
            raise VnnlibError(f"line {line}: ({op} {_show(a)} {_show(b)}) compares two numbers")
        if any(n.startswith("X") for n in names):
            if len(names) == 2:
                raise VnnlibError(f"line {line}: ({op} {_show(a)} {_show(b)}) compares {names[0]} with {names[1]}; "
                                  "an input may only be compared with a number")
            index = self.declared[names[0]]
            value = terms[1] if isinstance(terms[0], str) else terms[0]
            return _Bound(index, upper=not isinstance(terms[0], str), value=value)
        coefficients: dict[int, float] = {}
        constant = 0.0
        for term, sign in zip(terms, (1.0, -1.0)):
            if isinstance(term, str):
                j = self.declared[term]
                coefficients[j] = coefficients.get(j, 0.0) + sign
            else:
                constant += sign * term
        return _Row(coefficients, constant)

    def term(self, e: _Atom | _List) -> str | float:
        """A declared variable's name, or a finite number (also ``(- c)``)."""
        if isinstance(e, _List):
            if _head(e) == "-" and len(e.items) == 2 and isinstance(e.items[1], _Atom) \
                    and _NUMBER.fullmatch(e.items[1].text):
                return -self.term(e.items[1])
            raise VnnlibError(f"line {e.line}: unsupported term {_show(e)!r}; only variables and numbers are "
                              "compared")
        if _NUMBER.fullmatch(e.text):
            value = float(e.text)
            if not math.isfinite(value):
                raise VnnlibError(f"line {e.line}: number {_show(e)} is out of range")
            return value
        if e.text in self.declared:
            return e.text
        if _VARIABLE.fullmatch(e.text):
            raise VnnlibError(f"line {e.line}: undeclared variable {_show(e)}")
        raise VnnlibError(f"line {e.line}: unknown symbol {_show(e)!r}")

    def sizes(self) -> tuple[int, int]:
        """The input and output counts; the indices of each must be 0, 1, ... without a gap."""
        for letter, indices in (("X", self.inputs), ("Y", self.outputs)):
            if not indices:
                raise VnnlibError(f"no {letter}_<i> variable is declared")
            if max(indices) + 1 != len(indices):  # then some index below the largest is missing
                missing = next(i for i, j in enumerate(sorted(indices)) if i != j)
                raise VnnlibError(f"{letter}_{max(indices)} is declared but {letter}_{missing} is not")
        return len(self.inputs), len(self.outputs)

    def boxes(self, n: int) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """The input boxes: the input asserts' conjunction, one box per clause of its disjunctive form."""
        combos = _product(self.input_dnfs)
        if 2 * n * len(combos) > MAX_SPEC_NUMBERS:
            raise VnnlibError(f"{len(combos)} input boxes of {n} inputs: more than the {MAX_SPEC_NUMBERS:,} bounds "
                              "supported")
        out = []
        for b, combo in enumerate(combos):
            lower, upper = [-math.inf] * n, [math.inf] * n
            for bound in combo:
                if bound.upper:
                    upper[bound.index] = min(upper[bound.index], bound.value)
                else:
                    lower[bound.index] = max(lower[bound.index], bound.value)
            where = f"input box {b}: " if len(combos) > 1 else ""
            for i in range(n):
                for side, value in (("lower", lower[i]), ("upper", upper[i])):
                    if not math.isfinite(value):
                        raise VnnlibError(f"{where}X_{i} has no {side} bound; every input must be bounded on both "
                                          "sides")
                if lower[i] > upper[i]:
                    raise VnnlibError(f"{where}X_{i} has lower bound {lower[i]} above its upper bound {upper[i]}")
            out.append((tuple(lower), tuple(upper)))
        return out

    def region(self, m: int) -> OutputRegion:
        """The unsafe outputs: the output asserts' conjunction in disjunctive form."""
        if not self.output_dnfs:
            raise VnnlibError("no assert constrains the outputs Y; the unsafe output region is missing")
        combos = _product(self.output_dnfs)
        if len(combos) * max(map(len, combos)) * m > MAX_SPEC_NUMBERS:
            raise VnnlibError(f"the unsafe region has {len(combos)} clauses over {m} outputs: more than the "
                              f"{MAX_SPEC_NUMBERS:,} coefficients supported")
        clauses = []
        for combo in combos:
            clause = []
            for row in combo:
                coefficients = [0.0] * m
                for j, c in row.coefficients.items():
                    coefficients[j] = c
                clause.append(LinearConstraint(tuple(coefficients), row.constant))
            clauses.append(tuple(clause))
        return OutputRegion(tuple(clauses))


def _check_clauses(count: int, line: int) -> None:
    if count > MAX_CLAUSES:
        at = f"line {line}: " if line else ""
        raise VnnlibError(f"{at}the formula expands to more than {MAX_CLAUSES} clauses")


def _product(dnfs: Sequence[list[list[Any]]], line: int = 0) -> list[list[Any]]:
    """The conjunction of disjunctive forms, in disjunctive form (one clause per choice of a clause from each);
    at most ``MAX_CLAUSES`` clauses and ``MAX_SPEC_NUMBERS`` terms in all, checked before it is built."""
    count = math.prod(len(d) for d in dnfs)
    _check_clauses(count, line)
    if count * sum(max(map(len, d), default=0) for d in dnfs) > MAX_SPEC_NUMBERS:
        at = f"line {line}: " if line else ""
        raise VnnlibError(f"{at}the formula expands to more than {MAX_SPEC_NUMBERS:,} comparisons")
    return [[a for clause in combo for a in clause] for combo in itertools.product(*dnfs)]


def _canonical(region: OutputRegion) -> frozenset[frozenset[LinearConstraint]]:
    return frozenset(frozenset(clause) for clause in region.clauses)


def _as_forbidden(region: OutputRegion) -> tuple[tuple[int, ...], str] | None:
    """The forbidden actions and decision whose ``Property.region`` is exactly ``region``, if any."""
    m, target = region.num_outputs, _canonical(region)
    box = ((0.0,), (0.0,))
    candidates = [(tuple(range(m)), "argmax")]
    for decision, sign in (("argmax", 1.0), ("argmin", -1.0)):
        heads = []
        for clause in region.clauses:
            k = next((i for i, c in enumerate(clause[0].coefficients) if c == sign), None) if clause else None
            if k is None:
                break
            if k not in heads:
                heads.append(k)
        else:
            candidates.append((tuple(heads), decision))
    for forbidden, decision in candidates:
        if _canonical(Property("candidate", *box, forbidden, decision).region(m)) == target:
            return forbidden, decision
    return None


def parse_vnnlib(text: str, name: str = "query") -> VnnlibSpec:
    """Read a VNN-LIB query; its properties are called ``name`` (``name_box<k>`` for several input boxes)."""
    reader = _Reader()
    for e in _sexps(text):
        reader.command(e)
    n, m = reader.sizes()
    boxes = reader.boxes(n)
    region = reader.region(m)
    forbidden = _as_forbidden(region)
    kind: dict[str, Any] = {"unsafe": region} if forbidden is None else \
        {"forbidden_actions": forbidden[0], "decision": forbidden[1]}
    names = [name] if len(boxes) == 1 else [f"{name}_box{b}" for b in range(len(boxes))]
    return VnnlibSpec(name, n, m, tuple(Property(p, lo, hi, **kind) for p, (lo, hi) in zip(names, boxes)))


def read_vnnlib(path: str | Path) -> VnnlibSpec:
    """Read a ``.vnnlib`` file (properties named after its stem); every problem raises one ``VnnlibError`` line."""
    text = read_text(path, VnnlibError)
    try:
        return parse_vnnlib(text, Path(path).stem)
    except PropertyError as exc:
        raise VnnlibError(f"{path}: {exc}") from None


def number(x: float) -> str:
    """A float as an exact SMT-LIB decimal: shortest round-trip digits, never an exponent."""
    return np.format_float_positional(float(x), unique=True, trim="0")


def flatten(data: Mapping[str, Any], prefix: str) -> dict[str, str]:
    """Nested ``data`` as ``prefix.key.sub`` -> text (JSON for non-strings), keys and values single-line
    (``io.single_line``), for comments and CSV columns; two keys that become one name raise ``PropertyError``."""
    out: dict[str, str] = {}
    todo = [(prefix, data)]
    while todo:  # without recursion: provenance may nest up to MAX_NESTING levels
        prefix, node = todo.pop(0)
        for key, value in node.items():
            name = f"{prefix}.{single_line(key)}"
            if isinstance(value, Mapping):
                todo.append((name, value))
                continue
            if name in out:
                raise PropertyError(f"provenance keys collide as {name!r} in a flat export")
            out[name] = single_line(value if isinstance(value, str) else json.dumps(value))
    return out


def action_label(props: PropertySet, a: int) -> str:
    """Action ``a`` with its name where the set has names, e.g. ``0 (forward)``."""
    return f"{a} ({props.action_names[a]})" if props.action_names else str(a)


def _comparison(k: LinearConstraint, lesser_first: bool, where: str) -> str:
    """One constraint as a VNN-LIB comparison; ``lesser_first`` writes ``(<= Y_b Y_a)`` for ``Y_a - Y_b >= 0``."""
    nonzero = {j: c for j, c in enumerate(k.coefficients) if c != 0.0}
    if not nonzero and k.constant == 0.0:
        return "(<= Y_0 Y_0)"
    if len(nonzero) == 2 and k.constant == 0.0 and sorted(nonzero.values()) == [-1.0, 1.0]:
        a, b = sorted(nonzero, key=nonzero.get, reverse=True)
        return f"(<= Y_{b} Y_{a})" if lesser_first else f"(>= Y_{a} Y_{b})"
    if len(nonzero) == 1:
        ((j, c),) = nonzero.items()
        if c == 1.0:
            return f"(>= Y_{j} {number(-k.constant)})"
        if c == -1.0:
            return f"(<= Y_{j} {number(k.constant)})"
    raise VnnlibError(f"{where}: cannot be written in VNN-LIB, which compares one output with another output or "
                      "a number (coefficients +1/-1)")


def vnnlib_text(prop: Property, props: PropertySet) -> str:
    """One property as a VNN-LIB query whose satisfying points are exactly the violations."""
    n, m = props.input_size, props.num_actions
    region = prop.region(m)
    lines = [f"; crop-verify property {single_line(prop.name)}"]
    if prop.unsafe is None:
        lines.append(f"; source: {prop.source}; decision: {prop.decision}; "
                     f"forbidden actions: {', '.join(action_label(props, a) for a in prop.forbidden_actions)}")
    else:
        lines.append(f"; source: {prop.source}; general unsafe region of {len(region.clauses)} clauses")
    if prop.description:
        lines.append(f"; description: {single_line(prop.description)}")
    lines += [f"; {key}: {value}" for key, value in flatten(prop.provenance, "provenance").items()]
    if props.input_names:
        lines.append("; inputs: " + ", ".join(f"X_{i} = {single_line(v)}" for i, v in enumerate(props.input_names)))
    if props.action_names:
        lines.append("; outputs: " + ", ".join(f"Y_{j} = {single_line(v)}"
                                               for j, v in enumerate(props.action_names)))
    lines.append("")
    lines += [f"(declare-const X_{i} Real)" for i in range(n)] + [""]
    lines += [f"(declare-const Y_{j} Real)" for j in range(m)] + ["", "; input box"]
    for i, (lo, hi) in enumerate(zip(prop.lower, prop.upper)):
        lines += [f"(assert (<= X_{i} {number(hi)}))", f"(assert (>= X_{i} {number(lo)}))"]
    if prop.unsafe is None:
        lines.append(f"; unsafe outputs: the {prop.decision} is a forbidden action (ties unsafe)")
        if len(prop.forbidden_actions) == m:
            lines.append("; every action is forbidden: every output is unsafe")
    else:
        lines.append("; unsafe outputs: every comparison of some clause holds (ties unsafe)")
    lesser = prop.decision == "argmin"
    where = f"property {prop.name!r}: unsafe"
    written = [[_comparison(k, lesser, f"{where}.any[{c}].all[{r}]") for r, k in enumerate(clause)]
               for c, clause in enumerate(region.clauses)]
    if len(written) == 1:
        lines += [f"(assert {t})" for t in written[0]]
    else:
        lines.append("(assert (or " + " ".join(f"(and {' '.join(t or ['(<= Y_0 Y_0)'])})" for t in written) + "))")
    return "\n".join(lines) + "\n"
