"""VNN-LIB in and out: the VNN-COMP subset, one-line errors, JSON -> VNN-LIB -> JSON, the ACAS Xu files."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from crop_verify.export import export_properties
from crop_verify.properties import (
    LinearConstraint,
    OutputRegion,
    Property,
    PropertyError,
    PropertySet,
    load_properties,
    load_property_file,
    save_properties,
)
from crop_verify.vnnlib import VnnlibError, parse_vnnlib, read_vnnlib, vnnlib_text

ACASXU = Path(__file__).resolve().parents[2] / "shared" / "benchmarks" / "acasxu"
DECLARE = "".join(f"(declare-const X_{i} Real)\n" for i in range(2)) + \
    "".join(f"(declare-const Y_{j} Real)\n" for j in range(3))
BOX = "(assert (<= X_0 1))\n(assert (>= X_0 0))\n(assert (<= X_1 2))\n(assert (>= X_1 -2))\n"


def _spec(outputs: str, box: str = BOX):
    return parse_vnnlib(DECLARE + box + outputs, "q")


def _region(*clauses) -> OutputRegion:
    return OutputRegion(tuple(tuple(LinearConstraint(tuple(c), k) for c, k in clause) for clause in clauses))


def test_box_and_one_comparison_with_a_constant():
    spec = _spec("; unsafe if Y_2 is large\n(assert (>= Y_2 3.5))  ; trailing comment\n(check-sat)\n(get-model)\n")
    assert (spec.name, spec.input_size, spec.output_size) == ("q", 2, 3)
    (p,) = spec.properties
    assert p.name == "q" and p.lower == (0.0, -2.0) and p.upper == (1.0, 2.0)
    assert p.unsafe == _region([((0, 0, 1), -3.5)])


@pytest.mark.parametrize("outputs, region", [
    ("(assert (<= Y_0 Y_1))\n(assert (>= 2.5 Y_2))\n", [[((-1, 1, 0), 0.0), ((0, 0, -1), 2.5)]]),
    ("(assert (and (<= Y_0 Y_1) (>= Y_2 -1e-3)))", [[((-1, 1, 0), 0.0), ((0, 0, 1), 1e-3)]]),
    ("(assert (or (>= Y_0 .5) (<= Y_1 (- 2.0))))", [[((1, 0, 0), -0.5)], [((0, -1, 0), -2.0)]]),
    ("(assert (or (and (<= Y_0 Y_2) (>= Y_1 +3E+2)) (and (>= Y_2 7.))))",
     [[((-1, 0, 1), 0.0), ((0, 1, 0), -300.0)], [((0, 0, 1), -7.0)]]),
    ("(assert (or (>= Y_0 1) (>= Y_1 1)))\n(assert (or (>= Y_2 1) (>= Y_2 2)))",
     [[((1, 0, 0), -1.0), ((0, 0, 1), -1.0)], [((1, 0, 0), -1.0), ((0, 0, 1), -2.0)],
      [((0, 1, 0), -1.0), ((0, 0, 1), -1.0)], [((0, 1, 0), -1.0), ((0, 0, 1), -2.0)]]),
])
def test_output_forms(outputs, region):
    (p,) = _spec(outputs).properties
    assert p.unsafe == _region(*region)


def test_forbidden_action_regions_are_read_as_forbidden_actions():
    (p,) = _spec("(assert (<= Y_1 Y_0))\n(assert (<= Y_2 Y_0))\n").properties
    assert (p.forbidden_actions, p.decision, p.unsafe) == ((0,), "argmax", None)
    (p,) = _spec("(assert (or (and (<= Y_2 Y_0)) (and (<= Y_1 Y_0))))").properties
    assert (p.forbidden_actions, p.decision) == ((2, 1), "argmin")


def test_inputs_and_outputs_in_one_conjunction_and_bounds_intersect():
    text = "(assert (and (<= X_0 1) (>= X_0 0.25) (>= Y_2 1) (<= X_1 3) (>= X_1 -2)))\n(assert (<= X_1 0.5))\n"
    (p,) = _spec(text, box="").properties
    assert p.lower == (0.25, -2.0) and p.upper == (1.0, 0.5) and p.unsafe == _region([((0, 0, 1), -1.0)])


def test_several_input_boxes_give_one_property_each():
    boxes = "(assert (or (and (<= X_0 1) (>= X_0 0)) (and (<= X_0 5) (>= X_0 4))))\n" \
            "(assert (<= X_1 2))\n(assert (>= X_1 -2))\n"
    spec = _spec("(assert (>= Y_0 0))", box=boxes)
    assert [p.name for p in spec.properties] == ["q_box0", "q_box1"]
    assert [(p.lower, p.upper) for p in spec.properties] == [((0.0, -2.0), (1.0, 2.0)), ((4.0, -2.0), (5.0, 2.0))]
    assert len(spec.property_set()) == 2 and spec.property_set().num_actions == 3


@pytest.mark.parametrize("text, message", [
    ("(assert (>= (* 2 Y_0) 1))", "line 10: unsupported term '\\(\\* 2 Y_0\\)'"),
    ("(assert (>= (+ Y_0 Y_1) 1))", "unsupported term '\\(\\+ Y_0 Y_1\\)'"),
    ("(assert (not (>= Y_0 1)))", "line 10: unsupported operator 'not'"),
    ("(assert (=> (>= Y_0 1) (>= Y_1 1)))", "unsupported operator '=>'"),
    ("(assert (= Y_0 1))", "unsupported operator '='"),
    ("(assert (< Y_0 1))", "strict '<' is not supported"),
    ("(assert (> Y_0 1))", "strict '>' is not supported"),
    ("(assert (>= Y_7 1))", "line 10: undeclared variable Y_7"),
    ("(assert (>= Z 1))", "unknown symbol 'Z'"),
    ("(assert (>= Y_0 1e999))", "number 1e999 is out of range"),
    ("(assert (>= Y_0 1)", "line 10: '\\(' is never closed"),
    ("(assert (>= Y_0 1)))", "line 10: unbalanced '\\)'"),
    ("(define-fun f () Real 1)", "unsupported command 'define-fun'"),
    ("(declare-const Y_3 Int)", "Y_3 has sort 'Int'; only Real is supported"),
    ("(declare-const Y_0 Real)", "Y_0 is declared twice"),
    ("(declare-const Z_0 Real)", "variable 'Z_0' is neither X_<i>"),
    ("(declare-const Y_5 Real)", "Y_5 is declared but Y_3 is not"),
    ("(assert (>= Y_0 X_1))", "\\(>= Y_0 X_1\\) compares Y_0 with X_1; an input may only be compared with a number"),
    ("(assert (>= X_0 X_1))", "compares X_0 with X_1"),
    ("(assert (>= 1 2))", "compares two numbers"),
    ("(assert (or (>= Y_0 1) (>= X_0 0.5)))", "an 'or' mixes inputs X and outputs Y"),
    ("(assert (and))", "'\\(and\\)' needs at least one operand"),
    ("(assert (<= 0 Y_0 1))", "'<=' takes two operands, got 3"),
    ("(assert (>= Y_0 1) (>= Y_1 1))", "'assert' takes one formula, got 2"),
    ("(assert Y_0)", "expected a comparison, 'and' or 'or', got 'Y_0'"),
    ("Y_0", "expected a command such as \\(assert ...\\), got 'Y_0'"),
    ("", "no assert constrains the outputs Y"),
])
def test_unsupported_constructs_are_one_line_errors(text, message):
    with pytest.raises(VnnlibError, match=message) as err:
        _spec(text)
    assert "\n" not in str(err.value) and isinstance(err.value, PropertyError)


@pytest.mark.parametrize("box, message", [
    ("(assert (<= X_0 1))\n(assert (<= X_1 1))\n(assert (>= X_1 0))\n", "X_0 has no lower bound"),
    ("(assert (>= X_0 1))\n(assert (<= X_1 1))\n(assert (>= X_1 0))\n", "X_0 has no upper bound"),
    ("(assert (>= X_0 1))\n(assert (<= X_0 0))\n(assert (<= X_1 1))\n(assert (>= X_1 0))\n",
     "X_0 has lower bound 1.0 above its upper bound 0.0"),
    ("(assert (or (and (<= X_0 1) (>= X_0 0)) (and (<= X_0 1))))\n(assert (<= X_1 1))\n(assert (>= X_1 0))\n",
     "input box 1: X_0 has no lower bound"),
])
def test_every_input_bounded_on_both_sides(box, message):
    with pytest.raises(VnnlibError, match=message):
        _spec("(assert (>= Y_0 0))", box=box)


def test_clause_count_is_capped():
    with pytest.raises(VnnlibError, match="expands to more than 100000 clauses"):
        _spec("(assert (or (>= Y_0 1) (>= Y_1 1)))\n" * 17)
    assert len(_spec("(assert (or (>= Y_0 1) (>= Y_1 1)))\n" * 3).properties[0].unsafe.clauses) == 8


def test_line_numbers_and_file_names(tmp_path):
    path = tmp_path / "bad.vnnlib"
    path.write_text(DECLARE + BOX + "\n; comment\n(assert (>= Y_0 (* 2 Y_1)))\n")
    with pytest.raises(VnnlibError, match=f"^{re.escape(str(path))}: line 12: unsupported term"):
        read_vnnlib(path)
    with pytest.raises(VnnlibError, match="none.vnnlib: no such file"):
        load_property_file(tmp_path / "none.vnnlib")
    path.write_text("(declare-const Y_0 Real)\n(assert (>= Y_0 0))\n")
    with pytest.raises(VnnlibError, match="bad.vnnlib: no X_<i> variable is declared"):
        read_vnnlib(path)


def _round_trip(props: PropertySet, tmp_path: Path) -> PropertySet:
    """JSON -> VNN-LIB (one file per property) -> JSON."""
    save_properties(props, tmp_path / "in.json")
    paths = export_properties(tmp_path / "in.json", "vnnlib", tmp_path / "vnnlib")
    back = [load_property_file(p) for p in paths]
    assert all((b.input_size, b.num_actions) == (props.input_size, props.num_actions) for b in back)
    result = props.with_properties(p for b in back for p in b)
    save_properties(result, tmp_path / "out.json")
    return load_properties(tmp_path / "out.json")


def test_round_trip_json_vnnlib_json(tmp_path):
    box = ((0.1, -1e-20, 0.25), (0.3, 1e-7, 0.25))
    props = PropertySet(3, 4, (
        Property("max_one", *box, (2,)),
        Property("max_two", *box, (3, 0)),
        Property("min_one", *box, (1,), "argmin"),
        Property("min_three", *box, (0, 3, 1), "argmin"),
        Property("all", *box, (0, 1, 2, 3)),
        Property("constant", *box, unsafe=_region([((0, 0, 0, 1), -1 / 3)])),
        Property("general", *box, unsafe=_region(
            [((1, -1, 0, 0), 0.0), ((0, 0, -1, 0), 0.1), ((0, 1, 0, 0), 2.5e-12)],
            [((0, 0, 0, -1), -7.0)],
            [((0, 0, 1, -1), 0.0), ((0, -1, 1, 0), 0.0)])),
    ))
    assert _round_trip(props, tmp_path) == props


def test_same_region_reads_back_as_argmax():
    """Two outputs: argmin {1} is argmax {0}; every action forbidden: any order, either decision."""
    for prop, forbidden in ((Property("p", (0.0,), (1.0,), (1,), "argmin"), (0,)),
                            (Property("p", (0.0,), (1.0,), (1, 0), "argmin"), (0, 1))):
        props = PropertySet(1, 2, (prop,))
        (back,) = parse_vnnlib(vnnlib_text(prop, props), "p").properties
        assert (back.forbidden_actions, back.decision) == (forbidden, "argmax")
        assert back.region(2) == prop.region(2)


def test_writer_refuses_constraints_outside_the_subset():
    for constraint in (LinearConstraint((2.0, 0.0), 1.0), LinearConstraint((1.0, 1.0)),
                       LinearConstraint((1.0, -1.0), 0.5), LinearConstraint((0.0, 0.0), 1.0)):
        props = PropertySet(1, 2, (Property("g", (0.0,), (1.0,), unsafe=OutputRegion(((constraint,),))),))
        with pytest.raises(VnnlibError, match="property 'g': unsafe.any\\[0\\].all\\[0\\]: cannot be written"):
            vnnlib_text(props.properties[0], props)


def test_written_general_region_has_no_exponents_and_one_assert_per_constraint():
    region = _region([((0, 1), -1e-20), ((-1, 0), 3.0)])
    props = PropertySet(1, 2, (Property("g", (0.0,), (1.0,), unsafe=region),))
    text = vnnlib_text(props.properties[0], props)
    assert [line for line in text.splitlines() if "Y_" in line and line.startswith("(assert")] == [
        "(assert (>= Y_1 0.00000000000000000001))", "(assert (<= Y_0 3.0))"]


@pytest.mark.skipif(not ACASXU.is_dir(), reason="the shared ACAS Xu benchmark is not here")
def test_all_acasxu_properties_parse():
    specs = {k: read_vnnlib(ACASXU / f"prop_{k}.vnnlib") for k in range(1, 11)}
    assert all((s.input_size, s.output_size) == (5, 5) for s in specs.values())
    (p1,) = specs[1].properties
    assert p1.lower == (0.6, -0.5, -0.5, 0.45, -0.5) and p1.upper == (0.679857769, 0.5, 0.5, 0.5, -0.45)
    assert p1.unsafe == _region([((1, 0, 0, 0, 0), -3.991125645861615)])
    kinds = {k: [(p.forbidden_actions, p.decision) for p in s.properties] for k, s in specs.items() if k != 1}
    assert kinds == {2: [((0,), "argmax")], 3: [((0,), "argmin")], 4: [((0,), "argmin")],
                     5: [((0, 1, 2, 3), "argmin")], 6: [((1, 2, 3, 4), "argmin")] * 2, 7: [((3, 4), "argmin")],
                     8: [((2, 3, 4), "argmin")], 9: [((0, 1, 2, 4), "argmin")], 10: [((1, 2, 3, 4), "argmin")]}
    box0, box1 = specs[6].properties
    assert (box0.lower[1], box0.upper[1], box1.lower[1], box1.upper[1]) == (0.11140846, 0.499999896,
                                                                            -0.499999896, -0.11140846)
    assert specs[4].properties[0].lower[2] == specs[4].properties[0].upper[2] == 0.0
    # property 5's region, evaluated directly: unsafe iff some output other than Y_4 is at most Y_4
    y = np.random.default_rng(0).normal(size=(500, 5))
    expected = (y[:, :4] <= y[:, 4:]).any(axis=1)
    assert specs[5].properties[0].region(5).holds(y).tolist() == expected.tolist()
