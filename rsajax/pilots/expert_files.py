"""The expert model files: the policy input of each world's expert, writing and reading
the files (kind "expert", a `TanhPolicy`), and flying one as a deterministic pilot.

Nothing here imports Brax: the pilot factory reads experts without the trainer
(rsajax.pilots.expert_training).

Model file (kind ``"expert"``): header ``{"kind": "expert", "world": "lunar"|"drone",
"env": <registered name>, "input": "pilot_obs"|"reacher_target", "input_clip",
"layout": {"policy": {"module": "TanhPolicy", "in_size", "hidden", "action_size"}},
"obs_normalisation", "training": {config, steps, seconds, machine, command, brax and jax
versions, last progress}}``, trees ``{"policy": {"params": {fc1, fc2, linear}}}``.


Lunar Reacher's target is not in the observation (spec-lunar.md), so no pilot reading the
observation can reach it. Its expert reads the first 8 values plus the target centre in the
observation's position units (10 inputs, `reacher_input`); to fly it, the world must show
the target: :class:`TargetVisibleWorld` appends it to the observation (33 values), and
:func:`load_expert` builds a pilot that reads it.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax.core import unfreeze

from rsajax.io import model_files
from rsajax.models.networks import TanhPolicy
from rsajax.pilots import surrogates as pilots

__all__ = [
    "ExpertError",
    "TargetVisibleWorld",
    "EXPERT_ENVS",
    "policy_input",
    "reacher_input",
    "save_expert",
    "load_expert",
    "is_expert_file",
]

EXPERT_ENVS = ("lunar_lander", "lunar_reacher", "drone_reacher")
KIND = "expert"


class ExpertError(ValueError):
    """Bad expert configuration or an unusable expert model file."""


# ------------------------------------------------------------------------ policy input


def _family(env: str) -> str:
    return env.split("_")[0]


def reacher_input(world_state: Any, world_params: Any) -> jax.Array:
    """Lunar Reacher expert input, normalised: obs[:8] and the target centre [2], both in
    the observation's position units (index 0 and 1 conventions). One env or a batch:
    `world_state.obs` [..., 31] -> [..., 10]."""
    mean, scale = pilots.obs_normalisation("lunar")
    obs = world_state.obs
    ps = world_state.pipeline_state
    w2 = world_params.world_width / 2.0
    h2 = world_params.world_height / 2.0
    y_ref = ps.helipad[..., 2] + world_params.leg_down
    tx = (ps.target[..., 0] - w2) / w2
    ty = (ps.target[..., 1] - y_ref) / h2
    target = jnp.stack([tx, ty], -1)
    head = (obs[..., :8] - mean[:8]) / scale[:8]
    return jnp.concatenate([head, (target - mean[:2]) / scale[:2]], -1).astype(jnp.float32)


def _clipped(x: jax.Array, input_clip: float) -> jax.Array:
    return jnp.clip(x, -input_clip, input_clip) if input_clip > 0 else x


def policy_input(env: str, world_state: Any, world_params: Any, input_clip: float = 0.0):
    """What the expert of `env` reads, normalised and clipped to +-`input_clip` (0: not
    clipped): the pilots' first 9 (lunar) / 15 (drone) observation values, or
    `reacher_input` for Lunar Reacher. `world_state.obs` [..., obs] -> [..., in]."""
    if env == "lunar_reacher":
        return _clipped(reacher_input(world_state, world_params), input_clip)
    family = _family(env)
    n_read = pilots.WORLD_SIZES[family][2]
    mean, scale = pilots.obs_normalisation(family)
    obs = world_state.obs[..., :n_read]
    return _clipped(((obs - mean[:n_read]) / scale[:n_read]).astype(jnp.float32), input_clip)


def input_size(env: str) -> int:
    return 10 if env == "lunar_reacher" else pilots.WORLD_SIZES[_family(env)][2]


# ------------------------------------------------------------------------ model files


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{jax.devices()[0].device_kind} ({jax.default_backend()}), host {cpu}"


def save_expert(
    path: str | os.PathLike,
    config: Any,
    tanh_params: dict,
    record: dict,
    command: str,
) -> Path:
    """Write an expert model file (refuses to overwrite); `record` as `train` returns it
    (at least `steps` and `seconds`), `command` the command line that trained it."""
    family = _family(config.env)
    mean, scale = pilots.obs_normalisation(family)
    n_read = 8 if config.env == "lunar_reacher" else pilots.WORLD_SIZES[family][2]
    header = {
        "kind": KIND,
        "world": family,
        "env": config.env,
        "input": "reacher_target" if config.env == "lunar_reacher" else "pilot_obs",
        "input_clip": float(config.input_clip),
        "layout": {
            "policy": {
                "module": "TanhPolicy",
                "in_size": input_size(config.env),
                "hidden": list(config.hidden),
                "action_size": int(tanh_params["params"]["linear"]["kernel"].shape[-1]),
            }
        },
        "obs_normalisation": {
            "mean": mean[:n_read].tolist(),
            "scale": scale[:n_read].tolist(),
            "note": "(obs - mean) / scale on the first values; the reacher adds the target",
        },
        "training": {
            "config": {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(config).items()
            },
            "steps": int(record["steps"]),
            "seconds": float(record["seconds"]),
            "time_limited": bool(record.get("time_limited", False)),
            "init_from": record.get("init_from"),
            "machine": _machine(),
            "command": command,
            "brax": importlib.metadata.version("brax"),
            "jax": jax.__version__,
            "last_progress": next(
                (h for h in reversed(record.get("history", [])) if "success" in h), {}
            ),
        },
    }
    trees = {"policy": tanh_params}
    brax_params = record.get("brax_params")
    if brax_params is not None:  # Brax's own policy and value, to resume training from
        trees["brax_policy"] = jax.tree.map(np.asarray, unfreeze(brax_params[1]))
        trees["brax_value"] = jax.tree.map(np.asarray, unfreeze(brax_params[2]))
    return model_files.save_model(path, header, trees)


def read_expert(path: str | os.PathLike) -> tuple[dict, dict]:
    """(header, TanhPolicy params) of an expert file; `ExpertError` for anything wrong."""
    path = Path(path)
    try:
        header, trees = model_files.load_model(path)
    except model_files.ModelFileError as error:
        raise ExpertError(str(error)) from None
    if header.get("kind") != KIND:
        raise ExpertError(f"{path}: holds a {header.get('kind')!r} model, not an expert")
    env = header.get("env")
    if env not in EXPERT_ENVS:
        raise ExpertError(f"{path}: env {env!r} is not one of {', '.join(EXPERT_ENVS)}")
    try:
        layers = trees["policy"]["params"]
        shapes = {n: layers[n]["kernel"].shape for n in ("fc1", "fc2", "linear")}
        biases = {n: layers[n]["bias"].shape for n in ("fc1", "fc2", "linear")}
    except (KeyError, TypeError, AttributeError):
        raise ExpertError(f"{path}: no policy/params/{{fc1,fc2,linear}} kernel and bias") from None
    n_in = input_size(env)
    n_act = 4 if _family(env) == "drone" else 2
    fc1, fc2, out = shapes["fc1"], shapes["fc2"], shapes["linear"]
    ok = (
        len(fc1) == len(fc2) == len(out) == 2
        and fc1[0] == n_in
        and fc2[0] == fc1[1]
        and out == (fc2[1], n_act)
        and biases == {"fc1": (fc1[1],), "fc2": (fc2[1],), "linear": (n_act,)}
    )
    if not ok:
        raise ExpertError(
            f"{path}: layer shapes {shapes} (biases {biases}) are not a TanhPolicy on "
            f"{n_in} inputs with {n_act} actions for {env}"
        )
    for name in ("fc1", "fc2", "linear"):
        for leaf in ("kernel", "bias"):
            if not np.all(np.isfinite(layers[name][leaf])):
                raise ExpertError(f"{path}: {name}/{leaf} holds non-finite values")
    clip = header.get("input_clip")
    if isinstance(clip, bool) or not isinstance(clip, int | float) or not clip >= 0:
        raise ExpertError(f"{path}: header input_clip {clip!r} is not a number >= 0")
    params = {"params": {n: dict(layers[n]) for n in ("fc1", "fc2", "linear")}}
    return header, params


def is_expert_file(path: str | os.PathLike) -> bool:
    """True when `path` is a readable model file of kind "expert" (for loaders that accept
    several kinds; a broken file gives False, and its own loader then names the problem)."""
    try:
        header, _ = model_files.load_model(path)
    except model_files.ModelFileError:
        return False
    return header.get("kind") == KIND


def load_expert(path: str | os.PathLike, world: str | None = None) -> pilots.Pilot:
    """A deterministic pilot (`pilots.Pilot`) from an expert model file:
    action = tanh(MLP(clip(normalised input))), the `TanhPolicy` of the file.

    Lunar Lander and Drone Reacher experts read the world's raw observation [n, 31 | 15]
    like every pilot. A Lunar Reacher expert reads the 33-value observation of
    :class:`TargetVisibleWorld` (the world's 31 values, then the normalised target [2]).
    With `world` ("lunar" / "drone"), an expert of the other family is an `ExpertError`.
    """
    header, params = read_expert(path)
    env = header["env"]
    family = _family(env)
    if world is not None and world != family:
        raise ExpertError(f"{path}: a {family} expert ({env}), expected a {world} one")
    name = f"expert[{Path(path).name}]"
    hidden = tuple(params["params"][n]["kernel"].shape[1] for n in ("fc1", "fc2"))
    action_size = int(params["params"]["linear"]["kernel"].shape[1])
    module = TanhPolicy(action_size, hidden=hidden)
    obs_size = pilots.WORLD_SIZES[family][0] + (2 if env == "lunar_reacher" else 0)
    n_read = 8 if env == "lunar_reacher" else pilots.WORLD_SIZES[family][2]
    mean, scale = pilots.obs_normalisation(family)
    pilot_params = {
        "net": jax.tree.map(jnp.asarray, params),
        "obs_mean": jnp.asarray(mean[:n_read]),
        "obs_scale": jnp.asarray(scale[:n_read]),
    }
    input_clip = float(header["input_clip"])

    def act(p, state, obs, key):
        if obs.ndim != 2 or obs.shape[1] != obs_size:
            shown = " (TargetVisibleWorld's)" if env == "lunar_reacher" else ""
            raise ValueError(f"{name}: obs must be [n_envs, {obs_size}]{shown}, got {obs.shape}")
        x = (obs[:, :n_read].astype(jnp.float32) - p["obs_mean"]) / p["obs_scale"]
        if env == "lunar_reacher":
            x = jnp.concatenate([x, obs[:, 31:33].astype(jnp.float32)], -1)
        x = _clipped(x, input_clip)
        return jnp.clip(module.apply(p["net"], x), -1.0, 1.0).astype(jnp.float32), state

    def init(key, n_envs):
        return jnp.zeros((n_envs,), jnp.float32)

    return pilots.Pilot(pilot_params, init, act, name, action_size)


class TargetVisibleWorld:
    """Lunar Reacher whose observation also shows the target, for flying its expert:
    obs [33] = the world's 31 values, then the target centre as `reacher_input` normalises
    it [2]. Same reset/step/params as the wrapped world otherwise (`step` hands the world
    its own 31 values)."""

    def __init__(self, world: Any):
        self.world = world
        self.name = f"{world.name}+target"
        self.observation_size = world.observation_size + 2
        self.action_size = world.action_size

    def default_params(self):
        return self.world.default_params()

    def _show(self, state, params):
        target = reacher_input(state, params)[..., 8:]
        info = dict(state.info)
        info["final_obs"] = jnp.concatenate([state.info["final_obs"], target], -1)
        return state.replace(obs=jnp.concatenate([state.obs, target], -1), info=info)

    def _hide(self, state):
        info = dict(state.info)
        info["final_obs"] = state.info["final_obs"][..., :31]
        return state.replace(obs=state.obs[..., :31], info=info)

    def reset(self, key, params):
        return self._show(self.world.reset(key, params), params)

    def step(self, state, action, params):
        return self._show(self.world.step(self._hide(state), action, params), params)
