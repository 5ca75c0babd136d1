"""Constrained residual PPO as one jitted scan: `make_train(config) -> train(key)`.

One update = a rollout of `rollout_steps` steps in `n_envs` worlds (pilot acts, the
copilot adds its residual, the world steps with auto-reset) followed by `epochs` passes
of shuffled minibatches of the constrained PPO loss (rsajax.training.losses) and of the
Lagrange multiplier's loss. Updates are scanned; the whole run is a pure function of
the key, so it jits and vmaps over seeds.

For a driver that logs and checkpoints, `make_trainer(config)` returns

    init(key) -> TrainState
    run_chunk(train_state, n_updates) -> (train_state, metrics)   # jitted; n_updates static

and `train(key)` is `run_chunk(init(key), n_updates_total)`. Every piece of randomness
comes from the key in `TrainState`, so stopping after any chunk and continuing from the
saved state reproduces the run that never stopped, bit for bit.

Schedules are functions of the env steps taken before the update:
- warm-up (env_steps < ppo.warmup_steps): the residual is its mean (0 for the untrained,
  zero-headed copilot; forced to exactly 0), and only the value net trains;
- the multiplier stays frozen while env_steps < lagrange.start_step;
- both learning rates are multiplied by lr_decay_factor every lr_decay_every env steps.

With `n_devices` other than 1 the envs are split over several devices and the gradients
all-reduced (rsajax.training.sharding; docs/training.md, "Several devices and hosts").

The update reads top-down as module-level functions over a static `TrainSpec` (the
world, the pilot, the optimisers, the sizes; rsajax.training.spec), each pure and jittable:

    update(spec, ts)
      rollout(spec, ts, warmup)                 _rollout_step per step (scan)
      training_batch(spec, traj, v, hyper)      GAE advantages and targets, flattened
      optimise(spec, ts, data, ...)             epochs -> minibatches (scan of scans):
        copilot_loss, lagrange_step               the copilot's and the multiplier's step
        pid_step                                  lagrange.method "pid", after the epochs
    run_updates(spec, ts, n)                    updates scanned

`make_trainer` binds a spec to them (and jits `init_state` and `run_updates`). The
pilots come from rsajax.pilots.factory, the auto-resets from rsajax.envs.core.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from rsajax.config import LogConfig, TrainConfig, derived
from rsajax.envs.core import (
    any_across,
    batched_autoreset_step,
    make_reset_pool,
    pooled_autoreset_step,
)
from rsajax.models import copilot as cp
from rsajax.models import shared_control
from rsajax.models.networks import gaussian_entropy, gaussian_log_prob, gaussian_sample
from rsajax.pilots import surrogates as pilots
from rsajax.training import losses, sharding
from rsajax.training.spec import (
    METRIC_NAMES,
    Hyper,
    Trainer,
    TrainSpec,
    TrainState,
    Transition,
    _place_train_state,
    current_lambda,
    flying_pilot,
    fuel_term,
    init_state,
    lr_factor,
    make_spec,
)

__all__ = ["make_trainer", "make_train"]


# ----------------------------------------------------------------------------- rollout


class _Flight(NamedTuple):
    """What one rollout's steps share (traced values, fixed over the rollout)."""

    copilot: cp.CopilotParams
    pilot_params: Any  # the flying pilot's params
    pool: Any  # fresh env states [P, ...] (env.reset_pool), or None
    warmup: jax.Array  # [] bool: the residual is exactly 0
    bootstrap: jax.Array  # [] float32, 1: bootstrap the value through a time-limit end


def _autoreset(spec: TrainSpec, pool, pool_used, state, action):
    """The trainer's world step: every env stepped, the finished ones restarted (from
    `pool` when env.reset_pool). Returns (state, pool entries used [])."""
    world, params, axis_name = spec.world, spec.world_params, spec.axis_name
    if spec.config.env.reset_pool:
        return pooled_autoreset_step(world, state, action, params, pool, pool_used, axis_name)
    return batched_autoreset_step(world, state, action, params, axis_name), pool_used


def _rollout_step(spec: TrainSpec, flight: _Flight, carry, key):
    """One step of every env: the pilot's action (computed the step before) plus the
    copilot's residual, clipped, stepped with auto-reset (rsajax.models.shared_control.step);
    the pilot then acts on the new observation. carry = ((env_state, pilot_state,
    pilot_action [n, act], episode_return [n], episode_cost_return [n]), pool entries
    used []); returns (carry, Transition)."""
    (env_state, pilot_state, pilot_action, ep_ret, ep_cost), pool_used = carry
    pilot, copilot, axis_name = spec.pilot, flight.copilot, spec.axis_name
    k_res, k_pilot, k_reset, k_trunc = jax.random.split(key, 4)
    obs = env_state.obs
    mean, log_std = cp.policy_dist(copilot, obs, pilot_action)
    drawn = gaussian_sample(k_res, mean, log_std)
    # warm-up: the mean (0 for the zero head), and exactly 0 whatever the params
    raw = jnp.where(flight.warmup, jnp.zeros_like(mean), drawn)
    log_prob = gaussian_log_prob(raw, mean, log_std)
    value = cp.value(copilot, obs, pilot_action)
    residual = jnp.clip(raw, -cp.RESIDUAL_LIMIT, cp.RESIDUAL_LIMIT)
    world_step = functools.partial(_autoreset, spec, flight.pool, pool_used)
    (stepped, pool_used), applied, _ = shared_control.step(
        world_step, env_state, pilot_action, residual
    )
    env_reward = stepped.reward
    reward = env_reward
    if spec.config.env.fuel_term:
        reward = reward + fuel_term(applied, pilot_action)
    info = stepped.info
    terminated, truncated = info["terminated"], info["truncated"]
    done = stepped.done

    def truncation_values(_):
        # bootstrap value of the finished episode's last obs, with the pilot's
        # action there (its state before the reset); the new state is discarded
        final_obs = info["final_obs"]
        final_action, _ = pilot.act(flight.pilot_params, pilot_state, final_obs, k_trunc)
        return cp.value(copilot, final_obs, final_action) * truncated

    # ppo.time_limit "terminal" (bootstrap 0): a time-limit end is treated as a
    # crash is, nothing follows it (the original code's targets)
    bootstrap = flight.bootstrap
    trunc_value = (
        jax.lax.cond(
            any_across(jnp.any(truncated * bootstrap > 0.5), axis_name),
            truncation_values,
            lambda _: jnp.zeros_like(value),
            None,
        )
        * bootstrap
    )
    pilot_state = pilots.reset_done(pilot, pilot_state, done, k_reset, flight.pilot_params)
    next_action, pilot_state = pilot.act(flight.pilot_params, pilot_state, stepped.obs, k_pilot)
    ep_ret = ep_ret + env_reward
    ep_cost = ep_cost + reward
    transition = Transition(
        obs=obs,
        pilot_action=pilot_action,
        raw_residual=raw,
        log_prob=log_prob,
        value=value,
        reward=reward,
        env_reward=env_reward,
        terminated=terminated,
        truncated=truncated,
        truncation_value=trunc_value,
        ended_return=ep_ret * done,
        ended_cost_return=ep_cost * done,
        success=info["success"] * done,
        crash=info["crash"] * done,
        residual_norm=losses.safe_norm(residual),
    )
    carry = (
        stepped,
        pilot_state,
        next_action.astype(jnp.float32),
        ep_ret * (1.0 - done),
        ep_cost * (1.0 - done),
    )
    # each device keeps stepping its own envs (and records their transitions)
    over_envs = sharding.over_envs
    return (over_envs(spec.mesh, carry), pool_used), over_envs(spec.mesh, transition)


def rollout(spec: TrainSpec, ts: TrainState, warmup: jax.Array):
    """One update's collection: `n_steps` steps of every env.

    Returns (train state after it, Transition with leaves [n_steps, n_envs, ...],
    last_value [n_envs] V of the final observations)."""
    copilot = ts.copilot
    if spec.config.env.reset_pool:
        key, k_roll, k_pool = jax.random.split(ts.key, 3)
        pool = make_reset_pool(spec.world, spec.world_params, k_pool, spec.config.env.reset_pool)
    else:
        key, k_roll = jax.random.split(ts.key)
        pool = None
    flight = _Flight(
        copilot=copilot,
        pilot_params=flying_pilot(spec, ts.hyper),
        pool=pool,
        warmup=warmup,
        bootstrap=ts.hyper.bootstrap_time_limit,
    )
    carry = (ts.env_state, ts.pilot_state, ts.pilot_action, ts.episode_return,
             ts.episode_cost_return)  # fmt: skip
    carry, traj = jax.lax.scan(
        functools.partial(_rollout_step, spec, flight),
        (carry, jnp.zeros((), jnp.int32)),
        jax.random.split(k_roll, spec.n_steps),
    )
    (env_state, pilot_state, pilot_action, ep_ret, ep_cost), _ = carry
    last_value = cp.value(copilot, env_state.obs, pilot_action)
    ts = ts.replace(
        env_state=env_state,
        pilot_state=pilot_state,
        pilot_action=pilot_action,
        episode_return=ep_ret,
        episode_cost_return=ep_cost,
        key=key,
    )
    return ts, traj, last_value


# ----------------------------------------------------------------------------- advantages


def training_batch(spec: TrainSpec, traj: Transition, last_value: jax.Array, hyper: Hyper):
    """The rollout as PPO's data: GAE advantages and value targets (normalised when
    ppo.normalize_advantages), every field flattened to [batch, ...] (step-major)."""
    ppo = spec.ppo
    advantages, targets = losses.gae(
        traj.reward,
        traj.value,
        traj.terminated,
        traj.truncated,
        traj.truncation_value,
        last_value,
        hyper.gamma,
        ppo.gae_lambda,
    )
    if ppo.normalize_advantages:
        advantages = losses.normalize_advantages(advantages)
    flat = lambda x: x.reshape((spec.batch,) + x.shape[2:])  # noqa: E731
    return {
        "obs": flat(traj.obs),
        "pilot_action": flat(traj.pilot_action),
        "raw_residual": flat(traj.raw_residual),
        "log_prob": flat(traj.log_prob),
        "value": flat(traj.value),
        "advantage": flat(advantages),
        "target": flat(targets),
        "reward": flat(traj.reward),
        "done": flat(jnp.maximum(traj.terminated, traj.truncated)),
    }


# ----------------------------------------------------------------------------- losses


def copilot_loss(spec: TrainSpec, nets, mb: dict, lam, hyper: Hyper, goal_gate, key):
    """The constrained PPO loss of one minibatch (`mb`: `training_batch` fields [mb, ...])
    for the copilot's nets {"policy", "value"} at multiplier `lam`: (total, aux dict)."""
    ppo = spec.ppo
    copilot = cp.CopilotParams(
        policy=nets["policy"],
        value=nets["value"],
        family=spec.family,
        full_obs=True,
        action_size=spec.world.action_size,
        hidden=tuple(ppo.hidden),
        goal_gate=goal_gate,
    )
    mean, log_std = cp.policy_dist(copilot, mb["obs"], mb["pilot_action"])
    log_prob = gaussian_log_prob(mb["raw_residual"], mean, log_std)
    surrogate, clip_fraction = losses.ppo_surrogate_loss(
        log_prob, mb["log_prob"], mb["advantage"], ppo.clip
    )
    values = cp.value(copilot, mb["obs"], mb["pilot_action"])
    if ppo.clip_value_loss:
        value_loss = losses.clipped_value_loss(values, mb["value"], mb["target"], ppo.clip)
    else:
        value_loss = losses.value_loss(values, mb["target"])
    entropy = jnp.mean(gaussian_entropy(log_std))
    penalty = losses.residual_penalty(gaussian_sample(key, mean, log_std), ppo.huber_delta)
    total = losses.constrained_loss(
        penalty,
        surrogate,
        value_loss,
        entropy,
        lam,
        ppo.vf_coef,
        hyper.ent_coef,
        hyper.separate_loss > 0.5,
    )
    approx_kl = jnp.mean((jnp.exp(log_prob - mb["log_prob"]) - 1.0) - (log_prob - mb["log_prob"]))
    aux = dict(
        surrogate_loss=surrogate,
        value_loss=value_loss,
        entropy=entropy,
        penalty=penalty,
        approx_kl=approx_kl,
        clip_fraction=clip_fraction,
    )
    return total, aux


_copilot_grad = jax.value_and_grad(copilot_loss, argnums=1, has_aux=True)
_lambda_grad = jax.value_and_grad(losses.lagrange_loss)


# ----------------------------------------------------------------------------- update


class _Step(NamedTuple):
    """What every minibatch step of one update shares (traced values)."""

    hyper: Hyper
    goal_gate: jax.Array
    warmup: jax.Array  # [] bool: the policy does not train
    lambda_frozen: jax.Array  # [] bool: the multiplier does not move
    lr: jax.Array  # [] the copilot's learning rate now
    lambda_lr: jax.Array  # [] the multiplier's


def lagrange_step(spec: TrainSpec, step: _Step, lambda_param, lambda_opt_state, mb: dict):
    """The multiplier's loss on a minibatch and (lagrange.method "lagrangian", not
    frozen) its Adam step: (lambda_loss [], lambda_param [], lambda_opt_state)."""
    lambda_loss, lambda_g = _lambda_grad(
        lambda_param,
        jnp.sum(mb["reward"]),
        jnp.sum(mb["done"]),
        step.hyper.threshold,
        spec.mb_size,
    )
    if spec.lag.method != "lagrangian":
        return lambda_loss, lambda_param, lambda_opt_state
    l_updates, new_l_opt = spec.lambda_optimiser.update(lambda_g, lambda_opt_state)
    new_lambda_param = lambda_param - step.lambda_lr * l_updates
    frozen = step.lambda_frozen
    new_lambda_param = jnp.where(frozen, lambda_param, new_lambda_param)
    new_l_opt = jax.tree.map(
        lambda new, old: jnp.where(frozen, old, new), new_l_opt, lambda_opt_state
    )
    return lambda_loss, new_lambda_param, new_l_opt


def _minibatch_step(spec: TrainSpec, step: _Step, carry, xs):
    """One Adam step of the copilot and one of the multiplier on one minibatch."""
    nets, opt_state, lambda_param, lambda_opt_state = carry
    mb, key = xs
    lam = (
        losses.lagrange_multiplier(lambda_param)
        if spec.lag.method != "fixed"
        else step.hyper.lambda_init
    )
    (total, aux), grads = _copilot_grad(spec, nets, mb, lam, step.hyper, step.goal_gate, key)
    warmup = step.warmup
    # warm-up trains the value only: the policy's gradient is zeroed before the
    # clip (so it does not eat the norm budget) and its params kept as they were
    grads = {
        "policy": jax.tree.map(lambda g: jnp.where(warmup, 0.0, g), grads["policy"]),
        "value": grads["value"],
    }
    grad_norm = optax.tree.norm(grads)
    updates, new_opt_state = spec.optimiser.update(grads, opt_state, nets)
    updates = jax.tree.map(lambda u: -step.lr * u, updates)
    new_nets = optax.apply_updates(nets, updates)
    new_nets = {
        "policy": jax.tree.map(
            lambda new, old: jnp.where(warmup, old, new), new_nets["policy"], nets["policy"]
        ),
        "value": new_nets["value"],
    }
    lambda_loss, new_lambda_param, new_l_opt = lagrange_step(
        spec, step, lambda_param, lambda_opt_state, mb
    )
    out = dict(aux, loss=total, lambda_loss=lambda_loss, grad_norm=grad_norm)
    return (new_nets, new_opt_state, new_lambda_param, new_l_opt), out


def _epoch(spec: TrainSpec, step: _Step, data: dict, carry, key):
    """One pass over the shuffled batch in `n_mb` minibatches."""
    k_perm, k_mb = jax.random.split(key)
    perm = jax.random.permutation(k_perm, spec.batch)
    shape = (spec.n_mb, spec.mb_size)
    shuffled = jax.tree.map(lambda x: x[perm].reshape(shape + x.shape[1:]), data)
    # each device takes its share of every minibatch: the gradient of the mean
    # loss becomes a sum of per-device parts (an all-reduce); the minibatches
    # themselves hold the same transitions as on one device
    shuffled = sharding.over_envs(spec.mesh, shuffled, axis=1)
    return jax.lax.scan(
        functools.partial(_minibatch_step, spec, step),
        carry,
        (shuffled, jax.random.split(k_mb, spec.n_mb)),
    )


def pid_step(spec: TrainSpec, ts: TrainState, data: dict, lambda_param, lambda_frozen):
    """lagrange.method "pid": the multiplier set by a PID controller on the batch's
    constraint margin (unless frozen): (pid state, lambda_param [])."""
    lag = spec.lag
    margin = losses.constraint_margin(
        jnp.sum(data["reward"]), jnp.sum(data["done"]), ts.hyper.threshold, spec.batch
    )
    new_pid, lam = losses.pid_update(ts.pid, -margin, lag.pid_kp, lag.pid_ki, lag.pid_kd)
    lam = jnp.maximum(lam, 1e-6)
    new_param = losses.inverse_softplus(lam)
    pid = jax.tree.map(lambda new, old: jnp.where(lambda_frozen, old, new), new_pid, ts.pid)
    return pid, jnp.where(lambda_frozen, lambda_param, new_param)


def optimise(spec: TrainSpec, ts: TrainState, data: dict, warmup, lambda_frozen, lr_scale):
    """`ppo.epochs` epochs of minibatch steps on `data` (`training_batch`), then the PID
    multiplier if used: (train state, mean of each loss statistic, lr)."""
    hyper = ts.hyper
    step = _Step(
        hyper=hyper,
        goal_gate=ts.copilot.goal_gate,
        warmup=warmup,
        lambda_frozen=lambda_frozen,
        lr=hyper.lr * lr_scale,
        lambda_lr=hyper.lambda_lr * lr_scale,
    )
    key, k_epochs = jax.random.split(ts.key)
    nets = {"policy": ts.copilot.policy, "value": ts.copilot.value}
    carry = (nets, ts.opt_state, ts.lambda_param, ts.lambda_opt_state)
    carry, stats = jax.lax.scan(
        functools.partial(_epoch, spec, step, data),
        carry,
        jax.random.split(k_epochs, spec.ppo.epochs),
    )
    nets, opt_state, lambda_param, lambda_opt_state = carry
    pid = ts.pid
    if spec.lag.method == "pid":
        pid, lambda_param = pid_step(spec, ts, data, lambda_param, lambda_frozen)
    ts = ts.replace(
        copilot=ts.copilot.replace(policy=nets["policy"], value=nets["value"]),
        opt_state=opt_state,
        lambda_param=lambda_param,
        lambda_opt_state=lambda_opt_state,
        pid=pid,
        key=key,
    )
    return ts, jax.tree.map(jnp.mean, stats), step.lr


def update(spec: TrainSpec, ts: TrainState, _=None):
    """One update: rollout, advantages, epochs of minibatch steps, the multiplier.
    Returns (train state, metrics dict of [] values, METRIC_NAMES)."""
    steps_before = ts.env_steps
    warmup = steps_before < spec.ppo.warmup_steps
    lambda_frozen = steps_before < spec.lag.start_step
    lr_scale = lr_factor(spec, steps_before)
    ts, traj, last_value = rollout(spec, ts, warmup)
    data = training_batch(spec, traj, last_value, ts.hyper)
    ts, stats, lr = optimise(spec, ts, data, warmup, lambda_frozen, lr_scale)
    ts = ts.replace(update=ts.update + 1, env_steps=ts.env_steps + spec.batch)
    done = jnp.maximum(traj.terminated, traj.truncated)
    episodes = jnp.sum(done)
    per_episode = lambda x: jnp.sum(x) / jnp.maximum(episodes, 1.0)  # noqa: E731
    metrics = dict(
        stats,
        update=ts.update,
        env_steps=ts.env_steps,
        episodes=episodes,
        episode_return=per_episode(traj.ended_return),
        constraint_return=per_episode(traj.ended_cost_return),
        constraint_margin=losses.constraint_margin(
            jnp.sum(traj.reward), episodes, ts.hyper.threshold, spec.batch
        ),
        success_rate=per_episode(traj.success),
        crash_rate=per_episode(traj.crash),
        # time-limit ends: in the goal-agnostic worlds, where nothing succeeds, the one
        # way to tell a hover (the time limit) from a landing (coming to rest)
        timeout_rate=per_episode(traj.truncated),
        residual_norm=jnp.mean(traj.residual_norm),
        **{"lambda": current_lambda(spec, ts)},
        lr=lr,
        warmup=warmup.astype(jnp.float32),
        lambda_frozen=lambda_frozen.astype(jnp.float32),
    )
    return ts, {k: metrics[k] for k in METRIC_NAMES}


def _placed_update(spec: TrainSpec, ts: TrainState, _):
    ts, metrics = update(spec, _place_train_state(spec.mesh, ts))
    return _place_train_state(spec.mesh, ts), metrics


def run_updates(spec: TrainSpec, ts: TrainState, n_updates: int):
    """`n_updates` (static) updates scanned: (train state, metrics of [n_updates])."""
    return jax.lax.scan(functools.partial(_placed_update, spec), ts, None, length=n_updates)


# ----------------------------------------------------------------------------- trainer

_TRAINERS: dict = {}


def make_trainer(config: TrainConfig, pilot=None, axis_name: str | None = None) -> Trainer:
    """Build the pure `init` / `run_chunk` of a config (the pilot may be given directly).

    Trainers built from the config alone are cached on the parts of the config that
    change the computation (not total_steps or log.*), so a driver that is restarted in
    the same process (resume, tests) reuses the compiled chunk. `axis_name` names the
    outer vmap a sweep runs `run_updates` under (rsajax.sweep), so that the rollout's
    conditional work is skipped for all members at once."""
    if pilot is not None or axis_name is not None:
        return _bind(make_spec(config, pilot, axis_name))
    key = dataclasses.replace(config, total_steps=1, log=LogConfig())
    if key not in _TRAINERS:
        _TRAINERS[key] = _bind(make_spec(key))
    return _TRAINERS[key]._replace(n_updates=derived(config).n_updates)


def _bind(spec: TrainSpec) -> Trainer:
    """The functions above with `spec` bound, `init` and `run_chunk` jitted."""
    bound_run = functools.partial(run_updates, spec)
    jitted = jax.jit(bound_run, static_argnums=1)

    def run_chunk(ts: TrainState, n_updates: int):
        if int(n_updates) < 1:
            raise ValueError(f"n_updates must be >= 1, got {n_updates}")
        return jitted(ts, int(n_updates))

    return Trainer(
        init=jax.jit(functools.partial(init_state, spec)),
        run_chunk=run_chunk,
        run_updates=bound_run,
        n_updates=derived(spec.config).n_updates,
        world=spec.world,
        world_params=spec.world_params,
        pilot=spec.pilot,
        rollout=functools.partial(rollout, spec),
        spec=spec,
    )


def make_train(config: TrainConfig, pilot=None):
    """`train(key) -> (final TrainState, metrics dict of [n_updates] arrays)`, pure and
    jittable / vmappable over keys; runs the config's whole number of updates."""
    trainer = make_trainer(config, pilot)

    def train(key: jax.Array):
        return trainer.run_updates(trainer.init(key), trainer.n_updates)

    return train
