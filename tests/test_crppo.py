"""rsajax.training.crppo and rsajax.models.copilot on the affine world at tiny sizes."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax import config as C
from rsajax.envs import core
from rsajax.models import copilot as cp
from rsajax.pilots import factory as pilot_factory
from rsajax.training import crppo
from rsajax.training import spec as train_spec

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

# batch 4 x 16 = 64 steps per update; updates 1-2 warm up (steps before < 128); lambda
# thaws from update 4 (steps before >= 192); d = +100 per episode cannot be met
# (rewards are negative), so the constraint is violated and lambda must grow.
TINY = TINY_AFFINE + [
    "total_steps=320",
]
SHARED = Path(__file__).resolve().parents[2] / "shared"


def tiny(*extra):
    return C.load(None, TINY + list(extra))


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(_leaves(a), _leaves(b), strict=True))


def test_warmup_lambda_freeze_and_direction():
    trainer = crppo.make_trainer(tiny())
    state = trainer.init(jax.random.PRNGKey(0))
    policy0, value0 = state.copilot.policy, state.copilot.value
    rows = []
    for _ in range(5):
        new, m = trainer.run_chunk(state, 1)
        m = {k: float(v[0]) for k, v in m.items()}
        rows.append(m)
        if m["warmup"]:
            # only the value trains; the residual is exactly 0
            assert _same(new.copilot.policy, policy0)
            assert not _same(new.copilot.value, state.copilot.value)
            assert m["residual_norm"] == 0.0 and m["approx_kl"] == 0.0
        else:
            assert not _same(new.copilot.policy, state.copilot.policy)
            assert m["residual_norm"] > 0.0
        state = new
    assert [r["warmup"] for r in rows] == [1, 1, 0, 0, 0]
    assert [r["lambda_frozen"] for r in rows] == [1, 1, 1, 0, 0]
    lambdas = [r["lambda"] for r in rows]
    assert lambdas[0] == lambdas[1] == lambdas[2] == pytest.approx(20.0, abs=1e-6)
    assert all(r["constraint_margin"] < 0 for r in rows)  # violated throughout
    assert lambdas[4] > lambdas[3] > lambdas[2]  # so lambda grows once thawed
    assert [r["env_steps"] for r in rows] == [64, 128, 192, 256, 320]
    assert not _same(state.copilot.value, value0)


def _value_step(clip_value_loss: bool):
    """Largest |change| of a fresh copilot's value on random inputs after one warm-up
    update; lr large so the value wants to move far."""
    config = tiny(f"ppo.clip_value_loss={str(clip_value_loss).lower()}", "ppo.lr=0.05")
    trainer = crppo.make_trainer(config)
    state = trainer.init(jax.random.PRNGKey(3))
    new, _ = trainer.run_chunk(state, 1)
    obs = jax.random.normal(jax.random.PRNGKey(4), (64, 7))
    pilot_action = jax.random.uniform(jax.random.PRNGKey(5), (64, 2), minval=-1, maxval=1)

    def value(copilot):
        return cp.value(copilot, obs, pilot_action)

    return np.max(np.abs(np.asarray(value(new.copilot) - value(state.copilot))))


def test_value_clip_flag_is_honoured():
    # ppo.clip_value_loss=false must change training: the value of an untrained copilot
    # (~0) facing returns of tens moves further without the clip (measured 1.69 vs 1.48;
    # Adam's steps within one update overshoot the clip's per-rollout bound of 0.2)
    clipped, unclipped = _value_step(True), _value_step(False)
    assert unclipped > clipped


def test_vmap_over_seeds_runs_and_differs():
    train = crppo.make_train(tiny("total_steps=64"))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    states, metrics = jax.jit(jax.vmap(train))(keys)
    assert metrics["env_steps"].shape == (2, 1)
    value_leaves = _leaves(states.copilot.value)
    assert all(np.all(np.isfinite(x)) for x in value_leaves)
    assert not all(np.array_equal(x[0], x[1]) for x in value_leaves)
    assert metrics["value_loss"][0, 0] != metrics["value_loss"][1, 0]


def test_untrained_copilot_outputs_zero_mean():
    params = cp.init_copilot(jax.random.PRNGKey(0), "affine", 7, 2)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 7))
    pilot_action = jnp.ones((5, 2)) * 0.3
    mean, log_std = cp.policy_dist(params, obs, pilot_action)
    assert np.all(np.asarray(mean) == 0.0) and np.all(np.asarray(log_std) == 0.0)
    residual = cp.copilot_act(params, obs, pilot_action, jax.random.PRNGKey(2), True)
    assert np.all(np.asarray(residual) == 0.0)
    sampled = cp.copilot_act(params, obs * 100, pilot_action, jax.random.PRNGKey(3), False)
    assert np.all(np.abs(np.asarray(sampled)) <= cp.RESIDUAL_LIMIT)


def _random_head(params, key):
    """Non-zero heads, so the copilot's output depends on its input."""
    leaves, treedef = jax.tree.flatten(params.policy)
    keys = jax.random.split(key, len(leaves))
    leaves = [jax.random.normal(k, x.shape) * 0.05 for k, x in zip(keys, leaves, strict=True)]
    return params.replace(policy=jax.tree.unflatten(treedef, leaves))


def _check_goal_blind(family, obs, goal_indices, other_index):
    n, obs_size = obs.shape
    act_size = {"lunar": 2, "drone": 4, "affine": 2}[family]
    params = _random_head(cp.init_copilot(jax.random.PRNGKey(0), family, obs_size, act_size),
                          jax.random.PRNGKey(1))  # fmt: skip
    pilot_action = jnp.full((n, act_size), 0.2)
    key = jax.random.PRNGKey(2)
    moved = obs.at[:, jnp.asarray(goal_indices)].add(0.37)
    for f in (cp.copilot_input,):
        a = f(family, False, obs, pilot_action)
        b = f(family, False, moved, pilot_action)
        assert np.array_equal(np.asarray(a), np.asarray(b))
        assert a.shape == (n, obs_size - len(goal_indices) + act_size)
    r1 = cp.copilot_act(params, obs, pilot_action, key, False)
    r2 = cp.copilot_act(params, moved, pilot_action, key, False)
    assert np.array_equal(np.asarray(r1), np.asarray(r2))
    assert np.array_equal(
        np.asarray(cp.value(params, obs, pilot_action)),
        np.asarray(cp.value(params, moved, pilot_action)),
    )
    # a non-goal entry does reach the copilot (so the check above can fail)
    other = obs.at[:, other_index].add(0.37)
    mean1, _ = cp.policy_dist(params, obs, pilot_action)
    mean3, _ = cp.policy_dist(params, other, pilot_action)
    assert not np.array_equal(np.asarray(mean1), np.asarray(mean3))
    # and a released-style copilot (full obs) does see the goal
    full = cp.copilot_input(family, True, obs, pilot_action)
    assert not np.array_equal(
        np.asarray(full), np.asarray(cp.copilot_input(family, True, moved, pilot_action))
    )


def test_goal_blindness_hand_built_obs():
    key = jax.random.PRNGKey(5)
    _check_goal_blind("lunar", jax.random.normal(key, (3, 31)), (8,), 0)
    _check_goal_blind("drone", jax.random.normal(key, (3, 15)), (12, 13, 14), 0)
    _check_goal_blind("affine", jax.random.normal(key, (3, 7)), (6,), 0)


@pytest.mark.slow  # compiles a world's reset (minutes for the lander on a loaded 2-core CPU)
@pytest.mark.parametrize(
    "world_name, family, goal, other",
    [("lunar_lander", "lunar", (8,), 1), ("drone_stabilizer", "drone", (12, 13, 14), 2)],
)
def test_goal_blindness_through_the_worlds(world_name, family, goal, other):
    try:
        from rsajax.envs import make

        world, params = make(world_name)
    except (ImportError, AttributeError) as err:  # pragma: no cover - world not there yet
        pytest.skip(f"{world_name} not available: {err}")
    reset = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))
    obs = reset(jax.random.split(jax.random.PRNGKey(0), 2), params).obs
    module = __import__(f"rsajax.envs.{family}", fromlist=["GOAL_OBS_INDICES"])
    assert tuple(module.GOAL_OBS_INDICES) == goal
    _check_goal_blind(family, obs, goal, other)


def test_fuel_term_by_hand():
    # pilot (1, 0): m = 1, s = 0; applied (0, 0.75): m = 0, s = 0.75
    # min(0, 0.3*(0-1) + 0.03*(0.75-0)) = -0.2775 (the copilot saved fuel: no pay)
    # pilot (0, 0), applied (1, 1): min(0, 0.3 + 0.03) = 0 (R_general already charges it)
    pilot = jnp.asarray([[1.0, 0.0], [0.0, 0.0]])
    applied = jnp.asarray([[0.0, 0.75], [1.0, 1.0]])
    np.testing.assert_allclose(train_spec.fuel_term(applied, pilot), [-0.2775, 0.0], rtol=1e-6)


def test_released_copilot_loads():
    path = SHARED / "rsa_release" / "pretrained_lunar" / "ckpts" / "100007936.pt"
    if not path.is_file():
        pytest.skip(f"release not found at {path}")
    params, lambda_param = cp.load_released(path, "lunar")
    assert params.full_obs and params.action_size == 2
    obs = jnp.zeros((2, 31))
    residual = cp.copilot_act(params, obs, jnp.zeros((2, 2)), jax.random.PRNGKey(0), True)
    assert residual.shape == (2, 2) and np.all(np.isfinite(np.asarray(residual)))
    assert np.isfinite(lambda_param)


@pytest.mark.parametrize("reset_chunk", [0, 3, 4])
def test_batched_autoreset_matches_core_autoreset(reset_chunk):
    """The same bits as vmap(autoreset_step), whether the whole batch is reset (0) or
    only the finished envs, three (3) or four at a time (4: when all six end together at
    the time limit, a second, overlapping chunk resets the last two). Chunks of one or
    two envs differ in the last bit of some leaves (XLA compiles such narrow batches to
    other code), which is why the default chunk is at least 16."""
    from rsajax.envs import autoreset_step, make

    world, params = make("affine")
    params = params.replace(max_steps=5, bound=jnp.float32(1.5))  # frequent ends of both kinds
    n = 6
    state = jax.vmap(world.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(3), n),
                                                     params)  # fmt: skip
    state = state.replace(info={**state.info, "final_obs": state.obs})
    ref_step = jax.jit(jax.vmap(lambda s, a: autoreset_step(world, s, a, params)))
    new_step = jax.jit(
        lambda s, a: core.batched_autoreset_step(world, s, a, params, reset_chunk=reset_chunk)
    )
    ref, new = state, state
    ends = 0
    for t in range(12):
        action = jax.random.uniform(jax.random.PRNGKey(t), (n, 2), minval=-1.0, maxval=1.0)
        ref, new = ref_step(ref, action), new_step(new, action)
        ends += int(np.sum(np.asarray(ref.done)))
        assert _same(ref, new), f"differs at step {t}"
    assert ends > 0
    assert np.any(np.asarray(ref.info["crash"]) > 0) or ends >= n  # both branches ran


def test_batched_autoreset_refuses_a_negative_reset_chunk():
    world, params, state = _affine_batch(4)
    with pytest.raises(ValueError, match="reset_chunk must be >= 0"):
        core.batched_autoreset_step(world, state, jnp.zeros((4, 2)), params, reset_chunk=-1)


def _affine_batch(n, max_steps=5):
    from rsajax.envs import make

    world, params = make("affine")
    params = params.replace(max_steps=max_steps, bound=jnp.float32(1.5))  # frequent ends
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    state = jax.vmap(world.reset, in_axes=(0, None))(keys, params)
    return world, params, state.replace(info={**state.info, "final_obs": state.obs})


def _row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.mark.parametrize("pool_size", [64, 3])
def test_pooled_autoreset_takes_each_pool_entry_once(pool_size):
    """Finished envs restart from the pool in env order, each entry once; what the pool
    cannot cover resets from the env's own key, exactly as without a pool; the envs that
    go on are stepped exactly as without a pool."""
    n = 6
    world, params, state = _affine_batch(n)
    pool = core.make_reset_pool(world, params, jax.random.PRNGKey(9), pool_size)
    plain_step = jax.jit(lambda s, a: core.batched_autoreset_step(world, s, a, params))
    pool_step = jax.jit(lambda s, a, u: core.pooled_autoreset_step(world, s, a, params, pool, u))
    used, ends, from_pool, beyond = jnp.zeros((), jnp.int32), 0, 0, 0
    for t in range(12):
        action = jax.random.uniform(jax.random.PRNGKey(t), (n, 2), minval=-1.0, maxval=1.0)
        plain = plain_step(state, action)
        new, new_used = pool_step(state, action, used)
        done = np.asarray(plain.done) > 0.5
        np.testing.assert_array_equal(np.asarray(new.done), np.asarray(plain.done))
        assert int(new_used) == int(used) + int(done.sum())
        entry = int(used)
        for i in range(n):
            if not done[i]:
                assert _same(_row(new, i), _row(plain, i)), f"env {i} differs at step {t}"
                continue
            fresh = _row(new, i)
            # the finished episode's flags and last obs stay with this transition
            np.testing.assert_array_equal(fresh.info["final_obs"], plain.info["final_obs"][i])
            assert float(fresh.info["terminated"]) == float(plain.info["terminated"][i])
            if entry < pool_size:
                assert _same(fresh.pipeline_state, _row(pool.pipeline_state, entry))
                np.testing.assert_array_equal(fresh.obs, pool.obs[entry])
                np.testing.assert_array_equal(fresh.info["rng"], pool.info["rng"][entry])
                from_pool += 1
            else:
                assert _same(fresh.pipeline_state, _row(plain.pipeline_state, i))
                np.testing.assert_array_equal(fresh.obs, plain.obs[i])
                beyond += 1
            entry += 1
        ends += int(done.sum())
        state, used = new, new_used
    assert ends > pool_size or pool_size == 64
    assert from_pool == min(ends, pool_size) and beyond == ends - from_pool


def test_reset_pool_trains_and_draws_fresh_episodes():
    """env.reset_pool: training runs, and every episode of a rollout starts from its own
    state (no entry is reused); off, the trainer's key stream is as before."""
    trainer = crppo.make_trainer(tiny("env.reset_pool=32"))
    state, metrics = trainer.run_chunk(trainer.init(jax.random.PRNGKey(0)), 2)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values())
    # envs started at random points of their time limit, so some end within the rollout
    trainer = crppo.make_trainer(
        tiny(
            "env.reset_pool=32", "env.stagger_start=true", "env.n_envs=16", "ppo.rollout_steps=64"
        )  # fmt: skip
    )
    ts = trainer.init(jax.random.PRNGKey(1))
    _, traj, _ = jax.jit(lambda s: trainer.rollout(s, jnp.bool_(False)))(ts)
    ended = np.asarray(traj.terminated + traj.truncated) > 0.5  # [steps, envs]
    assert ended[:-1].sum() >= 3
    obs = np.asarray(traj.obs)
    starts = [obs[t + 1, i] for t, i in zip(*np.nonzero(ended[:-1]), strict=True)]
    assert len({tuple(np.round(x, 6)) for x in starts}) == len(starts)


def test_scripted_lunar_expert_lands_in_gymnasium():
    """The repo-only expert flies gymnasium's Box2D lander (an independent simulator)."""
    gym = pytest.importorskip("gymnasium")
    pilot = pilot_factory.scripted_lunar_expert()
    act = jax.jit(lambda obs: pilot.act(pilot.params, None, obs, jax.random.PRNGKey(0))[0])
    env = gym.make("LunarLanderContinuous-v3")
    landed = 0
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        for _ in range(1000):
            full = np.zeros((1, 31), np.float32)
            full[0, :8] = obs  # gymnasium's pad is at x = 0, i.e. obs[8] = 0
            obs, reward, terminated, truncated, _ = env.step(np.asarray(act(full))[0])
            if terminated or truncated:
                break
        landed += int(terminated and reward == 100)
    assert landed >= 4


def test_stagger_start_spreads_the_first_time_limits():
    # default: every env starts its episode at step 0
    plain = crppo.make_trainer(tiny()).init(jax.random.PRNGKey(0))
    assert np.all(np.asarray(plain.env_state.info["steps"]) == 0)
    staggered = crppo.make_trainer(tiny("env.stagger_start=true", "env.n_envs=64")).init(
        jax.random.PRNGKey(0)
    )
    steps = np.asarray(staggered.env_state.info["steps"])
    assert steps.dtype == np.int32 and steps.min() >= 0 and steps.max() < 200  # affine limit
    assert len(np.unique(steps)) > 40  # 64 draws from 200 values


# the lander's case compiles its step for 30 s: slow suite (the default suite's 15 minutes)
@pytest.mark.parametrize(
    "world_name",
    [pytest.param("lunar_lander_general", marks=pytest.mark.slow), "drone_stabilizer", "affine"],
)
def test_elapsed_steps_truncate_that_much_sooner(world_name):
    from rsajax.envs import core, make

    world, params = make(world_name)
    limit = core.time_limit(params)
    state = core.with_elapsed_steps(world.reset(jax.random.PRNGKey(1), params), limit - 3)
    step = jax.jit(lambda s: world.step(s, jnp.zeros(world.action_size), params))
    flags = []
    for _ in range(3):
        state = step(state)
        flags.append((float(state.info["truncated"]), float(state.info["terminated"])))
    # a zero action survives 3 steps from a fresh start in every world; the third hits
    # the limit and is a truncation, not a termination
    assert flags == [(0.0, 0.0), (0.0, 0.0), (1.0, 0.0)]


def test_config_world_carries_the_solver_unroll():
    # the one place the trainer, the sweep and the rollout/ceiling benchmarks get their
    # world from, so a benchmark with --set env.solver_unroll=k steps what training does
    _, params = train_spec.make_config_world(C.load(None, ["env.solver_unroll=3"]).env)
    assert (params.sweep_unroll, params.position_unroll) == (3, 3)
    default = train_spec.make_config_world(C.load(None, []).env)[1]
    assert (default.sweep_unroll, default.position_unroll) == (1, 1)


@pytest.mark.slow
def test_solver_unroll_trains_the_same_copilot():
    """env.solver_unroll reaches the lander's solver and changes no arithmetic: one
    update (warm-up off, so the policy trains) of a tiny lunar run, rolled and unrolled."""
    base = [
        "env.name=lunar_lander_general",
        "env.n_envs=2",
        "ppo.rollout_steps=16",
        "ppo.minibatch_size=16",
        "ppo.warmup_steps=0",
        "lagrange.start_step=0",
        "pilot.source=scripted",
        "total_steps=32",
    ]
    results = []
    for unroll in (1, 3):
        trainer = crppo.make_trainer(C.load(None, base + [f"env.solver_unroll={unroll}"]))
        state, metrics = trainer.run_chunk(trainer.init(jax.random.PRNGKey(2)), 1)
        results.append((state, metrics))
    (rolled, m_rolled), (unrolled, m_unrolled) = results
    assert float(m_rolled["residual_norm"][0]) > 0  # the policy acted and trained
    np.testing.assert_allclose(
        np.asarray(unrolled.env_state.obs), np.asarray(rolled.env_state.obs), atol=1e-4
    )
    for a, b in zip(_leaves(unrolled.copilot), _leaves(rolled.copilot), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_timeout_rate_counts_the_time_limit_ends():
    # the affine world ends an episode by a crash or by its time limit alone, so of the
    # episodes that end in an update, the crash and time-limit rates add up to 1; with
    # staggered starts some envs reach their limit within the first updates
    trainer = crppo.make_trainer(tiny("env.stagger_start=true", "env.n_envs=16"))
    state = trainer.init(jax.random.PRNGKey(7))
    _, metrics = trainer.run_chunk(state, 5)
    episodes = np.asarray(metrics["episodes"])
    crash, timeout = np.asarray(metrics["crash_rate"]), np.asarray(metrics["timeout_rate"])
    ended = episodes > 0
    assert ended.any() and np.any(timeout[ended] > 0)
    np.testing.assert_allclose(crash[ended] + timeout[ended], 1.0, atol=1e-6)
    assert np.all(timeout[~ended] == 0)
