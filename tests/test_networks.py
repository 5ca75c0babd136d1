"""rsajax.models.networks against plain numpy forward passes and Gaussian closed forms."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.models.networks import (
    GaussianPolicy,
    TanhPolicy,
    ValueNet,
    gaussian_entropy,
    gaussian_log_prob,
    gaussian_sample,
)


def np_dense(x, p):
    return x @ np.asarray(p["kernel"]) + np.asarray(p["bias"])


def relu(x):
    return np.maximum(x, 0.0)


def random_params(module, n_in, seed=0):
    params = module.init(jax.random.key(seed), jnp.zeros((1, n_in), jnp.float32))
    # Non-zero biases too, so that a bias bug cannot hide behind the zero init.
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda a: jnp.asarray(rng.standard_normal(a.shape) * 0.5, jnp.float32), params
    )


def test_gaussian_policy_names_shapes_and_forward():
    module = GaussianPolicy(3, hidden=(16, 8))
    params = random_params(module, 5)
    shapes = jax.tree.map(np.shape, params)["params"]
    assert shapes == {
        "fc1": {"kernel": (5, 16), "bias": (16,)},
        "fc2": {"kernel": (16, 8), "bias": (8,)},
        "fc_mean": {"kernel": (8, 3), "bias": (3,)},
        "fc_logstd": {"kernel": (8, 3), "bias": (3,)},
    }
    x = np.random.default_rng(1).standard_normal((7, 4, 5)).astype(np.float32) * 3
    mean, log_std = module.apply(params, x)
    p = params["params"]
    h = relu(np_dense(relu(np_dense(x, p["fc1"])), p["fc2"]))
    assert mean.shape == (7, 4, 3) and log_std.shape == (7, 4, 3)
    np.testing.assert_allclose(mean, np_dense(h, p["fc_mean"]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        log_std, np.clip(np_dense(h, p["fc_logstd"]), -20, 2), rtol=1e-5, atol=1e-5
    )


def test_log_std_is_clamped():
    module = GaussianPolicy(2, hidden=(4, 4))
    params = random_params(module, 3)
    params["params"]["fc_logstd"]["kernel"] = jnp.zeros((4, 2))
    params["params"]["fc_logstd"]["bias"] = jnp.array([50.0, -50.0])
    _, log_std = module.apply(params, jnp.ones((2, 3)))
    np.testing.assert_array_equal(log_std, [[2.0, -20.0], [2.0, -20.0]])


def test_zero_head_starts_at_zero_mean_unit_std():
    module = GaussianPolicy(4, zero_head=True)
    params = module.init(jax.random.key(0), jnp.zeros((1, 19)))
    x = jax.random.normal(jax.random.key(1), (10, 19)) * 5
    mean, log_std = module.apply(params, x)
    np.testing.assert_array_equal(mean, 0.0)
    np.testing.assert_array_equal(log_std, 0.0)
    # The trunk is not zero (it must be able to learn).
    assert float(jnp.abs(params["params"]["fc1"]["kernel"]).max()) > 0


def test_default_init_matches_torch_linear_bounds():
    params = GaussianPolicy(2).init(jax.random.key(0), jnp.zeros((1, 64)))["params"]
    k = np.asarray(params["fc1"]["kernel"])
    bound = 1 / math.sqrt(64)
    assert np.abs(k).max() <= bound and np.abs(k).max() > 0.9 * bound
    assert np.std(k) == pytest.approx(bound / math.sqrt(3), rel=0.05)
    np.testing.assert_array_equal(params["fc1"]["bias"], 0.0)


def test_value_net_and_tanh_policy_forward():
    value = ValueNet(hidden=(6, 5))
    vp = random_params(value, 4)
    assert set(vp["params"]) == {"vf_fc1", "vf_fc2", "vf_out"}
    x = np.random.default_rng(2).standard_normal((9, 4)).astype(np.float32)
    q = vp["params"]
    ref = np_dense(relu(np_dense(relu(np_dense(x, q["vf_fc1"])), q["vf_fc2"])), q["vf_out"])[:, 0]
    out = value.apply(vp, x)
    assert out.shape == (9,)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)

    td3 = TanhPolicy(2, hidden=(7, 3))
    tp = random_params(td3, 4)
    assert set(tp["params"]) == {"fc1", "fc2", "linear"}
    q = tp["params"]
    ref = np.tanh(np_dense(relu(np_dense(relu(np_dense(x, q["fc1"])), q["fc2"])), q["linear"]))
    np.testing.assert_allclose(td3.apply(tp, x), ref, rtol=1e-5, atol=1e-6)


def test_gaussian_log_prob_and_entropy_closed_form():
    rng = np.random.default_rng(3)
    x, mean = rng.standard_normal((2, 5, 3))
    log_std = rng.uniform(-2, 1, (5, 3))
    std = np.exp(log_std)
    ref = np.sum(-0.5 * ((x - mean) / std) ** 2 - np.log(std * math.sqrt(2 * math.pi)), axis=-1)
    np.testing.assert_allclose(gaussian_log_prob(x, mean, log_std), ref, rtol=1e-5)
    ref_h = np.sum(0.5 * np.log(2 * math.pi * math.e * std**2), axis=-1)
    np.testing.assert_allclose(gaussian_entropy(log_std), ref_h, rtol=1e-5)


def test_gaussian_sample_moments():
    n = 200_000
    mean = jnp.broadcast_to(jnp.array([0.5, -2.0]), (n, 2))
    log_std = jnp.broadcast_to(jnp.log(jnp.array([0.1, 3.0])), (n, 2))
    s = np.asarray(gaussian_sample(jax.random.key(0), mean, log_std))
    # Within 5 standard errors of the sample mean and of the sample std.
    sd = np.array([0.1, 3.0])
    assert np.all(np.abs(s.mean(0) - [0.5, -2.0]) < 5 * sd / math.sqrt(n))
    assert np.all(np.abs(s.std(0) - sd) < 5 * sd / math.sqrt(2 * n))
