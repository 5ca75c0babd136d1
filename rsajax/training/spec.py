"""What an update of constrained residual PPO works on: the static `TrainSpec` (world,
pilot, optimisers, sizes; `make_spec`), the carried `TrainState` (`init_state`), the
per-run `Hyper` settings a sweep vmaps over, one step's `Transition`, the metric names
and the schedules (learning-rate factor, multiplier). The update itself:
rsajax.training.crppo.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rsajax.config import TrainConfig, derived
from rsajax.envs import core
from rsajax.envs import make as make_world
from rsajax.envs.core import (
    make_reset_pool,
)
from rsajax.envs.lunar import engine_powers
from rsajax.models import copilot as cp
from rsajax.pilots import factory as pilot_factory
from rsajax.pilots import surrogates as pilots
from rsajax.training import losses, sharding
from rsajax.training.sharding import env_mesh

__all__ = [
    "TrainState",
    "Hyper",
    "hyper_from_config",
    "Trainer",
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
    "timeout_rate",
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
    spec: Any = None  # the TrainSpec the functions are bound to


def make_config_world(env_cfg) -> tuple:
    """(world, params) of an `EnvConfig`: the registered world with the config's
    settings of its params applied (env.solver_unroll, closed_form_sweeps, solver_kernel),
    as the trainer steps it."""
    world, world_params = make_world(env_cfg.name)
    if env_cfg.solver_unroll != 1:  # a static field: part of the compiled program
        k = env_cfg.solver_unroll
        world_params = world_params.replace(sweep_unroll=k, position_unroll=k)
    if env_cfg.closed_form_sweeps:
        world_params = world_params.replace(closed_form_sweeps=True)
    if env_cfg.solver_kernel != "auto":
        world_params = world_params.replace(solver_kernel=env_cfg.solver_kernel)
    return world, world_params


def fuel_term(applied_action: jax.Array, pilot_action: jax.Array) -> jax.Array:
    """The lunar copilot's fuel term min(0, 0.3*(m_applied - m_pilot) + 0.03*(s_applied -
    s_pilot)) (spec-lunar.md): added to R_general, which already charges the applied
    action's fuel, it cancels any gain from saving the pilot's fuel. [n, 2] -> [n]."""

    m_app, s_app = engine_powers(applied_action)
    m_pil, s_pil = engine_powers(pilot_action)
    return jnp.minimum(0.0, 0.3 * (m_app - m_pil) + 0.03 * (s_app - s_pil))


# ----------------------------------------------------------------------------- the spec


def _adam(eps: float, max_grad_norm: float | None = None):
    parts = [] if max_grad_norm is None else [optax.clip_by_global_norm(max_grad_norm)]
    return optax.chain(*parts, optax.scale_by_adam(eps=eps))


@dataclasses.dataclass(frozen=True, eq=False)
class TrainSpec:
    """The static parts of one trainer: what the functions below close over and never
    change (the world, the pilot, the optimisers, the sizes). Built once by `make_spec`;
    the pilot's and the world's params are constants of the compiled program."""

    config: TrainConfig
    world: Any
    world_params: Any
    pilot: pilots.Pilot
    family: str  # the copilot's layout ("lunar", "drone", "affine")
    optimiser: optax.GradientTransformation  # the copilot's (policy, value) Adam
    lambda_optimiser: optax.GradientTransformation  # the multiplier's Adam
    mesh: Any  # jax.sharding.Mesh over the envs, None on one device
    axis_name: str | None  # the outer vmap of a sweep (rsajax.sweep), None alone
    n_envs: int
    n_steps: int  # ppo.rollout_steps
    batch: int  # n_envs * n_steps transitions per update
    mb_size: int  # ppo.minibatch_size
    n_mb: int  # minibatches per epoch

    @property
    def ppo(self):
        return self.config.ppo

    @property
    def lag(self):
        return self.config.lagrange


def make_spec(config: TrainConfig, pilot=None, axis_name: str | None = None) -> TrainSpec:
    """The `TrainSpec` of a config (its pilot built by rsajax.pilots.factory unless given)."""
    d = derived(config)
    world, world_params = make_config_world(config.env)
    if pilot is None:
        pilot = pilot_factory.pilot_from_config(config, world_params)
    return TrainSpec(
        config=config,
        world=world,
        world_params=world_params,
        pilot=pilot,
        family=cp.world_family(config.env.name),
        optimiser=_adam(config.ppo.adam_eps, config.ppo.max_grad_norm),
        lambda_optimiser=_adam(config.ppo.adam_eps),
        mesh=env_mesh(config),  # None on one device: no sharding constraints at all
        axis_name=axis_name,
        n_envs=config.env.n_envs,
        n_steps=config.ppo.rollout_steps,
        batch=d.batch_size,
        mb_size=config.ppo.minibatch_size,
        n_mb=d.n_minibatches,
    )


# TrainState fields whose leaves lead with the env axis [n_envs, ...] (split over devices)
_ENV_BATCHED_FIELDS = ("env_state", "pilot_state", "pilot_action", "episode_return",
                       "episode_cost_return")  # fmt: skip


def _place_train_state(mesh, ts: TrainState) -> TrainState:
    """Env-batched fields split over the devices, the rest replicated (rsajax.training.sharding)."""
    return sharding.place(mesh, ts, _ENV_BATCHED_FIELDS)


def flying_pilot(spec: TrainSpec, hyper: Hyper):
    """The params of the pilot that flies: a sweep's union pilot flies the member its
    state names; a single pilot as it is."""
    return pilots.select_member(spec.pilot, hyper.pilot_index)


def lr_factor(spec: TrainSpec, env_steps: jax.Array) -> jax.Array:
    """[] float32 multiplier of both learning rates after `env_steps` env steps."""
    n_decays = (env_steps // spec.ppo.lr_decay_every).astype(jnp.float32)
    return jnp.power(jnp.float32(spec.ppo.lr_decay_factor), n_decays)


def current_lambda(spec: TrainSpec, ts: TrainState) -> jax.Array:
    """[] float32 the multiplier the losses use now."""
    if spec.lag.method in ("lagrangian", "pid"):  # pid stores lambda's parameter too
        return losses.lagrange_multiplier(ts.lambda_param)
    return ts.hyper.lambda_init


# ----------------------------------------------------------------------------- init


def init_state(spec: TrainSpec, key: jax.Array, hyper: Hyper | None = None) -> TrainState:
    """A fresh train state; `hyper` (default: the config's) as rsajax.sweep gives it."""
    world, world_params, pilot, n_envs = spec.world, spec.world_params, spec.pilot, spec.n_envs
    hyper = hyper_from_config(spec.config) if hyper is None else hyper
    key, k_cop, k_env, k_pilot_init, k_pilot_act = jax.random.split(key, 5)
    # always the full layout, gated: runs that do and do not see the goal share a
    # shape (a sweep vmaps them together); export drops a closed gate's goal rows
    copilot = cp.init_copilot(
        k_cop, spec.family, world.observation_size, world.action_size, tuple(spec.ppo.hidden),
        True, hyper.goal_visible,
    )  # fmt: skip
    env_state = make_reset_pool(world, world_params, k_env, n_envs)
    if spec.config.env.stagger_start:
        key, k_stagger = jax.random.split(key)
        elapsed = jax.random.randint(k_stagger, (n_envs,), 0, core.time_limit(world_params))
        env_state = jax.vmap(core.with_elapsed_steps)(env_state, elapsed)
    # autoreset_step adds the finished episode's last obs; give the carry that leaf too
    env_state = env_state.replace(info={**env_state.info, "final_obs": env_state.obs})
    pilot_state = pilot.init(k_pilot_init, n_envs)
    pilot_action, pilot_state = pilot.act(
        flying_pilot(spec, hyper), pilot_state, env_state.obs, k_pilot_act
    )
    lambda_param = losses.lagrange_param_init(hyper.lambda_init)
    zeros = jnp.zeros((n_envs,), jnp.float32)
    pid_ki = spec.lag.pid_ki if spec.lag.pid_ki > 0 else 1.0
    ts = TrainState(
        copilot=copilot,
        opt_state=spec.optimiser.init({"policy": copilot.policy, "value": copilot.value}),
        lambda_param=lambda_param,
        lambda_opt_state=spec.lambda_optimiser.init(lambda_param),
        pid=losses.pid_init(hyper.lambda_init, pid_ki),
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
    return _place_train_state(spec.mesh, ts)
