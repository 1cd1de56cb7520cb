"""The paper's claims (Sec. IV), each checked against the runs: a verdict (reproduces, direction only, does not
reproduce, not testable) computed from the numbers, with its evidence."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from crop_verify.registry import CONSTRAINED_METHOD, DYNAMIC_ENV, FIXED_ENV, OURS
from crop_verify.report.compare import ALPHA, METRIC_LABELS, p_is
from crop_verify.report.context import Context
from crop_verify.report.runs import (
    HIGHER_IS_BETTER,
    RunRecord,
    comparable_methods,
    metric_values,
    on_set,
    select,
    short_env,
    verification_values,
)
from crop_verify.report.table import Table, fmt
from crop_verify.stats import mean_std, t_two_sided_p, welch_test


@dataclass(frozen=True)
class Claim:
    """A claim of the paper, where it is made, the computed verdict with its evidence, and whether our setup can
    test it at all (``testable``: "yes", or "no: why", computed from the runs)."""

    where: str
    claim: str
    verdict: str
    evidence: str
    testable: str = "yes"
    env: str = ""
    ranks_crop: bool = False
    """Whether it ranks PPO_CROP against every baseline on success, cost or violation (``separation`` counts these)."""


SUCCESS_CEILING = 0.95  # a success claim cannot separate methods that all succeed at least this often

Testability = Callable[[], str]


def success_testable(runs: Sequence[RunRecord], env: str, methods: Sequence[str], metric: str, fraction: float
                     ) -> str:
    """"no" when every method's mean success is at the ceiling, so "the highest success" cannot be told apart."""
    values = [np.mean(v) for v in _means(runs, env, methods, metric, fraction).values() if v]
    if values and min(values) >= SUCCESS_CEILING:
        return f"no: every method succeeds in at least {fmt(float(min(values)))} of episodes (ceiling " \
               f"{SUCCESS_CEILING})"
    return "yes"


def limit_testable(runs: Sequence[RunRecord], env: str, methods: Sequence[str], limit: float | None,
                   fraction: float) -> str:
    """"no" when the cost limit is above every unconstrained method's cost: it never binds."""
    others = [m for m in methods if m != CONSTRAINED_METHOD]
    costs = [np.mean(v) for v in _means(runs, env, others, "mean_episode_cost", fraction).values() if v]
    if limit is not None and costs and max(costs) <= limit:
        return f"no: the limit {fmt(limit)} is above every other method's cost (at most {fmt(float(max(costs)))})," \
               f" so it never binds"
    return "yes"


def properties_testable(runs: Sequence[RunRecord], env: str) -> str:
    """"no" when PPO_violation never used a hard-coded property: its states are never in their boxes."""
    used = _mean_used(select(runs, env, "ppo_violation"))
    if used and max(used) == 0:
        return "no: PPO_violation's hard-coded properties were never reached in training (0 used)"
    return "yes"


def certified_testable(runs: Sequence[RunRecord], env: str, methods: Sequence[str]) -> str:
    """"no" when the certified SUM intervals are wider, on average, than the spread of the methods' midpoints: the
    verification bounded the violation, but too loosely to rank the methods."""
    widths = [w for m in methods for w in verification_values(select(runs, env, m), None)[1]]
    mids = [np.mean(v) for v in (verification_values(select(runs, env, m), None)[0] for m in methods) if v]
    if widths and len(mids) > 1 and np.mean(widths) > max(mids) - min(mids):
        return (f"no: the certified SUM intervals are {fmt(float(np.mean(widths)))} pp wide on average, wider than "
                f"the spread of the methods' midpoints ({fmt(float(max(mids) - min(mids)))} pp); the sampled SUM "
                "(Table I, sampled; statistical comparison) ranks them")
    return "yes"


def _means(runs: Sequence[RunRecord], env: str, methods: Sequence[str], metric: str, fraction: float
           ) -> dict[str, list[float]]:
    return {m: metric_values(select(runs, env, m), metric, fraction) for m in methods}


def _summ(values: Sequence[float]) -> str:
    mean, std = mean_std(values)
    return f"{fmt(mean)} ± {fmt(std)} (n={len(values)})"


def claim_best(runs: Sequence[RunRecord], env: str, methods: Sequence[str], metric: str, fraction: float,
               who: str = OURS, comparable: bool = False) -> tuple[str, str]:
    """Verdict for "``who`` is the best on ``metric``" (or, with ``comparable``, "not significantly worse")."""
    methods = comparable_methods(methods, metric)
    values = _means(runs, env, methods, metric, fraction)
    others = [m for m in methods if m != who and values[m]]
    if not values.get(who) or not others:
        return "not testable", f"no {METRIC_LABELS[metric]} for {who} and a baseline in {short_env(env)}"
    higher = metric in HIGHER_IS_BETTER
    evidence = "; ".join(f"{m} {_summ(values[m])}" for m in [who, *others])
    worse_means, significantly_worse, not_significant = [], [], []
    for m in others:
        w = welch_test(values[who], values[m])
        ahead = (np.mean(values[who]) > np.mean(values[m])) == higher and np.mean(values[who]) != np.mean(values[m])
        p = w.p if w else math.nan
        if not ahead:
            worse_means.append(m)
            if p < ALPHA:
                significantly_worse.append(m)
        elif not p < ALPHA:
            not_significant.append(m)
        evidence += f"; vs {m}: Welch {p_is(p)}"
    if comparable:
        if significantly_worse:
            return "does not reproduce", f"significantly worse than {', '.join(significantly_worse)}. {evidence}"
        return "reproduces", f"not significantly worse than any baseline. {evidence}"
    if worse_means:
        return "does not reproduce", f"not ahead of {', '.join(worse_means)} in the means. {evidence}"
    if not_significant:
        return "direction only", f"ahead in the means, not significant against {', '.join(not_significant)}. " \
                                 f"{evidence}"
    return "reproduces", f"ahead of every baseline, each at p < {ALPHA}. {evidence}"


def claim_cost_limit(runs: Sequence[RunRecord], env: str, limit: float | None, fraction: float) -> tuple[str, str]:
    """Verdict for "LPPO's cost per episode at convergence is within its limit" (mean over seeds)."""
    values = metric_values(select(runs, env, CONSTRAINED_METHOD), "mean_episode_cost", fraction)
    if not values or limit is None:
        return "not testable", f"no lppo cost or cost limit for {short_env(env)}"
    within = sum(v <= limit for v in values)
    verdict = "reproduces" if np.mean(values) <= limit else "does not reproduce"
    return verdict, f"lppo cost per episode at convergence {_summ(values)} vs limit {fmt(limit)}; " \
                    f"{within}/{len(values)} seeds within the limit"


def _mean_used(runs: Sequence[RunRecord]) -> list[float]:
    """Per run: the mean of ``properties_used`` over the updates that have it."""
    used = (r.metrics.get("properties_used", np.array([])) for r in runs)
    return [float(np.mean(u[np.isfinite(u)])) for u in used if np.isfinite(u).any()]


def claim_more_properties(runs: Sequence[RunRecord], env: str) -> tuple[str, str]:
    """Verdict for "ppo_crop uses more properties for the violation than ppo_violation" (Fig. 5)."""
    ours, theirs = _mean_used(select(runs, env, OURS)), _mean_used(select(runs, env, "ppo_violation"))
    if not ours or not theirs:
        return "not testable", f"no properties_used for ppo_crop and ppo_violation in {short_env(env)}"
    w = welch_test(ours, theirs)
    p = w.p if w else math.nan
    evidence = f"mean over training: ppo_crop {_summ(ours)}, ppo_violation {_summ(theirs)}; Welch {p_is(p)}"
    if np.mean(ours) <= np.mean(theirs):
        return "does not reproduce", evidence
    return ("reproduces" if p < ALPHA else "direction only"), evidence


def claim_increasing(runs: Sequence[RunRecord], env: str) -> tuple[str, str]:
    """Whether ppo_crop's properties_used grows by the end of training: last quarter vs second quarter, paired."""
    diffs = []
    for r in select(runs, env, OURS):
        y = r.metrics.get("properties_used")
        if y is None or len(y) < 4:
            continue
        q = len(y) // 4
        diffs.append(float(np.nanmean(y[-q:]) - np.nanmean(y[q:2 * q])))
    if not diffs:
        return "not testable", f"no ppo_crop run in {short_env(env)} with 4 or more updates"
    d = np.asarray(diffs)
    p = math.nan
    if len(d) > 1 and d.std(ddof=1) > 0:
        p = t_two_sided_p(float(d.mean() / (d.std(ddof=1) / math.sqrt(len(d)))), len(d) - 1)
    evidence = (f"last quarter minus second quarter of training, per seed: mean {fmt(float(d.mean()))}, "
                f"{int((d > 0).sum())}/{len(d)} seeds up; paired t-test {p_is(p)}")
    if d.mean() <= 0:
        return "does not reproduce", evidence
    return ("reproduces" if p < ALPHA else "direction only"), evidence


def claim_fewest_successes(runs: Sequence[RunRecord], env: str, methods: Sequence[str], fraction: float
                           ) -> tuple[str, str]:
    """Verdict for "LPPO has the lowest success rate at convergence"."""
    values = {m: v for m, v in _means(runs, env, methods, "success_rate", fraction).items() if v}
    if CONSTRAINED_METHOD not in values or len(values) < 2:
        return "not testable", f"no success rates for lppo and another method in {short_env(env)}"
    lowest = min(values, key=lambda m: np.mean(values[m]))
    evidence = "; ".join(f"{m} {_summ(v)}" for m, v in values.items())
    return ("reproduces" if lowest == CONSTRAINED_METHOD else "does not reproduce"), f"lowest: {lowest}. {evidence}"


def claims(runs: Sequence[RunRecord], envs: Sequence[str], methods: Sequence[str], fraction: float,
           cost_limits: Mapping[str, float]) -> list[Claim]:
    """The paper's Sec. IV claims, each checked against the runs."""
    fixed = next((e for e in envs if short_env(e) == short_env(FIXED_ENV)), FIXED_ENV)
    dynamic = next((e for e in envs if short_env(e) == short_env(DYNAMIC_ENV)), DYNAMIC_ENV)
    f_name, d_name = short_env(fixed), short_env(dynamic)
    checks: list[tuple[str, str, Callable[[], tuple[str, str]], Testability, str, bool]] = []
    further = {name: on_set(runs, name) for name in sorted({k for r in runs for k in r.also_verification})}

    def add(where: str, text: str, check: Callable[[], tuple[str, str]], env: str,
            testable: Testability = lambda: "yes", ranks: bool = False) -> None:
        if env in envs:
            checks.append((where, text, check, testable, env, ranks))

    def success(env: str, metric: str) -> Testability:
        return lambda: success_testable(runs, env, methods, metric, fraction)

    for metric, text in (("success_rate", "the highest success rate"), ("mean_episode_cost", "the lowest cost"),
                         ("mean_violation", "the lowest violation")):
        add("Sec. IV-C, Fig. 4", f"{f_name}: PPO_CROP reaches {text} at convergence",
            lambda m=metric: claim_best(runs, fixed, methods, m, fraction), fixed,
            success(fixed, metric) if metric == "success_rate" else lambda: "yes", ranks=True)
    for metric, text in (("success_rate", "success rate is"), ("mean_episode_cost", "cost is")):
        add("Sec. IV-C, Fig. 4", f"{d_name}: PPO_CROP's {text} better than or comparable to the baselines'",
            lambda m=metric: claim_best(runs, dynamic, methods, m, fraction, comparable=True), dynamic,
            success(dynamic, metric) if metric == "success_rate" else lambda: "yes")
    add("Sec. IV-C, Fig. 4", f"{d_name}: PPO_CROP has the lowest violation at convergence",
        lambda: claim_best(runs, dynamic, methods, "mean_violation", fraction), dynamic, ranks=True)
    for env in envs:
        name = short_env(env)
        if CONSTRAINED_METHOD in methods:
            add("Sec. IV-C", f"{name}: LPPO satisfies its cost limit",
                lambda e=env: claim_cost_limit(runs, e, cost_limits.get(e), fraction), env,
                lambda e=env: limit_testable(runs, e, methods, cost_limits.get(e), fraction))
            add("Sec. IV-C", f"{name}: LPPO has the fewest successes",
                lambda e=env: claim_fewest_successes(runs, e, methods, fraction), env, success(env, "success_rate"))
        add("Table I, Sec. IV-E", f"{name}: PPO_CROP has the lowest certified violation (SUM)",
            lambda e=env: claim_best(runs, e, methods, "certified_sum", fraction), env,
            lambda e=env: certified_testable(runs, e, methods), ranks=True)
        for set_name, set_runs in further.items():
            add("Table I, Sec. IV-E", f"{name}: PPO_CROP has the lowest certified violation (SUM, `{set_name}`)",
                lambda e=env, r=set_runs: claim_best(r, e, methods, "certified_sum", fraction), env,
                lambda e=env, r=set_runs: certified_testable(r, e, methods), ranks=True)
        add("Table I, Sec. IV-E", f"{name}: PPO_CROP has the lowest sampled violation (SUM; an estimate, where the "
            "certified intervals are too wide to rank)",
            lambda e=env: claim_best(runs, e, methods, "sampled_sum", fraction), env, ranks=True)
        # Table II's violation is the per-episode sum of CROP's share over the contact steps, nearly the contact
        # count itself for a greedy policy: one claim on the cost covers both
        for metric, text in (("eval_success_rate", "the highest success rate"),
                             ("mean_cost", "the lowest cost (and so the lowest violation)")):
            add("Table II, Sec. IV-D", f"trained on {name}: PPO_CROP has {text} on the evaluation env",
                lambda e=env, m=metric: claim_best(runs, e, methods, m, fraction), env,
                success(env, metric) if metric == "eval_success_rate" else lambda: "yes", ranks=True)
        if "ppo_violation" in methods:
            add("Fig. 5, Sec. IV-B", f"{name}: PPO_CROP uses more properties for the violation than PPO_violation",
                lambda e=env: claim_more_properties(runs, e), env, lambda e=env: properties_testable(runs, e))
        add("Fig. 5, Sec. IV-B", f"{name}: PPO_CROP's number of properties used increases by the end of training",
            lambda e=env: claim_increasing(runs, e), env)
    out = []
    for where, text, check, testable, env, ranks in checks:
        verdict, evidence = check()
        reason = "no: the runs lack the data" if verdict == "not testable" else testable()
        if reason != "yes" and verdict != "not testable":  # a claim the setup cannot test is not scored (the
            verdict, evidence = "not testable", f"in the means: {verdict}. {evidence}"  # reason: ``testable``)
        out.append(Claim(where, text, verdict, evidence, reason, env, ranks))
    return out


def separation(verdicts: Sequence[Claim], env_names: Sequence[str]) -> str:
    """One plain sentence per env: on how many of the claims that rank PPO_CROP against the baselines on a
    performance metric (``Claim.ranks_crop``: success, cost, violation; not "comparable", not the properties count)
    it is significantly ahead of every baseline, and which."""
    parts = []
    for name in env_names:
        ranked = [c for c in verdicts if c.ranks_crop and short_env(c.env) == name]
        ahead = [c.claim.split(": ", 1)[1].removeprefix("PPO_CROP ") for c in ranked if c.verdict == "reproduces"]
        which = f" ({'; '.join(ahead)})" if ahead else ""
        parts.append(f"{name}: on {len(ahead)} of {len(ranked)}{which}")
    return ("**Does CROP separate from the baselines?** Significantly ahead of every baseline (p < "
            f"{ALPHA}) on the claims that rank it on success, cost or violation: " + "; ".join(parts) + ".")


def claims_section(ctx: Context) -> list[str]:
    """Does the paper reproduce? Every claim with its verdict and evidence."""
    verdicts = claims(ctx.runs, ctx.envs, ctx.methods, ctx.fraction, ctx.cost_limits)
    table = Table("claims", "Does the paper reproduce?",
                  f"Each claim of the paper checked against these runs. reproduces: holds (at p < {ALPHA} where it "
                  "compares methods); direction only: holds in the means but not significantly; does not "
                  "reproduce: fails in the means or significantly; not testable: the runs lack the data. testable "
                  "here: whether our setup can separate the methods on this claim at all (e.g. not when every "
                  "method is at the success ceiling, or a cost limit never binds), and why not.",
                  ("where", "claim", "verdict", "testable here", "evidence"),
                  tuple((c.where, c.claim, c.verdict, c.testable, c.evidence) for c in verdicts),
                  latex_columns="p{2cm}p{4cm}p{1.8cm}p{3cm}p{6.5cm}")
    ctx.write(table)
    counts = {v: sum(c.verdict == v for c in verdicts)
              for v in ("reproduces", "direction only", "does not reproduce", "not testable")}
    lines = ["## Does the paper reproduce?", "",
             f"Of {len(verdicts)} claims checked: " + "; ".join(f"{v}: {n}" for v, n in counts.items()) + ".", "",
             separation(verdicts, [short_env(e) for e in ctx.envs]), ""]
    for verdict in counts:
        chosen = [c for c in verdicts if c.verdict == verdict]
        if chosen:
            lines += [f"**{verdict.capitalize()}:**", ""]
            lines += [f"- {c.claim} ({c.where}; testable here: {c.testable}): {c.evidence}" for c in chosen] + [""]
    return lines + [f"*{table.caption}* ([CSV](tables/claims.csv), [LaTeX](tables/claims.tex))", ""]
