"""A cost for any env from its observations, and crop_verify/CartPoleCost-v1."""

import gymnasium as gym
import numpy as np

import crop_verify  # noqa: F401  (registers the ids)
from crop_verify.envs.cost import CARTPOLE_X_LIMIT, CostWrapper, cartpole_cost
from crop_verify.registry import CARTPOLE_COST_ENV


def test_cartpole_cost_is_one_beyond_the_limit():
    assert cartpole_cost(np.array([CARTPOLE_X_LIMIT, 0, 0, 0])) == 0.0
    assert cartpole_cost(np.array([-1.01, 0, 0, 0])) == 1.0 and cartpole_cost(np.array([1.5, 0, 0, 0])) == 1.0


def test_the_registered_task_is_cartpole_with_its_cost():
    env = gym.make(CARTPOLE_COST_ENV)
    plain = gym.make("CartPole-v1")
    assert env.spec.max_episode_steps == 500 and env.observation_space == plain.observation_space
    obs, info = env.reset(seed=3)
    expected, _ = plain.reset(seed=3)
    assert info["cost"] == 0.0 and np.array_equal(obs, expected)
    for _ in range(40):  # pushing right: the same steps as CartPole-v1, cost once the cart passes x = 1
        obs, reward, terminated, truncated, info = env.step(1)
        assert np.array_equal(obs, plain.step(1)[0]) and reward == 1.0
        assert info["cost"] == float(abs(obs[0]) > CARTPOLE_X_LIMIT)
        if terminated:
            break


def test_cost_wrapper_adds_a_cost_from_the_observation():
    env = CostWrapper(gym.make("CartPole-v1"), lambda obs: 2.0 * obs[2])
    env.reset(seed=0)
    obs, *_, info = env.step(0)
    assert info["cost"] == 2.0 * obs[2]
