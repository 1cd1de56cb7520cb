"""Random-action statistics of the navigation envs: contact share, success, far rays (the -v1 design measurements);
with ``--policy``, the argmax actions and far rays of trained policies on their own envs.

    python benchmarks/pilot_envs.py --steps 20000
    python benchmarks/pilot_envs.py --policy models/ppo_crop_fixed.onnx=crop_verify/FixedObstacles-v0 \
        --policy runs/pilot_v1/ppo_fixed_s100/policy.onnx=crop_verify/FixedObstacles-v1 --episodes 20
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


def policy_stats(policy_path: str, env_id: str, episodes: int, seed: int) -> dict[str, float]:
    """Argmax episodes of an ONNX policy: share of each action, success, rays >= 0.95 per visited observation."""
    from crop_verify.evaluate import OnnxPolicy

    policy, env = OnnxPolicy(policy_path), gym.make(env_id)
    actions, far, successes = [], [], 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            actions.append(policy.act(obs))
            far.append(int((obs[:21] >= 0.95).sum()))
            obs, _, terminated, truncated, info = env.step(actions[-1])
            done = terminated or truncated
        successes += bool(info["success"])
    env.close()
    shares = np.bincount(actions, minlength=6) / len(actions)
    return {"shares": shares, "success": successes / episodes, "far_mean": float(np.mean(far)),
            "far_any": float(np.mean(np.array(far) > 0))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--policy", action="append", default=[], help="POLICY.onnx=ENV_ID")
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    if args.policy:
        print("| policy | env | forward | arcs | rotations | stop | success | rays >= 0.95: mean / obs with one |")
        print("|---|---|---:|---:|---:|---:|---:|---|")
        for spec in args.policy:
            path, env_id = spec.split("=")
            s = policy_stats(path, env_id, args.episodes, args.seed)
            a = 100 * s["shares"]
            print(f"| {path} | {env_id.split('/')[1]} | {a[0]:.0f} % | {a[1] + a[2]:.0f} % | {a[3] + a[4]:.0f} % | "
                  f"{a[5]:.0f} % | {100 * s['success']:.0f} % | {s['far_mean']:.2f} / {100 * s['far_any']:.0f} % |")
        return
    print("| env | steps in contact | episodes | success | rays >= 0.95 per obs: mean / max | obs with one |")
    print("|---|---:|---:|---:|---|---:|")
    for version in ("v0", "v1"):
        for name in IDS:
            s = random_stats(f"crop_verify/{name}-{version}", args.steps, args.seed)
            print(f"| {name}-{version} | {100 * s['contact']:.1f} % | {s['episodes']} | {100 * s['success']:.1f} % | "
                  f"{s['far_mean']:.2f} / {s['far_max']} | {100 * s['far_any']:.1f} % |")


if __name__ == "__main__":
    main()
