"""CROP in stable-baselines3 (the optional extra ``[sb3]``): ``CropVecEnv`` collects the properties on SB3's
vector env, ``CropCallback`` shapes every rollout with their violation and logs CROP's metrics.

    env = CropVecEnv(make_vec_env("crop_verify/FixedObstacles-v1", n_envs=16), coef=3.0, psi_inputs=CROP_PSI_INPUTS)
    model = PPO("MlpPolicy", env).learn(100_000, callback=CropCallback())
    export_onnx(model.policy, "policy.onnx", 23)
    save_properties(env.properties, "properties.json")

SB3 computes a rollout's returns and advantages as soon as the rollout is collected, before the callbacks'
``on_rollout_end``. There the callback computes the violation of every unsafe step of the rollout for the policy
that collected it (its greedy decisions on sampled points: one batched pass, no gradient; the sound-bounds
shortcut where the actor is Linear and ReLU), subtracts ``coef`` x violation from those steps' rewards in the
rollout buffer and computes the returns and advantages again from the same last values: the trainer's ``ppo_crop``
(rewards shaped before GAE), in SB3's loop. Each rollout it records ``crop/properties_collected``,
``crop/properties_used``, ``crop/violation_pct`` and ``crop/unsafe_steps`` in SB3's logger.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from crop_verify.errors import ConfigError, InputError
from crop_verify.onnx_io import logits_path
from crop_verify.properties import PropertySet
from crop_verify.rl.config import TrainConfig
from crop_verify.violation import PolicyFn, is_relu_stack
from crop_verify.wrappers import NO_COST, CropShaping


class CropVecEnv(VecEnvWrapper):
    """CROP on an SB3 ``VecEnv``: one buffer per env, one property set (``properties``); the rewards pass
    unchanged and the unsafe steps wait for ``CropCallback``. The options are ``wrappers.CropShaping``'s."""

    def __init__(self, venv: VecEnv, coef: float = 1.0, **options: Any) -> None:
        super().__init__(venv)
        self.crop = CropShaping(venv.observation_space, venv.action_space, venv.num_envs, "CropVecEnv", None, coef,
                                **options)
        self._states: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        if self._states is not None:
            self.crop.collector.end_all()
        self._states = np.asarray(self.venv.reset())
        return self._states

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        missing = [i for i, info in enumerate(infos) if "cost" not in info]
        if missing:
            raise InputError(f"CropVecEnv: env {missing[0]} {NO_COST}")
        self.crop.step(self._states, self._actions, np.array([float(info["cost"]) for info in infos]))
        for i in np.flatnonzero(dones):
            self.crop.collector.end_episode(int(i))
        self._states = np.asarray(obs)
        return obs, rewards, dones, infos

    @property
    def properties(self) -> PropertySet:
        return self.crop.properties


def policy_scores(policy: torch.nn.Module) -> PolicyFn:
    """An SB3 policy's action scores (the logits whose argmax ``predict(deterministic=True)`` takes), without
    gradient: its actor's layers as one ``Sequential`` sharing their weights when they are Linear and ReLU on the
    CPU (the sound-bounds shortcut applies), else the actor's own computation. Refuses (``OnnxError``) what
    ``export_onnx`` refuses: non-discrete actions, non-vector observations."""
    actor, reference = logits_path(policy)
    flat = torch.nn.Sequential(*(m for m in actor.modules()
                                 if next(m.children(), None) is None and not isinstance(m, torch.nn.Flatten)))
    if is_relu_stack(flat) and all(p.device.type == "cpu" for p in flat.parameters()):
        return flat
    device = next(iter(actor.parameters())).device
    return lambda x: reference(torch.as_tensor(x, device=device)).cpu()


def find_crop_env(venv: VecEnv) -> CropVecEnv:
    """The ``CropVecEnv`` among ``venv``'s wrappers; ``ConfigError`` when there is none, or when a ``VecNormalize``
    around it normalises the observations (the policy would see other units than the properties)."""
    while isinstance(venv, VecEnvWrapper):
        if isinstance(venv, CropVecEnv):
            return venv
        if isinstance(venv, VecNormalize) and venv.norm_obs:
            raise ConfigError("CropCallback: a VecNormalize normalises the observations outside the CropVecEnv; put "
                              "the CropVecEnv outside it, or pass norm_obs=False")
        venv = venv.venv
    raise ConfigError("CropCallback: the model's env has no CropVecEnv; wrap its vector env: "
                      "CropVecEnv(make_vec_env(...), coef=...)")


class CropCallback(BaseCallback):
    """Shapes every rollout of an on-policy SB3 model whose env holds a ``CropVecEnv`` (module docstring)."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.crop_env: CropVecEnv | None = None

    def _init_callback(self) -> None:
        self.crop_env = find_crop_env(self.model.get_env())
        if not hasattr(self.model, "rollout_buffer"):
            raise ConfigError(f"CropCallback: {type(self.model).__name__} has no rollout buffer; CROP's callback "
                              "shapes on-policy rollouts (PPO, A2C)")
        policy_scores(self.model.policy)  # an unsupported policy is refused now, not after the first rollout

    def _on_rollout_start(self) -> None:
        self.crop_env.crop.discard()  # a rollout cut short by another callback left its steps unflushed

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        t, env, penalty = self.crop_env.crop.flush(policy_scores(self.model.policy))
        if len(t):
            buffer = self.model.rollout_buffer
            buffer.rewards[t, env] -= penalty
            buffer.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])
        for key, value in self.crop_env.crop.stats().items():
            self.logger.record(f"crop/{key}", value)


def ppo_kwargs(config: TrainConfig) -> dict[str, Any]:
    """SB3 ``PPO``'s arguments for the hyper-parameters of a ``TrainConfig``: rollout length per env, minibatch
    size, epochs, learning rate (linear decay with ``anneal_lr``), discount, GAE, clipping, loss coefficients,
    gradient norm, advantage normalisation, seed, and separate actor and critic of ``hidden`` ReLU layers.
    SB3 does not clip the value loss as ``clip_vloss`` does (its ``clip_range_vf`` is another rule): left out."""
    c = config
    lr = c.learning_rate
    return {"n_steps": c.num_steps, "batch_size": c.batch_size // c.num_minibatches, "n_epochs": c.update_epochs,
            "learning_rate": (lambda remaining: lr * remaining) if c.anneal_lr else lr, "gamma": c.gamma,
            "gae_lambda": c.gae_lambda, "clip_range": c.clip_coef, "ent_coef": c.ent_coef, "vf_coef": c.vf_coef,
            "max_grad_norm": c.max_grad_norm, "normalize_advantage": c.norm_adv, "seed": c.seed, "device": "cpu",
            "policy_kwargs": {"net_arch": {"pi": list(c.hidden), "vf": list(c.hidden)},
                              "activation_fn": torch.nn.ReLU}}
