"""The interface every rsajax world follows.

A world is a set of pure functions over `flax.struct.dataclass` pytrees:

    state = world.reset(key, params)            # one episode's first state
    state = world.step(state, action, params)   # one agent step (1/50 s)

`state` is a `State` with exactly the fields of Brax's `brax.envs.base.State`, so Brax's
wrappers and trainers accept the worlds through `brax_env(world, params)`; it is defined
here so that importing a world does not import Brax (and through it MuJoCo). Its fields,
for one env (vmap for a batch):

    pipeline_state  the world's physical state (its own dataclass)
    obs             [observation_size] float32, the spec's layout (unnormalised)
    reward          [] float32, this variant's reward for the step
    done            [] float32, 1.0 when terminated or truncated (Brax's convention)
    metrics         {} (free for wrappers)
    info            a dict of per-env scalars, always holding:
        "rng"         [2] uint32 key the next step draws its randomness from
        "steps"       [] int32 agent steps taken in this episode
        "terminated"  [] float32 1.0 when the episode ended by an event of the world
        "truncated"   [] float32 1.0 when it ended by the time limit alone
        "success", "crash", "timeout"  [] float32 outcome flags (0/1), set on the last step
        "final_obs"   [observation_size] the episode's last observation; `reset` sets it
                      to the first one so the info pytree keeps one structure in a scan

Termination and truncation are kept apart so that value targets bootstrap through a
time-limit end and not through a crash. `params` is a dataclass of physical and task
constants, a pytree, so it can be vmapped or randomised per env.

`autoreset_step` is the one place where episodes restart: it draws a fresh key for
every reset (no cached first state) and keeps the finished episode's last observation
in `info["final_obs"]`. Its batched forms (`batched_autoreset_step`, and
`pooled_autoreset_step` over states made ahead by `make_reset_pool`) share its merge of
the finished and the fresh episodes and compute what `vmap(autoreset_step)` computes.
"""

from __future__ import annotations

import functools
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

__all__ = [
    "State",
    "World",
    "autoreset_step",
    "batched_autoreset_step",
    "pooled_autoreset_step",
    "make_reset_pool",
    "any_across",
    "brax_env",
    "first_info",
    "OUTCOME_KEYS",
    "time_limit",
    "with_elapsed_steps",
]

OUTCOME_KEYS = ("success", "crash", "timeout")


@struct.dataclass
class State:
    """One env's state, field for field Brax's `State` (see the module docstring)."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


class World(Protocol):
    """What `registry.make(name)` returns: a namespace of pure functions."""

    name: str
    observation_size: int
    action_size: int

    def default_params(self) -> Any: ...

    def reset(self, key: jax.Array, params: Any) -> State: ...

    def step(self, state: State, action: jax.Array, params: Any) -> State: ...


def first_info(rng: jax.Array, obs: jax.Array, steps: jax.Array | int = 0, **extra) -> dict:
    """The info dict of an episode's first state, with every key the contract names.

    `rng` [2] uint32 is the key the first step draws from; `obs` [observation_size] also
    stands in `final_obs`, so the info pytree keeps one structure in a scan; `extra` adds
    the world's own scalars (given at their first-state values and dtypes).
    """
    zero = jnp.zeros((), jnp.float32)
    info = {
        "rng": jnp.asarray(rng),
        "steps": jnp.asarray(steps, jnp.int32),
        "terminated": zero,
        "truncated": zero,
        **{k: zero for k in OUTCOME_KEYS},
        "final_obs": obs,
    }
    info.update(extra)
    return info


def time_limit(params: Any) -> int:
    """The agent steps after which an episode is truncated (`max_steps` or `time_limit`
    of the world's params)."""
    for name in ("max_steps", "time_limit"):
        if hasattr(params, name):
            return int(getattr(params, name))
    raise ValueError(f"{type(params).__name__} has no max_steps or time_limit field")


def with_elapsed_steps(state: State, steps: jax.Array) -> State:
    """`state` as if `steps` ([] int32) agent steps of its episode had already passed, so
    the episode is truncated that many steps sooner; nothing else changes. Used to spread
    the time limits of envs that all start together (crppo's env.stagger_start). The
    worlds count steps in `info["steps"]`, the lunar one also in its pipeline state."""
    steps = jnp.asarray(steps, jnp.int32)
    state = state.replace(info={**state.info, "steps": steps})
    if hasattr(state.pipeline_state, "steps"):
        state = state.replace(pipeline_state=state.pipeline_state.replace(steps=steps))
    return state


def autoreset_step(world: World, state: State, action: jax.Array, params: Any) -> State:
    """Step one env; where the episode ended, start a new one from a fresh key.

    The returned state keeps this step's `reward`, `done` and the outcome flags of the
    episode that just ended (so a rollout records them), while `obs`,
    `pipeline_state` and the counters are those of the new episode's first state.
    The last observation of the finished episode is in `info["final_obs"]`, for
    bootstrapping truncated episodes. Shapes as for one env; vmap for a batch (or use
    `batched_autoreset_step`, which gives the same bits and skips unneeded resets).
    """
    stepped = world.step(state, action, params)
    rng, reset_key = jax.random.split(stepped.info["rng"])
    fresh = world.reset(reset_key, params)
    return _restart_finished(stepped, fresh, stepped.done > 0.5, rng)


def _where_envs(mask: jax.Array, new: Any, old: Any) -> Any:
    """`new` where `mask` else `old`, for one leaf: `mask` [] for one env or [n] for a
    batch whose leaves are [n, ...] (it broadcasts over the leaf's trailing axes)."""
    return jnp.where(mask.reshape(mask.shape + (1,) * (old.ndim - 1)), new, old)


def _restart_finished(stepped: State, fresh: State, done: jax.Array, rng: jax.Array) -> State:
    """`stepped` with the envs where `done` replaced by `fresh` (one env: `done` [];
    a batch: [n], leaves [n, ...]); the finished episodes' flags and last obs are kept for
    this transition, and the unfinished envs draw their next step from `rng`."""

    def pick(new, old):
        return _where_envs(done, new, old)

    pipeline = jax.tree.map(pick, fresh.pipeline_state, stepped.pipeline_state)
    info = dict(stepped.info)
    for k, v in fresh.info.items():
        if k in OUTCOME_KEYS or k in ("terminated", "truncated"):
            continue  # the finished episode's flags stay with this transition
        info[k] = jax.tree.map(pick, v, stepped.info[k])
    info["rng"] = pick(fresh.info["rng"], rng)
    info["final_obs"] = stepped.obs
    return stepped.replace(pipeline_state=pipeline, obs=pick(fresh.obs, stepped.obs), info=info)


# ------------------------------------------------------------------ batches of envs


def any_across(flag: jax.Array, axis_name: str | None) -> jax.Array:
    """`flag` ([] bool) or-ed over the members of an outer `vmap(..., axis_name=...)`, so a
    `lax.cond` on it stays a branch under that vmap instead of becoming a select that runs
    both sides (a sweep's runs then skip the resets together)."""
    if axis_name is None:
        return flag
    return jax.lax.psum(flag.astype(jnp.int32), axis_name) > 0


def _step_batch(world: World, state: State, action: jax.Array, params: Any):
    """One step of every env: (stepped, rng [n, 2] the envs' next keys, reset_key [n, 2]
    the keys a reset in this step would use, done [n] bool), the keys split as
    `autoreset_step` splits them."""
    stepped = jax.vmap(world.step, in_axes=(0, 0, None))(state, action, params)
    keys = jax.vmap(jax.random.split)(stepped.info["rng"])  # [n, 2, 2]
    return stepped, keys[:, 0], keys[:, 1], stepped.done > 0.5


def gather_chunk(n: int) -> int:
    """Rows per gathered chunk (`redo_in_chunks`) for a batch of n: a sixteenth of the
    batch, at least 16. Narrower chunks pay the same per-call cost for less work, and a
    chunk of 1-2 rows compiles to other code, whose transcendental functions may
    differ in the last bit."""
    return max(16, n // 16)


def redo_in_chunks(out: Any, redo: Any, args: Any, mask: jax.Array, chunk: int) -> Any:
    """`out` ([B, ...] leaves) with the rows where `mask` [B] replaced by `redo`'s, which
    is computed on the masked rows only, gathered `chunk` at a time in a while loop.

    redo(*args) -> a tree like `out`, for one row (it is vmapped over a chunk); args'
    leaves have the batch axis first. A batch pays for `redo` in proportion to the
    masked rows, not to B. The unmasked rows keep `out`'s values."""
    size = mask.shape[0]
    chunk = max(1, min(int(chunk), size))
    order = jnp.argsort(~mask, stable=True)  # the masked rows first, in row order
    n_masked = jnp.sum(mask.astype(jnp.int32))

    def more(state):
        return state[0] * chunk < n_masked

    def next_chunk(state):
        k, out = state
        # the last chunk may start earlier so it stays inside the batch: it then redoes
        # some masked rows again (the same bits), and `take` keeps the unmasked ones
        first = jnp.minimum(k * chunk, size - chunk)
        rows = jax.lax.dynamic_slice_in_dim(order, first, chunk)
        take = (first + jnp.arange(chunk)) < n_masked
        new = jax.vmap(redo)(*jax.tree.map(lambda x: x[rows], args))

        def merge(n, o):
            return o.at[rows].set(jnp.where(take.reshape((-1,) + (1,) * (n.ndim - 1)), n, o[rows]))

        return k + 1, jax.tree.map(merge, new, out)

    return jax.lax.while_loop(more, next_chunk, (jnp.zeros((), jnp.int32), out))[1]


def default_reset_chunk(n_envs: int) -> int:
    """The `reset_chunk` `batched_autoreset_step` uses unless told: on a CPU
    `gather_chunk(n_envs)`, so a step pays for the resets of the envs that finished,
    not for the whole batch's; on an accelerator the whole batch (0), where a wider
    vmap costs little and every trip of a loop waits for the host."""
    if jax.default_backend() != "cpu":
        return 0
    return gather_chunk(n_envs)


def reset_finished(
    world: World, params: Any, reset_key: jax.Array, done: jax.Array, chunk: int
) -> State:
    """Fresh states for the finished envs only, `chunk` envs per reset call
    (`redo_in_chunks`).

    reset_key [n, 2], done [n] bool. Returns a batch of states [n, ...] whose row i is
    `world.reset(reset_key[i], params)` wherever done[i] (the same bits as resetting
    the whole batch, for chunks of 3 envs or more: XLA compiles a batch of one or two to
    other code, whose transcendental functions may differ in the last bit); the other
    rows are unspecified (callers pick by `done`)."""
    n = done.shape[0]
    shapes = jax.eval_shape(world.reset, reset_key[0], params)
    fresh = jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype), shapes)
    return redo_in_chunks(fresh, lambda key: world.reset(key, params), (reset_key,), done, chunk)


def batched_autoreset_step(
    world: World,
    state: State,
    action: jax.Array,
    params: Any,
    axis_name: str | None = None,
    reset_chunk: int | None = None,
) -> State:
    """`autoreset_step` for a batch of envs, as `jax.vmap(autoreset_step)` computes it (bit
    for bit on the affine world; on the lander the reward may differ in its last bit, XLA
    fusing the two programs' arithmetic differently), but the resets are only computed
    in steps where some env finished (a `lax.cond` on
    the whole batch; resetting a lander costs a physics step, and most steps end no
    episode), and with `reset_chunk` = c > 0 only for the envs that finished, c at a
    time (`reset_finished`); 0 resets the whole batch; None takes
    `default_reset_chunk(n)`. state leaves [n, ...], action [n, act].
    Under an outer vmap (over seeds) the cond becomes a select and both sides run,
    unless that vmap's `axis_name` is given (`any_across`)."""
    stepped, rng, reset_key, done = _step_batch(world, state, action, params)
    n = done.shape[0]
    chunk = default_reset_chunk(n) if reset_chunk is None else int(reset_chunk)
    if chunk < 0:
        raise ValueError(f"reset_chunk must be >= 0 (0: the whole batch), got {reset_chunk}")

    def with_resets(_):
        if 0 < chunk < n:
            fresh = reset_finished(world, params, reset_key, done, chunk)
        else:
            fresh = jax.vmap(world.reset, in_axes=(0, None))(reset_key, params)
        return _restart_finished(stepped, fresh, done, rng)

    def without_resets(_):
        info = dict(stepped.info)
        info["rng"] = rng
        info["final_obs"] = stepped.obs
        return stepped.replace(info=info)

    return jax.lax.cond(any_across(jnp.any(done), axis_name), with_resets, without_resets, None)


def make_reset_pool(world: World, params: Any, key: jax.Array, size: int) -> State:
    """`size` fresh env states ([size, ...]), each from its own key split from `key`."""
    return jax.vmap(world.reset, in_axes=(0, None))(jax.random.split(key, size), params)


def pooled_autoreset_step(
    world: World,
    state: State,
    action: jax.Array,
    params: Any,
    pool: State,
    used: jax.Array,
    axis_name: str | None = None,
) -> tuple[State, jax.Array]:
    """`batched_autoreset_step` whose finished envs restart from `pool` (states made
    ahead by `make_reset_pool`, [P, ...]) instead of resetting in this step.

    `used` ([] int32) counts the pool's entries taken so far; the envs that finish in
    this step take the next ones in env order, each entry once. Envs beyond the pool's
    end reset from their own keys as `batched_autoreset_step` does, in a `lax.cond`
    that runs only when the pool is short. Returns (state, used)."""
    stepped, rng, reset_key, done = _step_batch(world, state, action, params)
    pool_size = pool.obs.shape[0]
    entry = used + jnp.cumsum(done.astype(jnp.int32)) - 1  # [n]: the pool entry each takes
    short = done & (entry >= pool_size)
    taken = jax.tree.map(lambda x: x[jnp.clip(entry, 0, pool_size - 1)], pool)

    def beyond_the_pool(_):
        fresh = jax.vmap(world.reset, in_axes=(0, None))(reset_key, params)
        return jax.tree.map(functools.partial(_where_envs, short), fresh, taken)

    fresh = jax.lax.cond(
        any_across(jnp.any(short), axis_name), beyond_the_pool, lambda _: taken, None
    )
    used = used + jnp.sum(done.astype(jnp.int32))
    return _restart_finished(stepped, fresh, done, rng), used


def brax_env(world: World, params: Any | None = None):
    """Bind a world to fixed params as a `brax.envs.Env`, for Brax's wrappers and trainers.

    Brax's `Env.reset(rng)` / `Env.step(state, action)` take no params; the returned
    object closes over them. Brax's own auto-reset wrapper caches the first state; this
    project's loops use `autoreset_step` instead. Brax is imported only here.

    The worlds count their steps in `info["steps"]`, the key Brax's `EpisodeWrapper` counts
    in too: Brax sees the world's count as `info["world_steps"]`, so that its episode
    limit counts agent steps once (tests/test_brax_env.py).
    """
    from brax.envs.base import Env

    bound = world.default_params() if params is None else params

    def to_brax(state: State, wrapper_steps: Any = None) -> State:
        info = dict(state.info)
        info["world_steps"] = info.pop("steps")
        if wrapper_steps is not None:
            info["steps"] = wrapper_steps
        return state.replace(info=info)

    class BraxAdapter(Env):
        def reset(self, rng: jax.Array) -> State:
            return to_brax(world.reset(rng, bound))

        def step(self, state: State, action: jax.Array) -> State:
            info = dict(state.info)
            wrapper_steps = info.pop("steps", None)
            info["steps"] = info.pop("world_steps")
            stepped = world.step(state.replace(info=info), action, bound)
            return to_brax(stepped, wrapper_steps)

        @property
        def observation_size(self) -> int:
            return world.observation_size

        @property
        def action_size(self) -> int:
            return world.action_size

        @property
        def backend(self) -> str:
            return "rsajax"

    return BraxAdapter()
