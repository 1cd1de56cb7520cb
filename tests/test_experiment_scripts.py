"""experiments/pilots.sh, which experiments/paper.sh runs after the protocol (every run made once, then skipped),
and experiments/keep.sh, which keeps finished runs in git across sessions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SWEEP = ["ppo", *(f"{m}_{c}" for c in ("0.3", "1", "3") for m in ("ppo_cost", "ppo_crop"))]


def _env(tmp_path: Path) -> dict[str, str]:
    """``crop-verify`` as the Python running the tests, with this checkout first on its path; tiny budgets."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "crop-verify").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m crop_verify "$@"\n')
    (bin_dir / "crop-verify").chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "STEPS": "64", "JOBS": "2",
            "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


@pytest.mark.slow
def test_pilots_makes_the_sweep_and_plain_ppo_once_then_skips_them(tmp_path):
    env, sweep, ppo = _env(tmp_path), tmp_path / "sweep", tmp_path / "ppo"
    script = [str(REPO / "experiments" / "pilots.sh"), str(sweep), str(ppo)]
    first = subprocess.run(script, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    for name in SWEEP:
        config = json.loads((sweep / name / "config.json").read_text())
        assert (sweep / name / "done").exists() and config["seed"] == 101
        if name != "ppo":
            method, coefficient = name.rsplit("_", 1)
            key = "cost_coef" if method == "ppo_cost" else "violation_coef"
            assert config["method"] == method and config[key] == float(coefficient)
    for env_name in ("FixedObstacles", "DynamicObstacles"):
        config = json.loads((ppo / env_name / "config.json").read_text())
        assert config["env"] == f"crop_verify/{env_name}-v1" and config["seed"] == 0
    again = subprocess.run(script, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and again.stdout.count("skip ") == len(SWEEP) + 2


@pytest.mark.slow
def test_keep_stages_finished_runs_without_checkpoint_or_full_archive(tmp_path):
    env = _env(tmp_path)
    repo = tmp_path / "repo"
    run, started = repo / "runs" / "Fixed" / "ppo_crop" / "seed0", repo / "runs" / "Fixed" / "ppo_crop" / "seed1"
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / ".gitignore").write_text("/runs/\n")
    subprocess.run([sys.executable, "-m", "crop_verify", "train", "--env", "crop_verify/FixedObstacles-v1",
                    "--method", "ppo_crop", "--steps", "64", "--out", str(run), "--quiet"], env=env, check=True,
                   timeout=300)
    started.mkdir()
    (started / "config.json").write_text("{}")  # a run not finished: left out
    (repo / "runs" / "experiment.json").write_text("{}")
    keep = subprocess.run([str(REPO / "experiments" / "keep.sh"), "runs"], cwd=repo, env=env, capture_output=True,
                          text=True, timeout=300)
    assert keep.returncode == 0, keep.stderr
    staged = set(subprocess.run(["git", "diff", "--cached", "--name-only"], cwd=repo, capture_output=True,
                                text=True, check=True).stdout.split())
    kept = "runs/Fixed/ppo_crop/seed0/"
    assert {"runs/experiment.json", kept + "done", kept + "policy.onnx", kept + "metrics.csv",
            kept + "properties_last20.json"} <= staged
    assert not {kept + "checkpoint.pt", kept + "properties.json"} & staged
    assert not any(name.startswith("runs/Fixed/ppo_crop/seed1") for name in staged)
    archive = json.loads((run / "properties_last20.json").read_text())
    assert archive["format"] == "crop-verify/properties" and archive["num_actions"] == 6
