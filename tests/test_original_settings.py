"""The original code's settings, each against hand-worked numbers or exact behaviour:
ppo.loss_form, lagrange.init (traced), pilot.shared_draws, ppo.time_limit,
copilot.sees_goal (the goal gate and its model layout) and sweep variants.

Pilot rates are checked to 5 binomial standard errors (as tests/test_pilots.py), so a
correct pilot fails with probability below 1e-6 per check.
"""

from __future__ import annotations

import math
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from rsajax import config as C
from rsajax.evaluation import sources
from rsajax.io.model_files import load_model
from rsajax.models import copilot as cp
from rsajax.pilots import surrogates as pilots
from rsajax.training import crppo, losses
from rsajax.training import spec as train_spec
from rsajax.training import sweep as sweep_lib

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
AFFINE_PRESET = REPO / "configs" / "affine_test.yaml"
TINY = TINY_AFFINE + ["total_steps=256"]  # 4 updates of 4 envs x 16 steps
AFFINE_GOAL = 6  # envs/affine.py GOAL_OBS_INDICES


def tiny(*extra):
    return C.load(None, TINY + list(extra))


def within_binomial(k, n, p, z=5.0):
    se = math.sqrt(p * (1 - p) / n)
    return abs(k / n - p) <= z * se + 1e-12


# ----------------------------------------------------------------------------- losses


def test_constrained_loss_both_forms_by_hand():
    # penalty 2, L_surr -1, L_value 4, H 1.5, lambda 3, vf 0.5, ent 0.01:
    #   rest = vf V - ent H = 0.5*4 - 0.01*1.5 = 1.985
    #   scaled   = (2 + 3 * (-1 + 1.985)) / (1 + 3) = (2 + 2.955) / 4 = 1.23875
    #   separate = (2 + 3 * (-1)) / 4 + 1.985 = -0.25 + 1.985 = 1.735
    args = (2.0, -1.0, 4.0, 1.5, 3.0, 0.5, 0.01)
    scaled = losses.constrained_loss(*args, separate=False)
    separate = losses.constrained_loss(*args, separate=True)
    assert float(scaled) == pytest.approx(1.23875, rel=1e-6)
    assert float(separate) == pytest.approx(1.735, rel=1e-6)
    # scaled is the old combination (penalty + lambda L_PPO) / (1 + lambda)
    l_ppo = losses.ppo_loss(-1.0, 4.0, 1.5, 0.5, 0.01)
    assert float(losses.constrained_policy_loss(2.0, l_ppo, 3.0)) == pytest.approx(1.23875)
    # `separate` may be traced (a sweep's per-run flag): the same two numbers under jit
    jitted = jax.jit(lambda s: losses.constrained_loss(*args, separate=s))
    assert float(jitted(jnp.bool_(False))) == pytest.approx(1.23875, rel=1e-6)
    assert float(jitted(jnp.bool_(True))) == pytest.approx(1.735, rel=1e-6)


@pytest.mark.parametrize(
    "separate, d_value, d_entropy",
    # d/dV: scaled vf*lambda/(1+lambda) = 0.5*3/4 = 0.375, separate vf = 0.5;
    # d/dH: scaled -0.01*3/4 = -0.0075, separate -0.01; d/dpenalty 1/4 and
    # d/dL_surr 3/4 in both; lambda gets no gradient (a constant in this loss)
    [(False, 0.375, -0.0075), (True, 0.5, -0.01)],
)
def test_constrained_loss_gradients_by_hand(separate, d_value, d_entropy):
    def f(penalty, surr, value, entropy, lam):
        return losses.constrained_loss(penalty, surr, value, entropy, lam, 0.5, 0.01, separate)

    grads = jax.grad(f, argnums=(0, 1, 2, 3, 4))(2.0, -1.0, 4.0, 1.5, 3.0)
    expected = (0.25, 0.75, d_value, d_entropy, 0.0)
    for got, want in zip(grads, expected, strict=True):
        assert float(got) == pytest.approx(want, rel=1e-6, abs=1e-9)


def test_lagrange_param_init_traced():
    # inverse softplus of 5: log(e^5 - 1) = log(147.4131591) = 4.99323935
    init = jax.jit(losses.lagrange_param_init)
    assert float(init(jnp.float32(20.0))) == 20.0  # >= 10: stored as itself
    assert float(init(jnp.float32(10.0))) == 10.0
    p5 = float(init(jnp.float32(5.0)))
    assert p5 == pytest.approx(4.99323935, rel=1e-6)
    assert float(losses.lagrange_multiplier(jnp.float32(p5))) == pytest.approx(5.0, rel=1e-6)
    # a sweep vmaps it over the runs' values
    got = np.asarray(jax.jit(jax.vmap(losses.lagrange_param_init))(jnp.array([20.0, 5.0, 10.0])))
    np.testing.assert_allclose(got, [20.0, 4.99323935, 10.0], rtol=1e-6)
    assert got[0] == 20.0 and got[2] == 10.0


def test_gae_terminal_time_limit_by_hand():
    # gamma = lambda = 0.5; rewards [1, 2, 3], V [0.5, 1, 1.5], last V 2; truncated at t=1.
    # bootstrap (truncation value V(final obs) = 4): delta1 = 2 + .5*4 - 1 = 3, A1 = 3,
    #   A2 = 3 + .5*2 - 1.5 = 2.5, A0 = (1 + .5*1 - .5) + .25*3 = 1.75
    # terminal (truncation value 0): delta1 = 2 + 0 - 1 = 1, A1 = 1, A0 = 1 + .25*1 = 1.25
    col = lambda x: jnp.asarray(x, jnp.float32)[:, None]  # noqa: E731

    def advantages(trunc_value):
        adv, target = losses.gae(
            col([1.0, 2.0, 3.0]),
            col([0.5, 1.0, 1.5]),
            col([0, 0, 0]),
            col([0, 1, 0]),
            col([0.0, trunc_value, 0.0]),
            jnp.asarray([2.0]),
            0.5,
            0.5,
        )
        return np.asarray(adv[:, 0]), np.asarray(target[:, 0])

    adv, target = advantages(4.0)
    np.testing.assert_allclose(adv, [1.75, 3.0, 2.5], rtol=1e-6)
    adv, target = advantages(0.0)
    np.testing.assert_allclose(adv, [1.25, 1.0, 2.5], rtol=1e-6)
    # targets = A + V; the truncated step's target is its reward alone, as after a crash
    np.testing.assert_allclose(target, [1.75, 2.0, 4.0], rtol=1e-6)


# ----------------------------------------------------------------------------- config


def test_defaults_validation_and_hyper():
    c = C.load(None)
    assert (c.ppo.loss_form, c.ppo.time_limit) == ("scaled", "bootstrap")
    assert c.pilot.shared_draws is False and c.copilot.sees_goal is False
    for key in ("ppo.loss_form", "ppo.time_limit"):
        with pytest.raises(C.ConfigError, match=key.replace(".", r"\.")):
            C.load(None, [f"{key}=original"])
    with pytest.raises(C.ConfigError, match=r"pilot\.shared_draws"):
        C.load(None, ["pilot.kind=expert", "pilot.shared_draws=true"])
    h = train_spec.hyper_from_config(tiny())
    assert [float(x) for x in (h.bootstrap_time_limit, h.separate_loss, h.goal_visible)] == [
        1.0,
        0.0,
        0.0,
    ]
    assert float(h.gamma) == pytest.approx(0.99) and float(h.lambda_init) == 20.0
    h = train_spec.hyper_from_config(
        tiny(
            "ppo.time_limit=terminal",
            "ppo.loss_form=separate",
            "copilot.sees_goal=true",
            "ppo.gamma=0.9",
            "lagrange.init=5",
        )
    )
    assert [float(x) for x in (h.bootstrap_time_limit, h.separate_loss, h.goal_visible)] == [
        0.0,
        1.0,
        1.0,
    ]
    assert float(h.gamma) == pytest.approx(0.9) and float(h.lambda_init) == 5.0
    for key in ("ppo.gamma", "lagrange.init", "ppo.time_limit", "ppo.loss_form"):
        assert key in C.SWEEPABLE_KEYS
    assert "copilot.sees_goal" in C.SWEEPABLE_KEYS and "pilot.shared_draws" in C.SWEEPABLE_KEYS


# ----------------------------------------------------------------------------- pilots


def _base_pilot():
    """A deterministic stateless pilot: action = tanh(obs[:, :2])."""

    def init(key, n_envs):
        return jnp.zeros((n_envs,), jnp.float32)

    def act(params, state, obs, key):
        return jnp.tanh(obs[:, :2]).astype(jnp.float32), state

    return pilots.Pilot((), init, act, "tanh_base", 2)


def _fly(pilot, n_envs, n_steps, seed=0, obs_size=9):
    """`pilot` for n_steps on fresh random observations, in a jitted scan: (actions
    [T, n, A], obs [T, n, obs_size], states [T, ...]) as numpy."""

    @jax.jit
    def run(params, key):
        key_init, key_run = jax.random.split(key)
        state = pilot.init(key_init, n_envs)

        def step(state, key):
            key_obs, key_act = jax.random.split(key)
            obs = jax.random.normal(key_obs, (n_envs, obs_size)) * 2.0
            action, state = pilot.act(params, state, obs, key_act)
            return state, (action, obs, state)

        return jax.lax.scan(step, state, jax.random.split(key_run, n_steps))[1]

    return jax.tree.map(np.asarray, run(pilot.params, jax.random.key(seed)))


def _is_base(actions, obs):
    """[T, n]: the action is the base pilot's (tanh of the first two observations)."""
    return np.all(np.abs(actions - np.tanh(obs[..., :2])) < 1e-5, axis=-1)


def _all_or_none(flags):
    """[T]: in that step every env has the flag, or none has."""
    return flags.all(axis=1) | (~flags).all(axis=1)


@pytest.mark.parametrize("shared", [True, False])
def test_noisy_shared_coin(shared):
    n_envs, n_steps = 16, 400
    pilot = pilots.noisy(_base_pilot(), p_noise=0.5, shared=shared)
    actions, obs, _ = _fly(pilot, n_envs, n_steps)
    noise = ~_is_base(actions, obs)  # a uniform draw never lands on tanh(obs) to 1e-5
    if shared:
        # one coin per step: every env is noise, or none is; about half the steps each
        assert np.all(_all_or_none(noise))
        noisy_steps = int(noise[:, 0].sum())
        assert 0 < noisy_steps < n_steps and within_binomial(noisy_steps, n_steps, 0.5)
        # the noise itself is drawn per env
        for t in np.nonzero(noise[:, 0])[0][:20]:
            assert len(np.unique(actions[t, :, 0])) == n_envs
    else:
        # independent coins: a step with all 16 envs alike has probability 2^-15
        assert _all_or_none(noise).mean() < 0.05
        assert within_binomial(int(noise.sum()), noise.size, 0.5)


@pytest.mark.parametrize("shared", [True, False])
def test_laggy_shared_coin(shared):
    n_envs, n_steps = 16, 400
    pilot = pilots.laggy(_base_pilot(), p_repeat=0.5, shared=shared)
    actions, obs, _ = _fly(pilot, n_envs, n_steps)
    base = _is_base(actions, obs)
    assert np.all(base[0])  # the first action of an episode is the base's
    same_prev = np.all(actions[1:] == actions[:-1], axis=-1)
    repeat = same_prev & ~base[1:]
    assert np.all(repeat | base[1:])  # every action is a repeat or the base's
    if shared:
        assert np.all(_all_or_none(repeat))
        k = int(repeat[:, 0].sum())
        assert 0 < k < n_steps - 1 and within_binomial(k, n_steps - 1, 0.5)
    else:
        assert _all_or_none(repeat).mean() < 0.05
        assert within_binomial(int(repeat.sum()), repeat.size, 0.5)


@pytest.mark.parametrize("shared", [True, False])
def test_laggy_reset_keeps_the_held_action_only_when_shared(shared):
    base = _base_pilot()
    pilot = pilots.laggy(base, p_repeat=1.0, shared=shared)  # repeats whenever it can
    n = 6
    state = pilot.init(jax.random.key(0), n)
    obs1, obs2 = (jax.random.normal(jax.random.key(k), (n, 9)) for k in (1, 2))
    a1, state = pilot.act(pilot.params, state, obs1, jax.random.key(3))
    a2, state = pilot.act(pilot.params, state, obs2, jax.random.key(4))
    np.testing.assert_array_equal(a2, a1)
    done = jnp.array([1, 0, 0, 1, 0, 0], jnp.float32)
    d = np.asarray(done, bool)
    after = pilots.reset_done(pilot, state, done, jax.random.key(5))
    prev, has_prev = np.asarray(after["prev_action"]), np.asarray(after["has_prev"])
    np.testing.assert_array_equal(prev[~d], np.asarray(a1)[~d])
    assert np.all(has_prev[~d])
    if shared:  # kept across the episode's end
        np.testing.assert_array_equal(prev[d], np.asarray(a1)[d])
        assert np.all(has_prev[d])
    else:  # re-initialised: nothing held
        assert np.all(prev[d] == 0.0) and not np.any(has_prev[d])
    a3, _ = pilot.act(pilot.params, after, obs2, jax.random.key(6))
    a3, expected_base = np.asarray(a3), np.tanh(np.asarray(obs2)[:, :2])
    np.testing.assert_array_equal(a3[~d], np.asarray(a1)[~d])
    if shared:  # the new episode starts by repeating the old one's last action
        np.testing.assert_array_equal(a3[d], np.asarray(a1)[d])
    else:
        np.testing.assert_allclose(a3[d], expected_base[d], atol=1e-6)


def _constant_gaussian(means, n_in=9, hidden=(4, 4)):
    """GaussianPolicy params whose output is `means` whatever the input (std e^-20)."""
    a = len(means)
    z = np.zeros

    def layer(n_in, n_out, bias):
        return {"kernel": z((n_in, n_out), np.float32), "bias": np.asarray(bias, np.float32)}

    return {
        "params": {
            "fc1": layer(n_in, hidden[0], z(hidden[0])),
            "fc2": layer(hidden[0], hidden[1], z(hidden[1])),
            "fc_mean": layer(hidden[1], a, means),
            "fc_logstd": layer(hidden[1], a, np.full(a, -20.0)),
        }
    }


def _models(k):
    """K constant BC models; model i acts (i / K - 0.5) on each axis."""
    return pilots.stack_params([_constant_gaussian([i / k - 0.5] * 2) for i in range(k)])


def _model_of(actions, k):
    return np.rint((np.asarray(actions)[..., 0] + 0.5) * k).astype(int)


@pytest.mark.parametrize("shared", [True, False])
def test_imitation_shared_model(shared):
    k, p, n_envs, n_steps = 4, 0.1, 16, 300
    pilot = pilots.imitation(_models(k), p_switch=p, world="lunar", shared=shared)
    actions, _, states = _fly(pilot, n_envs, n_steps, obs_size=31)
    models = _model_of(actions, k)
    np.testing.assert_array_equal(models, states["model"])
    changed = models[1:] != models[:-1]  # [T-1, n]
    if shared:
        # one model flies every env from the first step on, and they switch together
        assert np.all(models == models[:, :1])
        assert 0 < int(changed[:, 0].sum())
        assert within_binomial(int(changed[:, 0].sum()), n_steps - 1, p * (k - 1) / k)
    else:
        assert len(np.unique(models[0])) > 1  # 16 envs on one of 4 models: P = 4^-15
        # envs switch on their own coins: some steps change some envs but not all
        assert np.any(changed.any(axis=1) & ~changed.all(axis=1))
        assert within_binomial(int(changed.sum()), changed.size, p * (k - 1) / k)


@pytest.mark.parametrize("shared", [True, False])
def test_imitation_reset_keeps_the_model_only_when_shared(shared):
    k, n = 50, 200
    pilot = pilots.imitation(_models(k), p_switch=0.0, world="lunar", shared=shared)
    state = pilot.init(jax.random.key(0), n)
    obs = jax.random.normal(jax.random.key(1), (n, 31))
    _, state = pilot.act(pilot.params, state, obs, jax.random.key(2))
    done = jnp.arange(n) % 2 == 0
    new = pilots.reset_done(pilot, state, done, jax.random.key(3))
    old_m, new_m = np.asarray(state["model"]), np.asarray(new["model"])
    np.testing.assert_array_equal(new_m[1::2], old_m[1::2])
    if shared:
        assert len(np.unique(old_m)) == 1
        np.testing.assert_array_equal(new_m, old_m)  # a reset keeps the model
        a, after = pilot.act(pilot.params, new, obs, jax.random.key(4))
        np.testing.assert_array_equal(_model_of(a, k), old_m)
        np.testing.assert_array_equal(np.asarray(after["model"]), old_m)
    else:
        assert len(np.unique(old_m)) > 1
        assert (new_m[::2] != old_m[::2]).mean() > 0.9  # redrawn: 49/50 differ


# ----------------------------------------------------------------------------- time limit


def _rollout_with_time_limits(time_limit):
    """A warm-up rollout (16 steps, 4 envs) whose envs 0 and 1 start 195 and 188 steps
    into the affine world's 200-step limit: they are truncated at steps 4 and 11."""
    from rsajax.envs import core

    trainer = crppo.make_trainer(tiny(f"ppo.time_limit={time_limit}"))
    ts = trainer.init(jax.random.PRNGKey(0))
    assert core.time_limit(trainer.world_params) == 200
    elapsed = jnp.array([195, 188, 0, 0], jnp.int32)
    ts = ts.replace(env_state=jax.vmap(core.with_elapsed_steps)(ts.env_state, elapsed))
    _, traj, _ = jax.jit(lambda s: trainer.rollout(s, jnp.bool_(True)))(ts)
    return jax.tree.map(np.asarray, traj)


def test_terminal_time_limit_zeroes_the_truncation_value_in_the_rollout():
    boot, term = _rollout_with_time_limits("bootstrap"), _rollout_with_time_limits("terminal")
    truncated = np.zeros((16, 4), bool)
    truncated[4, 0] = truncated[11, 1] = True
    for traj in (boot, term):
        np.testing.assert_array_equal(traj.truncated > 0.5, truncated)
        assert not np.any(traj.terminated)
    # the setting changes no env step: the two rollouts are the same transitions
    for name in ("obs", "pilot_action", "reward", "value", "raw_residual"):
        np.testing.assert_array_equal(getattr(boot, name), getattr(term, name), err_msg=name)
    # terminal: nothing follows a time limit; bootstrap: V(final obs) there, 0 elsewhere
    assert np.all(term.truncation_value == 0.0)
    assert np.all(boot.truncation_value[~truncated] == 0.0)
    assert np.all(boot.truncation_value[truncated] != 0.0)
    # ... a value of the same copilot's net, so of the size of its other values
    scale = np.abs(boot.value).max()
    assert np.all(np.abs(boot.truncation_value[truncated]) < 10 * scale)


# ----------------------------------------------------------------------------- goal gate


def _random_nets(params, key):
    """Every policy and value weight random (the head too), so outputs depend on inputs."""
    out = {}
    for name, key_part in zip(("policy", "value"), jax.random.split(key), strict=True):
        leaves, treedef = jax.tree.flatten(getattr(params, name))
        keys = jax.random.split(key_part, len(leaves))
        leaves = [jax.random.normal(k, x.shape) * 0.3 for k, x in zip(keys, leaves, strict=True)]
        out[name] = jax.tree.unflatten(treedef, leaves)
    return params.replace(**out)


def _gated(family, obs_size, gate):
    params = cp.init_copilot(jax.random.PRNGKey(0), family, obs_size, 2, (16, 16), True, gate)
    return _random_nets(params, jax.random.PRNGKey(1))


def _outputs(params, obs, pilot_action):
    mean, log_std = cp.policy_dist(params, obs, pilot_action)
    return [np.asarray(mean), np.asarray(log_std), np.asarray(cp.value(params, obs, pilot_action))]


@pytest.mark.parametrize("family, obs_size, goal", [("affine", 7, 6), ("lunar", 31, 8)])
def test_goal_gate_hides_the_goal_entry(family, obs_size, goal):
    obs = jax.random.normal(jax.random.PRNGKey(2), (8, obs_size))
    pilot_action = jax.random.uniform(jax.random.PRNGKey(3), (8, 2), minval=-1, maxval=1)
    moved_goal = obs.at[:, goal].add(1.7)
    moved_other = obs.at[:, 0].add(1.7)
    for gate in (0.0, 1.0):
        params = _gated(family, obs_size, gate)
        base = _outputs(params, obs, pilot_action)
        goal_moved = _outputs(params, moved_goal, pilot_action)
        other_moved = _outputs(params, moved_other, pilot_action)
        for a, b, c in zip(base, goal_moved, other_moved, strict=True):
            assert not np.array_equal(a, c)  # the nets do read their inputs
            if gate == 0.0:
                np.testing.assert_array_equal(a, b)  # the goal is held at its mean
            else:
                assert not np.array_equal(a, b)  # the open gate lets it through
    # the gated input: the normalised goal column is exactly 0, the rest as with gate 1
    closed = np.asarray(cp.copilot_input(family, True, obs, pilot_action, jnp.float32(0.0)))
    opened = np.asarray(cp.copilot_input(family, True, obs, pilot_action, jnp.float32(1.0)))
    assert np.all(closed[:, goal] == 0.0) and np.any(opened[:, goal] != 0.0)
    rest = [i for i in range(closed.shape[1]) if i != goal]
    np.testing.assert_array_equal(closed[:, rest], opened[:, rest])


@pytest.mark.parametrize("family, obs_size, goal", [("affine", 7, 6), ("lunar", 31, 8)])
def test_to_model_layout_computes_the_gated_function(family, obs_size, goal):
    obs = jax.random.normal(jax.random.PRNGKey(4), (32, obs_size)) * 2.0
    pilot_action = jax.random.uniform(jax.random.PRNGKey(5), (32, 2), minval=-1, maxval=1)
    in_size = obs_size + 2
    closed = _gated(family, obs_size, 0.0)
    free = cp.to_model_layout(closed)
    assert free.full_obs is False and free.goal_gate is None
    kernel = np.asarray(closed.policy["params"]["fc1"]["kernel"])
    assert kernel.shape[0] == in_size
    keep = [i for i in range(in_size) if i != goal]
    np.testing.assert_array_equal(free.policy["params"]["fc1"]["kernel"], kernel[keep])
    np.testing.assert_array_equal(
        free.value["params"]["vf_fc1"]["kernel"],
        np.asarray(closed.value["params"]["vf_fc1"]["kernel"])[keep],
    )
    for a, b in zip(
        _outputs(free, obs, pilot_action), _outputs(closed, obs, pilot_action), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # the goal-free layout does not read the goal, whatever it is
    for a, b in zip(
        _outputs(free, obs.at[:, goal].set(50.0), pilot_action),
        _outputs(free, obs, pilot_action),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)

    opened = _gated(family, obs_size, 1.0)
    full = cp.to_model_layout(opened)
    assert full.full_obs is True and full.goal_gate is None
    assert np.asarray(full.policy["params"]["fc1"]["kernel"]).shape[0] == in_size
    for a, b in zip(
        _outputs(full, obs, pilot_action), _outputs(opened, obs, pilot_action), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="0 or 1"):
        cp.to_model_layout(_gated(family, obs_size, 0.5))


@pytest.mark.parametrize("sees_goal", [False, True])
def test_trainer_holds_a_gated_copilot_and_exports_its_layout(sees_goal, tmp_path):
    config = tiny(f"copilot.sees_goal={str(sees_goal).lower()}")
    state = crppo.make_trainer(config).init(jax.random.PRNGKey(0))
    assert float(state.copilot.goal_gate) == float(sees_goal)
    assert state.copilot.full_obs is True  # one shape for both: 7 obs + 2 actions
    assert state.copilot.policy["params"]["fc1"]["kernel"].shape[0] == 9
    path = cp.write_copilot(tmp_path / "copilot.npz", config, state)
    header, trees = load_model(path, "copilot")
    assert header["full_obs"] is sees_goal
    rows = 9 if sees_goal else 8
    assert trees["policy"]["params"]["fc1"]["kernel"].shape[0] == rows
    assert trees["value"]["params"]["vf_fc1"]["kernel"].shape[0] == rows
    # the file's nets compute the state's (gated) value

    loaded = sources.load_copilot_source(path, "affine")
    assert loaded.params.full_obs is sees_goal
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 7))
    pilot_action = jax.random.uniform(jax.random.PRNGKey(2), (6, 2), minval=-1, maxval=1)
    want = np.asarray(cp.value(state.copilot, obs, pilot_action))
    np.testing.assert_allclose(
        np.asarray(cp.value(loaded.params, obs, pilot_action)), want, rtol=1e-5, atol=1e-5
    )
    moved = np.asarray(cp.value(state.copilot, obs.at[:, AFFINE_GOAL].add(2.0), pilot_action))
    assert np.array_equal(moved, want) is (not sees_goal)


# ----------------------------------------------------------------------------- sweeps


def _write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_load_sweep_variants(tmp_path):
    shutil.copy(AFFINE_PRESET, tmp_path / "affine_test.yaml")
    path = _write(
        tmp_path / "sweep.yaml",
        {
            "members": ["affine_test.yaml"],
            "seeds": [0, 1],
            "set": ["ppo.clip=0.1"],
            "variants": [
                {"preset": "affine_test.yaml", "name": "gamma95", "set": ["ppo.gamma=0.95"]},
                {
                    "preset": str(AFFINE_PRESET),  # absolute paths work too
                    "name": "sighted",
                    "set": ["ppo.gamma=0.9", "copilot.sees_goal=true"],
                    "seeds": [7],
                },
            ],
        },
    )
    spec, runs = C.load_sweep(path)
    assert [v.name for v in spec.variants] == ["gamma95", "sighted"]
    names = [name for name, _ in runs]
    assert names == ["affine_test_s0", "affine_test_s1", "gamma95_s0", "gamma95_s1", "sighted_s7"]
    configs = dict(runs)
    assert [c.seed for _, c in runs] == [0, 1, 0, 1, 7]
    assert [c.ppo.gamma for _, c in runs] == [0.99, 0.99, 0.95, 0.95, 0.9]
    assert [c.copilot.sees_goal for _, c in runs] == [False] * 4 + [True]
    assert {c.ppo.clip for _, c in runs} == {0.1}  # the sweep's own set reaches every arm
    # each run is the preset with the sweep's set, the variant's set and its seed
    sets = ["ppo.clip=0.1", "ppo.gamma=0.9", "copilot.sees_goal=true", "seed=7"]
    assert configs["sighted_s7"] == C.load(AFFINE_PRESET, sets)
    assert configs["gamma95_s1"] == C.load(
        tmp_path / "affine_test.yaml", ["ppo.clip=0.1", "ppo.gamma=0.95", "seed=1"]
    )
    # overrides come after the variant's own
    _, runs = C.load_sweep(path, ["ppo.gamma=0.5"])
    assert {c.ppo.gamma for _, c in runs} == {0.5}


def _variants_file(tmp_path, *variants, members=()):
    data = {"seeds": [0], "variants": list(variants)}
    if members:
        data["members"] = list(members)
    return _write(tmp_path / "bad.yaml", data)


def test_load_sweep_variants_refuses_what_it_cannot_run(tmp_path):
    preset = str(AFFINE_PRESET)
    a = {"preset": preset, "name": "a"}
    cases = [
        # an unknown key of a variant, and an unknown key in a variant's set
        ([{"preset": preset, "nmae": "x"}], r"variants\[0\]\.nmae: unknown key"),
        ([a, {"preset": preset, "name": "b", "set": ["ppo.nope=1"]}], r"ppo\.nope"),
        # two arms of one name (also a variant named like a member's file stem)
        ([a, {"preset": preset, "name": "a", "set": ["ppo.gamma=0.9"]}], "share a name"),
        ([a, {"preset": preset, "name": "b/c"}], "must be letters"),
        ([{"preset": "", "name": "x"}], "names no preset"),
        ([{**a, "seeds": [3, 3]}], "repeats a seed"),
        # a difference outside SWEEPABLE_KEYS: refused, naming the key and both arms
        ([a, {"preset": preset, "name": "b", "set": ["ppo.epochs=3"]}], r"ppo\.epochs: sweep"),
        ([a, {"preset": preset, "name": "b", "set": ["env.n_envs=16"]}], r"env\.n_envs: sweep"),
    ]
    for variants, message in cases:
        with pytest.raises(C.ConfigError, match=message):
            C.load_sweep(_variants_file(tmp_path, *variants))
    shutil.copy(AFFINE_PRESET, tmp_path / "affine_test.yaml")
    with pytest.raises(C.ConfigError, match="share a name"):
        C.load_sweep(_variants_file(tmp_path, {"preset": preset}, members=["affine_test.yaml"]))
    with pytest.raises(C.ConfigError, match=r"ppo\.epochs.*a_s0 has 4.*b_s0 has 3"):
        C.load_sweep(
            _variants_file(tmp_path, a, {"preset": preset, "name": "b", "set": ["ppo.epochs=3"]})
        )
    # and the sweepable ones are accepted
    _, runs = C.load_sweep(
        _variants_file(
            tmp_path,
            a,
            {
                "preset": preset,
                "name": "b",
                "set": [
                    "ppo.loss_form=separate",
                    "ppo.time_limit=terminal",
                    "lagrange.init=10",
                    "pilot.shared_draws=true",
                ],
            },
        )
    )
    assert [name for name, _ in runs] == ["a_s0", "b_s0"]


def test_sweep_of_original_and_default_settings_equals_runs_alone(tmp_path):
    """Two runs that differ in ppo.loss_form, ppo.time_limit, lagrange.init and
    copilot.sees_goal, vmapped in one sweep: each equals that run trained alone (the
    comparison and tolerances of tests/test_sweep.py). Staggered starts make some
    episodes hit the time limit within the 4 updates, so the time limit matters."""
    preset = tmp_path / "tiny.yaml"
    driver = ["log.tensorboard=false", "log.progress=false", "env.stagger_start=true"]
    _write(preset, C.apply_overrides({}, TINY + driver))
    original = [
        "ppo.loss_form=separate",
        "ppo.time_limit=terminal",
        "lagrange.init=5",
        "copilot.sees_goal=true",
    ]
    path = _write(
        tmp_path / "sweep.yaml",
        {
            "seeds": [0],
            "variants": [
                {"preset": preset.name, "name": "default"},
                {"preset": preset.name, "name": "original", "set": original},
            ],
        },
    )
    _, runs = C.load_sweep(path)
    assert [name for name, _ in runs] == ["default_s0", "original_s0"]
    trainer = sweep_lib.make_sweep_trainer(runs)
    assert trainer.pilot_index == [0, 0]
    n = trainer.n_updates
    assert n == 4
    start = trainer.init(trainer.keys())
    # the precondition: an env starts within 64 steps (4 updates x 16) of the limit
    assert int(np.max(np.asarray(start.env_state.info["steps"]))) >= 200 - 64
    np.testing.assert_array_equal(np.asarray(start.copilot.goal_gate), [0.0, 1.0])
    state, metrics = trainer.run_chunk(start, n)
    assert np.all(np.asarray(metrics["episodes"]).sum(axis=1) > 0)
    for i, (name, config) in enumerate(runs):
        alone = crppo.make_trainer(config)
        alone_state, alone_metrics = alone.run_chunk(alone.init(jax.random.PRNGKey(config.seed)), n)
        for k in ("episode_return", "value_loss", "loss", "lambda", "lr"):
            np.testing.assert_allclose(
                metrics[k][i], alone_metrics[k], rtol=2e-5, atol=1e-6, err_msg=f"{name} {k}"
            )
        member = jax.tree.map(lambda x: x[i], state)  # noqa: B023
        for x, y in zip(jax.tree.leaves(member), jax.tree.leaves(alone_state), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=5e-5)
    # the runs did train differently: lambda from 20 and from 5 (frozen for 3 updates)
    np.testing.assert_allclose(metrics["lambda"][:, 0], [20.0, 5.0], rtol=1e-5)
    assert not np.allclose(metrics["value_loss"][0], metrics["value_loss"][1])
