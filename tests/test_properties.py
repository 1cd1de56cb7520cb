import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crop_verify.properties import (
    LinearConstraint,
    OutputRegion,
    Property,
    PropertyError,
    PropertySet,
    load_properties,
    load_property_file,
    property_set_from_dict,
    save_properties,
)

HARDCODED = Path(__file__).resolve().parents[1] / "properties" / "hardcoded.json"
PRIOR_WORK = Path(__file__).resolve().parents[1] / "properties" / "prior_work.json"


def _doc(**prop_changes):
    prop = {"name": "P", "lower": [0.0, -1.0], "upper": [1.0, 1.0], "forbidden_actions": [0]}
    prop.update(prop_changes)
    return {"format": "crop-verify/properties", "version": 1, "input_size": 2, "num_actions": 3,
            "properties": [{k: v for k, v in prop.items() if v is not ...}]}


def test_minimal_document_defaults():
    (p,) = property_set_from_dict(_doc())
    assert p.decision == "argmax" and p.source == "hardcoded" and p.description == "" and p.provenance == {}
    assert p.lower == (0.0, -1.0) and p.forbidden_actions == (0,)


@pytest.mark.parametrize("change, message", [
    ({"colour": "red"}, "property 'P': unknown keys \\['colour'\\]"),
    ({"upper": ...}, "property 'P': missing keys \\['upper'\\]"),
    ({"lower": [0.0, float("nan")]}, "property 'P': 'lower'\\[1\\] is not finite"),
    ({"upper": [1.0, float("inf")]}, "property 'P': 'upper'\\[1\\] is not finite"),
    ({"lower": [0.0, "a"]}, "'lower'\\[1\\] is not a number"),
    ({"lower": [0.0, True]}, "'lower'\\[1\\] is not a number"),
    ({"lower": [2.0, -1.0]}, "lower\\[0\\] = 2.0 is greater than upper\\[0\\] = 1.0"),
    ({"lower": [0.0], "upper": [1.0]}, "property 'P': 'lower'/'upper' have 1 values, but input_size is 2"),
    ({"upper": [1.0]}, "'lower' has 2 values but 'upper' has 1"),
    ({"forbidden_actions": [3]}, "'forbidden_actions' \\[3\\] out of range for 3 actions"),
    ({"forbidden_actions": []}, "'forbidden_actions' must be a non-empty list"),
    ({"forbidden_actions": 0}, "'forbidden_actions' must be a non-empty list"),
    ({"forbidden_actions": [1, 1]}, "repeated actions"),
    ({"decision": "max"}, "'decision' must be one of"),
    ({"source": "oracle"}, "'source' must be one of"),
    ({"name": ""}, "'name' must be a non-empty string"),
    ({"provenance": [1]}, "'provenance' must be an object"),
])
def test_property_errors_name_property_and_field(change, message):
    with pytest.raises(PropertyError, match=message):
        property_set_from_dict(_doc(**change))


@pytest.mark.parametrize("change, message", [
    ({"format": "other"}, "'format' must be"),
    ({"version": 2}, "unsupported 'version' 2"),
    ({"extra": 1}, "unknown keys \\['extra'\\]"),
    ({"input_size": 0}, "'input_size' must be a positive integer"),
    ({"num_actions": "3"}, "'num_actions' must be a positive integer"),
    ({"input_names": ["a"]}, "'input_names' must be a list of 2 strings"),
    ({"action_names": ["a", "b", 3]}, "'action_names' must be a list of 3 strings"),
    ({"properties": {}}, "'properties' must be a list"),
])
def test_set_errors(change, message):
    doc = _doc()
    doc.update(change)
    with pytest.raises(PropertyError, match=message):
        property_set_from_dict(doc)
    doc = _doc()
    del doc["num_actions"]
    with pytest.raises(PropertyError, match="missing keys \\['num_actions'\\]"):
        property_set_from_dict(doc)


def test_duplicate_names_rejected():
    doc = _doc()
    doc["properties"] *= 2
    with pytest.raises(PropertyError, match="repeated: \\['P'\\]"):
        property_set_from_dict(doc)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(PropertyError, match="none.json: no such file"):
        load_properties(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text('{"format": "crop-verify/properties",\n "version": }')
    with pytest.raises(PropertyError, match="bad.json: malformed JSON .* line 2"):
        load_properties(tmp_path / "bad.json")
    (tmp_path / "nan.json").write_text(json.dumps(_doc(lower=[0.0, float("nan")])))
    with pytest.raises(PropertyError, match="nan.json: property 'P': 'lower'\\[1\\] is not finite"):
        load_properties(tmp_path / "nan.json")


def test_arrays_and_contains():
    props = PropertySet(2, 3, (Property("a", (0.0, 0.0), (1.0, 0.0), (0, 2)),
                               Property("b", (-1.0, -1.0), (0.0, 1.0), (1,), decision="argmin")))
    lower, upper = props.boxes()
    assert lower.shape == (2, 2) and upper[0].tolist() == [1.0, 0.0]
    assert props.forbidden_mask().tolist() == [[True, False, True], [False, True, False]]
    assert props.decisions().tolist() == [False, True]
    assert props.properties[0].contains([1.0, 0.0]) and not props.properties[0].contains([0.5, 0.1])
    assert props.with_properties(props.properties[1:]).properties[0].name == "b"


finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=5), st.integers(0, 3),
       st.sampled_from(["argmax", "argmin"]))
def test_save_load_roundtrip(tmp_path_factory, bounds, action, decision):
    lower = tuple(min(a, b) for a, b in bounds)
    upper = tuple(max(a, b) for a, b in bounds)
    props = PropertySet(len(bounds), 4, (Property("p", lower, upper, (action,), decision, "d", "crop", {"step": 3}),),
                        action_names=("a", "b", "c", "d"))
    path = tmp_path_factory.mktemp("props") / "p.json"
    save_properties(props, path)
    assert load_properties(path) == props


def test_hardcoded_set_reaches_visited_states_and_forbids_moving_towards_the_obstacle():
    props = load_properties(HARDCODED)
    assert [p.name for p in props] == [p.name for p in load_properties(PRIOR_WORK)]
    close = {"P_forward": [10], "P_right": [6], "P_left": [14], "P_forward_right": [7], "P_forward_left": [13],
             "P_back": [0, 20], "P_back_right": [3], "P_back_left": [17]}
    towards = {"P_forward": (0, 1, 2), "P_right": (0, 2), "P_left": (0, 1), "P_forward_right": (0, 2),
               "P_forward_left": (0, 1)}
    for p in props:
        lower, upper = np.array(p.lower[:21]), np.array(p.upper[:21])
        assert p.forbidden_actions == towards.get(p.name, (5,)) and p.source == "hardcoded"
        assert set(np.flatnonzero(upper <= 0.06)) == set(close[p.name]), p.name
        free = {(k + d) % 21 for k in close[p.name] for d in range(-2, 3)}
        assert set(np.flatnonzero(lower == 0.0)) == free, p.name
        assert np.all(lower[sorted(set(range(21)) - free)] == 0.15)  # "far": 0.53 m, reached in these arenas
        assert (p.lower[21:], p.upper[21:]) == ((0.0, -1.0), (1.0, 1.0))


def test_prior_work_set():
    props = load_properties(PRIOR_WORK)
    assert props.input_size == 23 and props.num_actions == 6
    assert props.action_names == ("forward", "forward_left", "forward_right", "rotate_left", "rotate_right", "stop")
    names = [p.name for p in props]
    assert names[:5] == ["P_forward", "P_right", "P_left", "P_forward_right", "P_forward_left"]
    forbidden = {p.name: p.forbidden_actions for p in props}
    assert forbidden["P_forward"] == (0,) and forbidden["P_forward_left"] == (1,)
    assert forbidden["P_forward_right"] == (2,) and forbidden["P_left"] == (3,) and forbidden["P_right"] == (4,)
    assert all(forbidden[n] == (5,) for n in names if n.startswith("P_back"))
    close = {"P_forward": [10], "P_left": [15], "P_right": [5], "P_forward_left": [13], "P_forward_right": [7],
             "P_back": [0, 20], "P_back_left": [17], "P_back_right": [3]}
    for p in props:
        lower, upper = np.array(p.lower), np.array(p.upper)
        assert lower[21] == 0.0 and upper[21] == 1.0 and lower[22] == -1.0 and upper[22] == 1.0
        assert p.source == "hardcoded" and p.description and p.decision == "argmax"
        near = set(np.flatnonzero(upper[:21] <= 0.05))
        assert near == set(close[p.name]), p.name
        side = set(np.flatnonzero((lower[:21] == 0.03) & (upper[:21] == 0.08)))
        assert side == {(i + d) % 21 for i in close[p.name] for d in (-1, 1)} - near, p.name
        assert np.all(lower[:21][(upper[:21] == 1.0)] == 0.95)


def test_contact_set_frees_exactly_the_far_rays_of_the_prior_work_set():
    hard, contact = load_properties(PRIOR_WORK), load_properties(HARDCODED.with_name("contact.json"))
    assert [p.name for p in hard] == [p.name for p in contact]
    for h, c in zip(hard, contact):
        assert h.forbidden_actions == c.forbidden_actions
        for i, (hl, hu, cl, cu) in enumerate(zip(h.lower, h.upper, c.lower, c.upper)):
            far = i < 21 and (hl, hu) == (0.95, 1.0)
            assert (cl, cu) == ((0.0, 1.0) if far else (hl, hu))


def _region(*clauses) -> OutputRegion:
    return OutputRegion(tuple(tuple(LinearConstraint(tuple(c), k) for c, k in clause) for clause in clauses))


def _unsafe_doc(unsafe, **changes):
    return _doc(forbidden_actions=..., unsafe=unsafe, **changes)


def test_region_matrices_and_holds():
    # (y0 - y1 >= 0 and y2 >= 2) or (-y0 + 1 >= 0): ties hold
    region = _region([((1, -1, 0), 0.0), ((0, 0, 1), -2.0)], [((-1, 0, 0), 1.0)])
    spec, offset, clause = region.matrices()
    assert region.num_outputs == 3
    assert spec.tolist() == [[1, -1, 0], [0, 0, 1], [-1, 0, 0]] and offset.tolist() == [0, -2, 1]
    assert spec.dtype == offset.dtype == np.float64 and clause.dtype == np.int64 and clause.tolist() == [0, 0, 1]
    y = np.array([[3.0, 3.0, 2.0], [3.0, 4.0, 5.0], [1.0, 5.0, 0.0], [2.0, 1.0, 1.9]])
    assert region.holds(y).tolist() == [True, False, True, False]
    with pytest.raises(ValueError, match="shape \\(N, 3\\)"):
        region.holds(y[:, :2])


def test_empty_clause_always_holds():
    region = _region([((1.0, 0.0), -5.0)], [])
    assert region.holds(np.array([[0.0, 0.0], [9.0, 0.0]])).tolist() == [True, True]
    assert not _region([((1.0, 0.0), -5.0)]).holds(np.array([[0.0, 0.0]]))[0]


@pytest.mark.parametrize("clauses, message", [
    ((), "at least one clause"),
    (((),), "every clause is empty"),
    (((LinearConstraint((1.0,)), LinearConstraint((1.0, 2.0))),), "different numbers of coefficients \\[1, 2\\]"),
    (((1.0,),), "clause 0 must hold only LinearConstraint"),
])
def test_region_validation(clauses, message):
    with pytest.raises(PropertyError, match=message):
        OutputRegion(clauses)


@pytest.mark.parametrize("coefficients, constant, message", [
    ((), 0.0, "one number per output"),
    ((1.0, float("nan")), 0.0, "'coefficients'\\[1\\] is not finite"),
    ((1.0,), float("inf"), "'constant'\\[0\\] is not finite"),
    ((True,), 0.0, "'coefficients'\\[0\\] is not a number"),
])
def test_constraint_validation(coefficients, constant, message):
    with pytest.raises(PropertyError, match=message):
        LinearConstraint(coefficients, constant)


def test_forbidden_actions_region_is_the_decision_rule():
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.normal(size=(300, 4)), rng.integers(0, 2, size=(300, 4)).astype(float)])
    for forbidden in [(0,), (1, 3), (2, 0, 1)]:
        for decision in ("argmax", "argmin"):
            z = -y if decision == "argmin" else y
            allowed = [j for j in range(4) if j not in forbidden]
            expected = z[:, list(forbidden)].max(1) >= z[:, allowed].max(1)
            region = Property("p", (0.0,), (1.0,), forbidden, decision).region(4)
            assert len(region.clauses) == len(forbidden) and all(len(c) == len(allowed) for c in region.clauses)
            assert region.holds(y).tolist() == expected.tolist(), (forbidden, decision)


def test_every_action_forbidden_region_always_holds():
    region = Property("p", (0.0,), (1.0,), (1, 0, 2)).region(3)
    assert region == OutputRegion(((LinearConstraint((0.0, 0.0, 0.0)),),))
    assert region.holds(np.random.default_rng(1).normal(size=(50, 3))).all()
    with pytest.raises(PropertyError, match="property 'p': 'forbidden_actions' \\[2\\] out of range for 2"):
        Property("p", (0.0,), (1.0,), (2,)).region(2)


def test_general_property_fields():
    region = _region([((1.0, 0.0, 0.0), -3.5)])
    p = Property("g", (0.0, 0.0), (1.0, 1.0), unsafe=region)
    assert p.forbidden_actions == () and p.region(3) is region
    with pytest.raises(PropertyError, match="property 'g': 'unsafe' is over 3 outputs, not 4"):
        p.region(4)
    with pytest.raises(PropertyError, match="exactly one of 'forbidden_actions' and 'unsafe'"):
        Property("g", (0.0,), (1.0,), (0,), unsafe=region)
    with pytest.raises(PropertyError, match="'decision' applies to 'forbidden_actions' only"):
        Property("g", (0.0,), (1.0,), decision="argmin", unsafe=region)
    with pytest.raises(PropertyError, match="'unsafe' must be an OutputRegion"):
        Property("g", (0.0,), (1.0,), unsafe={"any": []})
    with pytest.raises(PropertyError, match="non-empty list of action indices \\(or give 'unsafe'\\)"):
        Property("g", (0.0,), (1.0,))
    with pytest.raises(PropertyError, match="property 'g': 'unsafe' constraints have 3 coefficients, but num_actions"):
        PropertySet(2, 2, (p,))


def test_general_property_json_round_trip_and_mask(tmp_path):
    unsafe = {"any": [{"all": [{"coefficients": [1, -1, 0], "constant": 0.0},
                               {"coefficients": [0, 0, 1]}]}, {"all": []}]}
    props = property_set_from_dict(_unsafe_doc(unsafe))
    (p,) = props
    assert p.unsafe == _region([((1, -1, 0), 0.0), ((0, 0, 1), 0.0)], [])
    assert props.general and props.decisions().tolist() == [False]
    with pytest.raises(PropertyError, match="property 'P': has a general 'unsafe' region, not forbidden actions"):
        props.forbidden_mask()
    written = props.to_dict()["properties"][0]
    assert "forbidden_actions" not in written and "decision" not in written
    assert written["unsafe"]["any"][0]["all"][1] == {"coefficients": [0.0, 0.0, 1.0], "constant": 0.0}
    save_properties(props, tmp_path / "g.json")
    assert load_properties(tmp_path / "g.json") == props == load_property_file(tmp_path / "g.json")
    assert not property_set_from_dict(_doc()).general
    with pytest.raises(PropertyError, match="property 'P': give exactly one of 'forbidden_actions' and 'unsafe'"):
        property_set_from_dict(_doc(forbidden_actions=...))


@pytest.mark.parametrize("unsafe, changes, message", [
    ({"any": []}, {}, "property 'P': unsafe.any must be a non-empty list of clauses"),
    ([], {}, "property 'P': unsafe must be an object"),
    ({"all": []}, {}, "property 'P': unsafe: unknown keys \\['all'\\]"),
    ({"any": [{"all": [{"coefficients": [1, 0, float("nan")]}]}]}, {},
     "property 'P': unsafe.any\\[0\\].all\\[0\\]: 'coefficients'\\[2\\] is not finite"),
    ({"any": [{"all": [{"coefficients": [1, 0, 0], "constant": "x"}]}]}, {},
     "unsafe.any\\[0\\].all\\[0\\]: 'constant'\\[0\\] is not a number"),
    ({"any": [{"all": [{"coefficient": [1, 0, 0]}]}]}, {}, "unsafe.any\\[0\\].all\\[0\\]: unknown keys"),
    ({"any": [{"all": {}}]}, {}, "unsafe.any\\[0\\].all must be a list of constraints"),
    ({"any": [{"all": []}]}, {}, "property 'P': unsafe: every clause is empty"),
    ({"any": [{"all": [{"coefficients": [1, 0]}]}]}, {}, "'unsafe' constraints have 2 coefficients, but num_actions"),
    ({"any": [{"all": [{"coefficients": [1, 0, 0]}]}]}, {"decision": "argmax"},
     "'decision' applies to 'forbidden_actions' only"),
    ({"any": [{"all": [{"coefficients": [1, 0, 0]}]}]}, {"forbidden_actions": [0]},
     "give exactly one of 'forbidden_actions' and 'unsafe'"),
])
def test_general_property_errors(unsafe, changes, message):
    doc = _unsafe_doc(unsafe)
    doc["properties"][0].update(changes)
    with pytest.raises(PropertyError, match=message):
        property_set_from_dict(doc)


def test_load_property_file_dispatches_on_suffix(tmp_path):
    path = tmp_path / "spec.VNNLIB"
    path.write_text("(declare-const X_0 Real)\n(declare-const Y_0 Real)\n(declare-const Y_1 Real)\n"
                    "(assert (>= X_0 -1))\n(assert (<= X_0 1e0))\n(assert (>= Y_1 Y_0))\n")
    props = load_property_file(path)
    assert (props.input_size, props.num_actions) == (1, 2)
    (p,) = props
    assert p.name == "spec" and p.lower == (-1.0,) and p.upper == (1.0,) and p.forbidden_actions == (1,)
    save_properties(props, tmp_path / "spec.json")
    assert load_property_file(tmp_path / "spec.json") == props
