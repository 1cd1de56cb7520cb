"""The report, built from synthetic run dirs generated here (clearly fixtures, not trained policies)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import make_result

from crop_verify.estimate import Estimate, wilson_interval
from crop_verify.experiment import config_from_dict, run_dir
from crop_verify.io import atomic_write_json
from crop_verify.properties import load_properties
from crop_verify.registry import EXPERIMENT_FILE
from crop_verify.registry import METHODS as REGISTRY_METHODS
from crop_verify.report import (
    SECTIONS,
    Context,
    ReportError,
    Stat,
    build_report,
    claim_best,
    claim_cost_limit,
    claim_increasing,
    comparisons,
    consistency_rows,
    curve,
    holm,
    load_runs,
    table_evaluation,
    table_verification,
)
from crop_verify.report.assemble import header_section
from crop_verify.report.sweep import sweep_section
from crop_verify.results import results_document

REPO = Path(__file__).resolve().parent.parent
FIXED, DYNAMIC = "crop_verify/FixedObstacles-v0", "crop_verify/DynamicObstacles-v0"
METHODS = tuple(m for m in REGISTRY_METHODS if m != "ppo")  # the protocol's methods
COLUMNS = ("update", "env_steps", "episodes", "success_rate", "mean_episode_cost", "mean_violation", "properties_used",
           "buffer_size", "lambda", "policy_loss", "value_loss", "entropy", "steps_per_s")
# method -> (final success, final cost, final violation %, certified violation % per property, eval successes)
EFFECT = {"ppo_cost": (0.7, 4.0, 6.0, 0.5, 8.0), "ppo_violation": (0.72, 3.5, 2.0, 0.4, 8.1),
          "ppo_crop": (0.9, 2.0, 0.5, 0.1, 9.0), "lppo": (0.4, 4.5, 5.0, 0.45, 4.0)}


def make_runs(root: Path, seeds: int = 4, updates: int = 40, envs=(FIXED, DYNAMIC), methods=METHODS,
              broken_estimate: bool = False) -> Path:
    """Synthetic run dirs with every file the runner and the trainer write; seeded."""
    rng = np.random.default_rng(0)
    props_path = REPO / "properties/hardcoded.json"
    props = load_properties(props_path)
    config = config_from_dict({"name": "synthetic", "methods": list(methods), "envs": list(envs), "seeds": seeds,
                               "steps": updates * 512, "cost_limits": {e: {FIXED: 5, DYNAMIC: 12}[e] for e in envs}})
    atomic_write_json(root / EXPERIMENT_FILE, {"format": "crop-verify/experiment", "version": 1,
                                               "command": "crop-verify experiment synthetic.toml --out runs",
                                               "config": config.to_dict()})
    t = np.arange(1, updates + 1) / updates
    for env in envs:
        for method in methods:
            success, cost, violation, certified, evaluated = EFFECT[method]
            for seed in range(seeds):
                d = run_dir(root, env, method, seed)
                d.mkdir(parents=True)
                used = 3 + 0.1 * rng.normal(size=updates) if method == "ppo_violation" else (
                    20 + 30 * t + rng.normal(size=updates) if method == "ppo_crop" else np.zeros(updates))
                rows = np.column_stack([
                    np.arange(1, updates + 1), 512 * np.arange(1, updates + 1) + seed, np.arange(updates) * 4,
                    success * t + 0.03 * rng.normal(size=updates), cost / t ** 0.3 + 0.2 * rng.normal(size=updates),
                    violation / t ** 0.3 + 0.2 * rng.normal(size=updates), used, np.full(updates, 5),
                    np.zeros(updates), np.zeros(updates), np.zeros(updates), np.zeros(updates),
                    np.full(updates, 900.0)])
                rows[:2, 3:5] = np.nan  # no episode has ended yet: the trainer leaves these cells empty
                with (d / "metrics.csv").open("w", newline="") as f:
                    writer = csv.writer(f)
                    writer.writerow(COLUMNS)
                    writer.writerows([["" if math.isnan(v) else v for v in row] for row in rows.tolist()])
                (d / "policy.onnx").write_bytes(f"fake {env} {method} {seed}".encode())
                verified, estimates = [], []
                for p in props:
                    mid = max(0.0, certified + 0.05 * rng.normal())
                    width = 0.02
                    lo, hi = max(0.0, mid - width / 2), mid + width / 2
                    verified.append(make_result(p.name, lo, hi))
                    samples = 100_000
                    pct = 50.0 if broken_estimate else min(100.0, max(0.0, (lo + hi) / 2 + 0.005 * rng.normal()))
                    k = round(pct * samples / 100)
                    ci = wilson_interval(k, samples)
                    estimates.append(Estimate(k, samples, 100 * k / samples, (100 * ci[0], 100 * ci[1])))
                atomic_write_json(d / "verification.json",
                                  results_document(d / "policy.onnx", props_path, props, verified, estimates))
                atomic_write_json(d / "evaluation.json", {
                    "env": "crop_verify/Evaluation-v0", "episodes": 10,
                    "successes": (n := int(np.clip(round(evaluated + rng.normal()), 0, 10))), "success_rate": n / 10,
                    "mean_cost": cost + 0.3 * rng.normal(), "mean_episode_violation": cost * 0.8 + 0.3 * rng.normal(),
                    "mean_violation_pct": violation + 0.3 * rng.normal()})
                atomic_write_json(d / "evaluation_training.json", {  # in distribution: every method drives
                    "env": env, "episodes": 10, "successes": 10 - seed % 2, "success_rate": 1 - seed % 2 / 10,
                    "mean_cost": 12.0 if method == "ppo_violation" else 1.0, "pinned_rate": 0.0,
                    "mean_episode_violation": 0.5, "mean_violation_pct": 1.0})
                atomic_write_json(d / "timing.json", {"train": 100.0 + seed, "verify": 20.0, "evaluate": 5.0,
                                                  "evaluate_training": 3.0})
                (d / "done").write_text("")
    atomic_write_json(root / "summary.json", {"jobs": 2, "wall_seconds": 600.0, "outcomes": [
        {"status": "complete"}] * (len(envs) * len(methods) * seeds)})
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return make_runs(tmp_path_factory.mktemp("runs"))


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "synthetic"
    return build_report(runs, out, command="crop-verify report runs --out reports/synthetic")


@pytest.mark.slow
def test_load_runs_reads_the_layout(runs):
    records = load_runs(runs)
    assert len(records) == 2 * 4 * 4 and all(r.done for r in records)
    assert [r.method for r in records[:8]] == ["ppo_cost"] * 8
    assert records[0].env == FIXED and records[0].metrics["env_steps"][0] == 512
    assert records[0].verification["results"][0]["name"] == "P_forward"


@pytest.mark.slow
def test_table_one_cells_sum_row_and_width(runs):
    table = table_verification(load_runs(runs), FIXED, METHODS)
    assert table.header == ("property", *(f"{m} (n=4)" for m in METHODS))
    assert [row[0] for row in table.rows][-1] == "SUM" and len(table.rows) == 9
    sums = table.rows[-1][1:]
    assert [c.bold for c in sums] == [False, False, True, False]
    assert sums[2].width == pytest.approx(8 * 0.02, rel=0.05)
    first = table.rows[0][3]
    assert isinstance(first, Stat) and len(first.values) == 4 and first.mean == pytest.approx(0.1, abs=0.05)
    md = table.markdown()
    assert "| SUM |" in md and "**" in md and " ± " in md and "[0.02]" in md
    tex = table.latex()
    assert tex.count("\\toprule") == 1 and "\\textbf{" in tex and "$\\pm$" in tex and "P\\_forward" in tex
    rows = list(csv.reader(table.csv().splitlines()))
    assert rows[0][:5] == ["property", "ppo_cost (n=4) mean", "ppo_cost (n=4) std", "ppo_cost (n=4) n",
                           "ppo_cost (n=4) width"]
    assert float(rows[-1][9]) == pytest.approx(sums[2].mean)


@pytest.mark.slow
def test_report_files(report):
    out = report.parent
    text = report.read_text()
    for heading in ("## Commands", "## Table I", "## Table II", "## Fig. 4", "## Fig. 5", "## Sampled vs certified",
                    "## Statistical comparison", "## Does the paper reproduce?"):
        assert heading in text
    assert "crop-verify experiment synthetic.toml --out runs" in text
    assert "crop-verify report runs --out reports/synthetic" in text
    for name in ("table1_FixedObstacles", "table1_DynamicObstacles", "table2_evaluation", "table2b_training_env",
                 "sampled_vs_certified", "comparisons", "claims", "runs", "timing", "paper_vs_runs"):
        assert (out / "tables" / f"{name}.csv").stat().st_size > 0
        tex = (out / "tables" / f"{name}.tex").read_text().splitlines()
        assert tex[1].startswith("\\begin{tabular}") and all(line.isascii() for line in tex[1:]), name
    for name in ("fig4_training", "fig5_properties_used"):
        assert (out / "figures" / f"{name}.png").stat().st_size > 10_000
        assert (out / "figures" / f"{name}.pdf").read_bytes().startswith(b"%PDF")
        assert f"](figures/{name}.png)" in text
    assert not list(out.rglob("*.tmp"))


@pytest.mark.slow
def test_table_two_b_reads_each_runs_own_training_env(runs):
    records = load_runs(runs)
    own = table_evaluation(records, [FIXED, DYNAMIC], METHODS, in_distribution=True)
    assert own.name == "table2b_training_env" and "their own training env" in own.caption
    success = own.rows[0][2]  # FixedObstacles, ppo_cost: 10, 9, 10, 9 of 10 over seeds 0-3
    assert isinstance(success, Stat) and success.mean == pytest.approx(0.95)
    headline = table_evaluation(records, [FIXED, DYNAMIC], METHODS)  # Table II itself still reads evaluation.json
    assert headline.rows[0][2].mean != pytest.approx(0.95) and "Evaluation-v0" in headline.caption


@pytest.mark.slow
def test_the_driving_bar_names_the_methods_that_meet_all_three_means(runs, report):
    from dataclasses import replace

    from crop_verify.report.tables import driving_line

    own = [replace(r, evaluation=r.training_evaluation) for r in load_runs(runs)]
    line = driving_line(own, FIXED, METHODS)  # ppo_violation has 12 contact steps per episode: above 10
    assert line == ("- Trained on FixedObstacles: 3 of 4 methods: ppo_cost (0.95, 1.00, 0.00 %); ppo_crop (0.95, "
                    "1.00, 0.00 %); lppo (0.95, 1.00, 0.00 %).")
    assert "0 of 0 methods." in driving_line(load_runs(runs), FIXED, METHODS)  # evaluation.json has no pinned rate
    assert "**Which methods drive on their training env?**" in report.read_text()


@pytest.mark.slow
def test_claims_are_computed(report, runs):
    text = report.read_text()
    section = text.split("## Does the paper reproduce?")[1]
    assert "FixedObstacles: PPO_CROP reaches the highest success rate at convergence (Sec. IV-C, Fig. 4; testable " \
        "here: yes): ahead of every" in section
    assert "FixedObstacles: LPPO satisfies its cost limit" in section
    rows = list(csv.DictReader((report.parent / "tables/claims.csv").open()))
    verdicts = {r["claim"]: r["verdict"] for r in rows}
    assert all(r["testable here"] == "yes" or r["testable here"].startswith("no: ") for r in rows)
    assert verdicts["FixedObstacles: PPO_CROP has the lowest certified violation (SUM)"] == "reproduces"
    assert verdicts["FixedObstacles: LPPO has the fewest successes"] == "reproduces"
    assert verdicts["FixedObstacles: PPO_CROP uses more properties for the violation than PPO_violation"] == \
        "reproduces"
    assert verdicts["FixedObstacles: PPO_CROP's number of properties used increases by the end of training"] == \
        "reproduces"


@pytest.mark.slow
def test_claims_that_fail_say_so(tmp_path):
    records = load_runs(make_runs(tmp_path, seeds=3, envs=(FIXED,)))
    verdict, evidence = claim_best(records, FIXED, METHODS, "success_rate", 0.1, who="lppo")
    assert verdict == "does not reproduce" and "not ahead of ppo_cost, ppo_violation, ppo_crop" in evidence
    verdict, _ = claim_cost_limit(records, FIXED, 1.0, 0.1)
    assert verdict == "does not reproduce"
    assert claim_best(records, DYNAMIC, METHODS, "success_rate", 0.1)[0] == "not testable"
    assert claim_increasing([r for r in records if r.method != "ppo_crop"], FIXED)[0] == "not testable"
    verdict, evidence = claim_best(records, FIXED, METHODS, "success_rate", 0.1, who="ppo_violation",
                                   comparable=True)
    assert verdict == "does not reproduce" and "significantly worse than" in evidence


@pytest.mark.slow
def test_comparisons_welch_bootstrap_and_holm(runs):
    comps = comparisons(load_runs(runs), [FIXED], METHODS, 0.1)
    # ppo_violation's training violation is on other properties: not compared; these evaluation files have no
    # collisions, pinned share or sampled episodes, so those five metrics are skipped
    assert len(comps) == 8 * 3 - 1
    sampled = next(c for c in comps if c.metric == "sampled_sum" and c.baseline == "ppo_cost")
    assert sampled.diff == pytest.approx(8 * (0.1 - 0.5), abs=0.4) and sampled.better
    assert not any(c.metric == "mean_violation" and c.baseline == "ppo_violation" for c in comps)
    summed = next(c for c in comps if c.metric == "certified_sum" and c.baseline == "ppo_cost")
    assert summed.diff == pytest.approx(8 * (0.1 - 0.5), abs=0.4) and summed.better and summed.p < 1e-4
    assert summed.ci[0] <= summed.diff <= summed.ci[1]
    assert all(c.p_holm >= c.p for c in comps)
    assert holm([0.01, 0.04, math.nan, 0.03]) == pytest.approx([0.03, 0.06, math.nan, 0.06], nan_ok=True)


@pytest.mark.slow
def test_sampled_vs_certified(runs, tmp_path):
    rows = consistency_rows(load_runs(runs))
    assert len(rows) == 32 * 8 and sum(r["overlap"] for r in rows) > 0.9 * len(rows)
    broken = make_runs(tmp_path / "broken", seeds=2, envs=(FIXED,), methods=("ppo_crop",), broken_estimate=True)
    bad = consistency_rows(load_runs(broken))
    assert not any(r["overlap"] or r["inside"] for r in bad) and min(r["distance"] for r in bad) > 40
    text = build_report(broken, tmp_path / "out").read_text()
    assert "**16 disagree beyond sampling error**" in text


@pytest.mark.slow
def test_curve_mean_and_band(runs):
    records = [r for r in load_runs(runs) if r.env == FIXED and r.method == "ppo_crop"]
    x, mean, std = curve(records, "success_rate", window=1)
    assert x[0] == 512 + 3 and x[-1] == 40 * 512 and len(x) == 200
    assert mean[-1] == pytest.approx(0.9, abs=0.05) and np.all(std[np.isfinite(mean)] >= 0)
    assert np.isnan(mean[0]) and np.isfinite(mean[x >= 3 * 512 + 3]).all()
    _, smoothed, _ = curve(records, "success_rate", window=5)
    assert np.isfinite(smoothed[x >= 3 * 512 + 3]).all()


@pytest.mark.slow
def test_incomplete_runs_are_left_out_and_empty_dirs_refused(tmp_path):
    root = make_runs(tmp_path / "r", seeds=2, envs=(FIXED,), methods=("ppo_crop", "ppo_cost"))
    (run_dir(root, FIXED, "ppo_crop", 1) / "done").unlink()
    text = build_report(root, tmp_path / "out").read_text()
    assert "3 complete runs of 4 found" in text and "| FixedObstacles | ppo_crop | 1/2 |" in text
    with pytest.raises(ReportError, match="no run dirs"):
        build_report(tmp_path / "empty", tmp_path / "out2")
    with pytest.raises(ReportError, match="need 0 < fraction <= 1"):
        build_report(root, tmp_path / "out3", fraction=0.0)


@pytest.mark.slow
def test_build_report_walks_the_sections_it_is_given(runs, tmp_path):
    def note(ctx: Context) -> list[str]:
        return [f"{len(ctx.runs)} runs in {len(ctx.envs)} envs", ""]

    text = build_report(runs, tmp_path / "out", sections=(header_section, note)).read_text()
    assert text.startswith("# Report: synthetic") and text.endswith("32 runs in 2 envs\n")
    assert "## Table I" not in text and not (tmp_path / "out" / "tables").exists()
    assert SECTIONS[0] is header_section and len(SECTIONS) == len(set(SECTIONS))


@pytest.mark.slow
def test_report_without_experiment_record(tmp_path):
    root = make_runs(tmp_path / "r", seeds=2, envs=(FIXED,), methods=("ppo_crop", "lppo"))
    (root / EXPERIMENT_FILE).unlink()
    text = build_report(root, tmp_path / "out").read_text()
    assert "the experiment command was not recorded" in text
    rows = {r["claim"]: r for r in csv.DictReader((tmp_path / "out/tables/claims.csv").open())}
    assert rows["FixedObstacles: LPPO satisfies its cost limit"]["verdict"] == "not testable"


@pytest.mark.slow
def test_cli_report(runs, tmp_path):
    from click.testing import CliRunner

    from crop_verify.cli import cli

    out = tmp_path / "rep"
    result = CliRunner().invoke(cli, ["report", str(runs), "--out", str(out), "--window", "3"])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == str(out / "report.md")
    assert f"crop-verify report {runs} --out {out} --window 3 --fraction 0.1" in (out / "report.md").read_text()
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(cli, ["report", str(empty), "--out", str(out)])
    assert bad.exit_code == 2 and "no run dirs" in bad.output


@pytest.mark.slow
def test_wall_time_section(report):
    text = report.read_text().split("\n## Wall time\n")[1].split("\n## Does")[0]
    assert "processed 32 of 32 runs in 10.0 min with 2 at once" in text
    assert ("| FixedObstacles | ppo_cost | 4 | 101.50 ± 1.29 | 20.00 ± 0.00 | 5.00 ± 0.00 | 3.00 ± 0.00 | "
            "129.50 ± 1.29 |") in text
    assert "| all | sum (hours) | 32 | 0.90 | 0.18 | 0.04 | 0.03 | 1.15 |" in text


@pytest.mark.slow
def test_paper_numbers_beside_the_runs(report, runs):
    text = report.read_text().split("### The paper's numbers beside these runs")[1]
    assert "| Table I SUM (5 properties) | FixedObstacles | ppo_crop | 1.74 |" in text
    assert "| Table II success rate | trained on DynamicObstacles | lppo | 0.40 ± 0.09 |" in text
    five = table_verification(load_runs(runs), FIXED, METHODS)
    rows = {row[0]: row for row in five.rows}
    expected = sum(rows[p][3].mean for p in ("P_forward", "P_right", "P_left", "P_forward_right", "P_forward_left"))
    [line] = [x for x in text.splitlines() if x.startswith("| Table I SUM (5 properties) | FixedObstacles | ppo_crop")]
    assert line.split(" | ")[4].split(" ± ")[0] == f"{expected:.2f}"


@pytest.mark.slow
def test_a_further_property_set_gets_its_own_table_one(tmp_path):
    root = make_runs(tmp_path / "r", seeds=2, envs=(FIXED,), methods=("ppo_crop", "lppo"))
    for doc in root.glob("*/*/seed*/verification.json"):
        (doc.parent / "verification_prior_work.json").write_text(doc.read_text())
    text = build_report(root, tmp_path / "out").read_text()
    assert "### Table I (FixedObstacles)" in text and "### Table I (FixedObstacles, prior_work)" in text
    assert "Certified violation (%) of each property of `prior_work`" in text
    assert (tmp_path / "out/tables/table1_FixedObstacles_prior_work.csv").is_file()
    assert "PPO_CROP has the lowest certified violation (SUM, `prior_work`)" in text
    assert "midpoints; of `prior_work`" in text  # the paper's Table I beside the prior-work set's


def test_the_paper_table_one_is_set_beside_the_prior_work_set(tmp_path):
    """The paper's Table I SUM is over prior work's properties: with a prior_work document, ours is its SUM."""
    from crop_verify.report.runs import RunRecord
    from crop_verify.report.tables import table_paper

    def doc(pct: float) -> dict:
        return {"results": [{"name": n, "violation_lower_pct": pct, "violation_upper_pct": pct,
                             "violation_pct": pct} for n in ("P_forward", "P_right", "P_left", "P_forward_right",
                                                             "P_forward_left")]}

    runs = [RunRecord("ppo_crop", "crop_verify/FixedObstacles-v1", s, tmp_path, True, verification=doc(50.0),
                      also_verification={"prior_work": doc(1.0)}) for s in range(2)]
    row = table_paper(runs, ["crop_verify/FixedObstacles-v1"], ["ppo_crop"]).rows[0]
    assert row[4].values == (5.0, 5.0) and row[5] == "3.26"



def test_testability_is_computed_from_the_runs(tmp_path):
    """A success claim is not testable when every method is at the ceiling; a cost limit that no method's cost
    reaches never binds; PPO_violation with no property ever used cannot be compared on properties."""
    from crop_verify.report.claims import limit_testable, properties_testable, success_testable
    from crop_verify.report.runs import RunRecord

    def record(method: str, seed: int, success: float, cost: float, used: float) -> RunRecord:
        series = np.full(20, 1.0)
        return RunRecord(method, FIXED, seed, tmp_path, True, {"success_rate": series * success,
                                                                "mean_episode_cost": series * cost,
                                                                "properties_used": series * used})

    methods = ("ppo_cost", "ppo_violation", "lppo")
    at_ceiling = [record(m, s, 0.99, 3.0, 0.0) for m in methods for s in range(3)]
    assert success_testable(at_ceiling, FIXED, methods, "success_rate", 0.1).startswith("no: every method")
    assert limit_testable(at_ceiling, FIXED, methods, 12.0, 0.1).startswith("no: the limit 12")
    assert properties_testable(at_ceiling, FIXED).startswith("no: PPO_violation")
    spread = [record(m, s, 0.5 + 0.1 * k, 20.0, 2.0) for k, m in enumerate(methods) for s in range(3)]
    assert success_testable(spread, FIXED, methods, "success_rate", 0.1) == "yes"
    assert limit_testable(spread, FIXED, methods, 12.0, 0.1) == "yes"
    assert properties_testable(spread, FIXED) == "yes"


def test_certified_sum_is_untestable_when_its_intervals_are_wider_than_the_spread(tmp_path):
    """Certified SUMs [0, 100] per property cannot rank methods whose midpoints differ by a few pp; the sampled
    table still does."""
    from crop_verify.report.claims import certified_testable
    from crop_verify.report.runs import RunRecord
    from crop_verify.report.tables import table_sampled

    def record(method: str, seed: int, lower: float, upper: float, sampled: float) -> RunRecord:
        rows = [{"name": f"P{i}", "violation_lower_pct": lower, "violation_upper_pct": upper,
                 "violation_pct": (lower + upper) / 2, "sampled_violation_pct": sampled, "samples": 1000}
                for i in range(2)]
        return RunRecord(method, FIXED, seed, tmp_path, True, verification={"results": rows})

    wide = [record(m, s, 0.0, 100.0 - k, 40.0 + 10 * k) for k, m in enumerate(("ppo_cost", "ppo_crop"))
            for s in range(2)]
    assert certified_testable(wide, FIXED, ("ppo_cost", "ppo_crop")).startswith("no: the certified SUM intervals")
    narrow = [record(m, s, 10.0 * k, 10.0 * k + 0.5, 10.0 * k) for k, m in enumerate(("ppo_cost", "ppo_crop"))
              for s in range(2)]
    assert certified_testable(narrow, FIXED, ("ppo_cost", "ppo_crop")) == "yes"
    table = table_sampled(wide, FIXED, ("ppo_cost", "ppo_crop"))
    assert [row[0] for row in table.rows] == ["P0", "P1", "SUM"]
    assert table.rows[-1][1].values == (80.0, 80.0) and table.rows[-1][2].values == (100.0, 100.0)
    assert "1,000 uniform points" in table.caption


def test_an_untestable_claim_is_counted_as_not_testable_and_table_one_bolds_only_what_it_ranks(tmp_path):
    """A certified SUM claim whose intervals are wider than the methods' spread is "not testable" in the verdict
    (not "direction only"), the sampled SUM claim scores it instead, Table I's SUM row has no bold, and the
    evaluation's violation (the per-episode sum, nearly the contact count) is not a claim of its own."""
    from crop_verify.report.claims import claims
    from crop_verify.report.runs import RunRecord

    def record(method: str, seed: int, lower: float, upper: float, sampled: float) -> RunRecord:
        rows = [{"name": f"P{i}", "violation_lower_pct": lower, "violation_upper_pct": upper,
                 "violation_pct": (lower + upper) / 2, "sampled_violation_pct": sampled + seed, "samples": 1000}
                for i in range(2)]
        return RunRecord(method, FIXED, seed, tmp_path, True, verification={"results": rows},
                         evaluation={"success_rate": 0.5, "mean_cost": 3.0 + seed, "mean_episode_violation": 3.0})

    methods = ("ppo_cost", "ppo_crop")
    wide = [record(m, s, 0.0, 100.0 - k, 40.0 - 30 * k) for k, m in enumerate(methods) for s in range(3)]
    verdicts = {c.claim: c for c in claims(wide, [FIXED], methods, 0.1, {})}
    certified = verdicts["FixedObstacles: PPO_CROP has the lowest certified violation (SUM)"]
    assert certified.verdict == "not testable" and certified.testable.startswith("no: the certified SUM intervals")
    assert "in the means: direction only" in certified.evidence or "in the means: reproduces" in certified.evidence
    assert "certified SUM intervals" not in certified.evidence  # the reason is said once, under "testable here"
    sampled = next(c for name, c in verdicts.items() if "lowest sampled violation (SUM" in name)
    assert sampled.verdict == "reproduces" and sampled.testable == "yes"
    assert not any("lowest violation on the evaluation env" in name for name in verdicts)
    assert any("the lowest cost (and so the lowest violation) on the evaluation env" in name for name in verdicts)
    table = table_verification(wide, FIXED, methods)
    assert not any(cell.bold for cell in table.rows[-1][1:]) and "none in bold" in table.caption
    narrow = [record(m, s, 10.0 * (1 - k), 10.0 * (1 - k) + 0.5, 10.0) for k, m in enumerate(methods)
              for s in range(3)]
    table = table_verification(narrow, FIXED, methods)
    assert [cell.bold for cell in table.rows[-1][1:]] == [False, True] and "lowest in bold" in table.caption


def make_sweep(root: Path, cells: dict[tuple[str, float], tuple[float, float]]) -> Path:
    """Synthetic pilot runs: ``cells[(method, coefficient)] = (final success, final cost)``; NaN: the reference."""
    for i, ((method, coef), (success, cost)) in enumerate(cells.items()):
        d = root / f"run{i}"
        d.mkdir(parents=True)
        options = {"method": method, "env": FIXED, "seed": 101, "cost_coef": 1.0, "violation_coef": 1.0}
        if method == "ppo_cost":
            options["cost_coef"] = coef
        elif method != "ppo":
            options["violation_coef"] = coef
        atomic_write_json(d / "config.json", {"format": "crop-verify/train-config", "version": 1, **options})
        with (d / "metrics.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(("update", "env_steps", "success_rate", "mean_episode_cost", "mean_violation"))
            writer.writerows([(u, 512 * u, success * u / 20, cost, "") for u in range(1, 21)])
        (d / "done").write_text("")
    return root


def test_sweep_section_picks_by_the_rule(tmp_path):
    from crop_verify.report.sweep import load_sweep, picks, table_sweep

    sweep = make_sweep(tmp_path / "sweep", {
        ("ppo", math.nan): (0.8, 19.0),
        ("ppo_cost", 0.3): (0.7, 7.0), ("ppo_cost", 1.0): (0.5, 4.0), ("ppo_cost", 3.0): (0.2, 3.0),
        ("ppo_crop", 0.3): (0.8, 9.0), ("ppo_crop", 1.0): (0.66, 6.0), ("ppo_crop", 3.0): (0.3, 10.0)})
    runs = load_sweep(sweep)
    assert [(s.method, s.coefficient) for s in runs][1:4] == [("ppo_cost", 0.3), ("ppo_cost", 1.0), ("ppo_cost", 3.0)]
    # the last 10 % of 20 updates are the last 2: success * (19.5 / 20); the floor is 0.75 * 0.78
    assert picks(runs, 0.1) == {(FIXED, "ppo_cost"): 0.3, (FIXED, "ppo_crop"): 1.0}
    rows = table_sweep(runs, 0.1).rows
    assert [row[2] for row in rows if row[-1] == "yes"] == ["cost_coef 0.3", "violation_coef 1"]
    without_reference = [s for s in runs if s.method != "ppo"]
    assert picks(without_reference, 0.1) == {}


@pytest.mark.slow
def test_sweep_section_in_the_report(tmp_path):
    sweep = make_sweep(tmp_path / "sweep", {("ppo", math.nan): (0.8, 19.0), ("ppo_cost", 0.3): (0.7, 7.0),
                                            ("ppo_cost", 3.0): (0.2, 3.0)})
    out = tmp_path / "report"
    runs = make_runs(tmp_path / "runs", seeds=1, updates=10, envs=(FIXED,), methods=("ppo_cost",))
    text = build_report(runs, out, sections=(sweep_section,), sweep_dir=sweep).read_text()
    assert "## Penalty coefficients" in text and (out / "figures" / "sweep.png").stat().st_size > 0
    assert sum(row.endswith(",yes") for row in (out / "tables" / "sweep.csv").read_text().splitlines()) == 1
    assert build_report(runs, out, sections=(sweep_section,)).read_text().strip() == ""


def test_sweep_without_the_coefficient_is_refused(tmp_path):
    from crop_verify.report.sweep import load_sweep

    d = tmp_path / "sweep" / "bad"
    d.mkdir(parents=True)
    atomic_write_json(d / "config.json", {"method": "ppo_cost", "env": FIXED, "seed": 1})
    (d / "metrics.csv").write_text("update\n1\n")
    (d / "done").write_text("")
    with pytest.raises(ReportError, match="coefficient"):
        load_sweep(tmp_path / "sweep")
    with pytest.raises(ReportError, match="no such sweep directory"):
        load_sweep(tmp_path / "missing")
    (d / "config.json").write_text("{")
    with pytest.raises(ReportError, match="config.json"):
        load_sweep(tmp_path / "sweep")


def test_separation_counts_only_significant_wins_on_performance_claims():
    from crop_verify.report.claims import Claim, separation

    verdicts = [
        Claim("Table II", "trained on FixedObstacles: PPO_CROP has the lowest cost on the evaluation env",
              "reproduces", "ppo_crop 1 (n=3); vs ppo_cost: Welch p = 0.01", env=FIXED, ranks_crop=True),
        Claim("Sec. IV-C", "FixedObstacles: PPO_CROP reaches the highest success rate", "direction only",
              "ppo_crop 0.9 (n=3); vs ppo_cost: Welch p = 0.2", env=FIXED, ranks_crop=True),
        Claim("Sec. IV-C", "FixedObstacles: PPO_CROP's cost is better than or comparable to the baselines'",
              "reproduces", "not significantly worse; vs ppo_cost: Welch p = 0.5", env=FIXED),
        Claim("Fig. 5, Sec. IV-B", "FixedObstacles: PPO_CROP uses more properties", "reproduces", "Welch p < 0.001",
              env=FIXED),
        Claim("Sec. IV-C", "DynamicObstacles: PPO_CROP reaches the lowest cost", "does not reproduce",
              "vs ppo_cost: Welch p < 0.001", env=DYNAMIC, ranks_crop=True),
    ]
    text = separation(verdicts, ["FixedObstacles", "DynamicObstacles"])
    assert "FixedObstacles: on 1 of 2 (has the lowest cost on the evaluation env)" in text
    assert "DynamicObstacles: on 0 of 1." in text
