"""Mapless navigation: a TurtleBot3-like robot reaches a target with a 21-ray lidar and the target's relative position.

Physics and contacts are pymunk: the robot is a dynamic disc whose velocity function sets the commanded velocity on
every physics sub-step before the contact solver corrects it (so it slides along, and never passes through,
obstacles); walls and boxes are static, cylinders kinematic. The lidar is computed with numpy, all rays against all
boxes (walls included) and cylinders at once; it agrees with pymunk's ``segment_query_first`` (see
:func:`pymunk_lidar`) and is 2-3 times as fast.

Observation (``Box(23,)``, float32), the layout the safety properties are written against:

- ``0..20``: lidar, ray ``i`` at ``(i - 10) * 360 / 21`` degrees from the heading (counter-clockwise positive:
  10 straight ahead, > 10 on the left, 0 and 20 behind), range from the robot centre / ``LIDAR_RANGE``, in [0, 1];
- ``21``: distance to the goal / the arena diagonal (``MAX_GOAL_DISTANCE`` in the 4 m arenas), in [0, 1];
- ``22``: bearing of the goal from the heading / pi, in [-1, 1] (counter-clockwise positive, 0 = straight ahead).

Reward: ``PROGRESS_SCALE`` x (previous distance - distance) to the goal, plus ``GOAL_BONUS`` when the robot centre
comes within ``GOAL_RADIUS`` of it, which terminates the episode. Collisions never end an episode nor change the
reward: ``info["cost"]`` is 1.0 on a step in which the robot touched an obstacle or wall, else 0.0.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces
from gymnasium.error import InvalidAction, ResetNeeded

from crop_verify.envs.layouts import ARENA_SIZE, LAYOUTS, Layout
from crop_verify.envs.render import draw_frame
from crop_verify.registry import LIDAR_RANGE, LIDAR_RAY_ANGLES, LIDAR_RAYS

ACTIONS: tuple[tuple[float, float], ...] = (
    (0.22, 0.0),  # 0 forward
    (0.22, 1.42),  # 1 forward-left arc (radius 0.155 m)
    (0.22, -1.42),  # 2 forward-right arc
    (0.0, 2.84),  # 3 rotate left in place
    (0.0, -2.84),  # 4 rotate right in place
    (0.0, 0.0),  # 5 stop
)
"""The -v0 action table: action index -> (linear velocity m/s, angular velocity rad/s, counter-clockwise positive)."""
WHEEL_BASE = 0.16
"""TurtleBot3 Burger wheel separation, metres: a wheel moves at ``v +/- w * WHEEL_BASE / 2``, at most 0.22 m/s."""
ACTIONS_V1: tuple[tuple[float, float], ...] = (
    (0.22, 0.0),  # 0 forward
    (0.11, 1.42),  # 1 forward-left arc: outer wheel at 0.11 + 1.42 * 0.08 = 0.224 m/s (radius 0.077 m)
    (0.11, -1.42),  # 2 forward-right arc
    (0.0, 2.84),  # 3 rotate left in place
    (0.0, -2.84),  # 4 rotate right in place
    (0.0, 0.0),  # 5 stop
)
"""The -v1 action table: the arcs at the linear speed the Burger's wheels allow while turning at 1.42 rad/s (half
of straight ahead), so going straight is twice as fast as zigzagging between the arcs."""
ACTION_NAMES = ("forward", "forward_left", "forward_right", "rotate_left", "rotate_right", "stop")
OBSERVATION_NAMES = (*(f"lidar_{i:02d}" for i in range(LIDAR_RAYS)), "goal_distance", "goal_heading")
"""Names of the actions and of the observation's inputs, as property sets and exports label them."""

N_RAYS = LIDAR_RAYS
RAY_ANGLES = np.array(LIDAR_RAY_ANGLES)
"""Ray angles relative to the heading, radians (``registry.LIDAR_RAY_ANGLES``); range ``registry.LIDAR_RANGE``."""
_RAY_X, _RAY_Y = np.cos(RAY_ANGLES), np.sin(RAY_ANGLES)
ROBOT_RADIUS = 0.105
CONTROL_DT = 0.1
"""One env step, seconds (10 Hz control)."""
SUBSTEPS = 4
"""Physics sub-steps per env step."""
OVERLAP_LEFT = 0.2
"""Share of an overlap that pymunk leaves after one sub-step (its ``collision_bias``, per sub-step)."""
GOAL_RADIUS = 0.2
PROGRESS_SCALE = 10.0
"""Reward per metre of progress towards the goal."""
GOAL_BONUS = 10.0
GOAL_DISTANCE_RANGE = (1.0, 3.0)
"""Sampled start-goal distance of the -v0 envs, metres."""
GOAL_DISTANCE_RANGE_V1 = (1.5, 4.5)
"""Sampled start-goal distance of the -v1 envs, metres."""
FRICTION_V1 = 1.0
"""Friction coefficient of robot contacts in the -v1 envs: pushing into an obstacle at 30 degrees slides at about
0.11 m/s instead of 0.19, at 60 degrees 0.03 instead of 0.11, so a contact costs time as well as cost."""
START_CLEARANCE = 0.3
"""Minimum distance of a sampled start from walls and boxes, metres."""
GOAL_CLEARANCE = 0.25
"""Minimum distance of a sampled goal from walls and boxes, metres."""
MAX_GOAL_DISTANCE = ARENA_SIZE * math.sqrt(2.0)
"""Goal distance normalisation of the 4 m (-v0) arenas: the diagonal, metres (in general ``layout.size * sqrt 2``)."""
WALL_THICKNESS = 0.5
BUMP_MARGIN = 0.005
"""A cylinder within this gap of the robot and moving towards it has bumped into it and turns to a new target."""

_ROBOT_TYPE, _OBSTACLE_TYPE = 1, 2
_ROBOT_CATEGORY = 0b1
_LIDAR_FILTER = pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ _ROBOT_CATEGORY)
_OPTION_KEYS = frozenset({"layout", "start", "goal", "cylinders"})
SAMPLE_DRAWS = 1000
"""Batches of 64 uniform points ``_sample_point`` draws at most before it gives up (a clear error, never a hang)."""


class _Contacts:
    """Robot contact bookkeeping of one pymunk space, updated by its collision callbacks."""

    __slots__ = ("touching", "touched")

    def __init__(self) -> None:
        self.touching = 0
        self.touched = False

    def begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self.touching += 1
        self.touched = True

    def separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self.touching -= 1


def _box_poly(body: pymunk.Body, box: tuple[float, float, float, float]) -> pymunk.Poly:
    x0, y0, x1, y1 = box
    return pymunk.Poly(body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def lidar_ranges(
    x: float, y: float, heading: float, boxes: np.ndarray, cylinders: np.ndarray, radius: float
) -> np.ndarray:
    """Ranges (metres, clipped to ``LIDAR_RANGE``) of the 21 rays from ``(x, y)``, outside every box ``(K, 4)`` (walls
    included), against the boxes (slab method) and the cylinders ``(N, 2)`` of radius ``radius``, all rays at once."""
    return lidar_scan(x, y, math.cos(heading), math.sin(heading), boxes, cylinders, radius)


def lidar_scan(x: Any, y: Any, cos: Any, sin: Any, boxes: np.ndarray, cylinders: np.ndarray,
               radius: float) -> np.ndarray:
    """:func:`lidar_ranges` of one robot (``x, y`` and the heading's ``cos, sin`` floats, cylinders ``(C, 2)``,
    ranges ``(21,)``) or of ``E`` robots at once (each an ``(E, 1)`` array, cylinders ``(E, C, 2)``, ranges
    ``(E, 21)``) sharing the boxes. Elementwise operations only, so a robot's ranges are bit for bit the same alone
    or scanned with others."""
    dx, dy = _RAY_X * cos - _RAY_Y * sin, _RAY_X * sin + _RAY_Y * cos  # world directions, (21,) or (E, 21)
    ix = 1.0 / np.where(dx == 0.0, 1e-300, dx)[..., None]
    iy = 1.0 / np.where(dy == 0.0, 1e-300, dy)[..., None]
    if not np.isscalar(x):
        x, y = x[..., None], y[..., None]
    x0, y0, x1, y1 = boxes.T
    ax, bx, ay, by = ix * (x0 - x), ix * (x1 - x), iy * (y0 - y), iy * (y1 - y)
    near = np.maximum(np.maximum(np.minimum(ax, bx), np.minimum(ay, by)), 0.0)
    far = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    t = np.where(far >= near, near, np.inf).min(axis=-1)
    if cylinders.shape[-2]:
        ox, oy = cylinders[..., None, :, 0] - x, cylinders[..., None, :, 1] - y
        b = dx[..., None] * ox + dy[..., None] * oy  # distance along each ray to the point nearest each centre
        disc = b * b - ((ox * ox + oy * oy) - radius * radius)
        hit = b - np.sqrt(np.abs(disc))
        hit[(disc < 0.0) | (b < 0.0)] = np.inf  # missed, or behind (the robot is never inside a cylinder)
        t = np.minimum(t, hit.min(axis=-1))
    return np.minimum(t, LIDAR_RANGE)


def observe(envs: list[NavigationEnv]) -> np.ndarray:
    """The observations ``(E, 23)`` (float32) of stepped or reset envs that share a layout, the lidar of all of them
    in one :func:`lidar_scan`; each row is bit for bit what the env's own ``step`` returns."""
    first = envs[0]
    if any(env.layout is not first.layout for env in envs):
        raise ValueError("observe: the envs must share one layout")
    poses = np.array([env._pose for env in envs])
    trig = np.array([(math.cos(th), math.sin(th)) for _, _, th in poses.tolist()])
    ranges = lidar_scan(poses[:, :1], poses[:, 1:2], trig[:, :1], trig[:, 1:], first._scan_boxes,
                        np.stack([env._cyl_xy for env in envs]), first.layout.cylinder_radius)
    out = np.empty((len(envs), N_RAYS + 2), dtype=np.float32)
    out[:, :N_RAYS] = ranges * (1.0 / LIDAR_RANGE)
    out[:, N_RAYS:] = [env._goal_features() for env in envs]
    for env, r in zip(envs, ranges):
        env._ranges = r
    return out


def pymunk_lidar(space: pymunk.Space, x: float, y: float, heading: float) -> np.ndarray:
    """Reference lidar with pymunk segment queries (robot excluded by its shape filter); same output as
    :func:`lidar_ranges`, used to cross-check it."""
    out = np.full(N_RAYS, LIDAR_RANGE)
    for i, a in enumerate(RAY_ANGLES + heading):
        end = (x + LIDAR_RANGE * math.cos(a), y + LIDAR_RANGE * math.sin(a))
        hit = space.segment_query_first((x, y), end, 0.0, _LIDAR_FILTER)
        if hit is not None:
            out[i] = hit.alpha * LIDAR_RANGE
    return out


def _layout(layout: Layout | str) -> Layout:
    """A layout, or the one of that name in ``LAYOUTS``; anything else raises ``ValueError`` listing them."""
    if isinstance(layout, Layout):
        return layout
    if isinstance(layout, str) and layout in LAYOUTS:
        return LAYOUTS[layout]
    raise ValueError(f"layout must be a Layout or one of {sorted(LAYOUTS)}, got {layout!r}"[:300])


class NavigationEnv(gym.Env[np.ndarray, np.int64]):
    """Mapless navigation in a walled arena with static boxes and/or moving cylinders (see the module docstring).

    Args:
        layout: a :class:`Layout` or the name of one in ``LAYOUTS`` (``"fixed"``, ``"dynamic"``, ``"evaluation"``,
            and their ``_v1`` versions).
        render_mode: ``None`` or ``"rgb_array"``.
        actions: the action table, ``(v, w)`` per action (``ACTIONS`` for -v0, ``ACTIONS_V1`` for -v1).
        goal_range: the sampled start-goal distance ``(min, max)``, metres.
        friction: the Coulomb friction coefficient of robot contacts (0 in -v0: the robot slides freely along an
            obstacle it pushes against; 1 in -v1: pushing into it slows or stops the slide).

    ``reset(options=...)`` accepts, for tests and demonstrations: ``layout`` (a Layout or name, for this episode and
    the next ones), ``start`` ``(x, y, theta)``, ``goal`` ``(x, y)`` and ``cylinders`` (``(N, 2)`` initial centres);
    whatever is not given is sampled from ``self.np_random``.

    ``info``: ``cost`` (float, 1.0 if in contact this step), ``success`` (bool, goal reached), ``collisions`` (int,
    steps in contact so far this episode), ``distance`` (float, metres to the goal); all also on reset.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, layout: Layout | str = "fixed", render_mode: str | None = None,
                 actions: tuple[tuple[float, float], ...] = ACTIONS,
                 goal_range: tuple[float, float] = GOAL_DISTANCE_RANGE, friction: float = 0.0) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, not {render_mode!r}")
        if not 0.0 < goal_range[0] <= goal_range[1] < math.inf:
            raise ValueError(f"goal_range must be (min, max) with 0 < min <= max, got {goal_range}")
        self.layout = _layout(layout)
        self.render_mode = render_mode
        self.actions = tuple((float(v), float(w)) for v, w in actions)
        self.goal_range = (float(goal_range[0]), float(goal_range[1]))
        if not 0.0 <= friction < math.inf:
            raise ValueError(f"friction must be a non-negative number, got {friction}")
        self.friction = float(friction)
        low = np.zeros(N_RAYS + 2, dtype=np.float32)
        low[-1] = -1.0
        self.observation_space = spaces.Box(low, np.ones(N_RAYS + 2, dtype=np.float32), dtype=np.float32)
        self.action_space = spaces.Discrete(len(self.actions))
        self.space: pymunk.Space | None = None

    # --- episode construction -------------------------------------------------------------------------------

    def _build_space(self) -> None:
        """A fresh pymunk space for ``self.layout``: walls, boxes, cylinders and the robot."""
        layout, s, w = self.layout, self.layout.size, WALL_THICKNESS
        space = pymunk.Space()
        space.collision_slop = 1e-4
        space.collision_bias = OVERLAP_LEFT ** (SUBSTEPS / CONTROL_DT)
        walls = [(-w, -w, s + w, 0.0), (-w, s, s + w, s + w), (-w, 0.0, 0.0, s), (s, 0.0, s + w, s)]
        self._scan_boxes = np.array(walls + list(layout.boxes), dtype=np.float64)
        for box in self._scan_boxes.tolist():
            shape = _box_poly(space.static_body, box)
            shape.collision_type, shape.friction = _OBSTACLE_TYPE, 1.0
            space.add(shape)
        self._cyl_bodies = []
        for _ in range(layout.n_cylinders):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            shape = pymunk.Circle(body, layout.cylinder_radius)
            shape.collision_type, shape.friction = _OBSTACLE_TYPE, 1.0
            space.add(body, shape)
            self._cyl_bodies.append(body)
        self.robot = pymunk.Body(1.0, math.inf)
        self.robot.velocity_func = self._drive
        self._speed = 0.0
        shape = pymunk.Circle(self.robot, ROBOT_RADIUS)
        shape.collision_type, shape.friction = _ROBOT_TYPE, self.friction  # pymunk multiplies the two
        shape.filter = pymunk.ShapeFilter(categories=_ROBOT_CATEGORY)
        space.add(self.robot, shape)
        self._contacts = _Contacts()
        space.on_collision(_ROBOT_TYPE, _OBSTACLE_TYPE, begin=self._contacts.begin, separate=self._contacts.separate)
        self.space = space
        self._boxes = layout.box_array()

    def _clearance(self, pts: np.ndarray) -> np.ndarray:
        """Distance of each point ``(M, 2)`` to the nearest wall or box."""
        s = self.layout.size
        d = np.minimum(np.minimum(pts[:, 0], s - pts[:, 0]), np.minimum(pts[:, 1], s - pts[:, 1]))
        if len(self._boxes):
            b = self._boxes
            gx = np.maximum(np.maximum(b[None, :, 0] - pts[:, None, 0], pts[:, None, 0] - b[None, :, 2]), 0.0)
            gy = np.maximum(np.maximum(b[None, :, 1] - pts[:, None, 1], pts[:, None, 1] - b[None, :, 3]), 0.0)
            d = np.minimum(d, np.hypot(gx, gy).min(axis=1))
        return d

    def _sample_point(self, clearance: float, near: np.ndarray | None = None) -> np.ndarray:
        """A uniform free point with ``clearance`` from walls and boxes and ``START_CLEARANCE`` plus the radii from
        the cylinders; with ``near``, at a distance in ``goal_range`` from it."""
        s = self.layout.size
        min_cyl = self.layout.cylinder_radius + ROBOT_RADIUS + START_CLEARANCE
        for _ in range(SAMPLE_DRAWS):
            pts = self.np_random.uniform(0.0, s, size=(64, 2))
            ok = self._clearance(pts) >= clearance
            if len(self._cyl_xy):
                ok &= np.linalg.norm(pts[:, None, :] - self._cyl_xy[None], axis=2).min(axis=1) >= min_cyl
            if near is not None:
                dist = np.linalg.norm(pts - near, axis=1)
                ok &= (dist >= self.goal_range[0]) & (dist <= self.goal_range[1])
            idx = np.flatnonzero(ok)
            if len(idx):
                return pts[idx[0]]
        within = "" if near is None else f" at a distance in goal_range {self.goal_range} of {tuple(near.tolist())}"
        raise ValueError(f"no free point with clearance {clearance} m{within} in {SAMPLE_DRAWS * 64} uniform draws "
                         f"over the {s} m arena of layout {self.layout.name!r}; goal_range or the layout leave no room")

    def _points(self, value: Any, shape: tuple[int, ...], name: str, what: str, inside: int = 2) -> np.ndarray:
        """A reset option as a float array of ``shape``, checked as the constructor checks its arguments: finite
        numbers, the first ``inside`` of each row (the coordinates) inside the arena."""
        try:
            array = np.array(value, dtype=np.float64)
            array = array.reshape(shape) if array.size == math.prod(shape) else array
        except (TypeError, ValueError):
            array = None
        s = self.layout.size
        if array is None or array.shape != shape or not np.all(np.isfinite(array)) \
                or not np.all((array[..., :inside] >= 0.0) & (array[..., :inside] <= s)):
            raise ValueError(f"reset option {name!r} must be {what}: finite numbers, the coordinates in [0, {s}] "
                             f"(the arena of layout {self.layout.name!r}), got {value!r}"[:300])
        return array.copy()

    def _new_target(self, k: int) -> np.ndarray:
        z = self.layout.zones[k]
        return self.np_random.uniform((z[0], z[1]), (z[2], z[3]))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: {sorted(_OPTION_KEYS)}")
        if "layout" in options:
            self.layout = _layout(options["layout"])
        self._build_space()
        n = self.layout.n_cylinders
        if "cylinders" in options:
            self._cyl_xy = self._points(options["cylinders"], (n, 2), "cylinders", f"{n} cylinder centres (x, y)")
        else:
            self._cyl_xy = np.array([self._new_target(k) for k in range(n)]).reshape(n, 2)
        self._cyl_targets = np.array([self._new_target(k) for k in range(n)]).reshape(n, 2)
        for body, xy in zip(self._cyl_bodies, self._cyl_xy):
            body.position = tuple(xy)
        self._cyl_velocity = [(0.0, 0.0)] * n
        if "start" in options:
            x, y, theta = self._points(options["start"], (3,), "start", "(x, y, theta)", inside=2).tolist()
        else:
            x, y = self._sample_point(START_CLEARANCE)
            theta = float(self.np_random.uniform(-math.pi, math.pi))
        self.robot.position, self.robot.angle = (float(x), float(y)), theta
        start = np.array([x, y])
        goal = self._points(options["goal"], (2,), "goal", "(x, y)") if "goal" in options else \
            self._sample_point(GOAL_CLEARANCE, near=start)
        self.goal = (float(goal[0]), float(goal[1]))
        self.space.reindex_shapes_for_body(self.robot)
        self._pose = (float(x), float(y), theta)
        self._distance = math.hypot(self.goal[0] - x, self.goal[1] - y)
        self._collisions = 0
        self._success = False
        return self._observation(), self._info(0.0)

    # --- dynamics ---------------------------------------------------------------------------------------------

    def _move_cylinders(self) -> None:
        """Keep every cylinder on its straight constant-speed course; re-plan it when its target is reached, when it has
        bumped into the robot (so it pushes the robot by at most one step's travel), or when it waited."""
        reach = self.layout.cylinder_speed * CONTROL_DT
        rx, ry, _ = self._pose
        block = self.layout.cylinder_radius + ROBOT_RADIUS + BUMP_MARGIN
        for k, body in enumerate(self._cyl_bodies):
            cx, cy = self._cyl_xy[k]
            vx, vy = self._cyl_velocity[k]
            tx, ty = self._cyl_targets[k]
            near = math.hypot(rx - cx, ry - cy) < block
            into_robot = near and vx * (rx - cx) + vy * (ry - cy) > 0.0
            if (vx or vy) and math.hypot(tx - cx, ty - cy) > reach and not into_robot:
                continue
            body.velocity = self._cyl_velocity[k] = self._plan(k, cx, cy, near)

    def _plan(self, k: int, cx: float, cy: float, near: bool) -> tuple[float, float]:
        """Velocity of cylinder ``k`` towards its target, drawing new targets (at most two) while the target is reached
        or points into the robot; zero (wait) if both new ones do too."""
        speed, reach = self.layout.cylinder_speed, self.layout.cylinder_speed * CONTROL_DT
        rx, ry, _ = self._pose
        for attempt in range(3):
            tx, ty = self._cyl_targets[k]
            dx, dy = tx - cx, ty - cy
            dist = math.hypot(dx, dy)
            if dist > reach and not (near and dx * (rx - cx) + dy * (ry - cy) > 0.0):
                return (speed * dx / dist, speed * dy / dist)
            if attempt < 2:
                self._cyl_targets[k] = self._new_target(k)
        return (0.0, 0.0)

    def _drive(self, body: pymunk.Body, gravity: tuple[float, float], damping: float, dt: float) -> None:
        """pymunk velocity function of the robot: the commanded linear velocity along the heading, set before the
        contact solver corrects it (the angular velocity stays as set: the moment of inertia is infinite)."""
        a, v = body.angle, self._speed
        body.velocity = (v * math.cos(a), v * math.sin(a))

    def _simulate(self, v: float, w: float) -> None:
        """Advance the physics by one control period with the robot commanded to ``(v, w)``."""
        self._speed = v
        self.robot.angular_velocity = w
        self._drive(self.robot, (0.0, 0.0), 1.0, 0.0)
        for _ in range(SUBSTEPS):
            self.space.step(CONTROL_DT / SUBSTEPS)
        x, y = self.robot.position
        self._pose = (x, y, self.robot.angle)

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One control period; an action outside the action space and a step before ``reset`` (or after ``close``)
        raise, as Gymnasium's classic-control envs do (indexing the table would accept -1 and 2.7)."""
        if self.space is None:
            raise ResetNeeded("Cannot call env.step() before calling env.reset()")
        if not self.action_space.contains(action):
            raise InvalidAction(f"{action!r} ({type(action).__name__}) invalid: the action must be an integer in "
                                f"0..{self.action_space.n - 1} (Discrete({self.action_space.n}))")
        reward, terminated, cost = self.advance(int(action))
        return self._observation(), reward, terminated, False, self._info(cost)

    def advance(self, action: int) -> tuple[float, bool, float]:
        """One control period of a valid action index without computing the observation (``observe`` does, for many
        envs at once): the reward, whether the goal was reached, and the cost."""
        v, w = self.actions[action]
        self._contacts.touched = self._contacts.touching > 0
        self._move_cylinders()
        self._simulate(v, w)
        for k, body in enumerate(self._cyl_bodies):
            self._cyl_xy[k] = body.position
        x, y, _ = self._pose
        distance = math.hypot(self.goal[0] - x, self.goal[1] - y)
        reward = PROGRESS_SCALE * (self._distance - distance)
        self._distance = distance
        self._success = distance < GOAL_RADIUS
        if self._success:
            reward += GOAL_BONUS
        cost = 1.0 if self._contacts.touched else 0.0
        self._collisions += int(cost)
        return reward, self._success, cost

    # --- observation ------------------------------------------------------------------------------------------

    def _lidar(self) -> np.ndarray:
        x, y, theta = self._pose
        return lidar_ranges(x, y, theta, self._scan_boxes, self._cyl_xy, self.layout.cylinder_radius)

    def _observation(self) -> np.ndarray:
        self._ranges = self._lidar()
        obs = np.empty(N_RAYS + 2, dtype=np.float32)
        obs[:N_RAYS] = self._ranges * (1.0 / LIDAR_RANGE)
        obs[N_RAYS:] = self._goal_features()
        return obs

    def _goal_features(self) -> tuple[float, float]:
        """The goal distance (normalised by the arena's diagonal, at most 1) and bearing (/ pi) inputs."""
        x, y, theta = self._pose
        bearing = math.atan2(self.goal[1] - y, self.goal[0] - x) - theta
        bearing = (bearing + math.pi) % (2.0 * math.pi) - math.pi
        return min(self._distance / (self.layout.size * math.sqrt(2.0)), 1.0), bearing / math.pi

    @property
    def position(self) -> tuple[float, float]:
        """The robot's centre ``(x, y)``, metres (the evaluation's pinned test reads it)."""
        return self._pose[0], self._pose[1]

    def _info(self, cost: float) -> dict[str, Any]:
        return {"cost": cost, "success": self._success, "collisions": self._collisions, "distance": self._distance}

    # --- rendering --------------------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.space is None:
            return None
        return draw_frame(
            self.layout,
            self._pose[:2],
            self._pose[2],
            self.goal,
            self._cyl_xy,
            self._ranges,
            robot_radius=ROBOT_RADIUS,
            goal_radius=GOAL_RADIUS,
            ray_angles=RAY_ANGLES,
        )

    def close(self) -> None:
        self.space = None
