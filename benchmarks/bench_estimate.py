"""Sampled estimate vs one raw batched forward pass of the same points (23-64-64-6 network, 50 x 10,000 points).

    python benchmarks/bench_estimate.py [--repeats 7]

Prints the best time of each over interleaved repeats, and their ratio (target: at most 2).
"""

from __future__ import annotations

import argparse
import time

import torch

from crop_verify.estimate import violation_counts
from crop_verify.network import random_network

PROPERTIES, SAMPLES, SIZES = 50, 10_000, (23, 64, 64, 6)


def measure(dtype: torch.dtype, repeats: int) -> tuple[float, float]:
    """Best times of one raw forward pass over all points and of ``violation_counts``, interleaved."""
    g = torch.Generator().manual_seed(0)
    n, actions = SIZES[0], SIZES[-1]
    policy = random_network(SIZES, seed=0).to_torch(dtype)
    lower = torch.rand(PROPERTIES, n, generator=g, dtype=dtype) * 0.9
    upper = lower + 0.1 * torch.rand(PROPERTIES, n, generator=g, dtype=dtype)
    forbidden = torch.zeros(PROPERTIES, actions, dtype=torch.bool)
    forbidden[torch.arange(PROPERTIES), torch.arange(PROPERTIES) % actions] = True
    points = torch.rand(PROPERTIES * SAMPLES, n, generator=g, dtype=dtype)
    t_raw = t_est = float("inf")
    for _ in range(repeats + 1):
        start = time.perf_counter()
        with torch.no_grad():
            policy(points)
        middle = time.perf_counter()
        violation_counts(policy, lower, upper, forbidden, SAMPLES, g)
        t_raw, t_est = min(t_raw, middle - start), min(t_est, time.perf_counter() - middle)
    return t_raw, t_est


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"network {'-'.join(map(str, SIZES))}, {PROPERTIES} properties x {SAMPLES} points, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for dtype in (torch.float32, torch.float64):
        t_raw, t_est = measure(dtype, args.repeats)
        print(f"{str(dtype).removeprefix('torch.'):8s} forward {t_raw * 1e3:6.1f} ms   violation_counts "
              f"{t_est * 1e3:6.1f} ms   ratio {t_est / t_raw:.2f}")


if __name__ == "__main__":
    main()
