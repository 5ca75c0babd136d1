"""Surrogate pilots (rsajax.pilots.surrogates): exact behaviour, rates within binomial tolerances,
and the released experts against plain numpy forward passes.

Rates are checked to 5 binomial standard errors, so a correct pilot fails with probability
below 1e-6 per check and a wrong probability (e.g. 0.7 instead of 0.8) fails surely.
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.models.networks import TanhPolicy
from rsajax.pilots import surrogates as pilots

SHARED = Path(__file__).parents[2] / "shared"
RELEASE = SHARED / "rsa_release"
needs_release = pytest.mark.skipif(
    not RELEASE.is_dir(), reason=f"release models not found at {RELEASE} (../shared absent)"
)


def within_binomial(k, n, p, z=5.0):
    se = math.sqrt(p * (1 - p) / n)
    return abs(k / n - p) <= z * se + 1e-12


def td3_params(seed=0, n_in=9, hidden=(16, 16)):
    module = TanhPolicy(2, hidden=hidden)
    return module.init(jax.random.key(seed), jnp.zeros((1, n_in)))


def constant_gaussian(means, log_std=-20.0, n_in=9, hidden=(4, 4)):
    """GaussianPolicy params whose output is `means` whatever the input (zero kernels)."""
    means = np.asarray(means, np.float32)
    a = means.shape[-1]
    zeros = np.zeros
    return {
        "params": {
            "fc1": {
                "kernel": zeros((n_in, hidden[0]), np.float32),
                "bias": zeros(hidden[0], np.float32),
            },
            "fc2": {"kernel": zeros(hidden, np.float32), "bias": zeros(hidden[1], np.float32)},
            "fc_mean": {"kernel": zeros((hidden[1], a), np.float32), "bias": means},
            "fc_logstd": {
                "kernel": zeros((hidden[1], a), np.float32),
                "bias": np.full(a, log_std, np.float32),
            },
        }
    }


def random_obs(key, n, size=31):
    return jax.random.normal(key, (n, size)) * 2.0


def rollout(pilot, n_envs, n_steps, obs_size=31, seed=0):
    """Run `pilot` for n_steps inside a jitted scan on fresh random observations;
    returns (actions [T, n, A], the base expert's own actions [T, n, A], states)."""

    @jax.jit
    def run(params, key):
        key_init, key_run = jax.random.split(key)
        state = pilot.init(key_init, n_envs)

        def step(state, key):
            key_obs, key_act = jax.random.split(key)
            obs = random_obs(key_obs, n_envs, obs_size)
            action, state = pilot.act(params, state, obs, key_act)
            return state, (action, obs, state)

        _, out = jax.lax.scan(step, state, jax.random.split(key_run, n_steps))
        return out

    return run(pilot.params, jax.random.key(seed))


# ----------------------------------------------------------------------------------------
# Normalisation constants


# The spec's normalisation constants as spec-lunar.md and spec-drone.md print them: the
# reference the world modules' OBS_MEAN/OBS_STD and the pilots' normalisation must equal.
SPEC_OBS_STATS = {
    "lunar": (
        [0.0024, 0.7034, 0.0347, -0.2975, -0.0375, -0.0126, 0.0528, 0.0550, -0.0248, -1.0000]
        + [-0.0947, -0.7991, -0.0927, -0.6008, -0.0884, -0.3996, -0.0877, -0.1998, -0.0865]
        + [0.0000, -0.0876, 0.1998, -0.0892, 0.3996, -0.0901, 0.6008, -0.0882, 0.7991]
        + [-0.0827, 1.0000, -0.0851],
        [0.3812, 0.4952, 0.6652, 0.3537, 0.5616, 0.4115, 0.2236, 0.2279, 0.5270, 0.0000]
        + [0.1382, 0.0000, 0.1300, 0.0000, 0.1248, 0.0000, 0.1140, 0.0000, 0.1124, 0.0000]
        + [0.1058, 0.0000, 0.1059, 0.0000, 0.1081, 0.0000, 0.1262, 0.0000, 0.1441, 0.0000]
        + [0.1496],
    ),
    "drone": (
        [0.0043, -0.0065, 0.0965, 0.7479, -0.0983, -2.4260, -0.0219, -0.0484, 0.3360]
        + [-0.0124, -0.0320, 0.0437, 0.0000, 0.0000, 0.0570],
        [0.2092, 0.2249, 0.0903, 4.4870, 4.4999, 4.6344, 0.4893, 0.2624, 2.6024, 0.2528]
        + [0.2541, 0.5348, 0.3333, 0.3333, 0.0455],
    ),
}


@pytest.mark.parametrize("world", ["lunar", "drone"])
def test_spec_table_equals_world_module_constants(world):
    module = importlib.import_module(f"rsajax.envs.{world}")
    mean, std = SPEC_OBS_STATS[world]
    np.testing.assert_allclose(module.OBS_MEAN, mean, atol=1e-6)
    np.testing.assert_allclose(module.OBS_STD, std, atol=1e-6)
    got_mean, got_scale = pilots.obs_normalisation(world)
    np.testing.assert_allclose(got_mean, mean, atol=1e-6)
    np.testing.assert_allclose(got_scale, np.maximum(std, 0.01), atol=1e-6)


@needs_release
@pytest.mark.parametrize(
    ("world", "file"),
    [
        ("lunar", "lunar_lander_agent/ckpts/001000000.pt"),
        ("lunar", "pretrained_lunar/ckpts/100007936.pt"),
        ("drone", "drone_reacher_agent/ckpts/010485760.pt"),
        ("drone", "pretrained_drone/ckpts/100007936.pt"),
        ("drone", "behavioral_cloning_agents_drone/bc0/ckpts/002728350.pt"),
    ],
)
def test_release_stores_the_spec_normalisation(world, file):
    # The RL checkpoints keep the normalising wrapper's fixed mean/std (std already floored
    # at 0.01); they must be the spec's to its 4 decimals.
    from rsajax.io.release import obs_stats_of_checkpoint
    from rsajax.io.torch_pickle import read_checkpoint

    mean, std = obs_stats_of_checkpoint(read_checkpoint(RELEASE / file))
    ref_mean, ref_scale = pilots.obs_normalisation(world)
    n = mean.shape[0]
    np.testing.assert_allclose(mean, ref_mean[:n], atol=5e-5 + 1e-6)
    np.testing.assert_allclose(np.maximum(std, 0.01), ref_scale[:n], atol=5e-5 + 1e-6)


# ----------------------------------------------------------------------------------------
# Experts


def np_normalised(obs, world, n_read):
    mean, scale = SPEC_OBS_STATS[world]
    mean = np.asarray(mean, np.float32)[:n_read]
    scale = np.maximum(np.asarray(scale, np.float32), 0.01)[:n_read]
    return (np.asarray(obs)[:, :n_read] - mean) / scale


def np_mlp(x, p, names):
    h = np.maximum(x @ np.asarray(p[names[0]]["kernel"]) + np.asarray(p[names[0]]["bias"]), 0)
    h = np.maximum(h @ np.asarray(p[names[1]]["kernel"]) + np.asarray(p[names[1]]["bias"]), 0)
    return h


def test_tanh_expert_normalises_slices_and_is_deterministic():
    params = td3_params()
    pilot = pilots.expert("lunar", params)
    obs = random_obs(jax.random.key(1), 32)
    a1, _ = pilot.act(pilot.params, pilot.init(jax.random.key(0), 32), obs, jax.random.key(2))
    a2, _ = pilot.act(pilot.params, pilot.init(jax.random.key(0), 32), obs, jax.random.key(3))
    np.testing.assert_array_equal(a1, a2)
    p = params["params"]
    h = np_mlp(np_normalised(obs, "lunar", 9), p, ("fc1", "fc2"))
    ref = np.tanh(h @ np.asarray(p["linear"]["kernel"]) + np.asarray(p["linear"]["bias"]))
    np.testing.assert_allclose(a1, ref, atol=1e-5)
    # Values past the 9th do not matter.
    obs2 = obs.at[:, 9:].set(123.0)
    a3, _ = pilot.act(pilot.params, pilot.init(jax.random.key(0), 32), obs2, jax.random.key(2))
    np.testing.assert_allclose(a3, a1, atol=1e-6)


@pytest.mark.slow
def test_gaussian_pilot_samples_a_clipped_normal():
    # Constant mean/std: P(a <= t) = Phi((t - mu) / sigma) for t inside (-1, 1), and the
    # mass beyond the bounds sits exactly at -1 and 1.
    mu, sigma = np.array([0.3, -0.8, 0.0, 0.9]), np.array([0.5, 0.2, 1.5, 0.05])
    pilot = pilots.gaussian_pilot(constant_gaussian(mu, 0.0, n_in=15), "drone")
    pilot.params["net"]["params"]["fc_logstd"]["bias"] = jnp.asarray(np.log(sigma), jnp.float32)
    n = 40_000
    a, _ = jax.jit(pilot.act)(
        pilot.params,
        pilot.init(jax.random.key(0), n),
        random_obs(jax.random.key(1), n, 15),
        jax.random.key(2),
    )
    a = np.asarray(a)
    assert a.min() >= -1 and a.max() <= 1
    for j in range(4):
        for t in (-0.5, 0.0, 0.5, 0.95):
            p = 0.5 * (1 + math.erf((t - mu[j]) / (sigma[j] * math.sqrt(2))))
            p = min(max(p, 1e-9), 1 - 1e-9)
            assert within_binomial(int((a[:, j] <= t).sum()), n, p), (j, t)
        p_top = 0.5 * (1 - math.erf((1 - mu[j]) / (sigma[j] * math.sqrt(2))))
        assert within_binomial(int((a[:, j] == 1.0).sum()), n, max(p_top, 1e-9))
    det = pilots.gaussian_pilot(pilot.params["net"], "drone", deterministic=True)
    a_det, _ = det.act(
        det.params,
        det.init(jax.random.key(0), 3),
        random_obs(jax.random.key(1), 3, 15),
        jax.random.key(5),
    )
    np.testing.assert_allclose(a_det, np.broadcast_to(mu, (3, 4)), atol=1e-6)


def test_bad_inputs_are_rejected():
    pilot = pilots.expert("lunar", td3_params())
    with pytest.raises(ValueError, match=r"obs must be \[n_envs, 31\]"):
        pilot.act(
            pilot.params, pilot.init(jax.random.key(0), 2), jnp.zeros((2, 15)), jax.random.key(0)
        )
    with pytest.raises(ValueError, match="p_repeat must be a probability"):
        pilots.laggy(pilot, p_repeat=1.5)
    with pytest.raises(ValueError, match="p_noise must be a probability"):
        pilots.noisy(pilot, p_noise=float("nan"))
    with pytest.raises(ValueError, match="network reads 15 values, lunar pilots read 9"):
        pilots.expert("lunar", td3_params(n_in=15))
    with pytest.raises(ValueError, match="unknown world"):
        pilots.expert("mars", td3_params())
    bare = pilots.Pilot(pilot.params, pilot.init, pilot.act, "bare")
    with pytest.raises(ValueError, match="give action_size"):
        pilots.laggy(bare)
    assert pilots.laggy(bare, action_size=2).action_size == 2


# ----------------------------------------------------------------------------------------
# Laggy and noisy


def test_laggy_repeats_exactly_and_at_the_right_rate():
    base = pilots.expert("lunar", td3_params())
    pilot = pilots.laggy(base, p_repeat=0.8)
    n_envs, n_steps = 500, 40
    actions, obs, states = rollout(pilot, n_envs, n_steps)
    expert_actions = jax.vmap(lambda o: base.act(base.params, None, o, jax.random.key(0))[0])(obs)
    actions, expert_actions = np.asarray(actions), np.asarray(expert_actions)
    # First action of the episode is the expert's.
    np.testing.assert_allclose(actions[0], expert_actions[0], atol=1e-5)
    # Every later action is either exactly the previous action or exactly the expert's.
    same_prev = np.all(actions[1:] == actions[:-1], axis=-1)
    is_expert = np.all(np.abs(actions[1:] - expert_actions[1:]) < 1e-5, axis=-1)
    assert np.all(same_prev | is_expert)
    # Fresh random observations make the expert's action differ from the previous one, so a
    # repeat is exactly "same as previous and not the expert's".
    repeats = same_prev & ~is_expert
    ambiguous = same_prev & is_expert
    assert ambiguous.sum() == 0
    k, n = int(repeats.sum()), repeats.size
    assert within_binomial(k, n, 0.8), k / n


@pytest.mark.slow
def test_laggy_probability_is_a_parameter():
    base = pilots.expert("lunar", td3_params())
    pilot = pilots.laggy(base, p_repeat=0.8)
    params = dict(pilot.params, p_repeat=jnp.float32(0.3))
    swapped = pilot._replace(params=params)
    actions, _, _ = rollout(swapped, 400, 30)
    actions = np.asarray(actions)
    same = np.all(actions[1:] == actions[:-1], axis=-1)
    assert within_binomial(int(same.sum()), same.size, 0.3)


def test_laggy_reset_done_takes_the_expert_action_again():
    base = pilots.expert("lunar", td3_params())
    pilot = pilots.laggy(base, p_repeat=1.0)
    n = 6
    state = pilot.init(jax.random.key(0), n)
    obs1, obs2 = random_obs(jax.random.key(1), n), random_obs(jax.random.key(2), n)
    a1, state = pilot.act(pilot.params, state, obs1, jax.random.key(3))
    a2, state = pilot.act(pilot.params, state, obs2, jax.random.key(4))
    np.testing.assert_array_equal(a2, a1)  # p_repeat = 1 repeats forever
    done = jnp.array([1, 0, 0, 1, 0, 0], jnp.float32)
    state = pilots.reset_done(pilot, state, done, jax.random.key(5))
    a3, _ = pilot.act(pilot.params, state, obs2, jax.random.key(6))
    expert2, _ = base.act(base.params, None, obs2, jax.random.key(0))
    d = np.asarray(done, bool)
    np.testing.assert_allclose(np.asarray(a3)[d], np.asarray(expert2)[d], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a3)[~d], np.asarray(a1)[~d])


@pytest.mark.slow
def test_noisy_rate_and_uniform_noise():
    base = pilots.expert("lunar", td3_params())
    pilot = pilots.noisy(base, p_noise=0.5)
    actions, obs, _ = rollout(pilot, 2000, 10)
    expert_actions = jax.vmap(lambda o: base.act(base.params, None, o, jax.random.key(0))[0])(obs)
    actions, expert_actions = (
        np.asarray(actions).reshape(-1, 2),
        np.asarray(expert_actions).reshape(-1, 2),
    )
    # (jit and eager evaluation of the expert may differ in the last bits)
    noisy_rows = np.any(np.abs(actions - expert_actions) > 1e-5, axis=-1)
    assert within_binomial(int(noisy_rows.sum()), noisy_rows.size, 0.5)
    noise = actions[noisy_rows]
    assert noise.min() >= -1 and noise.max() <= 1
    # Uniform on [-1, 1]: mean 0 (sd 1/sqrt(3n)), and a quarter of the mass per quarter.
    m = noise.shape[0]
    assert np.all(np.abs(noise.mean(0)) < 5 / math.sqrt(3 * m))
    for j in range(2):
        assert within_binomial(int((noise[:, j] < -0.5).sum()), m, 0.25)
        assert within_binomial(int((noise[:, j] > 0.5).sum()), m, 0.25)
    # The two noise coordinates are independent draws.
    assert abs(np.corrcoef(noise.T)[0, 1]) < 5 / math.sqrt(m)


# ----------------------------------------------------------------------------------------
# Imitation


def distinct_models(k, world="lunar"):
    """K constant deterministic BC models; model i outputs (i / K - 0.5) on every axis, so
    the model an env flies can be read off its action."""
    n_in, a = (9, 2) if world == "lunar" else (15, 4)
    trees = [constant_gaussian(np.full(a, i / k - 0.5), n_in=n_in) for i in range(k)]
    return pilots.stack_params(trees)


def model_of(actions, k):
    return np.rint((np.asarray(actions)[..., 0] + 0.5) * k).astype(int)


@pytest.mark.slow
def test_imitation_init_is_uniform_and_switches_at_the_right_rate():
    k, p = 4, 0.02
    pilot = pilots.imitation(distinct_models(k), p_switch=p)
    n_envs, n_steps = 1000, 50
    actions, _, states = rollout(pilot, n_envs, n_steps)
    models = model_of(actions, k)
    np.testing.assert_array_equal(models, np.asarray(states["model"]))
    counts = np.bincount(models[0], minlength=k)
    for c in counts:
        assert within_binomial(int(c), n_envs, 1 / k)
    # An env's model changes when it switches (prob p) to a different one (prob (k-1)/k).
    changed = models[1:] != models[:-1]
    assert within_binomial(int(changed.sum()), changed.size, p * (k - 1) / k)


@pytest.mark.slow
def test_imitation_switch_draws_uniformly_including_the_same_model():
    k = 3
    pilot = pilots.imitation(distinct_models(k), p_switch=1.0)
    actions, _, _ = rollout(pilot, 2000, 6)
    models = model_of(actions, k)
    prev, new = models[:-1].ravel(), models[1:].ravel()
    n = prev.size
    assert within_binomial(int((prev == new).sum()), n, 1 / k)
    for i in range(k):
        mask = prev == i
        for j in range(k):
            assert within_binomial(int((new[mask] == j).sum()), int(mask.sum()), 1 / k)


@pytest.mark.slow
def test_imitation_default_switch_probability():
    k = 5
    pilot = pilots.imitation(distinct_models(k))
    assert float(pilot.params["p_switch"]) == pytest.approx(0.001)
    actions, _, _ = rollout(pilot, 4000, 25)
    models = model_of(actions, k)
    changed = models[1:] != models[:-1]
    assert within_binomial(int(changed.sum()), changed.size, 0.001 * (k - 1) / k)


@pytest.mark.slow
def test_imitation_samples_from_the_current_model():
    # Two models with different means and stds; an env's actions follow its own model.
    trees = [
        constant_gaussian([0.4, -0.4], np.log(0.1)),
        constant_gaussian([-0.3, 0.2], np.log(0.05)),
    ]
    pilot = pilots.imitation(pilots.stack_params(trees), p_switch=0.0)
    n = 20_000
    state = pilot.init(jax.random.key(0), n)
    a, state2 = jax.jit(pilot.act)(
        pilot.params, state, random_obs(jax.random.key(1), n), jax.random.key(2)
    )
    a, model = np.asarray(a), np.asarray(state["model"])
    np.testing.assert_array_equal(model, np.asarray(state2["model"]))
    for i, (mu, sd) in enumerate([([0.4, -0.4], 0.1), ([-0.3, 0.2], 0.05)]):
        ai = a[model == i]
        assert np.all(np.abs(ai.mean(0) - mu) < 5 * sd / math.sqrt(len(ai)))
        assert np.all(np.abs(ai.std(0) - sd) < 5 * sd / math.sqrt(2 * len(ai)))


def test_imitation_reset_done_redraws_only_finished_envs():
    pilot = pilots.imitation(distinct_models(50), p_switch=0.0)
    state = pilot.init(jax.random.key(0), 200)
    done = jnp.arange(200) % 2 == 0
    new = pilots.reset_done(pilot, state, done, jax.random.key(1))
    old_m, new_m = np.asarray(state["model"]), np.asarray(new["model"])
    np.testing.assert_array_equal(new_m[1::2], old_m[1::2])
    assert (new_m[::2] != old_m[::2]).mean() > 0.9  # 49/50 expected to differ


def test_imitation_rejects_mixed_or_unstacked_models():
    with pytest.raises(ValueError, match="stacked on a leading model axis"):
        pilots.imitation(constant_gaussian([0.0, 0.0]))
    with pytest.raises(ValueError, match="model 1 has shapes"):
        pilots.stack_params([constant_gaussian([0.0, 0.0]), constant_gaussian([0.0, 0.0], n_in=15)])


@pytest.mark.slow
def test_pilots_vmap_over_probabilities():
    # The probabilities are params, so a sweep is one vmapped call.
    base = pilots.expert("lunar", td3_params())
    pilot = pilots.noisy(base, p_noise=0.5)
    probs = jnp.array([0.0, 0.25, 1.0])
    params = jax.vmap(lambda p: dict(pilot.params, p_noise=p))(probs)
    obs = random_obs(jax.random.key(0), 4000)
    state = pilot.init(jax.random.key(0), 4000)
    a = jax.vmap(lambda prm: pilot.act(prm, state, obs, jax.random.key(1))[0])(params)
    expert_a, _ = base.act(base.params, None, obs, jax.random.key(0))
    rates = np.asarray(jnp.any(jnp.abs(a - expert_a[None]) > 1e-5, axis=-1).mean(-1))
    assert rates[0] == 0.0 and rates[2] == 1.0
    assert within_binomial(int(rates[1] * 4000), 4000, 0.25)


# ----------------------------------------------------------------------------------------
# Released experts


@needs_release
def test_release_lunar_expert_equals_numpy_forward():
    from rsajax.io.torch_pickle import read_checkpoint

    path = RELEASE / "lunar_lander_agent/ckpts/001000000.pt"
    pilot = pilots.release_lunar_expert(path)
    raw = read_checkpoint(path)["pi"]
    obs = random_obs(jax.random.key(7), 64) * 0.3
    a, _ = pilot.act(pilot.params, pilot.init(jax.random.key(0), 64), obs, jax.random.key(1))
    x = np_normalised(obs, "lunar", 9)
    h = np.maximum(x @ raw["base.fc1.weight"].T + raw["base.fc1.bias"], 0)
    h = np.maximum(h @ raw["base.fc2.weight"].T + raw["base.fc2.bias"], 0)
    ref = np.tanh(h @ raw["base.dist.linear.weight"].T + raw["base.dist.linear.bias"])
    np.testing.assert_allclose(a, ref, atol=1e-5)


@needs_release
def test_release_drone_expert_equals_numpy_forward():
    from rsajax.io.torch_pickle import read_checkpoint

    path = RELEASE / "drone_reacher_agent/ckpts/010485760.pt"
    pilot = pilots.release_drone_expert(path)
    raw = read_checkpoint(path)["pi"]
    obs = random_obs(jax.random.key(8), 16, 15) * 0.2
    x = np_normalised(obs, "drone", 15)
    h = np.maximum(x @ raw["base.fc1.weight"].T + raw["base.fc1.bias"], 0)
    h = np.maximum(h @ raw["base.fc2.weight"].T + raw["base.fc2.bias"], 0)
    mean = h @ raw["base.dist.fc_mean.weight"].T + raw["base.dist.fc_mean.bias"]
    log_std = np.clip(
        h @ raw["base.dist.fc_logstd.weight"].T + raw["base.dist.fc_logstd.bias"], -20, 2
    )
    # The pilot's sample with a known key equals mean + std * eps with jax's eps, not
    # clipped: the reference hands the expert's raw sample to the copilot.
    key = jax.random.key(9)
    a, _ = pilot.act(pilot.params, pilot.init(jax.random.key(0), 16), obs, key)
    eps = np.asarray(jax.random.normal(key, (16, 4)))
    np.testing.assert_allclose(a, mean + np.exp(log_std) * eps, atol=1e-4)
    assert np.any(np.abs(np.asarray(a)) > 1)


@needs_release
@pytest.mark.parametrize("world", ["lunar", "drone"])
def test_release_bc_stack_as_imitation_pilot(world):
    folder = RELEASE / f"behavioral_cloning_agents_{world}"
    stack = pilots.release_bc_stack(folder)
    k = 6 if world == "lunar" else 12
    assert stack["params"]["fc1"]["kernel"].shape[0] == k
    pilot = pilots.imitation(stack)
    obs_size = 31 if world == "lunar" else 15
    actions, _, states = rollout(pilot, 64, 5, obs_size)
    assert actions.shape == (5, 64, 2 if world == "lunar" else 4)
    assert np.all(np.abs(np.asarray(actions)) <= 1)
    assert set(np.unique(np.asarray(states["model"]))) <= set(range(k))


@needs_release
def test_release_bc_stack_of_chosen_people_holds_only_them():
    """Training on some people (pilot.bc_models) and scoring on the others: the stack
    holds exactly the chosen models, in the folder's order, and an unknown name is an
    error naming it."""
    folder = RELEASE / "behavioral_cloning_agents_lunar"
    everyone = pilots.release_bc_stack(folder)
    some = pilots.release_bc_stack(folder, names=["bc4", "bc1"])
    names = list(pilots.bc_model_files(folder))
    picked = [names.index("bc1"), names.index("bc4")]
    np.testing.assert_array_equal(
        some["params"]["fc1"]["kernel"], everyone["params"]["fc1"]["kernel"][np.array(picked)]
    )
    with pytest.raises(ValueError, match="no BC model bc9"):
        pilots.release_bc_stack(folder, names=["bc1", "bc9"])


@needs_release
def test_training_with_an_unknown_bc_model_is_a_config_error():
    from rsajax import config as config_lib
    from rsajax.training import crppo

    config = config_lib.load(
        None,
        [
            "env.name=lunar_lander_general",
            "pilot.kind=imitation",
            f"pilot.release_dir={RELEASE}",
            "pilot.bc_models=[bc0, nobody]",
        ],
    )
    assert config.pilot.bc_models == ("bc0", "nobody")
    with pytest.raises(config_lib.ConfigError, match="pilot.bc_models: .*no BC model nobody"):
        crppo.make_trainer(config)
