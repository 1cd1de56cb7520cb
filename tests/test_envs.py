"""The mapless-navigation environments: observation layout, goal inputs, contacts and cost, physics, determinism,
gymnasium API conformance, vector envs, rendering and GIFs."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import crop_verify.envs
from crop_verify.envs import ACTIONS, ACTIONS_V1, ENV_IDS, Layout, NavigationEnv, record_gif
from crop_verify.envs.layouts import ARENA_SIZE, geodesic_distances
from crop_verify.envs.navigation import (
    GOAL_BONUS,
    LIDAR_RANGE,
    PROGRESS_SCALE,
    RAY_ANGLES,
    ROBOT_RADIUS,
    pymunk_lidar,
)

EMPTY = Layout("empty")
FIXED_ID = "crop_verify/FixedObstacles-v0"
DYNAMIC_ID = "crop_verify/DynamicObstacles-v0"


def placed(start, goal=(0.5, 0.5), layout=EMPTY, **options) -> tuple[NavigationEnv, np.ndarray]:
    env = NavigationEnv(layout)
    obs, _ = env.reset(seed=0, options={"start": start, "goal": goal, **options})
    return env, obs


def test_spaces_and_action_table():
    env = NavigationEnv()
    assert env.observation_space.shape == (23,) and env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.observation_space.low, [0.0] * 22 + [-1.0])
    np.testing.assert_array_equal(env.observation_space.high, [1.0] * 23)
    assert env.action_space == gym.spaces.Discrete(6) and len(ACTIONS) == 6
    assert ACTIONS[0] == (0.22, 0.0) and ACTIONS[5] == (0.0, 0.0)
    assert ACTIONS[1][1] > 0 > ACTIONS[2][1] and ACTIONS[3] == (0.0, 2.84) and ACTIONS[4] == (0.0, -2.84)
    assert all(abs(v) <= 0.22 and abs(w) <= 2.84 for v, w in ACTIONS)
    np.testing.assert_allclose(np.degrees(RAY_ANGLES[[0, 10, 20]]), [-10 * 360 / 21, 0.0, 10 * 360 / 21])
    assert set(ENV_IDS) <= set(gym.registry) and crop_verify.envs.NavigationEnv is NavigationEnv


def test_wall_straight_ahead_is_on_ray_10_not_ray_0():
    _, obs = placed((3.0, 2.0, 0.0))
    assert obs[10] == pytest.approx(1.0 / LIDAR_RANGE, abs=1e-6)
    behind = 3.0 / math.cos(math.pi / 21)  # ray 0 points 180 - 360/42 degrees away from the heading
    assert obs[0] == pytest.approx(behind / LIDAR_RANGE, abs=1e-6)
    assert obs[20] == pytest.approx(obs[0], abs=1e-6)
    _, turned = placed((2.0, 3.0, math.pi / 2))  # facing +y: the wall y = 4 is 1 m ahead
    assert turned[10] == pytest.approx(1.0 / LIDAR_RANGE, abs=1e-6)


def test_obstacle_on_the_left_shows_on_rays_above_10():
    box = Layout("left box", boxes=((1.8, 2.8, 2.2, 3.2),))
    _, obs = placed((2.0, 2.0, 0.0), layout=box)
    expected = 0.8 / math.sin(RAY_ANGLES[15]) / LIDAR_RANGE
    assert obs[15] == pytest.approx(expected, abs=1e-6)
    _, free = placed((2.0, 2.0, 0.0))
    assert np.all(obs[11:21] <= free[11:21]) and np.any(obs[11:21] < free[11:21] - 0.1)
    np.testing.assert_array_equal(obs[:11], free[:11])


@pytest.mark.slow
def test_lidar_clips_at_range_and_agrees_with_pymunk_queries():
    for name in ("fixed", "dynamic", "evaluation"):
        env = NavigationEnv(name)
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        for _ in range(200):
            env.step(int(rng.integers(6)))
            x, y = env.robot.position
            np.testing.assert_allclose(env._lidar(), pymunk_lidar(env.space, x, y, env.robot.angle), atol=1e-9)
    _, obs = placed((0.2, 0.2, math.pi / 4))  # the far corner is 5.4 m away
    assert obs[10] == 1.0


@pytest.mark.parametrize(
    ("goal", "bearing"), [((3.0, 2.0), 0.0), ((2.0, 3.0), 0.5), ((2.0, 1.0), -0.5), ((2.0 + 1.5, 2.0 + 1.5), 0.25)]
)
def test_goal_distance_and_bearing(goal, bearing):
    _, obs = placed((2.0, 2.0, 0.0), goal=goal)
    assert obs[21] == pytest.approx(math.dist((2.0, 2.0), goal) / (4.0 * math.sqrt(2.0)), abs=1e-6)  # 4 m diagonal
    assert obs[22] == pytest.approx(bearing, abs=1e-6)
    _, behind = placed((2.0, 2.0, math.pi / 2), goal=(2.0, 1.0))
    assert abs(behind[22]) == pytest.approx(1.0, abs=1e-6)


def test_collision_costs_without_ending_the_episode_or_changing_the_reward():
    env, _ = placed((3.5, 2.0, 0.0), goal=(0.5, 2.0))
    _, info = env.reset(options={"start": (3.5, 2.0, 0.0), "goal": (0.5, 2.0)})
    assert info == {"cost": 0.0, "success": False, "collisions": 0, "distance": pytest.approx(3.0)}
    costs, previous = [], info["distance"]
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(0)
        assert not terminated and not truncated and isinstance(info["cost"], float)
        assert reward == pytest.approx(PROGRESS_SCALE * (previous - info["distance"]))
        previous = info["distance"]
        costs.append(info["cost"])
    assert costs[0] == 0.0 and costs[-1] == 1.0 and info["collisions"] == sum(costs)
    assert set(costs) == {0.0, 1.0}
    for _ in range(11):  # turning round (11 x 0.284 rad) and driving off ends the contact
        _, _, _, _, info = env.step(3)
    for _ in range(10):
        _, _, _, _, info = env.step(0)
    assert info["cost"] == 0.0


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 2.5])
def test_robot_never_passes_through_walls_or_boxes(heading):
    layout = Layout("one box", boxes=((2.6, 1.0, 3.0, 3.0),))
    env, _ = placed((2.0, 2.0, heading), layout=layout)
    for action in [0] * 300 + [1, 0, 0] * 100:
        env.step(action)
        x, y = env.robot.position
        assert ROBOT_RADIUS - 0.01 <= x <= ARENA_SIZE - ROBOT_RADIUS + 0.01
        assert ROBOT_RADIUS - 0.01 <= y <= ARENA_SIZE - ROBOT_RADIUS + 0.01
        assert env._clearance(np.array([[x, y]]))[0] >= ROBOT_RADIUS - 0.01


def test_reaching_the_goal_terminates_with_the_bonus():
    env, _ = placed((1.0, 1.0, 0.0), goal=(1.5, 1.0))
    outcomes = [env.step(0) for _ in range(14)]  # 0.3 m to the success radius at 2.2 cm per step
    assert [o[2] for o in outcomes] == [False] * 13 + [True]
    _, reward, _, _, info = outcomes[-1]
    assert info["success"] and not outcomes[-2][4]["success"]
    assert reward == pytest.approx(GOAL_BONUS + PROGRESS_SCALE * 0.022, abs=0.02)


def test_moving_obstacles_move_at_their_speed_and_block_nothing_static():
    env = NavigationEnv("dynamic")
    env.reset(seed=5)
    before = env._cyl_xy.copy()
    for _ in range(10):
        env.step(5)
    moved = np.linalg.norm(env._cyl_xy - before, axis=1)
    assert np.all(moved > 0.05) and np.all(moved <= env.layout.cylinder_speed * 1.0 + 1e-6)
    for zone, xy in zip(env.layout.zones, env._cyl_xy):
        assert zone[0] - 0.02 <= xy[0] <= zone[2] + 0.02 and zone[1] - 0.02 <= xy[1] <= zone[3] + 0.02


@pytest.mark.slow
def test_cylinders_bump_a_standing_robot_without_shoving_it():
    env = NavigationEnv("dynamic")
    costs, worst = 0.0, 0.0
    for seed in range(6):
        cylinders = [(1.4, 2.0), (2.6, 2.0), (2.0, 1.4), (2.0, 2.6)]
        env.reset(seed=seed, options={"start": (2.0, 2.0, 0.0), "cylinders": cylinders})
        for _ in range(300):
            costs += env.step(5)[4]["cost"]
        worst = max(worst, math.dist(env.robot.position, (2.0, 2.0)))
    assert costs > 0 and worst < 0.02


def test_layout_rejects_cylinder_zones_over_boxes():
    with pytest.raises(ValueError, match="overlaps"):
        Layout("bad", boxes=((1.0, 1.0, 2.0, 2.0),), zones=((1.5, 2.1, 3.0, 3.0),))
    with pytest.raises(ValueError, match="unknown reset options"):
        NavigationEnv().reset(options={"goal_xy": (1, 1)})


def test_sampled_starts_and_goals_are_clear_of_obstacles():
    for name in ("fixed", "evaluation", "dynamic"):
        env = NavigationEnv(name)
        for seed in range(30):
            _, info = env.reset(seed=seed)
            start = np.array([env.robot.position])
            assert env._clearance(start)[0] >= 0.3 and env._clearance(np.array([env.goal]))[0] >= 0.25
            assert 1.0 <= info["distance"] <= 3.0
            if len(env._cyl_xy):
                assert np.linalg.norm(env._cyl_xy - start, axis=1).min() > env.layout.cylinder_radius + ROBOT_RADIUS


def rollout(env: gym.Env, seed: int, steps: int) -> list:
    rng = np.random.default_rng(seed)
    trace = [env.reset(seed=seed)]
    for _ in range(steps):
        out = env.step(int(rng.integers(6)))
        trace.append(out)
        if out[2] or out[3]:
            trace.append(env.reset())
    return trace


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [FIXED_ID, DYNAMIC_ID])
def test_same_seed_same_episode(env_id):
    a = rollout(gym.make(env_id, max_episode_steps=50), 7, 300)
    b = rollout(gym.make(env_id, max_episode_steps=50), 7, 300)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert gym.utils.env_checker.data_equivalence(x, y, exact=True)
    c = rollout(gym.make(env_id, max_episode_steps=50), 8, 300)
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_passes_without_warnings(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()
    env.close()


@pytest.mark.parametrize("action", [-1, 6, 1.0, 2.7, "0", None, np.array([0]), np.float32(1.0)])
def test_an_action_outside_the_space_is_refused(action):
    env = NavigationEnv()
    env.reset(seed=0)
    with pytest.raises(gym.error.InvalidAction, match=r"invalid: the action must be an integer in 0\.\.5"):
        env.step(action)


def test_integer_actions_of_any_integer_type_are_accepted():
    env = NavigationEnv()
    env.reset(seed=0)
    for action in (0, 5, np.int64(3), np.int32(1), np.uint8(2), np.array(4)):
        assert env.observation_space.contains(env.step(action)[0])


def test_step_before_reset_and_after_close_is_refused():
    env = NavigationEnv()
    with pytest.raises(gym.error.ResetNeeded, match=r"before calling env\.reset\(\)"):
        env.step(0)
    env.reset(seed=0)
    env.close()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)


def test_max_episode_steps_override_truncates():
    env = gym.make(FIXED_ID, max_episode_steps=10)
    env.reset(seed=0)
    flags = [env.step(5)[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]


def test_sync_vector_env_stacks_cost_and_masks():
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(FIXED_ID, max_episode_steps=20) for _ in range(4)])
    _, info = envs.reset(seed=0)
    assert info["cost"].shape == (4,) and info["_cost"].all()
    for _ in range(45):  # crosses two NEXT_STEP autoresets
        obs, _, _, _, info = envs.step(envs.action_space.sample())
        assert obs.shape == (4, 23) and info["_cost"].all() and info["_success"].all()
        assert info["cost"].dtype == np.float64 and set(np.unique(info["cost"])) <= {0.0, 1.0}
    envs.close()


@pytest.mark.slow
def test_async_vector_env_steps():
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(DYNAMIC_ID) for _ in range(2)])
    envs.reset(seed=1)
    _, _, _, _, info = envs.step(np.array([0, 3]))
    assert info["cost"].shape == (2,) and info["collisions"].shape == (2,)
    envs.close()


def test_render_rgb_array():
    env = gym.make("crop_verify/Evaluation-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    x, y = env.unwrapped.robot.position
    assert tuple(frame[int(400 - y * 100) + 5, int(x * 100)]) == (40, 90, 200)  # robot body, below the heading mark
    plain = gym.make(FIXED_ID)
    plain.reset(seed=0)
    assert plain.render() is None


@pytest.mark.slow
def test_record_gif(tmp_path):
    from PIL import Image

    env = gym.make(FIXED_ID, render_mode="rgb_array")
    path = tmp_path / "episode.gif"
    steps = record_gif(env, lambda obs: 0, path, max_steps=5, seed=0)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == steps + 1 == 6
    assert [p.name for p in tmp_path.iterdir()] == ["episode.gif"]
    with pytest.raises(ValueError):
        record_gif(gym.make(FIXED_ID), lambda obs: 0, path)


V1_IDS = ("crop_verify/FixedObstacles-v1", "crop_verify/DynamicObstacles-v1", "crop_verify/Evaluation-v1")


def test_v0_is_unchanged_and_v1_has_its_own_arena_actions_and_friction():
    for env_id in ("crop_verify/FixedObstacles-v0", "crop_verify/DynamicObstacles-v0", "crop_verify/Evaluation-v0"):
        env = gym.make(env_id).unwrapped
        assert env.layout.size == ARENA_SIZE and env.actions == ACTIONS and env.friction == 0.0
        assert env.goal_range == (1.0, 3.0)
    assert [ENV_IDS[i][1] for i in V1_IDS] == [250, 250, 400]
    for env_id in V1_IDS:
        env = gym.make(env_id).unwrapped
        assert env.layout.size == 6.0 and env.actions == ACTIONS_V1 and env.friction == 1.0
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
    (v, _), (v_arc, w_arc), (v_right, w_right) = ACTIONS_V1[:3]
    assert v == 0.22 and 0 < v_arc == v_right < v and w_arc == -w_right > 0
    assert all(abs(v) + abs(w) * 0.08 <= 0.23 for v, w in ACTIONS_V1)  # the Burger's wheels: 0.22 m/s at most


def test_v1_goal_distance_is_normalised_by_its_own_diagonal():
    env = NavigationEnv(Layout("big", size=6.0))
    obs, _ = env.reset(seed=0, options={"start": (1.0, 1.0, 0.0), "goal": (4.0, 5.0)})
    assert obs[21] == pytest.approx(5.0 / (6.0 * math.sqrt(2)), abs=1e-6)


def test_friction_slows_a_robot_pushing_along_a_wall():
    def slide(friction: float) -> float:
        env = NavigationEnv(Layout("big", size=6.0), friction=friction)
        env.reset(seed=0, options={"start": (1.0, 6.0 - ROBOT_RADIUS - 0.001, math.radians(30)), "goal": (5.0, 1.0)})
        for _ in range(10):
            env.step(0)
        return env.robot.position.x - 1.0

    free, rubbed = slide(0.0), slide(1.0)
    assert free == pytest.approx(0.22 * math.cos(math.radians(30)), abs=0.01) and rubbed < 0.7 * free


def detour_ratios(env_id: str, episodes: int, seed: int) -> np.ndarray:
    """Grid-planner path / straight line from start to goal for the episodes of seeds ``seed``, ..."""
    env = gym.make(env_id).unwrapped
    out = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        dist = geodesic_distances(env.layout, env.goal, cell=0.1)
        x, y = env.robot.position
        out.append(dist[int(y / 0.1), int(x / 0.1)] / math.dist((x, y), env.goal))
    return np.array(out)


@pytest.mark.slow
def test_evaluation_v1_has_no_dead_ends_and_v0_keeps_its_trap():
    assert detour_ratios("crop_verify/Evaluation-v1", 25, 1000).max() < 1.45
    assert detour_ratios("crop_verify/Evaluation-v0", 25, 1000).max() > 1.6  # the corridor above the wall stub


def test_geodesic_distances_go_around_a_wall():
    wall = Layout("wall", boxes=((1.9, 0.0, 2.1, 3.0),))
    dist = geodesic_distances(wall, (3.0, 1.0), cell=0.1)
    assert dist[10, 30] == 0.0 and dist[10, 10] > 2 * 2.0  # (1, 1) must go over the wall's end at y = 3
    assert np.isinf(geodesic_distances(wall, (2.0, 1.0), cell=0.1)).all()  # a goal inside the wall
