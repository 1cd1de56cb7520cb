"""Audit export of property sets (version-1 JSON, VNN-LIB, CSV) and a plain-text summary of a set.

VNN-LIB is written by ``crop_verify.vnnlib.vnnlib_text`` (VNN-COMP's style: the box bound by bound, the output
assertion the *unsafe* region, ties unsafe; provenance in ``;`` comments), one file per property.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from crop_verify.errors import InputError
from crop_verify.io import atomic_write_text, single_line
from crop_verify.properties import (
    LinearConstraint,
    OutputRegion,
    Property,
    PropertyError,
    PropertySet,
    load_properties,
    region_to_dict,
    save_properties,
)
from crop_verify.registry import PROPERTIES_FILE
from crop_verify.vnnlib import action_label, flatten, number, vnnlib_text

FORMATS = ("json", "vnnlib", "csv")
RUN_PROPERTIES = PROPERTIES_FILE


def load_source(path: str | Path) -> PropertySet:
    """A property set from a file, or from a run dir's ``properties.json``."""
    path = Path(path)
    if path.is_dir():
        if not (path / RUN_PROPERTIES).is_file():
            raise PropertyError(f"{path}: a run dir without {RUN_PROPERTIES}")
        path = path / RUN_PROPERTIES
    return load_properties(path)


MAX_STEM = 100  # characters of an exported file's name from its property's name (file systems allow 255 bytes)


def _file_names(props: PropertySet) -> list[str]:
    names, seen = [], set()
    for i, p in enumerate(props):
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", p.name)[:MAX_STEM].strip("._") or f"property_{i}"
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
    """One query per property; every text is made first, so a property that cannot be written leaves no file."""
    texts = [(out_dir / f"{stem}.vnnlib", vnnlib_text(prop, props)) for prop, stem in zip(props, _file_names(props))]
    for path, text in texts:
        atomic_write_text(path, text)
    return [path for path, _ in texts]


def csv_rows(props: PropertySet) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows of the CSV export: one row per property, provenance flattened to ``provenance.*``.

    A general property has empty ``decision`` and ``forbidden_actions`` and its region as JSON in ``unsafe``. Free
    text is single-line (``io.single_line``), so every row is one line of the file.
    """
    n = props.input_size
    rows = []
    for p in props:
        row = {"name": p.name, "decision": p.decision if p.unsafe is None else "",
               "forbidden_actions": ";".join(map(str, p.forbidden_actions)),
               "forbidden_action_names": ";".join(props.action_names[a] for a in p.forbidden_actions)
               if props.action_names else "",
               "description": single_line(p.description), "source": p.source,
               "unsafe": "" if p.unsafe is None else json.dumps(region_to_dict(p.unsafe))}
        row.update({f"lower_{i}": repr(v) for i, v in enumerate(p.lower)})
        row.update({f"upper_{i}": repr(v) for i, v in enumerate(p.upper)})
        row.update(flatten(p.provenance, "provenance"))
        rows.append(row)
    extra = sorted({k for r in rows for k in r if k.startswith("provenance.")})
    header = ["name", "decision", "forbidden_actions", "forbidden_action_names", "description", "source", "unsafe",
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
        raise InputError(f"the number of episodes must be at least 1, got {episodes}")
    numbered = [p for p in props if isinstance(p.provenance.get("episode"), int)]
    if len(numbered) != len(props):
        raise InputError("selecting by episode needs a CROP archive: some properties have no provenance episode")
    last = max((p.provenance["episode"] for p in numbered), default=0)
    return props.with_properties(p for p in numbered if p.provenance["episode"] > last - episodes)


def export_properties(source: str | Path, fmt: str, out_dir: str | Path, episodes: int | None = None) -> list[Path]:
    """Export the property set of ``source`` (a file or a run dir) as ``fmt`` into ``out_dir``; the paths written.

    ``episodes``: keep only the properties of the last that many episodes of a CROP archive.
    """
    if fmt not in _EXPORTERS:
        raise InputError(f"unknown format {fmt!r}, expected one of {list(FORMATS)}")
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
                           ("decisions", Counter(p.decision if p.unsafe is None else "general region"
                                                 for p in props))):
        lines.append(f"{label}: " + ", ".join(f"{k} {v}" for k, v in sorted(counter.items())))
    actions = Counter(a for p in props for a in p.forbidden_actions)
    if actions:
        lines.append("forbidden actions: " + ", ".join(f"{action_label(props, a)} {actions[a]}"
                                                       for a in sorted(actions)))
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


def _constraint_text(k: LinearConstraint) -> str:
    parts = [("-" if c < 0 else "+", ("" if abs(c) == 1.0 else f"{number(abs(c))}*") + f"Y_{j}")
             for j, c in enumerate(k.coefficients) if c != 0.0]
    if k.constant != 0.0 or not parts:
        parts.append(("-" if k.constant < 0 else "+", number(abs(k.constant))))
    (sign, first), rest = parts[0], parts[1:]
    return ("-" if sign == "-" else "") + first + "".join(f" {s} {t}" for s, t in rest) + " >= 0"


def region_text(region: OutputRegion) -> str:
    """An unsafe region in words, e.g. ``(Y_0 - Y_1 >= 0 and -2.5*Y_2 + 3.0 >= 0) or (always)``."""
    return " or ".join("(" + (" and ".join(map(_constraint_text, clause)) or "always") + ")"
                       for clause in region.clauses)


def describe(prop: Property, props: PropertySet) -> str:
    """One property as text: what it forbids, its provenance, and every input's interval."""
    names = props.input_names or tuple(f"X_{i}" for i in range(props.input_size))
    if prop.unsafe is None:
        lines = [f"{prop.name} ({prop.source}): never {prop.decision} in "
                 f"{{{', '.join(action_label(props, a) for a in prop.forbidden_actions)}}}"]
    else:
        lines = [f"{prop.name} ({prop.source}): never {region_text(prop.unsafe)}"]
    if prop.description:
        lines.append(f"  {single_line(prop.description)}")
    lines += [f"  {key}: {value}" for key, value in flatten(prop.provenance, "provenance").items()]
    size = max(len(n) for n in names)
    lines += [f"  {n:<{size}} [{number(lo)}, {number(hi)}]" for n, lo, hi in zip(names, prop.lower, prop.upper)]
    return "\n".join(lines)

