"""Reset, observation layout, reward arithmetic and termination of the lunar worlds.

Every test drives the real jitted world; expected values are computed independently
here from the spec's formulas (plain numpy) on the state the world produced.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import autoreset_step, lunar, make

W, H = 20.0, 400.0 / 30.0
PARAMS = lunar.LunarParams()
LANDER = lunar.LUNAR_LANDER


@functools.cache
def _jit_step(world):
    return jax.jit(world.step_with_dispersion)


@functools.cache
def _jit_reset(world):
    return jax.jit(world.reset)


def _reset(seed=0, world=LANDER):
    return _jit_reset(world)(jax.random.PRNGKey(seed), PARAMS)


def _step(state, action, world=LANDER, dispersion=(0.3, -0.2)):
    return _jit_step(world)(
        state, jnp.asarray(action, jnp.float32), jnp.asarray(dispersion, jnp.float32), PARAMS
    )


def _with(state, **fields):
    return state.replace(pipeline_state=state.pipeline_state.replace(**fields))


def _move_hull(state, dx=0.0, dy=0.0, vel=None):
    """Translate the whole lander (hull and legs) and optionally set all velocities."""
    b = state.pipeline_state.bodies
    com = b.com + jnp.asarray([dx, dy], jnp.float32)
    new = b.replace(com=com)
    if vel is not None:
        new = new.replace(
            vel=jnp.broadcast_to(jnp.asarray(vel, jnp.float32), (3, 2)),
            angvel=jnp.zeros((3,), jnp.float32),
        )
    return _with(state, bodies=new)


def test_registry_and_sizes():
    for name in ("lunar_lander", "lunar_lander_general", "lunar_reacher"):
        world, params = make(name)
        assert world.observation_size == 31 and world.action_size == 2
        assert isinstance(params, lunar.LunarParams)
    assert lunar.GOAL_OBS_INDICES == (8,)
    assert lunar.OBS_MEAN.shape == (31,) and lunar.OBS_STD.shape == (31,)


def test_reset_layout_and_counters():
    s = _reset(1)
    ps = s.pipeline_state
    obs = np.asarray(s.obs)
    assert obs.shape == (31,) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    assert int(s.info["steps"]) == 1 and int(ps.steps) == 1  # reset's own step counted
    x1, x2, pad_y = np.asarray(ps.helipad)
    terrain = np.asarray(ps.terrain)
    # terrain: chunk x positions, pad chunk flat at H/4 (0.33 * 3 * H/4)
    np.testing.assert_allclose(terrain[:, 0], np.arange(11) * 2.0, atol=1e-5)
    assert pad_y == pytest.approx(H / 4)
    on_pad = (terrain[:, 0] >= x1 - 1e-5) & (terrain[:, 0] <= x2 + 1e-5)
    np.testing.assert_allclose(terrain[on_pad, 1], 0.99 * H / 4, atol=1e-5)
    assert x2 - x1 == pytest.approx(4.0)
    # observation layout against the spec's formulas
    y_ref = pad_y + 18 / 30
    np.testing.assert_allclose(obs[8], ((x1 + x2) / 2 - W / 2) / (W / 2), atol=1e-6)
    np.testing.assert_allclose(obs[9::2], (terrain[:, 0] - W / 2) / (W / 2), atol=1e-6)
    np.testing.assert_allclose(obs[10::2], (terrain[:, 1] - y_ref) / (H / 2), atol=1e-6)
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS))
    vel = np.asarray(ps.bodies.vel[0])
    np.testing.assert_allclose(obs[0], (origin[0] - W / 2) / (W / 2), atol=1e-6)
    np.testing.assert_allclose(obs[1], (origin[1] - y_ref) / (H / 2), atol=1e-6)
    np.testing.assert_allclose(obs[2:4], vel * np.array([W / 2, H / 2]) / 50, atol=1e-6)
    assert obs[6] == 0.0 and obs[7] == 0.0
    # legs pushed into their limits by reset's own step (spec: about 0.48 and -0.50)
    ang = np.asarray(ps.bodies.angle)
    assert 0.42 < ang[1] - ang[0] < 0.55 and -0.55 < ang[2] - ang[0] < -0.42
    # the shaping baseline is reset's step
    dx = (origin[0] - (x1 + x2) / 2) / (W / 2)
    shaping = -100 * np.hypot(dx, obs[1]) - 100 * np.hypot(obs[2], obs[3]) - 100 * abs(obs[4])
    assert float(ps.prev_shaping) == pytest.approx(shaping, abs=1e-3)


def _goal_shaping(state):
    """The goal version's shaping from the spec's formula, in float64."""
    obs = np.asarray(state.obs, np.float64)
    ps = state.pipeline_state
    x1, x2, _ = np.asarray(ps.helipad, np.float64)
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS), np.float64)
    dx = (origin[0] - (x1 + x2) / 2) / (W / 2)
    return (
        -100 * np.hypot(dx, obs[1]) - 100 * np.hypot(obs[2], obs[3]) - 100 * abs(obs[4])
        + 10 * obs[6] + 10 * obs[7]
    )  # fmt: skip


def test_reward_is_shaping_difference_minus_fuel():
    s0 = _reset(2)
    action = np.array([0.6, -0.8], np.float32)
    s1 = _step(s0, action)
    obs = np.asarray(s1.obs, np.float64)
    ps = s1.pipeline_state
    x1, x2, _ = np.asarray(ps.helipad, np.float64)
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS), np.float64)
    dx = (origin[0] - (x1 + x2) / 2) / (W / 2)
    shaping = (
        -100 * np.hypot(dx, obs[1]) - 100 * np.hypot(obs[2], obs[3]) - 100 * abs(obs[4])
        + 10 * obs[6] + 10 * obs[7]
    )  # fmt: skip
    m_power, s_power = (0.6 + 1) / 2, 0.8
    expected = shaping - float(s0.pipeline_state.prev_shaping) - 0.3 * m_power - 0.03 * s_power
    assert float(s1.reward) == pytest.approx(expected, abs=2e-3)
    assert float(s1.info["m_power"]) == pytest.approx(m_power)
    assert float(s1.info["s_power"]) == pytest.approx(s_power)
    # the general reward has no distance term: same step, different shaping
    g0 = _reset(2, lunar.LUNAR_LANDER_GENERAL)
    g1 = _step(g0, action, lunar.LUNAR_LANDER_GENERAL)
    np.testing.assert_allclose(np.asarray(g1.obs), obs, atol=1e-6)  # same world
    shaping_g = shaping + 100 * np.hypot(dx, obs[1])
    expected_g = shaping_g - float(g0.pipeline_state.prev_shaping) - 0.3 * m_power - 0.03 * s_power
    assert float(g1.reward) == pytest.approx(expected_g, abs=2e-3)


def test_engine_powers_and_sanitised_actions():
    m, s = lunar.engine_powers(jnp.asarray([[0.0, 0.5], [1.0, -1.0], [0.2, 0.7], [-1, 0.51]]))
    np.testing.assert_allclose(m, [0.0, 1.0, 0.6, 0.0], atol=1e-6)
    np.testing.assert_allclose(s, [0.0, 1.0, 0.7, 0.51], atol=1e-6)
    a = lunar.sanitize_action(jnp.asarray([jnp.nan, jnp.inf]))
    np.testing.assert_array_equal(np.asarray(a), [0.0, 0.0])
    np.testing.assert_array_equal(
        np.asarray(lunar.sanitize_action(jnp.asarray([5.0, -7.0]))), [1, -1]
    )


def test_out_of_bounds_is_a_crash():
    s = _reset(3)
    # move the lander to the left edge, still flying
    origin = np.asarray(lunar.hull_origin(s.pipeline_state.bodies, PARAMS))
    s = _move_hull(s, dx=-origin[0] - 0.05)
    s1 = _step(s, [0.0, 0.0])
    assert float(s1.done) == 1.0 and float(s1.info["terminated"]) == 1.0
    assert float(s1.info["crash"]) == 1.0 and float(s1.info["success"]) == 0.0
    assert float(s1.info["truncated"]) == 0.0


def test_timeout_truncates_without_terminating():
    s = _reset(4)
    s = _with(s, steps=jnp.asarray(PARAMS.max_steps - 1, jnp.int32))
    s1 = _step(s, [0.0, 0.0])
    assert int(s1.info["steps"]) == PARAMS.max_steps
    assert float(s1.done) == 1.0
    assert float(s1.info["truncated"]) == 1.0 and float(s1.info["timeout"]) == 1.0
    assert float(s1.info["terminated"]) == 0.0
    assert float(s1.info["success"]) == 0.0 and float(s1.info["crash"]) == 0.0


def test_hull_touching_ground_is_game_over():
    s = _reset(5)
    ps = s.pipeline_state
    hull = np.asarray(lunar.geometry(s, PARAMS)["hull"])
    # put the hull's lowest corner 5 mm above the highest terrain point under it
    terrain = np.asarray(ps.terrain)
    x = np.asarray(lunar.hull_origin(ps.bodies, PARAMS))[0]
    ground = np.interp(hull[:, 0], terrain[:, 0], terrain[:, 1]).max()
    s = _move_hull(s, dy=ground + 0.005 - hull[:, 1].min(), vel=(0.0, 0.0))
    assert abs(x - float(lunar.hull_origin(s.pipeline_state.bodies, PARAMS)[0])) < 1e-5
    s1 = _step(s, [0.0, 0.0])
    # Box2D reports the contact at the start of the step, so the same step ends
    assert float(s1.done) == 1.0 and float(s1.info["crash"]) == 1.0
    # the crash costs 100 on top of the shaping difference (no fuel: zero action)
    assert float(s1.reward) == pytest.approx(
        _goal_shaping(s1) - float(s.pipeline_state.prev_shaping) - 100.0, abs=2e-3
    )


def test_sleeping_ends_without_success_off_pad_and_with_success_on_pad():
    s = _reset(6)
    ps = s.pipeline_state
    x1, x2, _ = np.asarray(ps.helipad)
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS))
    asleep = ps.memory.replace(awake=jnp.zeros((), bool))
    # a sleeping island stays put when no engine fires
    for target_x, success in (((x1 + x2) / 2, 1.0), (x1 - 1.5, 0.0)):
        st = _move_hull(s, dx=target_x - origin[0], vel=(0.0, 0.0))
        st = _with(st, memory=asleep)
        s1 = _step(st, [0.0, 0.0])
        assert float(s1.done) == 1.0 and float(s1.info["terminated"]) == 1.0
        assert float(s1.info["success"]) == success and float(s1.info["crash"]) == 0.0
        np.testing.assert_array_equal(
            np.asarray(s1.pipeline_state.bodies.com), np.asarray(st.pipeline_state.bodies.com)
        )
        # the general world ends too but never reports success
        g1 = _step(st, [0.0, 0.0], lunar.LUNAR_LANDER_GENERAL)
        assert float(g1.done) == 1.0 and float(g1.info["success"]) == 0.0
    # an engine impulse wakes it: the episode goes on
    st = _with(_move_hull(s, dx=x1 - 1.5 - origin[0], vel=(0.0, 0.0)), memory=asleep)
    s1 = _step(st, [1.0, 0.0])
    assert float(s1.done) == 0.0 and bool(s1.pipeline_state.memory.awake)


@pytest.mark.parametrize("streak,landed", [(49, True), (47, False)])
def test_landed_rule_needs_fifty_steps_on_pad(streak, landed):
    s = _reset(7)
    ps = s.pipeline_state
    x1, x2, pad_y = np.asarray(ps.helipad)
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS))
    # hull origin exactly at the pad's reference height (s1 = 0), standing still
    st = _move_hull(s, dx=(x1 + x2) / 2 - origin[0], dy=pad_y + 18 / 30 - origin[1], vel=(0.0, 0.0))
    st = _with(
        st,
        pad_streak=jnp.asarray(streak, jnp.int32),
        since_both_legs=jnp.asarray(0, jnp.int32),
    )
    s1 = _step(st, [0.0, 0.0])
    assert float(s1.pipeline_state.pad_streak) == streak + 1
    if landed:
        assert float(s1.done) == 1.0 and float(s1.info["success"]) == 1.0
    else:
        assert float(s1.done) == 0.0
    g1 = _step(st, [0.0, 0.0], lunar.LUNAR_LANDER_GENERAL)
    assert float(g1.done) == 0.0 and float(g1.info["success"]) == 0.0


def test_reacher_target_excludes_middle_half():
    keys = jax.random.split(jax.random.PRNGKey(8), 4000)
    tgt = np.asarray(jax.vmap(lambda k: lunar.sample_target(k, PARAMS))(keys))
    r = 25 / 30
    cx, cy = tgt[:, 0], tgt[:, 1]
    assert np.all(tgt[:, 2] == np.float32(r))
    left, right = cx < W / 4, cx >= 3 * W / 4
    assert np.all(left | right)
    assert np.all(cx >= r) and np.all(cx <= W - r)
    assert 0.45 < left.mean() < 0.55
    assert np.all(cy >= H / 2 + r) and np.all(cy <= H - r)
    s = _reset(9, lunar.LUNAR_REACHER)
    assert float(s.pipeline_state.target[2]) == pytest.approx(r)


def test_reacher_success_inside_target_and_no_sleep_end():
    s = _reset(10, lunar.LUNAR_REACHER)
    ps = s.pipeline_state
    origin = np.asarray(lunar.hull_origin(ps.bodies, PARAMS))
    cx, cy, _ = np.asarray(ps.target)
    st = _move_hull(s, dx=cx - origin[0], dy=cy - origin[1], vel=(0.0, 0.0))
    s1 = _step(st, [0.0, 0.0], lunar.LUNAR_REACHER)
    assert float(s1.done) == 1.0 and float(s1.info["success"]) == 1.0
    assert float(s1.reward) > 50.0
    # asleep far from the target: the reacher goes on
    far = _with(
        _move_hull(s, dx=W / 2 - origin[0] if cx < W / 2 else 0.0, vel=(0.0, 0.0)),
        memory=ps.memory.replace(awake=jnp.zeros((), bool)),
    )
    s2 = _step(far, [0.0, 0.0], lunar.LUNAR_REACHER)
    assert float(s2.done) == 0.0


def test_autoreset_draws_fresh_episodes():
    s = _reset(11)
    s = _with(s, steps=jnp.asarray(PARAMS.max_steps - 1, jnp.int32))
    auto = jax.jit(lambda st, a: autoreset_step(LANDER, st, a, PARAMS))
    a = jnp.zeros(2)
    s1 = auto(s, a)
    assert float(s1.done) == 1.0 and int(s1.info["steps"]) == 1
    s1 = _with(s1, steps=jnp.asarray(PARAMS.max_steps - 1, jnp.int32))
    s2 = auto(s1, a)
    assert float(s2.done) == 1.0
    t1, t2 = np.asarray(s1.pipeline_state.terrain), np.asarray(s2.pipeline_state.terrain)
    assert not np.allclose(t1, t2), "two consecutive resets gave the same terrain"
    assert not np.array_equal(np.asarray(s1.info["rng"]), np.asarray(s2.info["rng"]))


# slow: two programs of 14 world steps compiled (~35 s warm, more with a cold cache); the
# default suite's trainer tests step through the chunked resets, this one checks their bits
@pytest.mark.slow
def test_resetting_only_the_finished_landers_gives_the_same_bits():
    """`batched_autoreset_step` resetting the finished envs 3 at a time gives the bits of
    resetting the whole batch: each lander's reset depends on its own key only, and
    batching it in chunks changes no arithmetic. Crashes (random throttle) and the
    time limit (max_steps 6) end episodes on different steps, up to all 8 at once.
    (Against `vmap(autoreset_step)` both differ in the reward's last bit on some
    steps: XLA fuses the two programs' reward arithmetic differently.)"""
    from rsajax.envs.core import batched_autoreset_step

    params = PARAMS.replace(
        velocity_iterations=6, contact_iterations=6, position_iterations=3,
        reset_velocity_iterations=6, reset_position_iterations=3, max_steps=6,
    )  # fmt: skip
    n = 8
    states = jax.vmap(LANDER.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(4), n),
                                                       params)  # fmt: skip

    def stepper(chunk):
        return jax.jit(lambda s, a: batched_autoreset_step(LANDER, s, a, params, reset_chunk=chunk))

    whole, chunked = stepper(0), stepper(3)
    ref, new, ends = states, states, []
    for t in range(14):
        action = jax.random.uniform(jax.random.PRNGKey(t), (n, 2), minval=-1.0, maxval=1.0)
        ref, new = whole(ref, action), chunked(new, action)
        ends.append(int(np.sum(np.asarray(ref.done))))
        for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(new), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"step {t}")
    assert max(ends) > 3 and sum(ends) > max(ends)  # a step with several chunks, and more


@pytest.mark.slow  # ~30 s of compiling, for an opt-in solver (closed_form_sweeps)
@pytest.mark.long  # ~100 s warm, an opt-in solver
def test_the_closed_form_flag_is_a_leaf_only_where_the_closed_form_runs():
    """The default world's state keeps the leaves it had before `closed_form_sweeps`
    existed, so training checkpoints written then still restore (their env states are
    part of the train state); with the closed form on, reset and step both carry the
    flag, so a scan's carry keeps one structure."""
    action = jnp.asarray([0.5, 0.0])
    default = PARAMS.replace(velocity_iterations=8, contact_iterations=8, position_iterations=3)
    for params, flagged in ((default, False), (default.replace(closed_form_sweeps=True), True)):
        state = LANDER.reset(jax.random.PRNGKey(2), params)
        stepped = jax.jit(lambda s, p=params: LANDER.step(s, action, p))(state)
        for s in (state, stepped):
            memory = s.pipeline_state.memory
            assert (memory.closed_form is not None) == flagged
        assert jax.tree.structure(state) == jax.tree.structure(stepped)
    fresh = LANDER.reset(jax.random.PRNGKey(2), default)
    assert len(jax.tree.leaves(fresh.pipeline_state.memory)) == 12  # SolverMemory's 12 arrays


# slow: the full and the compacted solver compiled apart (~45 s warm); the default suite's
# replay, free-flight and gymnasium tests fly the compacted solver against Box2D's outcomes
@pytest.mark.slow
@pytest.mark.long  # ~130 s warm; the replay and gym tests guard the compacted solver in CI
def test_compacted_contact_sweeps_match_the_full_sweeps():
    """`compact_contacts` (the default): from the same states, one step gives the full
    solver's bits for every env in flight (their positions are solved within the first
    4 joint-only passes here), and float32 rounding's difference for the envs with
    contact points (they are solved in a gathered chunk, which XLA compiles apart).
    States: 48 landers falling with little throttle, some on the ground."""
    params = PARAMS.replace(velocity_iterations=8, contact_iterations=8, position_iterations=4)
    full = params.replace(compact_contacts=False)
    n = 48
    states = jax.vmap(LANDER.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(7), n),
                                                       params)  # fmt: skip
    key = jax.random.PRNGKey(8)

    def fall(s, k):
        a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=0.1)
        return jax.vmap(lambda x, y: LANDER.step(x, y, full))(s, a), None

    states = jax.jit(lambda s: jax.lax.scan(fall, s, jax.random.split(key, 70))[0])(states)
    action = jax.random.uniform(jax.random.PRNGKey(9), (n, 2), minval=-1.0, maxval=1.0)
    one = {
        name: jax.jit(jax.vmap(lambda x, y, p=p: LANDER.step(x, y, p)))(states, action)
        for name, p in (("full", full), ("compact", params))
    }
    # the step records the manifolds it swept (a segment per slot with points)
    segments = np.asarray(one["full"].pipeline_state.memory.contact_segment)
    touching = np.any(segments >= 0, axis=(1, 2))
    assert 0 < touching.sum() < n
    for x, y in zip(jax.tree.leaves(one["full"]), jax.tree.leaves(one["compact"]), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        np.testing.assert_array_equal(x[~touching], y[~touching])
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x[touching], y[touching], rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # 30 s of compiling; the trainer's tests jit, vmap and scan the lander too
def test_jit_vmap_scan_rollout():
    n, t = 3, 6
    keys = jax.random.split(jax.random.PRNGKey(12), n)
    states = jax.vmap(LANDER.reset, in_axes=(0, None))(keys, PARAMS)

    def body(st, a):
        st = jax.vmap(lambda s, x: autoreset_step(LANDER, s, x, PARAMS))(st, a)
        return st, (st.obs, st.reward, st.done)

    actions = jax.random.uniform(jax.random.PRNGKey(13), (t, n, 2), minval=-1, maxval=1)
    final, (obs, rew, done) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(states, actions)
    assert obs.shape == (t, n, 31) and rew.shape == (t, n) and done.shape == (t, n)
    assert np.all(np.isfinite(np.asarray(obs)))
    assert final.pipeline_state.bodies.com.shape == (n, 3, 2)
    assert final.pipeline_state.steps.dtype == jnp.int32


def test_geometry_shapes():
    s = _reset(14)
    g = lunar.geometry(s, PARAMS)
    assert g["hull"].shape == (6, 2) and g["legs"].shape == (2, 4, 2)
    assert g["terrain"].shape == (11, 2) and g["pad"].shape == (3,) and g["target"].shape == (3,)
    hull = np.asarray(g["hull"])
    origin = np.asarray(lunar.hull_origin(s.pipeline_state.bodies, PARAMS))
    # the hull polygon's vertex (+-17, -10) px sits 10 px below the origin (angle ~ 0)
    assert hull[:, 1].min() == pytest.approx(origin[1] - 10 / 30, abs=5e-3)


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(dt=-0.02), "dt"),
        (dict(gravity_y=float("nan")), "gravity_y"),
        (dict(hull_mass=np.ones((2, 2))), "hull_mass"),
        (dict(leg0_lower=1.0), "leg0_lower"),
        (dict(velocity_iterations=0), "velocity_iterations"),
        (dict(sweep_unroll=0), "sweep_unroll"),
        (dict(position_unroll=0), "position_unroll"),
        (dict(position_iterations=2.5), "position_iterations"),
        (dict(main_engine_power="strong"), "main_engine_power"),
    ],
)
def test_invalid_params_raise_before_jit(change, message):
    with pytest.raises(ValueError, match=message):
        lunar.validate_params(PARAMS.replace(**change))


def test_valid_params_pass():
    assert lunar.validate_params(PARAMS) is PARAMS
    batched = PARAMS.replace(gravity_y=np.full((4,), -10.0), main_engine_power=np.full((4,), 13.0))
    lunar.validate_params(batched)


@pytest.mark.slow
def test_sweep_unroll_does_the_same_arithmetic():
    """Unrolled sweeps (several per loop iteration) give the rolled loop's states."""
    cheap = PARAMS.replace(velocity_iterations=7, contact_iterations=7, position_iterations=3)
    world, _ = make("lunar_lander")
    key = jax.random.PRNGKey(5)
    actions = jax.random.uniform(key, (60, 2), minval=-1.0, maxval=1.0)

    def fly(params):
        def body(state, action):
            state = world.step(state, action, params)
            return state, state.pipeline_state.bodies.com

        state = world.reset(jax.random.PRNGKey(1), params)
        return jax.lax.scan(body, state, actions)[1]

    rolled = np.asarray(jax.jit(lambda: fly(cheap))())
    unrolled = np.asarray(jax.jit(lambda: fly(cheap.replace(sweep_unroll=3)))())
    assert np.all(np.isfinite(rolled))
    np.testing.assert_allclose(unrolled, rolled, atol=1e-5)


@pytest.mark.parametrize("unroll", [2, 3, 7, 9])
def test_grouped_position_passes_exit_where_single_passes_do(unroll):
    """The early-exit loop with k passes per trip stops the carry where k = 1 does: a
    pass after the done flag changes nothing, and no pass runs past n (7 here, which 2,
    3 and 9 do not divide)."""
    from rsajax.envs import lunar_physics as phys

    def body(i, carry):  # counts passes; done once the count reaches `stop`
        count, stop, done = carry
        new_count = jnp.where(done, count, count + 1)
        return new_count, stop, done | (new_count >= stop)

    for stop in (1, 4, 7, 12):
        init = (jnp.int32(0), jnp.int32(stop), jnp.zeros((), bool))
        single = phys._loop_until_done(7, body, init)
        grouped = phys._loop_until_done(7, body, init, unroll)
        assert int(single[0]) == min(stop, 7)
        assert [int(x) for x in grouped] == [int(x) for x in single]


@pytest.mark.slow  # four world steps compiled into one program: ~2 min on 2 cores
def test_position_unroll_gives_the_same_states():
    """Grouping the position passes (LunarParams.position_unroll) leaves every body where
    single passes leave it. Both steps start from the same state in each step of a flight
    that lands (the contact position passes run), in one program, so the comparison sees
    the loop's semantics and not two programs' float rounding; one pass fewer (a
    wrong exit) is 1e-3 away, far outside the bound."""
    from rsajax.pilots.factory import scripted_lunar_expert

    cheap = PARAMS.replace(velocity_iterations=6, contact_iterations=6, position_iterations=5)
    world, _ = make("lunar_lander")
    expert = scripted_lunar_expert()  # lands, so the legs rest on the ground for a while

    others = [cheap.replace(position_unroll=k) for k in (2, 3)]  # 5 % 2, 5 % 3 != 0
    others.append(cheap.replace(position_iterations=4))  # a wrong exit, for contrast

    def gaps():
        def body(state, _):
            action = expert.act(None, None, state.obs[None], None)[0][0]
            new = world.step(state, action, cheap)
            a = new.pipeline_state.bodies
            gap = []
            for other in others:
                b = world.step(state, action, other).pipeline_state.bodies
                gap.append(
                    jnp.maximum(jnp.abs(a.com - b.com).max(), jnp.abs(a.angle - b.angle).max())
                )
            touching = jnp.any(new.pipeline_state.memory.contact_segment >= 0)
            return new, (jnp.stack(gap), touching)

        state = world.reset(jax.random.PRNGKey(3), cheap)
        return jax.lax.scan(body, state, None, length=400)[1]

    gap, touching = jax.jit(gaps)()
    assert int(touching.sum()) >= 20, "too few steps on the ground: the test lost its point"
    largest = np.asarray(gap).max(axis=0)
    assert largest[0] <= 1e-6 and largest[1] <= 1e-6, largest
    assert largest[2] > 1e-4  # the bound tells a different exit apart
