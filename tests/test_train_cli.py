"""``crop-verify train`` and ``crop-verify evaluate``: run directory, one-line errors (exit 2), resume, outputs."""

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from crop_verify.cli import cli
from crop_verify.onnx_io import load_onnx
from crop_verify.properties import load_properties

FIXED = "crop_verify/FixedObstacles-v0"
HARDCODED = Path(__file__).resolve().parents[1] / "properties" / "hardcoded.json"
TINY = ["--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "1", "--samples", "100",
        "--hidden", "16,16"]


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.mark.slow
def test_train_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    result = run("train", "--env", FIXED, "--method", "ppo_crop", "--steps", 128, "--seed", 3, "--out", out,
                 "--quiet", *TINY)
    assert result.exit_code == 0, result.output
    assert "wrote policy.onnx" in result.output
    config = json.loads((out / "config.json").read_text())
    assert config["method"] == "ppo_crop" and config["seed"] == 3 and config["hidden"] == [16, 16]
    with (out / "metrics.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 2
    net = load_onnx(out / "policy.onnx")
    assert net.layer_sizes == (23, 16, 16, 6)
    collected = load_properties(out / "properties.json")
    assert collected.num_actions == 6
    assert collected.input_names == load_properties(HARDCODED).input_names
    assert collected.action_names[0] == "forward"
    again = run("train", "--env", FIXED, "--method", "ppo_crop", "--steps", 128, "--seed", 3, "--out", out,
                "--quiet", *TINY)
    assert again.exit_code == 0 and "already finished" in again.output


def test_train_errors_are_one_line_with_exit_2(tmp_path):
    out = tmp_path / "run"
    cases = [
        (["--env", "crop_verify/Nope-v0"], "unknown environment"),
        (["--env", FIXED, "--method", "dqn"], "'--method'"),
        (["--env", FIXED, "--gamma", "2"], "gamma must be in"),
        (["--env", FIXED, "--num-minibatches", "3"], "num_minibatches"),
        (["--env", FIXED, "--learning-rate", "abc"], "'--learning-rate'"),
        (["--env", FIXED, "--hidden", "64,x"], "comma-separated"),
    ]
    for args, message in cases:
        result = run("train", *args, "--steps", 64, "--out", out, "--quiet", *TINY[:2])
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output and len(result.output.strip().splitlines()) == 1, result.output
    assert not out.exists()  # nothing written for a bad command


@pytest.mark.slow
def test_evaluate_reports_and_writes_json(tmp_path):
    out = tmp_path / "run"
    assert run("train", "--env", FIXED, "--steps", 64, "--out", out, "--quiet", *TINY).exit_code == 0
    report = tmp_path / "eval.json"
    result = run("evaluate", out / "policy.onnx", "--env", "crop_verify/Evaluation-v0", "--episodes", 1,
                 "--samples", 100, "--json", report, "--properties", HARDCODED)
    assert result.exit_code == 0, result.output
    assert "successes" in result.output and "pinned" in result.output and "sampled" in result.output
    data = json.loads(report.read_text())
    assert data["episodes"] == 1 and "mean_violation_pct" in data and "P_forward" in data["properties_violation_pct"]
    missing = run("evaluate", tmp_path / "nope.onnx", "--env", FIXED)
    assert missing.exit_code == 2 and len(missing.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_lppo_cost_limit_defaults_per_env_and_is_settable(tmp_path):
    for limit, out in ((None, tmp_path / "a"), ("7.5", tmp_path / "b")):
        extra = [] if limit is None else ["--cost-limit", limit]
        result = run("train", "--env", FIXED, "--method", "lppo", "--steps", 64, "--out", out, "--quiet", *TINY, *extra)
        assert result.exit_code == 0, result.output
        assert json.loads((out / "config.json").read_text())["cost_limit"] == (5.0 if limit is None else 7.5)
