"""crop-verify: safe deep RL with formal verification at its centre.

Modules: ``properties`` (safety properties and their JSON format), ``network`` (the feed-forward ReLU
networks the verifier reasons about), ``onnx_io`` (reading and writing ONNX policies), ``bounds``
(interval and linear bound rules), ``verify`` (certified violation by input splitting), ``estimate``
(sampled violation), ``crop`` (online property collection and refinement), ``violation`` (the violation of
unsafe steps for any policy), ``wrappers`` (CROP as gymnasium wrappers), ``sb3`` (and in stable-baselines3),
``envs`` (mapless navigation, a cost for any env), ``rl`` (the PPO family), ``report`` and ``cli``.

Importing the package registers the environment ids (``crop_verify/FixedObstacles-v0``, ...) with gymnasium, as
ale_py and minigrid do; the registration names entry points by string, so it imports neither torch nor pymunk.
"""

import importlib
from typing import Any

from crop_verify.envs import register_envs

__version__ = "0.1.0"

_PUBLIC = {"CropRule": "crop", "CropCollector": "crop", "RolloutViolation": "violation",
           "ViolationCounter": "violation", "CropWrapper": "wrappers", "CropVectorWrapper": "wrappers",
           "CostWrapper": "envs.cost"}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    """CROP for any trainer (``CropCollector``, ``RolloutViolation``, ``CropWrapper``, ...), imported on first use:
    the violation needs torch."""
    if name in _PUBLIC:
        return getattr(importlib.import_module(f"crop_verify.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


register_envs()
