"""The step budget of the protocol from constant-learning-rate pilot runs of plain PPO (docs/training.md,
"Convergence rule").

With a constant learning rate a run of budget B is the first B steps of a longer run, so one long pilot per env and
seed gives the curve for every candidate budget. For each B (every 100k steps) this prints the least-squares slope of
the training success rate over the last fifth, (0.8 B, B], per 100k steps, and the first B at which every pilot's
slope is below the threshold; ``--plot`` draws the success and cost curves.

    python benchmarks/pilot_convergence.py runs/pilot16/ppo_Fixed_const runs/pilot16/ppo_Fixed_const_s102 \
        runs/pilot16/ppo_Dynamic_const runs/pilot16/ppo_Dynamic_const_s102 --plot docs/img/convergence.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from crop_verify.stats import final_slope

STEP = 100_000


def read(run: Path) -> dict[str, np.ndarray]:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows])
            for k in ("env_steps", "success_rate", "mean_episode_cost")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--threshold", type=float, default=0.02, help="success per 100k steps")
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args()
    data = {run: read(run) for run in args.runs}
    longest = min(d["env_steps"][-1] for d in data.values())
    budgets = np.arange(2 * STEP, longest + 1, STEP)
    print("budget   " + "  ".join(f"{run.name:>24s}" for run in data))
    chosen = None
    for b in budgets:
        slopes = [STEP * final_slope(d["env_steps"], d["success_rate"], end=b) for d in data.values()]
        ok = all(abs(s) < args.threshold for s in slopes)
        if ok and chosen is None:
            chosen = b
        means = [np.nanmean(d["success_rate"][(d["env_steps"] > 0.8 * b) & (d["env_steps"] <= b)])
                 for d in data.values()]
        print(f"{b / 1000:5.0f}k   " + "  ".join(f"{s:+.4f} (success {m:.3f})".rjust(24)
                                             for s, m in zip(slopes, means)) + ("  <- all below" if ok else ""))
    print(f"first budget with every |slope| < {args.threshold} per 100k over its last fifth: "
          f"{'none' if chosen is None else f'{chosen:,.0f} steps'}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from crop_verify.plots import save_figure

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for run, d in data.items():
            k = 10  # updates in the moving average
            for ax, key in zip(axes, ("success_rate", "mean_episode_cost")):
                y = np.convolve(np.nan_to_num(d[key]), np.ones(k) / k, mode="valid")
                ax.plot(d["env_steps"][k - 1:] / 1e6, y, label=run.name, lw=1)
        for ax, title in zip(axes, ("training success (last 50 episodes)", "contact steps per episode")):
            ax.set_xlabel("env steps (millions)")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
            if chosen is not None:
                ax.axvline(chosen / 1e6, color="k", ls="--", lw=0.8)
        axes[0].legend(fontsize=7)
        save_figure(fig, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
