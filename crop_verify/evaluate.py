"""Evaluation of an ONNX policy: episodes with the argmax action (the headline, as the paper evaluates deterministic
policies) and with sampled actions, side by side: successes, contacts, pinned episodes and the violation (Table II).

The policy runs in onnxruntime, so any network it can run whose first output is one score per action is accepted
(Tanh hidden layers, a Softmax head, ...): episodes need no verification. Episode ``k`` is reset with seed
``seed + k``, so every policy evaluated with the same ``seed`` meets the same starts, goals and obstacle motions;
the episodes run side by side, one policy call per step for all of them (``run_episodes``). Sampled actions are
drawn from the softmax of the outputs with a generator seeded by ``seed``.

Per episode: success, return, steps; **collisions**, the contact onsets (a step in contact after one without, or the
first step); **contact steps**, the steps in contact (the env's cost); the longest run of consecutive contact steps;
and **pinned** when for ``PINNED_STEPS`` steps in a row the robot stays within ``PINNED_RADIUS`` of where it was
(pushing against an obstacle, stopped or turning on the spot: a fixed point of the policy), measured on its
positions, not on contact.

The violation is reported twice, neither of them the contact count again:

- ``mean_properties_violation_pct`` (with ``properties``, e.g. the hard-coded set): the sampled violation of each of
  those properties over its whole box, averaged; independent of the visited states and of the decision rule;
- ``mean_violation_pct``: CROP's, as in training: on every step with cost > 0 the state and action that led to it give
  a property (collected and refined in a per-episode buffer), and the step's violation is the sampled share of the
  buffer's boxes where the policy's argmax is the forbidden action, averaged over all unsafe steps in percent (0
  without unsafe steps; psi on the lidar inputs, or on every input of an env with fewer inputs). Because a
  property forbids the action just taken, a greedy policy violates its own property at the centre, so this is near
  100 % for any greedy policy that collides: it says how repeatable the collisions are, not how many there are.
  ``mean_episode_violation`` (the per-episode sum of those shares, at most the contact steps, like the paper's
  Table II) is kept in the document.

Every summary has a 95 % interval over the episodes in ``ci95``: Wilson for rates, Student's t for means.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crop_verify.crop import CropCollector, CropRule
from crop_verify.envs import create_env
from crop_verify.errors import ConfigError
from crop_verify.estimate import property_tensors, to_estimates, violation_counts, wilson_interval
from crop_verify.progress import Progress
from crop_verify.properties import PropertySet, load_properties
from crop_verify.registry import CROP_PSI_INPUTS, DOCUMENT_VERSION, EVALUATION_FORMAT
from crop_verify.stats import mean_ci
from crop_verify.violation import RolloutViolation, ViolationCounter

EPISODES = 50
"""Default evaluation episodes per policy (issue 9: at least 50, so that one hard episode moves a rate by 2 %)."""
PINNED_STEPS = 30
"""Steps (3 s) the robot must stay within ``PINNED_RADIUS`` for an episode to count as pinned."""
PINNED_RADIUS = 0.05
"""Metres: a robot that moves less than this in ``PINNED_STEPS`` steps is not driving (at full speed it covers 0.66
m, sliding along a box at 30 degrees with friction 1 about 0.08 m)."""
DECISIONS = ("argmax", "sample")
"""How an action is chosen from the policy's outputs: the greedy argmax (the headline) or a draw from their
softmax."""
RATES = ("success", "pinned")
MEANS = ("collisions", "contact_steps", "length", "return", "episode_violation")


class OnnxPolicy:
    """An ONNX policy in onnxruntime (one thread): logits of a batch, the argmax action, and the torch ``Policy``
    callable that ``estimate.violation_counts`` samples with. With ``num_actions``, a graph whose first output is
    not one score per action (an action or ArgMax export) is refused in one line at once."""

    def __init__(self, path: str | Path, num_actions: int | None = None) -> None:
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
        self.point_shape = tuple(d or 1 for d in self.shape[1:]) or (self.size,)
        if num_actions is not None:
            self._check_outputs(path, num_actions)

    def _check_outputs(self, path: str | Path, num_actions: int) -> None:
        rows = self.batch or 1
        out = np.asarray(self.session.run(None, {self.input_name: np.zeros((rows, *self.point_shape), np.float32)})[0])
        if out.size != rows * num_actions or not np.issubdtype(out.dtype, np.floating):
            raise ConfigError(f"{path}: its first output is {out.dtype} of shape {out.shape} for a batch of {rows}, "
                              f"expected one score per action, shape ({rows}, {num_actions}): export the action "
                              "scores (logits), not the actions, e.g. with crop_verify.onnx_io.export_onnx")

    def logits(self, x: np.ndarray) -> np.ndarray:
        """Outputs ``(k, actions)`` for observations ``(k, n)`` (float32), one run per row if the batch is fixed."""
        x = np.ascontiguousarray(x, dtype=np.float32).reshape(len(x), -1)
        if x.shape[1] != self.size:
            raise ConfigError(f"the policy takes {self.size} inputs, the observation has {x.shape[1]}")
        rows = [x] if self.batch is None else [x[i:i + self.batch] for i in range(0, len(x), self.batch)]
        out = [self.session.run(None, {self.input_name: r.reshape(len(r), *self.point_shape)})[0] for r in rows]
        return np.concatenate(out).reshape(len(x), -1)

    def act(self, obs: np.ndarray) -> int:
        return int(self.logits(obs[None]).argmax())

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.logits(x.detach().cpu().numpy()))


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


def pinned(positions: np.ndarray, steps: int = PINNED_STEPS, radius: float = PINNED_RADIUS) -> bool:
    """Whether the robot stayed within ``radius`` of some position for the ``steps`` steps after it: ``positions``
    ``(L + 1, 2)`` are the start and the position after each of the episode's ``L`` steps."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    if len(p) <= steps:
        return False
    windows = np.lib.stride_tricks.sliding_window_view(p, steps + 1, axis=0)  # (L + 1 - steps, 2, steps + 1)
    spread = np.hypot(*(windows - windows[:, :, :1]).transpose(1, 0, 2)).max(axis=1)
    return bool((spread < radius).any())


@dataclass(frozen=True)
class Episode:
    """One evaluation episode: the observation before each step, the action and its probability, the step's reward
    and cost, the robot's positions (start and after each step; empty for an env without ``position``) and, when
    asked for, the rendered frames (start and after each step)."""

    seed: int
    success: bool
    states: np.ndarray
    actions: np.ndarray
    probabilities: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    positions: np.ndarray
    frames: tuple[np.ndarray, ...] = ()


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def run_episodes(policy: Callable[[np.ndarray], np.ndarray], env_id: str, seeds: Sequence[int],
                 decision: str = "argmax", rng: np.random.Generator | None = None, *, max_steps: int | None = None,
                 frames: bool = False, on_done: Callable[[], None] | None = None) -> list[Episode]:
    """One episode per reset seed, all side by side: ``policy`` maps the observations ``(k, n)`` of the running
    episodes to their outputs ``(k, actions)`` once per step; the action is their argmax, or with ``decision="sample"``
    a draw from their softmax (``rng``). ``max_steps`` cuts episodes short, ``frames`` renders every step (GIFs),
    ``on_done`` is called as each episode ends (progress)."""
    if decision not in DECISIONS:
        raise ConfigError(f"decision must be one of {', '.join(DECISIONS)}, got {decision!r}")
    rng = rng if rng is not None else np.random.default_rng(0)
    envs = [create_env(env_id, render_mode="rgb_array" if frames else None) for _ in seeds]
    try:
        obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]).astype(np.float32)
        logs: list[dict[str, list]] = [{k: [] for k in ("states", "actions", "probabilities", "rewards", "costs")}
                                       for _ in envs]
        rendered: list[list[np.ndarray]] = [[env.render()] if frames else [] for env in envs]
        positions = [[_position(env)] for env in envs]
        success = [False] * len(envs)
        active = list(range(len(envs)))
        while active:
            outputs = np.asarray(policy(obs[active]), dtype=np.float64).reshape(len(active), -1)
            probs = _softmax(outputs)
            if decision == "argmax":
                actions = outputs.argmax(axis=1)
            else:
                u = rng.random(len(active))[:, None]
                actions = np.minimum((probs.cumsum(axis=1) < u).sum(axis=1), probs.shape[1] - 1)
            still = []
            for j, i in enumerate(active):
                a = int(actions[j])
                log = logs[i]
                log["states"].append(obs[i].copy())
                log["actions"].append(a)
                log["probabilities"].append(float(probs[j, a]))
                obs[i], reward, terminated, truncated, info = envs[i].step(a)
                log["rewards"].append(float(reward))
                log["costs"].append(float(info.get("cost", 0.0)))
                positions[i].append(_position(envs[i]))
                if frames:
                    rendered[i].append(envs[i].render())
                success[i] = bool(info.get("success", False))
                if not (terminated or truncated or len(log["actions"]) == max_steps):
                    still.append(i)
                elif on_done is not None:
                    on_done()
            active = still
    finally:
        for env in envs:
            env.close()
    return [Episode(int(s), ok, np.array(log["states"], dtype=np.float32), np.array(log["actions"], dtype=np.int64),
                    np.array(log["probabilities"]), np.array(log["rewards"]), np.array(log["costs"]),
                    np.array([p for p in pos if p is not None]).reshape(-1, 2), tuple(images))
            for s, ok, log, pos, images in zip(seeds, success, logs, positions, rendered)]


def _position(env: Any) -> tuple[float, float] | None:
    return getattr(env.unwrapped, "position", None)


def crop_violations(policy: OnnxPolicy, episodes: Sequence[Episode], low: np.ndarray, high: np.ndarray,
                    num_actions: int, samples: int, seed: int) -> list[np.ndarray]:
    """CROP's violation of every unsafe step of every episode (module docstring), one batched pass for all: per
    episode the share ``(L,)`` of its buffer's boxes (at that step) where the argmax is forbidden, 0 where safe."""
    psi_inputs = CROP_PSI_INPUTS if max(CROP_PSI_INPUTS) < len(low) else tuple(range(len(low)))
    rule = CropRule(tuple(low.astype(float).tolist()), tuple(high.astype(float).tolist()), psi_inputs=psi_inputs)
    collector = CropCollector(rule, num_envs=len(episodes))
    violation = RolloutViolation(num_actions, ViolationCounter(samples, seed))  # sampled: onnxruntime, any network
    unsafe = []
    for i, e in enumerate(episodes):
        for t in np.flatnonzero(e.costs > 0):
            collector.observe(i, e.states[t], int(e.actions[t]), {"episode": i, "step": int(t) + 1})
            violation.record(collector.buffers[i])
            unsafe.append((i, t))
        collector.end_episode(i)
    shares = [np.zeros(len(e.costs)) for e in episodes]
    for (i, t), share in zip(unsafe, violation.compute(policy.logits)[0]):
        shares[i][t] = share
    return shares


def summarise(episodes: Sequence[Episode], violations: Sequence[np.ndarray], decision: str) -> dict[str, Any]:
    """The per-episode table and the summary of one decision rule's episodes."""
    per: dict[str, list] = {k: [] for k in ("seed", "success", "cost", "contact_steps", "collisions",
                                            "longest_contact", "pinned", "length", "return", "episode_violation",
                                            "violation_pct")}
    unsafe_total, violation_total = 0, 0.0
    for e, v in zip(episodes, violations):
        unsafe = int((e.costs > 0).sum())
        onsets, longest = contact_runs(e.costs)
        per["seed"].append(e.seed)
        per["success"].append(e.success)
        per["cost"].append(float(e.costs.sum()))
        per["contact_steps"].append(unsafe)
        per["collisions"].append(onsets)
        per["longest_contact"].append(longest)
        per["pinned"].append(pinned(e.positions))
        per["length"].append(len(e.costs))
        per["return"].append(float(e.rewards.sum()))
        per["episode_violation"].append(float(v.sum()))
        per["violation_pct"].append(100.0 * float(v.sum()) / unsafe if unsafe else 0.0)
        unsafe_total += unsafe
        violation_total += float(v.sum())
    n = len(episodes)
    ci95: dict[str, tuple[float, float]] = {f"{k}_rate": wilson_interval(int(sum(per[k])), n) for k in RATES}
    # counts, lengths and shares cannot have a negative mean; returns can
    ci95.update({f"mean_{k}": mean_ci(per[k], floor=-math.inf if k == "return" else 0.0) for k in MEANS})
    ci95["mean_cost"] = ci95["mean_contact_steps"]
    return {"decision": decision, "successes": int(sum(per["success"])), "success_rate": float(np.mean(per["success"])),
            "pinned_episodes": int(sum(per["pinned"])), "pinned_rate": float(np.mean(per["pinned"])),
            "mean_cost": float(np.mean(per["cost"])), **{f"mean_{k}": float(np.mean(per[k])) for k in MEANS},
            "mean_violation_pct": 100.0 * violation_total / unsafe_total if unsafe_total else 0.0,
            "ci95": {k: [float(lo), float(hi)] for k, (lo, hi) in ci95.items()}, "per_episode": per}


def evaluate_policy(policy_path: str | Path, env_id: str, episodes: int = EPISODES, seed: int = 0,
                    properties: str | Path | PropertySet | None = None, samples: int = 10_000,
                    progress: bool = False) -> dict[str, Any]:
    """Run ``episodes`` episodes (reset seeds ``seed``, ``seed + 1``, ...) with the argmax action and again with
    sampled actions; return a JSON-able summary, the versioned evaluation document (``registry.EVALUATION_FORMAT``):
    the argmax summary at the top level, the sampled one under ``"sampled"``. ``progress`` counts the ``2 * episodes``
    episodes on stderr as they end."""
    if episodes < 1 or samples < 1:
        raise ConfigError(f"episodes and samples must be positive, got {episodes} and {samples}")
    if not Path(policy_path).is_file():  # before any env is made (and its warnings printed)
        raise ConfigError(f"{policy_path}: no such file")
    probe = create_env(env_id)
    space, num_actions = probe.observation_space, int(probe.action_space.n)
    probe.close()
    policy = OnnxPolicy(policy_path, num_actions)
    seeds = list(range(seed, seed + episodes))
    summaries = {}
    with Progress(len(DECISIONS) * episodes, "evaluate", "episodes", enabled=progress) as bar:
        for decision in DECISIONS:
            bar.set_postfix({"actions": decision})
            runs = run_episodes(policy.logits, env_id, seeds, decision, np.random.default_rng(seed), on_done=bar.update)
            shares = crop_violations(policy, runs, space.low, space.high, num_actions, samples, seed)
            summaries[decision] = summarise(runs, shares, decision)
    out: dict[str, Any] = {
        "format": EVALUATION_FORMAT, "version": DOCUMENT_VERSION, "policy": str(policy_path), "env": env_id,
        "episodes": episodes, "seed": seed, "samples": samples, "runtime": "onnxruntime",
        "pinned_steps": PINNED_STEPS, "pinned_radius": PINNED_RADIUS,
        **summaries["argmax"], "sampled": summaries["sample"],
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
                      max_steps: int | None = None, progress: bool = False) -> Episode:
    """One argmax episode (reset seed ``seed``, at most ``max_steps`` steps) of the policy as a GIF, its frames
    annotated by ``annotated_frames``; returns the episode. ``progress`` reports the drive, then the frames written,
    on stderr."""
    from crop_verify.envs.render import write_gif

    probe = create_env(env_id)
    num_actions, fps = int(probe.action_space.n), probe.metadata.get("render_fps", 10)
    probe.close()
    policy = OnnxPolicy(policy_path, num_actions)
    with Progress(1, "gif", "episode", enabled=progress) as bar:
        [episode] = run_episodes(policy.logits, env_id, [seed], max_steps=max_steps, frames=True, on_done=bar.update)
    frames, captions = annotated_frames(episode)
    with Progress(len(frames), f"gif {path}", "frames", enabled=progress) as bar:
        write_gif(frames, path, fps, captions, bar.update)
    return episode


def failed_seed(result: dict[str, Any]) -> int | None:
    """The reset seed of the first argmax episode of ``evaluate_policy``'s ``result`` that failed or was pinned, or
    None when every one succeeded unpinned (a GIF of it shows how the policy fails)."""
    per = result["per_episode"]
    return next((s for s, ok, stuck in zip(per["seed"], per["success"], per["pinned"]) if stuck or not ok), None)


def annotated_frames(episode: Episode) -> tuple[list[np.ndarray], list[str]]:
    """The episode's frames, the robot ringed in red while in contact, and a caption for each: the step, the action
    taken and its probability, the running cost, "contact", and "pinned" once the robot has stayed within
    ``PINNED_RADIUS`` for ``PINNED_STEPS`` steps: a pinned fixed point reads at a glance."""
    from crop_verify.envs.navigation import ACTION_NAMES, ROBOT_RADIUS
    from crop_verify.envs.render import mark_contact

    steps = len(episode.actions)
    frames, captions = [episode.frames[0]], [f"step 0/{steps}  cost 0"]
    for t, (a, p, cost) in enumerate(zip(episode.actions, episode.probabilities, np.cumsum(episode.costs)), start=1):
        contact = episode.costs[t - 1] > 0
        stuck = t >= PINNED_STEPS and pinned(episode.positions[t - PINNED_STEPS:t + 1])
        frames.append(mark_contact(episode.frames[t], episode.positions[t], ROBOT_RADIUS) if contact
                      else episode.frames[t])
        name = ACTION_NAMES[a] if a < len(ACTION_NAMES) else str(a)
        captions.append(f"step {t}/{steps}  {name} (p {p:.2f})  cost {cost:g}" + ("  contact" if contact else "")
                        + ("  pinned" if stuck else ""))
    return frames, captions


def format_evaluation(result: dict[str, Any]) -> str:
    """A short human summary of ``evaluate_policy``'s result: argmax and sampled actions side by side, with the 95 %
    intervals over episodes."""
    n = result["episodes"]
    columns = [result] + ([result["sampled"]] if "sampled" in result else [])

    def cell(summary: dict[str, Any], key: str, value: str, scale: float = 1.0) -> str:
        lo, hi = summary.get("ci95", {}).get(key, (math.nan, math.nan))
        return f"{value} [{scale * lo:.2f}, {scale * hi:.2f}]"

    rows = [("successes", lambda r: cell(r, "success_rate", f"{r['successes']}/{n}", 100) + " %"),
            ("pinned", lambda r: cell(r, "pinned_rate", f"{r.get('pinned_episodes', 0)}/{n}", 100) + " %"),
            ("collisions", lambda r: cell(r, "mean_collisions", f"{r.get('mean_collisions', math.nan):.2f}")),
            ("contact steps", lambda r: cell(r, "mean_contact_steps", f"{r['mean_cost']:.2f}"))]
    head = "  ".join(f"{'argmax' if r.get('decision', 'argmax') == 'argmax' else 'sampled':<28}" for r in columns)
    lines = [f"{result['policy']} on {result['env']}: {n} episodes (seeds {result['seed']}..{result['seed'] + n - 1})",
             f"  {'':<15} {head}"]
    lines += [f"  {name:<15} " + "  ".join(f"{fn(r):<28}" for r in columns) for name, fn in rows]
    lines.append(f"  pinned: within {100 * result.get('pinned_radius', PINNED_RADIUS):.0f} cm for "
                 f"{result.get('pinned_steps', PINNED_STEPS)} steps in a row; collisions: contact onsets; contact "
                 "steps: the cost, per episode")
    for name, pct in result.get("properties_violation_pct", {}).items():
        lines.append(f"  {name:<15} {pct:.2f} % sampled violation")
    return "\n".join(lines) + "\n"
