"""CROP as gymnasium wrappers: properties collected from any env that reports a cost, and the reward shaped with
their violation.

The env reports each step's cost in ``info["cost"]`` (Safety-Gymnasium's convention); a step with cost > 0 is
unsafe. On an unsafe step, Alg. 1 makes a property from the state ``s_{t-1}`` and action ``a_{t-1}`` that led to it
and adds or merges it into the env's episode buffer (``crop.CropCollector``); the reward of that step becomes
``r - coef * violation``, the violation being the share of uniform points of the buffer's boxes where the policy's
argmax is the forbidden action (the paper's penalty objective, as ``ppo_crop`` shapes it; ``violation``).

When it is computed: with a ``policy_fn``, at the step itself, so the reward a wrapper returns is final (one
batched pass over the boxes of that step's buffer); without one, the unsafe steps are recorded and ``flush``
computes them all in one pass for the policy it is given and returns their penalties, to subtract from the stored
rewards before the returns are computed. The second is what the trainer and the stable-baselines3 callback do
(``sb3``): the policy is fixed during a rollout, and a box version used by many steps is evaluated once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from crop_verify.crop import CropCollector, CropRule
from crop_verify.errors import ConfigError, InputError
from crop_verify.properties import PropertySet
from crop_verify.registry import CROP_BETA, CROP_EPS, CROP_MATCH, CROP_PSI, CROP_SAMPLES
from crop_verify.violation import PolicyFn, RolloutViolation, ViolationCounter

NO_COST = ("reports no cost: info has no 'cost' (CROP needs Safety-Gymnasium's convention, info['cost'] > 0 on an "
           "unsafe step; crop_verify.envs.CostWrapper adds one from the observation)")


def check_spaces(observation: gym.Space, action: gym.Space, who: str) -> tuple[gym.spaces.Box, int]:
    """The flat Box observation space and the number of actions, or a one-line ``ConfigError`` naming ``who``."""
    if not (isinstance(observation, gym.spaces.Box) and len(observation.shape) == 1):
        raise ConfigError(f"{who}: CROP needs a flat Box observation space (a vector), got {observation}; "
                          "flatten it first (gymnasium.wrappers.FlattenObservation)")
    if not isinstance(action, gym.spaces.Discrete):
        raise ConfigError(f"{who}: CROP needs a Discrete action space (a property forbids an action), got {action}")
    return observation, int(action.n)


class CropShaping:
    """CROP for ``num_envs`` environments stepped together: the collector, the violation of the unsafe steps and
    their penalties (``coef`` x violation). Shared by every wrapper; ``step`` takes one step of all of them.

    ``psi_inputs=None`` applies ``psi`` to every input; ``samples`` is m, the points per box.
    """

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, num_envs: int, who: str,
                 policy_fn: PolicyFn | None = None, coef: float = 1.0, samples: int = CROP_SAMPLES, seed: int = 0,
                 eps: float = CROP_EPS, beta: float = CROP_BETA, psi: tuple[float, float] = CROP_PSI,
                 psi_inputs: Sequence[int] | None = None, match: str = CROP_MATCH,
                 input_names: Sequence[str] | None = None, action_names: Sequence[str] | None = None) -> None:
        space, self.num_actions = check_spaces(observation_space, action_space, who)
        if not coef >= 0:
            raise ConfigError(f"{who}: coef must be a non-negative number, got {coef}")
        size = int(space.shape[0])
        try:
            rule = CropRule(tuple(space.low.astype(float).tolist()), tuple(space.high.astype(float).tolist()), eps,
                            beta, tuple(psi), tuple(range(size)) if psi_inputs is None else tuple(psi_inputs), match)
            self.violation = RolloutViolation(self.num_actions, ViolationCounter(samples, seed))
        except ValueError as exc:
            raise ConfigError(f"{who}: {exc}") from None
        self.who, self.policy_fn, self.coef, self.num_envs = who, policy_fn, float(coef), num_envs
        self.collector = CropCollector(rule, num_envs)
        self.names = (tuple(input_names) if input_names else None, tuple(action_names) if action_names else None)
        self.pending: list[tuple[int, int]] = []
        self.t = 0
        self.totals = np.zeros(3)  # unsafe steps, their violations and the properties they used, since ``stats``

    def step(self, states: np.ndarray, actions: np.ndarray, costs: np.ndarray,
             stepped: np.ndarray | None = None) -> np.ndarray:
        """One step of every env (of those where ``stepped``): from ``states`` (N, n) with ``actions`` (N,), costing
        ``costs`` (N,). Returns each env's penalty (N,), nonzero only on unsafe steps and only with a ``policy_fn``
        (else the unsafe steps wait for ``flush``)."""
        unsafe = self.collector.step(np.asarray(states), np.asarray(actions).reshape(-1), costs, stepped)
        for i in unsafe:
            self.violation.record(self.collector.buffers[i])
            self.pending.append((self.t, int(i)))
        self.t += 1
        penalties = np.zeros(self.num_envs)
        if self.policy_fn is not None and len(unsafe):
            _, env, penalty = self.flush(self.policy_fn)
            penalties[env] = penalty
        return penalties

    def flush(self, policy_fn: PolicyFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The unsafe steps recorded since the last flush, with ``policy_fn``'s penalties, in one batched pass:
        each step's index (steps counted from the last flush, 0-based), env and penalty (``coef`` x violation)."""
        violation, used = self.violation.compute(policy_fn)
        t, env = np.array(self.pending, dtype=np.int64).reshape(-1, 2).T
        self.pending.clear()
        self.t = 0
        self.totals += (len(violation), violation.sum(), used.sum())
        return t, env, self.coef * violation

    def discard(self) -> None:
        """Forget the unsafe steps recorded since the last flush (their properties stay) and count steps from 0."""
        self.violation.clear()
        self.pending.clear()
        self.t = 0

    def stats(self) -> dict[str, float]:
        """CROP's metrics since the last call: properties collected so far (archive and live buffers), unsafe steps
        computed, their mean violation in percent and the mean number of properties each used."""
        steps, violation, used = self.totals
        self.totals = np.zeros(3)
        return {"properties_collected": float(len(self.collector.archive) + self.collector.live_size()),
                "unsafe_steps": float(steps), "violation_pct": 100.0 * violation / steps if steps else 0.0,
                "properties_used": used / steps if steps else 0.0}

    @property
    def properties(self) -> PropertySet:
        """Every property collected so far (ended episodes first, then those in progress) as a version-1 set."""
        return self.collector.collected().to_property_set(len(self.collector.rule.low), self.num_actions,
                                                          *self.names)


def _cost(info: dict[str, Any], who: str) -> float:
    cost = info.get("cost")
    if cost is None:
        raise InputError(f"{who}: the environment {NO_COST}")
    return float(cost)


class CropWrapper(gym.Wrapper):
    """CROP on one gymnasium env: ``properties`` holds what it collected, the reward is shaped (module docstring).

    ``policy_fn`` maps observations (N, obs_dim) to action scores (N, A), whose argmax is the decision: a torch
    module (a Linear/ReLU ``Sequential`` gets the sound-bounds shortcut) or any function of numpy arrays. Without
    it, ``flush(policy_fn)`` gives the recorded steps' penalties. The rest are ``CropShaping``'s options.
    """

    def __init__(self, env: gym.Env, policy_fn: PolicyFn | None = None, coef: float = 1.0, **options: Any) -> None:
        super().__init__(env)
        self.crop = CropShaping(env.observation_space, env.action_space, 1, "CropWrapper", policy_fn, coef, **options)
        self._state: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if self._state is not None:  # reset in the middle of an episode: it ends here
            self.crop.collector.end_episode(0)
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = np.asarray(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gym.error.ResetNeeded("CropWrapper: call reset before step")
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = _cost(info, "CropWrapper")
        penalty = float(self.crop.step(self._state[None], np.array([action]), np.array([cost]))[0])
        if penalty:
            info = {**info, "crop_penalty": penalty}
        self._state = np.asarray(obs)
        if terminated or truncated:
            self.crop.collector.end_episode(0)
            self._state = None
        return obs, float(reward) - penalty, terminated, truncated, info

    def flush(self, policy_fn: PolicyFn) -> tuple[np.ndarray, np.ndarray]:
        """The recorded unsafe steps (counted from the last flush, 0-based) and ``policy_fn``'s penalties."""
        t, _, penalty = self.crop.flush(policy_fn)
        return t, penalty

    @property
    def properties(self) -> PropertySet:
        return self.crop.properties

    def stats(self) -> dict[str, float]:
        return self.crop.stats()


class CropVectorWrapper(gym.vector.VectorWrapper):
    """CROP on a gymnasium vector env (SAME_STEP or NEXT_STEP autoreset): one buffer per sub-env, one property set.

    Under NEXT_STEP, the step after an episode's end only resets that sub-env: it is no transition and is skipped.
    The options are ``CropWrapper``'s; ``flush`` also returns each step's sub-env.
    """

    def __init__(self, env: gym.vector.VectorEnv, policy_fn: PolicyFn | None = None, coef: float = 1.0,
                 **options: Any) -> None:
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode not in (gym.vector.AutoresetMode.SAME_STEP, gym.vector.AutoresetMode.NEXT_STEP):
            raise ConfigError(f"CropVectorWrapper: autoreset mode {mode} is not supported (SAME_STEP or NEXT_STEP)")
        self.same_step = mode == gym.vector.AutoresetMode.SAME_STEP
        self.crop = CropShaping(env.single_observation_space, env.single_action_space, env.num_envs,
                                "CropVectorWrapper", policy_fn, coef, **options)
        self._states: np.ndarray | None = None
        self._resetting = np.zeros(env.num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if self._states is not None:
            for i in np.flatnonzero(~self._resetting):
                self.crop.collector.end_episode(int(i))
        obs, info = self.env.reset(seed=seed, options=options)
        self._states, self._resetting = np.asarray(obs), np.zeros(self.num_envs, dtype=bool)
        return obs, info

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._states is None:
            raise gym.error.ResetNeeded("CropVectorWrapper: call reset before step")
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        stepped = ~self._resetting
        ended = (np.asarray(terminated) | np.asarray(truncated)) & stepped
        costs = self._costs(infos, stepped, ended)
        penalties = self.crop.step(self._states, np.asarray(actions), costs, stepped)
        for i in np.flatnonzero(ended):
            self.crop.collector.end_episode(int(i))
        self._states = np.asarray(obs)
        if not self.same_step:
            self._resetting = ended
        if penalties.any():
            infos = {**infos, "crop_penalty": penalties}
        return obs, np.asarray(rewards, dtype=np.float64) - penalties, terminated, truncated, infos

    def _costs(self, infos: dict[str, Any], stepped: np.ndarray, ended: np.ndarray) -> np.ndarray:
        """Each stepped sub-env's cost: under SAME_STEP an ended one's from ``final_info`` (the top level holds its
        reset's infos)."""
        costs, reported = np.zeros(self.num_envs), np.zeros(self.num_envs, dtype=bool)
        parts = ([(infos, stepped & ~ended), (infos.get("final_info", {}), ended)] if self.same_step
                 else [(infos, stepped)])
        for part, where in parts:
            if "cost" in part:
                mask = where & np.asarray(part.get("_cost", np.ones(self.num_envs, dtype=bool)))
                costs[mask] = np.asarray(part["cost"], dtype=np.float64)[mask]
                reported |= mask
        missing = np.flatnonzero(stepped & ~reported)
        if len(missing):
            raise InputError(f"CropVectorWrapper: sub-env {int(missing[0])} {NO_COST}")
        return costs

    def flush(self, policy_fn: PolicyFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The recorded unsafe steps (vector steps counted from the last flush), their sub-envs and penalties."""
        return self.crop.flush(policy_fn)

    @property
    def properties(self) -> PropertySet:
        return self.crop.properties

    def stats(self) -> dict[str, float]:
        return self.crop.stats()
