"""Data-parallel training over several devices (config `n_devices`, sharding.env_mesh).

XLA's host platform only splits into several CPU devices when
`--xla_force_host_platform_device_count` is set before jax is imported, so the
two-device run happens in a subprocess; it trains the tiny affine setup once on one
device and once over both, and reports metrics, final params and shardings as JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_affine import TINY_AFFINE

from rsajax import config as C
from rsajax.training import crppo
from rsajax.training import spec as train_spec

# 14 updates: 2 of value-only warm-up, then policy updates with lambda frozen, from
# update 4 (192 env steps) lambda updates too, and in update 13 the episodes reach the
# affine world's 200-step limit (auto-resets, truncation bootstrap): every branch runs
OVERRIDES = TINY_AFFINE + ["total_steps=896"]

CHILD = r"""
import json, sys
import jax
import jax.numpy as jnp
import numpy as np
from rsajax import config as C
from rsajax.training import crppo
from rsajax.training import spec as train_spec

overrides = json.loads(sys.argv[1])
assert jax.device_count() == 2, jax.devices()


def train(n_devices):
    trainer = crppo.make_trainer(C.load(None, overrides + [f"n_devices={n_devices}"]))
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, metrics = trainer.run_chunk(ts, trainer.n_updates)
    return trainer, ts, metrics


def params(ts):
    tree = {"policy": ts.copilot.policy, "value": ts.copilot.value, "lambda": ts.lambda_param}
    return [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(tree)]


_, one, metrics_one = train(1)
trainer, two, metrics_two = train(0)  # 0: every device, here both
obs = two.env_state.obs
compiled = jax.jit(trainer.run_updates, static_argnums=1).lower(two, 1).compile().as_text()
# a checkpoint restore hands back host arrays: the sharded trainer must take them
host = jax.tree.map(jnp.asarray, jax.device_get(two))
resumed, _ = trainer.run_chunk(host, 1)
errors = {}
for extra in (["n_devices=4"],):
    try:
        crppo.make_trainer(C.load(None, overrides + extra))
    except C.ConfigError as err:
        errors[extra[0]] = str(err)
print(json.dumps({
    "metrics_one": {k: np.asarray(v).tolist() for k, v in metrics_one.items()},
    "metrics_two": {k: np.asarray(v).tolist() for k, v in metrics_two.items()},
    "params_one": params(one),
    "params_two": params(two),
    "obs_devices_one": len(one.env_state.obs.sharding.device_set),
    "obs_devices_two": len(obs.sharding.device_set),
    "obs_replicated": obs.sharding.is_fully_replicated,
    "obs_shard_shape": list(obs.sharding.shard_shape(obs.shape)),
    "obs_shape": list(obs.shape),
    "pilot_action_replicated": two.pilot_action.sharding.is_fully_replicated,
    "params_replicated": all(
        x.sharding.is_fully_replicated for x in jax.tree.leaves(two.copilot)
    ),
    "all_reduce_in_program": "all-reduce" in compiled,
    "resumed_obs_devices": len(resumed.env_state.obs.sharding.device_set),
    "errors": errors,
}))
"""


@pytest.fixture(scope="module")
def two_devices() -> dict:
    return _run_child(OVERRIDES)


def _run_child(overrides) -> dict:
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"),
    )
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    done = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(overrides)],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_envs_are_split_and_params_replicated(two_devices):
    r = two_devices
    assert r["obs_devices_one"] == 1
    assert r["obs_devices_two"] == 2 and not r["obs_replicated"]
    n_envs, obs_size = r["obs_shape"]
    assert r["obs_shard_shape"] == [n_envs // 2, obs_size]  # each device holds half the envs
    assert not r["pilot_action_replicated"]
    assert r["params_replicated"]
    assert r["all_reduce_in_program"]  # the devices combine their parts of the means
    assert r["resumed_obs_devices"] == 2


# Two devices compute the same transitions and minibatches as one; what changes is the
# order of float32 additions in every sum over envs or over a minibatch (each device
# sums its half, then the halves are added: an all-reduce). One reordering moves a sum
# by a few ulps (float32 eps = 1.2e-7 relative); the differences then pass through
# 14 updates x 2 epochs x 2 Adam steps. Measured on this machine's CPU (2026-12-13): at
# most 2.4e-7 absolute in any metric (entropy, of magnitude 2.8; metrics near zero such
# as the surrogate loss differ by 1.5e-7 absolute, i.e. relatively by 100 %, hence an
# absolute tolerance too) and 6.0e-8 absolute in any param (1166 of 2854 params differ
# at all). The tolerances leave a factor 4 (metrics) and 16 (params) above that; a real
# error in the split (a device skipping its envs, gradients not all-reduced) moves the
# params by a learning-rate step, ~1e-3.
RTOL, ATOL = 1e-6, 1e-6


def test_two_devices_train_as_one(two_devices):
    one, two = two_devices["metrics_one"], two_devices["metrics_two"]
    assert set(one) == set(train_spec.METRIC_NAMES) == set(two)
    for name in train_spec.METRIC_NAMES:
        np.testing.assert_allclose(two[name], one[name], rtol=RTOL, atol=ATOL, err_msg=name)
    # counts are sums of 0/1 flags: exact in any order
    for name in ("update", "env_steps", "episodes", "warmup", "lambda_frozen"):
        assert two[name] == one[name], name
    assert one["warmup"][:2] == [1.0, 1.0] and one["warmup"][2] == 0.0
    assert one["lambda_frozen"][-1] == 0.0  # the multiplier trained too
    assert sum(one["episodes"]) > 0  # episodes ended: auto-resets ran on split envs
    p_one, p_two = two_devices["params_one"], two_devices["params_two"]
    assert len(p_one) == len(p_two)
    for a, b in zip(p_one, p_two, strict=True):
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL)
    moved = max(np.max(np.abs(np.asarray(a))) for a in p_one)
    assert moved > 0  # the params are not all zero: the comparison compares something


@pytest.mark.slow  # its own subprocess and compiles (~1 min)
def test_two_devices_train_as_one_with_a_reset_pool():
    """env.reset_pool over split envs: the pool's entries are handed out in global env
    order across the devices, so two devices still train as one."""
    r = _run_child(OVERRIDES + ["env.reset_pool=8", "env.stagger_start=true"])
    one, two = r["metrics_one"], r["metrics_two"]
    assert sum(one["episodes"]) > 0  # episodes ended and took pool entries
    for name in train_spec.METRIC_NAMES:
        np.testing.assert_allclose(two[name], one[name], rtol=RTOL, atol=ATOL, err_msg=name)
    for a, b in zip(r["params_one"], r["params_two"], strict=True):
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL)


def test_more_devices_than_exist_is_a_named_error(two_devices):
    assert "n_devices: 4 requested, 2 available" in two_devices["errors"]["n_devices=4"]
    with pytest.raises(C.ConfigError, match=r"n_devices: \d+ requested"):
        crppo.make_trainer(C.load(None, OVERRIDES + [f"n_devices={jax.device_count() + 1}"]))


@pytest.mark.parametrize(
    "extra, key",
    [
        (["env.n_envs=3", "ppo.minibatch_size=16"], "env.n_envs: 3 does not split evenly"),
        (["ppo.minibatch_size=1"], "ppo.minibatch_size: 1 does not split evenly"),
    ],
)
def test_uneven_split_is_a_config_error(extra, key):
    with pytest.raises(C.ConfigError, match=key):
        C.load(None, OVERRIDES + ["n_devices=2"] + extra)


def test_negative_n_devices_is_a_config_error():
    with pytest.raises(C.ConfigError, match="n_devices: must be >= 0"):
        C.load(None, OVERRIDES + ["n_devices=-1"])
