"""Arena layouts of the mapless-navigation environments.

Every arena is a walled square of ``Layout.size`` metres (``ARENA_SIZE`` = 4 m in the -v0 layouts, 6 m in the -v1
ones), coordinates ``(x, y)`` in ``[0, size]``.
Static obstacles are axis-aligned boxes ``(xmin, ymin, xmax, ymax)`` (the inner walls of rooms and corridors
are thin boxes too). Moving obstacles are cylinders of one radius; cylinder ``k`` keeps its centre inside its
zone ``zones[k]`` (a box of centre positions), which never overlaps a static box, since pymunk does not
collide kinematic with static bodies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARENA_SIZE = 4.0
"""Side of the -v0 arenas (the default ``Layout.size``), metres."""
ARENA_SIZE_V1 = 6.0
"""Side of the -v1 arenas, metres: large enough for rays to reach the lidar's 3.5 m (docs/environments.md)."""

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Layout:
    """A static arena description: side, boxes, and moving cylinders with their zones and speed."""

    name: str
    boxes: tuple[Box, ...] = ()
    zones: tuple[Box, ...] = ()
    cylinder_radius: float = 0.15
    cylinder_speed: float = 0.1
    size: float = ARENA_SIZE

    def __post_init__(self) -> None:
        if not self.size > 0:
            raise ValueError(f"layout {self.name!r}: size must be positive, got {self.size}")
        for b in self.boxes + self.zones:
            if not (0.0 <= b[0] < b[2] <= self.size and 0.0 <= b[1] < b[3] <= self.size):
                raise ValueError(f"layout {self.name!r}: box {b} is not inside the arena")
        r = self.cylinder_radius
        for z in self.zones:
            for b in self.boxes:
                if z[0] - r < b[2] and b[0] < z[2] + r and z[1] - r < b[3] and b[1] < z[3] + r:
                    raise ValueError(f"layout {self.name!r}: cylinder zone {z} overlaps box {b}")

    @property
    def n_cylinders(self) -> int:
        return len(self.zones)

    def box_array(self) -> np.ndarray:
        """Boxes as a float64 array of shape (K, 4)."""
        return np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)


FIXED = Layout(
    name="fixed",
    boxes=(
        (0.8, 0.8, 1.3, 1.3),
        (2.8, 0.8, 3.3, 1.4),
        (1.7, 1.7, 2.3, 2.3),
        (0.8, 2.6, 1.4, 3.1),
        (2.7, 2.7, 3.2, 3.2),
    ),
)
"""FixedObstacles: five boxes of 0.5-0.6 m, one in the centre and four around it."""

_INNER = 0.15 + 0.05
DYNAMIC = Layout(
    name="dynamic",
    zones=((_INNER, _INNER, ARENA_SIZE - _INNER, ARENA_SIZE - _INNER),) * 4,
)
"""DynamicObstacles: an empty arena with four cylinders (radius 0.15 m, 0.1 m/s) roaming all of it."""

EVALUATION = Layout(
    name="evaluation",
    boxes=(
        (1.9, 0.0, 2.1, 1.4),
        (1.9, 2.2, 2.1, 4.0),
        (2.1, 2.9, 3.2, 3.1),
        (0.5, 2.8, 1.0, 3.3),
        (2.9, 0.6, 3.4, 1.1),
    ),
    zones=((0.3, 0.3, 1.6, 2.4), (2.35, 1.35, 3.75, 2.65)),
)
"""Evaluation (never used in training): two rooms joined by a 0.8 m door, a corridor stub in the right room,
two boxes and two cylinders. Its corridor above the wall stub is a dead end: kept as the trap scenario."""


FIXED_V1 = Layout(
    name="fixed_v1",
    size=ARENA_SIZE_V1,
    boxes=(
        (0.7, 0.7, 1.3, 1.2),
        (2.0, 0.9, 2.6, 1.6),
        (3.4, 0.5, 3.9, 1.1),
        (4.6, 0.9, 5.3, 1.4),
        (0.9, 2.0, 1.5, 2.8),
        (2.7, 2.2, 3.7, 2.6),
        (4.4, 2.0, 4.9, 2.7),
        (0.4, 3.6, 1.1, 4.0),
        (1.9, 3.3, 2.4, 4.1),
        (3.2, 3.4, 3.8, 3.9),
        (4.6, 3.3, 5.4, 3.8),
        (1.0, 4.8, 1.6, 5.3),
        (2.6, 4.6, 3.3, 5.1),
        (4.0, 4.7, 4.5, 5.4),
    ),
)
"""FixedObstacles-v1: fourteen boxes of 0.4-1.0 m in a 6 m arena (14 % of its floor), in four staggered rows with
gaps of 0.5-0.9 m, so that most straight lines to a goal are blocked while lanes between the rows stay open (rays
reach 3.5 m)."""

_INNER_V1 = 0.15 + 0.05
DYNAMIC_V1 = Layout(
    name="dynamic_v1",
    size=ARENA_SIZE_V1,
    zones=((_INNER_V1, _INNER_V1, ARENA_SIZE_V1 - _INNER_V1, ARENA_SIZE_V1 - _INNER_V1),) * 10,
    cylinder_speed=0.15,
)
"""DynamicObstacles-v1: a 6 m arena with ten cylinders (radius 0.15 m, 0.15 m/s) roaming all of it."""

EVALUATION_V1 = Layout(
    name="evaluation_v1",
    size=ARENA_SIZE_V1,
    boxes=(
        (1.0, 1.2, 2.4, 1.5),
        (3.8, 0.8, 4.2, 2.2),
        (1.4, 3.0, 1.9, 3.6),
        (2.9, 2.6, 3.4, 3.3),
        (4.3, 3.6, 5.3, 4.0),
        (0.6, 4.6, 1.6, 5.0),
        (2.6, 4.7, 3.0, 5.5),
    ),
    zones=((0.3, 2.0, 1.0, 4.2), (4.5, 0.4, 5.7, 3.3), (3.3, 4.3, 5.7, 5.7)),
)
"""Evaluation-v1 (never used in training): bars and boxes unlike the training ones and three cylinders, every
obstacle convex and every gap wider than the robot, so no start is in a dead end (checked with a grid planner,
``tests/test_envs.py``)."""

LAYOUTS = {layout.name: layout for layout in (FIXED, DYNAMIC, EVALUATION, FIXED_V1, DYNAMIC_V1, EVALUATION_V1)}


def geodesic_distances(layout: Layout, goal: tuple[float, float], clearance: float = 0.105,
                       cell: float = 0.05) -> np.ndarray:
    """Shortest-path distance (metres) from every cell centre of a ``cell``-metre grid to ``goal``, moving in 8
    directions through cells at least ``clearance`` (the robot radius) from walls and boxes; ``inf`` where the goal
    cannot be reached. Row ``i``, column ``j`` is the cell centred at ``((j + 0.5) cell, (i + 0.5) cell)``.

    The grid planner behind the dead-end check of the evaluation layouts: a start whose path to the goal is much longer
    than the straight line has to drive away from the goal first, which a greedy policy does not do.
    """
    import heapq

    n = int(round(layout.size / cell))
    centres = (np.arange(n) + 0.5) * cell
    x, y = np.meshgrid(centres, centres)
    free = np.minimum(np.minimum(x, layout.size - x), np.minimum(y, layout.size - y)) >= clearance
    for x0, y0, x1, y1 in layout.boxes:
        gx, gy = np.maximum(np.maximum(x0 - x, x - x1), 0.0), np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        free &= np.hypot(gx, gy) >= clearance
    dist = np.full((n, n), np.inf)
    gi, gj = min(int(goal[1] / cell), n - 1), min(int(goal[0] / cell), n - 1)
    if not free[gi, gj]:
        return dist
    dist[gi, gj] = 0.0
    steps = [(di, dj, cell * float(np.hypot(di, dj))) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    heap = [(0.0, gi, gj)]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di, dj, w in steps:
            a, b = i + di, j + dj
            if 0 <= a < n and 0 <= b < n and free[a, b] and free[i, b] and free[a, j] and d + w < dist[a, b]:
                dist[a, b] = d + w
                heapq.heappush(heap, (d + w, a, b))
    return dist
