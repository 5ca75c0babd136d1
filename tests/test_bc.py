"""rsajax.pilots.bc: the demonstrations format, the BC trainer against a known linear-Gaussian
policy, BC models as an imitation pilot, and the synthetic demonstrators' handicaps."""

from __future__ import annotations

import math
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.io.release import load_bc_pilot
from rsajax.models.networks import GaussianPolicy, TanhPolicy
from rsajax.pilots import bc
from rsajax.pilots import surrogates as pilots


def episode(t=20, world="lunar", seed=0):
    obs_size, act_size, _ = pilots.WORLD_SIZES[world]
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((t, obs_size)).astype(np.float32)
    action = rng.uniform(-1, 1, (t, act_size)).astype(np.float32)
    return obs, action, np.array([1, 0, 0], np.uint8)


# ----------------------------------------------------------------------------------------
# Format


def test_round_trip(tmp_path):
    obs, action, flags = episode()
    path = bc.write_episode(tmp_path / "alice", 3, obs, action, flags, "lunar")
    assert path.name == "episode_00003.npz"
    ep = bc.read_episode(path)
    np.testing.assert_array_equal(ep.obs, obs)
    np.testing.assert_array_equal(ep.action, action)
    np.testing.assert_array_equal(ep.flags, flags)
    assert ep.world == "lunar"
    with np.load(path, allow_pickle=False) as data:
        assert int(data["version"]) == bc.DEMO_VERSION
    # No temp files left behind.
    assert sorted(p.name for p in (tmp_path / "alice").iterdir()) == ["episode_00003.npz"]


def test_refuses_overwrite_and_bad_episodes(tmp_path):
    obs, action, flags = episode()
    bc.write_episode(tmp_path, 0, obs, action, flags, "lunar")
    with pytest.raises(bc.DemoError, match="already exists"):
        bc.write_episode(tmp_path, 0, obs, action, flags, "lunar")
    with pytest.raises(bc.DemoError, match="outside"):
        bc.write_episode(tmp_path, 1, obs, action * 2, flags, "lunar")
    with pytest.raises(bc.DemoError, match="NaN"):
        bc.write_episode(tmp_path, 1, obs * np.nan, action, flags, "lunar")
    with pytest.raises(bc.DemoError, match=r"obs has shape \(20, 31\), expected \[T >= 1, 15\]"):
        bc.write_episode(tmp_path, 1, obs, action, flags, "drone")
    with pytest.raises(bc.DemoError, match="action has shape"):
        bc.write_episode(tmp_path, 1, obs, action[:-1], flags, "lunar")
    assert not (tmp_path / "episode_00001.npz").exists()


def test_truncated_corrupt_and_tampered_files_are_named(tmp_path):
    obs, action, flags = episode()
    good = bc.write_episode(tmp_path / "p", 0, obs, action, flags, "lunar")
    data = good.read_bytes()
    for n in (0, 30, len(data) // 2, len(data) - 10):
        bad = tmp_path / "p" / f"episode_{n + 100:05d}.npz"
        bad.write_bytes(data[:n])
        with pytest.raises(bc.DemoError, match=bad.name):
            bc.read_episode(bad)
        bad.unlink()
    junk = tmp_path / "junk.npz"
    junk.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(bc.DemoError, match="junk.npz"):
        bc.read_episode(junk)
    # A well-formed npz with a wrong version, a missing key or an object array.
    cases = {
        "version": dict(
            version=np.int64(99), world=np.array("lunar"), obs=obs, action=action, flags=flags
        ),
        "missing": dict(version=np.int64(1), world=np.array("lunar"), obs=obs, flags=flags),
        "pickled": dict(
            version=np.int64(1),
            world=np.array("lunar"),
            obs=obs.astype(object),
            action=action,
            flags=flags,
        ),
    }
    messages = {
        "version": "format version",
        "missing": r"missing \['action'\]",
        "pickled": "unreadable",
    }
    for name, fields in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **fields)
        with pytest.raises(bc.DemoError, match=messages[name]) as info:
            bc.read_episode(path)
        assert path.name in str(info.value)


def test_interrupted_recording_keeps_finished_episodes(tmp_path):
    folder = tmp_path / "bob"
    for i in range(3):
        bc.write_episode(folder, i, *episode(seed=i), "lunar")
    # What a crash mid-write leaves: a partial temp file. The reader ignores it.
    (folder / ".episode_00003.abc.tmp").write_bytes(b"PK\x03\x04partial")
    demos = bc.read_demonstrations(tmp_path)
    assert list(demos) == ["bob"] and len(demos["bob"]) == 3
    np.testing.assert_array_equal(demos["bob"][2].obs, episode(seed=2)[0])


def test_read_demonstrations_rejects_mixed_worlds(tmp_path):
    bc.write_episode(tmp_path / "a", 0, *episode(), "lunar")
    bc.write_episode(tmp_path / "b", 0, *episode(world="drone"), "drone")
    with pytest.raises(bc.DemoError, match="several worlds"):
        bc.read_demonstrations(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(bc.DemoError, match="no episode"):
        bc.read_demonstrations(tmp_path / "empty")


def test_npz_is_a_zip_of_npy_members(tmp_path):
    # The format is plain numpy: any tool reading .npy can read it.
    path = bc.write_episode(tmp_path, 0, *episode(), "lunar")
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == sorted(
            f"{k}.npy" for k in ("version", "world", "obs", "action", "flags")
        )


# ----------------------------------------------------------------------------------------
# Trainer


@pytest.mark.slow
def test_bc_recovers_a_linear_gaussian_policy():
    # a = W x + b + sigma * eps: the Gaussian MLE is the mean W x + b and log-std log(sigma).
    rng = np.random.default_rng(0)
    n, d, a = 20000, 9, 2
    w = rng.uniform(-0.3, 0.3, (d, a)).astype(np.float32)
    b = np.array([0.1, -0.2], np.float32)
    sigma = np.array([0.05, 0.1], np.float32)

    def data(m):
        x = rng.standard_normal((m, d)).astype(np.float32)
        return x, x @ w + b + sigma * rng.standard_normal((m, a)).astype(np.float32)

    x, y = data(n)
    hidden = (32, 32)
    result = bc.train_bc(x, y, jax.random.key(0), epochs=5, batch_size=32, hidden=hidden)
    assert result.epoch_nll.shape == (5,)
    assert result.epoch_nll[-1] < result.epoch_nll[0]
    x_test, y_test = data(2000)
    mean, log_std = (np.asarray(v) for v in GaussianPolicy(a, hidden).apply(result.params, x_test))
    # Mean within a third of the noise level of the true mean, std within 10 %.
    err = np.abs(mean - (x_test @ w + b)).mean(0)
    assert np.all(err < sigma / 3), err
    np.testing.assert_allclose(np.exp(log_std).mean(0), sigma, rtol=0.1)
    # Held-out NLL close to the true conditional entropy (the best any model can do).
    nll = -np.sum(-0.5 * ((y_test - mean) / np.exp(log_std)) ** 2 - log_std, -1).mean()
    nll += a * 0.5 * math.log(2 * math.pi)
    entropy = float(np.sum(0.5 * np.log(2 * math.pi * math.e * sigma**2)))
    assert entropy - 0.05 < nll < entropy + 0.15, (nll, entropy)


def test_train_bc_rejects_bad_data():
    with pytest.raises(ValueError, match="NaN"):
        bc.train_bc(np.full((4, 3), np.nan), np.zeros((4, 2)), jax.random.key(0), epochs=1)
    with pytest.raises(ValueError, match="must be"):
        bc.train_bc(np.zeros((4, 3)), np.zeros((5, 2)), jax.random.key(0), epochs=1)


@pytest.mark.slow
def test_bc_models_load_as_an_imitation_pilot(tmp_path):
    # Two demonstrators with different constant habits; each model learns its own.
    demos, models = tmp_path / "demos", tmp_path / "models"
    rng = np.random.default_rng(1)
    habits = {"ann": [0.5, -0.5], "ben": [-0.4, 0.3]}
    for person, habit in habits.items():
        for i in range(5):
            obs = rng.standard_normal((200, 31)).astype(np.float32) * 0.3
            act = np.clip(habit + 0.05 * rng.standard_normal((200, 2)), -1, 1).astype(np.float32)
            bc.write_episode(demos / person, i, obs, act, np.array([0, 1, 0], np.uint8), "lunar")
    written = bc.train_bc_folder(demos, models, jax.random.key(0), epochs=30, synthetic=True)
    assert sorted(written) == ["ann", "ben"]
    with pytest.raises(bc.DemoError, match="refusing to overwrite"):
        bc.train_bc_folder(demos, models, jax.random.key(0), epochs=1)
    for person, path in written.items():
        params = load_bc_pilot(path, world="lunar")
        mean, _ = GaussianPolicy(2).apply(params, jnp.zeros((1, 9)))
        np.testing.assert_allclose(mean[0], habits[person], atol=0.05)
    pilot = bc.imitation_pilot(models, p_switch=0.0)
    n = 2000
    state = pilot.init(jax.random.key(0), n)
    obs = jnp.asarray(pilots.obs_normalisation("lunar")[0])[None].repeat(n, 0)
    act, _ = pilot.act(pilot.params, state, obs, jax.random.key(1))
    act, model = np.asarray(act), np.asarray(state["model"])
    for i, person in enumerate(sorted(habits)):  # files are stacked in name order
        np.testing.assert_allclose(act[model == i].mean(0), habits[person], atol=0.02)


# ----------------------------------------------------------------------------------------
# Synthetic demonstrators


def linear_expert():
    """A lunar 'expert' whose action is a known function of the observation."""
    module = TanhPolicy(2, hidden=(8, 8))
    return pilots.expert("lunar", module.init(jax.random.key(0), jnp.zeros((1, 9))))


def run_person(person, obs_seq, max_delay=16, seed=0):
    base = linear_expert()
    pilot = bc.synthetic_person(base, person, obs_size=31, max_delay=max_delay)

    def step(state, inp):
        obs, key = inp
        a, state = pilot.act(pilot.params, state, obs, key)
        return state, a

    state = pilot.init(jax.random.key(seed), obs_seq.shape[1])
    keys = jax.random.split(jax.random.key(seed + 1), obs_seq.shape[0])
    _, actions = jax.jit(lambda s: jax.lax.scan(step, s, (obs_seq, keys)))(state)
    expert = jax.vmap(lambda o: base.act(base.params, None, o, jax.random.key(0))[0])(obs_seq)
    return np.asarray(actions), np.asarray(expert)


def test_synthetic_person_delay_gain_bias_dead_zone():
    obs_seq = jax.random.normal(jax.random.key(3), (30, 5, 31)) * 0.5
    person = bc.PersonParams(delay=3, gain=0.5, bias=0.1, dead_zone=0.15)
    actions, expert = run_person(person, obs_seq)
    delayed = np.concatenate([np.repeat(expert[:1], 3, 0), expert[:-3]])
    ref = 0.5 * delayed + 0.1
    ref = np.where(np.abs(ref) < 0.15, 0.0, ref)
    np.testing.assert_allclose(actions, np.clip(ref, -1, 1), atol=1e-5)


def test_synthetic_person_without_handicaps_is_the_expert():
    obs_seq = jax.random.normal(jax.random.key(4), (10, 3, 31))
    actions, expert = run_person(bc.PersonParams(), obs_seq)
    np.testing.assert_allclose(actions, expert, atol=1e-6)


def test_synthetic_person_overcorrects_in_bursts():
    # One fixed observation (away from the mean, so the expert's action is not 0).
    fixed = jax.random.normal(jax.random.key(5), (1, 1, 31))
    obs_seq = jnp.broadcast_to(fixed, (400, 200, 31))
    person = bc.PersonParams(
        gain=0.2, p_overcorrect=0.01, overcorrect_gain=3.0, overcorrect_steps=5
    )
    actions, expert = run_person(person, obs_seq)
    over = np.all(np.abs(actions - np.clip(0.6 * expert, -1, 1)) < 1e-5, axis=-1)
    normal = np.all(np.abs(actions - 0.2 * expert) < 1e-5, axis=-1)
    assert np.all(over | normal) and not np.any(over & normal)
    # Bursts last exactly 5 steps (a burst can only start when none is running).
    starts = over[1:] & ~over[:-1]
    frac_over = over.mean()
    # Renewal: bursts of L = 5 steps separated by geometric gaps of mean (1 - p) / p steps,
    # so the fraction of overcorrected steps is L p / (L p + 1 - p).
    expected = 5 * 0.01 / (5 * 0.01 + 1 - 0.01)
    assert np.abs(expert).min() > 1e-3
    assert abs(frac_over - expected) < 0.01, frac_over
    assert starts.sum() > 100


def test_synthetic_people_are_valid_and_distinct():
    assert len(bc.SYNTHETIC_PEOPLE) >= 4
    base = linear_expert()
    for name, person in bc.SYNTHETIC_PEOPLE.items():
        pilot = bc.synthetic_person(base, person, obs_size=31)
        assert pilot.action_size == 2, name
    with pytest.raises(ValueError, match="delay"):
        bc.synthetic_person(base, bc.PersonParams(delay=40), obs_size=31)
