"""Training the diffusion copilot: the expert's goal-free (state, action) pairs, flown in our
worlds, and a jitted DDPM fit on them.

`collect_pairs` flies an expert pilot (rsajax.evaluation.rollout: all episodes at once, the
goal drawn by the world) and keeps the whole episodes that ended in a landing (`keep=
"success"`): the original kept episodes whose return showed a landing (>= 800 of its +1000
landing bonus). With `random_action_prob` p the world gets a uniform random action with
probability p per step while the label stays the expert's (the original's `randp`; its
copilots trained with p = 0).

`fit` runs Adam (gradient norm clipped) on minibatches drawn with replacement, `chunk`
steps per jitted `lax.scan` call, and returns the losses; the driver logs between chunks.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rsajax import config as config_lib
from rsajax.config import ConfigError
from rsajax.evaluation import rollout
from rsajax.models import diffusion

__all__ = ["Pairs", "collect_pairs", "fit", "DiffusionConfig", "load_config", "validate_config"]


class Pairs(NamedTuple):
    """Training data: states [N, s] (diffusion_state) and expert actions [N, a] float32."""

    states: np.ndarray
    actions: np.ndarray
    episodes: int  # episodes flown
    kept: int  # episodes kept
    success_rate: float  # of all flown episodes


def collect_pairs(
    world: Any,
    world_params: Any,
    expert: Any,
    family: str,
    n_episodes: int,
    key: jax.Array,
    *,
    keep: str = "success",
    random_action_prob: float = 0.0,
    max_steps: int = 1000,
) -> Pairs:
    """Fly `expert` for `n_episodes` episodes and return the kept episodes' pairs.

    keep: "success" (episodes that landed) or "all"."""
    if keep not in ("success", "all"):
        raise ValueError(f"keep must be 'success' or 'all', got {keep!r}")
    if not 0.0 <= float(random_action_prob) <= 1.0:
        raise ValueError(f"random_action_prob must be in [0, 1], got {random_action_prob}")
    p = float(random_action_prob)

    def explore(obs, pilot_action, k):
        # the world gets a uniform action with probability p; the label stays the expert's
        k_coin, k_action = jax.random.split(k)
        coin = jax.random.uniform(k_coin, pilot_action.shape[:1]) < p
        uniform = jax.random.uniform(k_action, pilot_action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(coin[:, None], uniform - jnp.clip(pilot_action, -1, 1), 0.0)

    size = diffusion.STATE_SIZES[family]
    result = rollout.evaluate(
        world,
        world_params,
        expert,
        explore if p > 0 else None,
        n_episodes,
        key,
        max_steps,
        record=lambda states: diffusion.diffusion_state(family, states.obs),
        record_actions=True,
    )
    first = np.asarray(diffusion.diffusion_state(family, result.initial_state.obs))
    after = np.asarray(result.trajectory)  # [n, T, s]: the state after each step
    before = np.concatenate([first[:, None, :], after[:, :-1]], axis=1)
    kept = result.success if keep == "success" else np.ones_like(result.success)
    mask = result.alive & kept[:, None]
    states = before[mask].reshape(-1, size).astype(np.float32)
    actions = np.clip(result.pilot_action[mask], -1.0, 1.0).astype(np.float32)
    return Pairs(states, actions, int(n_episodes), int(kept.sum()), float(np.mean(result.success)))


def fit(
    model: diffusion.DiffusionCopilot,
    pairs: Pairs,
    key: jax.Array,
    *,
    steps: int,
    batch_size: int,
    learning_rate: float,
    grad_clip: float,
    chunk: int = 500,
    log: Callable[[dict], None] | None = None,
) -> tuple[diffusion.DiffusionCopilot, np.ndarray]:
    """Fit the denoiser to `pairs`: (trained model, losses [steps] float32)."""
    if len(pairs.states) == 0:
        raise ValueError("no training pairs: the expert kept no episode")
    optimiser = optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(learning_rate))
    module, schedule = model.module(), model.schedule
    states, actions = jnp.asarray(pairs.states), jnp.asarray(pairs.actions)
    n = states.shape[0]

    def loss_fn(params, batch_key):
        k_idx, k_loss = jax.random.split(batch_key)
        idx = jax.random.randint(k_idx, (batch_size,), 0, n)
        return diffusion.ddpm_loss(params, module, schedule, states[idx], actions[idx], k_loss)

    def one(carry, step_key):
        params, opt_state = carry
        loss, grads = jax.value_and_grad(loss_fn)(params, step_key)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    @partial(jax.jit, static_argnums=3)
    def run_chunk(params, opt_state, chunk_key, length):
        keys = jax.random.split(chunk_key, length)
        (params, opt_state), losses = jax.lax.scan(one, (params, opt_state), keys)
        return params, opt_state, losses

    params, opt_state = model.denoiser, optimiser.init(model.denoiser)
    losses = []
    done, start = 0, time.perf_counter()
    while done < steps:
        length = min(chunk, steps - done)
        key, chunk_key = jax.random.split(key)
        params, opt_state, chunk_losses = run_chunk(params, opt_state, chunk_key, length)
        chunk_losses = np.asarray(chunk_losses)
        losses.append(chunk_losses)
        done += length
        if not np.all(np.isfinite(chunk_losses)):
            raise FloatingPointError(f"the DDPM loss became non-finite by step {done}")
        if log is not None:
            log(
                dict(
                    step=done,
                    loss=float(np.mean(chunk_losses)),
                    seconds=time.perf_counter() - start,
                )
            )
    return model.replace(denoiser=params), np.concatenate(losses)


# ------------------------------------------------------------------------ configuration


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The expert's demonstrations."""

    n_episodes: int = 4096
    """Episodes the expert flies (all at once); the kept ones are the training pairs."""
    keep: str = "success"
    """"success": only episodes that landed (the original kept returns that showed a
    landing); "all": every step of every episode."""
    random_action_prob: float = 0.0
    """Per step, the world gets a uniform random action with this probability while the
    label stays the expert's (the original's randp; its copilots used 0)."""
    max_steps: int = 1000
    """Agent steps per episode (the world's own limit is 1000)."""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The DDPM."""

    n_steps: int = 50
    """Diffusion steps T."""
    beta_start: float = 1e-4
    """The sigmoid schedule's first beta."""
    beta_end: float = 0.26
    """The sigmoid schedule's last beta."""
    hidden: tuple[int, ...] = (128, 128, 128)
    """Widths of the denoiser's time-conditioned layers."""
    gamma: float = 0.4
    """The forward-diffusion ratio stored in the model file (k = int(gamma (T - 1))); the
    evaluator's --copilot-gamma overrides it. The original used 0.4 for the lander."""


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Fitting the denoiser."""

    steps: int = 30000
    """Adam steps (the original: 30k, batch 4096)."""
    batch_size: int = 4096
    """Pairs per step, drawn with replacement."""
    learning_rate: float = 1e-3
    """Adam's step size."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    chunk: int = 500
    """Steps per jitted call (the driver logs between calls)."""


@dataclasses.dataclass(frozen=True)
class IDAConfig:
    """The IDA copilot built on the diffusion copilot (written with --ida-out)."""

    n_goals: int = 9
    """Candidate goals, evenly over the pads' span; 9 = the world's pads."""
    margin: float = 0.99
    """Intervene iff the mean sign of Q_c - Q_p over the goals exceeds this (0.99: all)."""
    critic: str = "q1"
    """"q1": the expert's first critic (as IDA); "min": the smaller of its twin critics."""
    gamma: float = 0.4
    """The diffusion copilot's gamma inside IDA."""


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """`python -m rsajax.train_diffusion`: the diffusion (and IDA) copilot of a world."""

    world: str = "lunar_lander"
    """The world the expert flies (the goal version: the world draws the pads); only
    lunar_lander for now (the reacher's expert reads a target the copilot's state lacks)."""
    expert: str = "release"
    """"release": the paper's TD3 lunar expert (also the IDA critics); or an expert model
    file (rsajax.evaluate --pilot-model takes the same)."""
    seed: int = 0
    """Seeds the expert's episodes, the denoiser's init and its minibatches."""
    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    optim: OptimConfig = OptimConfig()
    ida: IDAConfig = IDAConfig()


def validate_config(config: DiffusionConfig) -> DiffusionConfig:
    """Raise ConfigError naming the key of the first bad value."""

    def need(ok: bool, key: str, message: str) -> None:
        if not ok:
            raise ConfigError(f"{key}: {message}")

    need(config.world == "lunar_lander", "world", "only lunar_lander has a diffusion expert here")
    need(config.data.n_episodes >= 1, "data.n_episodes", "must be >= 1")
    need(config.data.keep in ("success", "all"), "data.keep", "'success' or 'all'")
    need(0.0 <= config.data.random_action_prob <= 1.0, "data.random_action_prob", "in [0, 1]")
    need(1 <= config.data.max_steps <= 1000, "data.max_steps", "in [1, 1000]")
    need(config.model.n_steps >= 2, "model.n_steps", "must be >= 2")
    need(
        0.0 < config.model.beta_start < config.model.beta_end < 1.0,
        "model.beta_start",
        "need 0 < beta_start < beta_end < 1",
    )
    need(len(config.model.hidden) >= 1 and min(config.model.hidden) >= 1, "model.hidden", "widths")
    need(0.0 <= config.model.gamma <= 1.0, "model.gamma", "in [0, 1]")
    need(0.0 <= config.ida.gamma <= 1.0, "ida.gamma", "in [0, 1]")
    for key in ("steps", "batch_size", "chunk"):
        need(getattr(config.optim, key) >= 1, f"optim.{key}", "must be >= 1")
    need(config.optim.learning_rate > 0, "optim.learning_rate", "must be > 0")
    need(config.optim.grad_clip > 0, "optim.grad_clip", "must be > 0")
    need(config.ida.n_goals >= 1, "ida.n_goals", "must be >= 1")
    need(-1.0 <= config.ida.margin < 1.0, "ida.margin", "in [-1, 1)")
    need(config.ida.critic in ("q1", "min"), "ida.critic", "'q1' or 'min'")
    return config


def load_config(path: str | Path | None, overrides: list[str] = ()) -> DiffusionConfig:
    """A YAML preset (or the defaults) plus `key.sub=value` overrides, validated."""
    data: dict = {}
    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"config file {path}: not found")
        data = config_lib.read_yaml_mapping(path, "config file")
    data = config_lib.apply_overrides(data, list(overrides), root=DiffusionConfig)
    return validate_config(config_lib._from_dict(DiffusionConfig, data))
