"""Train stable-baselines3's PPO with CROP, export its policy and the properties CROP collected, and verify them.

    python examples/sb3_crop.py --steps 100000 --out runs/sb3_crop
    python examples/sb3_crop.py --env crop_verify/CartPoleCost-v1 --coef 1 --steps 150000 --out runs/sb3_cartpole

Needs stable-baselines3 (``pip install -e ".[sb3]"``); docs/crop.md explains the pieces. ``CropVecEnv`` collects
the properties on SB3's vector env from every step with ``info["cost"] > 0``, ``CropCallback`` subtracts ``--coef``
x their violation from the rollout's rewards; the policy (ReLU, the trainer's hyper-parameters through
``sb3.ppo_kwargs``) is written to ``OUT/policy.onnx``, the properties to ``OUT/properties.json`` (version 1), and
both are verified as ``crop-verify OUT/policy.onnx OUT/properties.json --total-time S`` would, into
``OUT/results.json``. psi applies to the lidar inputs on the navigation envs, to every input elsewhere.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    """Train, collect, export, verify; the exit status is 0 on success, 2 on bad input (one line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="crop_verify/FixedObstacles-v1", help="an env id that reports info['cost']")
    parser.add_argument("--steps", type=int, default=100_000, help="PPO environment steps")
    parser.add_argument("--envs", type=int, default=4, help="environments stepped together")
    parser.add_argument("--coef", type=float, default=3.0, help="penalty per unit of violation (the protocol's 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-time", type=float, default=60.0, help="verifier seconds for the whole set")
    parser.add_argument("--samples", type=int, default=10_000, help="points per property (training and estimate)")
    parser.add_argument("--out", type=Path, default=Path("runs/sb3_crop"), help="output folder")
    args = parser.parse_args(argv)
    if min(args.steps, args.envs, args.samples) < 1 or args.total_time <= 0 or args.coef < 0:
        parser.error("--steps, --envs, --samples and --total-time must be positive, --coef non-negative")
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print('error: needs stable-baselines3 (pip install -e ".[sb3]")', file=sys.stderr)
        return 2

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from crop_verify.envs import require_env
    from crop_verify.onnx_io import export_onnx
    from crop_verify.pipeline import verify_model
    from crop_verify.properties import save_properties
    from crop_verify.registry import CROP_PSI_INPUTS, ENV_IDS
    from crop_verify.results import render, save_results
    from crop_verify.rl import TrainConfig
    from crop_verify.sb3 import CropCallback, CropVecEnv, ppo_kwargs
    from crop_verify.verify import VerifyOptions

    try:
        require_env(args.env)
        torch.set_num_threads(1)
        env = CropVecEnv(make_vec_env(args.env, n_envs=args.envs, seed=args.seed), coef=args.coef,
                         samples=args.samples, seed=args.seed,
                         psi_inputs=CROP_PSI_INPUTS if args.env in ENV_IDS else None)
        config = TrainConfig(env=args.env, num_envs=args.envs, seed=args.seed, samples=args.samples)
        model = PPO("MlpPolicy", env, **ppo_kwargs(config)).learn(args.steps, callback=CropCallback())
        args.out.mkdir(parents=True, exist_ok=True)
        policy, properties = args.out / "policy.onnx", args.out / "properties.json"
        export_onnx(model.policy, policy, int(env.observation_space.shape[0]))
        props = env.properties
        save_properties(props, properties)
        print(f"{properties}: {len(props)} properties from {model.num_timesteps} steps; {policy}")
        doc = verify_model(policy, props, properties, VerifyOptions(time_limit=args.total_time), args.samples,
                           args.seed, total_time=args.total_time).document
        save_results(doc, args.out / "results.json")
        print(render(doc, "table"), end="")
    except (ValueError, OSError) as exc:
        print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
