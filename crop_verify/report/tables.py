"""Tables I (certified violation per property) and II (evaluation), and the paper's numbers beside these runs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from crop_verify.registry import DYNAMIC_ENV, FIXED_ENV
from crop_verify.report.context import Context
from crop_verify.report.runs import (
    EVAL_FIELDS,
    EVAL_METRICS,
    HIGHER_IS_BETTER,
    PAPER_EVAL_METRICS,
    RunRecord,
    env_id,
    metric_values,
    on_set,
    property_names,
    sampled_values,
    select,
    short_env,
    verification_values,
)
from crop_verify.report.table import Cell, Stat, Table, bold_best, fmt
from crop_verify.stats import mean_ci


def table_verification(runs: Sequence[RunRecord], env: str, methods: Sequence[str], set_name: str = "") -> Table:
    """Table I for ``env``: certified violation per property and method, and the SUM row; with ``set_name``, of
    that further property set (``verification_<set_name>.json``) instead of the main one."""
    runs = on_set(runs, set_name)
    groups = {m: select(runs, env, m) for m in methods}
    rows: list[tuple[Cell, ...]] = []
    ranked = False
    for prop in [*property_names(runs), None]:
        cells = [Stat(tuple(v), float(np.mean(w)) if w else None) for v, w in
                 (verification_values(groups[m], prop) for m in methods)]
        if prop is None:
            ranked = intervals_rank(cells)
            cells = bold_best(cells, False) if ranked else cells
        rows.append(("SUM" if prop is None else prop, *cells))
    n = {m: sum(r.verification is not None for r in groups[m]) for m in methods}
    which = f"property of `{set_name}`" if set_name else "hard-coded property"
    best = "lowest in bold" if ranked else ("none in bold: the certified intervals are wider than the spread of the "
                                            "methods' midpoints, so they do not rank the methods (the sampled table "
                                            "below does)")
    return Table(f"table1_{short_env(env)}" + (f"_{set_name}" if set_name else ""),
                 f"Table I ({short_env(env)}" + (f", {set_name})" if set_name else ")"),
                 f"Certified violation (%) of each {which} at convergence: midpoint of the certified "
                 "interval, mean ± std over seeds; in brackets the mean width (upper - lower) of the certified "
                 "interval, so each run's true value lies within ± width/2 of its midpoint. SUM: per-seed sum over "
                 f"the properties; {best}.",
                 ("property", *(f"{m} (n={n[m]})" for m in methods)), tuple(rows), (len(rows) - 1,))


def intervals_rank(cells: Sequence[Stat]) -> bool:
    """Whether certified intervals can rank the methods: their mean width (the bracket of each cell) is at most the
    spread of the methods' mean midpoints."""
    mids = [float(np.mean(c.values)) for c in cells if c.values]
    widths = [c.width for c in cells if c.width is not None]
    return len(mids) > 1 and bool(widths) and float(np.mean(widths)) <= max(mids) - min(mids)


def table_sampled(runs: Sequence[RunRecord], env: str, methods: Sequence[str], set_name: str = "") -> Table:
    """Table I's companion for ``env``: the sampled estimate of each property's violation that the verification
    recorded beside the certified interval (where that interval is too wide to rank the methods)."""
    runs = on_set(runs, set_name)
    groups = {m: select(runs, env, m) for m in methods}
    samples = next((row.get("samples") for r in runs if r.verification for row in r.verification["results"]), None)
    rows: list[tuple[Cell, ...]] = []
    for prop in [*property_names(runs), None]:
        cells = [Stat(tuple(sampled_values(groups[m], prop))) for m in methods]
        rows.append(("SUM" if prop is None else prop, *(bold_best(cells, False) if prop is None else cells)))
    n = {m: len(sampled_values(groups[m], None)) for m in methods}
    which = f"property of `{set_name}`" if set_name else "hard-coded property"
    points = f"{samples:,} uniform points" if samples else "uniform points"
    return Table(f"table1s_{short_env(env)}" + (f"_{set_name}" if set_name else ""),
                 f"Table I, sampled ({short_env(env)}" + (f", {set_name})" if set_name else ")"),
                 f"Sampled violation (%) of each {which} at convergence ({points} per property, the estimate "
                 "recorded beside the certified interval; an estimate, not a bound): mean ± std over seeds. SUM: "
                 "per-seed sum over the properties; lowest in bold.",
                 ("property", *(f"{m} (n={n[m]})" for m in methods)), tuple(rows), (len(rows) - 1,))


def evaluation_stat(runs: Sequence[RunRecord], metric: str) -> Stat:
    """One Table II cell: the per-seed values with a 95 % interval, Student's t over seeds, or for a single seed
    the interval over its episodes that ``evaluate`` recorded (none for older evaluation files)."""
    values = tuple(metric_values(runs, metric, 1.0))
    if len(values) > 1:
        return Stat(values, ci=mean_ci(values))
    *parent, key = EVAL_FIELDS.get(metric, metric).split(".")
    summaries = [r.evaluation.get(parent[0], {}) if parent else r.evaluation for r in runs if r.evaluation]
    ci = next((s.get("ci95", {}).get(key) for s in summaries if s.get("ci95", {}).get(key)), None)
    return Stat(values, ci=tuple(ci) if values and ci else None)


def table_evaluation(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str],
                     in_distribution: bool = False) -> Table:
    """Table II: evaluation-env successes, collisions, contact, pinned episodes and violation per training env and
    method, greedy (argmax) and with sampled actions, each with a 95 % interval; ``in_distribution``: the same
    episodes on each run's training env instead (Table II-b, from ``evaluation_training.json``)."""
    if in_distribution:
        runs = [replace(r, evaluation=r.training_evaluation) for r in runs]
    rows: list[tuple[Cell, ...]] = []
    rules = []
    first = next((r.evaluation for r in runs if r.evaluation), {})
    env_name = str(first.get("env", "the evaluation env"))
    episodes = first.get("episodes")
    steps, radius = first.get("pinned_steps"), first.get("pinned_radius")
    for env in envs:
        rules.append(len(rows))
        columns = []
        for metric in EVAL_METRICS:
            cells = [evaluation_stat(select(runs, env, m), metric) for m in methods]
            columns.append(bold_best(cells, metric in HIGHER_IS_BETTER))
        for i, m in enumerate(methods):
            n = sum(r.evaluation is not None for r in select(runs, env, m))
            rows.append((short_env(env), f"{m} (n={n})", *(col[i] for col in columns)))
    per = f" ({episodes} episodes per policy, the same seeds for every method)" if episodes else ""
    pinned = (f"the robot stays within {fmt(100 * radius)} cm for {steps} steps in a row" if steps and radius
              else "the robot stops moving")
    where = "their own training env (in distribution)" if in_distribution else env_name
    return Table("table2b_training_env" if in_distribution else "table2_evaluation",
                 "Table II-b (on the training env)" if in_distribution else "Table II (evaluation)",
                 f"Policies trained on each env, evaluated on {where}{per}, first with the argmax action (the "
                 "paper's deterministic evaluation; the headline), then the same episodes with actions sampled "
                 "from the policy: success rate; per episode the collisions (contact onsets) and the steps in "
                 f"contact (the cost); the share of pinned episodes ({pinned}: a fixed point of the policy); and "
                 "CROP's violation per unsafe step in percent (training's metric; a greedy policy violates its own "
                 "property at the state it collided from, so this is high for every method that collides and says "
                 "how repeatable the collisions are, not how many). Mean over seeds with its 95 % interval "
                 "(Student's t over seeds; with one seed, over its episodes); best in bold.",
                 ("trained on", "method", *EVAL_METRICS.values()), tuple(rows), tuple(rules[1:]))


DRIVING_BAR = {"eval_success_rate": 0.8, "mean_cost": 10.0, "pinned_rate": 0.05}
"""Greedy evaluation means a method must reach to count as driving: success at least 0.8, at most 10 steps in contact
per episode and at most 5 % pinned episodes (issue 16's bar, set from the paper's Table II: 0.82-0.88 and 1.8-2.4)."""


def bar_text(where: str) -> str:
    """The heading sentence of ``driving_line``'s list, the bar read from ``DRIVING_BAR``."""
    bar = DRIVING_BAR
    return (f"**Which methods drive on {where}?** Those whose greedy means over seeds reach at least "
            f"{fmt(bar['eval_success_rate'])} success, at most {fmt(bar['mean_cost'])} steps in contact per episode "
            f"and at most {fmt(100 * bar['pinned_rate'])} % pinned episodes (each given with its three means):")


def driving_line(runs: Sequence[RunRecord], env: str, methods: Sequence[str]) -> str:
    """Which methods trained on ``env`` meet ``DRIVING_BAR`` with their mean over seeds of ``runs``' evaluations, of
    those evaluated on all three."""
    def means(m: str) -> dict[str, float]:
        return {k: float(np.mean(v)) for k in DRIVING_BAR if (v := metric_values(select(runs, env, m), k, 1.0))}

    def meets(values: dict[str, float]) -> bool:
        return values["eval_success_rate"] >= DRIVING_BAR["eval_success_rate"] \
            and all(values[k] <= DRIVING_BAR[k] for k in ("mean_cost", "pinned_rate"))

    evaluated = {m: v for m in methods if len(v := means(m)) == len(DRIVING_BAR)}  # older files lack pinned_rate
    passing = [f"{m} ({fmt(v['eval_success_rate'])}, {fmt(v['mean_cost'])}, {fmt(100 * v['pinned_rate'])} %)"
               for m, v in evaluated.items() if meets(v)]
    return (f"- Trained on {short_env(env)}: {len(passing)} of {len(evaluated)} methods"
            + (f": {'; '.join(passing)}." if passing else "."))


def failed_everywhere(runs: Sequence[RunRecord], env: str, methods: Sequence[str]) -> list[int]:
    """The evaluation episode seeds that every evaluated greedy policy trained on ``env`` failed, over all methods
    and seeds (none without evaluations)."""
    tables = [r.evaluation["per_episode"] for m in methods for r in select(runs, env, m)
              if r.evaluation and "seed" in r.evaluation.get("per_episode", {})]
    if not tables:
        return []
    failed = None
    for per in tables:
        seeds = {s for s, ok in zip(per["seed"], per["success"]) if not ok}
        failed = seeds if failed is None else failed & seeds
    return sorted(failed or ())


PRIOR_WORK = "prior_work"
"""The shipped set with the paper's (prior work's) property definitions: its Table I is the paper's Table I."""

# The paper's numbers (Sec. IV), quoted to set these runs beside them. Table I covers the five properties of prior
# work, named here as in properties/hardcoded.json (P_up, P_right, P_left, P_up-right, P_up-left); its SUM has no std.
PAPER_PROPERTIES = ("P_forward", "P_right", "P_left", "P_forward_right", "P_forward_left")
PAPER_TABLE_I_SUM = {DYNAMIC_ENV: {"ppo_cost": 2.17, "ppo_crop": 1.66, "ppo_violation": 1.83, "lppo": 2.03},
                     FIXED_ENV: {"ppo_cost": 2.58, "ppo_crop": 1.74, "ppo_violation": 1.89, "lppo": 2.22}}
# Table II's successes are out of 10 episodes, given here as rates.
PAPER_TABLE_II = {"ppo_cost": {"eval_success_rate": (0.84, 0.15), "mean_cost": (2.4, 0.5),
                               "mean_episode_violation": (2.1, 0.5)},
                  "ppo_crop": {"eval_success_rate": (0.88, 0.08), "mean_cost": (1.8, 0.9),
                               "mean_episode_violation": (1.3, 0.6)},
                  "ppo_violation": {"eval_success_rate": (0.82, 0.06), "mean_cost": (84.9, 28.6),
                                    "mean_episode_violation": (79.7, 30.7)},
                  "lppo": {"eval_success_rate": (0.40, 0.09), "mean_cost": (2.1, 1.6),
                           "mean_episode_violation": (1.8, 1.3)}}


def table_paper(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str]) -> Table:
    """The paper's Table I SUM (its five properties) and Table II beside the same quantities of these runs."""
    rows: list[tuple[Cell, ...]] = []
    prior = any(PRIOR_WORK in r.also_verification for r in runs)
    table_i_runs, table_i_set = (on_set(runs, PRIOR_WORK), f"`{PRIOR_WORK}`") if prior else (runs, "the main set")
    for env in envs:
        for m in methods:
            paper = PAPER_TABLE_I_SUM.get(env_id(f"{short_env(env)}-v0"), {}).get(m)
            if paper is not None:
                ours = verification_values(select(table_i_runs, env, m), PAPER_PROPERTIES)[0]
                rows.append(("Table I SUM (5 properties)", short_env(env), m, fmt(paper), Stat(tuple(ours)),
                             fmt(float(np.mean(ours)) - paper) if ours else "-"))
    rules = [len(rows)] if rows else []
    for env in envs:
        for m in methods:
            for metric, (mean, std) in PAPER_TABLE_II.get(m, {}).items():
                ours = metric_values(select(runs, env, m), metric, 1.0)
                label = EVAL_METRICS.get(metric) or PAPER_EVAL_METRICS[metric]
                rows.append((f"Table II {label}", f"trained on {short_env(env)}", m,
                             f"{fmt(mean)} ± {fmt(std)}", Stat(tuple(ours)),
                             fmt(float(np.mean(ours)) - mean) if ours else "-"))
    return Table("paper_vs_runs", "The paper's numbers beside these runs",
                 "Table I: the paper's SUM of certified violation (%) over the five properties of prior work (no std "
                 f"given) and these runs' SUM over the same five (midpoints; of {table_i_set}). Table II: the "
                 "paper's evaluation numbers (training env not stated) and these runs' per training env. Mean ± std "
                 "over seeds.",
                 ("quantity", "env", "method", "paper", "these runs", "difference"), tuple(rows), tuple(rules))


def table_i_section(ctx: Context) -> list[str]:
    """Table I per env, for the main property set and each further one."""
    lines = ["## Table I: certified violation at convergence", ""]
    if not any(r.verification for r in ctx.runs):
        return [*lines, "No run has a verification.json yet.", ""]
    for set_name in ["", *sorted({k for r in ctx.runs for k in r.also_verification})]:
        for env in ctx.envs:
            lines += ctx.table(table_verification(ctx.runs, env, ctx.methods, set_name))
            lines += ctx.table(table_sampled(ctx.runs, env, ctx.methods, set_name))
    return lines


def table_ii_section(ctx: Context) -> list[str]:
    """Table II over every training env."""
    lines = ["## Table II: evaluation", ""]
    if not any(r.evaluation for r in ctx.runs):
        return [*lines, "No run has an evaluation.json yet.", ""]
    lines += [obstacles_line(ctx.envs, next(str(r.evaluation["env"]) for r in ctx.runs if r.evaluation)), ""]
    lines += ctx.table(table_evaluation(ctx.runs, ctx.envs, ctx.methods))
    for env in ctx.envs:
        seeds = failed_everywhere(ctx.runs, env, ctx.methods)
        lines.append(f"- Trained on {short_env(env)}: episodes failed by every greedy policy (all methods and "
                     f"seeds): {', '.join(map(str, seeds)) if seeds else 'none'}.")
    where = next(str(r.evaluation["env"]) for r in ctx.runs if r.evaluation)
    lines += ["", bar_text(short_env(where)), "", *(driving_line(ctx.runs, env, ctx.methods) for env in ctx.envs),
              ""]
    own = [replace(r, evaluation=r.training_evaluation) for r in ctx.runs]
    if any(r.evaluation for r in own):
        lines += ["The same episode seeds on each policy's own training env: what it learned, apart from how it "
                  "generalises to the evaluation layout.", ""]
        lines += ctx.table(table_evaluation(ctx.runs, ctx.envs, ctx.methods, in_distribution=True))
        lines += [bar_text("their training env"), "", *(driving_line(own, env, ctx.methods) for env in ctx.envs), ""]
    return lines


def obstacles_line(envs: Sequence[str], evaluation_env: str) -> str:
    """What each training env and the evaluation env contain, from their layouts."""
    from crop_verify.envs.layouts import LAYOUTS
    from crop_verify.registry import ENV_IDS

    def contents(env: str) -> str:
        layout = LAYOUTS[ENV_IDS[env][0]]
        parts = [f"{len(layout.boxes)} static boxes" if layout.boxes else "no boxes",
                 f"{layout.n_cylinders} moving cylinders" if layout.n_cylinders else "no cylinders"]
        return f"{short_env(env)}: " + " and ".join(parts)

    known = [e for e in [*envs, evaluation_env] if e in ENV_IDS]
    return ("What the policies meet (besides the arena's walls): " + "; ".join(contents(e) for e in known) + ". "
            "A policy trained on an env without boxes (or cylinders) meets them for the first time in evaluation.")


def paper_section(ctx: Context) -> list[str]:
    """The paper's numbers beside these runs."""
    return ctx.table(table_paper(ctx.runs, ctx.envs, ctx.methods))
