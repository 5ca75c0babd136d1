"""The copilot: a residual policy and its value net on concat(normalised obs, pilot action).

`CopilotParams` carries the two flax parameter trees plus static facts (which world's
normalisation, whether the goal entries are dropped), so the contract's

    copilot_act(params, obs_raw[n, obs], pilot_action[n, act], key, deterministic)
        -> residual[n, act] in [-2, 2]

needs nothing else; the applied action is clip(pilot_action + residual, -1, 1).

By default the project's own copilots never see goal information: the world's
GOAL_OBS_INDICES (lunar: the pad position, index 8; drone: the target vector, 12..14) are
removed from the normalised observation (a "goal-free" layout, `full_obs=False`).
Released copilots (the paper's .pt files) saw the full normalised observation, and so
does a copilot trained with `copilot.sees_goal: true` (`full_obs=True`); `load_released`
builds one of the former for evaluation.

The trainer holds every copilot in the full layout with a `goal_gate` leaf (1: the goal
entries pass, 0: they are zeroed after normalisation, i.e. held at the mean), so that
copilots that do and do not see the goal share one shape and can be vmapped together in
a sweep. A gated-off full copilot computes exactly the function of the goal-free copilot
with the goal rows of its first layers removed (`to_model_layout` does that on export).
Heads start at zero (mean and log-std layers), so an untrained copilot's residual has
mean 0 and std 1.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rsajax import config as config_lib
from rsajax.io import checkpoints as ckpt
from rsajax.io.model_files import save_model
from rsajax.io.release import load_copilot
from rsajax.models.networks import (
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
    "to_model_layout",
    "to_gated",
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
    # [] float32 or None; with full_obs, 0 zeroes the normalised goal entries (the
    # trainer's goal-blind copilots), 1 lets them pass; None: no gate (model files)
    goal_gate: jax.Array | None = None


def copilot_input(
    family: str,
    full_obs: bool,
    obs_raw: jax.Array,
    pilot_action: jax.Array,
    goal_gate: jax.Array | None = None,
) -> jax.Array:
    """concat(normalised obs [goal entries removed unless full_obs], pilot action).

    obs_raw [..., obs], pilot_action [..., act] -> [..., obs - n_goal + act] (or obs + act).
    With full_obs and a `goal_gate` ([] float, 0 or 1) the normalised goal entries are
    multiplied by the gate: 0 holds them at the normalisation mean.
    """
    normalize, goal = obs_spec(family)
    obs = normalize(obs_raw)
    if not full_obs:
        keep = np.array([i for i in range(obs_raw.shape[-1]) if i not in goal])
        obs = obs[..., keep]
    elif goal_gate is not None and goal:
        gate = np.ones((obs_raw.shape[-1],), np.float32)
        gate[list(goal)] = 0.0
        is_goal = jnp.asarray(gate == 0.0)
        obs = jnp.where(is_goal, obs * jnp.asarray(goal_gate, obs.dtype), obs)
    return jnp.concatenate([obs, pilot_action.astype(obs.dtype)], axis=-1).astype(jnp.float32)


def init_copilot(
    key: jax.Array,
    family: str,
    obs_size: int,
    action_size: int,
    hidden: tuple[int, ...] = (128, 128),
    full_obs: bool = False,
    goal_gate: jax.Array | None = None,
) -> CopilotParams:
    """Fresh copilot: torch-default hidden layers, zero-initialised Gaussian head.

    `goal_gate` (with full_obs) gives the gated full layout the trainer uses."""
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
        goal_gate=None if goal_gate is None else jnp.asarray(goal_gate, jnp.float32),
    )


def policy_dist(
    params: CopilotParams, obs_raw: jax.Array, pilot_action: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(mean, log_std) of the residual's Gaussian, each [..., act] (before the [-2, 2] clip)."""
    x = copilot_input(params.family, params.full_obs, obs_raw, pilot_action, params.goal_gate)
    return GaussianPolicy(params.action_size, params.hidden, zero_head=True).apply(params.policy, x)


def value(params: CopilotParams, obs_raw: jax.Array, pilot_action: jax.Array) -> jax.Array:
    """V(obs, pilot action) [...]."""
    x = copilot_input(params.family, params.full_obs, obs_raw, pilot_action, params.goal_gate)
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

    `family` is 'lunar' or 'drone'. Reads the .pt through rsajax.io.release.load_copilot
    (which raises CheckpointError naming the file when it is unusable).
    """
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


def to_model_layout(params: CopilotParams) -> CopilotParams:
    """The copilot as a model file stores it: no gate. A gated full copilot (the trainer's)
    becomes the full layout if its gate is open (1) and the goal-free layout if it is
    closed (0): the goal rows of both first layers (`fc1`, `vf_fc1`) are removed, which
    computes the same function, since a closed gate feeds those rows exactly 0.
    Ungated copilots are returned as they are. Host (numpy) or device arrays alike."""
    if params.goal_gate is None:
        return params
    gate = float(np.asarray(params.goal_gate))
    if gate not in (0.0, 1.0):
        raise ValueError(f"goal_gate must be 0 or 1 to export a copilot, got {gate}")
    if not params.full_obs:
        raise ValueError("goal_gate is only meaningful for a full-observation copilot")
    if gate == 1.0:
        return params.replace(goal_gate=None)
    _, goal = obs_spec(params.family)
    if not goal:
        return params.replace(goal_gate=None, full_obs=False)

    def drop_rows(tree: dict, layer: str) -> dict:
        layers = dict(tree["params"])
        first = dict(layers[layer])
        kernel = np.asarray(first["kernel"])
        keep = np.array([i for i in range(kernel.shape[0]) if i not in goal])
        first["kernel"] = kernel[keep]
        layers[layer] = first
        return {**tree, "params": layers}

    return params.replace(
        policy=drop_rows(params.policy, "fc1"),
        value=drop_rows(params.value, "vf_fc1"),
        full_obs=False,
        goal_gate=None,
    )


def to_gated(params: CopilotParams) -> CopilotParams:
    """The inverse of `to_model_layout`: any copilot in the trainer's gated full layout, so
    that copilots of both layouts stack into one pytree (a vmapped evaluation). A full
    copilot gets gate 1; a goal-free one gets zero rows for the goal inputs and gate 0
    (the same function: a closed gate feeds those rows 0)."""
    if params.goal_gate is not None:
        return params
    if params.full_obs:
        return params.replace(goal_gate=jnp.float32(1.0))
    _, goal = obs_spec(params.family)

    def insert_rows(tree: dict, layer: str) -> dict:
        layers = dict(tree["params"])
        first = dict(layers[layer])
        kernel = jnp.asarray(first["kernel"])
        n_in = kernel.shape[0] + len(goal)
        rows = [i for i in range(n_in) if i not in goal]
        first["kernel"] = (
            jnp.zeros((n_in, kernel.shape[1]), kernel.dtype).at[jnp.asarray(rows)].set(kernel)
        )
        layers[layer] = first
        return {**tree, "params": layers}

    return params.replace(
        policy=insert_rows(params.policy, "fc1"),
        value=insert_rows(params.value, "vf_fc1") if params.value else params.value,
        full_obs=True,
        goal_gate=jnp.float32(0.0),
    )


# ------------------------------------------------------------------ the copilot's file


def copilot_header(config, state, extra: dict | None = None) -> dict:
    """The model-file header of the copilot in train `state` trained with `config`."""

    lam = float(np.logaddexp(0.0, float(np.asarray(state.lambda_param))))  # softplus
    layout = to_model_layout(state.copilot)
    header = {
        "kind": "copilot",
        "world": world_family(config.env.name),
        "trained_in": config.env.name,
        # the copilot's input layout: the goal entries are among its inputs or not
        "full_obs": bool(layout.full_obs),
        "env_steps": int(np.asarray(state.env_steps)),
        "update": int(np.asarray(state.update)),
        "lambda": lam,
        "config": config_lib.to_dict(config),
        "git_commit": ckpt.git_commit(),
        "versions": ckpt.versions(),
    }
    header.update(extra or {})
    return header


def write_copilot(
    path: str | Path, config, state, extra: dict | None = None, replace: bool = False
) -> Path:
    """Write the copilot of train `state` to model file `path`.

    Refuses to overwrite unless `replace` (the training driver's own RUN/copilot.npz,
    replaced atomically so a reader never sees half a file)."""

    # only what the file holds comes to the host: the copilot and three scalars, all
    # replicated (the env-batched state may be split over several processes' devices)
    host = state.replace(
        copilot=jax.device_get(state.copilot),
        lambda_param=np.asarray(state.lambda_param),
        env_steps=np.asarray(state.env_steps),
        update=np.asarray(state.update),
    )
    layout = to_model_layout(host.copilot)  # a closed goal gate: the goal rows dropped
    trees = {
        "policy": jax.tree.map(np.asarray, layout.policy),
        "value": jax.tree.map(np.asarray, layout.value),
    }
    header = copilot_header(config, host, extra)
    return save_model(Path(path), header, trees, overwrite=replace)
