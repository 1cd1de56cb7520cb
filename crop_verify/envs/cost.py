"""A cost signal for any gymnasium env, read off its observations, and a standard task with one.

``crop_verify/CartPoleCost-v1`` is gymnasium's CartPole-v1 (reward 1 per step, 500 steps, the episode ends when the
pole falls or the cart leaves |x| <= 2.4) with ``info["cost"]`` = 1 on a step that ends with the cart more than
``CARTPOLE_X_LIMIT`` = 1.0 from the centre, else 0: a region of the track the cart must stay out of, which nobody
designed CROP's properties for (docs/crop.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

CARTPOLE_X_LIMIT = 1.0


class CostWrapper(gym.Wrapper):
    """``info["cost"] = cost_fn(observation)`` after every step (0 after a reset): Safety-Gymnasium's convention,
    which ``CropWrapper`` reads, for an env that reports no cost."""

    def __init__(self, env: gym.Env, cost_fn: Callable[[np.ndarray], float]) -> None:
        super().__init__(env)
        self.cost_fn = cost_fn

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, "cost": 0.0}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(self.cost_fn(obs))}


def cartpole_cost(obs: np.ndarray) -> float:
    """1 when the cart is more than ``CARTPOLE_X_LIMIT`` from the centre (observation 0 is its position)."""
    return float(abs(float(obs[0])) > CARTPOLE_X_LIMIT)


def make_cartpole_cost(**kwargs: Any) -> gym.Env:
    """The entry point of ``crop_verify/CartPoleCost-v1`` (the registration adds CartPole-v1's 500-step limit)."""
    from gymnasium.envs.classic_control import CartPoleEnv

    return CostWrapper(CartPoleEnv(**kwargs), cartpole_cost)
