"""crop-verify: safe deep RL with formal verification at its centre.

Modules: ``properties`` (safety properties and their JSON format), ``network`` (the feed-forward ReLU
networks the verifier reasons about), ``onnx_io`` (reading and writing ONNX policies), ``bounds``
(interval and linear bound rules), ``verify`` (certified violation by input splitting), ``estimate``
(sampled violation), ``crop`` (online property collection and refinement), ``envs`` (mapless
navigation), ``rl`` (the PPO family), ``report`` and ``cli``.

Importing the package registers the environment ids (``crop_verify/FixedObstacles-v0``, ...) with gymnasium, as
ale_py and minigrid do; the registration names entry points by string, so it imports neither torch nor pymunk.
"""

from crop_verify.envs import register_envs

__version__ = "0.1.0"

register_envs()
