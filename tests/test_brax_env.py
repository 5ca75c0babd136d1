"""The worlds as Brax environments (`rsajax.envs.core.brax_env`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers.training import wrap

from rsajax.envs import core, make


def test_brax_env_runs_under_braxs_own_training_wrappers():
    """core.brax_env binds a world to its params as a brax Env: Brax's training wrappers
    (vmap, episode limit, auto-reset) step it, and its episodes end at Brax's limit."""
    world, params = make("affine")
    env = wrap(core.brax_env(world, params), episode_length=5, action_repeat=1)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    assert state.obs.shape == (3, world.observation_size)
    step = jax.jit(env.step)
    for _ in range(5):
        state = step(state, jnp.zeros((3, world.action_size)))
    # Brax's EpisodeWrapper ends every episode at its length, marked as truncation
    np.testing.assert_array_equal(np.asarray(state.done), 1.0)
    np.testing.assert_array_equal(np.asarray(state.info["truncation"]), 1.0)


def test_brax_env_without_wrappers_is_the_world():
    """Unwrapped, the adapter's states are the world's (its step count under world_steps)."""
    world, params = make("affine")
    env = core.brax_env(world, params)
    key = jax.random.PRNGKey(1)
    ours, theirs = world.reset(key, params), env.reset(key)
    for _ in range(3):
        action = jnp.asarray([0.3, -0.2])
        ours, theirs = world.step(ours, action, params), env.step(theirs, action)
    np.testing.assert_array_equal(np.asarray(ours.obs), np.asarray(theirs.obs))
    assert int(theirs.info["world_steps"]) == int(ours.info["steps"])
    assert "steps" not in theirs.info
