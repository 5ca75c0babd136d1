"""The paper's release as this project's parameters: the release's state dicts (read by
rsajax.io.torch_pickle, without torch and without trusting the pickles) turned into flax
parameter trees of the modules in :mod:`rsajax.models.networks` (dense kernels `[in, out]` =
torch `weight.T`), every shape validated; the loaders also accept the project's converted
`.npz` model files (:mod:`rsajax.io.model_files`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rsajax.io.model_files import ModelFileError, load_model
from rsajax.io.torch_pickle import CheckpointError, read_checkpoint

__all__ = [
    "load_bc_pilot",
    "load_lunar_expert",
    "load_drone_expert",
    "load_copilot",
    "load_lunar_expert_q",
    "bc_pilot_params_from_state_dict",
    "lunar_expert_params_from_state_dict",
    "actor_critic_params_from_state_dict",
    "CheckpointError",
    "read_checkpoint",
]


# --------------------------------------------------------------------------------------
# Release layouts -> flax parameter trees


def _dense(
    state: dict, prefix: str, in_size: int | None, out_size: int | None, where: str
) -> tuple[dict, int, int]:
    """torch Linear ``prefix.weight [out, in]``, ``prefix.bias [out]`` -> flax Dense params."""
    w_key, b_key = f"{prefix}.weight", f"{prefix}.bias"
    for key in (w_key, b_key):
        if key not in state:
            raise CheckpointError(f"{where}: missing key {key!r}")
    weight, bias = state[w_key], state[b_key]
    if not isinstance(weight, np.ndarray) or weight.ndim != 2:
        raise CheckpointError(
            f"{where}: {w_key} has shape {np.shape(weight)}, expected a 2-D [out, in] matrix"
        )
    out_n, in_n = weight.shape
    expected = (out_size if out_size is not None else out_n, in_size or in_n)
    if weight.shape != expected:
        raise CheckpointError(f"{where}: {w_key} has shape {weight.shape}, expected {expected}")
    if not isinstance(bias, np.ndarray) or bias.shape != (out_n,):
        raise CheckpointError(f"{where}: {b_key} has shape {np.shape(bias)}, expected ({out_n},)")
    for key, arr in ((w_key, weight), (b_key, bias)):
        if arr.dtype.kind != "f":
            raise CheckpointError(f"{where}: {key} has dtype {arr.dtype}, expected floats")
        if not np.all(np.isfinite(arr)):
            raise CheckpointError(f"{where}: {key} holds non-finite values")
    params = {
        "kernel": np.ascontiguousarray(weight.T, dtype=np.float32),
        "bias": np.asarray(bias, dtype=np.float32),
    }
    return params, in_n, out_n


def _sub_state(ckpt: dict, key: str, where: str) -> dict:
    if key not in ckpt:
        raise CheckpointError(f"{where}: missing top-level key {key!r} (has {sorted(ckpt)})")
    state = ckpt[key]
    if not isinstance(state, dict):
        raise CheckpointError(f"{where}: {key!r} is {type(state).__name__}, not a state dict")
    return state


def bc_pilot_params_from_state_dict(
    state: dict, in_size: int | None = None, action_size: int | None = None, where: str = "?"
) -> dict:
    """BC pilot state dict (``fc1``, ``fc2``, ``dist.fc_mean``, ``dist.fc_logstd``) ->
    ``{"params": ...}`` for ``GaussianPolicy(action_size, hidden=(h1, h2))``."""
    fc1, in_n, h1 = _dense(state, "fc1", in_size, None, where)
    fc2, _, h2 = _dense(state, "fc2", h1, None, where)
    mean, _, act = _dense(state, "dist.fc_mean", h2, action_size, where)
    logstd, _, _ = _dense(state, "dist.fc_logstd", h2, act, where)
    return {"params": {"fc1": fc1, "fc2": fc2, "fc_mean": mean, "fc_logstd": logstd}}


def lunar_expert_params_from_state_dict(state: dict, in_size: int = 9, where: str = "?") -> dict:
    """TD3 actor (``base.fc1``, ``base.fc2``, ``base.dist.linear``) -> params of
    ``TanhPolicy(2, hidden=(256, 256))``."""
    fc1, _, h1 = _dense(state, "base.fc1", in_size, None, where)
    fc2, _, h2 = _dense(state, "base.fc2", h1, None, where)
    linear, _, _ = _dense(state, "base.dist.linear", h2, 2, where)
    return {"params": {"fc1": fc1, "fc2": fc2, "linear": linear}}


def actor_critic_params_from_state_dict(
    state: dict, in_size: int, action_size: int, where: str = "?"
) -> tuple[dict, dict]:
    """PPO actor-critic (``base.fc*``, ``base.dist.*``, ``base.vf_*``) ->
    (``GaussianPolicy`` params, ``ValueNet`` params)."""
    fc1, _, h1 = _dense(state, "base.fc1", in_size, None, where)
    fc2, _, h2 = _dense(state, "base.fc2", h1, None, where)
    mean, _, _ = _dense(state, "base.dist.fc_mean", h2, action_size, where)
    logstd, _, _ = _dense(state, "base.dist.fc_logstd", h2, action_size, where)
    vf1, _, v1 = _dense(state, "base.vf_fc1", in_size, None, where)
    vf2, _, v2 = _dense(state, "base.vf_fc2", v1, None, where)
    vout, _, _ = _dense(state, "base.vf_out", v2, 1, where)
    policy = {"params": {"fc1": fc1, "fc2": fc2, "fc_mean": mean, "fc_logstd": logstd}}
    value = {"params": {"vf_fc1": vf1, "vf_fc2": vf2, "vf_out": vout}}
    return policy, value


# --------------------------------------------------------------------------------------
# Loaders: a release ``.pt`` file or a converted ``.npz`` model file -> flax params

# (input size, action size) of each released model, per world.
BC_LAYOUTS = {"lunar": (9, 2), "drone": (15, 4)}
EXPERT_LAYOUTS = {"lunar": (9, 2), "drone": (15, 4)}
COPILOT_LAYOUTS = {"lunar": (31 + 2, 2), "drone": (15 + 4, 4)}

# flax layer name -> torch prefix, per release layout.
_BC_NAMES = {"fc1": "fc1", "fc2": "fc2", "fc_mean": "dist.fc_mean", "fc_logstd": "dist.fc_logstd"}
_TD3_NAMES = {"fc1": "base.fc1", "fc2": "base.fc2", "linear": "base.dist.linear"}
_AC_POLICY_NAMES = {
    "fc1": "base.fc1",
    "fc2": "base.fc2",
    "fc_mean": "base.dist.fc_mean",
    "fc_logstd": "base.dist.fc_logstd",
}
_AC_VALUE_NAMES = {"vf_fc1": "base.vf_fc1", "vf_fc2": "base.vf_fc2", "vf_out": "base.vf_out"}


def _is_model_file(path: Path) -> bool:
    return path.suffix == ".npz"


def _model_file(path: Path, kind: str) -> tuple[dict, dict]:

    try:
        return load_model(path, kind)
    except ModelFileError as exc:
        raise CheckpointError(str(exc)) from None


def _flax_to_state_dict(tree: Any, names: dict[str, str], where: str) -> dict:
    """Inverse rename (flax ``{"params": {layer: {kernel, bias}}}`` -> torch names) so that a
    converted file goes through the same shape validation as a release file."""
    if not isinstance(tree, dict) or not isinstance(tree.get("params"), dict):
        raise CheckpointError(f"{where}: expected a {{'params': ...}} tree")
    layers = tree["params"]
    extra = set(layers) - set(names)
    if extra:
        raise CheckpointError(f"{where}: unexpected layers {sorted(extra)}")
    state = {}
    for layer, prefix in names.items():
        if layer not in layers or not isinstance(layers[layer], dict):
            raise CheckpointError(f"{where}: missing layer {layer!r}")
        params = layers[layer]
        if set(params) != {"kernel", "bias"}:
            raise CheckpointError(f"{where}: layer {layer!r} has {sorted(params)}")
        kernel = np.asarray(params["kernel"])
        state[f"{prefix}.weight"] = kernel.T if kernel.ndim == 2 else kernel
        state[f"{prefix}.bias"] = np.asarray(params["bias"])
    return state


def _world_of(in_size: int, layouts: dict[str, tuple[int, int]], where: str, what: str) -> str:
    for world, (n_in, _) in layouts.items():
        if n_in == in_size:
            return world
    expected = ", ".join(f"{n} ({w})" for w, (n, _) in layouts.items())
    raise CheckpointError(f"{where}: {what} input size {in_size}, expected one of {expected}")


def _first_in_size(state: dict, key: str, where: str) -> int:
    weight = state.get(key)
    if not isinstance(weight, np.ndarray) or weight.ndim != 2:
        raise CheckpointError(f"{where}: missing or malformed {key!r}")
    return int(weight.shape[1])


def _check_world(world: str | None, found: str, where: str) -> None:
    if world is not None and world != found:
        raise CheckpointError(f"{where}: holds a {found} model, expected a {world} one")


def obs_stats_of_checkpoint(ckpt: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """Observation mean/std a release checkpoint stores, if any.

    BC files keep ``ob_mean``/``ob_std`` (statistics of the demonstrations; the released
    code does not use them at run time), RL files keep them in an ``env`` entry written by
    the observation-normalising wrapper (``{"mean", "std", "t"}``).
    """
    if isinstance(ckpt.get("ob_mean"), np.ndarray) and isinstance(ckpt.get("ob_std"), np.ndarray):
        return ckpt["ob_mean"], ckpt["ob_std"]
    env = ckpt.get("env")
    if isinstance(env, dict):
        for entry in env.values():
            if isinstance(entry, dict) and isinstance(entry.get("mean"), np.ndarray):
                if isinstance(entry.get("std"), np.ndarray):
                    return entry["mean"], entry["std"]
    return None


def _policy_state(path: Path, kind: str, names: dict[str, str], key: str) -> dict:
    """The torch-style state dict of a model's policy: from a converted model file of
    `kind` (its "policy" tree, renamed by `names`), or from the release checkpoint's
    entry `key`."""
    if _is_model_file(path):
        _, trees = _model_file(path, kind)
        return _flax_to_state_dict(trees.get("policy"), names, str(path))
    return _sub_state(read_checkpoint(path), key, str(path))


def load_bc_pilot(path: str | os.PathLike, world: str | None = None) -> dict:
    """BC pilot (release ``.pt`` key ``model``, or a converted ``bc_pilot`` file) ->
    ``{"params": ...}`` for ``GaussianPolicy(A, hidden=(128, 128))``; input the first 9
    (lunar, A = 2) or 15 (drone, A = 4) normalised observation values."""
    path = Path(path)
    where = str(path)
    state = _policy_state(path, "bc_pilot", _BC_NAMES, "model")
    found = _world_of(_first_in_size(state, "fc1.weight", where), BC_LAYOUTS, where, "BC pilot")
    _check_world(world, found, where)
    in_size, action_size = BC_LAYOUTS[found]
    return bc_pilot_params_from_state_dict(state, in_size, action_size, where)


def load_lunar_expert(path: str | os.PathLike) -> dict:
    """TD3 lunar expert (release key ``pi``, or a converted ``lunar_expert`` file) ->
    ``{"params": ...}`` for ``TanhPolicy(2, hidden=(256, 256))`` on 9 normalised values."""
    path = Path(path)
    state = _policy_state(path, "lunar_expert", _TD3_NAMES, "pi")
    return lunar_expert_params_from_state_dict(state, EXPERT_LAYOUTS["lunar"][0], str(path))


def lunar_q_params_from_state_dict(state: dict, in_size: int = 11, where: str = "?") -> dict:
    """TD3 critic (``base.fc1``, ``base.fc2``, ``base.qvalue``) -> params of
    ``QNet(hidden=(256, 256))`` on concat(9 normalised values, action[2])."""
    fc1, _, h1 = _dense(state, "base.fc1", in_size, None, where)
    fc2, _, h2 = _dense(state, "base.fc2", h1, None, where)
    qvalue, _, _ = _dense(state, "base.qvalue", h2, 1, where)
    return {"params": {"fc1": fc1, "fc2": fc2, "qvalue": qvalue}}


_Q_NAMES = {"fc1": "base.fc1", "fc2": "base.fc2", "qvalue": "base.qvalue"}


def load_lunar_expert_q(path: str | os.PathLike) -> dict[str, dict]:
    """The TD3 lunar expert's twin critics (release keys ``qf1``, ``qf2``; or the ``q1``,
    ``q2`` trees of an rsajax ``ida_copilot`` file) -> ``{"q1": params, "q2": params}`` for
    ``QNet``; each reads concat(the expert's 9 normalised values, action[2]): the pad's x
    (index 8) is among its inputs, which is what lets IDA ask it about other goals."""
    path = Path(path)
    where = str(path)
    if _is_model_file(path):
        _, trees = _model_file(path, "ida_copilot")
        states = {
            name: _flax_to_state_dict(trees.get(name), _Q_NAMES, where) for name in ("q1", "q2")
        }
    else:
        ckpt = read_checkpoint(path)
        states = {"q1": _sub_state(ckpt, "qf1", where), "q2": _sub_state(ckpt, "qf2", where)}
    return {
        name: lunar_q_params_from_state_dict(state, 11, where) for name, state in states.items()
    }


def _load_actor_critic(path: Path, kind: str, in_size: int, action_size: int) -> tuple:
    where = str(path)
    if _is_model_file(path):
        header, trees = _model_file(path, kind)
        state = _flax_to_state_dict(trees.get("policy"), _AC_POLICY_NAMES, where)
        state.update(_flax_to_state_dict(trees.get("value"), _AC_VALUE_NAMES, where))
        lambda_param = header.get("lambda_param")
    else:
        ckpt = read_checkpoint(path)
        state = _sub_state(ckpt, "pi", where)
        lambda_param = ckpt.get("lambda_")
    policy, value = actor_critic_params_from_state_dict(state, in_size, action_size, where)
    return policy, value, lambda_param


def load_drone_expert(path: str | os.PathLike, with_value: bool = False) -> Any:
    """PPO drone expert (release key ``pi``, or a converted ``drone_expert`` file) ->
    ``{"params": ...}`` for ``GaussianPolicy(4)`` on the 15 normalised values; with
    ``with_value`` a pair (policy params, ``ValueNet`` params)."""
    in_size, action_size = EXPERT_LAYOUTS["drone"]
    policy, value, _ = _load_actor_critic(Path(path), "drone_expert", in_size, action_size)
    return (policy, value) if with_value else policy


def load_copilot(path: str | os.PathLike, world: str | None = None) -> dict:
    """Released copilot (keys ``pi``, ``lambda_``; or a converted ``copilot`` file) ->
    ``{"policy": GaussianPolicy params, "value": ValueNet params, "lambda_param": float,
    "world": "lunar" | "drone"}``. Inputs are concat(normalised obs, pilot action): 33
    (lunar) or 19 (drone). ``lambda_param`` is the free parameter; lambda = softplus of it.
    """
    path = Path(path)
    where = str(path)
    state = _policy_state(path, "copilot", _AC_POLICY_NAMES, "pi")
    found = _world_of(
        _first_in_size(state, "base.fc1.weight", where), COPILOT_LAYOUTS, where, "copilot"
    )
    _check_world(world, found, where)
    in_size, action_size = COPILOT_LAYOUTS[found]
    policy, value, lambda_param = _load_actor_critic(path, "copilot", in_size, action_size)
    lam = np.asarray(lambda_param if lambda_param is not None else np.nan, dtype=np.float64)
    if lam.size != 1 or not np.isfinite(lam).all():
        raise CheckpointError(f"{where}: missing or non-finite lambda parameter ({lambda_param!r})")
    return {
        "policy": policy,
        "value": value,
        "lambda_param": float(lam.reshape(())),
        "world": found,
    }
