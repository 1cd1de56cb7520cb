import importlib.util
from pathlib import Path

import pytest

from crop_verify.results import load_results

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "sb3_train_verify.py"


def _script():
    pytest.importorskip("stable_baselines3")
    spec = importlib.util.spec_from_file_location("sb3_train_verify", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TINY = ["--steps", "64", "--time-limit", "0.2", "--samples", "200", "--episodes", "1"]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_sb3_script_trains_exports_verifies_and_evaluates(tmp_path, capsys, activation):
    assert _script().main([*TINY, "--activation", activation, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"hidden activations {activation}, {activation}" in out
    assert (tmp_path / "policy.onnx").is_file() and (tmp_path / "evaluation.json").is_file()
    rows = load_results(tmp_path / "results.json")["results"]  # certified bounds for Tanh policies too
    assert [r["name"] for r in rows][:2] == ["P_forward", "P_right"] and len(rows) == 8


def test_sb3_script_refuses_bad_input_before_training(tmp_path, capsys):
    script = _script()
    assert script.main([*TINY, "--properties", str(tmp_path / "none.json"), "--out", str(tmp_path)]) == 2
    assert "none.json" in capsys.readouterr().err
    assert not (tmp_path / "policy.onnx").exists()
    assert script.main([*TINY, "--env", "crop_verify/Nowhere-v0", "--out", str(tmp_path)]) == 2
    assert "unknown environment" in capsys.readouterr().err
