"""Drone frames: a pure function from one env's state to an RGB image (numpy only).

    frame = render(state, params)      # [height, 2 * height, 3] uint8

Left panel, top view: east to the right, north up; the bounds square |n|, |e| < 40.
Right panel, side view seen from the west: north to the right, altitude (-h) up; the
ground h = 0 (brown band), the ceiling h = -100 and the north bounds (dark lines).
In both: the target sphere (green disc of its true radius 3 m), the drone's four arms
(front arm red, the others dark grey) and centre (blue) drawn 2.5x enlarged so its
attitude reads at this scale, and a red heading tick from the centre along body x.
Roll shows in the top view as a shortened right/left arm, pitch in the side view as a
tilted front arm; yaw is the heading in the top view.

`project_top` and `project_side` give the pixel (row, col) of a NED point, for tests and
overlays. `state` is a Brax `State` of the drone worlds or its `DronePipelineState`
(unbatched: index a batch first).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .drone import DroneParams, DronePipelineState

__all__ = ["render", "project_top", "project_side", "COLORS", "DRONE_DRAW_SCALE"]

COLORS = {
    "background": (236, 240, 246),
    "sky": (214, 230, 248),
    "ground": (140, 105, 70),
    "bounds": (40, 40, 40),
    "target": (40, 180, 70),
    "body": (40, 70, 210),
    "front_arm": (220, 40, 40),
    "arm": (70, 70, 70),
}
DRONE_DRAW_SCALE = 2.5
_ARM_LENGTH = 2.0
_BODY_RADIUS = 0.5
_MARGIN = 8


def _rotation_ned(euler: np.ndarray) -> np.ndarray:
    """Beard's body -> NED rotation from Z-Y-X Euler angles (phi, theta, psi)."""
    (c0, c1, c2), (s0, s1, s2) = np.cos(euler), np.sin(euler)
    return np.array(
        [
            [c1 * c2, s0 * s1 * c2 - c0 * s2, c0 * s1 * c2 + s0 * s2],
            [c1 * s2, s0 * s1 * s2 + c0 * c2, c0 * s1 * s2 - s0 * c2],
            [-s1, s0 * c1, c0 * c1],
        ]
    )


def _top_scale(height: int, params: DroneParams) -> float:
    return (height - 2 * _MARGIN) / (2.0 * float(params.bound_xy))


def _side_scale(height: int, params: DroneParams) -> float:
    span_up = -float(params.bound_h_low) * 1.05
    return (height - 2 * _MARGIN) / max(span_up, 2.0 * float(params.bound_xy))


def project_top(point_ned, height: int = 320, params: DroneParams | None = None):
    """NED point (n, e, h) -> (row, col) float pixel in the top-view panel."""
    params = DroneParams() if params is None else params
    scale = _top_scale(height, params)
    n, e = float(point_ned[0]), float(point_ned[1])
    return height / 2.0 - n * scale, height / 2.0 + e * scale


def project_side(point_ned, height: int = 320, params: DroneParams | None = None):
    """NED point (n, e, h) -> (row, col) float pixel in the full frame (side panel)."""
    params = DroneParams() if params is None else params
    scale = _side_scale(height, params)
    n, h = float(point_ned[0]), float(point_ned[2])
    ground_row = height - _MARGIN - (float(params.ground_h) * -scale)
    return ground_row + h * scale, height + height / 2.0 + n * scale


def _disk(img, row, col, radius, color, clip=None):
    r0, r1, c0, c1 = clip if clip is not None else (0, img.shape[0], 0, img.shape[1])
    lo_r, hi_r = max(int(row - radius - 1), r0), min(int(row + radius + 2), r1)
    lo_c, hi_c = max(int(col - radius - 1), c0), min(int(col + radius + 2), c1)
    if lo_r >= hi_r or lo_c >= hi_c:
        return
    rr, cc = np.mgrid[lo_r:hi_r, lo_c:hi_c]
    mask = (rr + 0.5 - row) ** 2 + (cc + 0.5 - col) ** 2 <= max(radius, 0.75) ** 2
    img[lo_r:hi_r, lo_c:hi_c][mask] = color


def _line(img, p0, p1, color, width=2.0, clip=None):
    """Thick segment p0-p1 (row, col): one mask of the pixels within width/2 of it."""
    r0, r1, c0, c1 = clip if clip is not None else (0, img.shape[0], 0, img.shape[1])
    half = max(width / 2.0, 0.75)
    lo_r = max(int(min(p0[0], p1[0]) - half - 1), r0)
    hi_r = min(int(max(p0[0], p1[0]) + half + 2), r1)
    lo_c = max(int(min(p0[1], p1[1]) - half - 1), c0)
    hi_c = min(int(max(p0[1], p1[1]) + half + 2), c1)
    if lo_r >= hi_r or lo_c >= hi_c:
        return
    rr, cc = np.mgrid[lo_r:hi_r, lo_c:hi_c]
    pr, pc = rr + 0.5 - p0[0], cc + 0.5 - p0[1]
    dr, dc = p1[0] - p0[0], p1[1] - p0[1]
    # parameter of the closest point on the segment, clamped to its ends
    t = np.clip((pr * dr + pc * dc) / max(dr * dr + dc * dc, 1e-12), 0.0, 1.0)
    mask = (pr - t * dr) ** 2 + (pc - t * dc) ** 2 <= half**2
    img[lo_r:hi_r, lo_c:hi_c][mask] = color


def _unpack(state: Any) -> tuple[np.ndarray, np.ndarray]:
    pipeline = getattr(state, "pipeline_state", state)
    if not isinstance(pipeline, DronePipelineState):
        raise ValueError(
            f"render_drone.render needs a drone State or DronePipelineState, got "
            f"{type(pipeline).__name__}"
        )
    target = np.asarray(pipeline.target, np.float64)
    if target.shape != (3,):
        raise ValueError(
            f"render_drone.render draws one env; got a target of shape {target.shape} "
            "(index a batched state first)"
        )
    return np.asarray(pipeline.body.ned_state(), np.float64), target


def render(state: Any, params: DroneParams | None = None, height: int = 320) -> np.ndarray:
    """One env's state -> [height, 2 * height, 3] uint8 RGB frame (top view | side view)."""
    params = DroneParams() if params is None else params
    if height < 64:
        raise ValueError(f"height must be >= 64 pixels, got {height}")
    ned, target = _unpack(state)
    img = np.empty((height, 2 * height, 3), np.uint8)
    img[:] = COLORS["background"]
    top_clip = (0, height, 0, height)
    side_clip = (0, height, height, 2 * height)

    def top(p):
        return project_top(p, height, params)

    def side(p):
        return project_side(p, height, params)

    # -- top view: bounds square
    b = float(params.bound_xy)
    corners = [(b, -b, 0), (b, b, 0), (-b, b, 0), (-b, -b, 0)]
    for i in range(4):
        _line(img, top(corners[i]), top(corners[(i + 1) % 4]), COLORS["bounds"], 2, top_clip)
    # -- side view: sky, ground band, ceiling, north bounds
    ceiling_row = side((0, 0, float(params.bound_h_low)))[0]
    ground_row = side((0, 0, float(params.ground_h)))[0]
    west, east_col = side((-b, 0, 0))[1], side((b, 0, 0))[1]
    c0, c1 = int(round(west)), int(round(east_col))
    img[int(round(ceiling_row)) : int(round(ground_row)), c0:c1] = COLORS["sky"]
    img[int(round(ground_row)) :, height:] = COLORS["ground"]
    _line(img, (ceiling_row, west), (ceiling_row, east_col), COLORS["bounds"], 2, side_clip)
    for col in (west, east_col):
        _line(img, (ceiling_row, col), (ground_row, col), COLORS["bounds"], 2, side_clip)
    img[:, height - 1 : height + 1] = COLORS["bounds"]  # panel divider

    # -- target
    radius_top = float(params.target_radius) * _top_scale(height, params)
    radius_side = float(params.target_radius) * _side_scale(height, params)
    _disk(img, *top(target), radius_top, COLORS["target"], top_clip)
    _disk(img, *side(target), radius_side, COLORS["target"], side_clip)

    # -- drone: arms in the body frame (NED body: x forward, y right)
    position, euler = ned[:3], ned[6:9]
    rot = _rotation_ned(euler)
    arms = {
        "front": np.array([1.0, 0.0, 0.0]),
        "back": np.array([-1.0, 0.0, 0.0]),
        "right": np.array([0.0, 1.0, 0.0]),
        "left": np.array([0.0, -1.0, 0.0]),
    }
    for view, clip in ((top, top_clip), (side, side_clip)):
        centre = view(position)
        for name, axis in arms.items():
            tip = position + rot @ axis * _ARM_LENGTH * DRONE_DRAW_SCALE
            color = COLORS["front_arm"] if name == "front" else COLORS["arm"]
            _line(img, centre, view(tip), color, 3, clip)
        scale = _top_scale(height, params) if view is top else _side_scale(height, params)
        _disk(img, *centre, _BODY_RADIUS * DRONE_DRAW_SCALE * scale + 1.5, COLORS["body"], clip)
        nose = position + rot @ arms["front"] * _ARM_LENGTH * DRONE_DRAW_SCALE * 1.4
        _line(
            img,
            view(position + rot @ arms["front"] * 3.0),
            view(nose),
            COLORS["front_arm"],
            2,
            clip,
        )
    return img
