"""The counting side of the verifier: certified width after a budget, beside a Monte Carlo estimate of the truth.

1. ACAS Xu property 2 on N2_1, N2_2 and N5_9 (VNN-COMP 2021 networks; the share of the input box where
   "the clear-of-conflict score is the maximum"), certified [lower, upper] % after --seconds, and 4M-point
   Monte Carlo with its 95 % interval. Needs ../shared/benchmarks/acasxu.
2. Every property of the hand-written set on the shipped policies (models/*.onnx): certified interval, status and
   seconds with --seconds per property.

    python benchmarks/bench_counting.py --seconds 60            # about 3 min + 8 min per policy
    python benchmarks/bench_counting.py --seconds 60 --skip-acas --models models/ppo_crop_fixed.onnx
    python benchmarks/bench_counting.py --skip-acas --bounds alpha-crown   # the same search on alpha-CROWN bounds
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from crop_verify.estimate import wilson_interval
from crop_verify.memory import keep_freed_memory
from crop_verify.network import Network
from crop_verify.onnx_io import load_onnx
from crop_verify.properties import Property, load_property_file
from crop_verify.registry import BOUNDS, DEFAULT_BOUNDS, DEFAULT_SEMANTICS, SEMANTICS
from crop_verify.verify import VerifyOptions, verify_property
from crop_verify.vnnlib import read_vnnlib

ROOT = Path(__file__).resolve().parents[1]
ACAS = ROOT.parent / "shared" / "benchmarks" / "acasxu"


def monte_carlo(net: Network, prop: Property, points: int = 4_000_000, seed: int = 0) -> tuple[float, float, float]:
    """Share (%) of uniform points of the box that reach the unsafe region, with a Wilson 95 % interval."""
    rng = np.random.default_rng(seed)
    region, lower, upper = prop.region(net.output_size), np.array(prop.lower), np.array(prop.upper)
    hits = 0
    for start in range(0, points, 500_000):
        x = lower + (upper - lower) * rng.random((min(500_000, points - start), len(lower)))
        hits += int(region.holds(net.forward(x)).sum())
    lo, hi = wilson_interval(hits, points)
    return 100 * hits / points, 100 * lo, 100 * hi


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--skip-acas", action="store_true")
    parser.add_argument("--models", type=Path, nargs="*", default=sorted((ROOT / "models").glob("*.onnx")))
    parser.add_argument("--properties", default="hardcoded")
    parser.add_argument("--bounds", choices=BOUNDS, default=DEFAULT_BOUNDS, help="the counting search's bound rule")
    parser.add_argument("--semantics", choices=SEMANTICS, default=DEFAULT_SEMANTICS)
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's malloc thresholds as they are (the CLI raises them: crop_verify.memory)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.default_allocator:
        keep_freed_memory()
    options = VerifyOptions(time_limit=args.seconds, tolerance_pct=0.0, bounds=args.bounds, semantics=args.semantics)
    print(f"bounds {args.bounds}, semantics {args.semantics}")
    if not args.skip_acas and ACAS.is_dir():
        print(f"1. ACAS Xu property 2, {args.seconds:g} s each")
        print("   net   certified [lower, upper] %      width   boxes   Monte Carlo % (95 % CI, 4M points)")
        prop = read_vnnlib(ACAS / "prop_2.vnnlib").properties[0]
        for name in ("2_1", "2_2", "5_9"):
            net = load_onnx(ACAS / f"ACASXU_run2a_{name}_batch_2000.onnx")
            r = verify_property(net, prop, options)
            mc, lo, hi = monte_carlo(net, prop)
            print(f"   N{name}  [{r.lower_pct:.3f}, {r.upper_pct:.3f}]  {r.upper_pct - r.lower_pct:10.3f}  "
                  f"{r.boxes:7d}   {mc:.3f} [{lo:.3f}, {hi:.3f}]", flush=True)
    props = load_property_file(args.properties)
    print(f"2. {args.properties} properties on shipped policies, {args.seconds:g} s each")
    for model in args.models:
        net = load_onnx(model)
        for prop in props:
            r = verify_property(net, prop, options)
            print(f"   {model.stem:22} {prop.name:16} [{r.lower_pct:8.4f}, {r.upper_pct:8.4f}]  width "
                  f"{r.upper_pct - r.lower_pct:.4f}  {r.status:7} {r.seconds:5.1f} s", flush=True)


if __name__ == "__main__":
    main()
