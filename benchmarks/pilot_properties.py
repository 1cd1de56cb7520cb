"""The hard-coded properties for the -v1 envs: how many collision states each candidate set contains, and the set.

    python benchmarks/pilot_properties.py --policy runs/pilot_v1/ppo_fixed_s100/policy.onnx \
        --policy runs/pilot_v1/ppo_dynamic_s100/policy.onnx --episodes 40
    python benchmarks/pilot_properties.py ... --write crop_verify/data/properties/hardcoded.json

A collision state is the state s_{t-1} before a step with cost (what ppo_violation looks up in the boxes). Each policy
drives its own env (the one named in its run's config.json) with actions sampled from its softmax, as in training.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import crop_verify.envs  # noqa: F401  (registers the ids)
from crop_verify.evaluate import OnnxPolicy
from crop_verify.properties import Property, PropertySet, load_properties, save_properties

N_RAYS = 21
ACTION_NAMES = ("forward", "forward_left", "forward_right", "rotate_left", "rotate_right", "stop")
INPUT_NAMES = (*(f"lidar_{i:02d}" for i in range(N_RAYS)), "goal_distance", "goal_heading")
# name -> (rays of the obstacle, forbidden actions, where); ray i points (i - 10) * 360 / 21 degrees from the heading.
# Names and order are the prior set's (Table I's five, then the three behind).
DIRECTIONS = {
    "P_forward": ((10,), (0, 1, 2), "straight ahead (ray 10)"),
    "P_right": ((6,), (0, 2), "on the right (ray 6, 69 degrees)"),
    "P_left": ((14,), (0, 1), "on the left (ray 14, 69 degrees)"),
    "P_forward_right": ((7,), (0, 2), "ahead on the right (ray 7, 51 degrees)"),
    "P_forward_left": ((13,), (0, 1), "ahead on the left (ray 13, 51 degrees)"),
    "P_back": ((0, 20), (5,), "straight behind (rays 0 and 20, 171 degrees either side)"),
    "P_back_right": ((3,), (5,), "behind on the right (ray 3, 120 degrees)"),
    "P_back_left": ((17,), (5,), "behind on the left (ray 17, 120 degrees)"),
}
WHY = {0: "they move towards it", 5: "an obstacle closing in from behind hits a robot standing still"}


def hardcoded_set(close: float, far: float, free: int = 2) -> PropertySet:
    """One property per direction: the obstacle's rays within ``close``, the ``free`` rays either side unconstrained,
    every other ray at least ``far``; goal inputs unconstrained. Forbids the actions that run into it."""
    props = []
    for name, (rays, forbidden, where) in DIRECTIONS.items():
        lower, upper = [far] * N_RAYS + [0.0, -1.0], [1.0] * (N_RAYS + 2)
        for k in rays:
            for j in range(k - free, k + free + 1):
                lower[j % N_RAYS] = 0.0
        for k in rays:
            upper[k] = close
        what = ", ".join(ACTION_NAMES[a] for a in forbidden)
        props.append(Property(
            name=name, lower=tuple(lower), upper=tuple(upper), forbidden_actions=forbidden,
            description=f"An obstacle is close {where}: within {close} ({close * 3.5:.2f} m from the robot centre), "
                        f"the {free} rays either side free, every other ray at least {far} ({far * 3.5:.2f} m). "
                        f"Forbidden: {what} ({WHY[forbidden[0]]}). Goal inputs unconstrained.",
            source="hardcoded"))
    return PropertySet(N_RAYS + 2, len(ACTION_NAMES), tuple(props), INPUT_NAMES, ACTION_NAMES)


def collision_states(policy_path: str, episodes: int, seed: int) -> tuple[str, np.ndarray, int]:
    """The env of the policy's run, and the states before steps with cost in ``episodes`` sampled episodes."""
    env_id = json.loads((Path(policy_path).parent / "config.json").read_text())["env"]
    policy, env = OnnxPolicy(policy_path), gym.make(env_id)
    rng = np.random.default_rng(seed)
    states, steps = [], 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            logits = policy.logits(obs[None])[0]
            p = np.exp(logits - logits.max())
            action = int(rng.choice(len(p), p=p / p.sum()))
            next_obs, _, terminated, truncated, info = env.step(action)
            if info["cost"] > 0:
                states.append(obs)
            obs, done, steps = next_obs, terminated or truncated, steps + 1
    env.close()
    return env_id, np.array(states), steps


def coverage(props: PropertySet, states: np.ndarray) -> tuple[float, dict[str, float]]:
    """Share of ``states`` inside at least one property's box, and per property."""
    lower, upper = props.boxes()
    inside = np.all((states[:, None, :] >= lower) & (states[:, None, :] <= upper), axis=-1)
    return float(inside.any(axis=1).mean()), {p.name: float(inside[:, i].mean()) for i, p in enumerate(props)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", required=True)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--close", type=float, default=0.06)
    parser.add_argument("--far", type=float, default=0.15)
    parser.add_argument("--write", type=Path)
    args = parser.parse_args()
    data = [collision_states(p, args.episodes, args.seed) for p in args.policy]
    for env_id, states, steps in data:
        print(f"{env_id}: {len(states)} collision states in {steps} steps")
    prior = load_properties("prior_work")
    print("| close | far | " + " | ".join(e.split("/")[1] for e, _, _ in data) + " |")
    print("|---:|---:|" + "---:|" * len(data))
    print("| prior work | | " + " | ".join(f"{100 * coverage(prior, s)[0]:.1f} %" for _, s, _ in data) + " |")
    for close, far in itertools.product((0.05, 0.06, 0.08), (0.1, 0.15, 0.2, 0.3)):
        props = hardcoded_set(close, far)
        print(f"| {close} | {far} | " + " | ".join(f"{100 * coverage(props, s)[0]:.1f} %" for _, s, _ in data) + " |")
    chosen = hardcoded_set(args.close, args.far)
    for env_id, states, _ in data:
        share, per = coverage(chosen, states)
        print(f"chosen (close {args.close}, far {args.far}) on {env_id}: {100 * share:.1f} %; "
              + ", ".join(f"{k} {100 * v:.1f}" for k, v in per.items()))
    if args.write:
        save_properties(chosen, args.write)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
