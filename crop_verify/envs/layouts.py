"""Arena layouts of the mapless-navigation environments.

Every arena is a walled square of ``ARENA_SIZE`` metres, coordinates ``(x, y)`` in ``[0, ARENA_SIZE]``.
Static obstacles are axis-aligned boxes ``(xmin, ymin, xmax, ymax)`` (the inner walls of rooms and corridors
are thin boxes too). Moving obstacles are cylinders of one radius; cylinder ``k`` keeps its centre inside its
zone ``zones[k]`` (a box of centre positions), which never overlaps a static box, since pymunk does not
collide kinematic with static bodies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARENA_SIZE = 4.0
"""Side of every arena, metres."""

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Layout:
    """A static arena description: boxes, and moving cylinders with their zones and speed."""

    name: str
    boxes: tuple[Box, ...] = ()
    zones: tuple[Box, ...] = ()
    cylinder_radius: float = 0.15
    cylinder_speed: float = 0.1

    def __post_init__(self) -> None:
        for b in self.boxes + self.zones:
            if not (0.0 <= b[0] < b[2] <= ARENA_SIZE and 0.0 <= b[1] < b[3] <= ARENA_SIZE):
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
two boxes and two cylinders."""

LAYOUTS = {layout.name: layout for layout in (FIXED, DYNAMIC, EVALUATION)}
