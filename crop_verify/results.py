"""The results document (``crop-verify/results``, version 1) and its renderings: table, markdown, latex, csv.

One row per property: the certified interval ``[violation_lower_pct, violation_upper_pct]`` (percent of the box's
volume where the decision is forbidden), ``violation_pct`` its midpoint, and the sampled estimate beside it, never
mixed. Renderings round the certified lower bound (and the sampled interval's) down and the upper bound up, so a
printed interval still contains the computed one. Also the witnesses document (``crop-verify/witnesses``)
written by ``--witnesses``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.errors import InputError
from crop_verify.estimate import Estimate
from crop_verify.io import atomic_write_json, check_header, parse_json, read_text
from crop_verify.limits import MAX_DATA_BYTES
from crop_verify.properties import PropertySet
from crop_verify.registry import BOUNDS, DEFAULT_SEMANTICS, SEMANTICS, Status, Stop
from crop_verify.verify import VerificationResult

FORMAT = "crop-verify/results"
VERSION = 1
WITNESS_FORMAT = "crop-verify/witnesses"
FORMATS = ("table", "markdown", "latex", "csv")
STATUSES = tuple(Status)
STOPS = tuple(Stop)
ROW_KEYS = ("name", "forbidden_actions", "decision", "violation_lower_pct", "violation_upper_pct", "violation_pct",
            "status", "stop", "sampled_violation_pct", "sampled_ci95_pct", "samples", "boxes", "seconds", "bounds")
DOC_KEYS = ("format", "version", "model", "model_sha256", "properties_file", "results")
OPTIONAL_DOC_KEYS = ("semantics",)
"""Keys a document may lack: written since they were added, absent from older documents (``semantics``: which
arithmetic the certified bounds are about, ``registry.SEMANTICS``; older documents are float64's)."""
OPTIONAL_ROW_KEYS = ("undecided_unstable_relus",)
"""``undecided_unstable_relus``: the median number of unstable ReLUs over the volume left undecided (None when
nothing is undecided or the rule keeps no pre-activation bounds): why an interval stays wide."""


class ResultsError(InputError):
    """A results document is malformed; the message names the row and the field."""


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def results_document(model_path: str | Path, properties_path: str | Path, props: PropertySet,
                     verified: Sequence[VerificationResult], estimates: Sequence[Estimate],
                     semantics: str = DEFAULT_SEMANTICS) -> dict[str, Any]:
    """The results document for ``props``, one verification result and one estimate per property, in order, about
    the arithmetic ``semantics``."""
    if not len(props) == len(verified) == len(estimates):
        raise ValueError(f"{len(props)} properties, {len(verified)} verification results, {len(estimates)} estimates")
    rows = []
    for prop, v, e in zip(props, verified, estimates):
        if v.name != prop.name:
            raise ValueError(f"verification result {v.name!r} does not belong to property {prop.name!r}")
        rows.append({
            "name": prop.name, "forbidden_actions": list(prop.forbidden_actions), "decision": prop.decision,
            "violation_lower_pct": float(v.lower_pct), "violation_upper_pct": float(v.upper_pct),
            "violation_pct": (float(v.lower_pct) + float(v.upper_pct)) / 2,
            "status": v.status, "stop": v.stop,
            "sampled_violation_pct": float(e.pct), "sampled_ci95_pct": [float(e.ci95_pct[0]), float(e.ci95_pct[1])],
            "samples": int(e.samples), "boxes": int(v.boxes), "seconds": float(v.seconds), "bounds": v.bounds,
            "undecided_unstable_relus": v.stats.get("undecided_unstable_relus"),
        })
    doc = {"format": FORMAT, "version": VERSION, "model": str(model_path), "model_sha256": sha256_file(model_path),
           "properties_file": str(properties_path), "semantics": semantics, "results": rows}
    return validate_results(doc)


def _number(row: Mapping[str, Any], key: str, where: str, low: float = 0.0, high: float = math.inf) -> float:
    value = row[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ResultsError(f"{where}: {key!r} must be a number in [{low}, {high}], got {value!r}")
    return float(value)


def _integer(row: Mapping[str, Any], key: str, where: str, low: int) -> int:
    value = row[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ResultsError(f"{where}: {key!r} must be an integer >= {low}, got {value!r}")
    return value


def _choice(row: Mapping[str, Any], key: str, where: str, choices: Sequence[str]) -> None:
    if row[key] not in choices:
        raise ResultsError(f"{where}: {key!r} must be one of {list(choices)}, got {row[key]!r}")


def _validate_row(row: Any, index: int) -> None:
    if not isinstance(row, Mapping):
        raise ResultsError(f"results[{index}]: must be an object")
    where = f"result {row.get('name', index)!r}"
    missing, unknown = sorted(set(ROW_KEYS) - set(row)), sorted(set(row) - set(ROW_KEYS) - set(OPTIONAL_ROW_KEYS))
    if missing or unknown:
        raise ResultsError(f"{where}: missing keys {missing}, unknown keys {unknown}")
    if not isinstance(row["name"], str) or not row["name"]:
        raise ResultsError(f"{where}: 'name' must be a non-empty string")
    actions = row["forbidden_actions"]
    if not isinstance(actions, list) or not all(isinstance(a, int) and not isinstance(a, bool) and a >= 0
                                                for a in actions):
        # empty for a property with a general unsafe region (VNN-LIB), which its property file holds
        raise ResultsError(f"{where}: 'forbidden_actions' must be a list of action indices")
    _choice(row, "decision", where, ("argmax", "argmin"))
    _choice(row, "status", where, STATUSES)
    _choice(row, "stop", where, STOPS)
    _choice(row, "bounds", where, BOUNDS)
    low = _number(row, "violation_lower_pct", where, 0.0, 100.0)
    high = _number(row, "violation_upper_pct", where, low, 100.0)
    mid = _number(row, "violation_pct", where, 0.0, 100.0)
    if not math.isclose(mid, (low + high) / 2, rel_tol=1e-9, abs_tol=1e-12):
        raise ResultsError(f"{where}: 'violation_pct' must be the midpoint of the certified interval")
    sampled = _number(row, "sampled_violation_pct", where, 0.0, 100.0)
    ci = row["sampled_ci95_pct"]
    if not (isinstance(ci, list) and len(ci) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                          for c in ci) and 0 <= ci[0] <= sampled <= ci[1] <= 100):
        raise ResultsError(f"{where}: 'sampled_ci95_pct' must be [low, high] in percent around the sampled value")
    _integer(row, "samples", where, 1)
    _integer(row, "boxes", where, 0)
    _number(row, "seconds", where)
    if row.get("undecided_unstable_relus") is not None:
        _number(row, "undecided_unstable_relus", where)


def validate_results(doc: Any) -> dict[str, Any]:
    """Check a results document completely; returns it, or raises ``ResultsError`` with one clear line."""
    check_header(doc, FORMAT, VERSION, "results", ResultsError)
    if not set(DOC_KEYS) <= set(doc) <= set(DOC_KEYS) | set(OPTIONAL_DOC_KEYS):
        raise ResultsError(f"results: missing keys {sorted(set(DOC_KEYS) - set(doc))}, "
                           f"unknown keys {sorted(set(doc) - set(DOC_KEYS) - set(OPTIONAL_DOC_KEYS))}")
    if doc.get("semantics", SEMANTICS[-1]) not in SEMANTICS:
        raise ResultsError(f"results: 'semantics' must be one of {list(SEMANTICS)}, got {doc['semantics']!r}")
    for key in ("model", "properties_file"):
        if not isinstance(doc[key], str):
            raise ResultsError(f"results: {key!r} must be a string")
    sha = doc["model_sha256"]
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise ResultsError("results: 'model_sha256' must be 64 lowercase hex digits")
    if not isinstance(doc["results"], list):
        raise ResultsError("results: 'results' must be a list")
    for i, row in enumerate(doc["results"]):
        _validate_row(row, i)
    names = [row["name"] for row in doc["results"]]
    if len(set(names)) != len(names):
        raise ResultsError(f"results: repeated names {sorted({n for n in names if names.count(n) > 1})}")
    return dict(doc)


def save_results(doc: Mapping[str, Any], path: str | Path) -> None:
    """Validate and write a results document atomically."""
    atomic_write_json(path, validate_results(doc))


def load_results(path: str | Path) -> dict[str, Any]:
    """Read and validate a results document; problems raise ``ResultsError`` naming the file."""
    data = parse_json(read_text(path, ResultsError, MAX_DATA_BYTES), path, ResultsError)
    try:
        return validate_results(data)
    except ResultsError as exc:
        raise ResultsError(f"{path}: {exc}") from None


def _down(x: float, digits: int = 4) -> str:
    return f"{math.floor(x * 10**digits) / 10**digits:.{digits}f}"


def _up(x: float, digits: int = 4) -> str:
    return f"{math.ceil(x * 10**digits) / 10**digits:.{digits}f}"


HEADERS = ("property", "lower %", "upper %", "status", "sampled %", "95% CI", "boxes", "seconds")


def _exact(x: float, digits: int = 4) -> str:
    """An exact value at ``digits`` decimals, or with two significant digits of its distance from 0 or 100 where
    those decimals would round it to 0 or 100: only an exact 0 prints as 0.0000 (a proof of no violation)."""
    distance = min(x, 100.0 - x)
    if distance > 0 and float(f"{x:.{digits}f}") in (0.0, 100.0):
        digits = 1 - math.floor(math.log10(distance))
    return f"{x:.{digits}f}"


def certified_cells(lower: float, upper: float, status: str) -> tuple[str, str]:
    """The printed lower and upper bounds of a certified interval: a bounded one rounded outwards; an exact one
    (known to within 1e-4 points) as its midpoint twice, so it never reads like [0.0000, 0.0001]."""
    if status == Status.EXACT:
        mid = _exact((lower + upper) / 2)
        return mid, mid
    return _down(lower), _up(upper)


def _sampled_cells(row: Mapping[str, Any]) -> tuple[str, str]:
    """The sampled estimate and its 95 % interval (rounded outwards) as printed."""
    low, high = row["sampled_ci95_pct"]
    return f"{row['sampled_violation_pct']:.2f}", f"[{_down(low, 2)}, {_up(high, 2)}]"


def _cells(row: Mapping[str, Any]) -> list[str]:
    """Table cells of one result (``certified_cells``, ``_sampled_cells``)."""
    status = row["status"] if row["status"] == Status.EXACT else f"{Status.BOUNDED} ({row['stop']})"
    lower, upper = certified_cells(row["violation_lower_pct"], row["violation_upper_pct"], row["status"])
    return [row["name"], lower, upper, status, *_sampled_cells(row), str(row["boxes"]),
            f"{row['seconds']:.2f}"]


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [list(HEADERS), *rows]) for i in range(len(HEADERS))]
    left = {0, 3}

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(HEADERS), line(["-" * w for w in widths]), *(line(r) for r in rows)]).rstrip() + "\n"


def _markdown(rows: list[list[str]]) -> str:
    align = ["---" if i in (0, 3) else "---:" for i in range(len(HEADERS))]
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex(rows: list[list[str]]) -> str:
    head = ("Property & Lower (\\%) & Upper (\\%) & Status & Sampled (\\%) & 95\\% CI & Boxes & Seconds \\\\")
    body = [" & ".join(latex_escape(c) for c in r) + " \\\\" for r in rows]
    return "\n".join(["\\begin{tabular}{lrrlrrrr}", "\\toprule", head, "\\midrule", *body, "\\bottomrule",
                      "\\end{tabular}"]) + "\n"


CSV_COLUMNS = ("name", "forbidden_actions", "decision", "violation_lower_pct", "violation_upper_pct",
               "violation_pct", "status", "stop", "sampled_violation_pct", "sampled_ci95_low_pct",
               "sampled_ci95_high_pct", "samples", "boxes", "seconds", "bounds")


def _csv(doc: Mapping[str, Any]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in doc["results"]:
        flat = {**row, "forbidden_actions": " ".join(map(str, row["forbidden_actions"])),
                "sampled_ci95_low_pct": row["sampled_ci95_pct"][0], "sampled_ci95_high_pct": row["sampled_ci95_pct"][1]}
        writer.writerow([repr(flat[c]) if isinstance(flat[c], float) else flat[c] for c in CSV_COLUMNS])
    return out.getvalue()


def render(doc: Mapping[str, Any], fmt: str = "table") -> str:
    """The rows as ``table`` (aligned text), ``markdown``, ``latex`` (booktabs) or ``csv`` (full precision)."""
    if fmt == "csv":
        return _csv(doc)
    rows = [_cells(row) for row in doc["results"]]
    renderers = {"table": _table, "markdown": _markdown, "latex": _latex}
    if fmt not in renderers:
        raise ValueError(f"unknown format {fmt!r}, expected one of {list(FORMATS)}")
    return renderers[fmt](rows)


WIDE_PCT = 1.0
"""Percentage points: a bounded interval wider than this gets a line under the table saying why."""


def free_inputs(props: PropertySet) -> list[int]:
    """Per property, the inputs its box leaves free: at least half as wide as the set's boxes span together in that
    input (for one property, every input of nonzero width). Input splitting halves one input per split, so each
    free input multiplies the boxes needed to narrow a certified interval."""
    lower, upper = props.boxes()
    width, span = upper - lower, upper.max(axis=0) - lower.min(axis=0)
    return [int(n) for n in ((width > 0) & (width >= span / 2)).sum(axis=1)]


def wide_notes(doc: Mapping[str, Any], props: PropertySet) -> str:
    """One line per result of ``props`` whose certified interval is still wider than ``WIDE_PCT`` points: what ended
    it (with how many inputs its box leaves free) and the sampled estimate, which then says more."""
    free = dict(zip((p.name for p in props), free_inputs(props))) if len(props) else {}
    lines = []
    for row in doc["results"]:
        width = row["violation_upper_pct"] - row["violation_lower_pct"]
        if row["status"] == Status.EXACT or row["stop"] == Stop.TOLERANCE or width <= WIDE_PCT:
            continue
        n = free[row["name"]]
        slowly = ", where input splitting narrows the interval slowly" if 2 * n > props.input_size else ""
        why = {Stop.TIME: f"time limit; {n} of {props.input_size} inputs free{slowly}",
               Stop.EXHAUSTED: "nothing left to split: near-ties or the --max-boxes cap", Stop.INTERRUPT: "interrupted"}
        sampled, ci = _sampled_cells(row)
        relus = row.get("undecided_unstable_relus")
        where = "" if relus is None else f"; the undecided volume's boxes have {relus:.0f} unstable ReLUs (median)"
        lines.append(f"{row['name']}: still wide after {row['seconds']:.2f} s ({why.get(row['stop'], row['stop'])}"
                     f"{where}); sampled {sampled} % {ci}")
    return "".join(line + "\n" for line in lines)


def witnesses_document(model_path: str | Path, properties_path: str | Path, props: PropertySet,
                       violating_boxes: Sequence[np.ndarray | None], counterexamples: Sequence[np.ndarray]
                       ) -> dict[str, Any]:
    """Certified violating boxes ((k, 2, n): lower, upper) and sampled counterexample states, per property."""
    entries = []
    for prop, boxes, points in zip(props, violating_boxes, counterexamples):
        entries.append({
            "name": prop.name, "forbidden_actions": list(prop.forbidden_actions), "decision": prop.decision,
            "violating_boxes": None if boxes is None else
            [{"lower": b[0].tolist(), "upper": b[1].tolist()} for b in np.asarray(boxes, dtype=np.float64)],
            "counterexamples": np.asarray(points, dtype=np.float64).tolist(),
        })
    return {"format": WITNESS_FORMAT, "version": VERSION, "model": str(model_path),
            "properties_file": str(properties_path), "witnesses": entries}
