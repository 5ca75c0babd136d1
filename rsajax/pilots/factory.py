"""One pilot factory: every pilot that training, sweeps, evaluation and play can fly.

A `PilotSpec` names a pilot (frozen, so it can key caches): its kind, the world it flies,
and where its models come from. `build_pilot(spec)` makes the `rsajax.pilots.surrogates.Pilot`.
Training reads the spec from its config (`spec_from_config`, the `pilot` section);
`rsajax.evaluation.sources.load_pilot` builds one from its flags. The sources:

    release    the paper's release under `release_dir`: the TD3 lunar / PPO drone expert
               (newest checkpoint of <agent>/ckpts/) and the BC models of
               behavioral_cloning_agents_<family>/
    project    this project's own expert of the world's family, models/experts/*.npz
    scripted   a hand-written controller (lunar only; no files)
    file       `model`: the expert's model file or folder (a release .pt, a converted
               .npz, or a project expert .npz from rsajax.experts), or for the imitation
               kind a folder of BC models

The affine test world has one expert whatever the source: its scripted controller.
Errors are `PilotSourceError`s naming the offending file and the spec's field, which the
config (ConfigError "pilot.<field>: ...") and the evaluator (EvaluationError) re-raise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp

from rsajax.config import REPO_ROOT, ConfigError
from rsajax.envs import make
from rsajax.envs.affine import ACTION_SIZE, expert_action
from rsajax.io.release import load_bc_pilot
from rsajax.io.torch_pickle import CheckpointError
from rsajax.pilots import expert_files as experts
from rsajax.pilots import surrogates as pilots

__all__ = [
    "PilotSpec",
    "PilotSourceError",
    "KINDS",
    "SOURCES",
    "PROJECT_EXPERTS",
    "build_pilot",
    "spec_from_config",
    "pilot_from_config",
    "bc_files",
    "select_bc_files",
    "model_file",
    "resolve_release",
    "world_family",
    "zero_pilot",
    "affine_expert",
    "scripted_lunar_expert",
    "project_expert",
]

KINDS = ("expert", "laggy", "noisy", "imitation", "zero")
SOURCES = ("release", "project", "scripted", "file")
PROJECT_EXPERTS = {"lunar": "lunar_lander.npz", "drone": "drone_reacher.npz"}
# the release's folder names per world family
RELEASE_EXPERT = {"lunar": "lunar_lander_agent", "drone": "drone_reacher_agent"}
RELEASE_BC = {
    "lunar": "behavioral_cloning_agents_lunar",
    "drone": "behavioral_cloning_agents_drone",
}


class PilotSourceError(ValueError):
    """A pilot that cannot be built; `field` names the `PilotSpec` field at fault."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclasses.dataclass(frozen=True)
class PilotSpec:
    """Which pilot flies (see the module docstring for the sources)."""

    world: str  # world name, e.g. "lunar_lander"; its family picks the models
    kind: str = "noisy"  # expert | laggy | noisy | imitation | zero
    source: str = "release"  # release | project | scripted | file
    model: str = ""  # source "file": the expert's file / folder, or a folder of BC models
    release_dir: str = "../shared/rsa_release"  # relative: from the cwd, then the repo
    bc_include: tuple[str, ...] = ()  # imitation: only these people's BC models
    bc_exclude: tuple[str, ...] = ()  # imitation: leave these out
    p_repeat: float = 0.8
    p_noise: float = 0.5
    p_switch: float = 0.001
    shared_draws: bool = False  # one coin per step for the batch (rsajax.pilots.surrogates)


def spec_from_config(config) -> PilotSpec:
    """The `PilotSpec` of a `TrainConfig` (its `pilot` section and world)."""
    pc = config.pilot
    return PilotSpec(
        world=config.env.name,
        kind=pc.kind,
        source=pc.source,
        model=pc.model,
        release_dir=pc.release_dir,
        bc_include=tuple(pc.bc_models),
        p_repeat=pc.p_repeat,
        p_noise=pc.p_noise,
        p_switch=pc.p_switch,
        shared_draws=pc.shared_draws,
    )


def world_family(world_name: str) -> str:
    """'lunar_reacher' -> 'lunar', 'drone_stabilizer' -> 'drone', 'affine' -> 'affine'."""
    family = world_name.split("_")[0]
    if family not in ("lunar", "drone", "affine"):
        raise PilotSourceError("world", f"no model layout for world {world_name!r}")
    return family


# ----------------------------------------------------------------------------- files


def resolve_release(release_dir: str | Path) -> Path:
    """The release folder: `release_dir` as given, or (relative) from the repository."""
    candidates = [Path(release_dir)]
    if not Path(release_dir).is_absolute():
        candidates.append(REPO_ROOT / release_dir)
    for c in candidates:
        if c.is_dir():
            return c
    raise PilotSourceError(
        "release_dir",
        f"{str(release_dir)!r} not found (tried {', '.join(map(str, candidates))}); "
        "the project and scripted pilots need no release",
    )


def model_file(path: str | Path, field: str = "model") -> Path:
    """A model file, or the newest `.pt`/`.npz` of a folder (or of its `ckpts/`)."""
    path = Path(path)
    if not path.exists():
        raise PilotSourceError(field, f"{path} does not exist")
    if path.is_file():
        return path
    for folder in (path / "ckpts", path):
        files = sorted(p for p in folder.glob("*") if p.suffix in (".pt", ".npz") and p.is_file())
        if files:
            return files[-1]
    raise PilotSourceError(field, f"{path} holds no .pt or .npz model file (nor does ckpts/)")


def _bc_folder(spec: PilotSpec) -> Path:
    if spec.source == "file":
        return Path(spec.model)
    if spec.source != "release":
        raise PilotSourceError("kind", "imitation needs source release or file (BC models)")
    family = world_family(spec.world)
    return resolve_release(spec.release_dir) / RELEASE_BC[family]


def select_bc_files(
    folder: str | Path, include: Sequence[str] = (), exclude: Sequence[str] = ()
) -> dict[str, Path]:
    """person -> file of every BC model in `folder` (`pilots.bc_model_files`: subfolders
    like bc0/ckpts/*.pt of the release, or model files directly), in the folder's order,
    filtered by the `include` / `exclude` names."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PilotSourceError("model", f"BC models: {folder} is not a folder")
    try:
        found = pilots.bc_model_files(folder)
    except FileNotFoundError as error:
        raise PilotSourceError("model", f"BC models: {error}") from error
    for field, chosen in (("bc_include", include), ("bc_exclude", exclude)):
        unknown = sorted(set(chosen or ()) - set(found))
        if unknown:
            raise PilotSourceError(
                field, f"{folder}: no BC model {', '.join(unknown)} (has {', '.join(found)})"
            )
    if include:
        found = {k: v for k, v in found.items() if k in set(include)}
    if exclude:
        found = {k: v for k, v in found.items() if k not in set(exclude)}
    if not found:
        raise PilotSourceError(
            "bc_exclude", f"BC models: include/exclude leave no model of {folder}"
        )
    return found


def bc_files(spec: PilotSpec) -> dict[str, Path]:
    """person -> file of the BC models an imitation spec flies (`select_bc_files`)."""
    return select_bc_files(_bc_folder(spec), spec.bc_include, spec.bc_exclude)


def _model_error(field: str, path: Path, error: Exception) -> PilotSourceError:
    message = str(error)
    if str(path) not in message:
        message = f"{path}: {message}"
    return PilotSourceError(field, message)


# ----------------------------------------------------------------------------- pilots


def _stateless_init(key, n_envs):
    return jnp.zeros((n_envs,), jnp.float32)


def zero_pilot(action_size: int) -> pilots.Pilot:
    """A pilot that never acts (action 0): the copilot alone flies (a test, ablation and
    do-nothing control)."""

    def act(params, state, obs, key):
        return jnp.zeros((obs.shape[0], action_size), jnp.float32), state

    return pilots.Pilot((), _stateless_init, act, "zero", action_size)


def affine_expert(world_params) -> pilots.Pilot:
    """The affine world's scripted controller (envs.affine.expert_action)."""

    def act(params, state, obs, key):
        return expert_action(obs, params).astype(jnp.float32), state

    return pilots.Pilot(world_params, _stateless_init, act, "affine_expert", ACTION_SIZE)


def scripted_lunar_expert() -> pilots.Pilot:
    """A hand-written lunar pilot that needs no model files (the `scripted` source).

    A cascade of proportional-derivative loops on the raw observation: the horizontal
    offset to the pad (obs[0] - obs[8]) and velocity set a desired tilt, the tilt error
    drives the side engine; the height sets a desired sink rate, the sink-rate error
    drives the main engine; with a leg on the ground it cuts the engines. Flown in
    gymnasium's LunarLanderContinuous-v3 (pad at x = 0) it landed 20 of 20 episodes
    (mean return 259); it is a stand-in expert for the laggy/noisy surrogates on a
    machine without the paper's release, not a replica of the paper's TD3 expert.
    """

    def act(params, state, obs, key):
        dx = obs[:, 0] - obs[:, 8]
        height, vx, vy = obs[:, 1], obs[:, 2], obs[:, 3]
        angle, spin = obs[:, 4], obs[:, 5]
        legs = jnp.maximum(obs[:, 6], obs[:, 7])
        # leaning left (angle > 0) pushes left: lean toward the pad, against the drift
        tilt_target = jnp.clip(0.3 * dx + 1.0 * vx, -0.4, 0.4)
        side = -jnp.clip(10.0 * (tilt_target - angle) - 10.0 * spin, -1.0, 1.0)
        sink_target = -jnp.clip(0.05 + 0.5 * height, 0.05, 0.5) + 0.8 * jnp.abs(dx)
        main = jnp.clip(10.0 * (sink_target - vy) - 0.5, -1.0, 1.0)
        touching = legs > 0.5
        main = jnp.where(touching, -1.0, main)
        side = jnp.where(touching, 0.0, side)
        return jnp.stack([main, side], axis=-1).astype(jnp.float32), state

    return pilots.Pilot((), _stateless_init, act, "scripted_lunar", 2)


def project_expert(family: str) -> pilots.Pilot:
    """This project's own expert of a world family (`source: project`): the Brax PPO
    expert shipped as models/experts/<world>.npz (docs/pilots.md), deterministic."""

    name = PROJECT_EXPERTS.get(family)
    path = REPO_ROOT / "models" / "experts" / str(name)
    if name is None or not path.is_file():
        raise PilotSourceError("source", f"no project expert for {family} worlds ({path})")
    try:
        return experts.load_expert(path, world=family)
    except experts.ExpertError as error:
        raise PilotSourceError("source", str(error)) from error


def _expert_from_file(path: Path, family: str, field: str) -> pilots.Pilot:
    """The expert in a model file: a project expert (rsajax.experts) or the paper's TD3
    lunar / PPO drone expert (a release .pt or its converted .npz)."""

    try:
        if experts.is_expert_file(path):  # this project's own (python -m rsajax.experts)
            return experts.load_expert(path, world=family)
        if family == "lunar":
            return pilots.release_lunar_expert(path)
        return pilots.release_drone_expert(path)
    except (CheckpointError, experts.ExpertError, OSError) as error:
        raise _model_error(field, path, error) from error


def _imitation(spec: PilotSpec) -> pilots.Pilot:

    family = world_family(spec.world)
    files = bc_files(spec)
    stack = []
    for path in files.values():
        try:
            stack.append(load_bc_pilot(path, world=family))
        except (CheckpointError, OSError) as error:
            raise _model_error("model", path, error) from error
    try:
        stacked = pilots.stack_params(stack)
        pilot = pilots.imitation(stacked, spec.p_switch, world=family, shared=spec.shared_draws)
    except ValueError as error:
        raise PilotSourceError("model", f"BC models of {_bc_folder(spec)}: {error}") from error
    return pilot._replace(source=str(_bc_folder(spec)))


def _base_expert(spec: PilotSpec, world_params) -> pilots.Pilot:
    """The expert a spec's surrogate perturbs (or flies, for the expert kind)."""
    family = world_family(spec.world)
    if family == "affine":
        if world_params is None:
            world_params = make(spec.world)[1]
        return affine_expert(world_params)
    if spec.source == "project":
        return project_expert(family)
    if spec.source == "scripted":
        if family != "lunar":
            raise PilotSourceError("source", f"no scripted {family} pilot exists")
        return scripted_lunar_expert()
    if spec.source == "file":
        path = model_file(spec.model, "model")
    elif spec.source == "release":
        path = model_file(resolve_release(spec.release_dir) / RELEASE_EXPERT[family], "release_dir")
    else:
        raise PilotSourceError("source", f"unknown source {spec.source!r}; one of {SOURCES}")
    return _expert_from_file(path, family, "model")._replace(source=str(path))


def build_pilot(spec: PilotSpec, world_params=None) -> pilots.Pilot:
    """The pilot `spec` names. `world_params` are the params the world is stepped with
    (the affine expert reads them; default the world's own).

    Raises PilotSourceError (field and file named) for an unknown kind or source, a
    missing or malformed model, or a kind the world has no models for."""
    if spec.kind not in KINDS:
        raise PilotSourceError(
            "kind", f"unknown pilot kind {spec.kind!r}; choose one of {', '.join(KINDS)}"
        )
    family = world_family(spec.world)
    if spec.kind == "zero":
        return zero_pilot(int(make(spec.world)[0].action_size))
    if spec.kind == "imitation":
        if family == "affine":
            raise PilotSourceError("kind", f"no imitation pilot for world {spec.world!r}")
        return _imitation(spec)
    base = _base_expert(spec, world_params)
    if spec.kind == "laggy":
        return pilots.laggy(base, p_repeat=spec.p_repeat, shared=spec.shared_draws)._replace(
            source=base.source
        )
    if spec.kind == "noisy":
        return pilots.noisy(base, p_noise=spec.p_noise, shared=spec.shared_draws)._replace(
            source=base.source
        )
    return base


# config keys of the spec's fields, for the trainer's ConfigError messages
_CONFIG_KEYS = {"bc_include": "pilot.bc_models", "bc_exclude": "pilot.bc_models",
                "world": "env.name"}  # fmt: skip


def pilot_from_config(config, world_params=None) -> pilots.Pilot:
    """The pilot of a `TrainConfig` (`spec_from_config`), its errors ConfigErrors naming
    the config key ("pilot.release_dir: ..."). `world_params`: as `build_pilot`."""

    try:
        return build_pilot(spec_from_config(config), world_params)
    except PilotSourceError as error:
        key = _CONFIG_KEYS.get(error.field, f"pilot.{error.field}")
        raise ConfigError(f"{key}: {error}") from error
