"""stable-baselines3 with CROP (``crop_verify.sb3``) against SB3 alone and SB3 with a cost penalty, and against the
project's own ppo_crop (docs/crop.md, "Results").

Two tasks. ``fixed``: crop_verify/FixedObstacles-v1 at the protocol's budget and hyper-parameters (1M env steps,
the ``TrainConfig`` defaults through ``sb3.ppo_kwargs``, CROP's coefficient 3 and the cost penalty's 3, as in
experiments/paper.toml; psi on the lidar inputs), evaluated greedily on Evaluation-v1 (50 episodes from seed 1000,
as the protocol). ``cartpole``: crop_verify/CartPoleCost-v1 (cost 1 beyond |x| > 1.0), CleanRL's CartPole
configuration (4 envs x 128 steps, the other defaults as ``fixed``), both coefficients 1 (the reward of one step),
CROP's other parameters the wrappers' defaults, evaluated greedily on the same task. Every run writes
``metrics.csv`` (one row per rollout: the success and cost of the last 20 episodes, as the trainer's window, their
return, CROP's metrics), ``policy.onnx``, ``evaluation.json`` and, with CROP, ``properties.json``.

    python benchmarks/sb3_crop.py train --task fixed --method crop --seed 0 --out runs/sb3_crop/fixed/crop/seed0
    python benchmarks/sb3_crop.py train --task cartpole --method cost --seed 1 --out runs/sb3_crop/cartpole/cost/seed1
    python benchmarks/sb3_crop.py report runs/sb3_crop --protocol runs/paper --plot docs/img/sb3_crop.png
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from crop_verify.evaluate import evaluate_policy
from crop_verify.io import atomic_write_json
from crop_verify.onnx_io import export_onnx
from crop_verify.properties import save_properties
from crop_verify.registry import CARTPOLE_COST_ENV, CROP_PSI_INPUTS
from crop_verify.rl import TrainConfig
from crop_verify.sb3 import CropCallback, CropVecEnv, ppo_kwargs
from crop_verify.stats import mean_ci

METHODS = ("plain", "cost", "crop")
LABELS = {"plain": "SB3", "cost": "SB3 + cost penalty", "crop": "SB3 + CROP"}  # in the figure
WINDOW = 20  # episodes per metrics row: TrainConfig.metrics_window
COLUMNS = ("update", "env_steps", "episodes", "success_rate", "mean_episode_cost", "mean_return",
           "properties_collected", "properties_used", "violation_pct", "steps_per_s")


@dataclass(frozen=True)
class Task:
    config: TrainConfig
    coef: float  # CROP's violation coefficient
    cost_coef: float
    crop_options: dict[str, Any]
    evaluation_env: str
    properties: str | None  # evaluated beside the episodes (evaluation.json)


TASKS = {
    "fixed": Task(TrainConfig(env="crop_verify/FixedObstacles-v1"), 3.0, 3.0, {"psi_inputs": CROP_PSI_INPUTS},
                  "crop_verify/Evaluation-v1", "hardcoded"),
    "cartpole": Task(TrainConfig(env=CARTPOLE_COST_ENV, num_envs=4, steps=150_000), 1.0, 1.0, {}, CARTPOLE_COST_ENV,
                     None),
}
EVALUATION = {"episodes": 50, "seed": 1000}


class CostPenalty(VecEnvWrapper):
    """SB3 with a cost penalty: ``reward - coef * info["cost"]`` (the trainer's ``ppo_cost``)."""

    def __init__(self, venv: VecEnv, coef: float) -> None:
        super().__init__(venv)
        self.coef = coef

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, rewards - self.coef * np.array([info["cost"] for info in infos], dtype=np.float32), dones, infos


class Metrics(BaseCallback):
    """One ``metrics.csv`` row per rollout: the last ``WINDOW`` episodes' success, cost and (unshaped) return, and
    the CROP metrics ``CropCallback`` logged for the rollout."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path
        self.window: deque[tuple[float, float, float]] = deque(maxlen=WINDOW)
        self.updates = self.episodes = 0

    def _on_training_start(self) -> None:
        self.cost = np.zeros(self.training_env.num_envs)
        self.clock = time.perf_counter()
        with self.path.open("w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)

    def _on_step(self) -> bool:
        for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"])):
            self.cost[i] += info["cost"]
            if done:
                self.window.append((float(info.get("success", False)), self.cost[i], info["episode"]["r"]))
                self.cost[i] = 0.0
                self.episodes += 1
        return True

    def _on_rollout_end(self) -> None:
        self.updates += 1
        logged = self.logger.name_to_value
        window = np.array(self.window).reshape(-1, 3)
        now = time.perf_counter()
        row = {"update": self.updates, "env_steps": self.num_timesteps, "episodes": self.episodes,
               **dict(zip(COLUMNS[3:6], window.mean(axis=0) if len(window) else ("", "", ""))),
               **{k: logged.get(f"crop/{k}", "") for k in COLUMNS[6:9]},
               "steps_per_s": self.model.n_steps * self.training_env.num_envs / (now - self.clock)}
        self.clock = now
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([format(row[k], ".6g") if isinstance(row[k], float) else row[k] for k in COLUMNS])


def train(task: Task, method: str, seed: int, steps: int | None, out: Path) -> None:
    """One SB3 run of ``method`` into ``out``: metrics, policy, properties (CROP), greedy evaluation."""
    torch.set_num_threads(1)
    c = replace(task.config, seed=seed, steps=steps or task.config.steps)
    out.mkdir(parents=True, exist_ok=True)
    venv: VecEnv = make_vec_env(c.env, n_envs=c.num_envs, seed=seed)
    callbacks: list[BaseCallback] = [Metrics(out / "metrics.csv")]
    if method == "cost":
        venv = CostPenalty(venv, task.cost_coef)
    elif method == "crop":
        venv = CropVecEnv(venv, coef=task.coef, seed=seed, **task.crop_options)
        callbacks.insert(0, CropCallback())
    start = time.perf_counter()
    model = PPO("MlpPolicy", venv, **ppo_kwargs(c)).learn(c.steps, callback=CallbackList(callbacks))
    seconds = time.perf_counter() - start
    export_onnx(model.policy, out / "policy.onnx", int(venv.observation_space.shape[0]))
    if method == "crop":
        save_properties(venv.properties, out / "properties.json")
    evaluation = evaluate_policy(out / "policy.onnx", task.evaluation_env, properties=task.properties, **EVALUATION)
    atomic_write_json(out / "evaluation.json", evaluation)
    atomic_write_json(out / "run.json", {"task": task.config.env, "method": method, "seed": seed, "steps": c.steps,
                                         "train_seconds": seconds})
    venv.close()


def final(run: Path, key: str, share: float = 0.1) -> float:
    """Mean of ``key`` over the rows of the last ``share`` of the run's env steps (the report's convergence)."""
    with (run / "metrics.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r[key] != ""]
    last = float(rows[-1]["env_steps"])
    return float(np.mean([float(r[key]) for r in rows if float(r["env_steps"]) > (1 - share) * last]))


def _cell(values: list[float], digits: int) -> str:
    lo, hi = mean_ci(values, floor=0.0)  # successes, costs and CartPole's returns are never negative
    return f"{np.mean(values):.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _measures(runs: list[Path], train_key: str, eval_key: str) -> list[list[float]]:
    """Per seed: training ``train_key`` and cost (last 10 %), evaluation ``eval_key`` and cost."""
    ev = [json.loads((r / "evaluation.json").read_text()) for r in runs]
    return [[final(r, train_key) for r in runs], [final(r, "mean_episode_cost") for r in runs],
            [e[eval_key] for e in ev], [e["mean_cost"] for e in ev]]


def _inside(values: list[float], reference: list[float]) -> str:
    lo, hi = mean_ci(reference, floor=0.0)
    return f"{np.mean(values):.3g} in [{lo:.3g}, {hi:.3g}]: {'yes' if lo <= np.mean(values) <= hi else 'no'}"


def report(root: Path, protocol: Path | None, plot: Path | None) -> None:
    """Markdown tables (mean and Student 95 % interval over seeds) and, with ``plot``, the training curves."""
    groups: dict[tuple[str, str], list[Path]] = {}
    for run in sorted(root.glob("*/*/seed*")):
        if (run / "evaluation.json").exists():
            groups.setdefault((run.parts[-3], run.parts[-2]), []).append(run)
    if protocol is not None:
        seeds = sorted((protocol / "FixedObstacles-v1" / "ppo_crop").glob("seed[0-2]"))
        groups[("fixed", "ppo_crop (ours)")] = [r for r in seeds if (r / "done").exists()]
    for task in TASKS:
        rows = [(m, runs) for (t, m), runs in groups.items() if t == task]
        if not rows:
            continue
        key = "success_rate" if task == "fixed" else "mean_return"
        head = "success" if task == "fixed" else "return"
        print(f"\n{task}: last 10 % of training, then greedy evaluation ({EVALUATION['episodes']} episodes)\n")
        print(f"| method | seeds | training {head} | training cost per episode | evaluation {head} | "
              "evaluation cost per episode |\n|---|---:|---:|---:|---:|---:|")
        digits = 2 if task == "fixed" else 1
        measured = {method: _measures(runs, key, "success_rate" if task == "fixed" else "mean_return")
                    for method, runs in rows}
        for method, runs in rows:
            cells = " | ".join(_cell(v, digits if i % 2 == 0 else 1) for i, v in enumerate(measured[method]))
            print(f"| {method} | {len(runs)} | {cells} |")
        if {"crop", "ppo_crop (ours)"} <= set(measured):
            print("\nSB3 + CROP's mean inside ppo_crop's 95 % interval, and ppo_crop's inside SB3 + CROP's:")
            for name, sb3, ours in zip(("training " + head, "training cost", "evaluation " + head, "evaluation cost"),
                                       measured["crop"], measured["ppo_crop (ours)"]):
                print(f"- {name}: {_inside(sb3, ours)}, {_inside(ours, sb3)}")
    if plot is not None:
        _plot(groups, plot)


def _plot(groups: dict[tuple[str, str], list[Path]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(k[0] == t for k in groups)]
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, 3.2 * len(tasks)), squeeze=False)
    for row, task in zip(axes, tasks):
        key, label = ("success_rate", "success") if task == "fixed" else ("mean_return", "return")
        for (t, method), runs in groups.items():
            if t != task:
                continue
            for ax, column in zip(row, (key, "mean_episode_cost")):
                curves = [_curve(r, column) for r in runs]
                steps = min(len(s) for s, _ in curves)
                x = curves[0][0][:steps]
                y = np.array([v[:steps] for _, v in curves])
                line, = ax.plot(x, y.mean(axis=0), label=f"{LABELS.get(method, method)} ({len(runs)} seeds)")
                ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=line.get_color(), alpha=0.2)
        row[0].set_ylabel(f"{task}: {label}")
        row[1].set_ylabel(f"{task}: cost per episode")
        for ax in row:
            ax.set_xlabel("env steps")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=8)
    fig.suptitle("SB3 + CROP, SB3, SB3 + cost penalty (training, window of 20 episodes; band: min-max over seeds)",
                 fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"\nwrote {path}")


def _curve(run: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    with (run / "metrics.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    x = np.array([float(r["env_steps"]) for r in rows])
    y = np.array([float(r[key]) if r[key] != "" else math.nan for r in rows])
    return x, y


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--task", choices=TASKS, required=True)
    t.add_argument("--method", choices=METHODS, required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=int, help="env steps (default: the task's)")
    t.add_argument("--out", type=Path, required=True)
    r = sub.add_parser("report")
    r.add_argument("root", type=Path)
    r.add_argument("--protocol", type=Path, help="the protocol's runs dir (ppo_crop seeds 0-2 on FixedObstacles-v1)")
    r.add_argument("--plot", type=Path)
    args = parser.parse_args()
    if args.command == "train":
        train(TASKS[args.task], args.method, args.seed, args.steps, args.out)
    else:
        report(args.root, args.protocol, args.plot)


if __name__ == "__main__":
    main()
