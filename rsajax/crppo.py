"""Constrained residual PPO as one jitted scan: `make_train(config) -> train(key)`.

One update = a rollout of `rollout_steps` steps in `n_envs` worlds (pilot acts, the
copilot adds its residual, the world steps with auto-reset) followed by `epochs` passes
of shuffled minibatches of the constrained PPO loss (rsajax.losses) and of the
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
all-reduced (the "devices" section below; docs/training.md, "Several devices and hosts").
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rsajax import copilot as cp
from rsajax import losses, pilot_factory, pilots, sharding
from rsajax.config import LogConfig, TrainConfig, derived
from rsajax.envs import core
from rsajax.envs import make as make_world
from rsajax.envs.core import (
    any_across,
    batched_autoreset_step,
    make_reset_pool,
    pooled_autoreset_step,
)
from rsajax.networks import gaussian_entropy, gaussian_log_prob, gaussian_sample
from rsajax.sharding import env_mesh

__all__ = [
    "TrainState",
    "Hyper",
    "hyper_from_config",
    "Trainer",
    "make_trainer",
    "make_train",
    "make_config_world",
    "fuel_term",
    "METRIC_NAMES",
]


@struct.dataclass
class Hyper:
    """The settings that may differ between the members of one vmapped sweep
    (`rsajax.sweep`). They live in the train state, so `jax.vmap` over states gives each
    member its own; a single run holds its config's values. Every field is a scalar []."""

    threshold: jax.Array  # float32, lagrange.threshold (d)
    lambda_lr: jax.Array  # float32, lagrange.lr
    lr: jax.Array  # float32, ppo.lr
    ent_coef: jax.Array  # float32, ppo.ent_coef
    pilot_index: jax.Array  # int32, the member of a union pilot that flies (0: one pilot)
    gamma: jax.Array  # float32, ppo.gamma
    lambda_init: jax.Array  # float32, lagrange.init
    bootstrap_time_limit: jax.Array  # float32, 1: ppo.time_limit "bootstrap", 0: "terminal"
    separate_loss: jax.Array  # float32, 1: ppo.loss_form "separate", 0: "scaled"
    goal_visible: jax.Array  # float32, 1: copilot.sees_goal (the copilot's goal gate)


def hyper_from_config(config: TrainConfig, pilot_index: int = 0) -> Hyper:
    """The `Hyper` of one config (`pilot_index` picks its pilot in a sweep's union)."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Hyper(
        threshold=f32(config.lagrange.threshold),
        lambda_lr=f32(config.lagrange.lr),
        lr=f32(config.ppo.lr),
        ent_coef=f32(config.ppo.ent_coef),
        pilot_index=jnp.asarray(pilot_index, jnp.int32),
        gamma=f32(config.ppo.gamma),
        lambda_init=f32(config.lagrange.init),
        bootstrap_time_limit=f32(config.ppo.time_limit == "bootstrap"),
        separate_loss=f32(config.ppo.loss_form == "separate"),
        goal_visible=f32(config.copilot.sees_goal),
    )


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree; leaves float32/int32/uint32)."""

    copilot: cp.CopilotParams
    opt_state: Any  # optax state of the copilot's (policy, value) Adam
    lambda_param: jax.Array  # [] float32, lambda = softplus(lambda_param)
    lambda_opt_state: Any  # optax state of the multiplier's Adam
    pid: losses.PIDState  # used by lagrange.method == "pid"
    env_state: Any  # batched world State, leaves [n_envs, ...]
    pilot_state: Any  # leaves [n_envs, ...]
    pilot_action: jax.Array  # [n_envs, act] the pilot's action for env_state.obs
    episode_return: jax.Array  # [n_envs] running sum of the world's reward (R_general)
    episode_cost_return: jax.Array  # [n_envs] running sum of the copilot's reward
    key: jax.Array  # [2] uint32
    update: jax.Array  # [] int32 updates done
    env_steps: jax.Array  # [] int32 env steps taken (all envs)
    hyper: Hyper  # the settings a sweep varies (the config's own in a single run)


class Transition(NamedTuple):
    obs: jax.Array  # [n, obs]
    pilot_action: jax.Array  # [n, act]
    raw_residual: jax.Array  # [n, act] unclipped Gaussian draw (the PPO action)
    log_prob: jax.Array  # [n]
    value: jax.Array  # [n]
    reward: jax.Array  # [n] the copilot's reward (R_general + fuel term)
    env_reward: jax.Array  # [n] the world's reward (R_general)
    terminated: jax.Array  # [n]
    truncated: jax.Array  # [n]
    truncation_value: jax.Array  # [n] V(final obs) where truncated, else 0
    ended_return: jax.Array  # [n] episode return of R_general where an episode ended
    ended_cost_return: jax.Array  # [n] episode return of the copilot's reward
    success: jax.Array  # [n] flags of the ended episode (0 where none ended)
    crash: jax.Array  # [n]
    residual_norm: jax.Array  # [n] ||clipped residual||


METRIC_NAMES = (
    "update",
    "env_steps",
    "episodes",
    "episode_return",
    "constraint_return",
    "constraint_margin",
    "success_rate",
    "crash_rate",
    "residual_norm",
    "lambda",
    "lr",
    "warmup",
    "lambda_frozen",
    "loss",
    "surrogate_loss",
    "value_loss",
    "entropy",
    "penalty",
    "lambda_loss",
    "approx_kl",
    "clip_fraction",
    "grad_norm",
)


class Trainer(NamedTuple):
    """`init(key) -> TrainState`; `run_chunk(state, n_updates) -> (state, metrics)`,
    metrics a dict of [n_updates] arrays (METRIC_NAMES); `n_updates` total for the config;
    `rollout(state, warmup) -> (state, Transition [rollout_steps, n_envs], last_value
    [n_envs])`, one update's collection alone (not jitted)."""

    init: Any
    run_chunk: Any
    run_updates: Any  # the same, not jitted (for composing under an outer jit / vmap)
    n_updates: int
    world: Any
    world_params: Any
    pilot: Any
    rollout: Any = None


def make_config_world(env_cfg) -> tuple:
    """(world, params) of an `EnvConfig`: the registered world with the config's
    settings of its params applied (env.solver_unroll), as the trainer steps it."""
    world, world_params = make_world(env_cfg.name)
    if env_cfg.solver_unroll != 1:  # a static field: part of the compiled program
        k = env_cfg.solver_unroll
        world_params = world_params.replace(sweep_unroll=k, position_unroll=k)
    return world, world_params


def fuel_term(applied_action: jax.Array, pilot_action: jax.Array) -> jax.Array:
    """The lunar copilot's fuel term min(0, 0.3*(m_applied - m_pilot) + 0.03*(s_applied -
    s_pilot)) (spec-lunar.md): added to R_general, which already charges the applied
    action's fuel, it cancels any gain from saving the pilot's fuel. [n, 2] -> [n]."""
    from rsajax.envs.lunar import engine_powers

    m_app, s_app = engine_powers(applied_action)
    m_pil, s_pil = engine_powers(pilot_action)
    return jnp.minimum(0.0, 0.3 * (m_app - m_pil) + 0.03 * (s_app - s_pil))


# ----------------------------------------------------------------------------- trainer


def _adam(eps: float, max_grad_norm: float | None = None):
    parts = [] if max_grad_norm is None else [optax.clip_by_global_norm(max_grad_norm)]
    return optax.chain(*parts, optax.scale_by_adam(eps=eps))


# TrainState fields whose leaves lead with the env axis [n_envs, ...] (split over devices)
_ENV_BATCHED_FIELDS = ("env_state", "pilot_state", "pilot_action", "episode_return",
                       "episode_cost_return")  # fmt: skip


def _place_train_state(mesh, ts: TrainState) -> TrainState:
    """Env-batched fields split over the devices, the rest replicated (rsajax.sharding)."""
    return sharding.place(mesh, ts, _ENV_BATCHED_FIELDS)


_TRAINERS: dict = {}


def make_trainer(config: TrainConfig, pilot=None, axis_name: str | None = None) -> Trainer:
    """Build the pure `init` / `run_chunk` of a config (the pilot may be given directly).

    Trainers built from the config alone are cached on the parts of the config that
    change the computation (not total_steps or log.*), so a driver that is restarted in
    the same process (resume, tests) reuses the compiled chunk. `axis_name` names the
    outer vmap a sweep runs `run_updates` under (rsajax.sweep), so that the rollout's
    conditional work is skipped for all members at once."""
    if pilot is not None or axis_name is not None:
        return _build_trainer(config, pilot, axis_name)
    core = dataclasses.replace(config, total_steps=1, log=LogConfig())
    if core not in _TRAINERS:
        _TRAINERS[core] = _build_trainer(core, None)
    return _TRAINERS[core]._replace(n_updates=derived(config).n_updates)


def _build_trainer(config: TrainConfig, pilot, axis_name: str | None = None) -> Trainer:
    d = derived(config)
    ppo, lag, env_cfg = config.ppo, config.lagrange, config.env
    n_envs, n_steps = env_cfg.n_envs, ppo.rollout_steps
    batch, mb_size, n_mb = d.batch_size, ppo.minibatch_size, d.n_minibatches
    world, world_params = make_config_world(env_cfg)
    family = cp.world_family(env_cfg.name)
    if pilot is None:
        pilot = pilot_factory.pilot_from_config(config, world_params)
    obs_size, act_size = world.observation_size, world.action_size
    mesh = env_mesh(config)  # None on one device: no sharding constraints at all
    optimiser = _adam(ppo.adam_eps, ppo.max_grad_norm)
    lambda_optimiser = _adam(ppo.adam_eps)

    def v_step(state, action):
        return batched_autoreset_step(world, state, action, world_params, axis_name)

    def lr_factor(env_steps):
        n_decays = (env_steps // ppo.lr_decay_every).astype(jnp.float32)
        return jnp.power(jnp.float32(ppo.lr_decay_factor), n_decays)

    def pilot_params(hyper: Hyper):
        # a sweep's union pilot flies the member its state names; one pilot as it is
        return pilots.select_member(pilot, hyper.pilot_index)

    def init(key: jax.Array, hyper: Hyper | None = None) -> TrainState:
        """A fresh train state; `hyper` (default: the config's) as rsajax.sweep gives it."""
        hyper = hyper_from_config(config) if hyper is None else hyper
        key, k_cop, k_env, k_pilot_init, k_pilot_act = jax.random.split(key, 5)
        # always the full layout, gated: runs that do and do not see the goal share a
        # shape (a sweep vmaps them together); export drops a closed gate's goal rows
        copilot = cp.init_copilot(
            k_cop, family, obs_size, act_size, tuple(ppo.hidden), True, hyper.goal_visible
        )
        env_state = make_reset_pool(world, world_params, k_env, n_envs)
        if env_cfg.stagger_start:
            key, k_stagger = jax.random.split(key)
            elapsed = jax.random.randint(k_stagger, (n_envs,), 0, core.time_limit(world_params))
            env_state = jax.vmap(core.with_elapsed_steps)(env_state, elapsed)
        # autoreset_step adds the finished episode's last obs; give the carry that leaf too
        env_state = env_state.replace(info={**env_state.info, "final_obs": env_state.obs})
        pilot_state = pilot.init(k_pilot_init, n_envs)
        pilot_action, pilot_state = pilot.act(
            pilot_params(hyper), pilot_state, env_state.obs, k_pilot_act
        )
        lambda_param = losses.lagrange_param_init(hyper.lambda_init)
        zeros = jnp.zeros((n_envs,), jnp.float32)
        ts = TrainState(
            copilot=copilot,
            opt_state=optimiser.init({"policy": copilot.policy, "value": copilot.value}),
            lambda_param=lambda_param,
            lambda_opt_state=lambda_optimiser.init(lambda_param),
            pid=losses.pid_init(hyper.lambda_init, lag.pid_ki if lag.pid_ki > 0 else 1.0),
            env_state=env_state,
            pilot_state=pilot_state,
            pilot_action=pilot_action.astype(jnp.float32),
            episode_return=zeros,
            episode_cost_return=zeros,
            key=key,
            update=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            hyper=hyper,
        )
        return _place_train_state(mesh, ts)

    def current_lambda(ts: TrainState) -> jax.Array:
        if lag.method in ("lagrangian", "pid"):  # pid stores lambda's parameter too
            return losses.lagrange_multiplier(ts.lambda_param)
        return ts.hyper.lambda_init

    # ---------------------------------------------------------------- rollout

    def rollout(ts: TrainState, warmup: jax.Array):
        copilot = ts.copilot
        flying_pilot = pilot_params(ts.hyper)
        if env_cfg.reset_pool:
            key, k_roll, k_pool = jax.random.split(ts.key, 3)
            pool = make_reset_pool(world, world_params, k_pool, env_cfg.reset_pool)
        else:
            key, k_roll = jax.random.split(ts.key)

        def one_step(carry, key):
            (env_state, pilot_state, pilot_action, ep_ret, ep_cost), pool_used = carry
            k_res, k_pilot, k_reset, k_trunc = jax.random.split(key, 4)
            obs = env_state.obs
            mean, log_std = cp.policy_dist(copilot, obs, pilot_action)
            drawn = gaussian_sample(k_res, mean, log_std)
            # warm-up: the mean (0 for the zero head), and exactly 0 whatever the params
            raw = jnp.where(warmup, jnp.zeros_like(mean), drawn)
            log_prob = gaussian_log_prob(raw, mean, log_std)
            value = cp.value(copilot, obs, pilot_action)
            residual = jnp.clip(raw, -cp.RESIDUAL_LIMIT, cp.RESIDUAL_LIMIT)
            applied = cp.apply_residual(pilot_action, residual)
            if env_cfg.reset_pool:
                stepped, pool_used = pooled_autoreset_step(
                    world, env_state, applied, world_params, pool, pool_used, axis_name
                )
            else:
                stepped = v_step(env_state, applied)
            env_reward = stepped.reward
            reward = env_reward
            if env_cfg.fuel_term:
                reward = reward + fuel_term(applied, pilot_action)
            info = stepped.info
            terminated, truncated = info["terminated"], info["truncated"]
            done = stepped.done

            def truncation_values(_):
                # bootstrap value of the finished episode's last obs, with the pilot's
                # action there (its state before the reset); the new state is discarded
                final_obs = info["final_obs"]
                final_action, _ = pilot.act(flying_pilot, pilot_state, final_obs, k_trunc)
                return cp.value(copilot, final_obs, final_action) * truncated

            # ppo.time_limit "terminal" (bootstrap 0): a time-limit end is treated as a
            # crash is, nothing follows it (the original code's targets)
            bootstrap = ts.hyper.bootstrap_time_limit
            trunc_value = (
                jax.lax.cond(
                    any_across(jnp.any(truncated * bootstrap > 0.5), axis_name),
                    truncation_values,
                    lambda _: jnp.zeros_like(value),
                    None,
                )
                * bootstrap
            )
            pilot_state = pilots.reset_done(pilot, pilot_state, done, k_reset, flying_pilot)
            next_action, pilot_state = pilot.act(flying_pilot, pilot_state, stepped.obs, k_pilot)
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
            return (over_envs(mesh, carry), pool_used), over_envs(mesh, transition)

        carry = (ts.env_state, ts.pilot_state, ts.pilot_action, ts.episode_return,
                 ts.episode_cost_return)  # fmt: skip
        carry, traj = jax.lax.scan(
            one_step, (carry, jnp.zeros((), jnp.int32)), jax.random.split(k_roll, n_steps)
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

    # ---------------------------------------------------------------- losses

    def copilot_loss(nets, mb, lam, hyper, goal_gate, key):
        copilot = cp.CopilotParams(
            policy=nets["policy"],
            value=nets["value"],
            family=family,
            full_obs=True,
            action_size=act_size,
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
        approx_kl = jnp.mean(
            (jnp.exp(log_prob - mb["log_prob"]) - 1.0) - (log_prob - mb["log_prob"])
        )
        aux = dict(
            surrogate_loss=surrogate,
            value_loss=value_loss,
            entropy=entropy,
            penalty=penalty,
            approx_kl=approx_kl,
            clip_fraction=clip_fraction,
        )
        return total, aux

    copilot_grad = jax.value_and_grad(copilot_loss, has_aux=True)
    lambda_grad = jax.value_and_grad(losses.lagrange_loss)

    def optimise(ts: TrainState, traj: Transition, last_value, warmup, lambda_frozen, lr_scale):
        advantages, targets = losses.gae(
            traj.reward,
            traj.value,
            traj.terminated,
            traj.truncated,
            traj.truncation_value,
            last_value,
            ts.hyper.gamma,
            ppo.gae_lambda,
        )
        if ppo.normalize_advantages:
            advantages = losses.normalize_advantages(advantages)
        flat = lambda x: x.reshape((batch,) + x.shape[2:])  # noqa: E731
        data = {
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
        hyper = ts.hyper
        goal_gate = ts.copilot.goal_gate
        lr = hyper.lr * lr_scale
        lambda_lr = hyper.lambda_lr * lr_scale

        def minibatch_step(carry, xs):
            nets, opt_state, lambda_param, lambda_opt_state = carry
            mb, key = xs
            lam = (
                losses.lagrange_multiplier(lambda_param)
                if lag.method != "fixed"
                else hyper.lambda_init
            )
            (total, aux), grads = copilot_grad(nets, mb, lam, hyper, goal_gate, key)
            # warm-up trains the value only: the policy's gradient is zeroed before the
            # clip (so it does not eat the norm budget) and its params kept as they were
            grads = {
                "policy": jax.tree.map(lambda g: jnp.where(warmup, 0.0, g), grads["policy"]),
                "value": grads["value"],
            }
            grad_norm = optax.tree.norm(grads)
            updates, new_opt_state = optimiser.update(grads, opt_state, nets)
            updates = jax.tree.map(lambda u: -lr * u, updates)
            new_nets = optax.apply_updates(nets, updates)
            new_nets = {
                "policy": jax.tree.map(
                    lambda new, old: jnp.where(warmup, old, new), new_nets["policy"], nets["policy"]
                ),
                "value": new_nets["value"],
            }
            lambda_loss, lambda_g = lambda_grad(
                lambda_param,
                jnp.sum(mb["reward"]),
                jnp.sum(mb["done"]),
                hyper.threshold,
                mb_size,
            )
            if lag.method == "lagrangian":
                l_updates, new_l_opt = lambda_optimiser.update(lambda_g, lambda_opt_state)
                new_lambda_param = lambda_param - lambda_lr * l_updates
                frozen = lambda_frozen
                new_lambda_param = jnp.where(frozen, lambda_param, new_lambda_param)
                new_l_opt = jax.tree.map(
                    lambda new, old: jnp.where(frozen, old, new), new_l_opt, lambda_opt_state
                )
            else:
                new_lambda_param, new_l_opt = lambda_param, lambda_opt_state
            out = dict(aux, loss=total, lambda_loss=lambda_loss, grad_norm=grad_norm)
            return (new_nets, new_opt_state, new_lambda_param, new_l_opt), out

        def epoch(carry, key):
            k_perm, k_mb = jax.random.split(key)
            perm = jax.random.permutation(k_perm, batch)
            shuffled = jax.tree.map(lambda x: x[perm].reshape((n_mb, mb_size) + x.shape[1:]), data)
            # each device takes its share of every minibatch: the gradient of the mean
            # loss becomes a sum of per-device parts (an all-reduce); the minibatches
            # themselves hold the same transitions as on one device
            shuffled = sharding.over_envs(mesh, shuffled, axis=1)
            return jax.lax.scan(minibatch_step, carry, (shuffled, jax.random.split(k_mb, n_mb)))

        key, k_epochs = jax.random.split(ts.key)
        nets = {"policy": ts.copilot.policy, "value": ts.copilot.value}
        carry = (nets, ts.opt_state, ts.lambda_param, ts.lambda_opt_state)
        carry, stats = jax.lax.scan(epoch, carry, jax.random.split(k_epochs, ppo.epochs))
        nets, opt_state, lambda_param, lambda_opt_state = carry
        pid = ts.pid
        if lag.method == "pid":
            margin = losses.constraint_margin(
                jnp.sum(data["reward"]), jnp.sum(data["done"]), hyper.threshold, batch
            )
            new_pid, lam = losses.pid_update(pid, -margin, lag.pid_kp, lag.pid_ki, lag.pid_kd)
            lam = jnp.maximum(lam, 1e-6)
            new_param = losses.inverse_softplus(lam)
            pid = jax.tree.map(lambda new, old: jnp.where(lambda_frozen, old, new), new_pid, pid)
            lambda_param = jnp.where(lambda_frozen, lambda_param, new_param)
        ts = ts.replace(
            copilot=ts.copilot.replace(policy=nets["policy"], value=nets["value"]),
            opt_state=opt_state,
            lambda_param=lambda_param,
            lambda_opt_state=lambda_opt_state,
            pid=pid,
            key=key,
        )
        return ts, jax.tree.map(jnp.mean, stats), lr

    # ---------------------------------------------------------------- one update

    def update(ts: TrainState, _):
        steps_before = ts.env_steps
        warmup = steps_before < ppo.warmup_steps
        lambda_frozen = steps_before < lag.start_step
        lr_scale = lr_factor(steps_before)
        ts, traj, last_value = rollout(ts, warmup)
        ts, stats, lr = optimise(ts, traj, last_value, warmup, lambda_frozen, lr_scale)
        ts = ts.replace(update=ts.update + 1, env_steps=ts.env_steps + batch)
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
                jnp.sum(traj.reward), episodes, ts.hyper.threshold, batch
            ),
            success_rate=per_episode(traj.success),
            crash_rate=per_episode(traj.crash),
            residual_norm=jnp.mean(traj.residual_norm),
            **{"lambda": current_lambda(ts)},
            lr=lr,
            warmup=warmup.astype(jnp.float32),
            lambda_frozen=lambda_frozen.astype(jnp.float32),
        )
        return ts, {k: metrics[k] for k in METRIC_NAMES}

    def placed_update(ts: TrainState, _):
        ts, metrics = update(_place_train_state(mesh, ts), None)
        return _place_train_state(mesh, ts), metrics

    def run_updates(ts: TrainState, n_updates: int):
        return jax.lax.scan(placed_update, ts, None, length=n_updates)

    jitted = jax.jit(run_updates, static_argnums=1)

    def run_chunk(ts: TrainState, n_updates: int):
        if int(n_updates) < 1:
            raise ValueError(f"n_updates must be >= 1, got {n_updates}")
        return jitted(ts, int(n_updates))

    return Trainer(
        init=jax.jit(init),
        run_chunk=run_chunk,
        run_updates=run_updates,
        n_updates=d.n_updates,
        world=world,
        world_params=world_params,
        pilot=pilot,
        rollout=rollout,
    )


def make_train(config: TrainConfig, pilot=None):
    """`train(key) -> (final TrainState, metrics dict of [n_updates] arrays)`, pure and
    jittable / vmappable over keys; runs the config's whole number of updates."""
    trainer = make_trainer(config, pilot)

    def train(key: jax.Array):
        return trainer.run_updates(trainer.init(key), trainer.n_updates)

    return train
