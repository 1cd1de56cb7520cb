"""VNN-COMP answers: known small instances, confirmed witnesses, batches with a reference, resume, ACAS Xu."""

import csv
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner

from crop_verify import vnncomp
from crop_verify.cli import cli
from crop_verify.network import Network
from crop_verify.onnx_io import network_to_onnx, onnx_runner
from crop_verify.vnnlib import read_vnnlib

ACAS = Path(__file__).resolve().parents[2] / "shared" / "benchmarks" / "acasxu"
HEADER = "(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const Y_0 Real)\n(declare-const Y_1 Real)\n"


def _instance(tmp_path: Path, x0_upper: float, name: str) -> tuple[Path, Path]:
    """y0 = x0 + x1, y1 = 0.5 on x in [0, x0_upper] x [0, 0.1]; unsafe: y0 >= 0.75."""
    net = Network((np.array([[1.0, 1.0], [0.0, 0.0]]), np.eye(2)), (np.zeros(2), np.array([0.0, 0.5])))
    model = tmp_path / f"{name}.onnx"
    onnx.save(network_to_onnx(net), model)
    spec = tmp_path / f"{name}.vnnlib"
    spec.write_text(HEADER + f"(assert (>= X_0 0.0))\n(assert (<= X_0 {x0_upper}))\n(assert (>= X_1 0.0))\n"
                    "(assert (<= X_1 0.1))\n(assert (>= Y_0 0.75))\n")
    return model, spec


def test_sat_with_a_witness_that_onnxruntime_confirms(tmp_path):
    model, spec = _instance(tmp_path, 1.0, "sat")
    answer = vnncomp.solve(model, spec, timeout=10)
    assert answer.result == "sat"
    prop = read_vnnlib(spec).properties[0]
    assert np.all(answer.x >= prop.lower) and np.all(answer.x <= prop.upper)
    assert np.all(answer.x.astype(np.float32).astype(np.float64) == answer.x)  # what a float32 model is fed
    y = onnx_runner(model)(answer.x[None])[0]
    assert np.allclose(y, answer.y) and y[0] >= 0.75
    lines = answer.text().splitlines()
    assert lines[0] == "sat" and lines[1].startswith("((X_0 ") and lines[-1].endswith("))")


def test_unsat_only_when_the_violation_is_certified_zero(tmp_path):
    model, spec = _instance(tmp_path, 0.6, "unsat")  # x0 + x1 <= 0.7 < 0.75 everywhere
    answer = vnncomp.solve(model, spec, timeout=10)
    assert answer.result == "unsat" and answer.text() == "unsat\n"
    model, spec = _instance(tmp_path, 0.65, "tie")  # reaches 0.75 only at the corner (0.65, 0.1): a tie is unsafe
    assert vnncomp.solve(model, spec, timeout=3).result != "unsat"


def test_cli_run_prints_the_answer_first_and_writes_the_result_file(tmp_path):
    model, spec = _instance(tmp_path, 1.0, "sat")
    result = tmp_path / "out.txt"
    out = CliRunner().invoke(cli, ["vnncomp", "run", str(model), str(spec), "--timeout", "10", "--result",
                                   str(result)])
    assert out.exit_code == 0
    assert out.stdout.splitlines()[0] == "sat" and result.read_text().startswith("sat\n((X_0 ")


def test_cli_run_rejects_a_spec_outside_the_subset_with_one_line(tmp_path):
    model, spec = _instance(tmp_path, 1.0, "bad")
    spec.write_text(HEADER + "(assert (>= X_0 0.0))\n(assert (<= X_0 1.0))\n(assert (>= X_1 0.0))\n"
                    "(assert (<= X_1 1.0))\n(assert (>= (* 2 Y_0) 1.0))\n")
    out = CliRunner().invoke(cli, ["vnncomp", "run", str(model), str(spec), "--timeout", "5"])
    assert out.exit_code == 2 and len(out.stderr.strip().splitlines()) == 1 and "*" in out.stderr


def test_batch_counts_wrong_answers_and_resumes(tmp_path, monkeypatch):
    for name, upper in (("a", 1.0), ("b", 0.6)):
        _instance(tmp_path, upper, name)
    (tmp_path / "list.csv").write_text("a.onnx,a.vnnlib,10\nb.onnx,b.vnnlib,10\n")
    (tmp_path / "ref.csv").write_text("onnx,vnnlib,answer,tool_s\na.onnx,a.vnnlib,sat,1.5\nb.onnx,b.vnnlib,sat,2.5\n")
    reference = vnncomp.read_reference(tmp_path / "ref.csv")
    out = tmp_path / "results.csv"
    rows = vnncomp.run_batch(vnncomp.read_instances(tmp_path / "list.csv"), out, reference)
    assert [r["result"] for r in rows] == ["sat", "unsat"] and [r["wrong"] for r in rows] == ["", "yes"]
    text = vnncomp.summary(rows, reference)
    assert "solved 2 (sat 1, unsat 1), timeout 0, wrong 1" in text and "reference tool: 4.0 s" in text
    monkeypatch.setattr(vnncomp, "solve", lambda *a, **k: pytest.fail("a finished instance was solved again"))
    again = vnncomp.run_batch(vnncomp.read_instances(tmp_path / "list.csv"), out, reference)
    assert again == rows and list(csv.DictReader(out.open()))[1]["result"] == "unsat"


def test_instance_lists_are_checked(tmp_path):
    (tmp_path / "list.csv").write_text("missing.onnx,x.vnnlib,10\n")
    with pytest.raises(vnncomp.InstanceError, match="no such file"):
        vnncomp.read_instances(tmp_path / "list.csv")
    _instance(tmp_path, 1.0, "a")
    (tmp_path / "list.csv").write_text("a.onnx,a.vnnlib,-1\n")
    with pytest.raises(vnncomp.InstanceError, match="positive"):
        vnncomp.read_instances(tmp_path / "list.csv")


@pytest.mark.slow
@pytest.mark.skipif(not ACAS.is_dir(), reason="needs ../shared/benchmarks/acasxu")
@pytest.mark.parametrize("network, prop, expected", [("1_7", 3, "sat"), ("2_1", 3, "unsat"), ("1_1", 2, "unsat"),
                                                     ("2_2", 2, "sat")])
def test_acasxu_instances_match_the_published_answers(network, prop, expected):
    answer = vnncomp.solve(ACAS / f"ACASXU_run2a_{network}_batch_2000.onnx", ACAS / f"prop_{prop}.vnnlib", 60)
    assert answer.result == expected


def test_counterexample_search_finds_a_rare_region_and_nothing_where_there_is_none():
    from crop_verify.falsify import SearchOptions, find_counterexamples
    from crop_verify.properties import LinearConstraint, OutputRegion, Property

    net = Network((np.array([[1.0, 1.0, 1.0]]), np.array([[1.0]])), (np.zeros(1), np.zeros(1)))
    rare = OutputRegion(((LinearConstraint((1.0,), -2.97),),))  # x0 + x1 + x2 >= 2.97: 4.5e-6 of the cube
    prop = Property("rare", (0.0,) * 3, (1.0,) * 3, unsafe=rare)
    found = find_counterexamples(net, prop, SearchOptions(samples=1000, steps=100, starts=8, lr=0.01))
    assert len(found) and np.all(found.sum(1) >= 2.97) and np.all((found >= 0) & (found <= 1))
    none = Property("none", (0.0,) * 3, (1.0,) * 3, unsafe=OutputRegion(((LinearConstraint((1.0,), -3.5),),)))
    assert len(find_counterexamples(net, none, SearchOptions(samples=1000, steps=20, starts=8))) == 0


@pytest.mark.parametrize("backend", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_batch_on_a_backend_keeps_the_list_order(tmp_path, backend):
    if backend == "ray":
        pytest.importorskip("ray")
    for name, upper in (("a", 1.0), ("b", 0.6), ("c", 1.0)):
        _instance(tmp_path, upper, name)
    (tmp_path / "list.csv").write_text("a.onnx,a.vnnlib,10\nb.onnx,b.vnnlib,10\nc.onnx,c.vnnlib,10\n")
    out = tmp_path / "results.csv"
    out_cli = CliRunner().invoke(cli, ["vnncomp", "batch", str(tmp_path / "list.csv"), "--out", str(out),
                                       "--jobs", "2", "--backend", backend])
    assert out_cli.exit_code == 0, out_cli.output
    rows = list(csv.DictReader(out.open()))
    assert [(r["onnx"], r["result"]) for r in rows] == [("a.onnx", "sat"), ("b.onnx", "unsat"), ("c.onnx", "sat")]
    assert "solved 3 (sat 2, unsat 1)" in out_cli.stdout
