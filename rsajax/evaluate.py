"""Score pilot-copilot pairs: `python -m rsajax.evaluate` and `evaluate(...)`.

`evaluate` flies all episodes at once: the world is vmapped over `n_episodes` envs and one
jitted `lax.scan` runs `max_steps` agent steps. Each env stops counting at its first done
step (its state, pilot state and statistics are frozen from then on), so there is no
Python loop over episodes and no auto-reset. The applied action is
clip(pilot_action + residual, -1, 1), stepped by rsajax.shared_control.step as in
training and play.

The CLI resolves models (the paper's release under ../shared/rsa_release by default, or the
project's own files), refuses bad input before anything is compiled, prints the rates with
95% Wilson intervals, and can write JSON, the paper's pilot x copilot matrix, figures and
a GIF. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rsajax import paper, shared_control, stats

__all__ = [
    "Copilot",
    "EvalResult",
    "EvaluationError",
    "evaluate",
    "evaluate_many",
    "check_pair",
    "PilotUnion",
    "CopilotUnion",
    "load_pilot",
    "load_copilot_source",
    "main",
]


class EvaluationError(ValueError):
    """Bad input to the evaluator: unknown kinds, unusable files, mismatched models."""


class Copilot(NamedTuple):
    """A copilot as the evaluator drives it.

    act(params, obs_raw[n, obs], pilot_action[n, act], key, deterministic) -> residual[n, act]
    (the contract of `rsajax.copilot.copilot_act`). `source` names the file it came from,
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
    pilot           a `rsajax.pilots.Pilot` (batched `init`/`act`)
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

    pilots     pilots of one action size (`rsajax.pilots.Pilot` or `load_pilot`'s); they
               sit behind one union, so under the vmap every pilot acts at every step and
               each pair's action is selected
    copilots   `rsajax.copilot.CopilotParams` of one family and hidden sizes, goal-free or
               full layouts alike (`copilot.to_gated` stacks them), or None for no copilot
    keys       one PRNG key per pair (the same key gives a pair the same terrains and
               pushes as `evaluate` with that key)
    Returns one `EvalResult` per pair (no initial states, trajectories or actions).
    Episodes, pairs and 1000 steps of the world cost memory and time in proportion:
    split a large batch of pairs over calls."""
    import rsajax.copilot as cp
    import rsajax.pilots as pilot_lib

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
    (`rsajax.pilots.union`).

    The world's step dominates compile time (minutes for the lunar solver on a small CPU),
    so the matrix compiles one rollout for all its pilots: `select(i)` returns a pilot
    whose params hold every member's params and the index i, and whose init/act are
    shared, so `evaluate` reuses one compile. Members must give actions of one shape.
    """

    def __init__(self, pilots: Sequence[Any]):
        if not pilots:
            raise EvaluationError("PilotUnion needs at least one pilot")
        import rsajax.pilots as pilot_lib

        self.members = tuple(pilots)
        try:
            self._union = pilot_lib.union(
                [pilot_lib.Pilot(m.params, m.init, m.act, m.name) for m in self.members]
            )
        except ValueError as error:
            raise EvaluationError(str(error)) from error

    def select(self, index: int) -> SourcedPilot:
        import rsajax.pilots as pilot_lib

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


# ------------------------------------------------------------------------ model sources

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RELEASE = REPO_ROOT.parent / "shared" / "rsa_release"
PILOT_KINDS = ("expert", "laggy", "noisy", "imitation", "zero")
# The release's folder of the copilots per world family (the pilots': rsajax.pilot_factory).
_RELEASE_COPILOT = {"lunar": "pretrained_lunar", "drone": "pretrained_drone"}


def world_family(world_name: str) -> str:
    """'lunar_reacher' -> 'lunar', 'drone_stabilizer' -> 'drone'."""
    family = world_name.split("_")[0]
    if family not in ("lunar", "drone", "affine"):
        raise EvaluationError(f"no model layout for world {world_name!r}")
    return family


def _model_file(path: Path, what: str) -> Path:
    """A model file, or the newest `.pt`/`.npz` of a folder (or of its `ckpts/`)."""
    from rsajax import pilot_factory

    try:
        return pilot_factory.model_file(path)
    except pilot_factory.PilotSourceError as error:
        raise EvaluationError(f"{what}: {error}") from error


def bc_model_files(
    folder: Path, include: Sequence[str] | None = None, exclude: Sequence[str] | None = None
) -> dict[str, Path]:
    """name -> file of every BC model in `folder` (subfolders like bc0/ckpts/*.pt of the
    release, or model files directly), filtered by `include` / `exclude` names."""
    from rsajax import pilot_factory

    try:
        return pilot_factory.select_bc_files(folder, include or (), exclude or ())
    except pilot_factory.PilotSourceError as error:
        raise _pilot_error(error) from error


def _pilot_error(error) -> EvaluationError:
    """A pilot_factory.PilotSourceError as the evaluator's error, naming its flag."""
    flag = _PILOT_FLAGS.get(error.field)
    return EvaluationError(f"{flag}: {error}" if flag else str(error))


# the evaluator's flag of each PilotSpec field, for its messages
_PILOT_FLAGS = {"bc_include": "--pilot-models-include", "bc_exclude": "--pilot-models-exclude"}


def _load_error(path: Path, error: Exception) -> EvaluationError:
    message = str(error)
    if str(path) not in message:
        message = f"{path}: {message}"
    return EvaluationError(message)


def load_pilot(
    kind: str,
    world_name: str,
    model: str | Path | None = None,
    *,
    release_dir: str | Path = DEFAULT_RELEASE,
    include: Sequence[str] | None = None,
    exclude: Sequence[str] | None = None,
    p_repeat: float = 0.8,
    p_noise: float = 0.5,
    p_switch: float = 0.001,
) -> Any:
    """Build a pilot of `kind` for `world_name` from a model file or folder
    (rsajax.pilot_factory, as training builds its pilots).

    expert / laggy / noisy: `model` is the expert's file (the release's TD3 lunar or PPO
    drone expert, a converted .npz, or a project expert), default the release's.
    imitation: `model` is a folder of BC models (default the release's), optionally a
    subset (include/exclude). Raises EvaluationError naming the file for
    missing/malformed models.
    """
    from rsajax import pilot_factory

    spec = pilot_factory.PilotSpec(
        world=world_name,
        kind=kind,
        source="release" if model is None else "file",
        model="" if model is None else str(model),
        release_dir=str(release_dir),
        bc_include=tuple(include or ()),
        bc_exclude=tuple(exclude or ()),
        p_repeat=p_repeat,
        p_noise=p_noise,
        p_switch=p_switch,
    )
    try:
        pilot = pilot_factory.build_pilot(spec)
        if kind == "imitation":
            name = f"imitation[{','.join(pilot_factory.bc_files(spec))}]"
        else:
            name = kind
    except pilot_factory.PilotSourceError as error:
        raise _pilot_error(error) from error
    return _named(pilot, name, pilot.source)


class SourcedPilot(NamedTuple):
    """A pilot (the `rsajax.pilots.Pilot` fields) plus the file it came from."""

    params: Any
    init: Callable
    act: Callable
    name: str
    source: str = ""


def _named(pilot: Any, name: str, source: str) -> SourcedPilot:
    """Remember where a pilot came from, for error messages."""
    return SourcedPilot(pilot.params, pilot.init, pilot.act, name, source)


def load_copilot_source(
    source: str | Path | None, world_name: str, *, release_dir: str | Path = DEFAULT_RELEASE
) -> Copilot | None:
    """A copilot from 'none', 'release' (the paper's imitation copilot of this world's
    family), a released `.pt`, a project model file (.npz, kind copilot) or a training
    run folder (its newest exported copilot or checkpoint).

    Refuses, naming the file, a copilot trained for another world (observation or action
    size mismatch) before anything is compiled.
    """
    if source is None or str(source) == "none":
        return None
    from rsajax import copilot as cp
    from rsajax.interop.rsa import CheckpointError

    family = world_family(world_name)
    if str(source) == "release":
        if family not in _RELEASE_COPILOT:
            raise EvaluationError(f"no released copilot for world {world_name!r}")
        source = Path(release_dir) / _RELEASE_COPILOT[family]
    path = Path(source)
    if path.is_dir() and not (path / "ckpts").is_dir() and _looks_like_run(path):
        return _copilot_from_run(path, world_name)
    path = _model_file(path, "copilot")
    try:
        if path.suffix == ".pt":
            params, lambda_param = cp.load_released(path, family)
            # The release holds the paper's imitation-trained copilots only.
            name = "imitation (released)"
        else:
            params = _project_copilot_file(path, world_name)
            name = path.stem
    except (CheckpointError, OSError, ValueError) as error:
        if isinstance(error, EvaluationError):
            raise
        raise _load_error(path, error) from error
    _check_copilot_layout(params, world_name, path)
    return Copilot(params=params, act=cp.copilot_act, name=name, source=str(path))


def _looks_like_run(path: Path) -> bool:
    return any((path / name).exists() for name in ("config.yaml", "config.json", "checkpoints"))


def _copilot_from_run(run: Path, world_name: str) -> Copilot:
    """The copilot of a training run folder (see rsajax.train for the layout): its final
    copilot (RUN/copilot.npz) when the run finished, else the newest other exported
    model file. copilot_best.npz is never picked for the folder: pass it by path."""
    from rsajax import copilot as cp
    from rsajax.export import COPILOT_FILE
    from rsajax.train import BEST_COPILOT_FILE

    final = run / COPILOT_FILE
    others = [
        p
        for p in list(run.glob("*.npz")) + list((run / "models").glob("*.npz"))
        if p.name not in (COPILOT_FILE, BEST_COPILOT_FILE) and not p.name.startswith(".")
    ]
    newest = max(others, key=lambda p: p.stat().st_mtime, default=None)
    source = final if final.is_file() else newest
    if source is not None:
        params = _project_copilot_file(source, world_name)
        _check_copilot_layout(params, world_name, source)
        return Copilot(params=params, act=cp.copilot_act, name=run.name, source=str(source))
    hint = (
        f"; its best feasible copilot is {run / BEST_COPILOT_FILE} (pass that path)"
        if (run / BEST_COPILOT_FILE).is_file()
        else ""
    )
    raise EvaluationError(
        f"copilot run {run}: holds no exported copilot model (*.npz){hint}; "
        f"`python -m rsajax.export {run}` writes one from its checkpoint"
    )


def _project_copilot_file(path: Path, world_name: str) -> Any:
    """A project copilot model file (.npz, kind 'copilot') -> CopilotParams."""
    from rsajax import copilot as cp
    from rsajax.checkpoint_io import ModelFileError, load_model

    try:
        header, trees = load_model(path, "copilot")
    except ModelFileError as error:
        raise EvaluationError(str(error)) from error
    family = header.get("world") or header.get("family") or world_family(world_name)
    full_obs = bool(header.get("full_obs", False))
    try:
        policy = trees["policy"]
        mean_kernel = np.asarray(policy["params"]["fc_mean"]["kernel"])
        hidden = (
            int(np.asarray(policy["params"]["fc1"]["kernel"]).shape[1]),
            int(np.asarray(policy["params"]["fc2"]["kernel"]).shape[1]),
        )
    except (KeyError, TypeError, IndexError) as error:
        raise EvaluationError(f"{path}: not a copilot policy tree ({error!r})") from error
    if family != world_family(world_name):
        raise EvaluationError(
            f"{path}: a {family} copilot cannot fly {world_name} (a {world_family(world_name)} "
            "world)"
        )
    return cp.CopilotParams(
        policy=jax.tree.map(jnp.asarray, policy),
        value=jax.tree.map(jnp.asarray, trees.get("value", {})),
        family=family,
        full_obs=full_obs,
        action_size=int(mean_kernel.shape[1]),
        hidden=hidden,
    )


def _check_copilot_layout(params: Any, world_name: str, path: Path) -> None:
    """Input and output sizes of a copilot's policy against the world's, naming the file."""
    from rsajax import copilot as cp
    from rsajax.envs import make

    world, _ = make(world_name)
    family = world_family(world_name)
    if params.family != family:
        raise EvaluationError(
            f"{path}: a {params.family} copilot cannot fly {world_name} (a {family} world)"
        )
    n_goal = 0 if params.full_obs else len(cp.obs_spec(family)[1])
    expected_in = int(world.observation_size) - n_goal + int(world.action_size)
    kernel = np.asarray(params.policy["params"]["fc1"]["kernel"])
    mean_kernel = np.asarray(params.policy["params"]["fc_mean"]["kernel"])
    what = "full" if params.full_obs else "goal-free"
    if kernel.shape[0] != expected_in:
        raise EvaluationError(
            f"{path}: copilot input size {kernel.shape[0]}, but {world_name} gives {expected_in} "
            f"({what} observation {int(world.observation_size) - n_goal} + action "
            f"{int(world.action_size)}): trained for another world?"
        )
    if mean_kernel.shape[1] != int(world.action_size):
        raise EvaluationError(
            f"{path}: copilot action size {mean_kernel.shape[1]}, {world_name} has "
            f"{int(world.action_size)}: trained for another world?"
        )


# ------------------------------------------------------------------------------- CLI


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise EvaluationError(f"empty model list {text!r}")
    return names


def build_parser() -> argparse.ArgumentParser:
    from rsajax.envs import names as world_names

    p = argparse.ArgumentParser(
        prog="python -m rsajax.evaluate",
        description="Score a pilot (with or without a copilot) over many episodes: success, "
        "crash and timeout rates with 95%% Wilson intervals, mean goal return, length and "
        "residual norm; or the paper's pilot x copilot matrix (--matrix).",
    )
    p.add_argument("--env", default="lunar_lander", choices=world_names(), help="world")
    p.add_argument("--pilot", default="laggy", help=f"pilot kind: {' | '.join(PILOT_KINDS)}")
    p.add_argument(
        "--pilot-model",
        default=None,
        help="expert/laggy/noisy: the expert's model file or folder (release .pt or project "
        ".npz); imitation: a folder of BC models. Default: the release under --release",
    )
    p.add_argument("--pilot-models-include", default=None, help="imitation: BC models to use (a,b)")
    p.add_argument("--pilot-models-exclude", default=None, help="imitation: BC models to leave out")
    p.add_argument("--p-repeat", type=float, default=0.8, help="laggy pilot repeat probability")
    p.add_argument("--p-noise", type=float, default=0.5, help="noisy pilot noise probability")
    p.add_argument("--p-switch", type=float, default=0.001, help="imitation switch probability")
    p.add_argument(
        "--copilot",
        default="none",
        help="none | release (the paper's imitation copilot) | a released .pt | a project "
        "copilot .npz | a training run folder",
    )
    p.add_argument("--deterministic-copilot", action="store_true", help="use the residual mean")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=1000, help="agent steps per episode at most")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--release", default=str(DEFAULT_RELEASE), help="the paper's release folder")
    p.add_argument("--json", default=None, help="write the scores to this JSON file")
    p.add_argument("--matrix", action="store_true", help="the paper's pilot x copilot table")
    p.add_argument("--copilots", default=None, help="--matrix: folder of trained runs, by name")
    p.add_argument(
        "--copilot-run",
        action="append",
        default=[],
        metavar="ROW=PATH",
        help="--matrix: the copilot of row laggy|noisy|imitation (repeatable)",
    )
    p.add_argument(
        "--no-release-row", action="store_true", help="--matrix: skip the released copilot's row"
    )
    p.add_argument(
        "--pilots",
        default="laggy,noisy,imitation",
        help="--matrix: the pilot columns (default laggy,noisy,imitation)",
    )
    p.add_argument("--out", default="runs/eval", help="--matrix: folder for CSV/JSON/Markdown")
    p.add_argument("--plots", default=None, help="write figures (PNG) into this folder")
    p.add_argument("--plot-episodes", type=int, default=40, help="episodes per trajectory panel")
    p.add_argument("--video", default=None, help="write a GIF of a few episodes here")
    p.add_argument("--video-episodes", type=int, default=3)
    p.add_argument("--video-every", type=int, default=2, help="GIF: keep every k-th step")
    p.add_argument(
        "--compile-cache",
        default=str(Path.home() / ".cache" / "rsajax" / "jax"),
        help="JAX persistent compilation cache folder ('' to disable)",
    )
    return p


def _validate_args(args: argparse.Namespace) -> None:
    """Everything checkable about the flags, before any model is loaded or compiled."""
    if args.pilot not in PILOT_KINDS:
        raise EvaluationError(
            f"--pilot: unknown pilot kind {args.pilot!r}; choose one of {', '.join(PILOT_KINDS)}"
        )
    for flag in ("episodes", "max_steps", "plot_episodes", "video_episodes", "video_every"):
        if getattr(args, flag) < 1:
            raise EvaluationError(f"--{flag.replace('_', '-')} must be >= 1")
    for flag in ("p_repeat", "p_noise", "p_switch"):
        value = getattr(args, flag)
        if not 0.0 <= value <= 1.0 or math.isnan(value):
            raise EvaluationError(f"--{flag.replace('_', '-')} must be in [0, 1], got {value}")
    if (args.pilot_models_include or args.pilot_models_exclude) and args.pilot != "imitation":
        if not args.matrix:
            raise EvaluationError("--pilot-models-include/exclude apply to --pilot imitation")
    if args.pilot_model is not None and not Path(args.pilot_model).exists():
        raise EvaluationError(f"--pilot-model: {args.pilot_model} does not exist")
    if args.copilot not in ("none", "release") and not Path(args.copilot).exists():
        raise EvaluationError(f"--copilot: {args.copilot} does not exist")
    if args.copilots is not None and not Path(args.copilots).is_dir():
        raise EvaluationError(f"--copilots: {args.copilots} is not a folder")
    for item in args.copilot_run:
        row, _, path = item.partition("=")
        if row not in paper.COPILOT_ROWS[1:] or not path:
            raise EvaluationError(f"--copilot-run {item!r}: expected laggy|noisy|imitation=PATH")
        if not Path(path).exists():
            raise EvaluationError(f"--copilot-run {item!r}: {path} does not exist")
    for column in _names(args.pilots) or ():
        if column not in PILOT_KINDS:
            raise EvaluationError(f"--pilots: unknown pilot kind {column!r}")


def _pilot_from_args(args, kind: str | None = None, world_name: str | None = None):
    kind = kind or args.pilot
    model = args.pilot_model
    if args.matrix and kind != args.pilot:
        model = None  # --pilot-model belongs to --pilot's kind
    if args.matrix and model is not None and (kind == "imitation") != (args.pilot == "imitation"):
        model = None
    return load_pilot(
        kind,
        world_name or args.env,
        model,
        release_dir=args.release,
        include=_names(args.pilot_models_include) if kind == "imitation" else None,
        exclude=_names(args.pilot_models_exclude) if kind == "imitation" else None,
        p_repeat=args.p_repeat,
        p_noise=args.p_noise,
        p_switch=args.p_switch,
    )


def _format_rate(summary: dict, metric: str) -> str:
    lo, hi = summary["intervals"][f"{metric}_rate"]["wilson"]
    return f"{summary[f'{metric}_rate']:.3f} [{lo:.3f}, {hi:.3f}]"


def format_summary(summary: dict) -> str:
    """One human-readable block of a `stats.summarize` dict."""
    return (
        f"success {_format_rate(summary, 'success')}  crash {_format_rate(summary, 'crash')}  "
        f"timeout {_format_rate(summary, 'timeout')}  (95% Wilson)\n"
        f"return {summary['mean_return']:.1f} +- {summary['return_se']:.1f} (se)  "
        f"length {summary['mean_length']:.0f}  |a_r| {summary['mean_residual_norm']:.3f}  "
        f"episodes {summary['episodes']}"
    )


def _timed_evaluate(
    world, params, pilot, copilot, args, key, record=None, n=None, record_actions=False
):
    start = time.perf_counter()
    result = evaluate(
        world,
        params,
        pilot,
        copilot,
        n or args.episodes,
        key,
        args.max_steps,
        deterministic_copilot=args.deterministic_copilot,
        record=record,
        record_actions=record_actions,
    )
    return result, time.perf_counter() - start


def _write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=float) + "\n")


def pilot_key(seed: int, pilot_kind: str) -> jax.Array:
    """The evaluation key of a pilot kind: every copilot flown with that pilot (matrix rows,
    single runs with the same --seed) meets the same terrains and initial pushes."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), PILOT_KINDS.index(pilot_kind))


def _single_record(family: str, positions: bool, video_envs: int):
    """The `record` function of a single evaluation: lunar positions for the figures and
    the whole state of the first `video_envs` envs for the GIF (None if neither)."""
    if not positions and not video_envs:
        return None

    def record(states):
        out = {}
        if positions:
            out["position"] = states.obs[:, :2]
        if video_envs:
            out["video"] = jax.tree.map(lambda x: x[:video_envs], states)
        return out

    return record


def run_single(args: argparse.Namespace) -> dict:
    from rsajax.envs import make

    world, params = make(args.env)
    family = world_family(args.env)
    pilot = _pilot_from_args(args)
    copilot = load_copilot_source(args.copilot, args.env, release_dir=args.release)
    check_pair(world, params, pilot, copilot)
    # With figures the pilot also flies without the copilot; a union makes both runs
    # share one compile.
    union = CopilotUnion([None] if copilot is None else [None, copilot])
    chosen = union.select(len(union.members) - 1)
    video_envs = min(args.video_episodes, args.episodes) if args.video else 0
    record = _single_record(family, bool(args.plots) and family == "lunar", video_envs)
    key = pilot_key(args.seed, args.pilot)
    result, seconds = _timed_evaluate(
        world, params, pilot, chosen, args, key, record=record, record_actions=bool(args.video)
    )
    summary = _describe(stats.summarize(result), args, pilot, copilot, seconds)
    print(f"{args.env}  pilot={pilot.name}  copilot={summary['copilot']}  seed={args.seed}")
    print(format_summary(summary))
    print(f"took {seconds:.1f} s (compile + {args.episodes} episodes) on {jax.devices()[0]}")
    if args.json:
        _write_json(args.json, summary)
        print(f"wrote {args.json}")
    if args.video:
        write_video(args.env, params, result, args)
    if args.plots:
        baseline = None
        if copilot is not None:
            baseline, _ = _timed_evaluate(
                world,
                params,
                pilot,
                union.select(0),
                args,
                key,
                record=record,
                record_actions=bool(args.video),
            )
            print(f"without the copilot: {format_summary(stats.summarize(baseline))}")
        _single_plots(args, pilot, copilot, summary, result, baseline)
    return summary


def _describe(summary: dict, args, pilot, copilot, seconds: float) -> dict:
    summary.update(
        env=args.env,
        pilot=pilot.name,
        pilot_source=getattr(pilot, "source", ""),
        copilot="none" if copilot is None else copilot.name,
        copilot_source="" if copilot is None else copilot.source,
        seed=args.seed,
        max_steps=args.max_steps,
        seconds=seconds,
    )
    return summary


# -------------------------------------------------------------------------- matrix


def _find_run(folder: Path, row: str, world_name: str) -> Path | None:
    """The run folder of `row` in `folder`: exactly `row`, `<world>_<row>`,
    `<family>_<row>`, else the one folder whose name contains `row`."""
    family = world_family(world_name)
    for name in (row, f"{world_name}_{row}", f"{family}_{row}"):
        if (folder / name).exists():
            return folder / name
    matches = [p for p in sorted(folder.iterdir()) if row in p.name and family in p.name]
    if not matches:
        matches = [p for p in sorted(folder.iterdir()) if row in p.name]
    if len(matches) > 1:
        raise EvaluationError(
            f"--copilots: several runs match {row!r} in {folder}: "
            f"{', '.join(p.name for p in matches)}; pick one with --copilot-run {row}=PATH"
        )
    return matches[0] if matches else None


def matrix_copilots(args: argparse.Namespace) -> dict[str, Copilot | None]:
    """Row name -> copilot (loaded and checked) for the matrix."""
    rows: dict[str, Copilot | None] = {"none": None}
    explicit = dict(item.split("=", 1) for item in args.copilot_run)
    for row in paper.COPILOT_ROWS[1:]:
        source = explicit.get(row)
        if source is None and args.copilots is not None:
            found = _find_run(Path(args.copilots), row, args.env)
            source = None if found is None else str(found)
        if source is not None:
            rows[row] = load_copilot_source(source, args.env, release_dir=args.release)
    family = world_family(args.env)
    release = Path(args.release) / _RELEASE_COPILOT.get(family, "")
    if not args.no_release_row and family in _RELEASE_COPILOT and release.exists():
        rows["imitation (released)"] = load_copilot_source(
            "release", args.env, release_dir=args.release
        )
    return rows


def paper_world(world_name: str) -> str:
    """The world whose paper table scores `world_name`: a `<world>_paper` variant (the
    reference simulator's quirks, e.g. drone_reacher_paper) is scored against <world>."""
    base = world_name.removesuffix("_paper")
    return base if base in paper.PAPER_TABLES else world_name


def _paper_cell(world_name: str, metric: str, row: str, pilot: str) -> float | None:
    return paper.paper_value(paper_world(world_name), metric, row.split(" ")[0], pilot)


def matrix_markdown(world_name: str, cells: dict, pilots: Sequence[str], seconds: float) -> str:
    """Three Markdown tables (success, crash, return), ours beside the paper's."""
    has_paper = paper_world(world_name) in paper.PAPER_TABLES
    lines = []
    for metric, label in (
        ("success", "success rate"),
        ("crash", "crash rate"),
        ("reward", "mean goal return"),
    ):
        header = ["copilot"]
        for p in pilots:
            header.append(f"{p} pilot")
            if has_paper:
                header.append("paper")
        lines.append(
            f"**{world_name}: {label}**" + (" (95% Wilson)" if metric != "reward" else " (+- se)")
        )
        lines.append("")
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        for row, by_pilot in cells.items():
            out = [row]
            for p in pilots:
                s = by_pilot.get(p)
                if s is None:
                    out.append("-")
                elif metric == "reward":
                    out.append(f"{s['mean_return']:.1f} +- {s['return_se']:.1f}")
                else:
                    out.append(_format_rate(s, metric))
                if has_paper:
                    ref = _paper_cell(world_name, metric, row, p)
                    out.append("-" if ref is None else f"{ref:g}")
            lines.append("| " + " | ".join(out) + " |")
        lines.append("")
    if has_paper and not paper.RETURNS_COMPARABLE.get(paper_world(world_name), True):
        lines.append(
            "The paper's drone return column is not this goal return (spec-training.md): "
            "compare rates only."
        )
    episodes = {s["episodes"] for row in cells.values() for s in row.values()}
    lines.append(
        f"{', '.join(map(str, sorted(episodes)))} episodes per cell; took {seconds:.0f} s in all."
    )
    return "\n".join(lines) + "\n"


def run_matrix(args: argparse.Namespace) -> dict:
    from rsajax.envs import make

    world, params = make(args.env)
    pilot_kinds = _names(args.pilots) or list(paper.PILOT_COLUMNS)
    start = time.perf_counter()
    pilots = {kind: _pilot_from_args(args, kind) for kind in pilot_kinds}
    copilots = matrix_copilots(args)
    for pilot in pilots.values():  # every pair traced before any compile
        for copilot in copilots.values():
            check_pair(world, params, pilot, copilot)
    print(
        f"{args.env}: rows {', '.join(copilots)}; pilots {', '.join(pilot_kinds)}; "
        f"{args.episodes} episodes per cell"
    )
    # One compiled rollout serves every cell (see PilotUnion).
    pilot_union = PilotUnion(list(pilots.values()))
    copilot_union = CopilotUnion(list(copilots.values()))
    cells: dict[str, dict[str, dict]] = {}
    for r, (row, copilot) in enumerate(copilots.items()):
        cells[row] = {}
        for c, (kind, pilot) in enumerate(pilots.items()):
            # One key per pilot column: rows of a column fly the same terrains and initial
            # pushes, so they differ by the copilot alone.
            key = pilot_key(args.seed, kind)
            result, seconds = _timed_evaluate(
                world, params, pilot_union.select(c), copilot_union.select(r), args, key
            )
            summary = stats.summarize(result)
            summary.update(
                pilot=pilot.name,
                pilot_source=getattr(pilot, "source", ""),
                copilot=row,
                copilot_source="" if copilot is None else copilot.source,
                seconds=seconds,
            )
            cells[row][kind] = summary
            print(
                f"  [{r * len(pilots) + c + 1}/{len(pilots) * len(copilots)}] copilot {row:>20}"
                f"  pilot {kind:>9}: success {summary['success_rate']:.3f}  crash "
                f"{summary['crash_rate']:.3f}  return {summary['mean_return']:7.1f}  "
                f"({seconds:.1f} s)",
                flush=True,
            )
    total = time.perf_counter() - start
    markdown = matrix_markdown(args.env, cells, pilot_kinds, total)
    print()
    print(markdown)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{args.env}_matrix"
    payload = {
        "env": args.env,
        "episodes": args.episodes,
        "seed": args.seed,
        "max_steps": args.max_steps,
        "seconds": total,
        "device": str(jax.devices()[0]),
        "cells": cells,
        "paper": paper.PAPER_TABLES.get(paper_world(args.env)),
    }
    _write_json(stem.with_suffix(".json"), payload)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "copilot",
                "pilot",
                "episodes",
                "success_rate",
                "success_low",
                "success_high",
                "crash_rate",
                "crash_low",
                "crash_high",
                "timeout_rate",
                "mean_return",
                "return_se",
                "mean_length",
                "mean_residual_norm",
                "paper_success",
                "paper_crash",
                "paper_reward",
                "seconds",
            ]
        )
        for row, by_pilot in cells.items():
            for kind, s in by_pilot.items():
                iv = s["intervals"]
                refs = [_paper_cell(args.env, m, row, kind) for m in paper.METRICS]
                writer.writerow(
                    [
                        row,
                        kind,
                        s["episodes"],
                        s["success_rate"],
                        *iv["success_rate"]["wilson"],
                        s["crash_rate"],
                        *iv["crash_rate"]["wilson"],
                        s["timeout_rate"],
                        s["mean_return"],
                        s["return_se"],
                        s["mean_length"],
                        s["mean_residual_norm"],
                        *["" if v is None else v for v in refs],
                        s["seconds"],
                    ]
                )
    stem.with_suffix(".md").write_text(markdown)
    print(f"wrote {stem}.json, .csv, .md")
    print(f"matrix took {total:.1f} s on {jax.devices()[0]}")
    if args.plots:
        from rsajax import plots

        path = plots.outcome_bars(
            cells,
            Path(args.plots) / f"{args.env}_matrix_bars.png",
            paper=paper.PAPER_TABLES.get(paper_world(args.env)),
            title=f"{args.env}: {args.episodes} episodes per bar",
        )
        print(f"wrote {path}")
    if args.json:
        _write_json(args.json, payload)
    return payload


# ------------------------------------------------------------------- figures and video

_OTHER_LUNAR = {"lunar_lander": "lunar_reacher", "lunar_reacher": "lunar_lander"}


def _tracks(world_name: str, result: EvalResult, limit: int):
    """LunarTracks of the first `limit` episodes of a result recorded with positions."""
    from rsajax import plots
    from rsajax.envs import render_lunar

    k = min(limit, int(result.length.shape[0]))
    first = jax.tree.map(lambda x: np.asarray(x)[:k], result.initial_state)
    sub = result._replace(
        success=result.success[:k],
        crash=result.crash[:k],
        timeout=result.timeout[:k],
        initial_state=first,
        trajectory=np.asarray(result.trajectory["position"])[:k],
        alive=result.alive[:k],
    )
    target = render_lunar.targets_of(first, None) if world_name == "lunar_reacher" else None
    return plots.lunar_tracks(sub, target=target)


def _single_plots(args, pilot, copilot, summary, result, baseline) -> None:
    """Figure 1 (trajectories, lunar worlds) and Figure 5 (bars) of one pilot."""
    from rsajax import plots
    from rsajax.envs import make

    out = Path(args.plots)
    out.mkdir(parents=True, exist_ok=True)
    label = _copilot_label(copilot)
    if world_family(args.env) == "lunar":
        panels = []
        if baseline is not None:
            panels.append(
                (
                    f"{args.env}, {pilot.name}, no copilot",
                    _tracks(args.env, baseline, args.plot_episodes),
                )
            )
        panels.append(
            (f"{args.env}, {pilot.name}, {label}", _tracks(args.env, result, args.plot_episodes))
        )
        other = _OTHER_LUNAR.get(args.env)
        if other is not None:
            # The same pilot and copilot in the other lunar world (a lander-trained copilot
            # flying the Reacher is the paper's generalisation test).
            world_o, params_o = make(other)
            pilot_o = pilot  # the lunar worlds share the observation layout
            entries = [None] if copilot is None else [None, copilot]
            union = CopilotUnion(entries)
            record = _single_record("lunar", True, 0)
            key = jax.random.PRNGKey(args.seed + 1)
            for index, name in enumerate(["no copilot", label][: len(entries)]):
                res, _ = _timed_evaluate(
                    world_o,
                    params_o,
                    pilot_o,
                    union.select(index),
                    args,
                    key,
                    record=record,
                    n=args.plot_episodes,
                )
                s = stats.summarize(res)
                print(f"{other} ({args.plot_episodes} episodes, {name}): {format_summary(s)}")
                panels.append(
                    (f"{other}, {pilot.name}, {name}", _tracks(other, res, args.plot_episodes))
                )
        path = plots.trajectory_figure(
            panels,
            out / f"{args.env}_{args.pilot}_trajectories.png",
            columns=2 if copilot is not None else 1,
            suptitle=f"{pilot.name} pilot: paths coloured by outcome",
        )
        print(f"wrote {path}")
    rows = {label: {args.pilot: summary}}
    if baseline is not None:
        rows = {"none": {args.pilot: stats.summarize(baseline)}, label: {args.pilot: summary}}
    path = plots.outcome_bars(
        rows,
        out / f"{args.env}_{args.pilot}_bars.png",
        paper=paper.PAPER_TABLES.get(paper_world(args.env)),
        title=f"{args.env}, {args.episodes} episodes per bar",
    )
    print(f"wrote {path}")


def _copilot_label(copilot: Copilot | None) -> str:
    return "no copilot" if copilot is None else copilot.name


def episode_frames(
    world_name: str, result: EvalResult, params: Any, every: int = 2
) -> list[list[np.ndarray]]:
    """RGB frames of the episodes whose whole states were recorded (`trajectory["video"]`):
    for each, its reset state then every `every`-th state after a step, the last included."""
    from rsajax.envs import render

    video = result.trajectory["video"]
    count = int(np.asarray(jax.tree.leaves(video)[0]).shape[0])
    episodes = []
    for i in range(count):
        length = int(result.length[i])
        index = list(range(0, length + 1, every))
        if index[-1] != length:
            index.append(length)  # always show the last state
        index = np.asarray(index)

        def one(first, steps, i=i, length=length, index=index):
            seq = np.concatenate([np.asarray(first)[i][None], np.asarray(steps)[i, :length]])
            return seq[index]

        seq = jax.tree.map(one, result.initial_state, video)
        actions = None
        if result.applied_action is not None:  # the action that led to each state
            applied = np.asarray(result.applied_action)[i, :length]
            actions = np.concatenate([np.zeros_like(applied[:1]), applied])[index]
        episodes.append(render.render_sequence(world_name, seq, params, actions))
    return episodes


def write_video(world_name: str, params: Any, result: EvalResult, args) -> Path | None:
    """A GIF of the first `--video-episodes` episodes of `result` (pillow writes it)."""
    from rsajax.envs import render

    if not render.renderable(world_name):
        print(f"no renderer for {world_name} yet: --video skipped")
        return None
    try:
        from PIL import Image
    except ImportError as error:  # pragma: no cover - pillow comes with matplotlib
        raise EvaluationError("--video needs pillow (pip install pillow)") from error
    frames = []
    for episode in episode_frames(world_name, result, params, args.video_every):
        frames.extend(episode)
        frames.extend([episode[-1]] * 15)  # a pause between episodes
    images = [Image.fromarray(f) for f in frames]
    path = Path(args.video)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=20 * args.video_every, loop=0
    )
    k = len(frames) and int(np.asarray(jax.tree.leaves(result.trajectory["video"])[0]).shape[0])
    outcomes = [
        "success" if s else "crash" if c else "timeout" if t else "neither"
        for s, c, t in zip(result.success[:k], result.crash[:k], result.timeout[:k], strict=True)
    ]
    print(f"wrote {path} ({len(images)} frames; episodes: {', '.join(outcomes)})")
    return path


def _enable_compile_cache(folder: str | None) -> None:
    """JAX's persistent compilation cache: a second run of the same evaluation skips the
    world's long compile (minutes for the lunar solver on a small CPU)."""
    if not folder:
        return
    Path(folder).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 5.0)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _validate_args(args)
        _enable_compile_cache(args.compile_cache)
        if args.matrix:
            run_matrix(args)
        else:
            run_single(args)
    except EvaluationError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
