"""Dead-end check of the evaluation layouts with a grid planner: planner path / straight line for sampled episodes.

    python benchmarks/pilot_layouts.py --episodes 300
"""

from __future__ import annotations

import argparse
import math

import gymnasium as gym
import numpy as np

import crop_verify.envs  # noqa: F401  (registers the ids)
from crop_verify.envs.layouts import geodesic_distances


def detours(env_id: str, episodes: int, seed: int, cell: float = 0.05) -> np.ndarray:
    """Planner path length / straight-line distance from start to goal for the episodes of seeds ``seed``, ..."""
    env = gym.make(env_id)
    out = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        u = env.unwrapped
        dist = geodesic_distances(u.layout, u.goal, cell=cell)
        x, y = u.robot.position
        i, j = min(int(y / cell), dist.shape[0] - 1), min(int(x / cell), dist.shape[1] - 1)
        out.append(dist[i, j] / math.dist((x, y), u.goal))
    env.close()
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    print("| env | episodes | unreachable | detour median | 99th pct | max | episodes with detour > 1.5 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for env_id in ("crop_verify/Evaluation-v0", "crop_verify/Evaluation-v1"):
        r = detours(env_id, args.episodes, args.seed)
        ok = r[np.isfinite(r)]
        print(f"| {env_id.split('/')[1]} | {len(r)} | {int((~np.isfinite(r)).sum())} | {np.median(ok):.2f} | "
              f"{np.percentile(ok, 99):.2f} | {ok.max():.2f} | {int((ok > 1.5).sum())} |")


if __name__ == "__main__":
    main()
