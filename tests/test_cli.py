import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

import crop_verify.pipeline as pipeline_module
from crop_verify.cli import cli, main
from crop_verify.network import Network, random_network
from crop_verify.onnx_io import export_onnx
from crop_verify.properties import Property, PropertySet, load_properties, save_properties
from crop_verify.results import validate_results
from crop_verify.verify import VerificationResult

FAST = ["--time-limit", "5", "--samples", "2000"]
HARDCODED = Path(__file__).resolve().parents[1] / "properties" / "hardcoded.json"


def _half_network() -> Network:
    """y0 = x0, y1 = 0.5, y2 = -1: action 0 is decided exactly where x0 >= 0.5 (50 % of the unit square)."""
    return Network((np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),), (np.array([0.0, 0.5, -1.0]),))


@pytest.fixture
def files(tmp_path):
    model = tmp_path / "policy.onnx"
    export_onnx(_half_network().to_torch(torch.float32), model, 2)
    props = tmp_path / "props.json"
    save_properties(PropertySet(2, 3, (Property("P_half", (0.0, 0.0), (1.0, 1.0), (0,)),
                                       Property("P_never", (0.0, 0.0), (1.0, 1.0), (2,)))), props)
    return tmp_path, str(model), str(props)


def _run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_shorthand_prints_a_table(files):
    _, model, props = files
    result = _run(model, props, *FAST)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].split()[:3] == ["property", "lower", "%"]
    assert lines[2].startswith("P_half") and lines[3].startswith("P_never")
    explicit = _run("verify", model, props, *FAST).stdout.splitlines()
    assert [line.split()[:-1] for line in explicit] == [line.split()[:-1] for line in lines]


def test_json_stdout_is_the_results_document(files):
    _, model, props = files
    result = _run(model, props, *FAST, "--json", "-")
    assert result.exit_code == 0, result.output
    doc = validate_results(json.loads(result.stdout))
    half, never = doc["results"]
    assert half["violation_lower_pct"] <= 50.0 <= half["violation_upper_pct"]
    assert abs(half["sampled_violation_pct"] - 50.0) < 4.0 and half["samples"] == 2000
    assert never["violation_upper_pct"] == 0.0 and never["sampled_violation_pct"] == 0.0
    assert doc["properties_file"] == props and len(doc["model_sha256"]) == 64


@pytest.mark.parametrize("fmt, marker", [("table", "P_half"), ("markdown", "| P_half |"),
                                         ("latex", "P\\_half &"), ("csv", "P_half,0,argmax,")])
def test_every_format(files, fmt, marker):
    _, model, props = files
    result = _run(model, props, *FAST, "--format", fmt, "--bounds", "ibp")
    assert result.exit_code == 0, result.output
    assert marker in result.stdout


def test_json_and_witness_files(files):
    tmp, model, props = files
    result = _run(model, props, *FAST, "--json", tmp / "r.json", "--witnesses", tmp / "w.json")
    assert result.exit_code == 0, result.output
    assert "P_half" in result.stdout
    validate_results(json.loads((tmp / "r.json").read_text()))
    witnesses = json.loads((tmp / "w.json").read_text())
    half = witnesses["witnesses"][0]
    assert witnesses["format"] == "crop-verify/witnesses" and 0 < len(half["counterexamples"]) <= 100
    assert all(x0 >= 0.5 for x0, _ in half["counterexamples"])
    assert witnesses["witnesses"][1]["counterexamples"] == []


def _assert_bad(result, message):
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("crop-verify: error:"), result.stderr
    assert message in lines[0]


def test_missing_files(files):
    tmp, model, props = files
    _assert_bad(_run(tmp / "none.onnx", props), "no such file")
    _assert_bad(_run(model, tmp / "none.json"), "no such file")


def test_swapped_arguments_and_binary_property_files_are_one_line(files):
    tmp, model, props = files
    _assert_bad(_run("hardcoded", model), f"the arguments are swapped: {model} is the ONNX model and hardcoded the "
                                         f"properties; the model comes first: crop-verify {model} hardcoded")
    _assert_bad(_run(props, model), "the arguments are swapped")
    _assert_bad(_run(model, model), f"{model}: an ONNX model, not a property file")
    (tmp / "bin.vnnlib").write_bytes(bytes(range(256)))
    _assert_bad(_run(model, tmp / "bin.vnnlib"), "bin.vnnlib: a binary file, not a property file")
    _assert_bad(_run(props, "hardcoded"), "props.json: a text file, not an ONNX model")
    _assert_bad(_run("vnncomp", "run", props, model, "--timeout", "1"),
                f"the model comes first: crop-verify vnncomp run {model} {props}")
    for args in (("properties", "show", model), ("evaluate", model, "--env", "crop_verify/Evaluation-v1",
                                                 "--properties", model)):
        _assert_bad(_run(*args), "an ONNX model, not a property file")


def test_misspelt_commands_and_env_ids_get_a_suggestion(files):
    _, model, _ = files
    _assert_bad(_run("verfy", model, "hardcoded"), "No such command 'verfy'. Did you mean 'verify'?")
    _assert_bad(_run("properties", "shwo"), "Did you mean 'show'?")
    typo = "did you mean 'crop_verify/FixedObstacles-v1'? (the navigation envs: crop_verify/FixedObstacles-v0, "
    _assert_bad(_run("train", "--env", "crop_verify/FixedObstacle-v1", "--out", "x"), typo)
    _assert_bad(_run("evaluate", model, "--env", "crop_verify/FixedObstacle-v1"), typo)


def test_malformed_and_invalid_properties(files):
    tmp, model, _ = files
    (tmp / "bad.json").write_text('{"format": ')
    _assert_bad(_run(model, tmp / "bad.json"), "malformed JSON")
    doc = {"format": "crop-verify/properties", "version": 1, "input_size": 2, "num_actions": 3,
           "properties": [{"name": "P", "lower": [0, 2], "upper": [1, 1], "forbidden_actions": [0]}]}
    (tmp / "lh.json").write_text(json.dumps(doc))
    _assert_bad(_run(model, tmp / "lh.json"), "lower[1] = 2.0 is greater than upper[1]")


@pytest.mark.parametrize("input_size, num_actions, message", [(3, 3, "takes 2 inputs"), (2, 4, "gives 3 outputs")])
def test_model_and_properties_mismatch(files, input_size, num_actions, message):
    tmp, model, _ = files
    props = tmp / "other.json"
    save_properties(PropertySet(input_size, num_actions, (Property("P", (0.0,) * input_size, (1.0,) * input_size,
                                                                   (0,)),)), props)
    _assert_bad(_run(model, props), message)


def test_unsupported_op_and_garbage_model(files):
    tmp, _, props = files
    for op, message in (("Elu", "unsupported op Elu in node 'squash'"),):
        graph = helper.make_graph([helper.make_node(op, ["x"], ["t"], name="squash"),
                                   helper.make_node("MatMul", ["t", "W"], ["y"])], "g",
                                  [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2])],
                                  [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])],
                                  [numpy_helper.from_array(np.ones((2, 3), np.float32), "W")])
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(tmp / f"{op}.onnx"))
        _assert_bad(_run(tmp / f"{op}.onnx", props), message)
    (tmp / "junk.onnx").write_bytes(b"\x00\x01junk")
    _assert_bad(_run(tmp / "junk.onnx", props), "not a readable ONNX model")


@pytest.mark.parametrize("option", [["--bounds", "lp"], ["--time-limit", "0"], ["--time-limit", "x"],
                                    ["--samples", "0"], ["--format", "html"], ["--tolerance", "-1"],
                                    ["--no-such-option"]])
def test_bad_option_values(files, option):
    _, model, props = files
    _assert_bad(_run(model, props, *option), "")


def test_no_arguments_and_help(files):
    _assert_bad(_run(), "missing MODEL and PROPS")
    result = _run("--help")
    assert result.exit_code == 0 and "verify" in result.stdout
    assert _run("verify", "--help").exit_code == 0


@pytest.mark.slow
def test_python_dash_m_version():
    out = subprocess.run([sys.executable, "-m", "crop_verify", "--version"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "crop-verify" in out.stdout


def test_interrupted_run_still_reports_and_exits_130(files, monkeypatch):
    _, model, props = files

    def interrupted(net, props, options, progress=None, total_time=None, on_result=None):
        return [VerificationResult(p.name, 0.0, 100.0, "bounded", "interrupt", 0, 0.0, options.bounds) for p in props]

    monkeypatch.setattr(pipeline_module, "verify_properties", interrupted)
    result = _run(model, props, *FAST, "--json", "-")
    assert result.exit_code == 130
    rows = validate_results(json.loads(result.stdout))["results"]
    assert [(r["violation_upper_pct"], r["stop"]) for r in rows] == [(100.0, "interrupt")] * 2


@pytest.mark.parametrize("error", [ValueError, RuntimeError])
def test_an_internal_error_shows_its_traceback_not_a_bad_input_line(files, monkeypatch, error):
    _, model, props = files

    def broken(*args, **kwargs):
        raise error("internal bug")

    monkeypatch.setattr(pipeline_module, "verify_properties", broken)
    result = _run(model, props, *FAST)
    assert isinstance(result.exception, error) and result.exit_code == 1
    assert "crop-verify: error:" not in result.output
    with pytest.raises(error, match="internal bug"):  # out of main, so Python prints the traceback
        main([model, props, *FAST])


@pytest.mark.slow
def test_hardcoded_properties_on_a_navigation_sized_policy(tmp_path):
    model = tmp_path / "nav.onnx"
    export_onnx(random_network([23, 32, 32, 6], seed=1).to_torch(torch.float32), model, 23)
    result = _run(model, HARDCODED, "--time-limit", "0.2", "--samples", "500", "--format", "csv")
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(io.StringIO(result.stdout)))
    assert [r["name"] for r in rows][:5] == ["P_forward", "P_right", "P_left", "P_forward_right", "P_forward_left"]
    for r in rows:
        assert 0.0 <= float(r["violation_lower_pct"]) <= float(r["violation_upper_pct"]) <= 100.0


@pytest.mark.slow
def test_total_time_and_incremental_json_on_a_collected_set(tmp_path):
    """A set of many small boxes: bounded together first, the whole set within --total-time, and the --json file
    written as properties finish (a killed run keeps them)."""
    model = Path(__file__).resolve().parents[1] / "models" / "ppo_crop_dynamic.onnx"
    out = tmp_path / "r.json"
    result = _run(model, "crop_dynamic", "--total-time", "6", "--time-limit", "2", "--samples", "500", "--json", out)
    assert result.exit_code == 0, result.output
    rows = validate_results(json.loads(out.read_text()))["results"]
    shipped = len(load_properties("crop_dynamic"))
    assert shipped >= 10 and len(rows) == shipped  # every property, within the total time
    exact = sum(r["status"] == "exact" for r in rows)
    assert exact >= 0.8 * shipped and result.stderr.count("% exact (decided") == exact
