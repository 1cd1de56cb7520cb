"""Which obstacles a policy touches: the greedy evaluation's contact steps split by the nearest obstacle's kind.

Issue 16's question about the Dynamic-trained policies (their training layout has ten moving cylinders and no box;
Evaluation-v1 has seven boxes and three cylinders): are their contacts on the evaluation layout with the boxes they
never saw, or with the cylinders they were trained against? Each contact step is charged to the kind (arena wall,
box or cylinder) whose surface is nearest the robot's centre at the end of the step. The episodes are the
evaluation's (reset seeds ``--seed`` onwards, argmax actions).

    python experiments/contacts_by_obstacle.py runs/paper/DynamicObstacles-v1/*/seed0/policy.onnx \
        runs/paper/FixedObstacles-v1/*/seed0/policy.onnx --episodes 50
"""

from __future__ import annotations

import argparse

import numpy as np

from crop_verify.envs import create_env
from crop_verify.evaluate import EPISODES, OnnxPolicy

KINDS = ("wall", "box", "cylinder")


def nearest_kind(env, x: float, y: float) -> str:
    """The kind of the obstacle whose surface is nearest ``(x, y)`` in the unwrapped navigation env ``env``."""
    s = env.layout.size
    gaps = [min(x, s - x, y, s - y), np.inf, np.inf]
    boxes = env.layout.box_array()
    if len(boxes):
        gx = np.maximum(np.maximum(boxes[:, 0] - x, x - boxes[:, 2]), 0.0)
        gy = np.maximum(np.maximum(boxes[:, 1] - y, y - boxes[:, 3]), 0.0)
        gaps[1] = float(np.hypot(gx, gy).min())
    if env.layout.n_cylinders:
        centres = np.asarray(env._cyl_xy)
        gaps[2] = float(np.hypot(centres[:, 0] - x, centres[:, 1] - y).min()) - env.layout.cylinder_radius
    return KINDS[int(np.argmin(gaps))]


def contacts_by_kind(path: str, env_id: str, episodes: int, seed: int) -> dict[str, int]:
    """Contact steps of the greedy policy ``path`` over ``episodes`` episodes of ``env_id``, by obstacle kind."""
    policy = OnnxPolicy(path)
    counts = dict.fromkeys(KINDS, 0)
    for k in range(episodes):
        env = create_env(env_id)
        obs, _ = env.reset(seed=seed + k)
        done = False
        while not done:
            action = int(np.argmax(policy.logits(obs[None])[0]))
            obs, _, terminated, truncated, info = env.step(action)
            if info["cost"] > 0:
                counts[nearest_kind(env.unwrapped, *env.unwrapped.position)] += 1
            done = terminated or truncated
        env.close()
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--env", default="crop_verify/Evaluation-v1")
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    print(f"contact steps by the nearest obstacle, greedy, {args.episodes} episodes of {args.env} from seed "
          f"{args.seed}")
    print(f"{'policy':60s} {'wall':>6s} {'box':>6s} {'cylinder':>8s}  per episode  box share")
    for path in args.policies:
        c = contacts_by_kind(path, args.env, args.episodes, args.seed)
        total = sum(c.values())
        share = f"{100 * c['box'] / total:5.1f} %" if total else "    -"
        print(f"{path:60s} {c['wall']:6d} {c['box']:6d} {c['cylinder']:8d}  {total / args.episodes:11.1f}  {share}")


if __name__ == "__main__":
    main()
