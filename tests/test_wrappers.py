"""CROP as gymnasium wrappers: per-step and batched penalties, properties as version-1 JSON, vector envs under both
autoreset modes, and one-line errors for envs CROP cannot use."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from crop_verify import CropVectorWrapper, CropWrapper
from crop_verify.errors import ConfigError, InputError
from crop_verify.properties import load_properties, save_properties
from crop_verify.rl.ppo import mlp

A = 3


class Walk(gym.Env):
    """Box(3) in [0, 1], Discrete(3): observation 0 counts the steps (0.1 each), the others are seeded noise;
    cost 1 on action 0; ``length`` steps, then terminated."""

    observation_space = gym.spaces.Box(0.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(A)

    def __init__(self, length: int = 5, cost: bool = True) -> None:
        self.length, self.cost = length, cost

    def _obs(self) -> np.ndarray:
        return np.array([self.t / 10, *self.np_random.uniform(0, 1, 2)], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"cost": 0.0} if self.cost else {}

    def step(self, action):
        self.t += 1
        info = {"cost": float(action == 0)} if self.cost else {}
        return self._obs(), 1.0, self.t == self.length, False, info


def prefers(action: int) -> torch.nn.Sequential:
    """A ReLU network whose argmax is ``action`` everywhere."""
    net = mlp((3, 4, A), 1.0)
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.zero_()
        net[-1].bias[action] = 1.0
    return net


def episode(env: gym.Env, actions: list[int], seed: int = 0) -> tuple[list[float], list[dict]]:
    env.reset(seed=seed)
    rewards, infos = [], []
    for a in actions:
        _, r, terminated, truncated, info = env.step(a)
        rewards.append(r)
        infos.append(info)
    return rewards, infos


def test_per_step_penalty_is_coef_times_the_violation_on_unsafe_steps_only():
    env = CropWrapper(Walk(), policy_fn=prefers(0), coef=2.5, samples=100)
    rewards, infos = episode(env, [0, 1, 0, 2, 2])
    assert rewards == [1.0 - 2.5, 1.0, 1.0 - 2.5, 1.0, 1.0]  # the policy always takes the forbidden action 0
    assert [i.get("crop_penalty", 0.0) for i in infos] == [2.5, 0.0, 2.5, 0.0, 0.0]
    safe = CropWrapper(Walk(), policy_fn=lambda x: np.tile([0.0, 1.0, 0.0], (len(x), 1)), samples=100)
    assert episode(safe, [0, 0, 0, 0, 0])[0] == [1.0] * 5  # any callable: never action 0, never penalised
    stats = safe.stats()
    assert stats["unsafe_steps"] == 5 and stats["violation_pct"] == 0.0 and stats["properties_used"] >= 1


def test_batched_flush_gives_the_per_step_penalties_in_one_pass():
    per_step = CropWrapper(Walk(length=8), policy_fn=prefers(0), samples=100)
    batched = CropWrapper(Walk(length=8), samples=100)
    actions = [0, 0, 1, 0, 2, 0, 0, 1]
    shaped, _ = episode(per_step, actions)
    plain, _ = episode(batched, actions)
    assert plain == [1.0] * 8  # nothing subtracted until the flush
    steps, penalties = batched.flush(prefers(0))
    assert steps.tolist() == [0, 1, 3, 5, 6]
    np.testing.assert_allclose(np.array(plain)[steps] - penalties, np.array(shaped)[steps])
    assert [len(x) for x in batched.flush(prefers(0))] == [0, 0]  # flushed


def test_properties_are_alg1_boxes_with_provenance_and_save_as_version_1(tmp_path):
    env = CropWrapper(Walk(), samples=10, eps=0.05, input_names=("t", "a", "b"), action_names=("x", "y", "z"))
    episode(env, [1, 0, 1, 1, 1], seed=3)
    rewards, _ = episode(env, [0, 1, 1, 1, 1], seed=4)
    props = env.properties
    assert len(props) == 2 and props.input_names == ("t", "a", "b")
    first = props.properties[0]
    assert first.forbidden_actions == (0,) and first.upper[0] == pytest.approx(0.1) and first.lower[0] == \
        pytest.approx(0.05)  # the state s_{t-1} before the unsafe step 2, eps below it
    assert {k: first.provenance[k] for k in ("episode", "step", "env_steps", "env_index")} == \
        {"episode": 0, "step": 2, "env_steps": 2, "env_index": 0}
    assert props.properties[1].provenance["episode"] == 1 and props.properties[1].provenance["env_steps"] == 6
    save_properties(props, tmp_path / "p.json")
    assert load_properties(tmp_path / "p.json") == props


def test_a_reset_in_the_middle_of_an_episode_ends_it():
    env = CropWrapper(Walk(), samples=10)
    env.reset(seed=0)
    env.step(0)
    env.reset(seed=1)
    env.step(0)
    assert [p.provenance["episode"] for p in env.properties] == [0, 1]


@pytest.mark.parametrize("mode", [gym.vector.AutoresetMode.SAME_STEP, gym.vector.AutoresetMode.NEXT_STEP])
def test_vector_wrapper_collects_what_one_wrapper_per_env_collects(mode):
    envs = CropVectorWrapper(gym.vector.SyncVectorEnv([lambda: Walk(length=3)] * 2, autoreset_mode=mode),
                             policy_fn=prefers(0), samples=50)
    singles = [CropWrapper(Walk(length=3), policy_fn=prefers(0), samples=50) for _ in range(2)]
    envs.reset(seed=[10, 20])
    for single, seed in zip(singles, (10, 20)):
        single.reset(seed=seed)
    rng = np.random.default_rng(0)
    for _ in range(9):
        actions = rng.integers(0, A, 2)
        _, rewards, terminated, truncated, _ = envs.step(actions)
        for i, single in enumerate(singles):
            if mode == gym.vector.AutoresetMode.NEXT_STEP and single._state is None:
                single.reset()  # the vector env's reset step: no transition
                assert rewards[i] == 0.0
                continue
            _, reward, *_ = single.step(int(actions[i]))
            assert rewards[i] == reward
            if single._state is None and mode == gym.vector.AutoresetMode.SAME_STEP:
                single.reset()
    boxes = {tuple(p.lower) for p in envs.properties}
    assert len(envs.properties) > 0 and boxes == {tuple(p.lower) for s in singles for p in s.properties}
    assert sorted({p.provenance["env_index"] for p in envs.properties}) == [0, 1]


def test_envs_crop_cannot_use_are_refused_in_one_line():
    with pytest.raises(InputError, match="CropWrapper: the environment reports no cost: info has no 'cost'"):
        episode(CropWrapper(Walk(cost=False)), [1])
    vector = CropVectorWrapper(gym.vector.SyncVectorEnv([lambda: Walk(cost=False)] * 2))
    vector.reset(seed=0)
    with pytest.raises(InputError, match="CropVectorWrapper: sub-env 0 reports no cost"):
        vector.step(np.array([1, 1]))
    image = Walk()
    image.observation_space = gym.spaces.Box(0.0, 1.0, (2, 2), np.float32)
    with pytest.raises(ConfigError, match="CropWrapper: CROP needs a flat Box observation space"):
        CropWrapper(image)
    continuous = Walk()
    continuous.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    with pytest.raises(ConfigError, match="CROP needs a Discrete action space"):
        CropWrapper(continuous)
    with pytest.raises(ConfigError, match="CropWrapper: CROP: psi_inputs"):
        CropWrapper(Walk(), psi_inputs=(5,))
    with pytest.raises(ConfigError, match="coef must be a non-negative"):
        CropWrapper(Walk(), coef=-1.0)
    with pytest.raises(gym.error.ResetNeeded):
        CropWrapper(Walk()).step(0)
