"""Many navigation envs stepped as one: the trainer's and the evaluation's vector env.

``NavigationVectorEnv`` behaves as gymnasium's ``SyncVectorEnv`` over ``gym.make(env_id)`` copies with SAME_STEP
autoreset (the same seeds give the same observations, rewards, flags and infos, bit for bit; tests/test_vector.py),
but what can be done for all envs at once is: the actions are checked as one array, the physics of each env is
advanced without its observation, then one lidar scan (``navigation.observe``) gives every observation, and the infos
are arrays from the start instead of dicts merged env by env. The time limit is the registered one.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import batch_space

from crop_verify.envs.navigation import NavigationEnv, observe

INFO_KEYS = ("cost", "success", "collisions", "distance")
"""The per-env infos of a navigation env, as arrays (each with its ``_key`` mask, as gymnasium stacks them)."""
_INFO_DTYPES = (np.float64, np.bool_, np.int64, np.float64)


class NavigationVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of a registered navigation env id with SAME_STEP autoreset.

    ``step`` returns ``final_obs`` / ``final_info`` for the envs whose episode ended (the observation and infos of
    that last step; the top-level ones are the reset's), as ``SyncVectorEnv`` does.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, env_id: str, num_envs: int) -> None:
        spec = gym.spec(env_id)
        self.envs = [spec.make().unwrapped for _ in range(num_envs)]
        if not all(isinstance(env, NavigationEnv) for env in self.envs):
            raise TypeError(f"{env_id} is not a navigation env")
        self.spec = spec
        self.num_envs = num_envs
        self.max_episode_steps = spec.max_episode_steps
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        self._started = False

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env: an int seeds env ``i`` with ``seed + i``, a list gives one seed per env."""
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        for env, s in zip(self.envs, seeds):
            env.reset(seed=s, options=options)
        self.elapsed[:] = 0
        self._started = True
        return observe(self.envs), self._infos(self.envs)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise gym.error.ResetNeeded("Cannot call step() before reset()")
        acts = np.asarray(actions)
        n = self.single_action_space.n
        if acts.shape != (self.num_envs,) or not np.issubdtype(acts.dtype, np.integer) or \
                acts.min() < 0 or acts.max() >= n:
            raise gym.error.InvalidAction(f"actions must be {self.num_envs} integers in 0..{n - 1}, got {actions!r}")
        steps = [env.advance(a) for env, a in zip(self.envs, acts.tolist())]
        rewards = np.array([s[0] for s in steps], dtype=np.float64)
        terminated = np.array([s[1] for s in steps], dtype=np.bool_)
        self.elapsed += 1
        truncated = self.elapsed >= self.max_episode_steps if self.max_episode_steps else np.zeros_like(terminated)
        obs = observe(self.envs)
        infos = self._infos(self.envs, [s[2] for s in steps])
        ended = terminated | truncated
        if ended.any():
            idx = np.flatnonzero(ended)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in idx:
                final_obs[i] = obs[i].copy()
            final_info = {k: v.copy() for k, v in infos.items()}
            for k in INFO_KEYS:
                final_info["_" + k] = ended.copy()
            reset = [self.envs[i] for i in idx]
            for env in reset:
                env.reset()
            self.elapsed[idx] = 0
            obs[idx] = observe(reset)
            for k, v in self._infos(reset).items():
                if not k.startswith("_"):
                    infos[k][idx] = v
            infos.update({"final_obs": final_obs, "_final_obs": ended, "final_info": final_info,
                          "_final_info": ended.copy()})
        return obs, rewards, terminated, truncated, infos

    @staticmethod
    def _infos(envs: list[NavigationEnv], costs: list[float] | None = None) -> dict[str, Any]:
        """The stacked infos (``NavigationEnv._info``) of ``envs``; ``costs`` of the step, 0 after a reset."""
        values = {"cost": costs if costs is not None else [0.0] * len(envs), "success": [e._success for e in envs],
                  "collisions": [e._collisions for e in envs], "distance": [e._distance for e in envs]}
        out: dict[str, Any] = {}
        for key, dtype in zip(INFO_KEYS, _INFO_DTYPES):
            out[key] = np.array(values[key], dtype=dtype)
            out["_" + key] = np.ones(len(envs), dtype=np.bool_)
        return out

    def render(self) -> tuple[np.ndarray, ...] | None:
        return None

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()
