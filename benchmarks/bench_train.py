"""Training throughput of every method in env steps/s, ppo_crop / ppo, and stable-baselines3's PPO as the peer.

Every trainer runs the same number of env steps with the same PPO hyper-parameters (the TrainConfig defaults: 4 envs
x 128 steps, 4 epochs x 4 minibatches, actor and critic 64-64 ReLU), in rounds whose order alternates, so that a
ratio compares runs measured side by side on this shared machine. A method's rate is env steps / wall time of its
rollouts (penalties included) and updates, after one warm-up update; the rate per CPU second of the process (user +
system time, single-threaded: one torch thread) is printed beside it, since on a loaded machine it varies far less
than the wall-clock rate. ``--policy CHECKPOINT`` starts every trainer from
a trained agent (e.g. a plain-ppo run's checkpoint.pt): the steady state of a run, where collisions are rarer than in
the first updates from scratch. stable-baselines3 is optional (``pip install -e ".[bench]"``); without it the peer
is skipped; it always starts from scratch.

    python benchmarks/bench_train.py [--env crop_verify/FixedObstacles-v0] [--steps 20480] [--rounds 3]
                                     [--policy runs/learn/ppo_default_s0/checkpoint.pt]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from crop_verify.rl import METHODS, TrainConfig
from crop_verify.rl.penalties import BufferedMLP, Penalty, ViolationPenalty
from crop_verify.rl.ppo import Trainer, mlp

Rate = tuple[float, float]
"""Env steps per second of wall time and per second of CPU time."""


def _rate(steps: int, wall: float, cpu: float) -> Rate:
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def time_method(env: str, method: str, steps: int, samples: int, seed: int, agent: dict | None
                ) -> tuple[Rate, tuple[int, int]]:
    """Env steps/s of ``method``: ``steps`` env steps of rollouts and updates after a warm-up update; and the boxes
    its violation penalty bounded and sampled in those steps (0, 0 without one)."""
    config = TrainConfig(env=env, method=method, steps=10 ** 9, seed=seed, samples=samples)
    trainer = Trainer(config)
    if agent is not None:
        trainer.agent.load_state_dict(agent, strict=False)  # a ppo agent has no cost critic
    try:
        trainer.run_update()
        boxes = _boxes(trainer.penalty)
        updates = max(1, steps // config.batch_size)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(updates):
            trainer.run_update()
        rate = _rate(updates * config.batch_size, wall, cpu)
        return rate, tuple(b - a for a, b in zip(boxes, _boxes(trainer.penalty)))
    finally:
        trainer.close()


def _boxes(penalty: Penalty) -> tuple[int, int]:
    return (penalty.bounded, penalty.sampled) if isinstance(penalty, ViolationPenalty) else (0, 0)


@torch.no_grad()
def forward_seconds(env: str, samples: int, reps: int = 50) -> float:
    """Seconds of the bare forward pass of the actor (its matrix products and ReLUs, float32, no sampling, no
    decision) on one box's ``samples`` points: the arithmetic a sampled box cannot do without."""
    import gymnasium

    import crop_verify.envs  # noqa: F401  (registers the environments)

    probe = gymnasium.make(env)
    inputs, actions = probe.observation_space.shape[0], int(probe.action_space.n)
    probe.close()
    torch.manual_seed(0)
    policy = BufferedMLP(mlp((inputs, *TrainConfig.hidden, actions), 1.0))
    x = torch.rand(samples, inputs)
    policy(x)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        policy(x)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def time_sb3(env: str, steps: int, seed: int) -> Rate | None:
    """Env steps/s of stable-baselines3's PPO with the same hyper-parameters, or None when it is not installed."""
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        return None
    import crop_verify.envs  # noqa: F401  (registers the environments)

    c = TrainConfig(env=env)
    venv = make_vec_env(env, n_envs=c.num_envs, seed=seed)
    model = PPO("MlpPolicy", venv, n_steps=c.num_steps, batch_size=c.batch_size // c.num_minibatches,
                n_epochs=c.update_epochs, learning_rate=lambda progress: c.learning_rate * progress, gamma=c.gamma,
                gae_lambda=c.gae_lambda, clip_range=c.clip_coef, ent_coef=c.ent_coef, vf_coef=c.vf_coef,
                max_grad_norm=c.max_grad_norm, seed=seed, device="cpu",
                policy_kwargs={"net_arch": {"pi": list(c.hidden), "vf": list(c.hidden)},
                               "activation_fn": torch.nn.ReLU})
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    rate = _rate(model.num_timesteps, wall, cpu)
    venv.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="crop_verify/FixedObstacles-v0")
    parser.add_argument("--steps", type=int, default=20_480)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--samples", type=int, default=10_000, help="m, points per property (violation methods)")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--policy", help="start the trainers from this checkpoint.pt's agent")
    parser.add_argument("--no-sb3", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = torch.load(args.policy, weights_only=False)["agent"] if args.policy else None
    names = args.methods.split(",") + ([] if args.no_sb3 else ["sb3_ppo"])
    rates: dict[str, list[Rate]] = {n: [] for n in names}
    sampled: dict[str, list[int]] = {n: [] for n in names}
    for r in range(args.rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            boxes = (0, 0)
            if name == "sb3_ppo":
                rate = time_sb3(args.env, args.steps, r)
            else:
                rate, boxes = time_method(args.env, name, args.steps, args.samples, r, agent)
            if rate is not None:
                rates[name].append(rate)
                sampled[name].append(boxes[1])
                extra = f"  boxes bounded {boxes[0]}, sampled {boxes[1]}" if boxes[0] else ""
                print(f"round {r}: {name:14s} {rate[0]:8.0f} steps/s {rate[1]:8.0f} per CPU s  "
                      f"load {os.getloadavg()[0]:.2f}{extra}", flush=True)
    start = f"from {args.policy}" if args.policy else "from scratch"
    print(f"\n{args.env}, {args.steps} env steps {start}, m = {args.samples}, median of {args.rounds} rounds")
    print(f"{'method':14s} {'steps/s':>8s} {'time vs ppo':>12s} {'per CPU s':>10s} {'CPU vs ppo':>11s}")
    medians = {n: tuple(statistics.median(r[k] for r in v) for k in (0, 1)) for n, v in rates.items() if v}
    base = medians.get("ppo")
    for name in names:
        if name not in medians:
            print(f"{name:14s} {'skipped (not installed)' if name == 'sb3_ppo' else 'not run'}")
            continue
        (wall, cpu), nan = medians[name], float("nan")
        print(f"{name:14s} {wall:8.0f} {base[0] / wall if base else nan:11.2f}x {cpu:10.0f} "
              f"{base[1] / cpu if base else nan:10.2f}x")
    if base and any(any(sampled[n]) for n in names):
        per_box = forward_seconds(args.env, args.samples)
        batch = TrainConfig(env=args.env).batch_size
        timed = max(1, args.steps // batch) * batch  # the env steps each rate is measured on
        print(f"\nforward pass alone: {1000 * per_box:.2f} ms per sampled box ({args.samples} points). Per round, a "
              "method's time vs ppo's, and the floor its sampled boxes' forward passes alone put on that ratio:")
        for name in names:
            if not any(sampled[name]) or len(rates[name]) != len(rates["ppo"]):
                continue
            ratios = [p[0] / m[0] for p, m in zip(rates["ppo"], rates[name])]
            floors = [1 + b * per_box * p[0] / timed for p, b in zip(rates["ppo"], sampled[name])]
            rounds = ", ".join(f"{b} boxes {r:.2f}x (floor {f:.2f}x)"
                               for b, r, f in zip(sampled[name], ratios, floors))
            print(f"{name:14s} {rounds}; median {statistics.median(ratios):.2f}x "
                  f"(floor {statistics.median(floors):.2f}x)")
    if base and "sb3_ppo" in medians:
        sb3 = medians["sb3_ppo"]
        print(f"ppo / stable-baselines3 steps/s: {base[0] / sb3[0]:.2f}x (wall), {base[1] / sb3[1]:.2f}x (CPU)")


if __name__ == "__main__":
    main()
