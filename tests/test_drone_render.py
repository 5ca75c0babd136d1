"""The drone renderer draws what the state says, where it says (pixel checks)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import drone
from rsajax.envs import render_drone as rd

WORLD = drone.DRONE_REACHER
PARAMS = WORLD.default_params()
H = 240


def _state(position, euler, target):
    state = WORLD.reset(jax.random.PRNGKey(0), PARAMS)
    body = drone.body_from_ned(
        jnp.asarray(position), jnp.zeros(3), jnp.asarray(euler), jnp.zeros(3)
    )
    ps = state.pipeline_state.replace(body=body, target=jnp.asarray(target, jnp.float32))
    return state.replace(pipeline_state=ps)


def _is(img, row, col, color, radius=1):
    r, c = int(round(row)), int(round(col))
    patch = img[r - radius : r + radius + 1, c - radius : c + radius + 1].reshape(-1, 3)
    return np.any(np.all(patch == np.array(color, np.uint8), axis=1))


def _count(img, color):
    return int(np.all(img == np.array(color, np.uint8), axis=-1).sum())


def test_frame_shape_and_dtype():
    frame = rd.render(WORLD.reset(jax.random.PRNGKey(1), PARAMS), PARAMS, height=H)
    assert frame.shape == (H, 2 * H, 3) and frame.dtype == np.uint8


def test_target_and_drone_drawn_at_their_projections():
    target = (-12.0, 18.0, -9.0)  # south-east, 9 m up
    position = (15.0, -20.0, -60.0)  # north-west, 60 m up
    frame = rd.render(_state(position, (0.0, 0.0, 0.0), target), PARAMS, height=H)
    # independent projection of the top view: north up, east right, +-40 m over H - 16 px
    scale = (H - 16) / 80.0
    row, col = H / 2 - target[0] * scale, H / 2 + target[1] * scale
    assert _is(frame, row, col, rd.COLORS["target"])
    assert rd.project_top(target, H, PARAMS) == pytest.approx((row, col))
    assert _is(frame, *rd.project_side(target, H, PARAMS), rd.COLORS["target"])
    assert _is(frame, *rd.project_top(position, H, PARAMS), rd.COLORS["body"])
    assert _is(frame, *rd.project_side(position, H, PARAMS), rd.COLORS["body"])
    # target lower-right of centre in the top view, drone upper-left
    assert row > H / 2 and col > H / 2
    t_row, t_col = rd.project_top(position, H, PARAMS)
    assert t_row < H / 2 and t_col < H / 2
    # side view: the drone at 60 m is drawn above the target at 9 m
    assert rd.project_side(position, H, PARAMS)[0] < rd.project_side(target, H, PARAMS)[0]
    assert _count(frame, rd.COLORS["front_arm"]) > 10 and _count(frame, rd.COLORS["arm"]) > 10
    assert _count(frame, rd.COLORS["ground"]) > H  # the ground band in the side view


def test_heading_follows_yaw():
    position = (0.0, 0.0, -50.0)
    for yaw, direction in ((0.0, (-1, 0)), (np.pi / 2, (0, 1))):  # north = up, east = right
        frame = rd.render(_state(position, (0.0, 0.0, yaw), (30, 30, -5)), PARAMS, height=H)
        row, col = rd.project_top(position, H, PARAMS)
        scale = (H - 16) / 80.0
        reach = 2.0 * rd.DRONE_DRAW_SCALE * scale * 0.8
        tip = (row + direction[0] * reach, col + direction[1] * reach)
        assert _is(frame, *tip, rd.COLORS["front_arm"])
        opposite = (row - direction[0] * reach, col - direction[1] * reach)
        assert not _is(frame, *opposite, rd.COLORS["front_arm"])


def test_rejects_batched_or_foreign_state():
    batched = jax.vmap(WORLD.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(0), 2), PARAMS
    )
    with pytest.raises(ValueError, match="one env"):
        rd.render(batched, PARAMS)
    with pytest.raises(ValueError, match="drone State"):
        rd.render(object(), PARAMS)
