"""The rollout engine: `evaluate` flies all episodes of a pilot-copilot pair at once,
`evaluate_many` many pairs in one vmapped program, and `PilotUnion` / `CopilotUnion`
let one compile serve a whole matrix.

`evaluate` vmaps the world over `n_episodes` envs and one jitted `lax.scan` runs
`max_steps` agent steps. Each env stops counting at its first done step (its state, pilot
state and statistics are frozen from then on), so there is no Python loop over episodes
and no auto-reset. The applied action is clip(pilot_action + residual, -1, 1), stepped by
rsajax.models.shared_control.step as in training and play. The command: rsajax.evaluate.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rsajax.models import copilot as cp
from rsajax.models import shared_control
from rsajax.pilots import surrogates as pilot_lib

__all__ = [
    "Copilot",
    "EvalResult",
    "EvaluationError",
    "evaluate",
    "evaluate_many",
    "check_pair",
    "PilotUnion",
    "CopilotUnion",
]


class EvaluationError(ValueError):
    """Bad input to the evaluator: unknown kinds, unusable files, mismatched models."""


class Copilot(NamedTuple):
    """A copilot as the evaluator drives it.

    act(params, obs_raw[n, obs], pilot_action[n, act], key, deterministic) -> residual[n, act]
    (the contract of `rsajax.models.copilot.copilot_act`). `source` names the file it came from,
    for error messages.
    """

    params: Any
    act: Callable[..., jax.Array]
    name: str = "copilot"
    source: str = ""


class EvalResult(NamedTuple):
    """Per-episode outcomes of `evaluate` (numpy arrays, leading dim n_episodes).

    success, crash, timeout   [n] bool: the world's outcome flags on the episode's done step;
                              `timeout` also holds episodes still running at max_steps
    unfinished                [n] bool: still running when max_steps ran out
    goal_return               [n] float32: sum of the world's reward over the episode
    length                    [n] int32: agent steps taken (the done step included)
    residual_norm             [n] float32: mean over the episode's steps of ||residual||_2
    applied_change_norm       [n] float32: mean of ||applied - pilot_action||_2 (what the
                              residual changed after clipping)
    initial_state             the n reset states (a batched `State`), e.g. for terrain
    trajectory                `record(state)` after every step, leaves [n, max_steps, ...],
                              or None; entries after an episode's end repeat its last state
    alive                     [n, max_steps] bool: the step was part of the episode
    pilot_action, applied_action  [n, max_steps, act] with record_actions, else None
    """

    success: np.ndarray
    crash: np.ndarray
    timeout: np.ndarray
    unfinished: np.ndarray
    goal_return: np.ndarray
    length: np.ndarray
    residual_norm: np.ndarray
    applied_change_norm: np.ndarray
    initial_state: Any = None
    trajectory: Any = None
    alive: np.ndarray | None = None
    pilot_action: np.ndarray | None = None
    applied_action: np.ndarray | None = None


def _as_copilot(copilot: Any) -> Copilot | None:
    if copilot is None or isinstance(copilot, Copilot):
        return copilot
    if callable(copilot):  # a plain (obs, pilot_action, key) -> residual closure
        return Copilot(params=(), act=lambda _p, o, a, k, _d: copilot(o, a, k), name="closure")
    raise EvaluationError(f"copilot must be None, a Copilot or a callable, got {type(copilot)}")


def _shape_error(what: str, source: str, detail: str) -> EvaluationError:
    where = f" ({source})" if source else ""
    return EvaluationError(f"{what}{where}: {detail}")


def check_pair(world: Any, params: Any, pilot: Any, copilot: Copilot | None, n: int = 2) -> None:
    """Trace (not compile) the pilot and the copilot on the world's shapes.

    Raises `EvaluationError` naming the model when its action or input size does not match
    the world (e.g. a drone copilot on the lander), before anything is jitted.
    """
    obs_size, action_size = int(world.observation_size), int(world.action_size)
    obs = jax.ShapeDtypeStruct((n, obs_size), jnp.float32)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    pilot_name = getattr(pilot, "name", "pilot")
    pilot_source = getattr(pilot, "source", "")
    try:
        pilot_state = jax.eval_shape(lambda k: pilot.init(k, n), key)
        out = jax.eval_shape(
            lambda p, s, o, k: pilot.act(p, s, o, k), pilot.params, pilot_state, obs, key
        )
    except Exception as error:  # flax/jax shape errors are of many types
        raise _shape_error(
            f"pilot {pilot_name!r}",
            pilot_source,
            f"does not run on {world.name} observations of size {obs_size}: {error}",
        ) from error
    action = out[0]
    if tuple(action.shape) != (n, action_size):
        raise _shape_error(
            f"pilot {pilot_name!r}",
            pilot_source,
            f"gives actions of shape {tuple(action.shape)}, {world.name} needs "
            f"({n}, {action_size})",
        )
    if copilot is None:
        return
    pilot_action = jax.ShapeDtypeStruct((n, action_size), jnp.float32)
    try:
        residual = jax.eval_shape(
            lambda p, o, a, k: copilot.act(p, o, a, k, False),
            copilot.params,
            obs,
            pilot_action,
            key,
        )
    except Exception as error:
        raise _shape_error(
            f"copilot {copilot.name!r}",
            copilot.source,
            f"does not run on {world.name} (observation {obs_size}, action {action_size}): {error}",
        ) from error
    if tuple(residual.shape) != (n, action_size):
        raise _shape_error(
            f"copilot {copilot.name!r}",
            copilot.source,
            f"gives residuals of shape {tuple(residual.shape)}, {world.name} needs "
            f"({n}, {action_size})",
        )


def _where_alive(alive: jax.Array, new: Any, old: Any) -> Any:
    """Per env: take `new` where alive, keep `old` elsewhere (alive [n] broadcasts)."""

    def pick(a, b):
        mask = alive.reshape(alive.shape + (1,) * (jnp.ndim(a) - 1))
        return jnp.where(mask, a, b)

    return jax.tree.map(pick, new, old)


def _rollout(
    world: Any,
    pilot_init: Callable,
    pilot_act: Callable,
    copilot_act: Callable | None,
    record: Callable | None,
    record_actions: bool,
    n_episodes: int,
    max_steps: int,
    deterministic_copilot: bool,
    world_params: Any,
    pilot_params: Any,
    copilot_params: Any,
    key: jax.Array,
):
    """The jitted body of `evaluate` (world, functions and sizes are static)."""
    reset_key, pilot_key, loop_key = jax.random.split(key, 3)
    reset_keys = jax.random.split(reset_key, n_episodes)
    states = jax.vmap(world.reset, in_axes=(0, None))(reset_keys, world_params)
    pilot_state = pilot_init(pilot_key, n_episodes)

    def step(states, applied):
        return jax.vmap(world.step, in_axes=(0, 0, None))(states, applied, world_params)

    n = n_episodes
    zeros = jnp.zeros((n,), jnp.float32)
    false = jnp.zeros((n,), bool)
    carry = dict(
        states=states,
        pilot_state=pilot_state,
        alive=jnp.ones((n,), bool),
        goal_return=zeros,
        length=jnp.zeros((n,), jnp.int32),
        residual_sum=zeros,
        change_sum=zeros,
        success=false,
        crash=false,
        timeout=false,
        nonfinite=false,
    )

    def body(c, t):
        pilot_key_t, copilot_key_t = jax.random.split(jax.random.fold_in(loop_key, t))
        obs = c["states"].obs
        pilot_action, new_pilot_state = pilot_act(pilot_params, c["pilot_state"], obs, pilot_key_t)
        residual = shared_control.copilot_residual(
            copilot_act, copilot_params, obs, pilot_action, copilot_key_t, deterministic_copilot
        )
        # NaN never enters the world: a bad action becomes 0 and is reported after the scan.
        stepped, applied, finite = shared_control.step(
            step, c["states"], pilot_action, residual, guard_nonfinite=True
        )
        live = c["alive"]
        done = stepped.done > 0.5
        ended = live & done
        info = stepped.info
        residual_norm = jnp.linalg.norm(jnp.where(finite[:, None], residual, 0.0), axis=-1)
        change_norm = jnp.linalg.norm(applied - jnp.clip(pilot_action, -1.0, 1.0), axis=-1)
        new = dict(
            states=_where_alive(live, stepped, c["states"]),
            pilot_state=_where_alive(live, new_pilot_state, c["pilot_state"]),
            alive=live & ~done,
            goal_return=c["goal_return"] + jnp.where(live, stepped.reward, 0.0),
            length=c["length"] + live.astype(jnp.int32),
            residual_sum=c["residual_sum"] + jnp.where(live, residual_norm, 0.0),
            change_sum=c["change_sum"] + jnp.where(live, change_norm, 0.0),
            success=c["success"] | (ended & (info["success"] > 0.5)),
            crash=c["crash"] | (ended & (info["crash"] > 0.5)),
            timeout=c["timeout"] | (ended & (info["timeout"] > 0.5)),
            nonfinite=c["nonfinite"] | (live & ~finite),
        )
        recorded = None if record is None else record(new["states"])
        actions = (pilot_action, applied) if record_actions else None
        return new, (recorded, live, actions)

    final, (trajectory, alive_steps, actions) = jax.lax.scan(body, carry, jnp.arange(max_steps))
    if actions is not None:
        actions = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), actions)
    if trajectory is not None:
        trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)
    steps = jnp.maximum(final["length"], 1).astype(jnp.float32)
    return dict(
        success=final["success"],
        crash=final["crash"],
        timeout=final["timeout"] | final["alive"],
        unfinished=final["alive"],
        goal_return=final["goal_return"],
        length=final["length"],
        residual_norm=final["residual_sum"] / steps,
        applied_change_norm=final["change_sum"] / steps,
        nonfinite=final["nonfinite"],
        initial_state=states,
        trajectory=trajectory,
        alive=jnp.swapaxes(alive_steps, 0, 1),
        actions=actions,
    )


# Compiled rollouts, keyed by the static parts (the same pilot functions reuse a compile).
_COMPILED: dict[tuple, tuple] = {}


def evaluate(
    world: Any,
    params: Any,
    pilot: Any,
    copilot: Any,
    n_episodes: int,
    key: jax.Array,
    max_steps: int = 1000,
    *,
    deterministic_copilot: bool = False,
    record: Callable | None = None,
    record_actions: bool = False,
) -> EvalResult:
    """Fly `n_episodes` episodes of `world` at once and return their outcomes.

    world, params   a world (`rsajax.envs.make`) and its params
    pilot           a `rsajax.pilots.surrogates.Pilot` (batched `init`/`act`)
    copilot         None, a `Copilot`, or a closure (obs[n, o], pilot_action[n, a], key) ->
                    residual[n, a]
    n_episodes      episodes, all flown in parallel
    key             PRNG key (reset keys, pilot and copilot randomness derive from it)
    max_steps       agent steps of the scan; episodes still running then count as timeouts
                    (and `unfinished`); the worlds' own time limit is 1000 steps
    deterministic_copilot  use the copilot's mean (the paper samples: default False)
    record          optional `state -> pytree` recorded after every step (e.g. positions)
    record_actions  also return the pilot's and the applied actions of every step
    """
    if int(n_episodes) < 1:
        raise EvaluationError(f"n_episodes must be >= 1, got {n_episodes}")
    if int(max_steps) < 1:
        raise EvaluationError(f"max_steps must be >= 1, got {max_steps}")
    copilot = _as_copilot(copilot)
    check_pair(world, params, pilot, copilot)
    copilot_act = None if copilot is None else copilot.act
    copilot_params = () if copilot is None else copilot.params
    static = (
        world,
        pilot.init,
        pilot.act,
        copilot_act,
        record,
        bool(record_actions),
        int(n_episodes),
        int(max_steps),
        bool(deterministic_copilot),
    )
    cache_key = tuple(id(x) for x in static[:5]) + static[5:]
    cached = _COMPILED.get(cache_key)
    if cached is None:
        # The entry holds the static objects too, so their ids cannot be reused meanwhile.
        cached = (jax.jit(partial(_rollout, *static)), static)
        _COMPILED[cache_key] = cached
    run = cached[0]
    out = jax.device_get(run(params, pilot.params, copilot_params, key))
    if np.any(out["nonfinite"]):
        bad = int(np.sum(out["nonfinite"]))
        who = "pilot" if copilot is None else "pilot or copilot"
        raise EvaluationError(
            f"the {who} produced non-finite actions in {bad} of {n_episodes} episodes "
            f"(pilot {getattr(pilot, 'name', '?')!r}"
            + ("" if copilot is None else f", copilot {copilot.name!r}")
            + ")"
        )
    return EvalResult(
        success=np.asarray(out["success"], bool),
        crash=np.asarray(out["crash"], bool),
        timeout=np.asarray(out["timeout"], bool),
        unfinished=np.asarray(out["unfinished"], bool),
        goal_return=np.asarray(out["goal_return"], np.float32),
        length=np.asarray(out["length"], np.int32),
        residual_norm=np.asarray(out["residual_norm"], np.float32),
        applied_change_norm=np.asarray(out["applied_change_norm"], np.float32),
        initial_state=out["initial_state"],
        trajectory=out["trajectory"],
        alive=np.asarray(out["alive"], bool),
        pilot_action=None if out["actions"] is None else np.asarray(out["actions"][0]),
        applied_action=None if out["actions"] is None else np.asarray(out["actions"][1]),
    )


def evaluate_many(
    world: Any,
    params: Any,
    pilots: Sequence[Any],
    copilots: Sequence[Any],
    pairs: Sequence[tuple[int, int]],
    n_episodes: int,
    keys: Sequence[jax.Array],
    max_steps: int = 1000,
    *,
    deterministic_copilot: bool = False,
) -> list[EvalResult]:
    """Fly every (pilot index, copilot index) pair of `pairs` for `n_episodes` episodes, all
    pairs at once: one compiled program vmapped over the pairs (`evaluate`'s rollout).

    pilots     pilots of one action size (`rsajax.pilots.surrogates.Pilot` or `load_pilot`'s); they
               sit behind one union, so under the vmap every pilot acts at every step and
               each pair's action is selected
    copilots   `rsajax.models.copilot.CopilotParams` of one family and hidden sizes, goal-free or
               full layouts alike (`copilot.to_gated` stacks them), or None for no copilot
    keys       one PRNG key per pair (the same key gives a pair the same terrains and
               pushes as `evaluate` with that key)
    Returns one `EvalResult` per pair (no initial states, trajectories or actions).
    Episodes, pairs and 1000 steps of the world cost memory and time in proportion:
    split a large batch of pairs over calls."""

    if not pairs:
        raise EvaluationError("evaluate_many: no pairs to fly")
    if len(keys) != len(pairs):
        raise EvaluationError(f"evaluate_many: {len(keys)} keys for {len(pairs)} pairs")
    for p_index, c_index in pairs:
        if not 0 <= p_index < len(pilots) or not 0 <= c_index < len(copilots):
            raise EvaluationError(f"evaluate_many: pair {(p_index, c_index)} out of range")
    union = pilot_lib.union(
        [pilot_lib.Pilot(p.params, p.init, p.act, getattr(p, "name", "pilot")) for p in pilots]
    )
    real = [c for c in copilots if c is not None]
    if real:
        gated = [cp.to_gated(c) for c in real]
        shapes = {str(jax.tree.map(np.shape, (g.policy, g.value))) for g in gated}
        if len({(g.family, g.hidden, g.action_size) for g in gated}) > 1 or len(shapes) > 1:
            raise EvaluationError("evaluate_many: copilots of different families or sizes")
        template = gated[0]
    used = []
    for _, c_index in pairs:
        c = copilots[c_index]
        used.append(None if c is None else cp.to_gated(c))
    has_copilot = jnp.asarray([c is not None for c in used])
    if real:
        fill = [template if c is None else c for c in used]
        stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *fill)
    which = jnp.asarray([p for p, _ in pairs], jnp.int32)
    pilot_params = union.params.replace(which=which)
    pilot_axes = pilot_lib.UnionParams(which=0, members=None)

    def copilot_act(c_params, obs, pilot_action, key, deterministic):
        on, c = c_params
        residual = cp.copilot_act(c, obs, pilot_action, key, deterministic)
        return jnp.where(on, residual, 0.0)

    one = partial(
        _rollout,
        world,
        union.init,
        union.act,
        copilot_act if real else None,
        None,
        False,
        int(n_episodes),
        int(max_steps),
        bool(deterministic_copilot),
    )
    c_arg = (has_copilot, stacked) if real else ()
    c_axes = (0, 0) if real else None
    run = jax.jit(jax.vmap(one, in_axes=(None, pilot_axes, c_axes, 0)))
    out = jax.device_get(run(params, pilot_params, c_arg, jnp.stack(list(keys))))
    results = []
    for i in range(len(pairs)):
        if np.any(out["nonfinite"][i]):
            raise EvaluationError(
                f"pair {pairs[i]}: non-finite actions in {int(np.sum(out['nonfinite'][i]))} "
                f"of {n_episodes} episodes"
            )
        results.append(
            EvalResult(
                success=np.asarray(out["success"][i], bool),
                crash=np.asarray(out["crash"][i], bool),
                timeout=np.asarray(out["timeout"][i], bool),
                unfinished=np.asarray(out["unfinished"][i], bool),
                goal_return=np.asarray(out["goal_return"][i], np.float32),
                length=np.asarray(out["length"][i], np.int32),
                residual_norm=np.asarray(out["residual_norm"][i], np.float32),
                applied_change_norm=np.asarray(out["applied_change_norm"][i], np.float32),
                alive=None,
            )
        )
    return results


# -------------------------------------------------------------- one compile, many pairs


class PilotUnion:
    """Several pilots behind one `act` function, chosen by a traced index
    (`rsajax.pilots.surrogates.union`).

    The world's step dominates compile time (minutes for the lunar solver on a small CPU),
    so the matrix compiles one rollout for all its pilots: `select(i)` returns a pilot
    whose params hold every member's params and the index i, and whose init/act are
    shared, so `evaluate` reuses one compile. Members must give actions of one shape.
    """

    def __init__(self, pilots: Sequence[Any]):
        if not pilots:
            raise EvaluationError("PilotUnion needs at least one pilot")

        self.members = tuple(pilots)
        try:
            self._union = pilot_lib.union(
                [pilot_lib.Pilot(m.params, m.init, m.act, m.name) for m in self.members]
            )
        except ValueError as error:
            raise EvaluationError(str(error)) from error

    def select(self, index: int) -> SourcedPilot:

        member = self.members[index]
        params = pilot_lib.select_member(self._union, index)
        return SourcedPilot(
            params, self._union.init, self._union.act, member.name, getattr(member, "source", "")
        )


class CopilotUnion:
    """Several copilots (None = no copilot, residual 0) behind one `act`, as PilotUnion."""

    def __init__(self, copilots: Sequence[Copilot | None]):
        if not copilots:
            raise EvaluationError("CopilotUnion needs at least one entry")
        self.members = tuple(copilots)
        members = self.members

        def act(params, obs, pilot_action, key, deterministic):
            def branch(j):
                def run(operand):
                    member_params, o, a, k = operand
                    if members[j] is None:
                        return jnp.zeros_like(a, jnp.float32)
                    residual = members[j].act(member_params[j], o, a, k, deterministic)
                    return residual.astype(jnp.float32)

                return run

            branches = [branch(j) for j in range(len(members))]
            operand = (params["members"], obs, pilot_action, key)
            return jax.lax.switch(params["which"], branches, operand)

        self._act = act

    def select(self, index: int) -> Copilot:
        member = self.members[index]
        params = {
            "which": jnp.int32(index),
            "members": tuple(() if m is None else m.params for m in self.members),
        }
        name = "none" if member is None else member.name
        source = "" if member is None else member.source
        return Copilot(params, self._act, name, source)


class SourcedPilot(NamedTuple):
    """A pilot (the `rsajax.pilots.surrogates.Pilot` fields) plus the file it came from."""

    params: Any
    init: Callable
    act: Callable
    name: str
    source: str = ""
