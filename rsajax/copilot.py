"""The copilot: a residual policy and its value net on concat(normalised obs, pilot action).

`CopilotParams` carries the two flax parameter trees plus static facts (which world's
normalisation, whether the goal entries are dropped), so the contract's

    copilot_act(params, obs_raw[n, obs], pilot_action[n, act], key, deterministic)
        -> residual[n, act] in [-2, 2]

needs nothing else; the applied action is clip(pilot_action + residual, -1, 1).

The project's own copilots never see goal information: the world's GOAL_OBS_INDICES
(lunar: the pad position, index 8; drone: the target vector, 12..14) are removed from
the normalised observation. Released copilots (the paper's .pt files) saw the full
normalised observation; `load_released` builds one of those for evaluation.
Heads start at zero (mean and log-std layers), so an untrained copilot's residual has
mean 0 and std 1.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rsajax.networks import (
    GaussianPolicy,
    ValueNet,
    gaussian_log_prob,
    gaussian_sample,
)

__all__ = [
    "RESIDUAL_LIMIT",
    "CopilotParams",
    "world_family",
    "obs_spec",
    "copilot_input",
    "init_copilot",
    "policy_dist",
    "value",
    "copilot_act",
    "sample_residual",
    "apply_residual",
    "load_released",
]

RESIDUAL_LIMIT = 2.0  # the width of the action range [-1, 1]

_FAMILIES = {"lunar": "lunar", "drone": "drone", "affine": "affine"}


def world_family(world_name: str) -> str:
    """'lunar_lander_general' -> 'lunar' (the module holding normalize_obs etc.)."""
    family = world_name.split("_")[0]
    if family not in _FAMILIES:
        raise ValueError(f"no copilot observation layout for world {world_name!r}")
    return family


def obs_spec(family: str) -> tuple[Callable[[jax.Array], jax.Array], tuple[int, ...]]:
    """(normalize_obs, GOAL_OBS_INDICES) of a world family ('lunar', 'drone', 'affine')."""
    module = importlib.import_module(f"rsajax.envs.{_FAMILIES[family]}")
    return module.normalize_obs, tuple(int(i) for i in module.GOAL_OBS_INDICES)


@struct.dataclass
class CopilotParams:
    """A copilot's parameters (pytree leaves) and layout (static)."""

    policy: dict  # flax params of GaussianPolicy ({"params": {...}})
    value: dict  # flax params of ValueNet
    family: str = struct.field(pytree_node=False, default="lunar")
    full_obs: bool = struct.field(pytree_node=False, default=False)  # released: goal visible
    action_size: int = struct.field(pytree_node=False, default=2)
    hidden: tuple = struct.field(pytree_node=False, default=(128, 128))


def copilot_input(
    family: str, full_obs: bool, obs_raw: jax.Array, pilot_action: jax.Array
) -> jax.Array:
    """concat(normalised obs [goal entries removed unless full_obs], pilot action).

    obs_raw [..., obs], pilot_action [..., act] -> [..., obs - n_goal + act] (or obs + act).
    """
    normalize, goal = obs_spec(family)
    obs = normalize(obs_raw)
    if not full_obs:
        keep = np.array([i for i in range(obs_raw.shape[-1]) if i not in goal])
        obs = obs[..., keep]
    return jnp.concatenate([obs, pilot_action.astype(obs.dtype)], axis=-1).astype(jnp.float32)


def init_copilot(
    key: jax.Array,
    family: str,
    obs_size: int,
    action_size: int,
    hidden: tuple[int, ...] = (128, 128),
    full_obs: bool = False,
) -> CopilotParams:
    """Fresh copilot: torch-default hidden layers, zero-initialised Gaussian head."""
    key_pi, key_v = jax.random.split(key)
    n_goal = 0 if full_obs else len(obs_spec(family)[1])
    x = jnp.zeros((1, obs_size - n_goal + action_size), jnp.float32)
    policy = GaussianPolicy(action_size, tuple(hidden), zero_head=True).init(key_pi, x)
    value_params = ValueNet(tuple(hidden)).init(key_v, x)
    return CopilotParams(
        policy=policy,
        value=value_params,
        family=family,
        full_obs=full_obs,
        action_size=action_size,
        hidden=tuple(hidden),
    )


def policy_dist(
    params: CopilotParams, obs_raw: jax.Array, pilot_action: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(mean, log_std) of the residual's Gaussian, each [..., act] (before the [-2, 2] clip)."""
    x = copilot_input(params.family, params.full_obs, obs_raw, pilot_action)
    return GaussianPolicy(params.action_size, params.hidden, zero_head=True).apply(params.policy, x)


def value(params: CopilotParams, obs_raw: jax.Array, pilot_action: jax.Array) -> jax.Array:
    """V(obs, pilot action) [...]."""
    x = copilot_input(params.family, params.full_obs, obs_raw, pilot_action)
    return ValueNet(params.hidden).apply(params.value, x)


def sample_residual(
    params: CopilotParams, obs_raw: jax.Array, pilot_action: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Unclipped Gaussian draw and its log-probability: ([..., act], [...]).

    PPO's ratio uses the log-probability of this raw draw; the world gets it clipped."""
    mean, log_std = policy_dist(params, obs_raw, pilot_action)
    raw = gaussian_sample(key, mean, log_std)
    return raw, gaussian_log_prob(raw, mean, log_std)


def copilot_act(
    params: CopilotParams,
    obs_raw: jax.Array,
    pilot_action: jax.Array,
    key: jax.Array,
    deterministic: bool = False,
) -> jax.Array:
    """Residual [n, act] in [-2, 2]: the mean if deterministic, else a Gaussian draw."""
    mean, log_std = policy_dist(params, obs_raw, pilot_action)
    raw = mean if deterministic else gaussian_sample(key, mean, log_std)
    return jnp.clip(raw, -RESIDUAL_LIMIT, RESIDUAL_LIMIT)


def apply_residual(pilot_action: jax.Array, residual: jax.Array) -> jax.Array:
    """clip(pilot_action + residual, -1, 1)."""
    return jnp.clip(pilot_action + residual, -1.0, 1.0)


def load_released(path, family: str) -> tuple[CopilotParams, float]:
    """The paper's pretrained copilot (full obs): (CopilotParams, lambda parameter).

    `family` is 'lunar' or 'drone'. Reads the .pt through rsajax.interop.rsa.load_copilot
    (which raises CheckpointError naming the file when it is unusable).
    """
    from rsajax.interop.rsa import load_copilot

    loaded = load_copilot(path)
    policy = loaded["policy"]
    mean_kernel = np.asarray(policy["params"]["fc_mean"]["kernel"])
    action_size = int(mean_kernel.shape[1])
    hidden = (
        int(np.asarray(policy["params"]["fc1"]["kernel"]).shape[1]),
        int(np.asarray(policy["params"]["fc2"]["kernel"]).shape[1]),
    )
    params = CopilotParams(
        policy=jax.tree.map(jnp.asarray, policy),
        value=jax.tree.map(jnp.asarray, loaded["value"]),
        family=family,
        full_obs=True,
        action_size=action_size,
        hidden=hidden,
    )
    return params, float(loaded["lambda_param"])
