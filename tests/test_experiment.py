"""The experiment runner, driven by a fake trainer and fake post-training steps (tiny scripts, clearly fixtures)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from crop_verify.experiment import (
    ConfigError,
    config_from_dict,
    converged_cost,
    format_summary,
    load_config,
    plan_runs,
    read_experiment,
    read_timing,
    run_dir,
    run_experiment,
    train_args,
)
from crop_verify.registry import METHODS

REPO = Path(__file__).resolve().parent.parent

FAKE_TRAINER = r'''
import argparse, json, os, sys, time
from pathlib import Path
p = argparse.ArgumentParser()
for name in ("--env", "--method", "--out"):
    p.add_argument(name, required=True)
p.add_argument("--steps", type=int, required=True)
p.add_argument("--seed", type=int, required=True)
p.add_argument("--cost-limit", type=float)
p.add_argument("--resume", action="store_true")
args, extra = p.parse_known_args()
with open(os.environ["FAKE_CALLS"], "a") as f:
    f.write(json.dumps(sys.argv[1:]) + "\n")
out = Path(args.out)
if out.exists() and any(out.iterdir()) and not (out / "config.json").exists():
    sys.exit(f"fake trainer: {out} is not empty and holds no training run")
if (out / "config.json").exists() and not args.resume:
    sys.exit(f"fake trainer: {out} holds an unfinished run; pass --resume")
out.mkdir(parents=True, exist_ok=True)
(out / "config.json").write_text(json.dumps({k: v for k, v in vars(args).items() if k != "resume"}))
if args.seed == int(os.environ.get("FAKE_FAIL_SEED", "-1")):
    print("fake trainer: failing on purpose", file=sys.stderr)
    sys.exit(3)
if os.environ.get("FAKE_SLOW"):
    (out / "checkpoint.pt").write_bytes(b"partial")
    Path(os.environ["FAKE_SLOW"]).write_text(str(os.getpid()))
    time.sleep(120)
cols = ("update,env_steps,episodes,success_rate,mean_episode_cost,mean_violation,properties_used,buffer_size,"
        "lambda,policy_loss,value_loss,entropy,steps_per_s")
cost = {"ppo_cost": 2.0, "ppo_crop": 4.0}.get(args.method, 1.0) + args.seed
rows = [cols] + [f"{u},{u * args.steps // 4},{u},0.5,{cost + 4 - u},2.0,3.0,4,0.0,0.1,0.2,1.7,1000"
                 for u in range(1, 5)]
(out / "metrics.csv").write_text("\n".join(rows) + "\n")
(out / "policy.onnx").write_bytes(b"not a real model")
(out / "done").write_text("")
'''

FAKE_POST = r'''
import json, os, sys
from pathlib import Path
step, run, experiment = sys.argv[1:]
json.loads(Path(experiment).read_text())
with open(os.environ["FAKE_CALLS"], "a") as f:
    f.write(json.dumps(["post", step, run]) + "\n")
if os.environ.get("FAKE_POST_FAIL") == step:
    sys.exit("fake post step: failing on purpose")
name = {"verify": "verification.json", "evaluate": "evaluation.json",
        "evaluate_training": "evaluation_training.json"}[step]
(Path(run) / name).write_text(json.dumps({"step": step}))
'''


def _config(**overrides):
    data = {"name": "t", "methods": ["ppo_crop", "lppo"], "envs": ["crop_verify/FixedObstacles-v0"], "seeds": 2,
            "steps": 100, "cost_limits": {"crop_verify/FixedObstacles-v0": 5}}
    data.update(overrides)
    return config_from_dict(data)


@pytest.fixture
def fakes(tmp_path, monkeypatch):
    trainer, post = tmp_path / "fake_train.py", tmp_path / "fake_post.py"
    trainer.write_text(FAKE_TRAINER)
    post.write_text(FAKE_POST)
    calls = tmp_path / "calls.jsonl"
    monkeypatch.setenv("FAKE_CALLS", str(calls))

    def run(config, runs, **kw):
        return run_experiment(config, runs, progress=False, train_command=[sys.executable, str(trainer)],
                              post_command=[sys.executable, str(post)], **kw)

    def logged():
        """The trainer's calls (the post steps' are in the same file, marked "post")."""
        return [c for c in events(calls) if c[0] != "post"]

    return run, logged


def events(calls: Path) -> list[list[str]]:
    """Every fake trainer's and post step's call, in order."""
    return [json.loads(line) for line in calls.read_text().splitlines()] if calls.exists() else []


def test_shipped_configs_validate():
    paper = load_config(REPO / "experiments/paper.toml", check_files=False)
    assert set(paper.methods) == set(METHODS) - {"ppo"}  # every method but plain PPO, trained apart for models/
    assert len(paper.envs) == 2 and len(paper.seeds) == 10
    assert paper.envs == ("crop_verify/FixedObstacles-v1", "crop_verify/DynamicObstacles-v1")
    assert paper.cost_limits == {} and paper.evaluation.env == "crop_verify/Evaluation-v1"  # limits by the paper's rule
    assert paper.evaluation.episodes >= 50 and paper.verification.time_limit == 15.0 and paper.seeds == tuple(range(10))
    assert len(plan_runs(paper, "runs")) == 80
    load_config(REPO / "experiments/smoke.toml", check_files=False)


@pytest.mark.parametrize("override, message", [
    ({"methods": ["ppo_magic"]}, "'methods': unknown ['ppo_magic']"),
    ({"seeds": 0}, "'seeds' must be a positive count"),
    ({"seeds": [0, 0]}, "'seeds' has repeated entries"),
    ({"steps": -3}, "'steps' must be a positive integer"),
    ({"methods": ["ppo", "lppo"], "cost_limits": {}}, "lppo needs a cost limit per env, or one of"),
    ({"verification": {"time_limit": 0}}, "'verification.time_limit' must be a positive"),
    ({"verification": {"bounds": "magic"}}, "'verification.bounds' must be one of"),
    ({"verification": {"also": ["hardcoded"]}}, "'verification.also' must be a list of further property sets"),
    ({"evaluation": {"episodes": 1.5}}, "'evaluation.episodes' must be a positive integer"),
    ({"evaluation": {"speed": 1}}, "'evaluation': unknown keys ['speed']"),
    ({"stepz": 1}, "unknown keys ['stepz']"),
    ({"method_options": {"ppo": {"lr": 1}}}, "'method_options': 'ppo' is not one of the experiment's methods"),
])
def test_config_errors_are_one_line(override, message):
    with pytest.raises(ConfigError) as err:
        _config(**override)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_load_config_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="bad.toml: malformed TOML"):
        load_config(bad)
    missing = tmp_path / "c.json"
    missing.write_text(json.dumps({"name": "x", "methods": ["ppo"], "envs": ["crop_verify/FixedObstacles-v0"],
                                   "seeds": 1, "steps": 10, "verification": {"properties": "nope.json"}}))
    with pytest.raises(ConfigError, match="c.json: 'verification.properties': no such file 'nope.json'"):
        load_config(missing)


def test_train_args_carry_cost_limit_and_options():
    config = _config(train_options={"num_envs": 4, "anneal_lr": True, "clip_vloss": False},
                     method_options={"ppo_crop": {"crop_beta": 0.1}})
    crop, lppo = plan_runs(config, "R")[:2]
    assert (crop.method, lppo.method) == ("ppo_crop", "lppo")
    args = train_args(config, lppo, resume=True)
    assert args[:10] == ["--env", "crop_verify/FixedObstacles-v0", "--method", "lppo", "--steps", "100",
                         "--seed", "0", "--out", str(Path("R/FixedObstacles-v0/lppo/seed0"))]
    assert args[args.index("--cost-limit") + 1] == "5"
    assert args[args.index("--num-envs") + 1] == "4"
    assert args[-1] == "--resume" and "--anneal-lr" in args and "--no-clip-vloss" in args
    assert "--clip-vloss" not in args and "--crop-beta" not in args
    args = train_args(config, crop, resume=False)
    assert "--cost-limit" not in args and "--resume" not in args and args[-2:] == ["--crop-beta", "0.1"]


@pytest.mark.slow
def test_runs_complete_then_skip(tmp_path, fakes):
    run, logged = fakes
    config = _config()
    outcomes = run(config, tmp_path / "runs", jobs=2)
    assert [o.status for o in outcomes] == ["complete"] * 4
    for o in outcomes:
        for name in ("done", "metrics.csv", "verification.json", "evaluation.json", "evaluation_training.json",
                     "train.log"):
            assert (o.run.dir / name).exists()
    assert len(logged()) == 4
    assert json.loads((outcomes[0].run.dir / "timing.json").read_text())["format"] == "crop-verify/timing"
    timing = read_timing(outcomes[0].run.dir / "timing.json")
    assert set(timing) == {"train", "verify", "evaluate", "evaluate_training"}
    assert all(0 < t < 30 for t in timing.values())
    assert read_experiment(tmp_path / "runs/experiment.json")[0] == config
    summary = json.loads((tmp_path / "runs/summary.json").read_text())
    assert {o["status"] for o in summary["outcomes"]} == {"complete"}
    again = run(config, tmp_path / "runs", jobs=2)
    assert [o.status for o in again] == ["skipped"] * 4 and len(logged()) == 4
    assert format_summary(again).startswith("4/4 runs complete (0 this time, 4 already), 0 failed")


@pytest.mark.slow
def test_a_failing_run_does_not_stop_the_others(tmp_path, fakes, monkeypatch):
    run, _ = fakes
    monkeypatch.setenv("FAKE_FAIL_SEED", "1")
    outcomes = run(_config(), tmp_path / "runs", jobs=2)
    failed = [o for o in outcomes if o.status == "failed"]
    assert {o.run.seed for o in failed} == {1} and len(failed) == 2
    assert all(o.status == "complete" for o in outcomes if o.run.seed == 0)
    assert all(o.stage == "train" and "exit status 3" in o.message and "failing on purpose" in o.message
               for o in failed)
    log = (failed[0].run.dir / "train.log").read_text()
    assert "failing on purpose" in log and "# exit status 3" in log
    assert not list((tmp_path / "runs").rglob("*.train.log"))
    assert "2/4 runs complete" in format_summary(outcomes)
    monkeypatch.delenv("FAKE_FAIL_SEED")
    again = run(_config(), tmp_path / "runs", jobs=2)
    assert [o.status for o in again if o.run.seed == 1] == ["complete"] * 2
    assert "--resume" in (failed[0].run.dir / "train.log").read_text().split("# exit status 3")[1]


def test_a_trainer_failing_before_its_run_dir_exists_keeps_the_log_beside_it(tmp_path, fakes):
    run, _ = fakes
    bad = tmp_path / "bad_trainer.py"
    bad.write_text("import sys\nsys.exit('bad trainer: no such option')\n")
    [outcome] = run_experiment(_config(methods=["ppo_crop"], seeds=[0]), tmp_path / "runs", progress=False,
                               train_command=[sys.executable, str(bad)])
    staged = tmp_path / "runs/FixedObstacles-v0/ppo_crop/seed0.train.log"
    assert outcome.status == "failed" and str(staged) in outcome.message and "no such option" in outcome.message
    assert "no such option" in staged.read_text()


@pytest.mark.slow
def test_killed_run_resumes_and_post_steps_rerun_alone(tmp_path, fakes, monkeypatch):
    run, logged = fakes
    config = _config(methods=["ppo_crop"], seeds=[0])
    killed = run_dir(tmp_path / "runs", "crop_verify/FixedObstacles-v0", "ppo_crop", 0)
    killed.mkdir(parents=True)
    (killed / "config.json").write_text("{}")
    (killed / "checkpoint.pt").write_bytes(b"partial")
    monkeypatch.setenv("FAKE_POST_FAIL", "evaluate")
    [outcome] = run(config, tmp_path / "runs")
    assert outcome.status == "failed" and outcome.stage == "evaluate"
    assert "failing on purpose" in (killed / "evaluate.log").read_text()
    assert logged()[-1][-1] == "--resume" and (killed / "verification.json").exists()
    monkeypatch.delenv("FAKE_POST_FAIL")
    [outcome] = run(config, tmp_path / "runs")
    assert outcome.status == "complete" and len(logged()) == 1


@pytest.mark.slow
def test_refuses_a_runs_dir_of_another_config(tmp_path, fakes):
    run, _ = fakes
    run(_config(methods=["ppo_crop"], seeds=[0]), tmp_path / "runs")
    with pytest.raises(ConfigError, match="holds runs of a different config"):
        run(_config(methods=["ppo_crop"], seeds=[0], steps=200), tmp_path / "runs")


def _runner_with_a_slow_trainer(tmp_path: Path) -> tuple[subprocess.Popen, int]:
    """A runner process (one ppo_crop run, the fake trainer of ``fakes``, kept busy) and its trainer's pid, once the
    trainer has started."""
    trainer, post = tmp_path / "fake_train.py", tmp_path / "fake_post.py"
    pid_file = tmp_path / "trainer.pid"
    script = (f"import sys; from crop_verify.experiment import config_from_dict, run_experiment\n"
              f"config = config_from_dict({{'name': 't', 'methods': ['ppo_crop'], "
              f"'envs': ['crop_verify/FixedObstacles-v0'], 'seeds': [0], 'steps': 100}})\n"
              f"run_experiment(config, {str(tmp_path / 'runs')!r}, progress=False, "
              f"train_command=[sys.executable, {str(trainer)!r}], post_command=[sys.executable, {str(post)!r}])\n")
    runner = subprocess.Popen([sys.executable, "-c", script], cwd=REPO,
                              env={**os.environ, "FAKE_SLOW": str(pid_file)})
    deadline = time.monotonic() + 30
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline and runner.poll() is None
        time.sleep(0.05)
    child = int(pid_file.read_text())
    return runner, child


@pytest.mark.slow
def test_sigterm_stops_the_children_and_the_run_resumes(tmp_path, fakes, monkeypatch):
    run, logged = fakes
    runner, child = _runner_with_a_slow_trainer(tmp_path)
    runner.send_signal(signal.SIGTERM)
    assert runner.wait(timeout=30) != 0
    with pytest.raises(ProcessLookupError):
        for _ in range(100):
            os.kill(child, 0)
            time.sleep(0.05)
    log = tmp_path / "runs/FixedObstacles-v0/ppo_crop/seed0/train.log"
    assert log.read_text().splitlines()[-1] == "# stopped by the runner"
    [outcome] = run(config_from_dict({"name": "t", "methods": ["ppo_crop"], "envs": ["crop_verify/FixedObstacles-v0"],
                                      "seeds": [0], "steps": 100}), tmp_path / "runs")
    assert outcome.status == "complete" and logged()[-1][-1] == "--resume"


@pytest.mark.slow
def test_cli_experiment_summarises_and_fails_with_status_1(tmp_path, fakes, monkeypatch):
    from functools import partial

    from click.testing import CliRunner

    import crop_verify.experiment as experiment
    from crop_verify.cli import cli

    trainer, post = tmp_path / "fake_train.py", tmp_path / "fake_post.py"
    monkeypatch.setattr(experiment, "run_experiment", partial(
        run_experiment, progress=False, train_command=[sys.executable, str(trainer)],
        post_command=[sys.executable, str(post)]))
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"name": "cli", "methods": ["ppo_crop"], "envs": ["crop_verify/FixedObstacles-v0"],
                                  "seeds": 2, "steps": 100, "verification": {"properties": str(config)},
                                  "evaluation": {"properties": str(config)}}))
    monkeypatch.setenv("FAKE_FAIL_SEED", "1")
    result = CliRunner().invoke(cli, ["experiment", str(config), "--out", str(tmp_path / "runs"), "--jobs", "2"])
    assert result.exit_code == 1
    assert result.output.startswith("1/2 runs complete (1 this time, 0 already), 1 failed\n  failed ppo_crop/")
    recorded = json.loads((tmp_path / "runs/experiment.json").read_text())["command"]
    assert recorded == f"crop-verify experiment {config} --out {tmp_path / 'runs'} --jobs 2"
    bad = CliRunner().invoke(cli, ["experiment", str(tmp_path / "missing.toml")])
    assert bad.exit_code == 2 and "missing.toml: no such file" in bad.output and len(bad.output.splitlines()) == 1


@pytest.mark.slow
def test_post_steps_verify_and_evaluate_a_real_policy(tmp_path):
    import torch

    from crop_verify.experiment import evaluate_run, verify_run
    from crop_verify.onnx_io import export_onnx
    from crop_verify.properties import load_properties, save_properties
    from crop_verify.results import load_results

    torch.manual_seed(0)
    actor = torch.nn.Sequential(torch.nn.Linear(23, 16), torch.nn.ReLU(), torch.nn.Linear(16, 6))
    run = run_dir(tmp_path, "crop_verify/FixedObstacles-v0", "ppo_crop", 0)
    export_onnx(actor, run / "policy.onnx", 23)
    hardcoded = load_properties(REPO / "properties/hardcoded.json")
    props, prior = str(tmp_path / "two.json"), str(tmp_path / "prior.json")
    save_properties(hardcoded.with_properties(hardcoded.properties[:2]), props)
    prior_work = load_properties("prior_work")
    save_properties(prior_work.with_properties(prior_work.properties[5:]), prior)
    config = _config(verification={"properties": props, "time_limit": 0.3, "tolerance": 1.0, "samples": 2000,
                                   "also": [prior]},
                     evaluation={"episodes": 1, "properties": props})
    verify_run(run, config)
    doc = load_results(run / "verification.json")
    assert doc["properties_file"] == props and [r["name"] for r in doc["results"]] == ["P_forward", "P_right"]
    also = load_results(run / "verification_prior.json")  # the further set, Table I of its own
    assert also["properties_file"] == prior and [r["name"] for r in also["results"]] == [
        "P_back", "P_back_right", "P_back_left"]
    assert all(r["violation_lower_pct"] <= r["violation_upper_pct"] and r["samples"] == 2000 for r in doc["results"])
    evaluate_run(run, config)
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert evaluation["env"] == "crop_verify/Evaluation-v0" and evaluation["episodes"] == 1
    assert {"successes", "mean_cost", "mean_episode_violation", "mean_violation_pct"} <= set(evaluation)
    evaluate_run(run, config, "evaluate_training")  # the same episode seeds on the run's own training env
    own = json.loads((run / "evaluation_training.json").read_text())
    assert own["env"] == "crop_verify/FixedObstacles-v0" and own["episodes"] == 1


def test_boolean_options_become_on_and_off_switches():
    from crop_verify.experiment.plan import _flags

    assert _flags({"monitor_violation": True, "anneal_lr": False, "ent_coef": 0.0}) == [
        "--monitor-violation", "--no-anneal-lr", "--ent-coef", "0.0"]


@pytest.mark.slow
def test_lppo_runs_last_with_the_penalty_baselines_average_cost_as_limit(tmp_path, fakes):
    run, logged = fakes
    config = _config(methods=["ppo_cost", "lppo", "ppo_crop"], cost_limits={})
    outcomes = run(config, tmp_path / "runs", jobs=2)
    assert [o.status for o in outcomes] == ["complete"] * 6
    assert [o.run.method for o in outcomes] == ["ppo_cost", "lppo", "ppo_crop"] * 2  # in the grid's order
    trained = [c[c.index("--method") + 1] for c in logged()]
    assert trained[-2:] == ["lppo", "lppo"] and "lppo" not in trained[:-2]
    # the limits need only the penalty runs' training: LPPO trains before any run is verified, so no core waits
    kinds = ["post" if c[0] == "post" else c[c.index("--method") + 1] for c in events(tmp_path / "calls.jsonl")]
    assert set(kinds[:4]) == {"ppo_cost", "ppo_crop"} and kinds.index("lppo") < kinds.index("post")
    # converged cost: the last update's row (10 % of 4 updates rounds up to 1), cost + seed in the fake trainer
    assert converged_cost(run_dir(tmp_path / "runs", "crop_verify/FixedObstacles-v0", "ppo_cost", 1)
                          / "metrics.csv") == 3.0
    record = json.loads((tmp_path / "runs" / "cost_limits.json").read_text())
    entry = record["envs"]["crop_verify/FixedObstacles-v0"]
    assert entry["methods"] == {"ppo_cost": {"mean": 2.5, "seeds": 2}, "ppo_crop": {"mean": 4.5, "seeds": 2}}
    assert entry["limit"] == 3.5
    assert all(c[c.index("--cost-limit") + 1] == "3.5" for c in logged() if "lppo" in c)
    (tmp_path / "runs" / "cost_limits.json").write_text(json.dumps({**record, "envs": {
        "crop_verify/FixedObstacles-v0": {**entry, "limit": 7.0}}}))
    assert [o.status for o in run(config, tmp_path / "runs", jobs=1)] == ["skipped"] * 6
    assert json.loads((tmp_path / "runs" / "cost_limits.json").read_text())["envs"][
        "crop_verify/FixedObstacles-v0"]["limit"] == 7.0  # a recorded limit is kept on resume


@pytest.mark.slow
def test_lppo_without_a_finished_penalty_run_fails_with_a_reason(tmp_path, fakes, monkeypatch):
    run, _ = fakes
    monkeypatch.setenv("FAKE_FAIL_SEED", "0")
    outcomes = run(_config(methods=["ppo_cost", "lppo"], cost_limits={}, seeds=1), tmp_path / "runs", jobs=1)
    assert [o.status for o in outcomes] == ["failed", "failed"]
    assert "no cost limit" in outcomes[1].message


@pytest.mark.parametrize("override, message", [
    ({"train_options": {"num_env": 4}}, "'train_options': unknown trainer options ['num_env']"),
    ({"train_options": {"num_envs": "four"}}, "'train_options.num_envs' must be an integer, got 'four'"),
    ({"train_options": {"anneal_lr": 1}}, "'train_options.anneal_lr' must be true or false"),
    ({"train_options": {"gamma": 2.0}}, "'train_options': gamma must be in [0.0, 1.0]"),
    ({"train_options": {"seed": 3}}, "unknown trainer options ['seed']"),  # the runner sets it per run
    ({"method_options": {"ppo_crop": {"crop_bta": 0.1}}}, "'method_options.ppo_crop': unknown trainer options"),
])
def test_trainer_option_typos_are_rejected_when_the_config_loads(tmp_path, override, message):
    with pytest.raises(ConfigError) as err:
        _config(**override)
    assert message in str(err.value) and "\n" not in str(err.value)
    toml = tmp_path / "typo.toml"
    toml.write_text('name = "t"\nmethods = ["ppo"]\nenvs = ["crop_verify/FixedObstacles-v0"]\nseeds = 1\n'
                    'steps = 10\n[train_options]\nlearning_rat = 0.001\n')
    with pytest.raises(ConfigError, match=r"typo.toml: 'train_options': unknown trainer options \['learning_rat'\]"):
        load_config(toml)


@pytest.mark.slow
def test_a_second_runner_on_one_runs_dir_is_refused(tmp_path, fakes, capfd):
    from crop_verify import cli as cli_module
    from crop_verify.io import InUseError, locked_dir

    run, logged = fakes
    with locked_dir(tmp_path / "runs", "experiment runner"):
        with pytest.raises(InUseError, match="in use by another experiment runner"):
            run(_config(), tmp_path / "runs")
        config = tmp_path / "c.json"
        config.write_text(json.dumps(_config().to_dict() | {"verification": {}, "evaluation": {}}))
        with pytest.raises(SystemExit) as exc:
            cli_module.main(["experiment", str(config), "--out", str(tmp_path / "runs")])
        err = capfd.readouterr().err
        assert exc.value.code == 2 and err.count("\n") == 1 and "in use by another experiment runner" in err
    assert logged() == [] and not (tmp_path / "runs/experiment.json").exists()
    assert [o.status for o in run(_config(), tmp_path / "runs")] == ["complete"] * 4  # free again


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie nobody reaped yet counts as dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's prctl")
def test_a_sigkilled_runner_takes_its_trainers_with_it(tmp_path, fakes):
    run, logged = fakes
    runner, child = _runner_with_a_slow_trainer(tmp_path)
    assert os.getpgid(child) == child != os.getpgid(runner.pid)  # the trainer leads its own process group
    runner.kill()
    runner.wait(timeout=30)
    deadline = time.monotonic() + 10
    while _alive(child):
        assert time.monotonic() < deadline, "the trainer outlived its SIGKILLed runner"
        time.sleep(0.05)
    [outcome] = run(config_from_dict({"name": "t", "methods": ["ppo_crop"], "envs": ["crop_verify/FixedObstacles-v0"],
                                      "seeds": [0], "steps": 100}), tmp_path / "runs")
    assert outcome.status == "complete" and logged()[-1][-1] == "--resume"


@pytest.mark.slow
def test_corrupt_outputs_are_redone_and_stale_temporaries_removed(tmp_path, fakes):
    run, logged = fakes
    config = _config(methods=["ppo_crop"], seeds=[0])
    [first] = run(config, tmp_path / "runs")
    verification = first.run.dir / "verification.json"
    verification.write_text('{"format": "crop-verify/res')  # truncated
    (first.run.dir / "timing.json").write_text("{")
    stale = [first.run.dir / ".verification.json.abc123.tmp", tmp_path / "runs/.summary.json.x1.tmp"]
    for path in stale:
        path.write_text("half")
    [again] = run(config, tmp_path / "runs")
    assert again.status == "complete" and json.loads(verification.read_text()) == {"step": "verify"}
    assert (first.run.dir / "verification.json.corrupt").read_text().startswith('{"format"')
    assert "verification.json was unreadable" in (first.run.dir / "verify.log").read_text()
    assert not any(p.exists() for p in stale) and len(logged()) == 1  # trained once, not again
    [skipped] = run(config, tmp_path / "runs")
    assert skipped.status == "skipped"


def test_unknown_backend_is_one_line(tmp_path, fakes):
    from crop_verify.backend import BackendError

    run, _ = fakes
    with pytest.raises(BackendError, match="unknown backend 'slurm'"):
        run(_config(), tmp_path / "runs", backend="slurm")
    with pytest.raises(BackendError, match="--address is for the ray backend"):
        run(_config(), tmp_path / "runs", address="auto")
    assert not (tmp_path / "runs").exists()  # refused before the runs dir is touched


@pytest.mark.slow
def test_ray_backend_has_the_local_pools_semantics(tmp_path, fakes, monkeypatch):
    ray = pytest.importorskip("ray")
    run, logged = fakes
    monkeypatch.setenv("FAKE_FAIL_SEED", "1")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        monkeypatch.chdir(tmp_path)  # relative run dirs are resolved against the driver's cwd on the workers
        outcomes = run(_config(), Path("runs"), backend="ray")
        assert [(o.run.label, o.status) for o in outcomes] == [
            ("ppo_crop/FixedObstacles-v0/seed0", "complete"), ("lppo/FixedObstacles-v0/seed0", "complete"),
            ("ppo_crop/FixedObstacles-v0/seed1", "failed"), ("lppo/FixedObstacles-v0/seed1", "failed")]
        assert "exit status 3" in outcomes[2].message and outcomes[0].run.dir == Path("runs/FixedObstacles-v0/"
                                                                                      "ppo_crop/seed0")
        assert (tmp_path / "runs/FixedObstacles-v0/ppo_crop/seed0/verification.json").exists()
    finally:
        ray.shutdown()  # its workers keep the environment they started with
    monkeypatch.delenv("FAKE_FAIL_SEED")
    with monkeypatch.context() as m:
        m.chdir(tmp_path)
        again = run(_config(), Path("runs"), backend="ray", jobs=1)  # starts and stops a local instance itself
        assert not ray.is_initialized()
        assert [o.status for o in again] == ["skipped", "skipped", "complete", "complete"]
        assert [call[-1] for call in logged()[-2:]] == ["--resume", "--resume"]  # the failed runs resumed
        summary = json.loads((tmp_path / "runs/summary.json").read_text())
        assert summary["backend"] == "ray" and len(summary["outcomes"]) == 4


@pytest.mark.slow
def test_progress_in_a_log_is_plain_lines(tmp_path, fakes, capsys):
    trainer, post = tmp_path / "fake_train.py", tmp_path / "fake_post.py"
    run_experiment(_config(), tmp_path / "runs", jobs=2, progress=True, train_command=[sys.executable, str(trainer)],
                   post_command=[sys.executable, str(post)])
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines()[-1].startswith("t: 400/400 step (100 %), ") and "complete=4" in err.splitlines()[-1]
    for run in plan_runs(_config(), tmp_path / "runs"):  # verification and evaluation report as they end
        assert f"{run.label}: verify done in " in err and f"{run.label}: evaluate done in " in err


def test_a_corrupt_experiment_record_is_one_line(tmp_path, fakes):
    run, _ = fakes
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs/experiment.json").write_text("[" * 100_000)
    with pytest.raises(ConfigError, match="experiment.json: not a readable experiment record .*nested too deeply"):
        run(_config(), tmp_path / "runs")


def test_the_training_env_evaluation_refuses_a_dir_outside_the_layout(tmp_path):
    from crop_verify.errors import ConfigError
    from crop_verify.experiment import evaluate_run

    with pytest.raises(ConfigError, match="not a run dir of this experiment"):
        evaluate_run(tmp_path / "elsewhere" / "run", _config(), "evaluate_training")


def test_a_post_step_given_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from crop_verify.experiment.steps import main

    assert main(["evaluate_training", str(tmp_path / "run"), str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("crop_verify.experiment: error: ") and "missing.json" in err and err.count("\n") == 1
