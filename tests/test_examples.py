import importlib.util
from pathlib import Path

import pytest

from crop_verify.properties import load_properties
from crop_verify.results import load_results

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _script(name: str = "sb3_train_verify"):
    if name.startswith("sb3"):
        pytest.importorskip("stable_baselines3")
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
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


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_sb3_crop_script_trains_collects_exports_and_verifies(tmp_path, capsys):
    assert _script("sb3_crop").main(["--steps", "1024", "--total-time", "2", "--samples", "200",
                                     "--out", str(tmp_path)]) == 0
    props = load_properties(tmp_path / "properties.json")
    rows = load_results(tmp_path / "results.json")["results"]
    assert len(props) > 0 and [r["name"] for r in rows] == [p.name for p in props]
    assert all(p.source == "crop" for p in props) and "properties from 1024 steps" in capsys.readouterr().out


def test_sb3_crop_script_refuses_an_unknown_env(tmp_path, capsys):
    assert _script("sb3_crop").main(["--env", "crop_verify/Nowhere-v0", "--out", str(tmp_path)]) == 2
    assert "unknown environment" in capsys.readouterr().err


@pytest.mark.slow
def test_crop_loop_script_trains_with_the_batched_penalty_and_saves_what_it_collected(tmp_path, capsys):
    script = _script("crop_loop")
    assert script.main(["--env", "crop_verify/FixedObstacles-v1", "--episodes", "1", "--out", str(tmp_path)]) == 0
    props = load_properties(tmp_path / "properties.json")
    assert len(props) > 0 and (tmp_path / "policy.onnx").is_file()
    assert f"({len(props)} properties)" in capsys.readouterr().out
    assert script.main(["--env", "CartPole-v1", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "reports no cost" in capsys.readouterr().err
