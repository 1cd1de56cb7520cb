"""Mapless-navigation environments; importing this package (or ``crop_verify``) registers them with gymnasium.

- ``crop_verify/FixedObstacles-v0``: five static boxes (300 steps).
- ``crop_verify/DynamicObstacles-v0``: four moving cylinders (300 steps).
- ``crop_verify/Evaluation-v0``: two rooms, a corridor, boxes and cylinders; never used in training (400 steps).
- ``-v1`` of each (``FixedObstacles-v1``, ``DynamicObstacles-v1``, ``Evaluation-v1``): 6 m arenas, arcs at half
  speed, goals 1.5-4.5 m away, contact friction (docs/environments.md says why); -v0 stays unchanged so earlier
  results reproduce.
- ``crop_verify/CartPoleCost-v1``: gymnasium's CartPole-v1 with a cost, 1 beyond |x| > 1.0 (``cost``).

Registration is lazy: each id names ``crop_verify.envs:make_env`` by string, and the names below
(``NavigationEnv``, ``ACTIONS``, ``record_gif``, ...) are imported on first use, so registering imports neither
pymunk nor torch.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Any

from gymnasium.envs.registration import register, registry

from crop_verify.errors import ConfigError
from crop_verify.registry import CARTPOLE_COST_ENV, ENV_IDS

__all__ = ["ACTIONS", "ACTIONS_V1", "DYNAMIC", "ENV_IDS", "EVALUATION", "FIXED", "LAYOUTS", "CostWrapper", "Layout",
           "NavigationEnv", "NavigationVectorEnv", "create_env", "create_vector_env", "make_env", "record_gif",
           "register_envs", "require_env"]


_LAZY = {"ACTIONS": "navigation", "ACTIONS_V1": "navigation", "NavigationEnv": "navigation", "DYNAMIC": "layouts",
         "EVALUATION": "layouts", "FIXED": "layouts", "LAYOUTS": "layouts", "Layout": "layouts",
         "record_gif": "render", "NavigationVectorEnv": "vector", "CostWrapper": "cost"}


def __getattr__(name: str) -> Any:
    """The environment classes and tables, imported on first use (they need pymunk)."""
    if name in _LAZY:
        return getattr(importlib.import_module(f"crop_verify.envs.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_env(layout: str, **kwargs: Any) -> Any:
    """The entry point of every registered id: a ``NavigationEnv``; a ``_v1`` layout gets the -v1 dynamics."""
    from crop_verify.envs import navigation

    v1 = {"actions": navigation.ACTIONS_V1, "goal_range": navigation.GOAL_DISTANCE_RANGE_V1,
          "friction": navigation.FRICTION_V1} if layout.endswith("_v1") else {}
    return navigation.NavigationEnv(layout=layout, **{**v1, **kwargs})


def require_env(env_id: str) -> None:
    """Raise ``ConfigError`` unless gymnasium knows ``env_id``, suggesting the closest navigation id and listing
    them; cheap, so a typo is reported before torch is imported."""
    import gymnasium as gym

    try:
        gym.spec(env_id)
    except gym.error.Error:
        close = difflib.get_close_matches(env_id, ENV_IDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown environment {env_id!r}{hint} (the navigation envs: {', '.join(ENV_IDS)})") from None


def create_env(env_id: str, render_mode: str | None = None) -> Any:
    """One environment of ``env_id`` (the trainer's, the evaluation's); an unknown id raises ``ConfigError``."""
    import gymnasium as gym

    require_env(env_id)
    return gym.make(env_id) if render_mode is None else gym.make(env_id, render_mode=render_mode)


def create_vector_env(env_id: str, num_envs: int) -> Any:
    """``num_envs`` copies of ``env_id`` with SAME_STEP autoreset (the trainer's rollouts): a
    ``NavigationVectorEnv`` for the navigation ids (every observation from one batched lidar scan), gymnasium's
    ``SyncVectorEnv`` for any other id; an unknown id raises ``ConfigError``."""
    import gymnasium as gym

    require_env(env_id)
    if env_id in ENV_IDS:
        from crop_verify.envs.vector import NavigationVectorEnv

        return NavigationVectorEnv(env_id, num_envs)
    return gym.vector.SyncVectorEnv([lambda: create_env(env_id) for _ in range(num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def register_envs() -> None:
    """Register every id of ``ENV_IDS`` and ``CARTPOLE_COST_ENV`` with gymnasium (once; later calls change
    nothing)."""
    for env_id, (layout, steps) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point="crop_verify.envs:make_env", kwargs={"layout": layout},
                     max_episode_steps=steps)
    if CARTPOLE_COST_ENV not in registry:
        register(id=CARTPOLE_COST_ENV, entry_point="crop_verify.envs.cost:make_cartpole_cost", max_episode_steps=500,
                 reward_threshold=475.0)


register_envs()
