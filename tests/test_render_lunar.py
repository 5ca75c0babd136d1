"""The lunar renderer, checked by looking at pixels.

Hand-made scenes (`LunarGeometry`) have every position known, so each test projects the
world point itself (x * 30, 400 - y * 30) and looks for the colour of the thing there;
one test renders real `rsajax.envs.lunar` states.
"""

from __future__ import annotations

import numpy as np
import pytest

from rsajax.envs import render_lunar as rl

SCALE = 30.0
H_WORLD = 400.0 / SCALE
HULL_PX = np.array([(-14, 17), (-17, 0), (-17, -10), (17, -10), (17, 0), (14, 17)], float)


def _rot(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _scene(pos=(10.0, 8.0), angle=0.0, **kw):
    """A lander at `pos` (body origin, metres), legs hanging below, flat pad terrain."""
    pos = np.asarray(pos, float)
    r = _rot(angle)
    hull = pos + (HULL_PX / SCALE) @ r.T
    legs = []
    for i in (-1, 1):
        centre = np.array([-i * 20.0, -18.0]) / SCALE
        box = np.array([(-2, -8), (2, -8), (2, 8), (-2, 8)], float) / SCALE
        legs.append(pos + (centre + box) @ r.T)
    terrain_x = np.linspace(0.0, 20.0, 11)
    terrain_y = np.full(11, H_WORLD / 4)
    terrain_y[[0, 1, 9, 10]] = [1.0, 2.0, 2.5, 1.5]
    args = dict(
        hull=hull,
        legs=np.array(legs),
        leg_contact=np.array([False, False]),
        position=pos,
        angle=angle,
        terrain_x=terrain_x,
        terrain_y=terrain_y,
        helipad_x1=8.0,
        helipad_x2=12.0,
        helipad_y=H_WORLD / 4,
    )
    args.update(kw)
    return rl.LunarGeometry(**args)


def _px(x, y):
    """World metres -> (row, column) of the pixel holding that point."""
    return int(400 - y * SCALE), int(x * SCALE)


def _mask(frame, name):
    return np.all(frame == np.array(rl.COLORS[name], np.uint8), axis=-1)


def test_frame_shape_and_dtype():
    frame = rl.frame_from_geometry(_scene())
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8


def test_colours_are_distinct():
    colours = list(rl.COLORS.values())
    assert len(set(colours)) == len(colours)


@pytest.mark.parametrize("angle", [0.0, 0.4, -1.0])
def test_hull_at_its_projected_position(angle):
    pos = np.array([6.5, 9.0])
    frame = rl.frame_from_geometry(_scene(pos, angle))
    hull_mask = _mask(frame, "hull")
    # The hull's centre region (local (0, 5) px, well inside the polygon) is hull-coloured.
    centre = pos + _rot(angle) @ np.array([0.0, 5.0]) / SCALE
    row, col = _px(*centre)
    assert hull_mask[row - 2 : row + 3, col - 2 : col + 3].all()
    # Hull pixels cover roughly the polygon's area (34 x 27 px minus the cut corners).
    area = 0.5 * abs(
        np.dot(HULL_PX[:, 0], np.roll(HULL_PX[:, 1], 1))
        - np.dot(HULL_PX[:, 1], np.roll(HULL_PX[:, 0], 1))
    )
    assert abs(hull_mask.sum() - area) < 0.15 * area


def test_nothing_of_the_lander_outside_its_bounding_box():
    g = _scene((14.0, 10.0), 0.3, leg_contact=np.array([True, False]))
    frame = rl.frame_from_geometry(g)
    lander = np.zeros(frame.shape[:2], bool)
    for name in ("hull", "hull_edge", "leg", "leg_contact", "main_flame", "side_flame"):
        lander |= _mask(frame, name)
    points = rl.world_to_pixel(np.concatenate([g.hull, g.legs.reshape(-1, 2)]))
    x0, y0 = np.floor(points.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(points.max(axis=0)).astype(int) + 1
    rows, cols = np.nonzero(lander)
    assert lander.sum() > 500
    assert rows.min() >= y0 and rows.max() <= y1
    assert cols.min() >= x0 and cols.max() <= x1


def test_touching_leg_is_coloured():
    frame = rl.frame_from_geometry(_scene(leg_contact=np.array([True, False])))
    contact = _mask(frame, "leg_contact")
    assert contact.sum() > 20 and _mask(frame, "leg").sum() > 20
    # leg 0 (i = -1) sits at +x: its centre, 20 px right of the hull, 18 px down.
    row, col = _px(10.0 + 20 / SCALE, 8.0 - 18 / SCALE)
    assert contact[row, col]
    frame = rl.frame_from_geometry(_scene())
    assert _mask(frame, "leg_contact").sum() == 0


def test_flags_at_the_pad_ends_and_ground_below_terrain():
    g = _scene()
    frame = rl.frame_from_geometry(g)
    flag = _mask(frame, "flag")
    pole = _mask(frame, "pole")
    for x in (g.helipad_x1, g.helipad_x2):
        row, col = _px(x, g.helipad_y)
        # pennant: 40..50 px above the pad, just right of the pole
        assert flag[row - 49 : row - 40, col + 1 : col + 20].any()
        assert pole[row - 45 : row - 5, col - 1 : col + 2].any()
    # no flag pixel farther than a pennant from either pad end
    cols = np.nonzero(flag)[1]
    near = (np.abs(cols - g.helipad_x1 * SCALE) < 30) | (np.abs(cols - g.helipad_x2 * SCALE) < 30)
    assert near.all()
    # terrain: ground below the pad line, sky above it (away from flags)
    row, col = _px(3.0 + 2.0, g.helipad_y)  # x = 5, on the flat stretch
    assert _mask(frame, "ground")[row + 3, col] and _mask(frame, "sky")[row - 3, col]


def test_target_disc_only_for_the_reacher():
    target = np.array([3.0, 10.5])
    frame = rl.frame_from_geometry(_scene(target=target))
    mask = _mask(frame, "target")
    row, col = _px(*target)
    assert mask[row, col]  # the centre dot
    rows, cols = np.nonzero(mask)
    distance = np.hypot(cols + 0.5 - target[0] * SCALE, rows + 0.5 - (400 - target[1] * SCALE))
    ring = distance > 5
    assert ring.sum() > 100
    assert np.all(np.abs(distance[ring] - 25.0) <= 3.5)  # the ring of radius 25 px
    assert _mask(rl.frame_from_geometry(_scene()), "target").sum() == 0


def test_flames_only_when_engines_fired():
    off = rl.frame_from_geometry(_scene())
    assert _mask(off, "main_flame").sum() == 0 and _mask(off, "side_flame").sum() == 0
    # Side power without a known direction draws nothing either.
    unknown = rl.frame_from_geometry(_scene(side_power=1.0, side_direction=0.0))
    assert _mask(unknown, "side_flame").sum() == 0

    full = rl.frame_from_geometry(_scene(main_power=1.0))
    main = _mask(full, "main_flame")
    rows, cols = np.nonzero(main)
    assert main.sum() > 50
    hull_bottom_row = 400 - (8.0 - 10 / SCALE) * SCALE
    assert rows.min() >= hull_bottom_row - 8 and rows.max() > hull_bottom_row + 10  # below
    assert np.all(np.abs(cols - 300) < 8)  # centred under the hull
    half = _mask(rl.frame_from_geometry(_scene(main_power=0.5)), "main_flame").sum()
    assert 0 < half < main.sum()  # sized by the power
    assert _mask(full, "side_flame").sum() == 0

    # direction +1 pushes towards +x, so its exhaust leaves on the -x side, and vice versa.
    for direction, side in ((1.0, -1), (-1.0, 1)):
        frame = rl.frame_from_geometry(_scene(side_power=1.0, side_direction=direction))
        cols = np.nonzero(_mask(frame, "side_flame"))[1]
        assert cols.size > 10
        assert np.all(np.sign(cols + 0.5 - 300) == side)
        assert _mask(frame, "main_flame").sum() == 0


@pytest.mark.slow  # compiles the lunar reset (minutes on a small CPU)
def test_real_lunar_states():
    """Render states of the real world: hull pixels where the observation puts the hull."""
    jax = pytest.importorskip("jax")
    from rsajax.envs import make
    from rsajax.envs import render as dispatch

    world, params = make("lunar_reacher")
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    states = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))(keys, params)
    # Reset leaves the lander at the top edge, half out of the frame: move its bodies
    # 4 m down (the renderer draws the bodies, so the hull must follow them).
    drop = np.array([0.0, 4.0], np.float32)
    bodies = states.pipeline_state.bodies
    states = states.replace(
        pipeline_state=states.pipeline_state.replace(bodies=bodies.replace(com=bodies.com - drop))
    )
    for i in range(3):
        frame = dispatch.render("lunar_reacher", states, params, env_index=i)
        assert frame.shape == (400, 600, 3)
        obs = np.asarray(states.obs[i])  # the observation still describes the reset pose
        x = obs[0] * 10.0 + 10.0
        y = obs[1] * (H_WORLD / 2) + H_WORLD / 4 + 18 / SCALE - 4.0
        row, col = _px(x, y + 5 / SCALE)  # just above the body origin, inside the hull
        assert _mask(frame, "hull")[row - 1 : row + 2, col - 1 : col + 2].all()
        row, col = _px(x, y + 25 / SCALE)  # above the hull's top (17 px): not hull
        assert not _mask(frame, "hull")[row, col]
        target = np.asarray(states.pipeline_state.target[i])
        row, col = _px(target[0], target[1])
        assert _mask(frame, "target")[row, col]
        pad = np.asarray(states.pipeline_state.helipad[i])
        cols = np.nonzero(_mask(frame, "flag"))[1]
        assert np.any(np.abs(cols - pad[0] * SCALE) < 30)
        assert np.any(np.abs(cols - pad[1] * SCALE) < 30)
        # reset's step fires no engine
        assert _mask(frame, "main_flame").sum() == 0
