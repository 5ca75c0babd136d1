"""Drone worlds: observation frames, reward arithmetic, termination, reset sampling,
bad input, random/extreme actions, jit + vmap + scan."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rsajax.envs import autoreset_step, drone, make

REACHER = drone.DRONE_REACHER
STABILIZER = drone.DRONE_STABILIZER
QUIET = REACHER.default_params().replace(action_noise_std=0.0)
QUIET_STAB = STABILIZER.default_params().replace(action_noise_std=0.0)
_reacher_step = jax.jit(REACHER.step)
_stab_step = jax.jit(STABILIZER.step)
_reset = jax.jit(REACHER.reset)
HOVER = jnp.zeros(4)


def _state_at(qpos, qvel, target_ned, world=REACHER, prev_shaping=0.0, steps=0):
    """A State with MuJoCo qpos/qvel set directly and a NED target."""
    state = world.reset(jax.random.PRNGKey(1), world.default_params())
    qpos = np.asarray(qpos, np.float32)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    body = drone.MjxBody(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel, jnp.float32))
    ps = drone.DronePipelineState(
        body=body,
        target=jnp.asarray(target_ned, jnp.float32),
        prev_shaping=jnp.float32(prev_shaping),
    )
    info = dict(state.info, steps=jnp.int32(steps))
    return state.replace(pipeline_state=ps, info=info)


LEVEL = [1.0, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------------- frames / layout


def test_registry_and_sizes():
    world, params = make("drone_reacher")
    assert world is REACHER and world.observation_size == 15 and world.action_size == 4
    assert params.crash_penalty == 100.0
    world, params = make("drone_stabilizer")
    assert world is STABILIZER and params.crash_penalty == 10.0
    assert drone.GOAL_OBS_INDICES == (12, 13, 14)
    assert drone.OBS_MEAN.shape == drone.OBS_STD.shape == (15,)
    assert drone.OBS_MEAN.dtype == np.float32


def test_reset_observation_layout():
    state = _reset(jax.random.PRNGKey(3), QUIET)
    target = np.asarray(state.pipeline_state.target)  # NED
    obs = np.asarray(state.obs)
    assert obs.dtype == np.float32 and obs.shape == (15,)
    np.testing.assert_allclose(obs[:3], [0.0, 0.0, -1.0 / -100.0], atol=1e-7)
    np.testing.assert_allclose(obs[3:12], 0.0, atol=1e-7)
    expected_goal = (target - np.array([0.0, 0.0, -1.0])) / np.array([40.0, 40.0, -100.0])
    np.testing.assert_allclose(obs[12:], expected_goal, rtol=1e-6)
    # MuJoCo frame: the drone starts 1 m above the ground (z = +1)
    np.testing.assert_allclose(state.pipeline_state.body.qpos, [0, 0, 1, 1, 0, 0, 0], atol=1e-7)
    assert float(state.reward) == 0.0 and float(state.done) == 0.0


@pytest.mark.parametrize(
    "qvel_world, expect_uvw, expect_motion",
    [
        ((3.0, 0, 0), (3.0, 0, 0), (1, 0, 0)),  # MuJoCo +x is north
        ((0, -3.0, 0), (0, 3.0, 0), (0, 1, 0)),  # MuJoCo -y is east
        ((0, 0, 3.0), (0, 0, -3.0), (0, 0, -1)),  # up: w < 0, h decreases
    ],
)
def test_moving_north_east_up_shows_right_signs(qvel_world, expect_uvw, expect_motion):
    state = _state_at([0, 0, 50, *LEVEL], [*qvel_world, 0, 0, 0], [30.0, 30.0, -90.0])
    end = _reacher_step(state, HOVER, QUIET)
    obs = np.asarray(end.obs)
    np.testing.assert_allclose(obs[3:6], expect_uvw, atol=1e-4)
    moved = (obs[:3] - np.array([0.0, 0.0, -50.0 / -100.0])) * np.array([40.0, 40.0, -100.0])
    assert np.all(np.sign(np.round(moved, 6)) == np.array(expect_motion))
    # target vector: (target - position) in the same NED scaling
    pos = obs[:3] * np.array([40.0, 40.0, -100.0])
    goal = (np.array([30.0, 30.0, -90.0]) - pos) / np.array([40.0, 40.0, -100.0])
    np.testing.assert_allclose(obs[12:], goal, atol=1e-6)


def test_attitude_and_rates_follow_beard_conventions():
    # yaw: nose pointing east is psi = +pi/2; MuJoCo rotation by -pi/2 about z
    a = -math.pi / 2
    state = _state_at([0, 0, 50, math.cos(a / 2), 0, 0, math.sin(a / 2)], [0] * 6, [0, 0, -50])
    obs = np.asarray(_reacher_step(state, HOVER, QUIET).obs)
    assert obs[8] == pytest.approx(math.pi / 2, abs=1e-5)
    # with that heading, flying east (MuJoCo -y) is forward: u > 0
    state = _state_at(
        [0, 0, 50, math.cos(a / 2), 0, 0, math.sin(a / 2)], [0, -2, 0, 0, 0, 0], [0, 0, -50]
    )
    obs = np.asarray(_reacher_step(state, HOVER, QUIET).obs)
    assert obs[3] == pytest.approx(2.0, abs=1e-4) and abs(obs[4]) < 1e-4
    # pitch nose-up theta = +0.3: MuJoCo rotation by -0.3 about y (nose goes +z)
    b = -0.3
    state = _state_at([0, 0, 50, math.cos(b / 2), 0, math.sin(b / 2), 0], [0] * 6, [0, 0, -50])
    obs = np.asarray(_reacher_step(state, HOVER, QUIET).obs)
    assert obs[7] == pytest.approx(0.3, abs=1e-5)
    # nose up with hover thrust pushes the drone backwards (south): north velocity < 0
    qvel = np.asarray(_reacher_step(state, HOVER, QUIET).pipeline_state.body.qvel)
    assert qvel[0] < 0
    # body rates: MuJoCo body omega (1, 2, 3) is NED (p, q, r) = (1, -2, -3)
    body = drone.MjxBody(qpos=jnp.array([0, 0, 50, *LEVEL]), qvel=jnp.array([0, 0, 0, 1, 2, 3.0]))
    obs = np.asarray(drone.observe(body.ned_state(), jnp.zeros(3)))
    np.testing.assert_allclose(obs[9:12], [1.0, -2.0, -3.0], atol=1e-6)


def test_positive_roll_torque_rolls_right_and_drifts_east():
    state = _state_at([0, 0, 50, *LEVEL], [0] * 6, [0, 0, -50])
    for _ in range(25):
        state = _reacher_step(state, jnp.array([0.0, 1.0, 0.0, 0.0]), QUIET)
    for _ in range(25):
        state = _reacher_step(state, HOVER, QUIET)
    assert float(state.obs[6]) > 0.2  # phi > 0: right wing down
    assert float(state.obs[1]) > 0  # east position increased


def test_euler_angles_wrapped_to_half_open_interval():
    # psi = pi exactly (nose south): must read -pi, inside [-pi, pi)
    euler = drone.euler_zyx_from_quat(jnp.array([0.0, 0.0, 0.0, 1.0]))
    assert float(euler[2]) == pytest.approx(-math.pi, abs=1e-6)
    assert np.all(np.asarray(euler) < math.pi)


# ---------------------------------------------------------------------- reward


def _expected_shaping(uvw, pqr, phi_theta):
    return -np.linalg.norm(uvw) - np.linalg.norm(pqr) - np.linalg.norm(phi_theta)


def test_reacher_reward_arithmetic():
    prev = -0.7
    state = _state_at(
        [1, 2, 30, *LEVEL], [0.5, -0.2, 0.1, 0.05, 0.0, -0.02], [20, 0, -10], prev_shaping=prev
    )
    end = _reacher_step(state, jnp.array([0.3, -0.2, 0.1, 0.4]), QUIET)
    obs = np.asarray(end.obs, np.float64)
    pos = obs[:3] * np.array([40.0, 40.0, -100.0])
    distance = np.linalg.norm(np.array([20.0, 0.0, -10.0]) - pos)
    expected = _expected_shaping(obs[3:6], obs[9:12], obs[6:8]) - prev - 0.01 * distance
    assert float(end.reward) == pytest.approx(expected, abs=1e-5)
    assert float(end.info["distance"]) == pytest.approx(distance, rel=1e-5)
    assert float(end.pipeline_state.prev_shaping) == pytest.approx(
        _expected_shaping(obs[3:6], obs[9:12], obs[6:8]), abs=1e-5
    )
    # Stabilizer: the same transition without the goal terms
    end_s = _stab_step(state, jnp.array([0.3, -0.2, 0.1, 0.4]), QUIET_STAB)
    assert float(end_s.reward) == pytest.approx(expected + 0.01 * distance, abs=1e-5)


def test_first_step_reward_is_shaping_difference_from_rest():
    state = _reset(jax.random.PRNGKey(5), QUIET)
    assert float(state.pipeline_state.prev_shaping) == 0.0  # at rest and level
    end = _reacher_step(state, jnp.array([-1.0, 0.0, 0.0, 0.0]), QUIET)
    climb_speed = (20.0 - 9.80665) * 0.02
    distance = float(end.info["distance"])
    assert float(end.reward) == pytest.approx(-climb_speed - 0.01 * distance, abs=1e-5)


# ---------------------------------------------------------------------- termination


def _flags(s):
    return {k: float(s.info[k]) for k in ("terminated", "truncated", "success", "crash", "timeout")}


@pytest.mark.parametrize(
    "qpos, qvel",
    [
        ([39.99, 0, 50, *LEVEL], [5, 0, 0, 0, 0, 0]),  # north bound
        ([0, -39.99, 50, *LEVEL], [0, -5, 0, 0, 0, 0]),  # east bound (MuJoCo -y)
        ([0, 39.99, 50, *LEVEL], [0, 5, 0, 0, 0, 0]),  # west bound
        ([0, 0, 99.99, *LEVEL], [0, 0, 5, 0, 0, 0]),  # ceiling h < -100
        ([0, 0, 0.01, *LEVEL], [0, 0, -5, 0, 0, 0]),  # ground h >= 0
    ],
)
def test_out_of_bounds_is_a_crash(qpos, qvel):
    state = _state_at(qpos, qvel, [10, 10, -10], prev_shaping=-5.0)
    end = _reacher_step(state, HOVER, QUIET)
    assert _flags(end) == dict(terminated=1, truncated=0, success=0, crash=1, timeout=0)
    assert float(end.done) == 1.0
    obs = np.asarray(end.obs, np.float64)
    pos = obs[:3] * np.array([40.0, 40.0, -100.0])
    distance = np.linalg.norm(np.array([10.0, 10.0, -10.0]) - pos)
    shaping = _expected_shaping(obs[3:6], obs[9:12], obs[6:8])
    assert float(end.reward) == pytest.approx(shaping + 5.0 - 0.01 * distance - 100.0, abs=1e-4)
    end_s = _stab_step(state, HOVER, QUIET_STAB)
    assert float(end_s.info["crash"]) == 1.0
    assert float(end_s.reward) == pytest.approx(shaping + 5.0 - 10.0, abs=1e-4)


def test_touching_the_ground_exactly_is_a_crash():
    state = _state_at([0, 0, 0.0, *LEVEL], [0] * 6, [10, 10, -10])
    assert float(_reacher_step(state, HOVER, QUIET).info["crash"]) == 1.0


def test_reaching_the_target_is_success_in_reacher_only():
    target = [5.0, -3.0, -20.0]  # NED; MuJoCo position (5, 3, 20)
    state = _state_at([5, 3 + 2.9, 20, *LEVEL], [0] * 6, target)
    end = _reacher_step(state, HOVER, QUIET)
    assert _flags(end) == dict(terminated=1, truncated=0, success=1, crash=0, timeout=0)
    assert float(end.reward) == pytest.approx(10.0 - 0.01 * 2.9, abs=1e-3)
    end_s = _stab_step(state, HOVER, QUIET_STAB)
    assert _flags(end_s) == dict(terminated=0, truncated=0, success=0, crash=0, timeout=0)
    # 3.1 m away is not at target
    state = _state_at([5, 3 + 3.1, 20, *LEVEL], [0] * 6, target)
    assert float(_reacher_step(state, HOVER, QUIET).info["success"]) == 0.0


def test_crash_takes_precedence_over_target():
    state = _state_at([0, 0, 0.5, *LEVEL], [0, 0, -30.0, 0, 0, 0], [0, 0, -1.0])
    end = _reacher_step(state, HOVER, QUIET)
    assert float(end.info["crash"]) == 1.0 and float(end.info["success"]) == 0.0


def test_time_limit_truncates_and_does_not_terminate():
    state = _state_at([0, 0, 50, *LEVEL], [0] * 6, [30, 30, -90], steps=998)
    end = _reacher_step(state, HOVER, QUIET)
    assert int(end.info["steps"]) == 999 and float(end.done) == 0.0
    end = _reacher_step(end, HOVER, QUIET)
    assert int(end.info["steps"]) == 1000
    assert _flags(end) == dict(terminated=0, truncated=1, success=0, crash=0, timeout=1)
    assert float(end.done) == 1.0
    # a crash on the last step is a crash, not a timeout
    state = _state_at([0, 0, 0.01, *LEVEL], [0, 0, -5, 0, 0, 0], [30, 30, -90], steps=999)
    end = _reacher_step(state, HOVER, QUIET)
    assert float(end.info["crash"]) == 1.0 and float(end.info["truncated"]) == 0.0


# ---------------------------------------------------------------------- reset sampling


def test_target_sampling_ranges_and_fresh_keys():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    states = jax.jit(jax.vmap(REACHER.reset, in_axes=(0, None)))(keys, QUIET)
    target = np.asarray(states.pipeline_state.target)
    assert np.all((target[:, :2] >= -20.0) & (target[:, :2] <= 20.0))
    assert np.all((target[:, 2] >= -13.0) & (target[:, 2] <= -3.0))
    # uniform: mean 0 / -8, std 40/sqrt(12) / 10/sqrt(12); 4000 draws -> se ~0.18 / 0.05
    np.testing.assert_allclose(target.mean(0), [0.0, 0.0, -8.0], atol=0.8)
    np.testing.assert_allclose(target.std(0), [40 / 12**0.5, 40 / 12**0.5, 10 / 12**0.5], rtol=0.05)
    assert len(np.unique(target[:, 0])) > 3990  # float32 draws may repeat
    # the returned rng differs from the key it came from
    assert not np.array_equal(np.asarray(states.info["rng"][0]), np.asarray(keys[0]))


def test_reset_accepts_typed_keys():
    state = REACHER.reset(jax.random.key(7), QUIET)
    assert state.info["rng"].dtype == jnp.uint32 and state.info["rng"].shape == (2,)


# ---------------------------------------------------------------------- bad input


def test_validate_params_names_the_problem():
    drone.validate_params(REACHER.default_params())
    with pytest.raises(ValueError, match="action_noise_std"):
        drone.validate_params(QUIET.replace(action_noise_std=-1.0))
    with pytest.raises(ValueError, match="time_limit"):
        drone.validate_params(QUIET.replace(time_limit=10.5))
    with pytest.raises(ValueError, match="target h range"):
        drone.validate_params(QUIET.replace(target_h_offset=5.0))
    with pytest.raises(ValueError, match="bound_xy"):
        drone.validate_params(QUIET.replace(bound_xy=float("nan")))
    with pytest.raises(ValueError, match="DroneParams"):
        drone.validate_params({"action_noise_std": 0.05})


def test_wrong_action_shape_is_rejected():
    state = _reset(jax.random.PRNGKey(0), QUIET)
    with pytest.raises(ValueError, match="shape"):
        REACHER.step(state, jnp.zeros(3), QUIET)


def test_nan_and_inf_actions_count_as_zero():
    state = _state_at([0, 0, 50, *LEVEL], [0] * 6, [30, 30, -90])
    bad = _reacher_step(state, jnp.array([jnp.nan, jnp.inf, -jnp.inf, jnp.nan]), QUIET)
    zero = _reacher_step(state, HOVER, QUIET)
    np.testing.assert_array_equal(np.asarray(bad.obs), np.asarray(zero.obs))
    np.testing.assert_array_equal(np.asarray(bad.info["applied_action"]), np.zeros(4))


def test_action_noise_has_the_stated_std():
    state = _reset(jax.random.PRNGKey(0), REACHER.default_params())
    keys = jax.random.split(jax.random.PRNGKey(1), 2000)
    states = jax.vmap(lambda k: state.replace(info=dict(state.info, rng=k)))(keys)
    step = jax.jit(jax.vmap(REACHER.step, in_axes=(0, None, None)))
    applied = np.asarray(step(states, HOVER, REACHER.default_params()).info["applied_action"])
    np.testing.assert_allclose(applied.std(0), 0.05, rtol=0.06)
    np.testing.assert_allclose(applied.mean(0), 0.0, atol=0.005)
    # noise is added before the clip: a saturated action stays inside [-1, 1]
    applied = np.asarray(step(states, jnp.ones(4), REACHER.default_params()).info["applied_action"])
    assert applied.max() <= 1.0 and 0.9 < applied.mean() < 1.0


# ---------------------------------------------------------------------- property / batching

_extreme = st.one_of(
    st.floats(-1.0, 1.0, width=32),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e30, -1e30, 5.0, -5.0]),
)


def _rollout(world, params, n_steps):
    """Jitted scan that flies one env without resets (so it keeps going past a crash)."""

    def run(key, actions):
        state = world.reset(key, params)

        def body(s, a):
            s = world.step(s, a, params)
            return s, (s.obs, s.info["terminated"], s.info["truncated"], s.done, s.reward)

        return jax.lax.scan(body, state, actions)

    return jax.jit(run)


_ROLLOUT = _rollout(REACHER, REACHER.default_params(), 60)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    action=st.lists(_extreme, min_size=4, max_size=4),
    random_mix=st.booleans(),
)
def test_random_and_extreme_actions_keep_state_finite(seed, action, random_mix):
    key = jax.random.PRNGKey(seed)
    actions = jnp.broadcast_to(jnp.asarray(action, jnp.float32), (60, 4))
    if random_mix:
        actions = jax.random.uniform(key, (60, 4), minval=-3.0, maxval=3.0)
        actions = actions.at[::7].set(jnp.asarray(action, jnp.float32))
    final, (obs, terminated, truncated, done, reward) = _ROLLOUT(key, actions)
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(reward)))
    for leaf in jax.tree.leaves(final.pipeline_state):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for flag in (terminated, truncated, done):
        assert set(np.unique(np.asarray(flag))) <= {0.0, 1.0}
    assert np.all(np.asarray(terminated) * np.asarray(truncated) == 0)
    np.testing.assert_array_equal(np.maximum(terminated, truncated), done)


def test_flying_on_far_past_a_crash_stays_finite():
    run = _rollout(REACHER, REACHER.default_params(), 3000)
    actions = jnp.tile(jnp.array([[-1.0, 1.0, -1.0, 1.0]]), (3000, 1))
    final, (obs, terminated, *_rest) = run(jax.random.PRNGKey(0), actions)
    assert float(np.asarray(terminated).max()) == 1.0
    assert np.all(np.isfinite(np.asarray(obs)))


def test_jit_vmap_scan_with_autoreset():
    n_envs, n_steps = 8, 120
    params = STABILIZER.default_params()

    def run(key):
        keys = jax.random.split(key, n_envs + 1)
        states = jax.vmap(STABILIZER.reset, in_axes=(0, None))(keys[1:], params)

        def body(carry, _):
            s, k = carry
            k, ak = jax.random.split(k)
            a = jax.random.uniform(ak, (n_envs, 4), minval=-1.0, maxval=1.0)
            s = jax.vmap(autoreset_step, in_axes=(None, 0, 0, None))(STABILIZER, s, a, params)
            return (s, k), (s.done, s.info["crash"], s.obs)

        return jax.lax.scan(body, (states, keys[0]), None, length=n_steps)

    (final, _), (done, crash, obs) = jax.jit(run)(jax.random.PRNGKey(0))
    assert obs.shape == (n_steps, n_envs, 15) and obs.dtype == jnp.float32
    assert final.reward.dtype == jnp.float32 and final.info["steps"].dtype == jnp.int32
    assert np.all(np.isfinite(np.asarray(obs)))
    # random actions crash some drones within 120 steps; those envs restart at step 0
    assert float(np.asarray(crash).sum()) >= 1
    assert np.all(np.asarray(final.info["steps"]) <= n_steps)
