"""NavigationVectorEnv against gymnasium's SyncVectorEnv over gym.make copies: the same seeds give the same run."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from crop_verify.envs import create_vector_env
from crop_verify.envs.navigation import NavigationEnv, lidar_ranges, lidar_scan, observe
from crop_verify.envs.vector import INFO_KEYS, NavigationVectorEnv
from crop_verify.rl import TrainConfig
from crop_verify.rl.ppo import Trainer

V1 = ("crop_verify/FixedObstacles-v1", "crop_verify/DynamicObstacles-v1", "crop_verify/Evaluation-v1")


def sync(env_id: str, n: int, max_episode_steps: int | None = None) -> gym.vector.SyncVectorEnv:
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    return gym.vector.SyncVectorEnv([lambda: gym.make(env_id, **kwargs) for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


@pytest.mark.parametrize("env_id", [V1[0], *(pytest.param(e, marks=pytest.mark.slow) for e in V1[1:])])
def test_same_steps_flags_infos_and_final_observations_as_sync_vector_env(env_id):
    batched = NavigationVectorEnv(env_id, 5)
    batched.max_episode_steps = 40  # many episode ends in a short test; the reference gets the same limit
    reference = sync(env_id, 5, 40)
    a, b = reference.reset(seed=7), batched.reset(seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(150):
        actions = rng.integers(0, 6, 5)
        ra, rb = reference.step(actions), batched.step(actions)
        for x, y in zip(ra[:4], rb[:4]):
            np.testing.assert_array_equal(x, y)
        for key in INFO_KEYS:
            np.testing.assert_array_equal(ra[4][key], rb[4][key])
        assert ("final_obs" in ra[4]) == ("final_obs" in rb[4])
        if "final_obs" in ra[4]:
            ended = ra[4]["_final_obs"]
            np.testing.assert_array_equal(ended, rb[4]["_final_obs"])
            ends += int(ended.sum())
            for i in np.flatnonzero(ended):
                np.testing.assert_array_equal(ra[4]["final_obs"][i], rb[4]["final_obs"][i])
                for key in INFO_KEYS:
                    assert ra[4]["final_info"][key][i] == rb[4]["final_info"][key][i]
    assert ends >= 15  # every env ended several episodes (time limit and goals)
    reference.close()
    batched.close()


def test_one_scan_for_many_robots_is_bit_for_bit_each_robots_own():
    envs = [NavigationEnv("dynamic_v1") for _ in range(6)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    rows = observe(envs)
    for env, row in zip(envs, rows):
        np.testing.assert_array_equal(row, env._observation())
        x, y, heading = env._pose
        np.testing.assert_array_equal(
            lidar_scan(np.array([[x]]), np.array([[y]]), np.array([[np.cos(heading)]]),
                       np.array([[np.sin(heading)]]), env._scan_boxes, env._cyl_xy[None],
                       env.layout.cylinder_radius)[0],
            lidar_ranges(x, y, heading, env._scan_boxes, env._cyl_xy, env.layout.cylinder_radius))


def test_bad_actions_and_step_before_reset_are_refused():
    envs = NavigationVectorEnv("crop_verify/FixedObstacles-v1", 2)
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(np.array([0, 0]))
    envs.reset(seed=0)
    for bad in (np.array([0, 6]), np.array([-1, 0]), np.array([0.5, 1.0]), np.array([0, 0, 0])):
        with pytest.raises(gym.error.InvalidAction):
            envs.step(bad)


def test_the_trainer_gets_a_navigation_vector_env_and_other_ids_a_sync_one():
    assert isinstance(create_vector_env("crop_verify/FixedObstacles-v1", 2), NavigationVectorEnv)
    assert isinstance(create_vector_env("CartPole-v1", 2), gym.vector.SyncVectorEnv)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ppo", "ppo_crop"])
def test_batched_rollout_equals_the_sequential_one(method):
    """The trainer's rollout on NavigationVectorEnv equals the same rollout on SyncVectorEnv (gym.make copies stepped
    one after another): observations, actions, rewards, costs, flags, advantages, penalties and CROP's properties."""
    config = TrainConfig(env="crop_verify/FixedObstacles-v1", method=method, num_envs=4, num_steps=96, seed=3,
                         samples=500)
    batches, archives = [], []
    for envs in (None, sync(config.env, config.num_envs, 60)):
        trainer = Trainer(config)
        if envs is None:
            trainer.envs.max_episode_steps = 60
        else:
            trainer.envs.close()
            trainer.envs = envs
        batches.append([trainer.rollout() for _ in range(2)])
        archives.append(trainer.collector.state_dict())
        trainer.close()
    for a, b in zip(*batches):
        assert int(a["ended"].sum()) >= 4
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                torch.testing.assert_close(value, b[key], rtol=0, atol=0, msg=key)
        assert a["stats"] == b["stats"] and a["finished_costs"] == b["finished_costs"]
    np.testing.assert_array_equal(archives[0]["archive"]["lower"], archives[1]["archive"]["lower"])
    assert archives[0]["archive"]["provenance"] == archives[1]["archive"]["provenance"]
