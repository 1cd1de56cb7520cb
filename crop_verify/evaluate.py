"""Evaluation of an ONNX policy: episodes with the argmax action, successes, cost and the violation (Table II).

The violation is CROP's, as in training: on every step with cost > 0 the state and action that led to it give a
property (collected and refined in a per-episode buffer), and the step's violation is the sampled share of the
buffer's boxes where the policy's argmax is the forbidden action. Reported as

- ``mean_violation_pct``: the mean over all unsafe steps of all episodes, in percent (0 without unsafe steps), the
  same quantity as ``mean_violation`` in a training run's metrics.csv;
- ``mean_episode_violation``: the sum over an episode's unsafe steps of the violation (a fraction), averaged over
  episodes; like the paper's Table II it is at most the mean cost (cost is 1 per unsafe step).

With ``properties`` (e.g. the hard-coded set) the sampled violation of each of those properties over its whole box is
reported too (``properties_violation_pct``), independent of the visited states.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from crop_verify.crop import CropCollector, CropRule
from crop_verify.estimate import estimate_properties
from crop_verify.onnx_io import load_onnx
from crop_verify.properties import PropertySet, load_properties
from crop_verify.rl.config import ConfigError
from crop_verify.rl.penalties import CropViolation


def _make_env(env_id: str, render_mode: str | None = None) -> gym.Env:
    import crop_verify.envs  # noqa: F401  (registers the navigation environments)

    try:
        return gym.make(env_id, render_mode=render_mode)
    except gym.error.Error:
        raise ConfigError(f"unknown environment {env_id!r}") from None


def _argmax_policy(actor: torch.nn.Module):
    @torch.no_grad()
    def act(obs: np.ndarray) -> int:
        return int(actor(torch.as_tensor(obs, dtype=torch.float32)[None]).argmax())
    return act


def evaluate_policy(policy_path: str | Path, env_id: str, episodes: int = 10, seed: int = 0,
                    properties: str | Path | PropertySet | None = None, samples: int = 10_000) -> dict[str, Any]:
    """Run ``episodes`` episodes (reset seeds ``seed``, ``seed + 1``, ...) and return a JSON-able summary."""
    if episodes < 1 or samples < 1:
        raise ConfigError(f"episodes and samples must be positive, got {episodes} and {samples}")
    net = load_onnx(policy_path)
    actor = net.to_torch(torch.float32)
    act = _argmax_policy(actor)
    env = _make_env(env_id)
    space = env.observation_space
    collector = CropCollector(CropRule(tuple(space.low.tolist()), tuple(space.high.tolist())), num_envs=1)
    violation = CropViolation(coef=1.0, samples=samples, seed=seed, num_actions=int(env.action_space.n))
    per: dict[str, list] = {k: [] for k in ("success", "cost", "length", "return", "unsafe_steps",
                                            "episode_violation", "violation_pct", "crop_properties")}
    unsafe_total, violation_total = 0, 0.0
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            costs, ret, done, success = [], 0.0, False, False
            while not done:
                action = act(obs)
                next_obs, reward, terminated, truncated, info = env.step(action)
                costs.append(float(info["cost"]))
                ret += float(reward)
                if costs[-1] > 0:
                    collector.observe(0, obs, action, {"episode": ep, "step": len(costs)})
                    violation.record(len(costs) - 1, 0, obs, collector.buffers[0])
                obs, done, success = next_obs, terminated or truncated, bool(info.get("success", False))
            step_violation, _ = violation.penalties(actor, np.array(costs)[:, None])
            unsafe = int(np.sum(np.array(costs) > 0))
            per["crop_properties"].append(len(collector.buffers[0]))
            collector.end_episode(0)
            per["success"].append(success)
            per["cost"].append(float(np.sum(costs)))
            per["length"].append(len(costs))
            per["return"].append(ret)
            per["unsafe_steps"].append(unsafe)
            per["episode_violation"].append(float(step_violation.sum()))
            per["violation_pct"].append(100.0 * float(step_violation.sum()) / unsafe if unsafe else 0.0)
            unsafe_total += unsafe
            violation_total += float(step_violation.sum())
    finally:
        env.close()
    out: dict[str, Any] = {
        "policy": str(policy_path), "env": env_id, "episodes": episodes, "seed": seed, "samples": samples,
        "decision": "argmax", "successes": int(sum(per["success"])),
        "success_rate": float(np.mean(per["success"])), "mean_cost": float(np.mean(per["cost"])),
        "mean_violation_pct": 100.0 * violation_total / unsafe_total if unsafe_total else 0.0,
        "mean_episode_violation": float(np.mean(per["episode_violation"])),
        "per_episode": per,
    }
    if properties is not None:
        props = properties if isinstance(properties, PropertySet) else load_properties(properties)
        estimates = estimate_properties(net, props, samples, seed)
        out["properties_violation_pct"] = {p.name: e.pct for p, e in zip(props, estimates)}
        out["mean_properties_violation_pct"] = float(np.mean([e.pct for e in estimates])) if estimates else 0.0
    return out


def record_policy_gif(policy_path: str | Path, env_id: str, path: str | Path, seed: int = 0,
                      max_steps: int | None = None) -> int:
    """One episode (at most ``max_steps``, default the time limit) of the policy's argmax action as a GIF, with the
    environments' ``record_gif``; returns its steps."""
    from crop_verify.envs import record_gif

    env = _make_env(env_id, render_mode="rgb_array")
    try:
        return record_gif(env, _argmax_policy(load_onnx(policy_path).to_torch(torch.float32)), path,
                          max_steps=max_steps or env.spec.max_episode_steps or 1000, seed=seed)
    finally:
        env.close()


def format_evaluation(result: dict[str, Any]) -> str:
    """A short human summary of ``evaluate_policy``'s result."""
    lines = [f"{result['policy']} on {result['env']}: {result['episodes']} episodes (argmax action, seed "
             f"{result['seed']})",
             f"  successes       {result['successes']}/{result['episodes']}",
             f"  mean cost       {result['mean_cost']:.2f}",
             f"  mean violation  {result['mean_violation_pct']:.2f} % of CROP boxes at unsafe steps "
             f"({result['mean_episode_violation']:.2f} per episode)"]
    for name, pct in result.get("properties_violation_pct", {}).items():
        lines.append(f"  {name:<15} {pct:.2f} % sampled violation")
    return "\n".join(lines) + "\n"
