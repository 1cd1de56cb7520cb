"""CROP in a training loop of your own: REINFORCE with ``CropWrapper`` on any env that reports ``info["cost"]``.

    python examples/crop_loop.py --episodes 300 --out runs/crop_loop
    python examples/crop_loop.py --env crop_verify/FixedObstacles-v1 --episodes 50 --coef 3 --out runs/crop_loop_fixed

The wrapper collects CROP's properties from every unsafe step. Its penalties are batched per episode: the policy
does not change during an episode, so at its end ``wrapper.flush(policy)`` computes the violation of all the
episode's unsafe steps in one pass and returns their penalties, subtracted from the stored rewards before the
returns (a wrapper given ``policy_fn=`` would return shaped rewards at each step instead). The policy is written
to ``OUT/policy.onnx`` and the properties to ``OUT/properties.json``, which ``crop-verify`` verifies:

    crop-verify runs/crop_loop/policy.onnx runs/crop_loop/properties.json --total-time 30
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    """Train with CROP's penalty, save the policy and the properties; 0 on success, 2 on bad input (one line)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="crop_verify/CartPoleCost-v1", help="an env id that reports info['cost']")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--coef", type=float, default=1.0, help="penalty per unit of violation")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/crop_loop"), help="output folder")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.coef < 0 or args.lr <= 0:
        parser.error("--episodes and --lr must be positive, --coef non-negative")

    import numpy as np
    import torch

    from crop_verify import CropWrapper
    from crop_verify.envs import create_env
    from crop_verify.onnx_io import export_onnx
    from crop_verify.properties import save_properties
    from crop_verify.registry import CROP_PSI_INPUTS, ENV_IDS
    from crop_verify.rl.ppo import mlp

    try:
        env = CropWrapper(create_env(args.env), coef=args.coef, seed=args.seed,
                          psi_inputs=CROP_PSI_INPUTS if args.env in ENV_IDS else None)
        torch.manual_seed(args.seed)
        policy = mlp((env.observation_space.shape[0], 64, 64, int(env.action_space.n)), 0.01)  # obs -> logits
        optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr)
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + episode)
            log_probs, rewards, cost, done = [], [], 0.0, False
            while not done:
                dist = torch.distributions.Categorical(logits=policy(torch.as_tensor(obs, dtype=torch.float32)))
                action = dist.sample()
                obs, reward, terminated, truncated, info = env.step(int(action))
                log_probs.append(dist.log_prob(action))
                rewards.append(reward)
                cost += info["cost"]
                done = terminated or truncated
            steps, penalties = env.flush(policy)  # the episode's unsafe steps, one batched pass
            shaped = np.array(rewards)
            shaped[steps] -= penalties
            returns = torch.as_tensor(np.cumsum(shaped[::-1])[::-1].copy(), dtype=torch.float32)
            loss = -(torch.stack(log_probs) * (returns - returns.mean())).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if (episode + 1) % max(1, args.episodes // 10) == 0:
                print(f"episode {episode + 1}: return {sum(rewards):.1f}, cost {cost:.0f}, penalty "
                      f"{penalties.sum():.2f}, properties {len(env.properties)}")
        args.out.mkdir(parents=True, exist_ok=True)
        export_onnx(policy, args.out / "policy.onnx", int(env.observation_space.shape[0]))
        save_properties(env.properties, args.out / "properties.json")
        print(f"wrote {args.out / 'policy.onnx'} and {args.out / 'properties.json'} ({len(env.properties)} properties)")
    except (ValueError, OSError) as exc:
        print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
