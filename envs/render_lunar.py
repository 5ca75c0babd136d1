"""Lunar Lander / Lunar Reacher frames: a state -> an RGB uint8 image, 600 x 400.

A pure function of the world state (no window, no pygame): the scene is drawn by numpy
rasterisation of polygons (even-odd rule on pixel centres) and discs, so frames render
headless and in tests. The layout follows the original viewport: world metres times
SCALE = 30 are pixels, x to the right, y up (image rows are flipped).

Drawn: sky; the terrain polygon; the two pad flags at helipad_x1 / helipad_x2; the hull and
both legs (a leg turns green while it touches the ground); the main and side engine flames,
their length proportional to the last step's engine powers (nothing when an engine did
not fire); the target disc of Lunar Reacher.

`frame_from_geometry(geometry)` draws a `LunarGeometry` (plain numpy, world units);
`render(state, params, env_index=0)` gets one from `rsajax.envs.lunar.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "VIEWPORT_W",
    "VIEWPORT_H",
    "SCALE",
    "COLORS",
    "LunarGeometry",
    "world_to_pixel",
    "frame_from_geometry",
    "geometry_of",
    "targets_of",
    "render",
    "render_sequence",
]

VIEWPORT_W, VIEWPORT_H = 600, 400
SCALE = 30.0
W, H = VIEWPORT_W / SCALE, VIEWPORT_H / SCALE

# Each colour is used by one kind of thing only, so tests can find things by colour.
COLORS: dict[str, tuple[int, int, int]] = {
    "sky": (12, 14, 38),
    "ground": (196, 196, 190),
    "pole": (250, 250, 250),
    "flag": (235, 200, 10),
    "hull": (128, 102, 230),
    "hull_edge": (72, 60, 140),
    "leg": (150, 130, 240),
    "leg_contact": (40, 200, 90),
    "main_flame": (255, 150, 20),
    "side_flame": (255, 70, 40),
    "target": (40, 190, 255),
}

# Flame sizes in pixels at full power (decoration; the physics has no flame).
_MAIN_FLAME_LEN, _MAIN_FLAME_HALF_WIDTH = 26.0, 6.0
_SIDE_FLAME_LEN, _SIDE_FLAME_HALF_WIDTH = 14.0, 3.0
# Where the flames start (pixels, hull frame, x to the hull's right, y to its up): the main
# one at the spec's impulse point below the body origin; the side ones at the spec's height
# (14 px) but at the hull's edge rather than its 12 px impulse point, so they show.
_MAIN_NOZZLE = (0.0, -4.0)
_SIDE_NOZZLE_AWAY, _SIDE_NOZZLE_UP = 15.0, 14.0
_FLAG_POLE_PX = 50.0  # pole height
_FLAG_W_PX, _FLAG_H_PX = 25.0, 10.0


@dataclass(frozen=True)
class LunarGeometry:
    """Everything a frame shows, in world units (metres), plain numpy.

    hull [6, 2], legs [2, 4, 2] world-frame polygons; leg_contact [2] bool; position [2]
    and angle (the hull body); terrain_x, terrain_y [11] (the ground polyline above the
    flat edge y = 0); helipad_x1, helipad_x2, helipad_y; main_power in {0} or [0.5, 1];
    side_power in {0} or [0.5, 1] with side_direction +1 / -1 (the sign of action[1]: +1
    pushes the lander towards +x, so the flame leaves on its left); target [2] and
    target_radius, or None for Lunar Lander.
    """

    hull: np.ndarray
    legs: np.ndarray
    leg_contact: np.ndarray
    position: np.ndarray
    angle: float
    terrain_x: np.ndarray
    terrain_y: np.ndarray
    helipad_x1: float
    helipad_x2: float
    helipad_y: float
    main_power: float = 0.0
    side_power: float = 0.0
    side_direction: float = 0.0
    target: np.ndarray | None = None
    target_radius: float = 25.0 / SCALE


def world_to_pixel(points: Any) -> np.ndarray:
    """World metres [..., 2] -> pixel coordinates [..., 2] (column x, row y down)."""
    p = np.asarray(points, np.float64)
    return np.stack([p[..., 0] * SCALE, VIEWPORT_H - p[..., 1] * SCALE], axis=-1)


def _fill_polygon(image: np.ndarray, vertices_px: np.ndarray, color) -> None:
    """Fill a simple polygon [k, 2] (pixel coords) by the even-odd rule at pixel centres."""
    v = np.asarray(vertices_px, np.float64)
    if v.shape[0] < 3 or not np.all(np.isfinite(v)):
        return
    h, w = image.shape[:2]
    x0 = max(int(np.floor(v[:, 0].min())), 0)
    x1 = min(int(np.ceil(v[:, 0].max())), w - 1)
    y0 = max(int(np.floor(v[:, 1].min())), 0)
    y1 = min(int(np.ceil(v[:, 1].max())), h - 1)
    if x1 < x0 or y1 < y0:
        return
    px = np.arange(x0, x1 + 1, dtype=np.float64) + 0.5
    py = np.arange(y0, y1 + 1, dtype=np.float64)[:, None] + 0.5
    inside = np.zeros((y1 - y0 + 1, x1 - x0 + 1), bool)
    a, b = v, np.roll(v, -1, axis=0)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        if ay == by:
            continue
        crosses = (ay > py) != (by > py)  # [rows, 1]
        x_at = ax + (py - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (px < x_at)
    image[y0 : y1 + 1, x0 : x1 + 1][inside] = color


def _fill_disc(image: np.ndarray, centre_px, radius_px: float, color, ring: float = 0.0) -> None:
    """Fill a disc (or, with ring > 0, an annulus of that width) at pixel centres."""
    h, w = image.shape[:2]
    cx, cy = float(centre_px[0]), float(centre_px[1])
    x0, x1 = max(int(cx - radius_px) - 1, 0), min(int(cx + radius_px) + 1, w - 1)
    y0, y1 = max(int(cy - radius_px) - 1, 0), min(int(cy + radius_px) + 1, h - 1)
    if x1 < x0 or y1 < y0:
        return
    xs = np.arange(x0, x1 + 1) + 0.5
    ys = np.arange(y0, y1 + 1)[:, None] + 0.5
    d2 = (xs - cx) ** 2 + (ys - cy) ** 2
    mask = d2 <= radius_px**2
    if ring > 0:
        mask &= d2 >= (radius_px - ring) ** 2
    image[y0 : y1 + 1, x0 : x1 + 1][mask] = color


def _outline(image: np.ndarray, vertices_px: np.ndarray, color, width: float = 1.0) -> None:
    v = np.asarray(vertices_px, np.float64)
    for a, b in zip(v, np.roll(v, -1, axis=0), strict=True):
        d = b - a
        length = np.hypot(*d)
        if length == 0:
            continue
        n = np.array([-d[1], d[0]]) / length * (width / 2)
        _fill_polygon(image, np.array([a + n, b + n, b - n, a - n]), color)


def _flame(image, nozzle_world, direction_world, length_px, half_width_px, color) -> None:
    """A triangle from the nozzle along `direction_world` (a unit vector in world axes)."""
    base = world_to_pixel(nozzle_world)
    d = np.array([direction_world[0], -direction_world[1]])  # y flips in the image
    normal = np.array([-d[1], d[0]])
    tip = base + d * length_px
    _fill_polygon(
        image, np.array([base + normal * half_width_px, tip, base - normal * half_width_px]), color
    )


def frame_from_geometry(g: LunarGeometry) -> np.ndarray:
    """Draw one frame: [VIEWPORT_H, VIEWPORT_W, 3] uint8."""
    image = np.empty((VIEWPORT_H, VIEWPORT_W, 3), np.uint8)
    image[:] = COLORS["sky"]
    # Ground: the polyline closed along the bottom edge of the screen.
    terrain = np.stack([np.asarray(g.terrain_x), np.asarray(g.terrain_y)], axis=-1)
    ground = np.concatenate([terrain, [[terrain[-1, 0], 0.0], [terrain[0, 0], 0.0]]])
    _fill_polygon(image, world_to_pixel(ground), COLORS["ground"])
    if g.target is not None:
        centre = world_to_pixel(g.target)
        radius = g.target_radius * SCALE
        _fill_disc(image, centre, radius, COLORS["target"], ring=3.0)
        _fill_disc(image, centre, 3.0, COLORS["target"])
    # Pad flags: a pole and a pennant at each pad end.
    for x in (g.helipad_x1, g.helipad_x2):
        foot = world_to_pixel([x, g.helipad_y])
        top = foot - np.array([0.0, _FLAG_POLE_PX])
        _fill_polygon(
            image,
            np.array([foot + [-1, 0], foot + [1, 0], top + [1, 0], top + [-1, 0]]),
            COLORS["pole"],
        )
        _fill_polygon(
            image,
            np.array([top, top + [0, _FLAG_H_PX], top + [_FLAG_W_PX, _FLAG_H_PX / 2]]),
            COLORS["flag"],
        )
    # Flames first, so the hull covers their roots.
    angle = float(g.angle)
    right = np.array([np.cos(angle), np.sin(angle)])  # hull +x in world axes
    up = np.array([-np.sin(angle), np.cos(angle)])  # hull +y in world axes
    pos = np.asarray(g.position, np.float64)
    if g.main_power > 0:
        nozzle = pos + (right * _MAIN_NOZZLE[0] + up * _MAIN_NOZZLE[1]) / SCALE
        _flame(
            image,
            nozzle,
            -up,
            _MAIN_FLAME_LEN * g.main_power,
            _MAIN_FLAME_HALF_WIDTH,
            COLORS["main_flame"],
        )
    if g.side_power > 0 and g.side_direction != 0:
        out = -np.sign(g.side_direction) * right  # exhaust leaves opposite to the push
        nozzle = pos + (out * _SIDE_NOZZLE_AWAY + up * _SIDE_NOZZLE_UP) / SCALE
        _flame(
            image,
            nozzle,
            out,
            _SIDE_FLAME_LEN * g.side_power,
            _SIDE_FLAME_HALF_WIDTH,
            COLORS["side_flame"],
        )
    for leg, touching in zip(np.asarray(g.legs), np.asarray(g.leg_contact), strict=True):
        _fill_polygon(
            image, world_to_pixel(leg), COLORS["leg_contact"] if touching else COLORS["leg"]
        )
    hull_px = world_to_pixel(g.hull)
    _fill_polygon(image, hull_px, COLORS["hull"])
    _outline(image, hull_px, COLORS["hull_edge"])
    return image


def _scene(state: Any, params: Any) -> dict[str, Any]:
    """The world's `geometry` plus hull pose and leg contacts (one env, jnp; vmappable)."""
    from rsajax.envs import lunar

    geom = dict(lunar.geometry(state, params))
    ps = state.pipeline_state
    geom["position"] = lunar.hull_origin(ps.bodies, params)
    geom["angle"] = ps.bodies.angle[0]
    geom["leg_contact"] = state.obs[6:8] > 0.5  # Box2D's flags, one step behind
    return geom


_SCENES: dict[int, Any] = {}


def _batched_scene(states: Any, params: Any) -> dict[str, np.ndarray]:
    """`_scene` of every entry of a state whose leaves have a leading dim (jit + vmap)."""
    import jax

    fn = _SCENES.get(0)
    if fn is None:
        fn = jax.jit(jax.vmap(_scene, in_axes=(0, None)))
        _SCENES[0] = fn
    return jax.device_get(fn(states, params))


def _to_geometry(scene: dict[str, Any], i: int, action: Any = None) -> LunarGeometry:
    """Entry i of a batched scene -> LunarGeometry. `action` [2] (the applied action of the
    step that led here) gives the side engine's direction, which the state does not keep."""
    pad = np.asarray(scene["pad"][i], np.float64)
    target = np.asarray(scene["target"][i], np.float64)
    terrain = np.asarray(scene["terrain"][i], np.float64)
    side_power = float(scene["s_power"][i])
    if action is not None:
        direction = float(np.sign(np.asarray(action)[1]))
    elif "s_direction" in scene:
        direction = float(np.sign(scene["s_direction"][i]))
    else:
        direction = 0.0  # unknown: no side flame is drawn
    return LunarGeometry(
        hull=np.asarray(scene["hull"][i], np.float64),
        legs=np.asarray(scene["legs"][i], np.float64),
        leg_contact=np.asarray(scene["leg_contact"][i], bool),
        position=np.asarray(scene["position"][i], np.float64),
        angle=float(scene["angle"][i]),
        terrain_x=terrain[:, 0],
        terrain_y=terrain[:, 1],
        helipad_x1=float(pad[0]),
        helipad_x2=float(pad[1]),
        helipad_y=float(pad[2]),
        main_power=float(scene["m_power"][i]),
        side_power=side_power,
        side_direction=direction,
        target=target[:2] if target[2] > 0 else None,
        target_radius=float(target[2]) if target[2] > 0 else 25.0 / SCALE,
    )


def _leading(state: Any, env_index: int | None) -> Any:
    """A state with one leading dim: the env `env_index` of a batch, or a single env."""
    import jax

    if env_index is None:
        return jax.tree.map(lambda x: np.asarray(x)[None], state)
    return jax.tree.map(lambda x: np.asarray(x)[env_index : env_index + 1], state)


def geometry_of(
    state: Any, params: Any, env_index: int | None = None, action: Any = None
) -> LunarGeometry:
    """The `LunarGeometry` of one env (`env_index` picks it from a batched state)."""
    scene = _batched_scene(_leading(state, env_index), params)
    return _to_geometry(scene, 0, action)


def targets_of(states: Any, params: Any) -> np.ndarray | None:
    """Reacher target centres [n, 2] of a batched state, or None when it has no target."""
    target = np.asarray(states.pipeline_state.target)
    if not np.any(target[..., 2] > 0):
        return None
    return target[..., :2]


def render(state: Any, params: Any, env_index: int | None = None, action: Any = None) -> np.ndarray:
    """One frame of a Lunar Lander / Reacher state: [400, 600, 3] uint8.

    `env_index` picks an env of a batched state. `action` [2]: the action of the step that
    led to this state, for the side flame's direction (the state keeps only its power).
    """
    return frame_from_geometry(geometry_of(state, params, env_index, action))


def render_sequence(states: Any, params: Any, actions: Any = None) -> list[np.ndarray]:
    """Frames of a state sequence (leaves [T, ...]); `actions` [T, 2] as in `render`."""
    scene = _batched_scene(states, params)
    count = int(np.asarray(scene["m_power"]).shape[0])
    acts = None if actions is None else np.asarray(actions)
    return [
        frame_from_geometry(_to_geometry(scene, t, None if acts is None else acts[t]))
        for t in range(count)
    ]
