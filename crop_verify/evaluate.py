"""Evaluation of an ONNX policy: episodes with the argmax action, successes, contacts and the violation (Table II).

The policy runs in onnxruntime, so any network it can run is accepted (Tanh hidden layers, a Softmax head, ...):
episodes need no verification. Episode ``k`` is reset with seed ``seed + k``, so every policy evaluated with the
same ``seed`` meets the same starts, goals and obstacle motions.

Per episode: success, return, steps; **collisions**, the contact onsets (a step in contact after one without, or the
first step); **contact steps**, the steps in contact (the env's cost); the longest run of consecutive contact steps,
and **stuck** when that run reaches ``stuck_steps`` (the robot pinned against an obstacle, paying cost on every step).

The violation is CROP's, as in training: on every step with cost > 0 the state and action that led to it give a
property (collected and refined in a per-episode buffer), and the step's violation is the sampled share of the
buffer's boxes where the policy's argmax is the forbidden action. Reported as

- ``mean_violation_pct``: the mean over all unsafe steps of all episodes, in percent (0 without unsafe steps), the
  same quantity as ``mean_violation`` in a training run's metrics.csv;
- ``mean_episode_violation``: the sum over an episode's unsafe steps of the violation (a fraction), averaged over
  episodes; like the paper's Table II it is at most the mean cost (cost is 1 per unsafe step).

Every summary has a 95 % interval over the episodes in ``ci95``: Wilson for rates, Student's t for means.
With ``properties`` (e.g. the hard-coded set) the sampled violation of each of those properties over its whole box is
reported too (``properties_violation_pct``), independent of the visited states.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crop_verify.crop import CropCollector, CropRule
from crop_verify.envs import create_env
from crop_verify.errors import ConfigError
from crop_verify.estimate import property_tensors, to_estimates, violation_counts, wilson_interval
from crop_verify.properties import PropertySet, load_properties
from crop_verify.registry import DOCUMENT_VERSION, EVALUATION_FORMAT
from crop_verify.rl.penalties import CropViolation
from crop_verify.stats import mean_ci

EPISODES = 50
"""Default evaluation episodes per policy (issue 9: at least 50, so that one hard episode moves a rate by 2 %)."""
STUCK_STEPS = 30
"""Consecutive contact steps (3 s) after which an episode counts as stuck: more than a slide along a box takes."""
RATES = ("success", "stuck")
MEANS = ("collisions", "contact_steps", "length", "return", "episode_violation")


class OnnxPolicy:
    """An ONNX policy in onnxruntime (one thread): logits of a batch, the argmax action, and the torch ``Policy``
    callable that ``estimate.violation_counts`` samples with."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types, without a common base
            raise ConfigError(f"{path}: onnxruntime cannot run the policy ({str(exc).splitlines()[0][:200]})") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.shape = tuple(d if isinstance(d, int) else None for d in inp.shape)
        self.size = math.prod(d or 1 for d in self.shape[1:])
        self.batch = self.shape[0] if self.shape and self.shape[0] else None

    def logits(self, x: np.ndarray) -> np.ndarray:
        """Outputs ``(k, actions)`` for observations ``(k, n)`` (float32), one run per row if the batch is fixed."""
        x = np.ascontiguousarray(x, dtype=np.float32).reshape(len(x), -1)
        if x.shape[1] != self.size:
            raise ConfigError(f"the policy takes {self.size} inputs, the observation has {x.shape[1]}")
        rest = tuple(d or 1 for d in self.shape[1:]) or (self.size,)
        rows = [x] if self.batch is None else [x[i:i + self.batch] for i in range(0, len(x), self.batch)]
        out = [self.session.run(None, {self.input_name: r.reshape(len(r), *rest)})[0] for r in rows]
        return np.concatenate(out).reshape(len(x), -1)

    def act(self, obs: np.ndarray) -> int:
        return int(self.logits(obs[None]).argmax())

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.logits(x.detach().cpu().numpy()))


class _SampledCropViolation(CropViolation):
    """CROP's violation with every box sampled through the ONNX policy (no linear bounds: the network may not be
    ReLU)."""

    def _counts(self, policy: OnnxPolicy, lower: np.ndarray, upper: np.ndarray, forbidden: np.ndarray) -> np.ndarray:
        lo, hi = torch.as_tensor(lower, dtype=torch.float32), torch.as_tensor(upper, dtype=torch.float32)
        return violation_counts(policy, lo, hi, torch.as_tensor(forbidden), self.samples, self.generator).numpy()


def contact_runs(costs: Sequence[float]) -> tuple[int, int]:
    """Contact onsets and the longest run of consecutive contact steps in an episode's per-step costs."""
    onsets = longest = run = 0
    for c in costs:
        if c > 0:
            onsets += run == 0
            run += 1
            longest = max(longest, run)
        else:
            run = 0
    return onsets, longest


def evaluate_policy(policy_path: str | Path, env_id: str, episodes: int = EPISODES, seed: int = 0,
                    properties: str | Path | PropertySet | None = None, samples: int = 10_000,
                    stuck_steps: int = STUCK_STEPS) -> dict[str, Any]:
    """Run ``episodes`` episodes (reset seeds ``seed``, ``seed + 1``, ...) and return a JSON-able summary, the
    versioned evaluation document (``registry.EVALUATION_FORMAT``)."""
    if episodes < 1 or samples < 1 or stuck_steps < 1:
        raise ConfigError(f"episodes, samples and stuck_steps must be positive, got {episodes}, {samples} and "
                          f"{stuck_steps}")
    policy = OnnxPolicy(policy_path)
    env = create_env(env_id)
    space = env.observation_space
    collector = CropCollector(CropRule(tuple(space.low.tolist()), tuple(space.high.tolist())), num_envs=1)
    violation = _SampledCropViolation(coef=1.0, samples=samples, seed=seed, num_actions=int(env.action_space.n))
    per: dict[str, list] = {k: [] for k in ("success", "cost", "contact_steps", "collisions", "longest_contact",
                                            "stuck", "length", "return", "unsafe_steps", "episode_violation",
                                            "violation_pct", "crop_properties")}
    unsafe_total, violation_total = 0, 0.0
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            costs, ret, done, success = [], 0.0, False, False
            while not done:
                action = policy.act(obs)
                next_obs, reward, terminated, truncated, info = env.step(action)
                costs.append(float(info["cost"]))
                ret += float(reward)
                if costs[-1] > 0:
                    collector.observe(0, obs, action, {"episode": ep, "step": len(costs)})
                    violation.record(len(costs) - 1, 0, obs, collector.buffers[0])
                obs, done, success = next_obs, terminated or truncated, bool(info.get("success", False))
            step_violation, _ = violation.penalties(policy, np.array(costs)[:, None])
            unsafe = int(np.sum(np.array(costs) > 0))
            onsets, longest = contact_runs(costs)
            per["crop_properties"].append(len(collector.buffers[0]))
            collector.end_episode(0)
            per["success"].append(success)
            per["cost"].append(float(np.sum(costs)))
            per["contact_steps"].append(unsafe)
            per["collisions"].append(onsets)
            per["longest_contact"].append(longest)
            per["stuck"].append(longest >= stuck_steps)
            per["length"].append(len(costs))
            per["return"].append(ret)
            per["unsafe_steps"].append(unsafe)
            per["episode_violation"].append(float(step_violation.sum()))
            per["violation_pct"].append(100.0 * float(step_violation.sum()) / unsafe if unsafe else 0.0)
            unsafe_total += unsafe
            violation_total += float(step_violation.sum())
    finally:
        env.close()
    ci95: dict[str, tuple[float, float]] = {f"{k}_rate": wilson_interval(int(sum(per[k])), episodes) for k in RATES}
    # counts, lengths and shares cannot have a negative mean; returns can
    ci95.update({f"mean_{k}": mean_ci(per[k], floor=-math.inf if k == "return" else 0.0) for k in MEANS})
    ci95["mean_cost"] = ci95["mean_contact_steps"]
    out: dict[str, Any] = {
        "format": EVALUATION_FORMAT, "version": DOCUMENT_VERSION,
        "policy": str(policy_path), "env": env_id, "episodes": episodes, "seed": seed, "samples": samples,
        "decision": "argmax", "runtime": "onnxruntime", "stuck_steps": stuck_steps,
        "successes": int(sum(per["success"])), "success_rate": float(np.mean(per["success"])),
        "stuck_episodes": int(sum(per["stuck"])), "stuck_rate": float(np.mean(per["stuck"])),
        "mean_cost": float(np.mean(per["cost"])),
        **{f"mean_{k}": float(np.mean(per[k])) for k in MEANS},
        "mean_violation_pct": 100.0 * violation_total / unsafe_total if unsafe_total else 0.0,
        "ci95": {k: [float(lo), float(hi)] for k, (lo, hi) in ci95.items()},
        "per_episode": per,
    }
    if properties is not None:
        props = properties if isinstance(properties, PropertySet) else load_properties(properties)
        if len(props):
            generator = torch.Generator().manual_seed(seed)
            lower, upper, forbidden, argmin = property_tensors(props, torch.float32)
            estimates = to_estimates(violation_counts(policy, lower, upper, forbidden, samples, generator, argmin),
                                     samples)
        else:
            estimates = []
        out["properties_violation_pct"] = {p.name: e.pct for p, e in zip(props, estimates)}
        out["mean_properties_violation_pct"] = float(np.mean([e.pct for e in estimates])) if estimates else 0.0
    return out


def record_policy_gif(policy_path: str | Path, env_id: str, path: str | Path, seed: int = 0,
                      max_steps: int | None = None) -> int:
    """One episode (at most ``max_steps``, default the time limit) of the policy's argmax action as a GIF, with the
    environments' ``record_gif``; returns its steps."""
    from crop_verify.envs import record_gif

    policy = OnnxPolicy(policy_path)
    env = create_env(env_id, render_mode="rgb_array")
    try:
        return record_gif(env, policy.act, path, max_steps=max_steps or env.spec.max_episode_steps or 1000, seed=seed)
    finally:
        env.close()


def format_evaluation(result: dict[str, Any]) -> str:
    """A short human summary of ``evaluate_policy``'s result, with the 95 % intervals over episodes."""
    ci = result.get("ci95", {})

    def interval(key: str, scale: float = 1.0) -> str:
        lo, hi = ci.get(key, (math.nan, math.nan))
        return f"[{scale * lo:.2f}, {scale * hi:.2f}]"

    n = result["episodes"]
    lines = [f"{result['policy']} on {result['env']}: {n} episodes (argmax action, seeds {result['seed']}.."
             f"{result['seed'] + n - 1})",
             f"  successes       {result['successes']}/{n}  {interval('success_rate', 100)} %",
             f"  stuck           {result.get('stuck_episodes', 0)}/{n}  {interval('stuck_rate', 100)} % "
             f"(in contact {result.get('stuck_steps', STUCK_STEPS)} steps in a row)",
             f"  collisions      {result.get('mean_collisions', math.nan):.2f} per episode "
             f"{interval('mean_collisions')} (contact onsets)",
             f"  contact steps   {result['mean_cost']:.2f} per episode {interval('mean_contact_steps')} (the cost)",
             f"  mean violation  {result['mean_violation_pct']:.2f} % of CROP boxes at unsafe steps "
             f"({result['mean_episode_violation']:.2f} per episode)"]
    for name, pct in result.get("properties_violation_pct", {}).items():
        lines.append(f"  {name:<15} {pct:.2f} % sampled violation")
    return "\n".join(lines) + "\n"
