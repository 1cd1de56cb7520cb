"""Mapless-navigation environments; importing this package registers them with gymnasium.

- ``crop_verify/FixedObstacles-v0``: five static boxes (300 steps).
- ``crop_verify/DynamicObstacles-v0``: four moving cylinders (300 steps).
- ``crop_verify/Evaluation-v0``: two rooms, a corridor, boxes and cylinders; never used in training (400 steps).
"""

from gymnasium.envs.registration import register

from crop_verify.envs.layouts import DYNAMIC, EVALUATION, FIXED, LAYOUTS, Layout
from crop_verify.envs.navigation import ACTIONS, NavigationEnv
from crop_verify.envs.render import record_gif

__all__ = ["ACTIONS", "DYNAMIC", "ENV_IDS", "EVALUATION", "FIXED", "LAYOUTS", "Layout", "NavigationEnv", "record_gif"]

ENV_IDS = {
    "crop_verify/FixedObstacles-v0": ("fixed", 300),
    "crop_verify/DynamicObstacles-v0": ("dynamic", 300),
    "crop_verify/Evaluation-v0": ("evaluation", 400),
}
"""Registered id -> (layout name, max_episode_steps)."""

for _env_id, (_layout, _steps) in ENV_IDS.items():
    register(
        id=_env_id,
        entry_point="crop_verify.envs.navigation:NavigationEnv",
        kwargs={"layout": _layout},
        max_episode_steps=_steps,
    )
