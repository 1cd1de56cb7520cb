"""Training throughput of every method in env steps/s against the env's own stepping rate, ppo_crop / ppo, and
stable-baselines3's PPO as the peer.

Every trainer runs the same number of env steps with the same PPO hyper-parameters (the TrainConfig defaults, the
protocol's configuration: 16 envs x 128 steps, 4 epochs x 4 minibatches, actor and critic 64-64 ReLU, constant
learning rate). Two references step the env with uniform random actions and no learning: ``bare_env``, one
``gym.make`` env (the env's own speed, wrappers included) and ``vector_env``, the trainer's ``NavigationVectorEnv``
with the same number of envs (the batched stepping the trainer is built on). In each round (seed = round number)
all of them, the peer's included, run interleaved, one update's worth of env steps each in turn, so that a ratio
compares updates measured within a second of each other on this shared machine, whose speed drifts by a third over
minutes.
A method's rate is env steps / wall time of its rollouts (penalties included) and updates, after one warm-up
update; the rate per CPU second of the process (user + system time, single-threaded: one torch thread) is printed
beside it. ``--policy CHECKPOINT`` starts our trainers from a trained agent (e.g. a plain-ppo run's checkpoint.pt):
the steady state of a run, where collisions are rarer than in the first updates from scratch. stable-baselines3 is
optional (``pip install -e ".[bench]"``); without it the peer is skipped; it always starts from scratch.

    python benchmarks/bench_train.py [--env crop_verify/FixedObstacles-v1] [--steps 20480] [--rounds 3]
                                     [--policy runs/learn/ppo_default_s0/checkpoint.pt]
    python benchmarks/bench_train.py --methods ppo,ppo_crop --peers sb3_ppo,sb3_crop,sb3_crop_step --no-env

``--peers`` adds stable-baselines3 with CROP (``sb3_crop``: ``CropVecEnv`` and ``CropCallback``, batched per
rollout; ``sb3_crop_step``: a ``CropWrapper`` per env, the violation at every unsafe step) at ``violation_coef``,
and prints each one's time against SB3 alone beside ppo_crop's against ppo, round by round.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from crop_verify.rl import METHODS, TrainConfig
from crop_verify.rl.penalties import ViolationPenalty
from crop_verify.rl.ppo import Trainer
from crop_verify.violation import BufferedMLP

Rate = tuple[float, float]
"""Env steps per second of wall time and per second of CPU time."""


class Ours:
    """One of our trainers, one PPO update (a rollout of ``batch_size`` env steps and its epochs) per ``update``."""

    def __init__(self, env: str, method: str, samples: int, seed: int, agent: dict | None) -> None:
        self.trainer = Trainer(TrainConfig(env=env, method=method, steps=10 ** 9, seed=seed, samples=samples))
        if agent is not None:
            self.trainer.agent.load_state_dict(agent, strict=False)  # a ppo agent has no cost critic
        self.batch = self.trainer.config.batch_size

    def update(self) -> None:
        self.trainer.run_update()

    def boxes(self) -> tuple[int, int]:
        """Boxes its violation penalty bounded and sampled so far (0, 0 without one)."""
        penalty = self.trainer.penalty
        return (penalty.counter.bounded, penalty.counter.sampled) if isinstance(penalty, ViolationPenalty) else (0, 0)

    def close(self) -> None:
        self.trainer.close()


class EnvOnly:
    """A reference: ``batch`` env steps with uniform random actions per ``update``, on one ``gym.make`` env
    (``num_envs=None``) or on the trainer's vector env of ``num_envs``."""

    def __init__(self, env: str, seed: int, num_envs: int | None) -> None:
        import gymnasium as gym

        from crop_verify.envs import create_vector_env

        c = TrainConfig(env=env)
        self.batch, self.rng = c.batch_size, np.random.default_rng(seed)
        self.env = gym.make(env) if num_envs is None else create_vector_env(env, num_envs)
        self.env.reset(seed=seed)
        self.n = 1 if num_envs is None else num_envs

    def update(self) -> None:
        env, rng = self.env, self.rng
        if self.n == 1:
            for _ in range(self.batch):
                _, _, terminated, truncated, _ = env.step(int(rng.integers(6)))
                if terminated or truncated:
                    env.reset()
        else:
            for _ in range(self.batch // self.n):
                env.step(rng.integers(0, 6, self.n))

    def boxes(self) -> tuple[int, int]:
        return 0, 0

    def close(self) -> None:
        self.env.close()


class Peer:
    """stable-baselines3's PPO with the same hyper-parameters (``sb3.ppo_kwargs``), one iteration of its ``learn``
    loop (rollout, log, train) per ``update``, from scratch. ``crop``: with CROP at ``violation_coef``, batched per
    rollout (``"rollout"``: ``CropVecEnv`` and ``CropCallback``) or computed at every unsafe step (``"step"``: a
    ``CropWrapper`` per env with the policy's scores as its ``policy_fn``)."""

    def __init__(self, env: str, seed: int, samples: int = 10_000, crop: str | None = None) -> None:
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env

        from crop_verify import CropWrapper
        from crop_verify.registry import CROP_PSI_INPUTS
        from crop_verify.sb3 import CropCallback, CropVecEnv, policy_scores, ppo_kwargs

        c = TrainConfig(env=env, seed=seed, samples=samples)
        options = {"coef": c.violation_coef, "samples": samples, "seed": seed, "psi_inputs": CROP_PSI_INPUTS}
        venv = make_vec_env(env, n_envs=c.num_envs, seed=seed,
                            wrapper_class=CropWrapper if crop == "step" else None,
                            wrapper_kwargs=options if crop == "step" else None)
        if crop == "rollout":
            venv = CropVecEnv(venv, **options)
        self.model = PPO("MlpPolicy", venv, **ppo_kwargs(c))
        if crop == "step":  # the scores share the policy's weights: always the current policy
            scores = policy_scores(self.model.policy)
            for sub in venv.envs:
                sub.get_wrapper_attr("crop").policy_fn = scores
        self.total, self.callback = self.model._setup_learn(10 ** 9, CropCallback() if crop == "rollout" else None)
        self.callback.on_training_start(locals(), globals())
        self.iteration, self.batch = 0, c.batch_size
        shapings = ([venv.crop] if crop == "rollout" else
                    [sub.get_wrapper_attr("crop") for sub in venv.envs] if crop == "step" else [])
        self.counters = [shaping.violation.counter for shaping in shapings]

    def update(self) -> None:
        m = self.model
        m.collect_rollouts(m.env, self.callback, m.rollout_buffer, n_rollout_steps=m.n_steps)
        self.iteration += 1
        m._update_current_progress_remaining(m.num_timesteps, self.total)
        m.dump_logs(self.iteration)
        m.train()

    def boxes(self) -> tuple[int, int]:
        """Boxes CROP bounded and sampled so far (0, 0 without CROP)."""
        return sum(c.bounded for c in self.counters), sum(c.sampled for c in self.counters)

    def close(self) -> None:
        self.model.env.close()


PEERS = {"sb3_ppo": None, "sb3_crop": "rollout", "sb3_crop_step": "step"}
"""stable-baselines3 alone, with CROP batched per rollout, with CROP at every unsafe step (``Peer``'s ``crop``)."""


def interleaved(runners: dict[str, Ours | Peer | EnvOnly], steps: int) -> dict[str, tuple[Rate, tuple[int, int]]]:
    """Env steps/s of each runner over ``steps`` env steps after a warm-up update, all of them interleaved update
    by update (the order reversed every update), and the boxes bounded and sampled in those steps. Interleaving
    puts every runner under the same drift of this shared machine's speed, which a runner timed after another for
    10 s does not see; each keeps its own torch and numpy RNG states, so it computes what it would alone."""
    names = list(runners)
    states = {n: (torch.get_rng_state(), np.random.get_state()) for n in names}
    clocks = {n: [0.0, 0.0] for n in names}
    first = {}
    batch = runners[names[0]].batch
    updates = max(1, steps // batch)
    for u in range(updates + 1):  # update 0 is the warm-up
        for name in names if u % 2 == 0 else names[::-1]:
            torch.set_rng_state(states[name][0])
            np.random.set_state(states[name][1])
            wall, cpu = time.perf_counter(), time.process_time()
            runners[name].update()
            if u:
                clocks[name][0] += time.perf_counter() - wall
                clocks[name][1] += time.process_time() - cpu
            else:
                first[name] = runners[name].boxes()
            states[name] = torch.get_rng_state(), np.random.get_state()
    timed = updates * batch
    return {n: ((timed / clocks[n][0], timed / clocks[n][1]),
                tuple(b - a for a, b in zip(first[n], runners[n].boxes()))) for n in names}


@torch.no_grad()
def forward_seconds(actor: torch.nn.Sequential, samples: int, reps: int = 50) -> float:
    """Seconds of the bare forward pass of ``actor`` (its matrix products and ReLUs, no sampling, no decision) on
    one box's ``samples`` points, the fastest of ``reps``: the arithmetic a sampled box cannot do without."""
    policy = BufferedMLP(actor)
    x = torch.rand(samples, actor[0].in_features)
    policy(x)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        policy(x)
        times.append(time.perf_counter() - start)
    return min(times)


def _has_sb3() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="crop_verify/FixedObstacles-v1")
    parser.add_argument("--steps", type=int, default=20_480)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--samples", type=int, default=10_000, help="m, points per property (violation methods)")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--policy", help="start the trainers from this checkpoint.pt's agent")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--peers", default="sb3_ppo", help=f"stable-baselines3 runners, of {', '.join(PEERS)}")
    parser.add_argument("--no-env", action="store_true", help="leave out the two env-only references")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = torch.load(args.policy, weights_only=False)["agent"] if args.policy else None
    methods = args.methods.split(",")
    peer = not args.no_sb3 and _has_sb3()
    if not args.no_sb3 and not peer:
        print("stable-baselines3 is not installed: the peer is skipped (pip install -e \".[bench]\")")
    peers = args.peers.split(",") if peer else []
    if set(peers) - set(PEERS):
        parser.error(f"--peers: choose among {', '.join(PEERS)}")
    names = methods + peers + ([] if args.no_env else ["bare_env", "vector_env"])
    rates: dict[str, list[Rate]] = {n: [] for n in names}
    sampled: dict[str, list[int]] = {n: [] for n in names}
    for r in range(args.rounds):
        runners: dict[str, Ours | Peer | EnvOnly] = {}
        try:
            for name in names if r % 2 == 0 else names[::-1]:
                runners[name] = (Peer(args.env, r, args.samples, PEERS[name]) if name in PEERS else
                                 EnvOnly(args.env, r, None) if name == "bare_env" else
                                 EnvOnly(args.env, r, TrainConfig(env=args.env).num_envs) if name == "vector_env" else
                                 Ours(args.env, name, args.samples, r, agent))
            measured = interleaved(runners, args.steps)
            actor = next(r.trainer.agent.actor for r in runners.values() if isinstance(r, Ours))
        finally:
            for runner in runners.values():
                runner.close()
        for name in names:
            rate, boxes = measured[name]
            rates[name].append(rate)
            sampled[name].append(boxes[1])
            extra = f"  boxes bounded {boxes[0]}, sampled {boxes[1]}" if boxes[0] else ""
            print(f"round {r}: {name:14s} {rate[0]:8.0f} steps/s {rate[1]:8.0f} per CPU s  "
                  f"load {os.getloadavg()[0]:.2f}{extra}", flush=True)
    start = f"from {args.policy}" if args.policy else "from scratch"
    print(f"\n{args.env}, {args.steps} env steps {start}, m = {args.samples}, median of {args.rounds} rounds")
    print(f"{'method':14s} {'steps/s':>8s} {'time vs ppo':>12s} {'per CPU s':>10s} {'CPU vs ppo':>11s}")
    medians = {n: tuple(statistics.median(r[k] for r in v) for k in (0, 1)) for n, v in rates.items()}
    base = medians.get("ppo")
    for name in names:
        (wall, cpu), nan = medians[name], float("nan")
        print(f"{name:14s} {wall:8.0f} {base[0] / wall if base else nan:11.2f}x {cpu:10.0f} "
              f"{base[1] / cpu if base else nan:10.2f}x")
    if base and any(any(sampled[n]) for n in names):
        per_box = forward_seconds(actor, args.samples)
        batch = TrainConfig(env=args.env).batch_size
        timed = max(1, args.steps // batch) * batch  # the env steps each rate is measured on
        print(f"\nforward pass alone: {1000 * per_box:.2f} ms per sampled box ({args.samples} points). Per round, a "
              "method's time vs ppo's, and the floor its sampled boxes' forward passes alone put on that ratio:")
        for name in names:
            if not any(sampled[name]):
                continue
            ratios = [p[0] / m[0] for p, m in zip(rates["ppo"], rates[name])]
            floors = [1 + b * per_box * p[0] / timed for p, b in zip(rates["ppo"], sampled[name])]
            rounds = ", ".join(f"{b} boxes {r:.2f}x (floor {f:.2f}x)"
                               for b, r, f in zip(sampled[name], ratios, floors))
            print(f"{name:14s} {rounds}; median {statistics.median(ratios):.2f}x "
                  f"(floor {statistics.median(floors):.2f}x)")
    for crop in ("sb3_crop", "sb3_crop_step"):
        if "sb3_ppo" in rates and crop in rates:  # CROP's overhead in SB3, beside the trainer's in the same rounds
            ratios = [p[0] / q[0] for p, q in zip(rates["sb3_ppo"], rates[crop])]
            ours = ([p[0] / q[0] for p, q in zip(rates["ppo"], rates["ppo_crop"])]
                    if {"ppo", "ppo_crop"} <= set(rates) else [])
            beside = (f"; ppo_crop / ppo: {', '.join(f'{x:.2f}x' for x in ours)}, "
                      f"median {statistics.median(ours):.2f}x" if ours else "")
            print(f"{crop} / sb3_ppo time, per round: {', '.join(f'{x:.2f}x' for x in ratios)}; median "
                  f"{statistics.median(ratios):.2f}x{beside}")
    for other, label in (("sb3_ppo", "stable-baselines3"), ("bare_env", "the bare env (one gym.make env, random "
                                                                   "actions)"),
                         ("vector_env", "the vector env alone (random actions)")):
        if base and other in rates:
            ratios = [(p[0] / q[0], p[1] / q[1]) for p, q in zip(rates["ppo"], rates[other])]
            print(f"ppo / {label} steps/s, per round: " + ", ".join(f"{w:.2f}x" for w, _ in ratios)
                  + f"; median {statistics.median(w for w, _ in ratios):.2f}x (wall), "
                  f"{statistics.median(c for _, c in ratios):.2f}x (CPU)")


if __name__ == "__main__":
    main()
