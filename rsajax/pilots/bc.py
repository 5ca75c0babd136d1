"""Behavioural cloning: demonstrations on disk, a BC trainer, synthetic demonstrators.

Demonstrations
    A folder per demonstrator, one ``.npz`` file per episode (``episode_00000.npz``, ...)::

        demos/<person>/episode_00000.npz
            version  int64 []            DEMO_VERSION
            world    str   []            "lunar" | "drone"
            obs      float32 [T, obs]    raw observations the demonstrator saw
            action   float32 [T, act]    the demonstrator's actions, in [-1, 1]
            flags    uint8 [3]           episode outcome (success, crash, timeout)

    Each episode is written atomically (temp file in the same folder, fsync, rename, fsync
    of the folder), so an interrupted recording loses at most the episode in progress;
    leftover temp files (``.episode_*.tmp``) are ignored by the reader. Files load with
    ``allow_pickle=False``. :func:`read_episode` validates everything and names the bad file.

Trainer
    :func:`train_bc` fits ``GaussianPolicy`` (128-128 ReLU, log-std head) by maximum
    likelihood of the demonstrator's actions given the first 9 (lunar) / 15 (drone)
    normalised observation values; defaults are the paper's (Adam lr 1e-3, batch 32, 100
    epochs, every sample once per epoch, last partial batch included).
    :func:`train_bc_folder` makes one model file per demonstrator, and :func:`imitation_pilot`
    turns a folder of them into the imitation surrogate.

Synthetic demonstrators
    The paper's people are not available, so :func:`synthetic_person` makes *synthetic*
    stand-ins out of an expert pilot with person-like handicaps: a reaction delay (acts on
    an observation ``delay`` steps old), gain and bias on the expert's action, a dead zone
    (small commands become 0), occasional overcorrection (with probability ``p_overcorrect``
    per step, the command is amplified for ``overcorrect_steps`` steps) and Gaussian motor
    noise. :data:`SYNTHETIC_PEOPLE` holds several such settings. They are documented as
    synthetic everywhere they are written (``synthetic: true`` in model headers).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rsajax.envs import make
from rsajax.io.atomic import write_atomically
from rsajax.io.model_files import DAMAGED_ARCHIVE_ERRORS, save_model
from rsajax.models.networks import GaussianPolicy, gaussian_log_prob
from rsajax.pilots import surrogates as pilots_lib

__all__ = [
    "DEMO_VERSION",
    "FLAG_NAMES",
    "DemoError",
    "Episode",
    "write_episode",
    "read_episode",
    "read_demonstrations",
    "BCResult",
    "train_bc",
    "train_bc_folder",
    "imitation_pilot",
    "PersonParams",
    "SYNTHETIC_PEOPLE",
    "synthetic_person",
    "record_demonstrations",
]

DEMO_VERSION = 1
FLAG_NAMES = ("success", "crash", "timeout")
_EPISODE_RE = re.compile(r"episode_(\d{5,})\.npz")
_KEYS = {"version", "world", "obs", "action", "flags"}


class DemoError(ValueError):
    """A demonstration file or folder is missing, malformed or inconsistent."""


class Episode(NamedTuple):
    """One demonstrated episode: ``obs [T, obs]``, ``action [T, act]``, ``flags [3]``."""

    obs: np.ndarray
    action: np.ndarray
    flags: np.ndarray
    world: str


# ----------------------------------------------------------------------------------------
# Demonstrations on disk


def _validate_episode(obs: Any, action: Any, flags: Any, world: Any, where: str) -> Episode:
    if world not in pilots_lib.WORLD_SIZES:
        raise DemoError(f"{where}: unknown world {world!r}")
    obs_size, action_size, _ = pilots_lib.WORLD_SIZES[world]
    obs, action, flags = np.asarray(obs), np.asarray(action), np.asarray(flags)
    if obs.ndim != 2 or obs.shape[1] != obs_size or obs.shape[0] < 1:
        raise DemoError(f"{where}: obs has shape {obs.shape}, expected [T >= 1, {obs_size}]")
    if action.shape != (obs.shape[0], action_size):
        raise DemoError(
            f"{where}: action has shape {action.shape}, expected {(obs.shape[0], action_size)}"
        )
    for name, array in (("obs", obs), ("action", action)):
        if array.dtype.kind != "f":
            raise DemoError(f"{where}: {name} has dtype {array.dtype}, expected floats")
        if not np.all(np.isfinite(array)):
            raise DemoError(f"{where}: {name} holds NaN or inf")
    if np.any(np.abs(action) > 1.0):
        raise DemoError(f"{where}: actions outside [-1, 1] (max |a| = {np.abs(action).max()})")
    if flags.shape != (len(FLAG_NAMES),) or not np.isin(flags, (0, 1)).all():
        raise DemoError(f"{where}: flags must be {len(FLAG_NAMES)} values in {{0, 1}} {FLAG_NAMES}")
    return Episode(obs.astype(np.float32), action.astype(np.float32), flags.astype(np.uint8), world)


def write_episode(
    folder: str | os.PathLike,
    index: int,
    obs: Any,
    action: Any,
    flags: Any,
    world: str,
) -> Path:
    """Validate and atomically write ``folder/episode_<index:05d>.npz``; never overwrites."""
    folder = Path(folder)
    path = folder / f"episode_{index:05d}.npz"
    episode = _validate_episode(obs, action, flags, world, str(path))
    if path.exists():
        raise DemoError(f"{path}: already exists; refusing to overwrite it")
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {
        "version": np.int64(DEMO_VERSION),
        "world": np.array(world),
        "obs": episode.obs,
        "action": episode.action,
        "flags": episode.flags,
    }
    try:
        # never overwrites: fails if the file appeared meanwhile
        return write_atomically(path, lambda f: np.savez(f, **arrays), overwrite=False)
    except FileExistsError:
        raise DemoError(f"{path}: already exists; refusing to overwrite it") from None


def read_episode(path: str | os.PathLike) -> Episode:
    """Read and validate one episode file; :class:`DemoError` names the file and the fault."""
    path = Path(path)
    try:
        # open the file here: np.load(path) leaks its handle when the zip is damaged
        with open(path, "rb") as f:
            data = np.load(f, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy array
                raise DemoError(f"{path}: not an .npz archive of episode arrays")
            with data:
                missing = _KEYS - set(data.files)
                if missing:
                    raise DemoError(f"{path}: missing {sorted(missing)}")
                fields = {k: data[k] for k in _KEYS}
    except DemoError:
        raise
    except FileNotFoundError:
        raise DemoError(f"{path}: no such episode file") from None
    except DAMAGED_ARCHIVE_ERRORS as exc:
        raise DemoError(f"{path}: unreadable or truncated episode file ({exc})") from None
    version = fields["version"]
    if version.shape != () or version.dtype.kind not in "iu" or int(version) != DEMO_VERSION:
        raise DemoError(
            f"{path}: demonstration format version {version!r}, expected {DEMO_VERSION}"
        )
    world = fields["world"]
    if world.dtype.kind != "U" or world.shape != ():
        raise DemoError(f"{path}: world must be a string")
    return _validate_episode(
        fields["obs"], fields["action"], fields["flags"], str(world), str(path)
    )


def _episode_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if _EPISODE_RE.fullmatch(p.name)]
    return sorted(files, key=lambda p: int(_EPISODE_RE.fullmatch(p.name).group(1)))


def read_demonstrations(folder: str | os.PathLike) -> dict[str, list[Episode]]:
    """``folder/<person>/episode_*.npz`` -> ``{person: [Episode, ...]}`` (all validated, one
    world throughout). A folder holding episode files directly is one demonstrator."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DemoError(f"{folder}: no such demonstrations folder")
    people = {}
    if _episode_files(folder):
        people[folder.name] = folder
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if _episode_files(sub):
            people[sub.name] = sub
    if not people:
        raise DemoError(f"{folder}: no episode_*.npz files (directly or in sub-folders)")
    demos = {name: [read_episode(p) for p in _episode_files(sub)] for name, sub in people.items()}
    worlds = {ep.world for eps in demos.values() for ep in eps}
    if len(worlds) != 1:
        raise DemoError(f"{folder}: episodes of several worlds {sorted(worlds)}")
    return demos


# ----------------------------------------------------------------------------------------
# Trainer


class BCResult(NamedTuple):
    """``params`` for ``GaussianPolicy``; ``epoch_nll [epochs]`` mean negative log-lik."""

    params: Any
    epoch_nll: np.ndarray


def _bc_inputs(obs: np.ndarray, world: str) -> np.ndarray:
    mean, scale = pilots_lib.obs_normalisation(world)
    n_read = pilots_lib.WORLD_SIZES[world][2]
    return ((obs[:, :n_read] - mean[:n_read]) / scale[:n_read]).astype(np.float32)


def train_bc(
    inputs: Any,
    actions: Any,
    key: jax.Array,
    epochs: int = 100,
    batch_size: int = 32,
    lr: float = 1e-3,
    hidden: Sequence[int] = (128, 128),
) -> BCResult:
    """Fit a ``GaussianPolicy`` to ``(inputs [N, in], actions [N, A])`` by maximum likelihood.

    ``inputs`` are network inputs (already normalised). Every epoch visits each sample once
    in a fresh random order, in minibatches of ``batch_size`` (the last one partial), with
    Adam (``lr``, betas 0.9/0.999, eps 1e-8). Returns the params and per-epoch mean NLL.
    """
    x = jnp.asarray(inputs, jnp.float32)
    y = jnp.asarray(actions, jnp.float32)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 1:
        raise ValueError(f"train_bc: inputs {x.shape} and actions {y.shape} must be [N, .]")
    if not (bool(jnp.all(jnp.isfinite(x))) and bool(jnp.all(jnp.isfinite(y)))):
        raise ValueError("train_bc: inputs or actions hold NaN or inf")
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise ValueError(f"train_bc: bad epochs={epochs}, batch_size={batch_size} or lr={lr}")
    n, n_actions = x.shape[0], y.shape[1]
    n_batches = -(-n // batch_size)
    module = GaussianPolicy(n_actions, hidden=tuple(hidden))
    key_init, key_epochs = jax.random.split(key)
    params = module.init(key_init, x[:1])
    optimiser = optax.adam(lr, b1=0.9, b2=0.999, eps=1e-8)

    def batch_loss(params, xb, yb, weight):
        mean, log_std = module.apply(params, xb)
        nll = -gaussian_log_prob(yb, mean, log_std)
        return jnp.sum(weight * nll) / jnp.sum(weight)

    def epoch(carry, key):
        params, opt_state = carry
        order = jax.random.permutation(key, n)
        # Pad the order to whole batches; padded slots get weight 0.
        padded = jnp.concatenate([order, jnp.zeros(n_batches * batch_size - n, order.dtype)])
        weight = (jnp.arange(n_batches * batch_size) < n).astype(jnp.float32)
        idx = padded.reshape(n_batches, batch_size)
        weight = weight.reshape(n_batches, batch_size)

        def step(carry, batch):
            params, opt_state = carry
            ib, wb = batch
            loss, grads = jax.value_and_grad(batch_loss)(params, x[ib], y[ib], wb)
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss * jnp.sum(wb)

        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), (idx, weight))
        return (params, opt_state), jnp.sum(losses) / n

    run = jax.jit(lambda p, s, keys: jax.lax.scan(epoch, (p, s), keys))
    (params, _), epoch_nll = run(
        params, optimiser.init(params), jax.random.split(key_epochs, epochs)
    )
    params = jax.tree.map(lambda a: np.asarray(a, np.float32), params)
    return BCResult(params, np.asarray(epoch_nll))


def train_bc_folder(
    demo_folder: str | os.PathLike,
    out_folder: str | os.PathLike,
    key: jax.Array,
    epochs: int = 100,
    batch_size: int = 32,
    lr: float = 1e-3,
    synthetic: bool | None = None,
) -> dict[str, Path]:
    """One BC model file (``out_folder/<person>.npz``, kind ``bc_pilot``) per demonstrator
    of ``demo_folder``. Refuses to overwrite an existing model file. ``synthetic`` is
    recorded in the header (``None``: unknown)."""
    demos = read_demonstrations(demo_folder)
    out_folder = Path(out_folder)
    targets = {person: out_folder / f"{person}.npz" for person in demos}
    clash = [str(p) for p in targets.values() if p.exists()]
    if clash:
        raise DemoError(f"model files already exist: {', '.join(clash)}; refusing to overwrite")
    written = {}
    for i, (person, episodes) in enumerate(demos.items()):
        world = episodes[0].world
        obs = np.concatenate([ep.obs for ep in episodes])
        actions = np.concatenate([ep.action for ep in episodes])
        result = train_bc(
            _bc_inputs(obs, world), actions, jax.random.fold_in(key, i), epochs, batch_size, lr
        )
        n_in, n_act = pilots_lib.WORLD_SIZES[world][2], pilots_lib.WORLD_SIZES[world][1]
        header = {
            "kind": "bc_pilot",
            "world": world,
            "demonstrator": person,
            "synthetic": synthetic,
            "n_episodes": len(episodes),
            "n_samples": int(obs.shape[0]),
            "training": {"epochs": epochs, "batch_size": batch_size, "lr": lr},
            "final_nll": float(result.epoch_nll[-1]),
            "layout": {
                "policy": {
                    "module": "GaussianPolicy",
                    "in_size": n_in,
                    "action_size": n_act,
                    "hidden": [128, 128],
                }
            },
        }
        written[person] = save_model(targets[person], header, {"policy": result.params})
    return written


def imitation_pilot(model_folder: str | os.PathLike, p_switch: float = 0.001) -> pilots_lib.Pilot:
    """The imitation surrogate over every BC model file in ``model_folder``."""
    return pilots_lib.imitation(pilots_lib.release_bc_stack(model_folder), p_switch=p_switch)


# ----------------------------------------------------------------------------------------
# Synthetic demonstrators


@struct.dataclass
class PersonParams:
    """Handicaps of a synthetic demonstrator (all scalars; a pytree, so vmappable).

    delay               steps of reaction delay (0 .. max_delay of the pilot)
    gain, bias          applied to the expert's action: gain * a + bias
    dead_zone           commands with |a| below it become 0 (per axis)
    p_overcorrect       per-step probability of starting an overcorrection
    overcorrect_gain    factor the command is multiplied by while overcorrecting
    overcorrect_steps   how long an overcorrection lasts
    noise_std           Gaussian motor noise added last
    """

    delay: Any = 0
    gain: Any = 1.0
    bias: Any = 0.0
    dead_zone: Any = 0.0
    p_overcorrect: Any = 0.0
    overcorrect_gain: Any = 2.0
    overcorrect_steps: Any = 10
    noise_std: Any = 0.0


# Several synthetic people (not the paper's participants: invented settings).
SYNTHETIC_PEOPLE = {
    "steady": PersonParams(delay=2, gain=0.9, bias=0.0, dead_zone=0.05, noise_std=0.05),
    "slow": PersonParams(delay=8, gain=0.8, bias=0.02, dead_zone=0.1, noise_std=0.1),
    "heavy_handed": PersonParams(
        delay=4, gain=1.4, bias=-0.05, dead_zone=0.0, p_overcorrect=0.02, noise_std=0.1
    ),
    "timid": PersonParams(delay=5, gain=0.6, bias=0.05, dead_zone=0.2, noise_std=0.05),
    "jittery": PersonParams(
        delay=3, gain=1.0, bias=0.0, dead_zone=0.02, p_overcorrect=0.01, noise_std=0.25
    ),
}


def synthetic_person(
    base: pilots_lib.Pilot, person: PersonParams, obs_size: int, max_delay: int = 16
) -> pilots_lib.Pilot:
    """A synthetic demonstrator: ``base`` (an expert pilot) flown with ``person``'s handicaps.

    State: ``{"base", "history" [n, max_delay + 1, obs_size] (newest first), "filled" [n],
    "overcorrect_left" [n] int32}``. At an episode's start the history holds only the
    first observation, so the delayed observation is the oldest one seen so far.
    """
    if not 0 <= int(person.delay) <= max_delay:
        raise ValueError(f"synthetic_person: delay {person.delay} outside [0, {max_delay}]")
    action_size = getattr(base, "action_size", None)
    params = {"base": base.params, "person": jax.tree.map(jnp.asarray, person)}

    def init(key, n_envs):
        return {
            "base": base.init(key, n_envs),
            "history": jnp.zeros((n_envs, max_delay + 1, obs_size), jnp.float32),
            "filled": jnp.zeros((n_envs,), jnp.int32),
            "overcorrect_left": jnp.zeros((n_envs,), jnp.int32),
        }

    def act(params, state, obs, key):
        p = params["person"]
        key_base, key_over, key_noise = jax.random.split(key, 3)
        history = jnp.concatenate([obs[:, None].astype(jnp.float32), state["history"][:, :-1]], 1)
        filled = jnp.minimum(state["filled"] + 1, max_delay + 1)
        lag = jnp.minimum(jnp.asarray(p.delay, jnp.int32), filled - 1)
        seen = jnp.take_along_axis(history, lag[:, None, None], axis=1)[:, 0]
        a, base_state = base.act(params["base"], state["base"], seen, key_base)
        a = p.gain * a + p.bias
        a = jnp.where(jnp.abs(a) < p.dead_zone, 0.0, a)
        start = jax.random.uniform(key_over, (obs.shape[0],)) < p.p_overcorrect
        left = jnp.where(
            (state["overcorrect_left"] == 0) & start,
            jnp.asarray(p.overcorrect_steps, jnp.int32),
            state["overcorrect_left"],
        )
        a = jnp.where((left > 0)[:, None], a * p.overcorrect_gain, a)
        a = a + p.noise_std * jax.random.normal(key_noise, a.shape)
        new_state = {
            "base": base_state,
            "history": history,
            "filled": filled,
            "overcorrect_left": jnp.maximum(left - 1, 0),
        }
        return jnp.clip(a, -1.0, 1.0).astype(jnp.float32), new_state

    return pilots_lib.Pilot(params, init, act, f"synthetic({base.name})", action_size)


def record_demonstrations(
    world_name: str,
    pilot: pilots_lib.Pilot,
    folder: str | os.PathLike,
    n_episodes: int,
    key: jax.Array,
    n_parallel: int = 16,
    max_steps: int | None = None,
    world_params: Any = None,
) -> list[Path]:
    """Fly ``pilot`` in world ``world_name`` and write each episode to ``folder``
    (continuing after the highest episode index already there, so an interrupted recording
    resumes). Episodes run ``n_parallel`` at a time, each until its first ``done``."""

    world, default_params = make(world_name)
    params = default_params if world_params is None else world_params
    family = next((w for w in pilots_lib.WORLD_SIZES if world_name.startswith(w)), None)
    if family is None:
        raise ValueError(f"record_demonstrations: no pilots for world {world_name!r}")
    steps = int(max_steps if max_steps is not None else getattr(params, "max_steps", 1000))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    existing = _episode_files(folder)
    next_index = int(_EPISODE_RE.fullmatch(existing[-1].name).group(1)) + 1 if existing else 0

    @jax.jit
    def fly(key):
        key_reset, key_pilot, key_run = jax.random.split(key, 3)
        state = jax.vmap(world.reset, (0, None))(jax.random.split(key_reset, n_parallel), params)
        pilot_state = pilot.init(key_pilot, n_parallel)

        def step(carry, key):
            state, pilot_state = carry
            action, pilot_state = pilot.act(pilot.params, pilot_state, state.obs, key)
            nxt = jax.vmap(world.step, (0, 0, None))(state, action, params)
            flags = jnp.stack([nxt.info[k] for k in FLAG_NAMES], -1)
            return (nxt, pilot_state), (state.obs, action, nxt.done, flags)

        _, out = jax.lax.scan(step, (state, pilot_state), jax.random.split(key_run, steps))
        return out

    written: list[Path] = []
    batch = 0
    while len(written) < n_episodes:
        obs, action, done, flags = (np.asarray(v) for v in fly(jax.random.fold_in(key, batch)))
        batch += 1
        for env in range(n_parallel):
            if len(written) == n_episodes:
                break
            ends = np.flatnonzero(done[:, env] > 0.5)
            length = int(ends[0]) + 1 if ends.size else steps
            episode_flags = flags[length - 1, env] if ends.size else np.array([0, 0, 1])
            written.append(
                write_episode(
                    folder,
                    next_index,
                    obs[:length, env],
                    action[:length, env],
                    np.rint(episode_flags).astype(np.uint8),
                    family,
                )
            )
            next_index += 1
    return written
