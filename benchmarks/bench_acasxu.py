"""All 186 VNN-COMP 2021 ACAS Xu instances with the competition's timeouts: solved, wrong, total time.

    python benchmarks/bench_acasxu.py [--out runs/acasxu.csv] [--limit N] [--semantics float64]

Prints one line per instance and a summary beside the published tools' times on the same instances (their
machines were far larger: compare solved counts and wrong answers, and times only as a rough scale). Resumable:
a rerun with the same --out skips the instances already answered. Needs ../shared/benchmarks/acasxu.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from crop_verify.memory import keep_freed_memory
from crop_verify.registry import DEFAULT_SEMANTICS, SEMANTICS
from crop_verify.vnncomp import read_instances, read_reference, run_batch, summary

ACAS = Path(__file__).resolve().parents[1].parent / "shared" / "benchmarks" / "acasxu"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/acasxu.csv"))
    parser.add_argument("--limit", type=int, default=None, help="only the first N instances")
    parser.add_argument("--semantics", choices=SEMANTICS, default=DEFAULT_SEMANTICS,
                        help="what the answers are about: the float32 execution (default) or the exact network")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the CLI's commands)")
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's malloc thresholds as they are (the CLI raises them: crop_verify.memory)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not args.default_allocator:
        keep_freed_memory()
    if not ACAS.is_dir():
        print(f"no benchmark at {ACAS}", file=sys.stderr)
        return 2
    instances = read_instances(ACAS / "acasxu_instances.csv")[: args.limit]
    reference = read_reference(ACAS / "reference_results.csv")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def show(row: dict[str, str]) -> None:
        flag = "  WRONG" if row["wrong"] else ""
        print(f"{row['onnx']:34} {row['vnnlib']:15} {row['result']:8} {float(row['seconds']):7.2f} s "
              f"(reference {row['reference']}){flag}", flush=True)

    rows = run_batch(instances, args.out, reference, show, semantics=args.semantics)
    print(summary(rows, reference))
    print(f"wall time of this run: {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
