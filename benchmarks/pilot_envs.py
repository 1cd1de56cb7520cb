"""Random-action statistics of the navigation envs: contact share, success, far rays (the -v1 design measurements).

    python benchmarks/pilot_envs.py --steps 20000
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import crop_verify.envs  # noqa: F401  (registers the ids)

IDS = ("FixedObstacles", "DynamicObstacles", "Evaluation")


def random_stats(env_id: str, steps: int, seed: int) -> dict[str, float]:
    """Uniform random actions for ``steps`` steps: share of steps in contact, episodes, successes, far rays."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    contact = episodes = successes = 0
    far = []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        contact += info["cost"] > 0
        far.append(int((obs[:21] >= 0.95).sum()))
        if terminated or truncated:
            episodes += 1
            successes += bool(info["success"])
            obs, _ = env.reset()
    env.close()
    far = np.array(far)
    return {"contact": contact / steps, "episodes": episodes, "success": successes / max(episodes, 1),
            "far_mean": float(far.mean()), "far_max": int(far.max()), "far_any": float((far > 0).mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    print("| env | steps in contact | episodes | success | rays >= 0.95 per obs: mean / max | obs with one |")
    print("|---|---:|---:|---:|---|---:|")
    for version in ("v0", "v1"):
        for name in IDS:
            s = random_stats(f"crop_verify/{name}-{version}", args.steps, args.seed)
            print(f"| {name}-{version} | {100 * s['contact']:.1f} % | {s['episodes']} | {100 * s['success']:.1f} % | "
                  f"{s['far_mean']:.2f} / {s['far_max']} | {100 * s['far_any']:.1f} % |")


if __name__ == "__main__":
    main()
