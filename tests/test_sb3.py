"""CROP in stable-baselines3: the rollout's unsafe steps penalised in the buffer with the returns recomputed, the
greedy decisions it is computed on, the metrics logged, the env checks, and the hyper-parameter mapping."""

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")
# The first SB3 model's torch Adam imports torch._dynamo (2.5 s): the whole module is out of the fast loop.
pytestmark = pytest.mark.slow

from stable_baselines3 import A2C, DQN, PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402
from test_wrappers import Walk  # noqa: E402  (tests/ is on the path: pytest's prepend import mode)

from crop_verify.errors import ConfigError, InputError  # noqa: E402
from crop_verify.rl import TrainConfig  # noqa: E402
from crop_verify.sb3 import CropCallback, CropVecEnv, policy_scores, ppo_kwargs  # noqa: E402


class Rewards(BaseCallback):
    """Keeps each rollout's costs, the buffer's rewards and advantages after the CROP callback."""

    def _on_rollout_start(self) -> None:
        self.costs = []

    def _on_step(self) -> bool:
        self.costs.append([info["cost"] for info in self.locals["infos"]])
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.rewards, self.advantages = buffer.rewards.copy(), buffer.advantages.copy()
        buffer.compute_returns_and_advantage(self.locals["values"], self.locals["dones"])
        self.recomputed = buffer.advantages.copy()
        self.logged = dict(self.logger.name_to_value)


def model(coef: float = 2.0, **kw) -> tuple[PPO, CropVecEnv]:
    env = CropVecEnv(make_vec_env(Walk, n_envs=2, seed=0), coef=coef, samples=50)
    ppo = PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu",
              policy_kwargs={"activation_fn": torch.nn.ReLU}, **kw)
    with torch.no_grad():
        ppo.policy.action_net.bias[0] = 1.0  # greedy action 0 (the unsafe one) nearly everywhere
    return ppo, env


def test_the_callback_penalises_the_rollouts_unsafe_steps_and_recomputes_the_returns():
    ppo, env = model()
    seen = Rewards()
    ppo.learn(32, callback=[CropCallback(), seen])
    costs = np.array(seen.costs)
    assert (seen.rewards[costs == 0] == 1.0).all()
    assert (seen.rewards[costs > 0] < 1.0).any() and (seen.rewards[costs > 0] >= 1.0 - 2.0).all()
    np.testing.assert_allclose(seen.advantages, seen.recomputed, rtol=1e-6)  # GAE on the shaped rewards
    assert seen.logged["crop/unsafe_steps"] == (costs > 0).sum()
    assert seen.logged["crop/properties_used"] >= 1 and 0 < seen.logged["crop/violation_pct"] <= 100
    assert seen.logged["crop/properties_collected"] == len(env.properties) > 0


def test_policy_scores_are_the_logits_of_the_greedy_action():
    ppo, _ = model()
    scores = policy_scores(ppo.policy)
    assert isinstance(scores, torch.nn.Sequential)  # ReLU on the CPU: the bounded path
    x = np.random.default_rng(0).uniform(0, 1, (20, 3)).astype(np.float32)
    with torch.no_grad():
        assert (scores(torch.from_numpy(x)).argmax(1).numpy() == ppo.predict(x, deterministic=True)[0]).all()
    tanh = PPO("MlpPolicy", DummyVecEnv([Walk]), device="cpu", seed=0)
    fn = policy_scores(tanh.policy)
    assert not isinstance(fn, torch.nn.Module)
    assert (fn(x).argmax(1).numpy() == tanh.predict(x, deterministic=True)[0]).all()


def test_envs_and_models_crop_cannot_use_are_refused_in_one_line():
    with pytest.raises(InputError, match="CropVecEnv: env 0 reports no cost"):
        env = CropVecEnv(DummyVecEnv([lambda: Walk(cost=False)]))
        env.reset()
        env.step(np.array([1]))
    with pytest.raises(ConfigError, match="the model's env has no CropVecEnv"):
        PPO("MlpPolicy", DummyVecEnv([Walk]), n_steps=16, batch_size=16, device="cpu").learn(
            16, callback=CropCallback())
    normalised = VecNormalize(CropVecEnv(DummyVecEnv([Walk])))
    with pytest.raises(ConfigError, match="VecNormalize normalises the observations outside the CropVecEnv"):
        PPO("MlpPolicy", normalised, n_steps=16, batch_size=16, device="cpu").learn(16, callback=CropCallback())
    with pytest.raises(ConfigError, match="DQN has no rollout buffer"):
        DQN("MlpPolicy", CropVecEnv(DummyVecEnv([Walk])), device="cpu").learn(16, callback=CropCallback())
    A2C("MlpPolicy", CropVecEnv(DummyVecEnv([Walk])), n_steps=8, device="cpu").learn(16, callback=CropCallback())


def test_ppo_kwargs_are_the_trainers_hyper_parameters():
    c = TrainConfig(env="x", seed=4)
    kw = ppo_kwargs(c)
    assert (kw["n_steps"], kw["batch_size"], kw["n_epochs"], kw["learning_rate"]) == (128, 512, 4, 2.5e-4)
    assert (kw["gamma"], kw["gae_lambda"], kw["clip_range"], kw["ent_coef"], kw["seed"]) == (0.99, 0.95, 0.2, 0.01, 4)
    assert kw["policy_kwargs"] == {"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.ReLU}
    schedule = ppo_kwargs(TrainConfig(env="x", anneal_lr=True))["learning_rate"]
    assert schedule(1.0) == 2.5e-4 and schedule(0.5) == pytest.approx(1.25e-4)
