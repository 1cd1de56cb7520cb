import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crop_verify.properties import (
    Property,
    PropertyError,
    PropertySet,
    load_properties,
    property_set_from_dict,
    save_properties,
)

HARDCODED = Path(__file__).resolve().parents[1] / "properties" / "hardcoded.json"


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


def test_hardcoded_set():
    props = load_properties(HARDCODED)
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


def test_contact_set_frees_exactly_the_far_rays_of_the_hardcoded_set():
    hard, contact = load_properties("properties/hardcoded.json"), load_properties("properties/contact.json")
    assert [p.name for p in hard] == [p.name for p in contact]
    for h, c in zip(hard, contact):
        assert h.forbidden_actions == c.forbidden_actions
        for i, (hl, hu, cl, cu) in enumerate(zip(h.lower, h.upper, c.lower, c.upper)):
            far = i < 21 and (hl, hu) == (0.95, 1.0)
            assert (cl, cu) == ((0.0, 1.0) if far else (hl, hu))
