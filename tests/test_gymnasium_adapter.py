"""The gymnasium adapter (envs/gymnasium_adapter.py) against gymnasium's API checker and
against the pure JAX world it wraps."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from rsajax.envs import gymnasium_adapter as ga  # noqa: E402
from rsajax.envs import make as make_world  # noqa: E402
from rsajax.envs.lunar import LunarParams  # noqa: E402

# the lunar lander and one drone world in the default suite; the other three compile
# their own step (a minute each on 2 cores), so their full check is slow
DEFAULT_IDS = ["rsajax/LunarLander-v0", "rsajax/DroneReacher-v0"]
SLOW_IDS = [i for i in ga.ENV_IDS if i not in DEFAULT_IDS]


def _check(env_id: str) -> None:
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)  # raises AssertionError on any API violation
    env.close()


@pytest.mark.parametrize("env_id", DEFAULT_IDS)
def test_check_env_passes(env_id):
    _check(env_id)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", SLOW_IDS)
def test_check_env_passes_other_worlds(env_id):
    _check(env_id)


@pytest.mark.parametrize("env_id", list(ga.ENV_IDS))
def test_registered_ids_have_the_worlds_spaces(env_id):
    env = gymnasium.make(env_id)
    world, _ = make_world(ga.ENV_IDS[env_id])
    assert env.observation_space.shape == (world.observation_size,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.shape == (world.action_size,)
    assert env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    assert env.spec.max_episode_steps is None  # the world truncates by itself
    ga.register_envs()  # idempotent: a second call neither fails nor duplicates


def _actions(count: int, size: int, seed: int) -> np.ndarray:
    actions = np.random.default_rng(seed).uniform(-1.2, 1.2, (count, size)).astype(np.float32)
    actions[3, 0] = np.nan  # bad numbers go to the world as they are
    actions[5, 1] = np.inf
    return actions


@pytest.mark.parametrize(
    "world_name",
    # the lunar reference compiles its own reset and step (~100 s on 2 cores): slow
    ["drone_reacher", pytest.param("lunar_lander", marks=pytest.mark.slow)],
)
def test_trajectory_equals_the_pure_world(world_name):
    """Two episodes through the adapter equal the pure world's, run from the keys the
    adapter reports with the same actions, bit for bit; the second episode's key is a
    fresh one. The reference jits reset and step one call each, as the adapter does:
    a scan of the same steps is another XLA program, whose float results may differ in
    the last bit (fused differently), and the lander's contacts amplify such bits."""
    env = ga.RsajaxEnv(world_name)
    world, params = make_world(world_name)
    actions = _actions(40, world.action_size, seed=11)
    reset = jax.jit(world.reset)
    step = jax.jit(world.step)

    keys = []
    for _episode in range(2):
        obs, info = env.reset(seed=5) if not keys else env.reset()
        keys.append(info["episode_key"])
        state = reset(jnp.asarray(keys[-1]), params)
        np.testing.assert_array_equal(obs, np.asarray(state.obs))
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            state = step(state, jnp.asarray(a), params)
            np.testing.assert_array_equal(obs, np.asarray(state.obs))
            assert reward == float(state.reward)
            assert terminated == bool(state.info["terminated"] > 0.5)
            assert truncated == bool(state.info["truncated"] > 0.5)
            if world_name.startswith("drone"):  # the action after noise and sanitising
                np.testing.assert_array_equal(
                    info["applied_action"], np.asarray(state.info["applied_action"])
                )
            assert info["success"] == float(state.info["success"])
            assert info["crash"] == float(state.info["crash"])
            if terminated or truncated:
                break
    assert not np.array_equal(keys[0], keys[1])


def test_seed_fixes_the_sequence_of_episodes():
    env = ga.RsajaxEnv("lunar_lander")
    first = [env.reset(seed=3)[0], env.reset()[0]]
    again = [env.reset(seed=3)[0], env.reset()[0]]
    other = env.reset(seed=4)[0]
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert not np.array_equal(first[0], first[1])  # a fresh key per reset
    assert not np.array_equal(first[0], other)


def test_nan_action_acts_as_the_world_says():
    """The lunar world replaces NaN by 0 (and clips): a NaN action steps like zero."""
    env = ga.RsajaxEnv("lunar_lander")
    env.reset(seed=9)
    with_nan = env.step(np.array([np.nan, np.nan], np.float32))
    env.reset(seed=9)
    with_zero = env.step(np.zeros(2, np.float32))
    np.testing.assert_array_equal(with_nan[0], with_zero[0])
    assert with_nan[1] == with_zero[1]
    assert np.all(np.isfinite(with_nan[0]))


def test_truncation_by_the_time_limit_alone():
    """max_steps is a traced param of the lunar world: no recompile for 5 steps."""
    env = ga.RsajaxEnv("lunar_lander", params=LunarParams(max_steps=5))
    _, info = env.reset(seed=0)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated
    assert info["timeout"] == 1.0 and info["crash"] == 0.0
    assert info["steps"] == 5 and steps == 4  # reset's own step is the episode's first
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(2, np.float32))


def test_termination_by_a_crash_is_not_truncation():
    world, params = make_world("affine")
    env = ga.RsajaxEnv("affine", params=params.replace(bound=jnp.float32(1.5)))
    env.reset(seed=0)
    for _ in range(params.max_steps):
        _, reward, terminated, truncated, info = env.step(np.ones(2, np.float32))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["crash"] == 1.0 and info["timeout"] == 0.0
    assert info["steps"] < params.max_steps


def test_step_compiles_once():
    env = ga.RsajaxEnv("lunar_lander")
    env.reset(seed=1)
    env.step(np.zeros(2, np.float32))
    compiled = ga._step._cache_size()
    for a in _actions(6, 2, seed=2):
        env.step(a)
    other = ga.RsajaxEnv("lunar_lander")  # a second instance shares the program
    other.reset(seed=2)
    other.step(np.ones(2, np.float32))
    assert ga._step._cache_size() == compiled


def test_render_frames():
    env = ga.RsajaxEnv("lunar_lander", render_mode="rgb_array")
    env.reset(seed=1)
    env.step(np.array([1.0, -1.0], np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (400, 600, 3)
    assert frame.std() > 0  # something is drawn
    quiet = ga.RsajaxEnv("lunar_lander")
    quiet.reset(seed=1)
    assert quiet.render() is None


def test_bad_input_is_a_named_error():
    with pytest.raises(ValueError, match="unknown world 'lunar_landr'.*lunar_lander"):
        ga.RsajaxEnv("lunar_landr")
    with pytest.raises(ValueError, match="render_mode 'human'"):
        ga.RsajaxEnv("lunar_lander", render_mode="human")
    with pytest.raises(ValueError, match="no renderer"):
        ga.RsajaxEnv("affine", render_mode="rgb_array")
    env = ga.RsajaxEnv("lunar_lander")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"difficulty": 3})
