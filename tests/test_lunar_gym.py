"""Free flight of the JAX lunar world against gymnasium's Box2D LunarLanderContinuous.

gymnasium's world is the reference physics (Box2D 2.3, 180/60 iterations). We copy its
bodies (hull and legs, and the joints' warm-start impulses) into our state, make its
engine dispersion deterministic by replacing its `np_random` with a stream of known
draws, apply the same actions to both for 100 steps in flight, and compare every step.
"""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("Box2D")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from rsajax.envs import lunar  # noqa: E402

ENV_ID = "LunarLanderContinuous-v3"
_STEP = jax.jit(lunar.LUNAR_LANDER.step_with_dispersion)  # shared: one compile per session
N_STEPS = 100


class _ScriptedRandom:
    """Stands in for the env's np_random: `uniform` returns the next scripted value."""

    def __init__(self, values):
        self._values = list(values)

    def uniform(self, low=0.0, high=1.0, size=None):
        assert size is None, "the step only draws scalars"
        return self._values.pop(0)


def _copy_state(env, template, params):
    """Our state with gymnasium's bodies, joint impulses and terrain."""
    inv_dt = 1.0 / params.dt
    bodies = [env.lander, env.legs[0], env.legs[1]]
    com = np.array([[b.worldCenter[0], b.worldCenter[1]] for b in bodies], np.float32)
    angle = np.array([b.angle for b in bodies], np.float32)
    vel = np.array([[b.linearVelocity[0], b.linearVelocity[1]] for b in bodies], np.float32)
    angvel = np.array([b.angularVelocity for b in bodies], np.float32)
    joint_impulse = np.zeros((2, 3), np.float32)
    motor_impulse = np.zeros((2,), np.float32)
    limit_state = np.zeros((2,), np.int32)
    for j, leg in enumerate(env.legs):
        joint = leg.joint
        force = joint.GetReactionForce(inv_dt)
        joint_impulse[j] = [
            force[0] / inv_dt,
            force[1] / inv_dt,
            joint.GetReactionTorque(inv_dt) / inv_dt,
        ]
        motor_impulse[j] = joint.GetMotorTorque(inv_dt) / inv_dt
        angle_j = joint.angle
        limit_state[j] = (
            1 if angle_j <= joint.lowerLimit else (2 if angle_j >= joint.upperLimit else 0)
        )
    edges = [f.shape.vertices for f in env.moon.fixtures[1:]]
    terrain = np.array([e[0] for e in edges] + [edges[-1][1]], np.float32)
    ps = template.pipeline_state
    ps = ps.replace(
        bodies=ps.bodies.replace(
            com=jnp.asarray(com), angle=jnp.asarray(angle), vel=jnp.asarray(vel),
            angvel=jnp.asarray(angvel),
        ),
        memory=ps.memory.replace(
            joint_impulse=jnp.asarray(joint_impulse),
            motor_impulse=jnp.asarray(motor_impulse),
            limit_state=jnp.asarray(limit_state),
        ),
        terrain=jnp.asarray(terrain),
    )  # fmt: skip
    return template.replace(pipeline_state=ps)


def _gym_bodies(env):
    hull = env.lander
    return np.array(
        [hull.position[0], hull.position[1], hull.angle, hull.linearVelocity[0],
         hull.linearVelocity[1], hull.angularVelocity]
        + [v for leg in env.legs for v in (leg.worldCenter[0], leg.worldCenter[1], leg.angle,
                                          leg.linearVelocity[0], leg.linearVelocity[1],
                                          leg.angularVelocity)]
    )  # fmt: skip


def _our_bodies(state, params):
    ps = state.pipeline_state
    b = ps.bodies
    origin = lunar.hull_origin(b, params)
    hull = jnp.stack([origin[0], origin[1], b.angle[0], b.vel[0, 0], b.vel[0, 1], b.angvel[0]])
    legs = [
        jnp.stack([b.com[i, 0], b.com[i, 1], b.angle[i], b.vel[i, 0], b.vel[i, 1], b.angvel[i]])
        for i in (1, 2)
    ]
    return jnp.concatenate([hull] + legs)


# seed 11 in the slow suite, to keep the default suite within its 15 minutes
@pytest.mark.parametrize("seed", [3, pytest.param(11, marks=pytest.mark.slow)])
def test_free_flight_matches_gymnasium(seed):
    _fly_beside_gymnasium(seed, lunar.LunarParams(), _STEP)


# slow: the interpreted kernels compile for about 2 min on 2 cores
@pytest.mark.slow
def test_gpu_kernel_free_flight_matches_gymnasium():
    """The same flight through the GPU kernels (Pallas's interpreter on a CPU): they run
    only for a batch, so the step is vmapped over a batch of one."""
    batched = jax.jit(jax.vmap(lunar.LUNAR_LANDER.step_with_dispersion, in_axes=(0, 0, 0, None)))

    def step(state, action, dispersion, params):
        one = jax.tree.map(lambda x: x[None], (state, action, dispersion))
        return jax.tree.map(lambda x: x[0], batched(*one, params))

    _fly_beside_gymnasium(3, lunar.LunarParams(solver_kernel="interpret"), step)


def _fly_beside_gymnasium(seed, params, step):
    assert ENV_ID in gym.registry, f"{ENV_ID} missing from gymnasium {gym.__version__}"
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    # throttle mostly in the hover band, side engines anywhere: stays in the air
    actions = np.stack(
        [rng.uniform(0.1, 0.6, N_STEPS), rng.uniform(-1.0, 1.0, N_STEPS)], -1
    ).astype(np.float32)
    dispersions = rng.uniform(-1.0, 1.0, (N_STEPS, 2))
    env.np_random = _ScriptedRandom(dispersions.reshape(-1).tolist())

    world = lunar.LUNAR_LANDER
    state = _copy_state(env, world.reset(jax.random.PRNGKey(0), params), params)

    np.testing.assert_allclose(np.asarray(_our_bodies(state, params)), _gym_bodies(env), atol=1e-5)
    worst = 0.0
    for t in range(N_STEPS):
        obs, _, terminated, _, _ = env.step(actions[t])
        # the comparison is only about free flight: make sure gymnasium stayed in the air
        assert not terminated and obs[6] == 0.0 and obs[7] == 0.0, f"left free flight at {t}"
        state = step(
            state, jnp.asarray(actions[t]), jnp.asarray(dispersions[t], jnp.float32), params
        )
        ref = _gym_bodies(env)
        ours = np.asarray(_our_bodies(state, params))
        err = np.abs(ours - ref)
        worst = max(worst, float(err.max()))
        np.testing.assert_allclose(ours[:6], ref[:6], atol=1e-3, err_msg=f"hull at step {t}")
        np.testing.assert_allclose(ours[6:], ref[6:], atol=1e-3, err_msg=f"legs at step {t}")
    assert ours[1] > 6.0 + 1.0, "the test flight should end well above the terrain"
    print(f"worst free-flight error over {N_STEPS} steps: {worst:.2e}")
    env.close()
