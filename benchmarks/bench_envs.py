"""Speed of the navigation environments with random actions: steps/s in one process and in an 8-env SyncVectorEnv,
the share of a step spent on ray casting, physics and the rest, and the numpy lidar against pymunk segment queries.
Rates are per second of this process's CPU time (``time.process_time``), which a shared machine disturbs far less
than wall time; the reference, measured right before each env, is a bare pymunk loop (one disc in a walled box, one
space.step and 21 segment queries per step, no gymnasium).

    python benchmarks/bench_envs.py [--steps 30000] [--repeat 3]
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
    t = time.process_time()
    for i in range(steps):
        body.velocity = (0.01 * (i % 3 - 1), 0.0)
        space.step(0.1)
        x, y = body.position
        for end in rays:
            space.segment_query_first((x, y), end, 0.0, everything)
    return steps / (time.process_time() - t)


def single(env_id: str, steps: int) -> float:
    """Env steps/s of one ``gym.make`` env (wrappers included), resetting at episode ends."""
    env = gym.make(env_id)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=steps)
    t = time.process_time()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.process_time() - t)


def vector(env_id: str, steps: int, n: int = 8) -> float:
    """Env steps/s (summed over the ``n`` envs) of a SyncVectorEnv."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)])
    envs.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=(steps // n, n))
    t = time.process_time()
    for a in actions:
        envs.step(a)
    rate = len(actions) * n / (time.process_time() - t)
    envs.close()
    return rate


def breakdown(env_id: str, steps: int) -> dict[str, float]:
    """Microseconds per step in ray casting, physics (cylinder control and sub-steps) and the rest of ``env.step``."""
    env = gym.make(env_id)
    raw = env.unwrapped
    spent = {"ray casting": 0.0, "physics": 0.0}

    def timed(name: str, fn: Callable) -> Callable:
        def wrapper(*args):
            t = time.process_time()
            out = fn(*args)
            spent[name] += time.process_time() - t
            return out

        return wrapper

    raw._lidar = timed("ray casting", raw._lidar)
    raw._simulate = timed("physics", raw._simulate)
    raw._move_cylinders = timed("physics", raw._move_cylinders)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(6, size=steps)
    total = 0.0
    for a in actions:
        t = time.process_time()
        _, _, terminated, truncated, _ = env.step(a)
        total += time.process_time() - t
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
    t = time.process_time()
    for _ in range(calls):
        env._lidar()
    numpy_us = 1e6 * (time.process_time() - t) / calls
    x, y, a = poses[-1]
    t = time.process_time()
    for _ in range(calls):
        pymunk_lidar(env.space, x, y, a)
    pymunk_us = 1e6 * (time.process_time() - t) / calls
    return numpy_us, pymunk_us, float(np.abs(env._lidar() - pymunk_lidar(env.space, x, y, a)).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30000)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs for every figure")
    args = parser.parse_args()
    n, r = args.steps, range(args.repeat)
    print("steps per CPU second, random actions, best of each; 'x ref': the 1-env rate over the bare pymunk loop")
    print("measured right before it; per step (us): ray casting / physics (cylinders and sub-steps) / the rest\n")
    print(f"{'env':34s} {'ref/s':>7s} {'1 env/s':>8s} {'x ref':>6s} {'8-env sync/s':>13s}  rays / physics / rest (us)")
    for env_id in ENV_IDS:
        ref = max(reference(n) for _ in r)
        rate = max(single(env_id, n) for _ in r)
        vec = max(vector(env_id, n) for _ in r)
        parts = min((breakdown(env_id, n) for _ in r), key=lambda p: sum(p.values()))
        total = sum(parts.values())
        shares = " / ".join(f"{v:5.1f} ({100 * v / total:3.0f} %)" for v in parts.values())
        print(f"{env_id:34s} {ref:7.0f} {rate:8.0f} {rate / ref:6.2f} {vec:13.0f}  {shares}")
    print("\nlidar per 21-ray scan (us): numpy / pymunk segment_query_first, ratio, max |difference| (m)")
    for env_id in ENV_IDS:
        numpy_us, pymunk_us, diff = min((lidar_methods(env_id, 5000) for _ in r), key=lambda t: t[0])
        print(f"{env_id:34s} {numpy_us:6.1f} / {pymunk_us:6.1f}  {pymunk_us / numpy_us:4.2f}x  {diff:.1e}")


if __name__ == "__main__":
    main()
