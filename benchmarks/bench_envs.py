"""Speed of the navigation environments with random actions: steps/s in one process and in an 8-env SyncVectorEnv,
the share of a step spent on ray casting, physics and the rest, and the numpy lidar against pymunk segment queries.
The reference, measured in the same run, is a bare pymunk loop (one disc in a walled box, one space.step and 21
segment queries per step, no gymnasium), so the ratios survive a noisy shared machine.

    python benchmarks/bench_envs.py [--steps 30000]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pymunk

from crop_verify.envs import ENV_IDS
from crop_verify.envs.navigation import pymunk_lidar


def reference(steps: int) -> float:
    """Steps/s of a bare pymunk loop: set a velocity, one ``space.step``, 21 ``segment_query_first`` rays."""
    space = pymunk.Space()
    for a, b in [((0, 0), (4, 0)), ((4, 0), (4, 4)), ((4, 4), (0, 4)), ((0, 4), (0, 0))]:
        space.add(pymunk.Segment(space.static_body, a, b, 0.01))
    body = pymunk.Body(1.0, float("inf"))
    body.position = (2.0, 2.0)
    space.add(body, pymunk.Circle(body, 0.105))
    rays = [(2.0 + 3.5 * np.cos(a), 2.0 + 3.5 * np.sin(a)) for a in np.linspace(-np.pi, np.pi, 21)]
    everything = pymunk.ShapeFilter()
    t = time.perf_counter()
    for i in range(steps):
        body.velocity = (0.01 * (i % 3 - 1), 0.0)
        space.step(0.1)
        x, y = body.position
        for end in rays:
            space.segment_query_first((x, y), end, 0.0, everything)
    return steps / (time.perf_counter() - t)


def single(env_id: str, steps: int) -> float:
    """Env steps/s of one ``gym.make`` env (wrappers included), resetting at episode ends."""
    env = gym.make(env_id)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=steps)
    t = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t)


def vector(env_id: str, steps: int, n: int = 8) -> float:
    """Env steps/s (summed over the ``n`` envs) of a SyncVectorEnv."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)])
    envs.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=(steps // n, n))
    t = time.perf_counter()
    for a in actions:
        envs.step(a)
    rate = len(actions) * n / (time.perf_counter() - t)
    envs.close()
    return rate


def breakdown(env_id: str, steps: int) -> dict[str, float]:
    """Microseconds per step in ray casting, physics (cylinder control and sub-steps) and the rest of ``env.step``."""
    env = gym.make(env_id)
    raw = env.unwrapped
    spent = {"ray casting": 0.0, "physics": 0.0}

    def timed(name: str, fn: Callable) -> Callable:
        def wrapper(*args):
            t = time.perf_counter()
            out = fn(*args)
            spent[name] += time.perf_counter() - t
            return out

        return wrapper

    raw._lidar = timed("ray casting", raw._lidar)
    raw._simulate = timed("physics", raw._simulate)
    raw._move_cylinders = timed("physics", raw._move_cylinders)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=steps)
    total = 0.0
    for a in actions:
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        total += time.perf_counter() - t
        if terminated or truncated:
            spent_before = dict(spent)
            env.reset()
            spent.update(spent_before)  # the reset's own ray cast is not part of a step
    out = {k: 1e6 * v / steps for k, v in spent.items()}
    out["rest"] = 1e6 * total / steps - sum(out.values())
    return out


def lidar_methods(env_id: str, calls: int) -> tuple[float, float, float]:
    """Microseconds per 21-ray scan with numpy and with pymunk segment queries, and their largest difference."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(calls):
        env.step(int(rng.integers(6)))
        x, y = env.robot.position
        poses.append((x, y, env.robot.angle))
    t = time.perf_counter()
    for _ in range(calls):
        env._lidar()
    numpy_us = 1e6 * (time.perf_counter() - t) / calls
    x, y, a = poses[-1]
    t = time.perf_counter()
    for _ in range(calls):
        pymunk_lidar(env.space, x, y, a)
    pymunk_us = 1e6 * (time.perf_counter() - t) / calls
    return numpy_us, pymunk_us, float(np.abs(env._lidar() - pymunk_lidar(env.space, x, y, a)).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30000)
    args = parser.parse_args()
    ref = reference(args.steps)
    print(f"reference: bare pymunk loop with 21 segment queries: {ref:.0f} steps/s\n")
    print(f"{'env':34s} {'1 env/s':>9s} {'x ref':>6s} {'8-env sync/s':>13s}  per step (us): rays / physics / rest")
    for env_id in ENV_IDS:
        parts = breakdown(env_id, args.steps)
        total = sum(parts.values())
        shares = " / ".join(f"{v:5.1f} ({100 * v / total:3.0f} %)" for v in parts.values())
        rate = single(env_id, args.steps)
        print(f"{env_id:34s} {rate:9.0f} {rate / ref:6.2f} {vector(env_id, args.steps):13.0f}  {shares}")
    print("\nlidar per 21-ray scan (us): numpy / pymunk segment_query_first, ratio, max |difference| (m)")
    for env_id in ENV_IDS:
        numpy_us, pymunk_us, diff = lidar_methods(env_id, 5000)
        print(f"{env_id:34s} {numpy_us:6.1f} / {pymunk_us:6.1f}  {pymunk_us / numpy_us:4.2f}x  {diff:.1e}")


if __name__ == "__main__":
    main()
