"""Run directories that cannot be corrupted: the lock, weights-only checkpoints, corrupt and truncated files."""

import csv
import os
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from crop_verify.cli import cli
from crop_verify.io import locked_dir
from crop_verify.rl.checkpoint import decode_state, encode_state, read_checkpoint

FIXED = "crop_verify/FixedObstacles-v0"
TRAIN = ["train", "--env", FIXED, "--method", "ppo_crop", "--steps", "192", "--quiet", "--checkpoint-every", "1",
         "--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "1", "--samples", "100",
         "--hidden", "16,16"]


def run(out, *extra):
    return CliRunner().invoke(cli, [*TRAIN, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("trained") / "run"
    result = run(out)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture
def killed(finished, tmp_path):
    """A copy of a 3-update run as if killed after its last checkpoint (no ``done``)."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    (out / "done").unlink()
    return out


def _one_line_error(result, *parts):
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("crop-verify: error:"), result.output
    for part in parts:
        assert part in lines[0], lines[0]


def _updates(out):
    with (out / "metrics.csv").open() as f:
        return [r["update"] for r in csv.DictReader(f)]


@pytest.mark.slow
def test_resume_reads_the_weights_only_checkpoint_and_removes_stale_temporaries(killed):
    state = torch.load(killed / "checkpoint.pt", weights_only=True)  # plain tensors and JSON-able values only
    assert state["update"] == 3
    stale = killed / ".checkpoint.pt.k2j4.tmp"
    stale.write_bytes(b"half a checkpoint")
    result = run(killed, "--resume")
    assert result.exit_code == 0, result.output
    assert _updates(killed) == ["1", "2", "3"] and not stale.exists()


@pytest.mark.slow
def test_a_crafted_checkpoint_cannot_run_code(killed, tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    torch.save({"update": 3, "payload": Exploit()}, killed / "checkpoint.pt")
    _one_line_error(run(killed, "--resume"), "checkpoint.pt: not a readable checkpoint", "delete it")
    assert not marker.exists()


@pytest.mark.slow
@pytest.mark.parametrize("content", [b"", b"\x00garbage\xff" * 10, b"PK\x03\x04truncated zip"])
def test_a_corrupt_or_empty_checkpoint_is_one_line_not_an_interrupt(killed, content):
    (killed / "checkpoint.pt").write_bytes(content)
    _one_line_error(run(killed, "--resume"), f"{killed / 'checkpoint.pt'}: not a readable checkpoint",
                    "delete it and metrics.csv to train this run again from update 0")


@pytest.mark.slow
def test_a_foreign_checkpoint_is_refused(killed):
    torch.save({"weights": torch.zeros(3)}, killed / "checkpoint.pt")
    _one_line_error(run(killed, "--resume"), "not a checkpoint of this trainer")


@pytest.mark.slow
def test_a_checkpoint_that_does_not_fit_the_run_is_refused(killed):
    state = read_checkpoint(killed / "checkpoint.pt")
    state["agent"] = {"nonsense": torch.zeros(2)}
    torch.save(encode_state(state), killed / "checkpoint.pt")
    _one_line_error(run(killed, "--resume"), "checkpoint.pt: does not fit this run")


@pytest.mark.slow
@pytest.mark.parametrize("keep", ["header and one row", "a cut row"])
def test_a_truncated_metrics_file_is_one_line_not_a_complete_run(killed, keep):
    lines = (killed / "metrics.csv").read_text().splitlines()
    kept = lines[:2] if keep == "header and one row" else [*lines[:3], lines[3][: len(lines[3]) // 2]]
    (killed / "metrics.csv").write_text("\n".join(kept) + "\n")
    _one_line_error(run(killed, "--resume"), "metrics.csv: holds", "of the 3 updates", "truncated")
    assert not (killed / "done").exists()


@pytest.mark.slow
def test_a_corrupt_config_is_one_line(killed):
    (killed / "config.json").write_text('{"env": ')
    _one_line_error(run(killed, "--resume"), "config.json: malformed JSON")


@pytest.mark.slow
def test_a_second_trainer_on_one_run_dir_is_refused(killed):
    with locked_dir(killed, "training run"):
        _one_line_error(run(killed, "--resume"), f"{killed} is in use by another training run")
    assert _updates(killed) == ["1", "2", "3"]
    assert run(killed, "--resume").exit_code == 0  # the lock ends with its holder


def test_state_encoding_round_trips_numpy_and_refuses_objects():
    state = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": [np.int64(4), (1.5, "x")], 3: None,
             "t": torch.ones(2), "empty": np.array([])}
    back = decode_state(encode_state(state))
    assert back["a"].dtype == np.float32 and (back["a"] == state["a"]).all() and back["b"] == [4, (1.5, "x")]
    assert back[3] is None and torch.equal(back["t"], state["t"]) and back["empty"].shape == (0,)
    assert isinstance(encode_state(np.float64(2.0)), float)
    with pytest.raises(TypeError, match="cannot checkpoint a object"):
        encode_state({"x": object()})


@pytest.mark.slow
def test_two_trainers_racing_on_one_out_leave_one_clean_run(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "crop_verify", *TRAIN, "--out", str(out), "--method", "ppo", "--steps", "64000"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline = time.monotonic() + 60
        while len(_updates(out) if (out / "metrics.csv").exists() else []) < 2:
            assert time.monotonic() < deadline and first.poll() is None
            time.sleep(0.05)
        second = subprocess.run([*args, "--resume"], capture_output=True, text=True, timeout=60, env=env)
        assert first.poll() is None  # still training: the two overlapped
        assert second.returncode == 2 and second.stderr.splitlines()[-1] == (  # gymnasium may warn before it
            f"crop-verify: error: {out} is in use by another training run; wait for it to finish or stop it first")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    updates = _updates(out)
    assert updates == [str(u) for u in range(1, len(updates) + 1)]  # one writer: no row twice, none interleaved
