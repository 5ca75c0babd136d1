"""This project's own expert pilots, trained with Brax's PPO on the goal reward.

    python -m rsajax.experts train --env lunar_lander --out models/experts/lunar_lander.npz
    python -m rsajax.experts evaluate models/experts/lunar_lander.npz --episodes 1000

Training hands the world to `brax.training.agents.ppo.train` through a wrapper of our own
(:class:`TrainingEnv`) instead of Brax's `envs.training.wrap`, for two reasons: Brax's
episode wrapper writes its own float `info["steps"]` over the worlds' int32 step counter,
and Brax's auto-reset restarts every env from the first state it cached, so a batch would
see the same few thousand terrains for the whole run. The wrapper steps with
`envs.core.autoreset_step` (a fresh draw at every reset) and tells Brax which ends were
time limits (`info["truncation"]`), so values bootstrap through them.

The policy sees what the paper's pilots see, already normalised with the world's fixed
statistics (`pilots.obs_normalisation`): the first 9 (lunar) or 15 (drone) observation
values. Brax's observation normaliser is off, so the trained network is exactly a
two-layer ReLU MLP on the pilots' input. Brax's `tanh_normal` policy head outputs (loc,
scale); its deterministic action is tanh(loc), which is the project's `TanhPolicy` with the
loc half of the last layer. So a finished expert is saved as a `TanhPolicy` model file
(:mod:`rsajax.checkpoint_io`, no Brax pickles) and flies as a deterministic pilot.

Lunar Reacher's target is not in the observation (spec-lunar.md), so no pilot reading the
observation can reach it. Its expert reads the first 8 values plus the target centre in the
observation's position units (10 inputs, `reacher_input`); to fly it, the world must show
the target: :class:`TargetVisibleWorld` appends it to the observation (33 values), and
:func:`load_expert` builds a pilot that reads it.

Normalised inputs are clipped to +-`input_clip` (10 by default) in training and in the
pilot alike: a tumbling drone's angular rates reach hundreds of standard deviations, and
such inputs made Brax's policy updates jump (KL ~5 in one update) in a first CPU run
without the clip; with it, no update went above 1 and most stayed below 0.05.

Model file (kind ``"expert"``): header ``{"kind": "expert", "world": "lunar"|"drone",
"env": <registered name>, "input": "pilot_obs"|"reacher_target", "input_clip",
"layout": {"policy": {"module": "TanhPolicy", "in_size", "hidden", "action_size"}},
"obs_normalisation", "training": {config, steps, seconds, machine, command, brax and jax
versions, last progress}}``, trees ``{"policy": {"params": {fc1, fc2, linear}}}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rsajax import checkpoint_io, pilots
from rsajax.networks import TanhPolicy

__all__ = [
    "ExpertConfig",
    "ExpertError",
    "TrainingEnv",
    "TargetVisibleWorld",
    "EXPERT_ENVS",
    "load_config",
    "policy_input",
    "reacher_input",
    "train",
    "brax_to_tanh_params",
    "save_expert",
    "load_expert",
    "is_expert_file",
    "evaluate_expert",
    "main",
]

EXPERT_ENVS = ("lunar_lander", "lunar_reacher", "drone_reacher")
KIND = "expert"
REPO_ROOT = Path(__file__).resolve().parents[1]


class ExpertError(ValueError):
    """Bad expert configuration or an unusable expert model file."""


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Brax PPO settings for one expert (the `ppo.train` argument of the same name)."""

    env: str = "lunar_lander"
    """World trained on, one of EXPERT_ENVS (its goal reward)."""
    seed: int = 0
    """Seed of Brax's PPO (network init, env draws, sampling)."""
    num_timesteps: int = 20_000_000
    """Env steps of training (Brax rounds up to whole training epochs)."""
    num_envs: int = 1024
    """Parallel envs per rollout."""
    unroll_length: int = 20
    """Steps per env per rollout segment."""
    batch_size: int = 256
    """Segments per minibatch (Brax's batch_size)."""
    num_minibatches: int = 16
    """Minibatches per update (batch_size * num_minibatches segments per update)."""
    num_updates_per_batch: int = 4
    """Passes over each collected batch."""
    learning_rate: float = 3e-4
    """Adam step size."""
    entropy_cost: float = 1e-3
    """Entropy bonus weight."""
    discounting: float = 0.99
    """Discount factor gamma."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clipping_epsilon: float = 0.2
    """PPO ratio clip."""
    reward_scaling: float = 0.1
    """Rewards are multiplied by this before the losses (lunar rewards reach +-100)."""
    max_grad_norm: float = 1.0
    """Gradient clipping by global norm."""
    hidden: tuple[int, ...] = (256, 256)
    """Policy MLP hidden sizes (two layers: the file holds a `TanhPolicy`)."""
    value_hidden: tuple[int, ...] = (256, 256)
    """Value MLP hidden sizes (not saved)."""
    num_evals: int = 10
    """Progress reports over the run (Brax's num_evals; its own evaluator is not run)."""
    input_clip: float = 10.0
    """Normalised policy inputs are clipped to +-input_clip (0: no clipping)."""


def validate_config(config: ExpertConfig) -> ExpertConfig:
    """Raise `ExpertError` naming the first bad field; return `config`."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ExpertError(f"{key}: {what} (got {getattr(config, key)!r})")

    need(config.env in EXPERT_ENVS, "env", f"must be one of {', '.join(EXPERT_ENVS)}")
    for key in ("num_timesteps", "num_envs", "unroll_length", "batch_size", "num_minibatches"):
        need(getattr(config, key) >= 1, key, "must be >= 1")
    need(config.num_updates_per_batch >= 1, "num_updates_per_batch", "must be >= 1")
    need(config.num_evals >= 1, "num_evals", "must be >= 1")
    need(
        (config.batch_size * config.num_minibatches) % config.num_envs == 0,
        "num_envs",
        "must divide batch_size * num_minibatches (Brax's requirement)",
    )
    for key in ("learning_rate", "reward_scaling", "max_grad_norm", "clipping_epsilon"):
        need(np.isfinite(getattr(config, key)) and getattr(config, key) > 0, key, "must be > 0")
    need(config.entropy_cost >= 0, "entropy_cost", "must be >= 0")
    need(np.isfinite(config.input_clip) and config.input_clip >= 0, "input_clip", "must be >= 0")
    need(0 < config.discounting <= 1, "discounting", "must be in (0, 1]")
    need(0 <= config.gae_lambda <= 1, "gae_lambda", "must be in [0, 1]")
    need(len(config.hidden) == 2 and min(config.hidden) >= 1, "hidden", "two sizes >= 1")
    need(len(config.value_hidden) >= 1, "value_hidden", "at least one size")
    return config


def load_config(
    env: str, preset: str | os.PathLike | None = None, overrides: dict | None = None
) -> ExpertConfig:
    """The config for `env`: `configs/expert_<env>.yaml` (or `preset`) then `overrides`.

    A missing preset, unknown keys, wrong types and a preset for another env are
    `ExpertError`s.
    """
    import yaml

    from rsajax.config import ConfigError, _from_dict

    if env not in EXPERT_ENVS:
        raise ExpertError(f"env: must be one of {', '.join(EXPERT_ENVS)} (got {env!r})")
    path = Path(preset) if preset is not None else REPO_ROOT / "configs" / f"expert_{env}.yaml"
    if not path.is_file():  # no silent fall-back to other settings
        raise ExpertError(f"expert preset {path}: not found (give one with --preset)")
    try:
        loaded = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ExpertError(f"expert preset {path}: not valid YAML ({error})") from None
    if not isinstance(loaded, dict):
        raise ExpertError(f"expert preset {path}: expected a mapping at the top level")
    data: dict = dict(loaded)
    if data.get("env", env) != env:
        raise ExpertError(f"expert preset {path} is for env {data['env']!r}, not {env!r}")
    data["env"] = env
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        config = _from_dict(ExpertConfig, data)
    except ConfigError as error:
        raise ExpertError(f"expert config ({path}): {error}") from None
    return validate_config(config)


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


# ---------------------------------------------------------------------- Brax interface


def make_training_env(env: str, input_clip: float = 10.0, world_params: Any | None = None):
    """A batched Brax `Env` over the world `env` (see :class:`TrainingEnv`)."""
    from rsajax.envs import make

    world, default_params = make(env)
    params = default_params if world_params is None else world_params
    return TrainingEnv(env, world, params, input_clip)


class TrainingEnv:
    """Brax env over a batch of one world: `reset(keys [n, 2])`, `step(state, action [n, A])`.

    It has the methods and properties of `brax.envs.Env` that Brax's PPO calls (its trainer
    checks no base class), so importing this module does not import Brax.

    The state is an `envs.core.State` whose `pipeline_state` is the batch of world states
    and whose `obs` is `policy_input` [n, in]. `info` holds what Brax's PPO reads:
    `truncation` (the episode ended by the time limit alone), `episode_done`, and
    `episode_metrics` (return, length, success, crash of the episode that ended).
    Episodes restart through `core.autoreset_step`, from a fresh draw every time.
    """

    def __init__(self, env: str, world: Any, params: Any, input_clip: float = 10.0):
        self.env_name, self.world, self.params = env, world, params
        self.input_clip = float(input_clip)

    def _wrap(self, world_states, prev_metrics=None, prev_done=None):
        from rsajax.envs.core import State

        n = world_states.reward.shape[0]
        info = world_states.info
        step_metrics = {
            "sum_reward": world_states.reward,
            "length": jnp.ones((n,), jnp.float32),
            "success": info["success"],
            "crash": info["crash"],
        }
        if prev_metrics is None:
            metrics = {k: jnp.zeros((n,), jnp.float32) for k in step_metrics}
        else:
            keep = 1.0 - prev_done
            metrics = {k: prev_metrics[k] * keep + v for k, v in step_metrics.items()}
        truncation = info["truncated"] * (1.0 - info["terminated"])
        return State(
            pipeline_state=world_states,
            obs=policy_input(self.env_name, world_states, self.params, self.input_clip),
            reward=world_states.reward,
            done=world_states.done,
            metrics={},
            info={
                "truncation": truncation if prev_metrics is not None else jnp.zeros((n,)),
                "episode_done": world_states.done if prev_metrics is not None else jnp.zeros((n,)),
                "episode_metrics": metrics,
            },
        )

    def reset(self, rng: jax.Array):
        states = jax.vmap(self.world.reset, in_axes=(0, None))(rng, self.params)
        return self._wrap(states)

    def step(self, state, action: jax.Array):
        from rsajax.envs.core import autoreset_step

        def one(s, a):
            return autoreset_step(self.world, s, a, self.params)

        stepped = jax.vmap(one)(state.pipeline_state, action)
        return self._wrap(stepped, state.info["episode_metrics"], state.info["episode_done"])

    @property
    def observation_size(self) -> int:
        return input_size(self.env_name)

    @property
    def action_size(self) -> int:
        return int(self.world.action_size)

    @property
    def backend(self) -> str:
        return "rsajax"


def device_put_replicated(x: Any, devices: list) -> Any:
    """What `jax.device_put_replicated` did: every leaf of `x` stacked `len(devices)` times on
    a new leading axis, sharded one copy per device (the input `jax.pmap` expects)."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))

    def put(leaf):
        return jax.device_put(jnp.stack([jnp.asarray(leaf)] * len(devices)), sharding)

    return jax.tree.map(put, x)


def install_device_put_replicated_shim(module: Any = jax) -> bool:
    """Brax 0.14.2 replicates its training state with `jax.device_put_replicated`, which
    newer jax removed (the GPU machine's 0.11.2 has none). Give `module` (jax) our
    :func:`device_put_replicated` only when the attribute is missing, so the same Brax
    trains there; where jax still has its own, it is left alone. True if installed."""
    import warnings

    with warnings.catch_warnings():  # jax 0.9 warns that the function is deprecated
        warnings.simplefilter("ignore", DeprecationWarning)
        if hasattr(module, "device_put_replicated"):
            return False
    module.device_put_replicated = device_put_replicated
    return True


def brax_networks_factory(config: ExpertConfig):
    """Brax's PPO network factory with this config's sizes: ReLU, tanh-normal head, no
    observation normalisation (the env already normalises)."""
    import functools

    import flax.linen as nn
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(config.hidden),
        value_hidden_layer_sizes=tuple(config.value_hidden),
        activation=nn.relu,
    )


def brax_to_tanh_params(policy_params: Any, action_size: int) -> dict:
    """Brax PPO policy params (`{"params": {hidden_0, hidden_1, hidden_2}}`, last layer
    [h, 2A] = (loc, scale)) -> `TanhPolicy` params `{"params": {fc1, fc2, linear}}` whose
    output tanh(loc) is Brax's deterministic action."""
    try:
        layers = policy_params["params"]
        names = sorted(layers, key=lambda n: int(n.rsplit("_", 1)[1]))
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise ExpertError(f"not Brax MLP policy params ({error})") from None
    if len(names) != 3:
        raise ExpertError(f"expected 3 Brax policy layers (2 hidden + head), got {names}")
    if set(layers[names[-1]]) != {"kernel", "bias"}:
        raise ExpertError("Brax policy head has no plain kernel/bias (layer norm is unsupported)")
    head = layers[names[-1]]
    if head["kernel"].shape[-1] != 2 * action_size:
        raise ExpertError(
            f"Brax policy head has {head['kernel'].shape[-1]} outputs, expected {2 * action_size}"
        )

    def dense(layer, cut=None):
        kernel = np.asarray(layer["kernel"], np.float32)
        bias = np.asarray(layer["bias"], np.float32)
        if cut is not None:
            kernel, bias = kernel[:, :cut], bias[:cut]
        return {"kernel": kernel, "bias": bias}

    return {
        "params": {
            "fc1": dense(layers[names[0]]),
            "fc2": dense(layers[names[1]]),
            "linear": dense(head, action_size),
        }
    }


def _restore_params(path: str | os.PathLike, config: ExpertConfig, obs_size: int) -> tuple:
    """(Brax restore_params, steps) from an expert file written with Brax's trees."""
    from brax.training.acme import running_statistics, specs

    header, _ = _read_expert(path)
    if header["env"] != config.env:
        raise ExpertError(f"--init {path}: an expert of {header['env']}, not {config.env}")
    _, trees = checkpoint_io.load_model(path)
    if "brax_policy" not in trees or "brax_value" not in trees:
        raise ExpertError(f"--init {path}: holds no brax_policy/brax_value trees to resume")
    trained = header["training"]["config"]
    for key in ("hidden", "value_hidden", "input_clip"):
        ours = getattr(config, key)
        ours = list(ours) if isinstance(ours, tuple) else ours
        if trained.get(key) != ours:
            raise ExpertError(f"--init {path}: trained with {key} {trained.get(key)}, not {ours}")
    # the normaliser is off (identity), but Brax's training state holds one
    normaliser = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    as_jax = jax.tree.map(jnp.asarray, (trees["brax_policy"], trees["brax_value"]))
    return (normaliser, *as_jax), int(header["training"]["steps"])


class _TimeUp(Exception):
    """Raised from Brax's params callback to end a run at its time limit."""

    def __init__(self, step: int, params: Any):
        super().__init__(step)
        self.step, self.params = step, params


def train(
    config: ExpertConfig,
    progress=print,
    snapshot=None,
    time_limit_s: float | None = None,
    init_from: str | os.PathLike | None = None,
) -> tuple[dict, dict]:
    """Train an expert with Brax's PPO -> (`TanhPolicy` params, training record).

    The record holds the steps taken, wall seconds, the progress metrics (episode return,
    success and crash rates of the episodes that ended in each training epoch), Brax's
    params and its `make_policy`. `snapshot(step, tanh_params)`, if given, is called at
    every progress point (`num_evals` of them), so a long run leaves usable models
    behind. With `time_limit_s`, the run ends at the first progress point past that many
    seconds, with the params of that point (`record["time_limited"]` says so).
    `init_from`, an expert file that holds Brax's trees (every file `save_expert` writes
    from a `train` record), starts from its policy and value (Adam's moments restart);
    `record["steps"]` then counts its steps too.
    """
    validate_config(config)
    install_device_put_replicated_shim()
    from brax.training.agents.ppo import train as ppo

    env = make_training_env(config.env, config.input_clip)
    restore, steps_before = None, 0
    if init_from is not None:
        restore, steps_before = _restore_params(init_from, config, env.observation_size)
    history: list[dict] = []
    start = time.perf_counter()

    def report(step: int, metrics: dict) -> None:
        # the episode statistics' spreads are left out; the policy's std is kept
        spreads = {f"episode/{m}_std" for m in ("sum_reward", "length", "success", "crash")}
        keep = {
            k.removeprefix("episode/"): float(v)
            for k, v in metrics.items()
            if k.startswith("episode/") and k not in spreads
        }
        keep["step"] = int(step)
        keep["seconds"] = round(time.perf_counter() - start, 1)
        history.append(keep)
        if progress is not None:
            progress(
                f"step {step:>11,d}  {keep['seconds']:7.1f} s  "
                + "  ".join(f"{k} {v:.3f}" for k, v in keep.items() if k not in ("step", "seconds"))
            )

    def keep_params(step: int, _make_policy, params) -> None:
        if snapshot is not None and step > 0:
            tanh = brax_to_tanh_params(params[1], env.action_size)
            snapshot(steps_before + int(step), tanh, params)
        if time_limit_s is not None and step > 0 and time.perf_counter() - start > time_limit_s:
            raise _TimeUp(int(step), params)

    def identity_wrap(env, **_):  # our env is batched and auto-resets already
        return env

    make_policy = None
    time_limited = False
    try:
        make_policy, params, _ = ppo.train(
            environment=env,
            num_timesteps=config.num_timesteps,
            wrap_env_fn=identity_wrap,
            episode_length=1000,  # read by Brax's evaluator only; the worlds keep their own limit
            num_envs=config.num_envs,
            unroll_length=config.unroll_length,
            batch_size=config.batch_size,
            num_minibatches=config.num_minibatches,
            num_updates_per_batch=config.num_updates_per_batch,
            learning_rate=config.learning_rate,
            entropy_cost=config.entropy_cost,
            discounting=config.discounting,
            gae_lambda=config.gae_lambda,
            clipping_epsilon=config.clipping_epsilon,
            reward_scaling=config.reward_scaling,
            max_grad_norm=config.max_grad_norm,
            normalize_observations=False,
            network_factory=brax_networks_factory(config),
            seed=config.seed,
            num_evals=config.num_evals,
            run_evals=False,
            log_training_metrics=True,
            progress_fn=report,
            policy_params_fn=keep_params,
            restore_params=restore,
        )
    except _TimeUp as stop:
        params, time_limited = stop.params, True
        history.append({"step": stop.step, "seconds": round(time.perf_counter() - start, 1)})
    seconds = time.perf_counter() - start
    tanh_params = brax_to_tanh_params(params[1], env.action_size)
    record = {
        "steps": steps_before + (history[-1]["step"] if history else config.num_timesteps),
        "init_from": None if init_from is None else str(init_from),
        "seconds": round(seconds, 1),
        "time_limited": time_limited,
        "history": history,
        "brax_params": params,
        "make_policy": make_policy,
    }
    return tanh_params, record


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
    config: ExpertConfig,
    tanh_params: dict,
    record: dict,
    command: str,
) -> Path:
    """Write an expert model file (refuses to overwrite); `record` as `train` returns it
    (at least `steps` and `seconds`), `command` the command line that trained it."""
    import brax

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
            "brax": brax.__version__,
            "jax": jax.__version__,
            "last_progress": next(
                (h for h in reversed(record.get("history", [])) if "success" in h), {}
            ),
        },
    }
    trees = {"policy": tanh_params}
    brax_params = record.get("brax_params")
    if brax_params is not None:  # Brax's own policy and value, to resume training from
        from flax.core import unfreeze

        trees["brax_policy"] = jax.tree.map(np.asarray, unfreeze(brax_params[1]))
        trees["brax_value"] = jax.tree.map(np.asarray, unfreeze(brax_params[2]))
    return checkpoint_io.save_model(path, header, trees)


def _read_expert(path: str | os.PathLike) -> tuple[dict, dict]:
    """(header, TanhPolicy params) of an expert file; `ExpertError` for anything wrong."""
    path = Path(path)
    try:
        header, trees = checkpoint_io.load_model(path)
    except checkpoint_io.ModelFileError as error:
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
        header, _ = checkpoint_io.load_model(path)
    except checkpoint_io.ModelFileError:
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
    header, params = _read_expert(path)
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


def evaluate_expert(
    path: str | os.PathLike, n_episodes: int = 1000, seed: int = 0, max_steps: int = 1000
) -> dict:
    """Fly the expert `n_episodes` times with `rsajax.evaluate.evaluate` (no copilot) and
    return `stats.summarize`'s scores, plus the env and file."""
    from rsajax import evaluate as ev
    from rsajax import stats
    from rsajax.envs import make

    header, _ = _read_expert(path)
    env = header["env"]
    world, params = make(env)
    if env == "lunar_reacher":
        world = TargetVisibleWorld(world)
    pilot = load_expert(path)
    result = ev.evaluate(
        world, params, pilot, None, n_episodes, jax.random.PRNGKey(seed), max_steps
    )
    summary = stats.summarize(result)
    summary.update(env=env, model=str(path), seed=seed)
    return summary


# ------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rsajax.experts", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train an expert with Brax's PPO and write its model file")
    t.add_argument("--env", required=True, choices=EXPERT_ENVS)
    t.add_argument("--out", required=True, help="model file to write (.npz, must not exist)")
    t.add_argument("--preset", default=None, help="YAML preset (default configs/expert_<env>.yaml)")
    t.add_argument("--steps", type=int, default=None, help="num_timesteps")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--num-envs", type=int, default=None)
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any field")
    t.add_argument("--evaluate", type=int, default=0, help="then fly this many episodes")
    t.add_argument("--init", default=None, help="expert file to resume from (its Brax trees)")
    t.add_argument(
        "--time-limit", type=float, default=None, help="seconds; stop at the next progress point"
    )
    t.add_argument(
        "--snapshots", default=None, help="folder for a model file at every progress point"
    )
    e = sub.add_parser("evaluate", help="fly an expert (rsajax.evaluate.evaluate)")
    e.add_argument("model")
    e.add_argument("--episodes", type=int, default=1000)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", default=None, help="write the scores here")
    return p


def _overrides(args) -> dict:
    import yaml

    out = {"num_timesteps": args.steps, "seed": args.seed, "num_envs": args.num_envs}
    for item in args.set:
        if "=" not in item:
            raise ExpertError(f"--set {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(text)
    return out


def _print_summary(summary: dict) -> None:
    from rsajax.evaluate import format_summary

    print(f"{summary['env']}  {summary['model']}  seed={summary['seed']}")
    print(format_summary(summary))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "train":
            out = Path(args.out)
            if out.exists():
                raise ExpertError(f"{out}: already exists; refusing to overwrite it")
            if out.suffix != ".npz":
                raise ExpertError(f"{out}: model files end in .npz")
            config = load_config(args.env, args.preset, _overrides(args))
            print(f"training {config.env}: {config}", flush=True)
            command = "python -m rsajax.experts " + shlex.join(
                sys.argv[1:] if argv is None else argv
            )
            started = time.perf_counter()

            def snapshot(step: int, params: dict, brax_params: Any) -> None:
                seconds = round(time.perf_counter() - started, 1)
                record = {"steps": step, "seconds": seconds, "brax_params": brax_params}
                record["init_from"] = args.init
                file = Path(args.snapshots) / f"{out.stem}_step{step:011d}.npz"
                save_expert(file, config, params, record, command)

            tanh_params, record = train(
                config,
                progress=lambda s: print(s, flush=True),
                snapshot=snapshot if args.snapshots else None,
                time_limit_s=args.time_limit,
                init_from=args.init,
            )
            save_expert(out, config, tanh_params, record, command)
            print(f"wrote {out} ({out.stat().st_size} bytes) after {record['seconds']:.0f} s")
            if args.evaluate:
                _print_summary(evaluate_expert(out, args.evaluate))
        else:
            summary = evaluate_expert(args.model, args.episodes, args.seed)
            _print_summary(summary)
            if args.json:
                Path(args.json).write_text(json.dumps(summary, indent=1, default=float))
    except ExpertError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
