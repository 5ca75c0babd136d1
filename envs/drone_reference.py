"""The reference simulator's rigid-body step as plain JAX (no MuJoCo).

Beard, "Quadrotor Dynamics and Control" (2008), in north-east-down coordinates,
integrated with explicit Euler at 50 Hz as the paper's simulator does
(github.com/cbschaff/rsa, drone_sim/sim.py; read for the equations, not copied):

    state s = (p_n, p_e, h, u, v, w, phi, theta, psi, p, q, r)   [12]
    d(pos)/dt   = R(phi, theta, psi) (u, v, w)
    d(uvw)/dt   = (r v - q w, p w - r u, q u - p v) + g (-s_th, c_th s_ph, c_th c_ph) + f / m
    d(euler)/dt = T(phi, theta) (p, q, r)
    d(pqr)/dt   = ((Jy-Jz)/Jx q r, (Jz-Jx)/Jy p r, (Jx-Jy)/Jz p q) + tau / J

every derivative evaluated at the old state, then the Euler angles wrapped to
[-pi, pi).

`coriolis_quirk=1` reproduces the reference code: its Coriolis term
(r v - q w, p w - r u, q u - p v) reads (u, v, w) from the Euler angles
(phi, theta, psi) instead of the body velocity (its `u, v, w = self.ori_v`).
`coriolis_quirk=0` is the correct term. In the worlds it is
`DroneParams.coriolis_quirk`, which the MJX world honours too (`drone.quirk_force`).

Uses: the "plain JAX rigid-body step" of benchmarks/bench_drone_speed.py, and
`reference_world(...)`, the Drone Reacher / Stabilizer with this integrator in place
of MJX (same reset, reward, termination and observation as envs/drone.py), with which
benchmarks/drone_fidelity.py measures how far the released pilots' outcomes move.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from .drone import GRAVITY, INERTIA, MASS, DroneWorld

__all__ = ["ReferenceBody", "reference_step", "reference_world"]

REFERENCE_DT = 1.0 / 50.0


def reference_step(
    state: jax.Array,
    force_body: jax.Array,
    torque: jax.Array,
    dt: float = REFERENCE_DT,
    coriolis_quirk: jax.Array | float = 1.0,
) -> jax.Array:
    """One explicit Euler step. state [12] NED (layout above); force_body [3] NED body
    force excluding gravity; torque [3] NED body torques; coriolis_quirk 1: the reference
    code's term, 0: the correct one (values between blend); returns [12] float32."""
    state = jnp.asarray(state, jnp.float32)
    velocity_body = state[3:6]
    euler = state[6:9]
    rates = state[9:12]
    c, s, t = jnp.cos(euler), jnp.sin(euler), jnp.tan(euler)
    p, q, r = rates[0], rates[1], rates[2]
    # the velocity the Coriolis term reads: the Euler angles in the reference code
    u, v, w = coriolis_quirk * euler + (1.0 - coriolis_quirk) * velocity_body
    jx, jy, jz = INERTIA

    rot_body_to_inertial = jnp.array(
        [
            [c[1] * c[2], s[0] * s[1] * c[2] - c[0] * s[2], c[0] * s[1] * c[2] + s[0] * s[2]],
            [c[1] * s[2], s[0] * s[1] * s[2] + c[0] * c[2], c[0] * s[1] * s[2] - s[0] * c[2]],
            [-s[1], s[0] * c[1], c[0] * c[1]],
        ]
    )
    velocity_inertial = rot_body_to_inertial @ velocity_body
    coriolis = jnp.stack([r * v - q * w, p * w - r * u, q * u - p * v])
    gravity_body = GRAVITY * jnp.stack([-s[1], c[1] * s[0], c[1] * c[0]])
    acceleration_body = coriolis + gravity_body + force_body / MASS
    rates_to_euler = jnp.array(
        [
            [1.0, s[0] * t[1], c[0] * t[1]],
            [0.0, c[0], -s[0]],
            [0.0, s[0] / c[1], c[0] / c[1]],
        ]
    )
    euler_rates = rates_to_euler @ rates
    inertia_coupling = jnp.array([(jy - jz) / jx, (jz - jx) / jy, (jx - jy) / jz])
    angular_acceleration = inertia_coupling * jnp.stack([q * r, p * r, p * q]) + torque / jnp.array(
        INERTIA
    )

    new_euler = euler + dt * euler_rates
    new_euler = jnp.mod(new_euler + jnp.pi, 2 * jnp.pi) - jnp.pi
    return jnp.concatenate(
        [
            state[:3] + dt * velocity_inertial,
            velocity_body + dt * acceleration_body,
            new_euler,
            rates + dt * angular_acceleration,
        ]
    ).astype(jnp.float32)


@struct.dataclass
class ReferenceBody:
    """The reference simulator's state [12] NED; same protocol as `drone.MjxBody`."""

    state: jax.Array

    @staticmethod
    def at_rest(position_ned: jax.Array) -> ReferenceBody:
        state = jnp.concatenate([jnp.asarray(position_ned, jnp.float32), jnp.zeros(9)])
        return ReferenceBody(state=state.astype(jnp.float32))

    def ned_state(self) -> jax.Array:
        return self.state

    def advance(
        self,
        thrust_z: jax.Array,
        torque: jax.Array,
        coriolis_quirk: jax.Array | float = 0.0,
        substeps: int = 1,
    ) -> ReferenceBody:
        """One agent step of 1/50 s (`substeps` explicit Euler steps of 1/50/substeps)."""
        force_body = jnp.stack([0.0, 0.0, thrust_z])
        state = self.state
        for _ in range(substeps):
            state = reference_step(
                state, force_body, torque, REFERENCE_DT / substeps, coriolis_quirk
            )
        return ReferenceBody(state=state)


def reference_world(goal_in_reward: bool = True) -> DroneWorld:
    """Drone Reacher (goal_in_reward) or Stabilizer with the reference integrator.

    The Coriolis quirk is `DroneParams.coriolis_quirk`, as for the MJX world (set it to
    1.0 to fly the paper's simulator; the default params give the correct term)."""
    variant = "reacher" if goal_in_reward else "stabilizer"
    return DroneWorld(
        name=f"drone_{variant}_reference",
        goal_in_reward=goal_in_reward,
        body_at_rest=ReferenceBody.at_rest,
    )
