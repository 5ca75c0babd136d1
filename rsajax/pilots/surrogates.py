"""Surrogate pilots: the paper's experts, laggy and noisy experts, and imitation pilots.

A :class:`Pilot` is a namedtuple of pure functions over a batch of ``n`` envs::

    state = pilot.init(key, n)                                 # pytree, leading dim n
    action, state = pilot.act(pilot.params, state, obs, key)   # obs [n, obs_size] raw
    state = reset_done(pilot, state, done, key)                # re-init finished envs

``obs`` is the world's raw (unnormalised) observation; pilots normalise it themselves with
the world's fixed ``OBS_MEAN``/``OBS_STD`` (``(obs - mean) / max(std, 0.01)``, the released
models' normalisation) and read only the first 9 (lunar) or 15 (drone) values, as the
released pilots do. Actions are float32 in ``[-1, 1]``. ``params`` is a pytree holding the
network weights, the normalisation constants and the surrogate's probabilities, so all of
them can be vmapped, and ``act`` can run inside a jitted training scan.

Randomness is per env by default: laggy repeats, noise and model switches are
independent draws for every env, and a finished env's pilot state is re-initialised.
With ``shared=True`` (``pilot.shared_draws``) the surrogates draw as the paper's code
did: one coin per step for the whole batch, one imitation model for every env, and the
laggy pilot's held action and the imitation pilot's model kept across episode ends
(each pilot's ``reset`` says what a reset keeps).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rsajax.io.release import load_bc_pilot, load_drone_expert, load_lunar_expert
from rsajax.io.torch_pickle import CheckpointError
from rsajax.models.networks import GaussianPolicy, TanhPolicy, gaussian_sample

__all__ = [
    "Pilot",
    "WORLD_SIZES",
    "obs_normalisation",
    "expert",
    "gaussian_pilot",
    "tanh_pilot",
    "laggy",
    "noisy",
    "imitation",
    "reset_done",
    "union",
    "UnionParams",
    "select_member",
    "stack_params",
    "release_lunar_expert",
    "release_drone_expert",
    "release_bc_stack",
    "bc_model_files",
]


class Pilot(NamedTuple):
    """A batched surrogate pilot; see the module docstring for ``init``/``act``.

    ``action_size`` is known for every pilot built here; ``laggy`` needs it (or an explicit
    ``action_size=``) to size the repeated action it carries.
    """

    params: Any
    init: Callable[[jax.Array, int], Any]
    act: Callable[[Any, Any, jax.Array, jax.Array], tuple[jax.Array, Any]]
    name: str
    action_size: int | None = None
    # reset(params, state, done [n] bool, key) -> state: what an episode's end does to
    # the pilot state; None: the finished envs are re-initialised (`reset_done`)
    reset: Callable[[Any, Any, jax.Array, jax.Array], Any] | None = None
    source: str = ""  # the model file or folder it was loaded from, for messages


# (observation size, action size, number of leading observation values the pilots read)
WORLD_SIZES = {"lunar": (31, 2, 9), "drone": (15, 4, 15)}

_STD_FLOOR = 0.01


def _check_world(world: str) -> None:
    if world not in WORLD_SIZES:
        raise ValueError(f"unknown world {world!r}; pilots exist for {sorted(WORLD_SIZES)}")


def obs_normalisation(world: str) -> tuple[np.ndarray, np.ndarray]:
    """``(mean[obs_size], scale[obs_size])`` float32 with ``scale = max(std, 0.01)``, from
    ``rsajax.envs.<world>`` (``OBS_MEAN``, ``OBS_STD``)."""
    _check_world(world)
    module = importlib.import_module(f"rsajax.envs.{world}")
    mean, std = module.OBS_MEAN, module.OBS_STD
    mean = np.asarray(mean, dtype=np.float32)
    scale = np.maximum(np.asarray(std, dtype=np.float32), np.float32(_STD_FLOOR))
    return mean, scale


def _probability(name: str, p: Any) -> jax.Array:
    value = float(p)
    if not np.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
    return jnp.float32(value)


def _net_sizes(net_params: Any, out_layer: str, what: str) -> tuple[int, int, tuple[int, int]]:
    """(input size, action size, hidden sizes) read off a flax params tree's shapes."""
    try:
        layers = net_params["params"]
        fc1, fc2 = layers["fc1"]["kernel"].shape, layers["fc2"]["kernel"].shape
        out = layers[out_layer]["kernel"].shape
    except (KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{what}: not a {{'params': {{fc1, fc2, {out_layer}}}}} tree") from exc
    return fc1[-2], out[-1], (fc1[-1], fc2[-1])


def _obs_input(world: str, in_size: int, what: str) -> tuple[jax.Array, jax.Array]:
    _check_world(world)
    n_read = WORLD_SIZES[world][2]
    if in_size != n_read:
        raise ValueError(f"{what}: network reads {in_size} values, {world} pilots read {n_read}")
    mean, scale = obs_normalisation(world)
    return jnp.asarray(mean[:n_read]), jnp.asarray(scale[:n_read])


def _normalised(params: dict, obs: jax.Array, world: str, what: str) -> jax.Array:
    obs_size = WORLD_SIZES[world][0]
    if obs.ndim != 2 or obs.shape[1] != obs_size:
        raise ValueError(f"{what}: obs must be [n_envs, {obs_size}], got shape {obs.shape}")
    n_read = params["obs_mean"].shape[-1]
    return (obs[:, :n_read].astype(jnp.float32) - params["obs_mean"]) / params["obs_scale"]


def _stateless_init(key: jax.Array, n_envs: int) -> jax.Array:
    return jnp.zeros((n_envs,), jnp.float32)


def gaussian_pilot(
    net_params: Any,
    world: str,
    name: str = "gaussian",
    deterministic: bool = False,
    clip: bool = True,
) -> Pilot:
    """A ``GaussianPolicy`` pilot (BC pilot, PPO drone expert): action =
    mean + std * eps, or the mean when ``deterministic``; clipped to [-1, 1] when ``clip``.

    The reference clips its BC pilots' actions but hands its PPO drone expert's raw
    sample on (the copilot sees it, only the applied sum is clipped), so the drone expert
    is built with ``clip=False``; 92% of its action components lie outside [-1, 1], and
    clipping them first moved the released copilot's Table II rows by 0.1 to 0.36
    (docs/results.md)."""
    in_size, action_size, hidden = _net_sizes(net_params, "fc_mean", name)
    mean, scale = _obs_input(world, in_size, name)
    module = GaussianPolicy(action_size, hidden=hidden)
    params = {"net": net_params, "obs_mean": mean, "obs_scale": scale}

    def act(params, state, obs, key):
        x = _normalised(params, obs, world, name)
        mu, log_std = module.apply(params["net"], x)
        action = mu if deterministic else gaussian_sample(key, mu, log_std)
        if clip:
            action = jnp.clip(action, -1.0, 1.0)
        return action.astype(jnp.float32), state

    return Pilot(params, _stateless_init, act, name, action_size)


def tanh_pilot(net_params: Any, world: str = "lunar", name: str = "td3_expert") -> Pilot:
    """A deterministic ``TanhPolicy`` pilot (the TD3 lunar expert)."""
    in_size, action_size, hidden = _net_sizes(net_params, "linear", name)
    mean, scale = _obs_input(world, in_size, name)
    module = TanhPolicy(action_size, hidden=hidden)
    params = {"net": net_params, "obs_mean": mean, "obs_scale": scale}

    def act(params, state, obs, key):
        x = _normalised(params, obs, world, name)
        return jnp.clip(module.apply(params["net"], x), -1.0, 1.0).astype(jnp.float32), state

    return Pilot(params, _stateless_init, act, name, action_size)


def expert(world: str, net_params: Any) -> Pilot:
    """The paper's expert for ``world``: the deterministic TD3 tanh policy (lunar,
    ``TanhPolicy`` params) or the PPO Gaussian policy, sampled and not clipped (drone,
    as the reference hands it to the copilot; the world and `apply_residual` clip)."""
    if world == "lunar":
        return tanh_pilot(net_params, "lunar", "lunar_expert")
    if world == "drone":
        return gaussian_pilot(net_params, "drone", "drone_expert", clip=False)
    raise ValueError(f"unknown world {world!r}; experts exist for lunar and drone")


def laggy(
    base: Pilot, p_repeat: float = 0.8, action_size: int | None = None, shared: bool = False
) -> Pilot:
    """Repeats its previous action with probability ``p_repeat``, else takes ``base``'s.

    The first action of an episode (after ``init`` or ``reset_done``) is always ``base``'s,
    unless ``shared``: then one repeat coin is drawn per step for the whole batch, and the
    held action survives an episode's end (the new episode may start by repeating the old
    one's last action), as in the paper's code. ``base`` acts every step (its own state,
    e.g. an imitation pilot's model index, keeps evolving).
    State: ``{"base", "prev_action" [n, A], "has_prev" [n] bool}``.
    """
    size = action_size if action_size is not None else getattr(base, "action_size", None)
    if size is None:
        raise ValueError(f"laggy({base.name}): give action_size= (the base pilot does not say)")
    params = {
        "base": base.params,
        "p_repeat": _probability("p_repeat", p_repeat),
        "shared": jnp.asarray(bool(shared)),
    }

    def init(key, n_envs):
        return {
            "base": base.init(key, n_envs),
            "prev_action": jnp.zeros((n_envs, size), jnp.float32),
            "has_prev": jnp.zeros((n_envs,), bool),
        }

    def act(params, state, obs, key):
        key_base, key_repeat = jax.random.split(key)
        base_action, base_state = base.act(params["base"], state["base"], obs, key_base)
        u = _coins(key_repeat, obs.shape[0], params["shared"])
        repeat = state["has_prev"] & (u < params["p_repeat"])
        action = jnp.where(repeat[:, None], state["prev_action"], base_action)
        new_state = {"base": base_state, "prev_action": action, "has_prev": jnp.ones_like(repeat)}
        return action, new_state

    def reset(params, state, done, key):
        fresh = init(key, done.shape[0])
        fresh["base"] = reset_done(base, state["base"], done, key, params["base"])
        own = {k: _pick(done & ~params["shared"], fresh[k], state[k]) for k in fresh if k != "base"}
        return {"base": fresh["base"], **own}

    return Pilot(params, init, act, f"laggy({base.name})", size, reset)


def _coins(key: jax.Array, n: int, shared: jax.Array) -> jax.Array:
    """[n] uniform draws; with ``shared`` every env gets env 0's (one coin for the batch)."""
    u = jax.random.uniform(key, (n,))
    return jnp.where(shared, jnp.broadcast_to(u[0], u.shape), u)


def _pick(mask: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``mask`` ([n] bool) else ``old``, for one [n, ...] leaf."""
    return jnp.where(mask.reshape(mask.shape + (1,) * (old.ndim - 1)), new, old)


def noisy(base: Pilot, p_noise: float = 0.5, shared: bool = False) -> Pilot:
    """With probability ``p_noise`` a uniform random action in ``[-1, 1]^A``, else ``base``'s.

    ``shared``: one coin per step for the whole batch (every env random, or none); the
    random actions themselves are drawn per env, as in the paper's code."""
    params = {
        "base": base.params,
        "p_noise": _probability("p_noise", p_noise),
        "shared": jnp.asarray(bool(shared)),
    }

    def act(params, state, obs, key):
        key_base, key_coin, key_noise = jax.random.split(key, 3)
        base_action, base_state = base.act(params["base"], state, obs, key_base)
        u = _coins(key_coin, obs.shape[0], params["shared"])
        noise = jax.random.uniform(key_noise, base_action.shape, jnp.float32, -1.0, 1.0)
        action = jnp.where((u < params["p_noise"])[:, None], noise, base_action)
        return action, base_state

    def reset(params, state, done, key):
        return reset_done(base, state, done, key, params["base"])

    return Pilot(
        params, base.init, act, f"noisy({base.name})", getattr(base, "action_size", None), reset
    )


def stack_params(trees: list[Any]) -> Any:
    """Stack same-shaped params trees on a new leading axis (``[K, ...]`` leaves)."""
    if not trees:
        raise ValueError("stack_params: no models to stack")
    shapes = [jax.tree.map(np.shape, t) for t in trees]
    for i, s in enumerate(shapes[1:], 1):
        if s != shapes[0]:
            raise ValueError(f"stack_params: model {i} has shapes {s}, model 0 has {shapes[0]}")
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *trees)


def imitation(
    bc_params_stack: Any,
    p_switch: float = 0.001,
    world: str | None = None,
    shared: bool = False,
) -> Pilot:
    """Imitation surrogate over ``K`` BC models (``GaussianPolicy`` params stacked on a
    leading ``K`` axis, see :func:`stack_params`).

    Every env flies one model, drawn uniformly at ``init`` (so also at every episode start
    through ``reset_done``); before each step it switches, with probability ``p_switch``,
    to a uniformly drawn model (possibly the same one). Action = clip(Gaussian sample).
    ``shared``: one model flies every env, the switch coin and the new model are drawn
    once per step for the batch, and a reset keeps the model (the paper's code).
    ``world`` is inferred from the input size (9 lunar, 15 drone) unless given.
    State: ``{"model": [n] int32}``.
    """
    in_size, action_size, hidden = _net_sizes(bc_params_stack, "fc_mean", "imitation")
    n_models = bc_params_stack["params"]["fc1"]["kernel"].shape[0]
    if bc_params_stack["params"]["fc1"]["kernel"].ndim != 3:
        raise ValueError("imitation: params must be stacked on a leading model axis")
    if world is None:
        world = next((w for w, (_, _, k) in WORLD_SIZES.items() if k == in_size), None)
        if world is None:
            raise ValueError(f"imitation: BC models read {in_size} values; no world reads that")
    mean, scale = _obs_input(world, in_size, "imitation")
    module = GaussianPolicy(action_size, hidden=hidden)
    params = {
        "net": bc_params_stack,
        "obs_mean": mean,
        "obs_scale": scale,
        "p_switch": _probability("p_switch", p_switch),
        "shared": jnp.asarray(bool(shared)),
    }

    def draw_models(key, n, shared):
        drawn = jax.random.randint(key, (n,), 0, n_models, jnp.int32)
        return jnp.where(shared, jnp.broadcast_to(drawn[0], drawn.shape), drawn)

    def init(key, n_envs):
        # the shared flag is a param, but init has none: each env's own draw, and env 0's
        # model is given to every env by the first `act` of a shared pilot (below)
        return {"model": jax.random.randint(key, (n_envs,), 0, n_models, jnp.int32)}

    def act(params, state, obs, key):
        key_coin, key_pick, key_sample = jax.random.split(key, 3)
        n = obs.shape[0]
        shared = params["shared"]
        switch = _coins(key_coin, n, shared) < params["p_switch"]
        drawn = draw_models(key_pick, n, shared)
        current = jnp.where(shared, jnp.broadcast_to(state["model"][0], (n,)), state["model"])
        model = jnp.where(switch, drawn, current)
        x = _normalised(params, obs, world, "imitation")
        # All K models on all envs ([K, n, A]) then pick: K is small, and this avoids
        # gathering a copy of the weights per env.
        mu, log_std = jax.vmap(lambda p: module.apply(p, x))(params["net"])
        pick = model[None, :, None]
        mu = jnp.take_along_axis(mu, pick, axis=0)[0]
        log_std = jnp.take_along_axis(log_std, pick, axis=0)[0]
        action = jnp.clip(gaussian_sample(key_sample, mu, log_std), -1.0, 1.0)
        return action.astype(jnp.float32), {"model": model}

    def reset(params, state, done, key):
        fresh = init(key, done.shape[0])
        return {"model": _pick(done & ~params["shared"], fresh["model"], state["model"])}

    return Pilot(params, init, act, f"imitation[{n_models}]", action_size, reset)


def reset_done(
    pilot: Any, pilot_state: Any, done: jax.Array, key: jax.Array, params: Any = None
) -> Any:
    """The pilot state after the envs where ``done[n]`` is set finished an episode: the
    pilot's own ``reset`` (with ``params``, default ``pilot.params``) where it has one,
    else those envs re-initialised with ``pilot.init(key, n)``."""
    done = jnp.asarray(done).astype(bool)
    own = getattr(pilot, "reset", None)
    if own is not None:
        return own(pilot.params if params is None else params, pilot_state, done, key)
    fresh = pilot.init(key, done.shape[0])
    return jax.tree.map(lambda new, old: _pick(done, new, old), fresh, pilot_state)


@struct.dataclass
class UnionParams:
    """The params of a :func:`union` pilot: every member's params and the flying one."""

    which: jax.Array  # [] int32 index of the member that acts
    members: tuple  # each member's params, in order


def union(members: Sequence[Pilot]) -> Pilot:
    """Several pilots behind one ``init``/``act``; ``params.which`` picks the one that flies.

    The state is the tuple of every member's state, so switching members keeps each one's
    own. ``act`` runs ``lax.switch`` on ``which``: one member at run time, or (under a vmap
    over ``which``, as a sweep of several pilots does) every member with the chosen
    action selected. All members must give actions of one size. One compile then serves
    every member (the evaluator's matrix and the sweep rely on this)."""
    members = tuple(members)
    if not members:
        raise ValueError("union: needs at least one pilot")
    sizes = {m.action_size for m in members if m.action_size is not None}
    if len(sizes) > 1:
        raise ValueError(f"union: the pilots give actions of different sizes {sorted(sizes)}")

    def init(key, n_envs):
        keys = jax.random.split(key, len(members))
        return tuple(m.init(k, n_envs) for m, k in zip(members, keys, strict=True))

    def branch(j):
        def run(operand):
            member_params, states, obs, key = operand
            action, new = members[j].act(member_params[j], states[j], obs, key)
            return action.astype(jnp.float32), states[:j] + (new,) + states[j + 1 :]

        return run

    branches = [branch(j) for j in range(len(members))]

    def act(params, state, obs, key):
        return jax.lax.switch(params.which, branches, (params.members, state, obs, key))

    def reset(params, state, done, key):
        # every member's state follows the episodes (the members that do not fly too)
        keys = jax.random.split(key, len(members))
        return tuple(
            reset_done(m, s, done, k, p)
            for m, s, k, p in zip(members, state, keys, params.members, strict=True)
        )

    params = UnionParams(which=jnp.zeros((), jnp.int32), members=tuple(m.params for m in members))
    name = "union[" + ",".join(m.name for m in members) + "]"
    return Pilot(params, init, act, name, next(iter(sizes), None), reset)


def select_member(pilot: Pilot, index: Any) -> Any:
    """``pilot.params`` with member ``index`` (int or traced int32) flying when ``pilot``
    is a :func:`union`; a single pilot's params unchanged (``index`` must then be 0)."""
    if isinstance(pilot.params, UnionParams):
        return pilot.params.replace(which=jnp.asarray(index, jnp.int32))
    return pilot.params


# ----------------------------------------------------------------------------------------
# Release loaders (the paper's .pt files or their converted .npz model files)


def release_lunar_expert(path: str | os.PathLike) -> Pilot:
    """The paper's TD3 lunar expert from ``lunar_lander_agent/ckpts/*.pt`` (or converted)."""

    return expert("lunar", load_lunar_expert(path))


def release_drone_expert(path: str | os.PathLike) -> Pilot:
    """The paper's PPO drone expert from ``drone_reacher_agent/ckpts/*.pt`` (or converted)."""

    return expert("drone", load_drone_expert(path))


def bc_model_files(folder: str | os.PathLike) -> dict[str, Path]:
    """BC model files of a folder, by person: the release layout (``bc*/ckpts/<step>.pt``,
    the latest step of each) or flat ``*.npz`` model files (converted, or from rsajax.pilots.bc)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of BC models")
    files: dict[str, Path] = {}
    for sub in sorted(p for p in folder.iterdir() if (p / "ckpts").is_dir()):
        ckpts = sorted((sub / "ckpts").glob("*.pt"), key=lambda p: (len(p.stem), p.stem))
        if ckpts:
            files[sub.name] = ckpts[-1]
    for path in sorted(folder.glob("*.npz")):
        files.setdefault(path.stem, path)
    if not files:
        raise FileNotFoundError(f"{folder}: no BC models (bc*/ckpts/*.pt or *.npz)")
    return dict(sorted(files.items(), key=lambda kv: _natural_key(kv[0])))


def _natural_key(name: str) -> tuple:
    digits = "".join(c for c in name if c.isdigit())
    return (name.rstrip("0123456789"), int(digits) if digits else -1, name)


def release_bc_stack(
    folder: str | os.PathLike, world: str | None = None, names: Sequence[str] | None = None
) -> Any:
    """Load the BC models of ``folder`` (see :func:`bc_model_files`; all of them, or the
    people in ``names``) and stack them for :func:`imitation`: a ``{"params": ...}``
    tree with a leading model axis. An unknown name is a ValueError naming it."""

    files = bc_model_files(folder)
    if names:
        unknown = sorted(set(names) - set(files))
        if unknown:
            raise ValueError(f"{folder}: no BC model {', '.join(unknown)} (has {', '.join(files)})")
        files = {k: v for k, v in files.items() if k in set(names)}
    trees = [load_bc_pilot(path, world=world) for path in files.values()]
    sizes = {t["params"]["fc1"]["kernel"].shape[0] for t in trees}
    if len(sizes) != 1:
        raise CheckpointError(f"{folder}: BC models of different worlds (input sizes {sizes})")
    return stack_params(trees)
