"""Train stable-baselines3 PPO on a crop-verify environment, export its policy, verify it, and evaluate it.

    python examples/sb3_train_verify.py --steps 50000 --out runs/sb3
    python examples/sb3_train_verify.py --activation relu --steps 50000 --out runs/sb3_relu

Needs stable-baselines3 (``pip install -e ".[bench]"``). docs/stable-baselines3.md walks through the route. The
run writes ``OUT/policy.onnx`` (the actor's logits), ``OUT/results.json`` (a ``crop-verify/results`` document,
as ``crop-verify verify --json`` writes it) and ``OUT/evaluation.json`` (as ``crop-verify evaluate --json``).

SB3's default ``MlpPolicy`` has Tanh hidden layers, which the verifier bounds with Tanh relaxations: certified
intervals for both activations. ``--activation relu`` trains ReLU hidden layers, where the verifier is strongest
(the network is affine on every box where its units are stable).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ACTIVATIONS = ("tanh", "relu")


def train(env_id: str, steps: int, seed: int, activation: str) -> Any:
    """An SB3 PPO model (MlpPolicy, SB3's defaults but rollouts no longer than ``steps``) trained for ``steps``."""
    import torch
    from stable_baselines3 import PPO

    from crop_verify.envs import create_env

    env = create_env(env_id)  # an unknown id: one line with the closest navigation id
    n_steps = min(2048, max(64, steps))
    policy_kwargs = {"activation_fn": {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[activation]}
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=min(64, n_steps), seed=seed,
                policy_kwargs=policy_kwargs, device="cpu", verbose=0)
    return model.learn(total_timesteps=steps)


def verify(policy: Path, properties: str, time_limit: float, samples: int, seed: int) -> dict[str, Any]:
    """The results document of ``policy`` on ``properties``: certified bounds and sampled estimates, through the
    pipeline of ``crop-verify verify`` (extract the network, cross-check it with onnxruntime, sample, certify each
    property within ``time_limit`` seconds)."""
    from crop_verify.pipeline import verify_model
    from crop_verify.properties import load_properties
    from crop_verify.results import render
    from crop_verify.shipped import resolve_properties
    from crop_verify.verify import VerifyOptions

    doc = verify_model(policy, load_properties(properties), resolve_properties(properties),
                       VerifyOptions(time_limit=time_limit), samples, seed).document
    print(render(doc, "table"), end="")
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    """Train, export, verify and evaluate; the exit status is 0 on success, 2 on bad input (one line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="crop_verify/FixedObstacles-v1", help="environment id")
    parser.add_argument("--steps", type=int, default=50_000, help="PPO environment steps")
    parser.add_argument("--activation", choices=ACTIVATIONS, default="tanh", help="hidden-layer activation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--properties", default="hardcoded", help="property set: a file or a shipped name")
    parser.add_argument("--time-limit", type=float, default=10.0, help="verifier seconds per property")
    parser.add_argument("--samples", type=int, default=10_000, help="points per property for the sampled estimate")
    parser.add_argument("--episodes", type=int, default=10, help="greedy evaluation episodes")
    parser.add_argument("--out", type=Path, default=Path("runs/sb3"), help="output folder")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.time_limit <= 0 or args.samples < 1 or args.episodes < 1:
        parser.error("--steps, --time-limit, --samples and --episodes must be positive")
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print('error: needs stable-baselines3 (pip install -e ".[bench]")', file=sys.stderr)
        return 2

    from crop_verify.evaluate import evaluate_policy, format_evaluation
    from crop_verify.io import atomic_write_json
    from crop_verify.onnx_io import export_onnx
    from crop_verify.properties import load_properties
    from crop_verify.results import save_results

    try:
        load_properties(args.properties)  # bad input fails before training, not after
        model = train(args.env, args.steps, args.seed, args.activation)
        policy = args.out / "policy.onnx"
        net = export_onnx(model.policy, policy, model.observation_space.shape[0])
        print(f"{policy}: {' -> '.join(map(str, net.layer_sizes))}, hidden activations {', '.join(net.activations)}")
        save_results(verify(policy, args.properties, args.time_limit, args.samples, args.seed),
                     args.out / "results.json")
        evaluation = evaluate_policy(policy, args.env, episodes=args.episodes, seed=args.seed,
                                     properties=args.properties, samples=args.samples)
        atomic_write_json(args.out / "evaluation.json", evaluation)
        print(format_evaluation(evaluation), end="")
    except (ValueError, OSError) as exc:
        print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
