"""Audit export: VNN-LIB read back by a tiny reader, JSON round trip, CSV columns, the summary and the polar plot."""

from __future__ import annotations

import csv
import itertools
import json
import re

import numpy as np
import pytest

from crop_verify.export import (
    csv_rows,
    describe,
    export_properties,
    find_property,
    load_source,
    number,
    summarise,
    vnnlib_text,
)
from crop_verify.plots import polar_property, save_figure
from crop_verify.properties import (
    LinearConstraint,
    OutputRegion,
    Property,
    PropertyError,
    PropertySet,
    load_properties,
    region_from_dict,
    save_properties,
)
from crop_verify.registry import LIDAR_RAY_ANGLES

N, A = 23, 6
ACTIONS = ("forward", "left", "right", "forward_left", "forward_right", "stop")


def _set() -> PropertySet:
    rng = np.random.default_rng(0)
    props = []
    for i, (forbidden, decision) in enumerate([((0,), "argmax"), ((1, 2), "argmax"), ((3,), "argmin"),
                                               ((0, 4, 5), "argmin")]):
        lower = rng.uniform(0, 0.5, N).round(6)
        upper = lower + rng.uniform(0, 0.5, N)
        lower[3] = upper[3] = 0.25
        props.append(Property(f"p {i}/x", tuple(lower), tuple(upper), forbidden, decision,
                              description="line one\nline two", source="crop",
                              provenance={"episode": i, "step": 10 * i, "merged": {"count": i + 1, "ids": [1, 2]}}))
    props.append(Property("tiny", (1e-20,) * N, (1.0,) * N, (0,), source="hardcoded"))
    names = tuple(f"lidar_{i}" for i in range(21)) + ("distance", "heading")
    return PropertySet(N, A, tuple(props), names, ACTIONS)


def _parse(text: str) -> list:
    """S-expressions of an SMT-LIB text (comments dropped) as nested lists of atoms."""
    tokens = re.findall(r"\(|\)|[^\s()]+", "\n".join(line.split(";", 1)[0] for line in text.splitlines()))
    stack: list[list] = [[]]
    for tok in tokens:
        if tok == "(":
            stack.append([])
        elif tok == ")":
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    assert len(stack) == 1
    return stack[0]


def read_vnnlib(text: str) -> tuple[int, int, np.ndarray, np.ndarray, list]:
    """A tiny VNN-LIB reader for what is written: sizes, the input box, the output assertions."""
    forms = _parse(text)
    n = sum(f[0] == "declare-const" and f[1].startswith("X_") and f[2] == "Real" for f in forms)
    m = sum(f[0] == "declare-const" and f[1].startswith("Y_") and f[2] == "Real" for f in forms)
    lower, upper = np.full(n, -np.inf), np.full(n, np.inf)
    outputs = []
    for f in forms:
        if f[0] != "assert":
            continue
        body = f[1]
        if body[0] in ("<=", ">=") and body[1].startswith("X_"):
            (upper if body[0] == "<=" else lower)[int(body[1][2:])] = float(body[2])
        else:
            outputs.append(body)
    return n, m, lower, upper, outputs


def _holds(e: list, y: np.ndarray) -> bool:
    if e[0] == "or":
        return any(_holds(x, y) for x in e[1:])
    if e[0] == "and":
        return all(_holds(x, y) for x in e[1:])
    a, b = y[int(e[1][2:])], y[int(e[2][2:])]
    return bool(a >= b if e[0] == ">=" else a <= b)


def _unsafe(outputs: list, y: np.ndarray) -> bool:
    return all(_holds(e, y) for e in outputs)


def _violates(y: np.ndarray, p: Property) -> bool:
    z = -y if p.decision == "argmin" else y
    allowed = [j for j in range(len(y)) if j not in p.forbidden_actions]
    return max(z[k] for k in p.forbidden_actions) >= max(z[j] for j in allowed)


def test_vnnlib_boxes_and_violation_region(tmp_path):
    props = _set()
    paths = export_properties(_save(props, tmp_path), "vnnlib", tmp_path / "out")
    assert [p.name for p in paths] == ["p_0_x.vnnlib", "p_1_x.vnnlib", "p_2_x.vnnlib", "p_3_x.vnnlib", "tiny.vnnlib"]
    rng = np.random.default_rng(1)
    for path, prop in zip(paths, props):
        text = path.read_text()
        n, m, lower, upper, outputs = read_vnnlib(text)
        assert (n, m) == (N, A)
        assert np.array_equal(lower, prop.lower) and np.array_equal(upper, prop.upper)
        assert not re.search(r"\d[eE][-+]?\d", text.split("(declare-const X_0")[1])
        assert "; outputs: Y_0 = forward, Y_1 = left" in text
        if prop.provenance:
            assert f"; provenance.merged.count: {prop.provenance['merged']['count']}" in text
            assert "; description: line one line two" in text
        for y in itertools.chain(rng.normal(size=(200, A)), rng.integers(0, 2, size=(200, A)).astype(float)):
            assert _unsafe(outputs, y) == _violates(y, prop), (prop.name, y)


def test_vnnlib_single_action_is_a_conjunction_and_ties_are_unsafe():
    props = _set()
    text = vnnlib_text(props.properties[0], props)
    assert [line for line in text.splitlines() if "Y_" in line and line.startswith("(assert")] == [
        f"(assert (>= Y_0 Y_{j}))" for j in range(1, A)]
    assert "(assert (or (and (<= Y_0 Y_1) (<= Y_0 Y_2) (<= Y_0 Y_3)) (and (<= Y_4 Y_1)" in vnnlib_text(
        props.properties[3], props)


def test_number_is_exact_and_has_no_exponent():
    for x in (0.0, 1.0, -0.5, 1e-20, 0.1, 1 / 3, 123456789.125):
        assert float(number(x)) == x and "e" not in number(x)


def _save(props, tmp_path):
    path = tmp_path / "set.json"
    save_properties(props, path)
    return path


def test_json_round_trip_and_run_dir_source(tmp_path):
    props = _set()
    run = tmp_path / "run"
    run.mkdir()
    save_properties(props, run / "properties.json")
    [path] = export_properties(run, "json", tmp_path / "out")
    assert load_properties(path) == props == load_source(run)
    with pytest.raises(PropertyError, match="a run dir without properties.json"):
        load_source(tmp_path / "out" / "..")


def test_csv_columns(tmp_path):
    props = _set()
    [path] = export_properties(_save(props, tmp_path), "csv", tmp_path / "out")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    header = list(rows[0])
    assert header[:7] == ["name", "decision", "forbidden_actions", "forbidden_action_names", "description", "source",
                          "unsafe"]
    assert header[7:7 + 2 * N] == [f"lower_{i}" for i in range(N)] + [f"upper_{i}" for i in range(N)]
    assert header[7 + 2 * N:] == ["provenance.episode", "provenance.merged.count", "provenance.merged.ids",
                                  "provenance.step"]
    assert len(rows) == len(props)
    assert rows[1]["forbidden_actions"] == "1;2" and rows[1]["forbidden_action_names"] == "left;right"
    assert rows[3]["provenance.merged.ids"] == "[1, 2]" and rows[4]["provenance.episode"] == ""
    assert all(row["unsafe"] == "" for row in rows)
    for row, p in zip(rows, props):
        assert tuple(float(row[f"lower_{i}"]) for i in range(N)) == p.lower
        assert tuple(float(row[f"upper_{i}"]) for i in range(N)) == p.upper


def test_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="unknown format 'xml'"):
        export_properties(_save(_set(), tmp_path), "xml", tmp_path)


def test_summary():
    text = summarise(_set(), "set.json")
    lines = text.splitlines()
    assert lines[0] == "set.json: 5 properties over 23 inputs and 6 actions"
    assert lines[1] == "sources: crop 4, hardcoded 1" and lines[2] == "decisions: argmax 3, argmin 2"
    assert lines[3] == ("forbidden actions: 0 (forward) 3, 1 (left) 1, 2 (right) 1, 3 (forward_left) 1, "
                        "4 (forward_right) 1, 5 (stop) 1")
    assert lines[9].split() == ["lidar_3", "0", "0", "0.2", "1"]
    assert lines[-1].split()[0] == "all" and len(lines) == 6 + N + 1


@pytest.mark.slow
def test_polar_picture(tmp_path):
    angles = np.degrees(LIDAR_RAY_ANGLES)  # ray 10 is straight ahead
    assert angles[10] == 0 and angles[11] == pytest.approx(360 / 21) and angles[0] == pytest.approx(-10 * 360 / 21)
    props = _set()
    first = props.properties[0]
    collected = Property(first.name, first.lower, first.upper, (0,), source="crop",
                         provenance={"state": list(first.lower), "step": 3})
    paths = save_figure(polar_property(collected, props), tmp_path / "p", ("png", "pdf"))
    assert [p.suffix for p in paths] == [".png", ".pdf"] and all(p.stat().st_size > 1000 for p in paths)
    small = PropertySet(3, 2, (Property("a", (0, 0, 0), (1, 1, 1), (0,)),))
    with pytest.raises(ValueError, match="needs 21 lidar inputs"):
        polar_property(small.properties[0], small)


def test_find_and_describe():
    props = _set()
    assert find_property(props, None).name == "p 0/x" and find_property(props, "tiny").name == "tiny"
    with pytest.raises(PropertyError, match="no property named 'nope'; the set has 'p 0/x', "):
        find_property(props, "nope")
    lines = describe(find_property(props, "p 1/x"), props).splitlines()
    assert lines[0] == "p 1/x (crop): never argmax in {1 (left), 2 (right)}"
    assert "  provenance.merged.ids: [1, 2]" in lines
    assert lines[-1].startswith("  heading  [") and len([x for x in lines if x.startswith("  lidar_")]) == 21


@pytest.mark.slow
def test_cli_properties_export_and_show(tmp_path):
    from click.testing import CliRunner

    from crop_verify.cli import cli

    source = _save(_set(), tmp_path)
    result = CliRunner().invoke(cli, ["properties", "export", str(source), "--format", "vnnlib", "--out",
                                      str(tmp_path / "v")])
    assert result.exit_code == 0 and result.output == f"5 vnnlib files in {tmp_path / 'v'}\n"
    plot = tmp_path / "p.png"
    result = CliRunner().invoke(cli, ["properties", "show", str(source), "--property", "tiny", "--plot", str(plot)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"{source}: 5 properties") and "tiny (hardcoded): never argmax" in result.output
    assert plot.read_bytes().startswith(b"\x89PNG")
    bad = CliRunner().invoke(cli, ["properties", "show", str(source), "--property", "nope"])
    assert bad.exit_code == 2 and bad.output.startswith("crop-verify: error: no property named 'nope'")


def test_last_episodes_keeps_the_tail_of_a_crop_archive(tmp_path):
    from crop_verify.export import last_episodes
    from crop_verify.properties import Property, PropertySet

    props = PropertySet(2, 3, tuple(
        Property(f"crop_{i}", (0.0, 0.0), (0.1, 0.1), (i % 3,), source="crop", provenance={"episode": e})
        for i, e in enumerate([0, 0, 3, 5, 5, 7])))
    assert [p.name for p in last_episodes(props, 3)] == ["crop_3", "crop_4", "crop_5"]
    assert len(last_episodes(props, 100)) == 6
    [path] = export_properties(_save(props, tmp_path), "json", tmp_path / "out", episodes=1)
    assert [p.name for p in load_properties(path)] == ["crop_5"]
    with pytest.raises(ValueError, match="needs a CROP archive"):
        last_episodes(_set(), 2)


def _general_set() -> PropertySet:
    region = OutputRegion(((LinearConstraint((1.0, -1.0, 0.0)), LinearConstraint((0.0, 0.0, -2.5), 3.0)), ()))
    return PropertySet(2, 3, (Property("g", (0.0, 0.0), (1.0, 0.5), unsafe=region),
                              Property("f", (0.0, 0.0), (1.0, 1.0), (2,), "argmin")))


def test_general_properties_in_csv_summary_and_describe():
    props = _general_set()
    header, rows = csv_rows(props)
    assert rows[0]["decision"] == "" and rows[0]["forbidden_actions"] == "" and rows[1]["decision"] == "argmin"
    assert region_from_dict(json.loads(rows[0]["unsafe"])) == props.properties[0].unsafe and rows[1]["unsafe"] == ""
    lines = summarise(props).splitlines()
    assert lines[2] == "decisions: argmin 1, general region 1" and lines[3] == "forbidden actions: 2 1"
    assert describe(props.properties[0], props).splitlines()[0] == \
        "g (hardcoded): never (Y_0 - Y_1 >= 0 and -2.5*Y_2 + 3.0 >= 0) or (always)"
    only_general = props.with_properties(props.properties[:1])
    assert not any(line.startswith("forbidden actions") for line in summarise(only_general).splitlines())


def test_general_vnnlib_export_reads_back(tmp_path):
    from crop_verify.vnnlib import VnnlibError, read_vnnlib

    region = OutputRegion(((LinearConstraint((1.0, -1.0, 0.0)), LinearConstraint((0.0, 0.0, -1.0), 1.2)),
                           (LinearConstraint((0.0, 0.0, 1.0), -4.0),)))
    props = _general_set().with_properties([Property("g", (0.0, 0.0), (1.0, 0.5), unsafe=region)])
    [path] = export_properties(_save(props, tmp_path), "vnnlib", tmp_path / "out")
    text = path.read_text()
    assert "; source: hardcoded; general unsafe region of 2 clauses" in text
    assert text.endswith("(assert (or (and (>= Y_0 Y_1) (<= Y_2 1.2)) (and (>= Y_2 4.0))))\n")
    assert read_vnnlib(path).properties == props.properties
    with pytest.raises(VnnlibError, match="property 'g': unsafe.any\\[0\\].all\\[1\\]: cannot be written"):
        export_properties(_save(_general_set(), tmp_path), "vnnlib", tmp_path / "refused")
