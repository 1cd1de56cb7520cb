import csv
import hashlib
import io
import json

import numpy as np
import pytest
from conftest import make_result

from crop_verify.estimate import Estimate
from crop_verify.properties import Property, PropertySet
from crop_verify.results import (
    CSV_COLUMNS,
    ROW_KEYS,
    ResultsError,
    free_inputs,
    latex_escape,
    load_results,
    render,
    results_document,
    save_results,
    validate_results,
    wide_notes,
    witnesses_document,
)

PROPS = PropertySet(2, 3, (Property("P_forward", (0.0, 0.0), (1.0, 1.0), (0,)),
                           Property("P_back|x", (0.0, 0.0), (0.5, 1.0), (1, 2), decision="argmin")))


@pytest.fixture
def doc(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"model bytes")
    verified = [make_result("P_forward", 0.123456789, 0.5), make_result("P_back|x", 0.0, 0.0, "exact", "decided", 1)]
    estimates = [Estimate(30, 10_000, 0.3, (0.21, 0.43)), Estimate(0, 10_000, 0.0, (0.0, 0.038))]
    return results_document(model, "props.json", PROPS, verified, estimates)


def test_documents_before_the_optional_keys_still_load(doc):
    old = {k: v for k, v in doc.items() if k != "semantics"}
    old["results"] = [{k: v for k, v in row.items() if k != "undecided_unstable_relus"} for row in doc["results"]]
    assert validate_results(old)["results"][0]["name"] == "P_forward"
    with pytest.raises(ResultsError, match="semantics"):
        validate_results({**doc, "semantics": "float16"})


def test_document_shape(doc):
    assert list(doc) == ["format", "version", "model", "model_sha256", "properties_file", "semantics", "results"]
    assert doc["format"] == "crop-verify/results" and doc["version"] == 1 and doc["semantics"] == "float32"
    first, second = doc["results"]
    assert tuple(first) == (*ROW_KEYS, "undecided_unstable_relus") and first["undecided_unstable_relus"] is None
    assert first["violation_pct"] == pytest.approx((0.123456789 + 0.5) / 2)
    assert first["sampled_ci95_pct"] == [0.21, 0.43] and first["samples"] == 10_000
    assert second["forbidden_actions"] == [1, 2] and second["decision"] == "argmin" and second["status"] == "exact"
    json.dumps(doc)


def test_sha256_is_of_the_model_file(doc):
    assert doc["model_sha256"] == hashlib.sha256(b"model bytes").hexdigest()


def test_save_and_load_roundtrip(doc, tmp_path):
    path = tmp_path / "out" / "verification.json"
    save_results(doc, path)
    assert load_results(path) == doc


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(format="x"), "'format'"),
    (lambda d: d.update(version=2), "'version'"),
    (lambda d: d.update(extra=1), "unknown keys \\['extra'\\]"),
    (lambda d: d.update(model_sha256="abc"), "model_sha256"),
    (lambda d: d["results"][0].pop("stop"), "missing keys \\['stop'\\]"),
    (lambda d: d["results"][0].update(status="maybe"), "'status'"),
    (lambda d: d["results"][0].update(violation_upper_pct=0.0), "'violation_upper_pct'"),
    (lambda d: d["results"][0].update(violation_pct=0.4), "midpoint"),
    (lambda d: d["results"][0].update(violation_lower_pct=float("nan")), "'violation_lower_pct'"),
    (lambda d: d["results"][0].update(sampled_ci95_pct=[0.5, 0.6]), "sampled_ci95_pct"),
    (lambda d: d["results"][0].update(samples=0), "'samples'"),
    (lambda d: d["results"][0].update(bounds="lp"), "'bounds'"),
    (lambda d: d["results"][1].update(name="P_forward"), "repeated names"),
])
def test_validation_rejects(doc, change, message):
    bad = json.loads(json.dumps(doc))
    change(bad)
    with pytest.raises(ResultsError, match=message):
        validate_results(bad)


def test_load_errors_name_the_file(tmp_path):
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ResultsError, match="bad.json: malformed JSON"):
        load_results(tmp_path / "bad.json")
    with pytest.raises(ResultsError, match="no such file"):
        load_results(tmp_path / "none.json")


def test_mismatched_inputs_are_refused(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"")
    with pytest.raises(ValueError, match="2 properties, 1 verification"):
        results_document(model, "p", PROPS, [make_result("P_forward", 0, 0)], [])


def test_table_rounds_outward_and_aligns(doc):
    text = render(doc, "table")
    lines = text.splitlines()
    assert len(lines) == 4 and len({len(line) for line in lines[:2]}) == 1
    assert "0.1234" in lines[2] and "0.5000" in lines[2] and "bounded (time)" in lines[2]
    assert "[0.21, 0.43]" in lines[2] and "exact" in lines[3]


def test_markdown_latex_csv(doc):
    md = render(doc, "markdown").splitlines()
    assert md[0].startswith("| property |") and md[1].startswith("|---|") and "P_back\\|x" in md[3]
    tex = render(doc, "latex")
    assert "\\toprule" in tex and "\\midrule" in tex and "\\bottomrule" in tex and "P\\_forward" in tex
    rows = list(csv.reader(io.StringIO(render(doc, "csv"))))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 3
    assert float(rows[1][3]) == 0.123456789 and rows[2][1] == "1 2"
    with pytest.raises(ValueError, match="unknown format"):
        render(doc, "html")


def test_latex_escape():
    assert latex_escape("a_b & 50% {x}") == "a\\_b \\& 50\\% \\{x\\}"


def test_witnesses_document():
    boxes = np.array([[[0.0, 0.0], [0.5, 0.25]]])
    doc = witnesses_document("m.onnx", "p.json", PROPS, [boxes, None], [np.array([[0.1, 0.2]]), np.zeros((0, 2))])
    assert doc["format"] == "crop-verify/witnesses"
    first, second = doc["witnesses"]
    assert first["violating_boxes"] == [{"lower": [0.0, 0.0], "upper": [0.5, 0.25]}]
    assert first["counterexamples"] == [[0.1, 0.2]] and second["violating_boxes"] is None
    json.dumps(doc)


def test_an_exact_result_never_reads_like_an_interval_of_one_digit_nor_like_zero_when_it_is_not():
    from crop_verify.results import _cells

    row = {"name": "p", "status": "exact", "stop": "decided", "violation_lower_pct": 0.00001,
           "violation_upper_pct": 0.00002, "sampled_ci95_pct": [0.0, 0.1], "sampled_violation_pct": 0.0,
           "boxes": 3, "seconds": 0.1}
    assert _cells(row)[1:3] == ["0.000015", "0.000015"]  # a certified nonzero violation, not a proof of 0
    bounded = {**row, "status": "bounded", "stop": "time"}
    assert _cells(bounded)[1:4] == ["0.0000", "0.0001", "bounded (time)"]
    for low, high, shown in ((0.0, 0.0, "0.0000"), (100.0, 100.0, "100.0000"), (12.5, 12.50004, "12.5000"),
                             (99.99998, 99.99999, "99.999985")):
        assert _cells({**row, "violation_lower_pct": low, "violation_upper_pct": high})[1:3] == [shown, shown]


def test_a_wide_interval_gets_one_line_saying_why_with_the_sampled_estimate(tmp_path):
    props = PropertySet(3, 3, (Property("P_wide", (0.0, 0.0, 0.0), (1.0, 1.0, 0.1), (0,)),
                               Property("P_narrow", (0.0, 0.0, 0.9), (1.0, 0.2, 1.0), (0,)),
                               Property("P_done", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (1,))))
    assert free_inputs(props) == [2, 1, 3]  # P_narrow's 0.2 of a [0, 1] span is not free
    model = tmp_path / "m.onnx"
    model.write_bytes(b"model bytes")
    verified = [make_result("P_wide", 0.0224, 100.0, seconds=5.07), make_result("P_narrow", 2.0, 2.5),
                make_result("P_done", 0.0, 0.0, "exact", "decided", 1)]
    estimates = [Estimate(5745, 10_000, 57.45, (56.47, 58.42)), Estimate(2, 10_000, 0.02, (0.0, 0.07)),
                 Estimate(0, 10_000, 0.0, (0.0, 0.038))]
    doc = results_document(model, "props.json", props, verified, estimates)
    assert wide_notes(doc, props) == (
        "P_wide: still wide after 5.07 s (time limit; 2 of 3 inputs free, where input splitting narrows the interval "
        "slowly); sampled 57.45 % [56.47, 58.42]\n")
    narrow = {**doc, "results": [{**doc["results"][1], "violation_upper_pct": 90.0}]}
    assert "(time limit; 1 of 3 inputs free); sampled" in wide_notes(narrow, props)  # few free: only time was short
    stopped = {**doc, "results": [{**doc["results"][0], "stop": "exhausted"}]}
    assert wide_notes(stopped, props).startswith("P_wide: still wide after 5.07 s (nothing left to split: near-ties")
