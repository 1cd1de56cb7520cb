"""Drawing the navigation arena as an RGB image (plain numpy), marking contact, and writing frames to a GIF
(Pillow) with a caption strip under each frame."""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from crop_verify.envs.layouts import Layout
from crop_verify.io import atomic_write_bytes

if TYPE_CHECKING:
    import gymnasium as gym

PIXELS_PER_METRE = 100
"""Image scale: a 4 m arena gives a 400 x 400 image, a 6 m one 600 x 600."""

_BACKGROUND = (245, 245, 240)
_BOX = (110, 110, 120)
_CYLINDER = (230, 140, 40)
_RAY = (240, 120, 120)
_GOAL = (60, 170, 80)
_ROBOT = (40, 90, 200)
_HEADING = (255, 255, 255)
_BORDER = (30, 30, 30)
_CONTACT = (220, 30, 30)
_CAPTION = (255, 255, 255)
_PALETTE = (_BACKGROUND, _BOX, _CYLINDER, _RAY, _GOAL, _ROBOT, _HEADING, _BORDER, _CONTACT, _CAPTION)
"""Every colour a frame is drawn with: a GIF frame is mapped onto them (no per-frame palette search)."""
CAPTION_PIXELS = 18
"""Height of the caption strip under a frame: one line of Pillow's default font."""


def _disc(img: np.ndarray, cx: float, cy: float, r: float, color: tuple[int, int, int], inner: float = 0.0) -> None:
    """Fill a disc of centre ``(cx, cy)`` and radius ``r`` (metres), or the ring outside radius ``inner``."""
    k, h = PIXELS_PER_METRE, img.shape[0]
    col, row, rp = cx * k, h - cy * k, r * k
    r0, r1 = max(int(row - rp), 0), min(int(row + rp) + 2, img.shape[0])
    c0, c1 = max(int(col - rp), 0), min(int(col + rp) + 2, img.shape[1])
    if r0 >= r1 or c0 >= c1:
        return
    rr, cc = np.mgrid[r0:r1, c0:c1]
    d2 = (rr + 0.5 - row) ** 2 + (cc + 0.5 - col) ** 2
    img[r0:r1, c0:c1][(d2 <= rp * rp) & (d2 > (inner * k) ** 2)] = color


def _segment(img: np.ndarray, p: tuple[float, float], q: tuple[float, float], color: tuple[int, int, int]) -> None:
    """Draw a one-pixel line from ``p`` to ``q`` (metres)."""
    k, h = PIXELS_PER_METRE, img.shape[0]
    n = int(max(abs(q[0] - p[0]), abs(q[1] - p[1])) * k) + 2
    t = np.linspace(0.0, 1.0, n)
    cols = np.clip(((p[0] + t * (q[0] - p[0])) * k).astype(int), 0, img.shape[1] - 1)
    rows = np.clip((h - (p[1] + t * (q[1] - p[1])) * k).astype(int), 0, h - 1)
    img[rows, cols] = color


def draw_frame(
    layout: Layout,
    robot_xy: tuple[float, float],
    heading: float,
    goal: tuple[float, float],
    cylinders: np.ndarray,
    ranges: np.ndarray,
    *,
    robot_radius: float,
    goal_radius: float,
    ray_angles: np.ndarray,
) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 image: arena, boxes, cylinders, lidar rays (``ranges`` metres at ``ray_angles`` from
    the heading), goal (disc of the success radius), robot with a heading mark."""
    side = int(round(layout.size * PIXELS_PER_METRE))
    img = np.empty((side, side, 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    k = PIXELS_PER_METRE
    for x0, y0, x1, y1 in layout.boxes:
        img[side - int(round(y1 * k)) : side - int(round(y0 * k)), int(round(x0 * k)) : int(round(x1 * k))] = _BOX
    img[:3], img[-3:], img[:, :3], img[:, -3:] = _BORDER, _BORDER, _BORDER, _BORDER
    for cx, cy in cylinders:
        _disc(img, cx, cy, layout.cylinder_radius, _CYLINDER)
    x, y = robot_xy
    for a, r in zip(ray_angles + heading, ranges):
        _segment(img, (x, y), (x + r * np.cos(a), y + r * np.sin(a)), _RAY)
    _disc(img, goal[0], goal[1], goal_radius, _GOAL)
    _disc(img, x, y, robot_radius, _ROBOT)
    _segment(img, (x, y), (x + robot_radius * np.cos(heading), y + robot_radius * np.sin(heading)), _HEADING)
    return img


def mark_contact(frame: np.ndarray, robot_xy: tuple[float, float], robot_radius: float) -> np.ndarray:
    """A copy of ``frame`` with a red ring around the robot, drawn for a step in contact."""
    marked = frame.copy()
    _disc(marked, robot_xy[0], robot_xy[1], robot_radius + 0.05, _CONTACT, inner=robot_radius + 0.01)
    return marked


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float, captions: Sequence[str] | None = None,
              on_frame: Callable[[], None] | None = None) -> None:
    """Write ``frames`` (H, W, 3) uint8 to the GIF ``path`` atomically at ``fps``, each with its caption (one line) in
    a strip under it; ``on_frame`` is called after each frame is converted (progress)."""
    from PIL import Image, ImageDraw

    palette = Image.new("P", (1, 1))
    palette.putpalette([c for colour in _PALETTE for c in colour])
    images = []
    for k, frame in enumerate(frames):
        image = Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8))
        if captions is not None:
            framed = Image.new("RGB", (image.width, image.height + CAPTION_PIXELS), _BORDER)
            framed.paste(image)
            ImageDraw.Draw(framed).text((4, image.height + 3), captions[k], fill=_CAPTION)
            image = framed
        images.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
        if on_frame is not None:
            on_frame()
    data = io.BytesIO()
    images[0].save(data, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    atomic_write_bytes(path, data.getvalue())


def record_gif(
    env: gym.Env,
    policy: Callable[[np.ndarray], int],
    path: str | Path,
    max_steps: int = 500,
    seed: int | None = None,
) -> int:
    """Run one episode of ``policy`` (observation -> action) in ``env`` (made with ``render_mode="rgb_array"``) and
    write it to the GIF ``path`` atomically, at the env's ``render_fps``. Returns the number of steps taken."""
    if env.render_mode != "rgb_array":
        raise ValueError("record_gif needs an env made with render_mode='rgb_array'")
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    steps = 0
    while steps < max_steps:
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        frames.append(env.render())
        steps += 1
        if terminated or truncated:
            break
    write_gif(frames, path, env.metadata.get("render_fps", 10))
    return steps
