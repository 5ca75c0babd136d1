"""evaluate_many: many (pilot, copilot) pairs in one vmapped program, each pair as
`evaluate` flies it alone (on the zero-cost affine world, so it compiles in seconds)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import make
from rsajax.evaluation import rollout
from rsajax.models import copilot as cp
from rsajax.pilots import factory as pilot_factory
from rsajax.pilots import surrogates as pilots


def _constant_residual_copilot(key, residual, full_obs):
    """An affine copilot whose residual is `residual` whatever it sees (zero log-std head
    replaced by -20, so its draws are the mean to float32 precision)."""
    c = cp.init_copilot(key, "affine", 7, 2, (16, 16), full_obs=full_obs)
    params = jax.tree.map(lambda x: x, c.policy)
    layers = dict(params["params"])
    layers["fc_mean"] = {**layers["fc_mean"], "bias": jnp.asarray(residual, jnp.float32)}
    layers["fc_logstd"] = {**layers["fc_logstd"], "bias": jnp.full((2,), -20.0, jnp.float32)}
    return c.replace(policy={"params": layers})


@pytest.fixture(scope="module")
def setup():
    world, params = make("affine")
    base = pilot_factory.affine_expert(params)
    flyers = [base, pilots.noisy(base, p_noise=0.5)]
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    copilots = [
        _constant_residual_copilot(keys[0], (0.3, -0.4), full_obs=False),  # goal-free file
        _constant_residual_copilot(keys[1], (-0.6, 0.8), full_obs=True),  # goal-seeing file
        None,  # the pilot alone
    ]
    return world, params, flyers, copilots


def test_each_pair_is_flown_as_evaluate_flies_it_alone(setup):
    world, params, flyers, copilots = setup
    pairs = [(0, 0), (1, 0), (1, 1), (0, 2), (1, 2)]
    keys = [jax.random.PRNGKey(10 + i) for i in range(len(pairs))]
    results = rollout.evaluate_many(world, params, flyers, copilots, pairs, 16, keys, max_steps=60)
    assert len(results) == len(pairs)
    for (p, c), key, got in zip(pairs, keys, results, strict=True):
        copilot = None if copilots[c] is None else rollout.Copilot(copilots[c], cp.copilot_act)
        want = rollout.evaluate(world, params, flyers[p], copilot, 16, key, max_steps=60)
        np.testing.assert_array_equal(got.length, want.length)
        np.testing.assert_array_equal(got.crash, want.crash)
        np.testing.assert_array_equal(got.timeout, want.timeout)
        np.testing.assert_allclose(got.goal_return, want.goal_return, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(got.residual_norm, want.residual_norm, rtol=1e-5, atol=1e-6)
    # the pairs really differ: the residual is each copilot's own constant, 0 without one
    np.testing.assert_allclose(results[0].residual_norm, 0.5, rtol=1e-4)
    np.testing.assert_allclose(results[2].residual_norm, 1.0, rtol=1e-4)
    np.testing.assert_array_equal(results[3].residual_norm, 0.0)
    # the noisy pilot and the expert give different episodes from the same copilot
    assert not np.array_equal(results[0].goal_return, results[1].goal_return)


def test_bad_input_is_refused_before_compiling(setup):
    world, params, flyers, copilots = setup
    key = jax.random.PRNGKey(0)
    with pytest.raises(rollout.EvaluationError, match="no pairs"):
        rollout.evaluate_many(world, params, flyers, copilots, [], 4, [])
    with pytest.raises(rollout.EvaluationError, match="2 keys for 1 pairs"):
        rollout.evaluate_many(world, params, flyers, copilots, [(0, 0)], 4, [key, key])
    with pytest.raises(rollout.EvaluationError, match="out of range"):
        rollout.evaluate_many(world, params, flyers, copilots, [(2, 0)], 4, [key])
    other = cp.init_copilot(key, "affine", 7, 2, (8, 8))
    with pytest.raises(rollout.EvaluationError, match="different families or sizes"):
        rollout.evaluate_many(world, params, flyers, [copilots[0], other], [(0, 1)], 4, [key])
