"""The verifier's throughput with glibc's default allocator thresholds and with ``memory.keep_freed_memory``.

Each configuration runs in its own fresh process (the thresholds are process-wide), alternating, on one shipped
property that stays open for the whole time limit (P_right of the -v1 hard-coded set on models/ppo_crop_fixed.onnx):
boxes bounded in the time, user and system CPU seconds, and the ratio of boxes per second.

    python benchmarks/bench_allocator.py --seconds 10 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CHILD = """
import json, resource, sys
from crop_verify.memory import keep_freed_memory
from crop_verify.onnx_io import load_onnx
from crop_verify.properties import load_properties
from crop_verify.verify import VerifyOptions, verify_properties
tuned = sys.argv[1] == "tuned" and keep_freed_memory()
prop = next(p for p in load_properties("hardcoded") if p.name == "P_right")
net = load_onnx(sys.argv[2])
result = verify_properties(net, [prop], VerifyOptions(time_limit=float(sys.argv[3])))[0]
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"tuned": tuned, "boxes": result.boxes, "seconds": result.seconds, "user": usage.ru_utime,
                  "system": usage.ru_stime, "interval": [result.lower_pct, result.upper_pct]}))
"""


def run(mode: str, model: Path, seconds: float) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(model), str(seconds)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--model", type=Path, default=REPO / "models" / "ppo_crop_fixed.onnx")
    args = parser.parse_args()
    rates: dict[str, list[float]] = {"default": [], "tuned": []}
    for k in range(args.rounds):
        for mode in (("default", "tuned") if k % 2 == 0 else ("tuned", "default")):
            r = run(mode, args.model, args.seconds)
            rates[mode].append(r["boxes"] / r["seconds"])
            print(f"round {k}: {mode:8s} {r['boxes']:7d} boxes in {r['seconds']:.1f} s, user {r['user']:.1f} s, "
                  f"system {r['system']:.1f} s, interval [{r['interval'][0]:.4f}, {r['interval'][1]:.4f}] %"
                  + ("" if mode == "default" or r["tuned"] else "  (mallopt refused: nothing tuned)"))
    default, tuned = statistics.median(rates["default"]), statistics.median(rates["tuned"])
    print(f"median boxes/s: default {default:,.0f}, keep_freed_memory {tuned:,.0f}, ratio {tuned / default:.2f}x")


if __name__ == "__main__":
    main()
