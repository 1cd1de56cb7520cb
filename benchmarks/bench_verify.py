"""Verifier benchmark: bound throughput, and the certified gap reached in fixed time per branching rule.

Prints figures and ratios (the machine is shared and noisy; compare within one run):

1. IBP and CROWN boxes/s on a random 23-64-64-6 network (boxes of side 0.05 in [0, 1]^23), per batch size.
2. The certified interval after each time budget on navigation-shaped properties (properties/hardcoded.json,
   23 inputs) of random 23-64-64-6 networks whose violation is partial, for smart / influence / widest.
3. The same on a trained 5-input network with six hidden layers of 50 ReLUs whose violating region is about 1 %.

    python benchmarks/bench_verify.py                 # 10 s and 60 s budgets (about 15 minutes)
    python benchmarks/bench_verify.py --seconds 10    # one budget
    python benchmarks/bench_verify.py --threads 1     # torch intra-op threads for everything (default: torch's)
    python benchmarks/bench_verify.py --skip-gaps --default-allocator   # section 1 under glibc's default allocator
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from crop_verify.bounds import BoundNet, crown, ibp
from crop_verify.estimate import violates
from crop_verify.memory import keep_freed_memory
from crop_verify.network import Network, random_network
from crop_verify.properties import Property, load_properties
from crop_verify.verify import VerifyOptions, _spec, verify_property

ROOT = Path(__file__).resolve().parent.parent
BRANCHINGS = ("smart", "influence", "widest")


def throughput(rule, net: BoundNet, batch: int, seconds: float = 2.0) -> float:
    gen = torch.Generator().manual_seed(0)
    lower = torch.rand(batch, net.input_size, generator=gen, dtype=torch.float64) * 0.95
    upper = lower + 0.05
    with torch.inference_mode():
        rule(net, lower, upper)
        start, boxes = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            rule(net, lower, upper)
            boxes += batch
    return boxes / (time.perf_counter() - start)


def plain_interval(net: BoundNet, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """The reference: a textbook centre-radius interval pass, no rounding margins, no clipping, no bookkeeping."""
    centre, radius = (lower + upper) / 2, (upper - lower) / 2
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        centre, radius = centre @ w.T + b, radius @ w.abs().T
        if i < len(net.weights) - 1:
            lo, hi = (centre - radius).clamp(min=0), (centre + radius).clamp(min=0)
            centre, radius = (lo + hi) / 2, (hi - lo) / 2
    return centre - radius


def bench_throughput() -> None:
    net = random_network([23, 64, 64, 6], seed=1)
    spec = _spec(net, Property("forward", (0.0,) * 23, (1.0,) * 23, (0,)))  # rows y_0 - y_j, j = 1..5
    bnet = BoundNet.from_network(net, np.zeros(23), np.ones(23), spec.matrix, spec.offset)
    print(f"1. bound throughput, 23-64-64-6, torch threads = {torch.get_num_threads()}")
    best = {}
    for name, rule, batches in (("plain", plain_interval, (4096, 16384, 65536)),
                                ("ibp", ibp, (1024, 4096, 16384, 65536)), ("crown", crown, (128, 256, 512, 2048))):
        for batch in batches:
            rate = throughput(rule, bnet, batch)
            best[name] = max(best.get(name, 0.0), rate)
            print(f"   {name:5s} batch {batch:6d}: {rate:12,.0f} boxes/s")
    print(f"   best: IBP {best['ibp']:,.0f} boxes/s (target 1,000,000: {best['ibp'] / 1e6:.2f}x), "
          f"CROWN {best['crown']:,.0f} boxes/s (target 50,000: {best['crown'] / 5e4:.2f}x), "
          f"IBP/CROWN {best['ibp'] / best['crown']:.1f}x")
    print(f"   against the plain centre-radius interval pass of this script ({best['plain']:,.0f} boxes/s): "
          f"IBP {best['ibp'] / best['plain']:.2f}x, CROWN {best['crown'] / best['plain']:.3f}x")


def sampled_pct(net: Network, prop: Property, count: int = 200_000) -> float:
    lo, hi = np.array(prop.lower), np.array(prop.upper)
    x = lo + (hi - lo) * np.random.default_rng(0).random((count, lo.size))
    mask = torch.zeros(net.output_size, dtype=torch.bool)
    mask[list(prop.forbidden_actions)] = True
    return 100 * violates(torch.from_numpy(net.forward(x)), mask, prop.decision == "argmin").double().mean().item()


def gap_table(title: str, cases: list[tuple[str, Network, Property]], budgets: list[float]) -> None:
    print(title)
    for label, net, prop in cases:
        print(f"   {label}: sampled {sampled_pct(net, prop):.3f} %")
        for seconds in budgets:
            gaps = {}
            for branching in BRANCHINGS:
                res = verify_property(net, prop, VerifyOptions(branching=branching, time_limit=seconds))
                gaps[branching] = res.upper_pct - res.lower_pct
                print(f"     {seconds:4.0f} s {branching:9s} [{res.lower_pct:8.4f}, {res.upper_pct:8.4f}] % "
                      f"gap {gaps[branching]:8.4f}  {res.status:7s} {res.stop:9s} {res.boxes:9,d} boxes "
                      f"{res.boxes / res.seconds:8,.0f}/s")
            smart = max(gaps["smart"], 1e-12)
            print(f"     {seconds:4.0f} s gap ratio influence/smart {gaps['influence'] / smart:.2f}, "
                  f"widest/smart {gaps['widest'] / smart:.2f}")


def navigation_cases() -> list[tuple[str, Network, Property]]:
    props = {p.name: p for p in load_properties(ROOT / "properties" / "hardcoded.json")}
    # seeds whose violation on the property is partial (sampled 1-60 %), found by sampling seeds 0-11
    return [(f"random 23-64-64-6 seed {seed}, {name}", random_network([23, 64, 64, 6], seed=seed), props[name])
            for seed, name in ((4, "P_forward"), (7, "P_forward"), (5, "P_forward_left"))]


def deep_case() -> tuple[str, Network, Property]:
    """A trained 5-input network, six hidden layers of 50 ReLUs; action 0 wins inside a ball of about 1 %.

    Trained (float32, Adam, 3000 steps of 512 points, seeded) to regress r^2 - |x - c|^2 on [-1, 1]^5, so its
    decision boundary is smooth like a policy's; a random network of this depth is far more irregular.
    """
    torch.manual_seed(0)
    sizes = [5] + [50] * 6 + [1]
    layers: list[torch.nn.Module] = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        layers += [torch.nn.Linear(n_in, n_out), torch.nn.ReLU()]
    model = torch.nn.Sequential(*layers[:-1])
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    center, radius = torch.tensor([0.3, -0.2, 0.1, 0.4, -0.3]), 0.571
    gen = torch.Generator().manual_seed(0)
    for _ in range(3000):
        x = torch.rand(512, 5, generator=gen) * 2 - 1
        loss = (model(x)[:, 0] - (radius ** 2 - ((x - center) ** 2).sum(-1))).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    body = Network.from_torch(model)
    last_w = np.vstack([body.weights[-1], np.zeros_like(body.weights[-1])])
    last_b = np.array([body.biases[-1][0], 0.0])
    net = Network((*body.weights[:-1], last_w), (*body.biases[:-1], last_b))
    return "trained 5-50x6-2 (ball of about 1 %)", net, Property("deep", (-1.0,) * 5, (1.0,) * 5, (0,))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, nargs="+", default=[10.0, 60.0], help="time budgets per run")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--skip-gaps", action="store_true", help="section 1 only")
    parser.add_argument("--default-allocator", action="store_true",
                        help="glibc's default thresholds (the CLI raises them): the large plain batches then fault "
                             "in their pages on every call, which slows the reference 2-4x")
    args = parser.parse_args()
    if not args.default_allocator:
        keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.skip_throughput:
        bench_throughput()
    if args.skip_gaps:
        return
    gap_table("2. certified gap on navigation-shaped properties (percentage points)", navigation_cases(), args.seconds)
    gap_table("3. certified gap on the deep 5-input network", [deep_case()], args.seconds)


if __name__ == "__main__":
    main()
