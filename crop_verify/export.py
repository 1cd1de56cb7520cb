"""Audit export of property sets (version-1 JSON, VNN-LIB, CSV) and a plain-text summary of a set.

VNN-LIB follows VNN-COMP's SMT-LIB style: ``X_i`` are the inputs, ``Y_j`` the outputs, the box is asserted
bound by bound and the output assertion is the *unsafe* region, i.e. a satisfying point is a violation. With
argmax and forbidden set F a point violates iff some k in F has ``Y_k >= Y_j`` for every allowed j (ties unsafe);
argmin reverses the comparisons. Provenance goes into ``;`` comments.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.io import atomic_write_text
from crop_verify.properties import Property, PropertyError, PropertySet, load_properties, save_properties

FORMATS = ("json", "vnnlib", "csv")
RUN_PROPERTIES = "properties.json"


def load_source(path: str | Path) -> PropertySet:
    """A property set from a file, or from a run dir's ``properties.json``."""
    path = Path(path)
    if path.is_dir():
        if not (path / RUN_PROPERTIES).is_file():
            raise PropertyError(f"{path}: a run dir without {RUN_PROPERTIES}")
        path = path / RUN_PROPERTIES
    return load_properties(path)


def number(x: float) -> str:
    """A float as an exact SMT-LIB decimal: shortest round-trip digits, never an exponent."""
    return np.format_float_positional(float(x), unique=True, trim="0")


def _comment(text: Any) -> str:
    return " ".join(str(text).split())


def _flatten(data: Mapping[str, Any], prefix: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in data.items():
        name = f"{prefix}.{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name))
        else:
            out[name] = value if isinstance(value, str) else json.dumps(value)
    return out


def _action(props: PropertySet, a: int) -> str:
    return f"{a} ({props.action_names[a]})" if props.action_names else str(a)


def vnnlib_text(prop: Property, props: PropertySet) -> str:
    """One property as a VNN-LIB query whose satisfying points are exactly the violations."""
    n, m = props.input_size, props.num_actions
    forbidden = list(prop.forbidden_actions)
    allowed = [j for j in range(m) if j not in forbidden]
    op = ">=" if prop.decision == "argmax" else "<="
    lines = [f"; crop-verify property {_comment(prop.name)}",
             f"; source: {prop.source}; decision: {prop.decision}; "
             f"forbidden actions: {', '.join(_action(props, a) for a in forbidden)}"]
    if prop.description:
        lines.append(f"; description: {_comment(prop.description)}")
    lines += [f"; {key}: {_comment(value)}" for key, value in _flatten(prop.provenance, "provenance").items()]
    if props.input_names:
        lines.append("; inputs: " + ", ".join(f"X_{i} = {_comment(v)}" for i, v in enumerate(props.input_names)))
    if props.action_names:
        lines.append("; outputs: " + ", ".join(f"Y_{j} = {_comment(v)}" for j, v in enumerate(props.action_names)))
    lines.append("")
    lines += [f"(declare-const X_{i} Real)" for i in range(n)] + [""]
    lines += [f"(declare-const Y_{j} Real)" for j in range(m)] + ["", "; input box"]
    for i, (lo, hi) in enumerate(zip(prop.lower, prop.upper)):
        lines += [f"(assert (<= X_{i} {number(hi)}))", f"(assert (>= X_{i} {number(lo)}))"]
    lines.append(f"; unsafe outputs: the {prop.decision} is a forbidden action (ties unsafe)")
    if not allowed:
        lines.append("; every action is forbidden: every output is unsafe")
        lines.append("(assert (<= Y_0 Y_0))")
    elif len(forbidden) == 1:
        lines += [f"(assert ({op} Y_{forbidden[0]} Y_{j}))" for j in allowed]
    else:
        terms = [" ".join(f"({op} Y_{k} Y_{j})" for j in allowed) for k in forbidden]
        lines.append("(assert (or " + " ".join(f"(and {t})" for t in terms) + "))")
    return "\n".join(lines) + "\n"


def _file_names(props: PropertySet) -> list[str]:
    names, seen = [], set()
    for i, p in enumerate(props):
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", p.name).strip("._") or f"property_{i}"
        if stem.lower() in seen:
            stem = f"{stem}_{i}"
        seen.add(stem.lower())
        names.append(stem)
    return names


def export_json(props: PropertySet, out_dir: Path) -> list[Path]:
    path = out_dir / RUN_PROPERTIES
    save_properties(props, path)
    return [path]


def export_vnnlib(props: PropertySet, out_dir: Path) -> list[Path]:
    paths = []
    for prop, stem in zip(props, _file_names(props)):
        path = out_dir / f"{stem}.vnnlib"
        atomic_write_text(path, vnnlib_text(prop, props))
        paths.append(path)
    return paths


def csv_rows(props: PropertySet) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows of the CSV export: one row per property, provenance flattened to ``provenance.*``."""
    n = props.input_size
    rows = []
    for p in props:
        row = {"name": p.name, "decision": p.decision,
               "forbidden_actions": ";".join(map(str, p.forbidden_actions)),
               "forbidden_action_names": ";".join(props.action_names[a] for a in p.forbidden_actions)
               if props.action_names else "",
               "description": p.description, "source": p.source}
        row.update({f"lower_{i}": repr(v) for i, v in enumerate(p.lower)})
        row.update({f"upper_{i}": repr(v) for i, v in enumerate(p.upper)})
        row.update(_flatten(p.provenance, "provenance"))
        rows.append(row)
    extra = sorted({k for r in rows for k in r if k.startswith("provenance.")})
    header = ["name", "decision", "forbidden_actions", "forbidden_action_names", "description", "source",
              *(f"lower_{i}" for i in range(n)), *(f"upper_{i}" for i in range(n)), *extra]
    return header, rows


def export_csv(props: PropertySet, out_dir: Path) -> list[Path]:
    header, rows = csv_rows(props)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    path = out_dir / "properties.csv"
    atomic_write_text(path, buffer.getvalue())
    return [path]


_EXPORTERS: dict[str, Callable[[PropertySet, Path], list[Path]]] = {
    "json": export_json, "vnnlib": export_vnnlib, "csv": export_csv}


def last_episodes(props: PropertySet, episodes: int) -> PropertySet:
    """The properties collected in the last ``episodes`` episodes (by ``provenance["episode"]``) of a CROP archive.

    A run's archive holds every per-episode buffer; its tail is what the converged policy still ran into.
    """
    if episodes < 1:
        raise ValueError(f"the number of episodes must be at least 1, got {episodes}")
    numbered = [p for p in props if isinstance(p.provenance.get("episode"), int)]
    if len(numbered) != len(props):
        raise ValueError("selecting by episode needs a CROP archive: some properties have no provenance episode")
    last = max((p.provenance["episode"] for p in numbered), default=0)
    return props.with_properties(p for p in numbered if p.provenance["episode"] > last - episodes)


def export_properties(source: str | Path, fmt: str, out_dir: str | Path, episodes: int | None = None) -> list[Path]:
    """Export the property set of ``source`` (a file or a run dir) as ``fmt`` into ``out_dir``; the paths written.

    ``episodes``: keep only the properties of the last that many episodes of a CROP archive.
    """
    if fmt not in _EXPORTERS:
        raise ValueError(f"unknown format {fmt!r}, expected one of {list(FORMATS)}")
    props = load_source(source)
    if episodes is not None:
        props = last_episodes(props, episodes)
    return _EXPORTERS[fmt](props, Path(out_dir))


def summarise(props: PropertySet, title: str = "") -> str:
    """Count, decisions, sources, per-action counts and per-input interval widths of a set, as text."""
    head = f"{title}: " if title else ""
    lines = [f"{head}{len(props)} properties over {props.input_size} inputs and {props.num_actions} actions"]
    if not len(props):
        return lines[0]
    for label, counter in (("sources", Counter(p.source for p in props)),
                           ("decisions", Counter(p.decision for p in props))):
        lines.append(f"{label}: " + ", ".join(f"{k} {v}" for k, v in sorted(counter.items())))
    actions = Counter(a for p in props for a in p.forbidden_actions)
    lines.append("forbidden actions: " + ", ".join(f"{_action(props, a)} {actions[a]}"
                                                   for a in range(props.num_actions) if actions[a]))
    lower, upper = props.boxes()
    width = upper - lower
    names = props.input_names or tuple(f"X_{i}" for i in range(props.input_size))
    size = max(8, *(len(s) for s in names))
    lines.append(f"interval widths (upper - lower) over the {len(props)} properties:")
    lines.append(f"  {'input':<{size}} {'min':>8} {'median':>8} {'mean':>8} {'max':>8}")
    for name, w in [*zip(names, width.T), ("all", width.ravel())]:
        lines.append(f"  {name:<{size}} {w.min():8.4g} {np.median(w):8.4g} {w.mean():8.4g} {w.max():8.4g}")
    return "\n".join(lines)


def find_property(props: PropertySet, name: str | None) -> Property:
    """The property called ``name`` (the first one for ``None``); ``PropertyError`` names the choices."""
    if not len(props):
        raise PropertyError("the property set is empty")
    if name is None:
        return props.properties[0]
    for p in props:
        if p.name == name:
            return p
    raise PropertyError(f"no property named {name!r}; the set has {', '.join(repr(p.name) for p in props)}")


def describe(prop: Property, props: PropertySet) -> str:
    """One property as text: what it forbids, its provenance, and every input's interval."""
    names = props.input_names or tuple(f"X_{i}" for i in range(props.input_size))
    lines = [f"{prop.name} ({prop.source}): never {prop.decision} in "
             f"{{{', '.join(_action(props, a) for a in prop.forbidden_actions)}}}"]
    if prop.description:
        lines.append(f"  {_comment(prop.description)}")
    lines += [f"  {key}: {_comment(value)}" for key, value in _flatten(prop.provenance, "provenance").items()]
    size = max(len(n) for n in names)
    lines += [f"  {n:<{size}} [{number(lo)}, {number(hi)}]" for n, lo, hi in zip(names, prop.lower, prop.upper)]
    return "\n".join(lines)

