"""This project's own expert pilots: training with Brax's PPO on the goal reward.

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
(:mod:`rsajax.io.model_files`, no Brax pickles) and flies as a deterministic pilot.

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

import dataclasses
import functools
import os
import time
import warnings
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

from rsajax.config import REPO_ROOT, ConfigError, _from_dict, read_yaml_mapping
from rsajax.envs import make
from rsajax.envs.core import State, autoreset_step
from rsajax.io import model_files as checkpoint_io
from rsajax.pilots.expert_files import (
    EXPERT_ENVS,
    ExpertError,
    input_size,
    policy_input,
    read_expert,
)

__all__ = ["ExpertConfig", "TrainingEnv", "load_config", "train", "brax_to_tanh_params"]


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

    if env not in EXPERT_ENVS:
        raise ExpertError(f"env: must be one of {', '.join(EXPERT_ENVS)} (got {env!r})")
    path = Path(preset) if preset is not None else REPO_ROOT / "configs" / f"expert_{env}.yaml"
    if not path.is_file():  # no silent fall-back to other settings
        raise ExpertError(f"expert preset {path}: not found (give one with --preset)")
    data = dict(read_yaml_mapping(path, "expert preset", ExpertError))
    if data.get("env", env) != env:
        raise ExpertError(f"expert preset {path} is for env {data['env']!r}, not {env!r}")
    data["env"] = env
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        config = _from_dict(ExpertConfig, data)
    except ConfigError as error:
        raise ExpertError(f"expert config ({path}): {error}") from None
    return validate_config(config)


# ---------------------------------------------------------------------- Brax interface


def make_training_env(env: str, input_clip: float = 10.0, world_params: Any | None = None):
    """A batched Brax `Env` over the world `env` (see :class:`TrainingEnv`)."""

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

    with warnings.catch_warnings():  # jax 0.9 warns that the function is deprecated
        warnings.simplefilter("ignore", DeprecationWarning)
        if hasattr(module, "device_put_replicated"):
            return False
    module.device_put_replicated = device_put_replicated
    return True


def brax_networks_factory(config: ExpertConfig):
    """Brax's PPO network factory with this config's sizes: ReLU, tanh-normal head, no
    observation normalisation (the env already normalises)."""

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

    header, _ = read_expert(path)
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
