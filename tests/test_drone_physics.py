"""Physics of the MJX drone against closed forms written here (not from envs/drone.py).

Semi-implicit Euler with constant acceleration a and dt, from rest: after N steps the
velocity is a N dt (exact) and the displacement a dt^2 N (N + 1) / 2, which differs from
the continuous a t^2 / 2 by a dt t / 2. Tolerances: 1e-3 on velocities / angles against
the discrete closed form (float32 over <= 50 steps), and the stated discretisation bound
against the continuous one.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import drone

G = 9.80665  # spec
M = 10.0  # spec: 6 + 4 * 1
JX = JY = 2 * 6.0 * 0.5**2 / 5 + 2 * 2.0**2 * 1.0  # 8.6
JZ = 2 * 6.0 * 0.5**2 / 5 + 4 * 2.0**2 * 1.0  # 16.6
DT = 0.02

WORLD = drone.DRONE_REACHER
PARAMS = WORLD.default_params().replace(action_noise_std=0.0)
_step = jax.jit(WORLD.step)


def _mj_state(quat=(1.0, 0.0, 0.0, 0.0), pos=(0.0, 0.0, 50.0), qvel=(0.0,) * 6):
    """A state at MuJoCo qpos/qvel set directly (z-up world), target far away."""
    state = WORLD.reset(jax.random.PRNGKey(0), PARAMS)
    quat = np.asarray(quat, np.float32) / np.linalg.norm(quat)
    body = drone.MjxBody(
        qpos=jnp.asarray(np.concatenate([pos, quat]), jnp.float32),
        qvel=jnp.asarray(qvel, jnp.float32),
    )
    ps = state.pipeline_state.replace(body=body, target=jnp.array([30.0, 30.0, -90.0]))
    return state.replace(pipeline_state=ps)


def _fly(state, action, steps):
    action = jnp.asarray(action, jnp.float32)
    for _ in range(steps):
        state = _step(state, action, PARAMS)
    return state


def test_model_constants_match_spec():
    assert drone.MASS == pytest.approx(M)
    np.testing.assert_allclose(drone.INERTIA, (JX, JY, JZ), rtol=1e-6)
    assert drone.GRAVITY == pytest.approx(G)
    assert drone.DT == pytest.approx(DT)
    assert drone.MJ_MODEL.ngeom == 0 or np.all(drone.MJ_MODEL.geom_contype == 0)
    assert np.all(drone.MJ_MODEL.geom_conaffinity == 0)


def test_hover_holds_altitude():
    """a = 0, noise off: thrust m g exactly cancels gravity; drift < 1 cm over 1 s."""
    state = _mj_state(pos=(0.0, 0.0, 10.0))
    end = _fly(state, [0.0, 0.0, 0.0, 0.0], 50)
    assert abs(float(end.pipeline_state.body.qpos[2]) - 10.0) < 0.01
    assert np.all(np.abs(np.asarray(end.pipeline_state.body.qvel)) < 1e-3)


def test_full_thrust_accelerates_up_at_20_minus_g():
    state = _mj_state(pos=(0.0, 0.0, 10.0))
    n = 50
    end = _fly(state, [-1.0, 0.0, 0.0, 0.0], n)
    accel = 20.0 - G
    vz = float(end.pipeline_state.body.qvel[2])
    assert vz == pytest.approx(accel * n * DT, abs=1e-3)
    rise = float(end.pipeline_state.body.qpos[2]) - 10.0
    assert rise == pytest.approx(accel * DT**2 * n * (n + 1) / 2, abs=1e-3)
    t = n * DT
    assert abs(rise - accel * t**2 / 2) <= accel * DT * t / 2 + 1e-3
    # observation: moving up is h decreasing, body w (down) negative
    assert float(end.obs[5]) == pytest.approx(-accel * t, abs=1e-3)


def test_roll_torque_gives_expected_angle():
    """a1 = 1: torque Jx * 1 rad/s^2 about body x; after 0.5 s p = 0.5, phi = t^2/2."""
    state = _mj_state()
    n = 25
    end = _fly(state, [0.0, 1.0, 0.0, 0.0], n)
    phi, p = float(end.obs[6]), float(end.obs[9])
    assert p == pytest.approx(1.0 * n * DT, abs=1e-4)
    assert phi == pytest.approx(DT**2 * n * (n + 1) / 2, abs=1e-4)
    t = n * DT
    assert abs(phi - t**2 / 2) <= DT * t / 2 + 1e-4
    np.testing.assert_allclose(np.asarray(end.obs)[[7, 8, 10, 11]], 0.0, atol=1e-5)


def test_yaw_torque_uses_spec_inertia():
    """a3 = 1 applies tau_z = 1 * Jz = 16.6 N m; r_dot = tau_z / Jz = 1 rad/s^2."""
    torque_z = 1.0 * JZ
    _, torque = drone.action_to_force_torque(jnp.array([0.0, 0.0, 0.0, 1.0]), PARAMS)
    assert float(torque[2]) == pytest.approx(torque_z, rel=1e-6)
    state = _mj_state()
    n = 50
    end = _fly(state, [0.0, 0.0, 0.0, 1.0], n)
    r, psi = float(end.obs[11]), float(end.obs[8])
    assert r == pytest.approx(torque_z / JZ * n * DT, abs=1e-4)
    assert psi == pytest.approx(DT**2 * n * (n + 1) / 2, abs=1e-4)
    # and a pitch torque of Jy gives 1 rad/s^2 about body y
    end = _fly(_mj_state(), [0.0, 0.0, 1.0, 0.0], n)
    assert float(end.obs[10]) == pytest.approx(n * DT, abs=1e-4)


@pytest.mark.parametrize("roll", [0.2, -0.35])
def test_tilted_drone_accelerates_sideways(roll):
    """A drone held at roll phi (no rates, no torque, so the attitude stays) under thrust T
    along body -z (NED) accelerates east at (T/m) sin(phi) and up at (T/m) cos(phi) - g.

    (a) hover thrust T = m g (a0 = 0): east accel g sin(phi), downward accel g (1 - cos phi).
    (b) T = m g / cos(phi), the vertical component balancing gravity
        (a0 = -(g / cos(phi) - g) / (20 - g)): east accel g tan(phi), vertical 0.
    Compared: the world-frame velocity after 1 s, against accel * 1 s (1e-3 m/s).
    """
    quat = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)  # MuJoCo +x rotation = roll
    n = 50
    t = n * DT
    end = _fly(_mj_state(quat=quat), [0.0, 0.0, 0.0, 0.0], n)
    qvel = np.asarray(end.pipeline_state.body.qvel)
    east, up = -qvel[1], qvel[2]
    assert east == pytest.approx(G * math.sin(roll) * t, abs=1e-3)
    assert up == pytest.approx(-G * (1 - math.cos(roll)) * t, abs=1e-3)
    assert float(end.obs[6]) == pytest.approx(roll, abs=1e-5)

    a0 = -(G / math.cos(roll) - G) / (20.0 - G)
    end = _fly(_mj_state(quat=quat), [a0, 0.0, 0.0, 0.0], n)
    qvel = np.asarray(end.pipeline_state.body.qvel)
    assert -qvel[1] == pytest.approx(G * math.tan(roll) * t, abs=1e-3)
    assert qvel[2] == pytest.approx(0.0, abs=1e-3)


def test_gyroscopic_coupling_matches_euler_equations():
    """No torque, rates (p, 0, r): q_dot = (Jz - Jx) / Jy * p * r (Euler's equations)."""
    p0, r0 = 0.3, 0.5
    state = _mj_state(qvel=(0.0, 0.0, 0.0, p0, 0.0, -r0))  # NED (p, q, r) = S omega_mj
    end = _fly(state, [0.0, 0.0, 0.0, 0.0], 1)
    q = float(end.obs[10])
    assert q == pytest.approx((JZ - JX) / JY * p0 * r0 * DT, rel=1e-3)


def test_substeps_converge_to_continuous_solution():
    """With 10 substeps the full-thrust climb is within a dt t / 20 of a t^2 / 2."""
    world = drone.DroneWorld(name="substeps", goal_in_reward=True, substeps=10)
    state = _mj_state(pos=(0.0, 0.0, 10.0))
    step = jax.jit(world.step)
    for _ in range(50):
        state = step(state, jnp.array([-1.0, 0.0, 0.0, 0.0]), PARAMS)
    accel = 20.0 - G
    rise = float(state.pipeline_state.body.qpos[2]) - 10.0
    assert abs(rise - accel / 2) <= accel * DT * 1.0 / 20 + 1e-3
