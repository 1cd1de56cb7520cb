"""Inputs that cannot hurt (issue 21): every class of hostile input, as data (tests/hostile_probe.py's ``CASES``),
through the real ``crop-verify`` command, and the library checks behind each fix.

A refused input exits with status 2 and one line on stderr, without a traceback, and leaves every file that was
there byte-identical; an accepted one (an export of hostile text, a batch past a bad instance) passes its case's
check. The fast loop runs a few cases of every class in this process (click's runner, through the command's own
error handling) and the library tests; the slow suite runs every cheap case in this process, and a sample of every
class in a subprocess under a time cap and an address-space cap (``python tests/hostile_probe.py`` runs them all).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections import defaultdict
from pathlib import Path

import hostile_probe as hp
import numpy as np
import pytest
from click.testing import CliRunner

from crop_verify.cli import cli
from crop_verify.errors import InputError
from crop_verify.io import check_file, check_output, read_csv, read_text, single_line
from crop_verify.limits import MAX_SPEC_NUMBERS
from crop_verify.properties import Property, PropertyError, PropertySet, property_set_from_dict
from crop_verify.vnnlib import VnnlibError, parse_vnnlib, vnnlib_text

CHEAP = [c for c in hp.CASES if c.cheap]
_BY_GROUP: dict[str, list[hp.Case]] = defaultdict(list)
for _c in hp.CASES:
    _BY_GROUP[_c.group].append(_c)
FAST = [c for cases in _BY_GROUP.values() for c in [x for x in cases if x.cheap][:2]]
"""The first two cheap cases of every class."""
SAMPLED = [c for cases in _BY_GROUP.values() for c in cases[:3]]
"""The first three cases of every class, cheap or not."""


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    return hp.Fixtures(tmp_path_factory.mktemp("fixtures"))


def _in_process(case: hp.Case, fixtures: hp.Fixtures, folder: Path) -> hp.Verdict:
    """The case through ``cli`` in this process: the command's own error handling, no caps."""
    folder.mkdir(parents=True, exist_ok=True)
    args = case.make(fixtures, folder)
    before, rows = hp.snapshot(folder), hp.csv_rows(folder)
    start = time.monotonic()
    result = CliRunner().invoke(cli, args)
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        stderr += f"\nTraceback (most recent call last):\n  {type(result.exception).__name__}: {result.exception}"
    outcome = hp.Result(result.exit_code, result.stdout, stderr, time.monotonic() - start)
    return hp.judge(case, folder, outcome, before, rows)


def _names(cases: list[hp.Case]) -> list[str]:
    return [f"{c.group}: {c.name}" for c in cases]


@pytest.mark.parametrize("case", FAST, ids=_names(FAST))
def test_a_few_cases_of_every_class_in_process(case, fixtures, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    verdict = _in_process(case, fixtures, tmp_path / "case")
    assert not verdict.problems, (verdict.problems, verdict.result.stderr[-500:])


@pytest.mark.slow
@pytest.mark.parametrize("case", CHEAP, ids=_names(CHEAP))
def test_every_cheap_case_in_process(case, fixtures, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    verdict = _in_process(case, fixtures, tmp_path / "case")
    assert not verdict.problems, (verdict.problems, verdict.result.stderr[-500:])


@pytest.mark.slow
@pytest.mark.parametrize("case", SAMPLED, ids=_names(SAMPLED))
def test_every_class_through_the_command_under_caps(case, fixtures, tmp_path):
    verdict = hp.probe(case, fixtures, tmp_path / "case")
    assert not verdict.problems, (verdict.problems, verdict.result.stderr[-500:])
    assert not (verdict.traceback or verdict.hang or verdict.memory or verdict.rows_lost)


def test_the_cases_cover_every_class_of_the_issue():
    groups = {c.group for c in hp.CASES}
    assert {"injection", "utf8", "bounded", "quadratic", "small", "resume", "minor", "vnncomp"} <= groups
    assert len(hp.CASES) >= 200 and len({c.name for c in hp.CASES}) == len(hp.CASES)


# item 1: free text in exported files


HOSTILE = ["a\n(assert (<= X_0 -5))", "paren ) ; semi", "nul\x00", "\r\u2028\u2029\x85\x0b", "\u202e\x1b[2J"]


def test_single_line_leaves_nothing_that_ends_a_line_or_fails_to_encode():
    for text in [*HOSTILE, "lone \ud800 surrogate", "tab\there"]:
        line = single_line(text)
        line.encode("utf-8")  # every lone surrogate escaped
        assert len(line.splitlines()) <= 1 and line.isprintable()
    assert single_line("a\n  b") == "a b" and single_line("x\x00y") == "x\\u0000y"


@pytest.mark.parametrize("text", HOSTILE)
def test_hostile_provenance_stays_in_its_vnnlib_comment(text):
    prop = Property("p", (0.0, 0.0), (1.0, 1.0), (0,), description=text, provenance={text: text, "n": {"k": [text]}})
    props = PropertySet(2, 3, (prop,), ("in 0", "in 1"), ("a", "b", "c"))
    written = vnnlib_text(prop, props)
    statements = [line for line in written.splitlines() if line and not line.startswith(";")]
    assert all(line.startswith("(") for line in statements) and "-5" not in "".join(statements)
    assert "\x00" not in written and "\u2028" not in written and "\x1b" not in written
    read = parse_vnnlib(written, "p").properties[0]
    assert (read.lower, read.upper, read.forbidden_actions) == (prop.lower, prop.upper, prop.forbidden_actions)


def test_hostile_text_round_trips_through_the_json_export_and_stays_on_one_csv_row(tmp_path):
    from crop_verify.export import export_properties
    from crop_verify.properties import load_properties, save_properties

    props = PropertySet(2, 3, tuple(Property(f"p{i}", (0.0, 0.0), (1.0, 1.0), (0,), description=t,
                                             provenance={t: t}) for i, t in enumerate(HOSTILE)))
    save_properties(props, tmp_path / "in.json")
    export_properties(tmp_path / "in.json", "json", tmp_path / "json")
    assert load_properties(tmp_path / "json" / "properties.json") == props
    export_properties(tmp_path / "in.json", "csv", tmp_path / "csv")
    lines = (tmp_path / "csv" / "properties.csv").read_text().splitlines()
    assert len(lines) == len(HOSTILE) + 1 and len(list(csv.DictReader(lines))) == len(HOSTILE)


@pytest.mark.parametrize("name", ["a\nb", "nul\x00", "\ud800", "\u202e"])
def test_names_that_cannot_be_printed_on_one_line_are_refused(name):
    with pytest.raises(PropertyError, match="unprintable character"):
        Property(name, (0.0,), (1.0,), (0,))
    with pytest.raises(PropertyError, match="action_names"):
        PropertySet(1, 2, (), None, (name, "b"))


def test_a_lone_surrogate_in_free_text_is_refused():
    with pytest.raises(PropertyError, match="lone surrogate"):
        Property("p", (0.0,), (1.0,), (0,), description="x\udc80")
    with pytest.raises(PropertyError, match="lone surrogate"):
        Property("p", (0.0,), (1.0,), (0,), provenance={"k": ["\ud800"]})


# item 2 and 3: one reader of files: regular files only, sizes capped, UTF-8 or a one-line error


def test_the_reader_refuses_pipes_devices_folders_and_huge_files_without_reading(tmp_path):
    os.mkfifo(tmp_path / "pipe")
    hp.huge(tmp_path / "huge", 3 * 2**30)
    for path, message in ((tmp_path / "pipe", "a named pipe, not a regular file"),
                          (Path("/dev/zero"), "a character device, not a regular file"),
                          (tmp_path, "a folder, not a regular file"), (tmp_path / "huge", "more than the 64 MiB"),
                          (tmp_path / "missing", "no such file")):
        with pytest.raises(InputError, match=message):
            read_text(path, InputError)
    assert check_file(tmp_path / "huge", InputError, 4 * 2**30) == tmp_path / "huge"


def test_text_that_is_not_utf8_is_one_line_naming_the_file_and_the_byte(tmp_path):
    bad = hp.write(tmp_path / "x.json", b'{"a": "\xff"}')
    with pytest.raises(InputError, match=r"x.json: not UTF-8 text \(byte 0xff at offset 7\)"):
        read_text(bad, InputError)
    from crop_verify.experiment import ConfigError, load_config

    with pytest.raises(ConfigError, match="c.toml: not UTF-8"):
        load_config(hp.write(tmp_path / "c.toml", hp.TOML.encode() + b"\xc3\x28"))


def test_a_csv_field_over_the_limit_is_one_line(tmp_path):
    path = hp.write(tmp_path / "m.csv", "a,b\n1," + "9" * 200_000 + "\n")
    with pytest.raises(InputError, match="m.csv: malformed CSV at line"):
        read_csv(path, InputError)


@pytest.mark.slow
def test_declared_sizes_are_checked_before_anything_is_allocated():
    with pytest.raises(VnnlibError, match="X_100000000 is declared but X_2 is not"):
        parse_vnnlib(hp.SPEC + "(declare-const X_100000000 Real)\n")
    with pytest.raises(PropertyError, match="coefficients supported"):
        Property("p", (0.0,), (1.0,), tuple(range(500))).region(10**9)
    outputs = "".join(f"(declare-const Y_{j} Real)\n" for j in range(1000))
    clauses = "".join(f"(assert (or (>= Y_{2 * k} 0) (>= Y_{2 * k + 1} 0)))\n" for k in range(16))
    with pytest.raises(VnnlibError, match=f"{MAX_SPEC_NUMBERS:,} coefficients"):
        parse_vnnlib("(declare-const X_0 Real)\n(assert (>= X_0 0))\n(assert (<= X_0 1))\n" + outputs + clauses)


def test_every_folded_onnx_constant_is_size_checked(tmp_path, monkeypatch):
    import crop_verify.onnx_io as onnx_io

    monkeypatch.setattr(onnx_io, "MAX_ELEMENTS", 1000)  # the same check, reached at the 7th doubling of 16
    with pytest.raises(onnx_io.OnnxError, match="m.onnx: node .*Concat.* would have 1024 elements; at most 1000"):
        onnx_io.load_onnx(hp.write(tmp_path / "m.onnx", hp._concat_bomb(40)))


def test_the_onnxruntime_check_compares_the_same_points_in_chunks(tmp_path, monkeypatch):
    import crop_verify.onnx_io as onnx_io

    rng = np.random.default_rng(3)
    lower = rng.random((5, 4))
    upper, u = lower + rng.random((5, 4)), rng.random((7, 4))
    whole = np.concatenate([lower, upper, (lower + upper) / 2,
                            (lower[:, None, :] + (upper - lower)[:, None, :] * u).reshape(-1, 4)])
    assert np.array_equal(onnx_io._check_points(lower, upper, u, np.arange(len(whole))), whole)
    chosen = np.array([0, 6, 11, 17, 40])
    assert np.array_equal(onnx_io._check_points(lower, upper, u, chosen), whole[chosen])


def test_experiment_sizes_are_capped_before_anything_is_built():
    from crop_verify.experiment import ConfigError, config_from_dict

    base = {"name": "x", "methods": ["ppo"], "envs": ["crop_verify/FixedObstacles-v1"], "seeds": 1, "steps": 64}
    for override, message in (({"seeds": 10**10}, "at most 10,000"), ({"seeds": [2**70]}, "'seeds' must be"),
                              ({"verification": {"samples": 10**13}}, "'verification.samples'"),
                              ({"verification": {"time_limit": math.inf}}, "'verification.time_limit'"),
                              ({"evaluation": {"episodes": 10**12}}, "'evaluation.episodes'"),
                              ({"name": ".."}, "'name' must be a folder name")):
        with pytest.raises(ConfigError, match=message):
            config_from_dict({**base, **override})


# item 4: linear loading


@pytest.mark.slow
def test_loading_is_linear_in_the_number_of_properties():
    def seconds(count: int, repeated: bool) -> float:
        props = [{"name": f"p{i}", "lower": [0.0], "upper": [1.0], "forbidden_actions": [0]} for i in range(count)]
        if repeated:
            props[-1]["name"] = "p0"
        doc = {"format": "crop-verify/properties", "version": 1, "input_size": 1, "num_actions": 2,
               "properties": props}
        start = time.perf_counter()
        try:
            property_set_from_dict(doc)
        except PropertyError as exc:
            assert "repeated: ['p0']" in str(exc)
        return time.perf_counter() - start

    assert seconds(20_000, True) < 5.0  # about 28 s with the quadratic check


# item 5: small malformed inputs


def test_huge_integers_and_deep_nesting_are_one_line(tmp_path):
    from crop_verify.experiment import ConfigError, load_config
    from crop_verify.io import parse_json

    with pytest.raises(InputError, match="x.json: malformed JSON"):
        parse_json("[" + "9" * 5000 + "]", "x.json", InputError)
    for text in (hp.TOML.replace("steps = 64", "steps = " + "9" * 5000), hp.TOML + "x = " + "[" * 10**5 + "]" * 10**5):
        with pytest.raises(ConfigError, match="c.toml: malformed TOML"):
            load_config(hp.write(tmp_path / "c.toml", text))
    for text in (hp.SPEC + "(assert " + "(and " * 10**5 + "(>= Y_1 0)" + ")" * (10**5 + 1),
                 "(" * 10**5 + ")" * 10**5, hp.SPEC.replace("X_0 Real", "X_00 Real", 1)):
        with pytest.raises(VnnlibError) as err:
            parse_vnnlib(text)
        assert "\n" not in str(err.value)


def test_onnx_constant_arithmetic_errors_name_the_file_and_the_node(tmp_path):
    from crop_verify.onnx_io import OnnxError, load_onnx

    for label, build, part in hp._onnx_cases():
        if label.startswith(("a 10^5", "a Gemm composing", "a constant broadcast", "an initializer declaring")):
            continue  # the memory cases, run by the probe under its cap
        with pytest.raises(OnnxError) as err:
            load_onnx(hp.write(tmp_path / "m.onnx", build()))
        message = str(err.value)
        assert message.startswith(f"{tmp_path / 'm.onnx'}: ") and part in message and "\n" not in message, label


# item 6: data handling on resume


@pytest.fixture
def run_dir(tmp_path):
    """A run dir of 4 updates (checkpoint at 2, so at most 2 rows more than its checkpoint) and its config."""
    import torch

    from crop_verify.rl.checkpoint import RunDir, encode_state
    from crop_verify.rl.config import TrainConfig
    from crop_verify.rl.ppo import METRIC_COLUMNS

    config = TrainConfig(env="crop_verify/FixedObstacles-v1", steps=64 * 6, num_envs=2, num_steps=32,
                         checkpoint_every=2)
    path = tmp_path / "run"
    with RunDir(path) as run:
        run.prepare(config, resume=False)
    rows = [",".join(str(u) if c == "update" else "1" for c in METRIC_COLUMNS) for u in range(1, 5)]
    (path / "metrics.csv").write_text(",".join(METRIC_COLUMNS) + "\n" + "\n".join(rows) + "\n")
    torch.save(encode_state({"update": 2, "agent": {}}), path / "checkpoint.pt")
    return config, path


class _Refusing:
    """A trainer whose ``load_state_dict`` fails as a checkpoint of other shapes makes it fail."""

    def load_state_dict(self, state):
        raise RuntimeError("size mismatch for actor.0.weight")


def test_a_checkpoint_that_does_not_fit_changes_no_file(run_dir):
    from crop_verify.rl.checkpoint import RunDir, RunError

    config, path = run_dir
    before = hp.snapshot(path)
    with RunDir(path) as run:
        state = run.prepare(config, resume=True)
        with pytest.raises(RunError, match="checkpoint.pt: does not fit this run .*delete it and metrics.csv"):
            run.restore(_Refusing(), state)
    assert hp.snapshot(path) == before


def test_a_deleted_checkpoint_is_refused_not_restarted(run_dir):
    from crop_verify.rl.checkpoint import RunDir, RunError

    config, path = run_dir
    (path / "checkpoint.pt").unlink()
    before = hp.snapshot(path)
    with RunDir(path) as run, pytest.raises(RunError, match="checkpoint.pt: missing, but metrics.csv holds 4 updates"):
        run.prepare(config, resume=True)
    assert hp.snapshot(path) == before
    (path / "metrics.csv").unlink()  # the way to start over, as the message says
    with RunDir(path) as run:
        assert run.prepare(config, resume=True) is None
    assert (path / "metrics.csv").read_text().count("\n") == 1


def test_a_done_marker_without_the_policy_is_not_finished(run_dir):
    from crop_verify.registry import is_finished
    from crop_verify.rl.checkpoint import RunDir

    config, path = run_dir
    (path / "done").write_text("")
    assert not is_finished(path)
    with RunDir(path) as run:
        assert not run.finished and run.prepare(config, resume=True)["update"] == 2
    (path / "policy.onnx").write_bytes(b"onnx")
    assert is_finished(path)


def test_a_killed_runner_s_staged_log_and_train_time_are_kept(tmp_path):
    from crop_verify.experiment import Run, read_timing
    from crop_verify.experiment.runner import _adopt_staged_log

    run = Run("ppo", "crop_verify/FixedObstacles-v1", 0, tmp_path / "seed0")
    run.dir.mkdir()
    staged = tmp_path / "seed0.train.log"
    staged.write_text("# 2024-01-01T00:00:00 $ crop-verify train ...\ntraining\n# exit status 0 after 12.500 s\n")
    _adopt_staged_log(run, staged)
    assert not staged.exists() and "training" in (run.dir / "train.log").read_text()
    assert read_timing(run.dir / "timing.json") == {"train": 12.5}
    staged.write_text("# 2024-01-01T00:00:00 $ crop-verify train ...\nkilled with its runner\n")
    _adopt_staged_log(run, staged)  # no exit line and not finished: left for the next attempt to continue
    assert staged.exists() and read_timing(run.dir / "timing.json") == {"train": 12.5}


def test_the_report_names_a_finished_run_with_missing_rows(tmp_path):
    from crop_verify.report import ReportError, load_runs

    run = tmp_path / "runs" / "FixedObstacles-v1" / "ppo" / "seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"steps": 640, "num_envs": 2, "num_steps": 32}))
    (run / "metrics.csv").write_text("update,success_rate\n" + "".join(f"{u},0.5\n" for u in range(1, 9)))
    for name in ("done", "policy.onnx"):
        (run / name).write_text("")
    with pytest.raises(ReportError, match=r"seed0/metrics.csv: holds 8 rows, but the finished run trained 10"):
        load_runs(tmp_path / "runs")
    (run / "policy.onnx").unlink()  # unfinished: its rows so far are what it has
    assert not load_runs(tmp_path / "runs")[0].done


# item 7 and issue 19: minor


def test_an_output_path_is_checked_before_any_work(tmp_path):
    for path, message in ((tmp_path, "a folder"), (tmp_path / "no" / "o.json", "does not exist")):
        with pytest.raises(InputError, match=message):
            check_output(path, InputError)
    assert check_output(tmp_path / "o.json", InputError) and list(tmp_path.iterdir()) == []


def test_a_malformed_summary_is_a_clear_error_not_skipped(tmp_path):
    from crop_verify.report import ReportError
    from crop_verify.report.assemble import _last_call

    assert _last_call(tmp_path / "summary.json") == []
    (tmp_path / "summary.json").write_text('{"outcomes": [{"state": "complete"}], "jobs": 1, "wall_seconds": 1}')
    with pytest.raises(ReportError, match="summary.json: needs 'outcomes'"):
        _last_call(tmp_path / "summary.json")


def test_reset_never_hangs_and_checks_its_options():
    from crop_verify.envs.navigation import NavigationEnv

    with pytest.raises(ValueError, match="no free point .* goal_range"):
        NavigationEnv(goal_range=(5.0, 6.0)).reset(seed=0)
    env = NavigationEnv("dynamic")
    for options, message in (({"goal": (1.0,)}, "'goal' must be"), ({"goal": (math.nan, 1.0)}, "'goal' must be"),
                             ({"cylinders": [[1.0, 2.0]]}, "'cylinders' must be"),
                             ({"start": (9.0, 9.0, 0.0)}, "'start' must be"), ({"layout": "nope"}, "layout must be")):
        with pytest.raises(ValueError, match=message):
            env.reset(seed=0, options=options)
