"""Versioned JSON documents: every run and runs dir file read through ``io.read_document`` (format and version
checked, one-line errors), files written before their header existed still read."""

from __future__ import annotations

import json

import pytest

from crop_verify.errors import ConfigError, InputError
from crop_verify.experiment import read_experiment, read_timing
from crop_verify.io import atomic_write_json, document, read_document
from crop_verify.registry import EVALUATION_FORMAT, TIMING_FORMAT, TRAIN_CONFIG_FORMAT
from crop_verify.report import ReportError, load_runs
from crop_verify.rl.checkpoint import RunError, read_config


def test_read_document_checks_the_header_and_reads_legacy_files_only_when_asked(tmp_path):
    path = tmp_path / "d.json"
    atomic_write_json(path, document("crop-verify/x", 1, {"a": 1}))
    assert read_document(path, "crop-verify/x", 1, InputError) == {"format": "crop-verify/x", "version": 1, "a": 1}
    with pytest.raises(InputError, match=r"d.json: 'format' must be 'crop-verify/y', got 'crop-verify/x'"):
        read_document(path, "crop-verify/y", 1, InputError)
    with pytest.raises(InputError, match=r"d.json: unsupported 'version' 1 \(expected 2\)"):
        read_document(path, "crop-verify/x", 2, InputError)
    path.write_text('{"a": 1}')
    assert read_document(path, "crop-verify/x", 1, InputError, legacy=True) == {"a": 1}
    with pytest.raises(InputError, match="'format' must be"):
        read_document(path, "crop-verify/x", 1, InputError)
    path.write_text("[1]")
    with pytest.raises(InputError, match="d.json: the document must be a JSON object"):
        read_document(path, "crop-verify/x", 1, InputError, legacy=True)
    with pytest.raises(InputError, match="nope.json: no such file"):
        read_document(tmp_path / "nope.json", "crop-verify/x", 1, InputError)


def test_timing_reads_version_1_and_headerless_files(tmp_path):
    path = tmp_path / "timing.json"
    path.write_text(json.dumps({"train": 10.0, "verify": 2}))
    assert read_timing(path) == {"train": 10.0, "verify": 2}
    atomic_write_json(path, document(TIMING_FORMAT, 1, {"seconds": {"train": 3.0}}))
    assert read_timing(path) == {"train": 3.0}
    atomic_write_json(path, document(TIMING_FORMAT, 1, {"seconds": {"train": "3"}}))
    with pytest.raises(ConfigError, match="timing.json: 'seconds' must map each step to its wall seconds"):
        read_timing(path)


def test_run_config_reads_version_1_and_headerless_files(tmp_path):
    path = tmp_path / "config.json"
    atomic_write_json(path, document(TRAIN_CONFIG_FORMAT, 1, {"env": "e", "method": "ppo"}))
    assert read_config(path) == {"env": "e", "method": "ppo"}
    path.write_text(json.dumps({"env": "e", "method": "ppo"}))
    assert read_config(path) == {"env": "e", "method": "ppo"}
    atomic_write_json(path, document("crop-verify/results", 1, {}))
    with pytest.raises(RunError, match="config.json: 'format' must be 'crop-verify/train-config'"):
        read_config(path)


def test_experiment_record_needs_its_header(tmp_path):
    path = tmp_path / "experiment.json"
    path.write_text(json.dumps({"config": {}}))
    with pytest.raises(ConfigError, match="experiment.json: not a readable experiment record .*'format' must be"):
        read_experiment(path)


def test_report_inputs_read_with_and_without_a_header(tmp_path):
    run = tmp_path / "FixedObstacles-v0" / "ppo" / "seed0"
    run.mkdir(parents=True)
    evaluation = {"env": "crop_verify/Evaluation-v0", "episodes": 1, "successes": 1}
    (run / "evaluation.json").write_text(json.dumps(evaluation))
    (run / "timing.json").write_text(json.dumps({"train": 1.0}))
    [legacy] = load_runs(tmp_path)
    assert legacy.evaluation == evaluation and legacy.timing == {"train": 1.0}
    atomic_write_json(run / "evaluation.json", document(EVALUATION_FORMAT, 1, evaluation))
    atomic_write_json(run / "timing.json", document(TIMING_FORMAT, 1, {"seconds": {"train": 2.0}}))
    [versioned] = load_runs(tmp_path)
    assert versioned.evaluation["successes"] == 1 and versioned.timing == {"train": 2.0}
    (run / "evaluation.json").write_text('{"format": "crop-verify/evaluation", "version": 7}')
    with pytest.raises(ReportError, match=r"evaluation.json: unsupported 'version' 7 \(expected 1\)"):
        load_runs(tmp_path)
