"""The plain-JAX reference integrator, its Coriolis quirk, and the quirk in MJX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import drone
from rsajax.envs.drone_reference import ReferenceBody, reference_step, reference_world

G = 9.80665
M = 10.0
J = np.array([8.6, 8.6, 16.6])
DT = 0.02
STATE = np.array([3.0, -2.0, -50.0, 1.0, 2.0, -1.0, 0.4, -0.3, 1.0, 0.3, -0.5, 0.7], np.float32)
HOVER_FORCE = np.array([0.0, 0.0, -M * G], np.float32)


def test_explicit_euler_hover_at_rest_stays_put():
    state = np.array([0, 0, -10, 0, 0, 0, 0, 0, 0, 0, 0, 0], np.float32)
    out = np.asarray(reference_step(state, HOVER_FORCE, np.zeros(3), DT, 0.0))
    np.testing.assert_allclose(out, state, atol=1e-5)


def test_translational_equation_by_hand():
    """Level, yaw 0, body velocity (u, v, w), rates (p, q, r), no torque: explicit Euler
    gives uvw + dt * ((r v - q w, p w - r u, q u - p v) + (0, 0, g) + f / m); with the
    quirk (u, v, w) in the Coriolis term is replaced by the Euler angles (0, 0, 0)."""
    u, v, w, p, q, r = 1.0, 2.0, -1.0, 0.3, -0.5, 0.7
    state = np.array([0, 0, -50, u, v, w, 0, 0, 0, p, q, r], np.float32)
    force = np.array([0.0, 0.0, -150.0], np.float32)
    coriolis = np.array([r * v - q * w, p * w - r * u, q * u - p * v])
    base = np.array([0.0, 0.0, G]) + force / M
    correct = np.asarray(reference_step(state, force, np.zeros(3), DT, 0.0))
    np.testing.assert_allclose(correct[3:6], [u, v, w] + DT * (coriolis + base), atol=1e-5)
    quirk = np.asarray(reference_step(state, force, np.zeros(3), DT, 1.0))
    np.testing.assert_allclose(quirk[3:6], [u, v, w] + DT * base, atol=1e-5)
    # rotational: Euler's equations with the spec inertia
    gyro = np.array([(J[1] - J[2]) / J[0] * q * r, (J[2] - J[0]) / J[1] * p * r, 0.0])
    np.testing.assert_allclose(correct[9:12], [p, q, r] + DT * gyro, atol=1e-6)
    # position moves by dt * R(0) uvw (level, yaw 0: R = I)
    np.testing.assert_allclose(correct[:3], [0, 0, -50] + DT * np.array([u, v, w]), atol=1e-5)


def test_euler_angles_wrap():
    state = np.array([0, 0, -50, 0, 0, 0, 0, 0, 3.1, 0, 0, 10.0], np.float32)
    out = np.asarray(reference_step(state, HOVER_FORCE, np.zeros(3), DT, 0.0))
    assert -np.pi <= out[8] < np.pi and out[8] == pytest.approx(3.1 + 0.2 - 2 * np.pi, abs=1e-5)


@pytest.mark.parametrize("quirk", [0.0, 1.0])
def test_mjx_matches_reference_equations_in_the_continuous_limit(quirk):
    """100 substeps each: MJX (correct physics + quirk_force) and the reference's
    equations agree to 1e-3 on every state component, with or without the quirk."""
    body = drone.body_from_ned(STATE[:3], STATE[3:6], STATE[6:9], STATE[9:12])
    thrust, torque = -M * 15.0, jnp.array([3.0, -4.0, 5.0])
    mjx_out = jax.jit(lambda b: b.advance(thrust, torque, quirk, substeps=100))(body)
    ref_out = jax.jit(lambda b: b.advance(thrust, torque, quirk, substeps=100))(
        ReferenceBody(jnp.asarray(STATE))
    )
    np.testing.assert_allclose(mjx_out.ned_state(), ref_out.ned_state(), atol=1e-3)


def test_quirk_changes_the_trajectory():
    ref = ReferenceBody(jnp.asarray(STATE))
    a = ref.advance(-M * G, jnp.zeros(3), 0.0).ned_state()
    b = ref.advance(-M * G, jnp.zeros(3), 1.0).ned_state()
    expected = DT * np.asarray(drone.quirk_force(jnp.asarray(STATE))) / M
    np.testing.assert_allclose(np.asarray(b - a)[3:6], expected, atol=1e-5)


def test_reference_world_runs_the_task():
    world = reference_world(goal_in_reward=True)
    params = world.default_params().replace(action_noise_std=0.0, coriolis_quirk=1.0)
    state = world.reset(jax.random.PRNGKey(0), params)
    np.testing.assert_allclose(state.obs[:12], [0, 0, 0.01] + [0] * 9, atol=1e-7)
    step = jax.jit(world.step)
    for _ in range(50):
        state = step(state, jnp.array([-1.0, 0.0, 0.0, 0.0]), params)
    # explicit Euler from rest: h = -1 - a dt^2 N (N - 1) / 2, w = -a N dt
    accel, n = 20.0 - G, 50
    assert float(state.obs[2]) * -100 == pytest.approx(
        -1 - accel * DT**2 * n * (n - 1) / 2, abs=1e-3
    )
    assert float(state.obs[5]) == pytest.approx(-accel * n * DT, abs=1e-3)
    # the ground is a crash here too
    state = world.reset(jax.random.PRNGKey(0), params)
    for _ in range(30):
        state = step(state, jnp.array([1.0, 0.0, 0.0, 0.0]), params)
        if float(state.done):
            break
    assert float(state.info["crash"]) == 1.0
