"""The project's own experts (rsajax.experts): Brax's PPO output converted to model files
that fly as pilots, with clear errors for bad files and configs.

The statistical checks of the shipped experts are one-sided exact binomial tests at the
0.1% level against the issue's targets (success >= 95%, crash <= 3%): a shipped expert
whose true rates just meet the targets fails them with probability below 1e-3 each, while
one that misses them by a few points fails them most of the time on 200 episodes.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from rsajax import experts
from rsajax.io import model_files as checkpoint_io
from rsajax.pilots import expert_files, expert_training

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "experts"


def brax_policy(env: str, hidden=(16, 16), seed=0, spread=3.0, value_hidden=(8,)):
    """Randomly initialised Brax PPO networks of `env`'s expert shape: (networks, params)."""

    config = expert_training.load_config(
        env, overrides={"hidden": hidden, "value_hidden": value_hidden}
    )
    env_obj = expert_training.make_training_env(env)
    nets = expert_training.brax_networks_factory(config)(
        env_obj.observation_size, env_obj.action_size
    )
    key_policy, key_value = jax.random.split(jax.random.PRNGKey(seed))
    policy = nets.policy_network.init(key_policy)
    # Brax starts the head near zero; spread it so that tanh's saturation is exercised
    policy = jax.tree.map(lambda x: x * spread, policy)
    return nets, (None, policy, nets.value_network.init(key_value)), config


def write_expert(path, env="lunar_lander", hidden=(16, 16), seed=0, spread=3.0, **brax):
    """An expert file from random Brax params; `value_hidden=` sizes the value net, and
    `with_brax=True` stores Brax's trees as training does."""
    value_hidden = brax.get("value_hidden", (8,))
    nets, params, config = brax_policy(env, hidden, seed, spread, value_hidden)
    tanh = expert_training.brax_to_tanh_params(params[1], 4 if env.startswith("drone") else 2)
    record = {"steps": 123, "seconds": 1.0, "history": [{"step": 123}]}
    if brax.get("with_brax"):
        record["brax_params"] = params
    expert_files.save_expert(path, config, tanh, record, "test")
    return nets, params


def raw_obs(family: str, n: int, seed: int = 1) -> np.ndarray:
    """Observations around the world's own statistics (raw, unnormalised)."""
    import importlib

    module = importlib.import_module(f"rsajax.envs.{family}")
    rng = np.random.default_rng(seed)
    std = np.maximum(module.OBS_STD, 0.01)
    z = 2.0 * rng.standard_normal((n, std.size))
    z[: n // 8] *= 25.0  # some far outside the training range, where the input clip acts
    return (module.OBS_MEAN + std * z).astype(np.float32)


@pytest.mark.parametrize(
    "env,family,n_read", [("lunar_lander", "lunar", 9), ("drone_reacher", "drone", 15)]
)
def test_loaded_expert_matches_brax_inference(tmp_path, env, family, n_read):
    import importlib

    from brax.training.agents.ppo import networks as ppo_networks

    nets, params = write_expert(tmp_path / "e.npz", env)
    pilot = expert_files.load_expert(tmp_path / "e.npz")
    obs = raw_obs(family, 256)
    module = importlib.import_module(f"rsajax.envs.{family}")
    x = (obs[:, :n_read] - module.OBS_MEAN[:n_read]) / np.maximum(module.OBS_STD[:n_read], 0.01)
    assert np.abs(x).max() > 10.0
    x = np.clip(x, -10.0, 10.0)  # the default input_clip, which Brax saw in training
    brax_act = ppo_networks.make_inference_fn(nets)(params, deterministic=True)
    expected, _ = brax_act(jnp.asarray(x), jax.random.PRNGKey(0))
    state = pilot.init(jax.random.PRNGKey(0), 256)
    got, _ = pilot.act(pilot.params, state, jnp.asarray(obs), jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=2e-6)
    assert np.abs(np.asarray(expected)).max() > 0.9  # the comparison covers saturated actions
    again, _ = pilot.act(pilot.params, state, jnp.asarray(obs), jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(again))  # deterministic


def test_expert_is_the_base_of_the_surrogates(tmp_path):
    from rsajax.pilots import surrogates as pilots

    write_expert(tmp_path / "e.npz")
    expert = expert_files.load_expert(tmp_path / "e.npz")
    obs = jnp.asarray(raw_obs("lunar", 64))
    key = jax.random.PRNGKey(0)
    base, _ = expert.act(expert.params, expert.init(key, 64), obs, key)
    laggy = pilots.laggy(expert, p_repeat=0.0)  # never repeats: the expert's own actions
    got, _ = laggy.act(laggy.params, laggy.init(key, 64), obs, key)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(base))
    noisy = pilots.noisy(expert, p_noise=1.0)  # always noise: not the expert's
    got, _ = noisy.act(noisy.params, noisy.init(key, 64), obs, key)
    assert not np.allclose(np.asarray(got), np.asarray(base))


class _StubWorld:
    """A world of fixed states with the fields `reacher_input` reads (no physics to compile)."""

    name, observation_size, action_size = "stub", 31, 2

    def __init__(self, target):
        self.target = target

    def reset(self, key, params):
        from rsajax.envs.core import State, first_info

        obs = jax.random.normal(key, (31,))
        pipeline = {"helipad": jnp.array([8.0, 12.0, 3.3]), "target": self.target}
        return State(
            _Pipeline(**pipeline), obs, jnp.float32(0), jnp.float32(0), {}, first_info(key, obs)
        )

    def step(self, state, action, params):
        assert state.obs.shape == (31,)  # the wrapped world never sees the extra values
        return state.replace(obs=state.obs + action.sum())


@struct.dataclass
class _Pipeline:
    helipad: jax.Array
    target: jax.Array


def test_reacher_expert_reads_the_target(tmp_path):
    from rsajax.envs import lunar

    params = lunar.default_params()
    write_expert(tmp_path / "r.npz", "lunar_reacher", spread=1.0)
    pilot = expert_files.load_expert(tmp_path / "r.npz")
    target = jnp.array([5.0, 11.0, 25.0 / 30.0])
    shown = expert_files.TargetVisibleWorld(_StubWorld(target))
    state = shown.reset(jax.random.PRNGKey(3), params)
    assert state.obs.shape == (33,) and state.info["final_obs"].shape == (33,)
    w2, h2 = params.world_width / 2, params.world_height / 2
    position = np.array([(5.0 - w2) / w2, (11.0 - (3.3 + params.leg_down)) / h2])
    mean, std = lunar.OBS_MEAN[:2], np.maximum(lunar.OBS_STD[:2], 0.01)
    np.testing.assert_allclose(state.obs[31:33], (position - mean) / std, rtol=1e-5)
    stepped = shown.step(state, jnp.ones(2), params)
    np.testing.assert_allclose(stepped.obs[:31], state.obs[:31] + 2.0)
    obs = jnp.stack([state.obs, stepped.obs])
    action, _ = pilot.act(pilot.params, pilot.init(jax.random.PRNGKey(0), 2), obs, None)
    assert action.shape == (2, 2)
    moved = obs.at[:, 31].add(1.0)  # another target, another action
    other, _ = pilot.act(pilot.params, None, moved, None)
    assert not np.allclose(action, other)
    with pytest.raises(ValueError, match=r"\[n_envs, 33\] \(TargetVisibleWorld"):
        pilot.act(pilot.params, None, obs[:, :31], None)


@pytest.mark.parametrize("env", ["lunar_lander", "drone_reacher"])
def test_model_file_header_and_size(tmp_path, env):
    # the presets' sizes, with Brax's trees as a training run writes them
    write_expert(tmp_path / "e.npz", env, (256, 256), value_hidden=(256, 256), with_brax=True)
    header, trees = checkpoint_io.load_model(tmp_path / "e.npz", "expert")
    in_size = 9 if env == "lunar_lander" else 15
    assert header["env"] == env and header["layout"]["policy"]["in_size"] == in_size
    assert header["training"]["command"] == "test" and header["training"]["steps"] == 123
    assert header["input_clip"] == 10.0
    assert set(trees) == {"policy", "brax_policy", "brax_value"}
    assert set(trees["policy"]["params"]) == {"fc1", "fc2", "linear"}
    assert (tmp_path / "e.npz").stat().st_size < 1_000_000


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(expert_files.ExpertError, match="no such model file"):
        expert_files.load_expert(tmp_path / "absent.npz")
    write_expert(tmp_path / "good.npz")
    assert expert_files.is_expert_file(tmp_path / "good.npz")
    assert not expert_files.is_expert_file(tmp_path / "absent.npz")
    with pytest.raises(
        expert_files.ExpertError, match="a lunar expert .lunar_lander., expected a drone"
    ):
        expert_files.load_expert(tmp_path / "good.npz", world="drone")
    cut = tmp_path / "cut.npz"
    cut.write_bytes((tmp_path / "good.npz").read_bytes()[:300])
    with pytest.raises(expert_files.ExpertError, match="not a readable model file"):
        expert_files.load_expert(cut)
    checkpoint_io.save_model(
        tmp_path / "bc.npz", {"kind": "bc_pilot"}, {"policy": {"w": np.ones(2)}}
    )
    assert not expert_files.is_expert_file(tmp_path / "bc.npz")
    with pytest.raises(expert_files.ExpertError, match="'bc_pilot' model, not an expert"):
        expert_files.load_expert(tmp_path / "bc.npz")
    header, trees = checkpoint_io.load_model(tmp_path / "good.npz")
    header = {k: v for k, v in header.items() if k not in ("format", "version")}
    wrong = {"policy": {"params": dict(trees["policy"]["params"])}}
    wrong["policy"]["params"]["fc1"] = {"kernel": np.ones((7, 16)), "bias": np.ones(16)}
    checkpoint_io.save_model(tmp_path / "shape.npz", header, wrong)
    with pytest.raises(expert_files.ExpertError, match="not a TanhPolicy on 9 inputs"):
        expert_files.load_expert(tmp_path / "shape.npz")
    nan = {"policy": {"params": dict(trees["policy"]["params"])}}
    nan["policy"]["params"]["fc2"] = {
        "kernel": np.full_like(trees["policy"]["params"]["fc2"]["kernel"], np.nan),
        "bias": trees["policy"]["params"]["fc2"]["bias"],
    }
    checkpoint_io.save_model(tmp_path / "nan.npz", header, nan)
    with pytest.raises(expert_files.ExpertError, match="non-finite"):
        expert_files.load_expert(tmp_path / "nan.npz")
    checkpoint_io.save_model(tmp_path / "clip.npz", {**header, "input_clip": "big"}, trees)
    with pytest.raises(expert_files.ExpertError, match="input_clip"):
        expert_files.load_expert(tmp_path / "clip.npz")
    missing = {"policy": {"params": {"fc1": trees["policy"]["params"]["fc1"]}}}
    checkpoint_io.save_model(tmp_path / "missing.npz", header, missing)
    with pytest.raises(expert_files.ExpertError, match="no policy/params"):
        expert_files.load_expert(tmp_path / "missing.npz")
    with zipfile.ZipFile(tmp_path / "junk.npz", "w") as z:
        z.writestr("x.npy", b"junk")
    with pytest.raises(expert_files.ExpertError, match="junk.npz"):
        expert_files.load_expert(tmp_path / "junk.npz")


def test_config_errors(tmp_path):
    with pytest.raises(expert_files.ExpertError, match="unknown key"):
        expert_training.load_config("lunar_lander", overrides={"learning_rat": 1e-3})
    with pytest.raises(expert_files.ExpertError, match="num_envs"):
        expert_training.load_config("lunar_lander", overrides={"num_envs": 1000})
    with pytest.raises(expert_files.ExpertError, match="env"):
        expert_training.load_config("lunar_lander_general")
    preset = tmp_path / "p.yaml"
    preset.write_text("env: drone_reacher\n")
    with pytest.raises(expert_files.ExpertError, match="for env 'drone_reacher'"):
        expert_training.load_config("lunar_lander", preset)
    with pytest.raises(expert_files.ExpertError, match="not found"):
        expert_training.load_config("lunar_lander", tmp_path / "absent.yaml")
    preset.write_text("env: [lunar\n")
    with pytest.raises(expert_files.ExpertError, match="not valid YAML"):
        expert_training.load_config("lunar_lander", preset)
    preset.write_text("- 1\n")
    with pytest.raises(expert_files.ExpertError, match="mapping"):
        expert_training.load_config("lunar_lander", preset)
    for env in expert_files.EXPERT_ENVS:  # the shipped presets are valid
        assert expert_training.load_config(env).env == env


def test_cli_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "e.npz").write_bytes(b"")
    assert experts.main(["train", "--env", "lunar_lander", "--out", str(tmp_path / "e.npz")]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_device_put_replicated_shim():
    import types

    bare = types.SimpleNamespace()  # a jax without the function, like jax 0.11
    assert expert_training.install_device_put_replicated_shim(bare)
    assert bare.device_put_replicated is expert_training.device_put_replicated
    own = types.SimpleNamespace(device_put_replicated=len)  # one that has it is left alone
    assert (
        not expert_training.install_device_put_replicated_shim(own)
        and own.device_put_replicated is len
    )
    tree = {"a": jnp.arange(3.0), "b": jnp.float32(2.0)}
    devices = jax.local_devices()
    out = expert_training.device_put_replicated(tree, devices)
    n = len(devices)
    assert out["a"].shape == (n, 3) and out["b"].shape == (n,)
    np.testing.assert_array_equal(out["a"][0], tree["a"])
    # pmap takes the replicated tree, as Brax's training step does
    total = jax.pmap(lambda t: t["a"].sum() + t["b"])(out)
    np.testing.assert_allclose(total, np.full(n, 5.0))


def test_brax_replication_runs_on_the_shim(monkeypatch):
    """Brax's own replicate / un-replicate / check helpers with the shim in jax's place, as
    on a jax without the function."""
    import warnings

    from brax.training import pmap as brax_pmap
    from brax.training.agents.ppo.train import _unpmap

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        monkeypatch.setattr(jax, "device_put_replicated", expert_training.device_put_replicated)
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.float32(7.0)}
    replicated = brax_pmap.bcast_local_devices(tree, 1)
    brax_pmap.assert_is_replicated(replicated)
    back = _unpmap(replicated)
    np.testing.assert_array_equal(back["w"], tree["w"])
    np.testing.assert_array_equal(back["step"], tree["step"])


@pytest.mark.slow
def test_tiny_training_run_writes_a_loadable_expert(tmp_path):
    """Brax's PPO end to end on the drone world at a tiny budget, then resumed from its
    file (compiles for minutes)."""
    out = tmp_path / "tiny.npz"
    tiny = ["--steps", "2000", "--num-envs", "8", "--set", "batch_size=8"]
    tiny += ["--set", "num_minibatches=2", "--set", "unroll_length=5", "--set", "num_evals=2"]
    tiny += ["--set", "hidden=[8,8]", "--set", "value_hidden=[8]"]
    args = ["train", "--env", "drone_reacher", "--out", str(out), *tiny]
    assert experts.main([*args, "--snapshots", str(tmp_path / "snap")]) == 0
    header, trees = checkpoint_io.load_model(out, "expert")
    steps = header["training"]["steps"]
    assert steps >= 2000 and "--steps 2000" in header["training"]["command"]
    assert {"policy", "brax_policy", "brax_value"} <= set(trees)
    assert list((tmp_path / "snap").glob("tiny_step*.npz"))
    summary = experts.evaluate_expert(out, n_episodes=8)
    assert summary["episodes"] == 8
    resumed = tmp_path / "resumed.npz"
    args = ["train", "--env", "drone_reacher", "--out", str(resumed), *tiny, "--init", str(out)]
    assert experts.main(args) == 0
    header2, trees2 = checkpoint_io.load_model(resumed, "expert")
    assert header2["training"]["steps"] == 2 * steps
    assert header2["training"]["init_from"] == str(out)
    moved = trees2["brax_policy"]["params"]["hidden_0"]["kernel"]
    start = trees["brax_policy"]["params"]["hidden_0"]["kernel"]
    # it trained on from there: close to the start (a few updates), but not equal to it
    assert not np.array_equal(moved, start) and np.abs(moved - start).max() < 0.1
    # a file of another env, or one trained with other sizes, is refused
    other = ["train", "--env", "drone_reacher", "--out", str(tmp_path / "x.npz"), *tiny[:-2]]
    assert experts.main([*other, "--set", "value_hidden=[16]", "--init", str(out)]) == 2


def binomial_tail_le(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


@pytest.mark.slow
@pytest.mark.parametrize(
    "env",
    ["lunar_lander", "lunar_reacher", "drone_reacher"],
)
def test_shipped_expert_meets_the_target(env):
    path = SHIPPED / f"{env}.npz"
    if not path.is_file():
        pytest.skip(f"{path} not shipped yet")
    n = 200
    summary = experts.evaluate_expert(path, n_episodes=n, seed=12345)  # not the seed measured
    successes = round(summary["success_rate"] * n)
    crashes = round(summary["crash_rate"] * n)
    # one-sided exact tests at 0.1%: is this sample unlikely under success = 0.95 / crash = 0.03?
    assert binomial_tail_le(successes, n, 0.95) > 1e-3, summary
    assert 1.0 - binomial_tail_le(crashes - 1, n, 0.03) > 1e-3, summary
