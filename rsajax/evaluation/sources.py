"""The model resolver: pilots and copilots for the evaluator (and play and the study) from
the paper's release (../shared/rsa_release by default), the project's model files or a
training run folder, checked against the world before anything is compiled.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rsajax import config as config_lib
from rsajax.envs import make
from rsajax.evaluation.rollout import Copilot, EvaluationError, SourcedPilot
from rsajax.io.model_files import ModelFileError, load_model
from rsajax.io.torch_pickle import CheckpointError
from rsajax.models import copilot as cp
from rsajax.models import diffusion, ida
from rsajax.pilots import factory as pilot_factory
from rsajax.training.run_folder import BEST_COPILOT_FILE, COPILOT_FILE

__all__ = ["load_pilot", "load_copilot_source"]


# ------------------------------------------------------------------------ model sources

DEFAULT_RELEASE = config_lib.REPO_ROOT.parent / "shared" / "rsa_release"
PILOT_KINDS = ("expert", "laggy", "noisy", "imitation", "zero")
# The release's folder of the copilots per world family (the pilots': rsajax.pilots.factory).
_RELEASE_COPILOT = {"lunar": "pretrained_lunar", "drone": "pretrained_drone"}


def world_family(world_name: str) -> str:
    """'lunar_reacher' -> 'lunar', 'drone_stabilizer' -> 'drone'."""
    family = world_name.split("_")[0]
    if family not in ("lunar", "drone", "affine"):
        raise EvaluationError(f"no model layout for world {world_name!r}")
    return family


def _model_file(path: Path, what: str) -> Path:
    """A model file, or the newest `.pt`/`.npz` of a folder (or of its `ckpts/`)."""

    try:
        return pilot_factory.model_file(path)
    except pilot_factory.PilotSourceError as error:
        raise EvaluationError(f"{what}: {error}") from error


def bc_model_files(
    folder: Path, include: Sequence[str] | None = None, exclude: Sequence[str] | None = None
) -> dict[str, Path]:
    """name -> file of every BC model in `folder` (subfolders like bc0/ckpts/*.pt of the
    release, or model files directly), filtered by `include` / `exclude` names."""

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
    (rsajax.pilots.factory, as training builds its pilots).

    expert / laggy / noisy: `model` is the expert's file (the release's TD3 lunar or PPO
    drone expert, a converted .npz, or a project expert), default the release's.
    imitation: `model` is a folder of BC models (default the release's), optionally a
    subset (include/exclude). Raises EvaluationError naming the file for
    missing/malformed models.
    """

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


def _named(pilot: Any, name: str, source: str) -> SourcedPilot:
    """Remember where a pilot came from, for error messages."""
    return SourcedPilot(pilot.params, pilot.init, pilot.act, name, source)


COPILOT_KINDS = ("copilot", diffusion.KIND, ida.KIND)


def load_copilot_source(
    source: str | Path | None,
    world_name: str,
    *,
    release_dir: str | Path = DEFAULT_RELEASE,
    gamma: float | None = None,
    n_goals: int | None = None,
) -> Copilot | None:
    """A copilot from 'none', 'release' (the paper's imitation copilot of this world's
    family), a released `.pt`, a project model file (.npz) or a training run folder (its
    newest exported copilot or checkpoint).

    A model file's header names its kind: "copilot" (the residual copilot),
    "diffusion_copilot" (rsajax.models.diffusion) or "ida_copilot" (rsajax.models.ida).
    `gamma` replaces a diffusion or IDA copilot's forward-diffusion ratio and `n_goals` an
    IDA copilot's candidate goals (evenly over the pads); for a residual copilot either is
    an error. Refuses, naming the file, a copilot trained for another world (observation
    or action size mismatch) before anything is compiled.
    """
    if source is None or str(source) == "none":
        return None

    family = world_family(world_name)
    if str(source) == "release":
        if family not in _RELEASE_COPILOT:
            raise EvaluationError(f"no released copilot for world {world_name!r}")
        source = Path(release_dir) / _RELEASE_COPILOT[family]
    path = Path(source)
    if path.is_dir() and not (path / "ckpts").is_dir() and _looks_like_run(path):
        return _copilot_from_run(path, world_name)
    path = _model_file(path, "copilot")
    kind = _copilot_kind(path)
    if kind != "copilot":
        return _sampling_copilot(path, kind, world_name, gamma, n_goals)
    if gamma is not None or n_goals is not None:
        raise EvaluationError(
            f"{path}: a residual copilot has no gamma or candidate goals "
            "(--copilot-gamma / --ida-goals are for diffusion and IDA copilots)"
        )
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


def _copilot_kind(path: Path) -> str:
    """The kind a copilot file holds: "copilot" for released .pt files, else its header's."""
    if path.suffix != ".npz":
        return "copilot"
    try:
        header, _ = load_model(path)
    except ModelFileError as error:
        raise EvaluationError(str(error)) from error
    kind = header.get("kind")
    if kind not in COPILOT_KINDS:
        raise EvaluationError(
            f"{path}: holds a {kind!r} model, not a copilot (kinds: {', '.join(COPILOT_KINDS)})"
        )
    return kind


def _sampling_copilot(
    path: Path, kind: str, world_name: str, gamma: float | None, n_goals: int | None
) -> Copilot:
    """A diffusion or IDA copilot file as the evaluator drives it."""
    family = world_family(world_name)
    try:
        header, trees = load_model(path, kind)
        model = (diffusion.from_trees if kind == diffusion.KIND else ida.from_trees)(
            header, trees, str(path)
        )
        inner = model if kind == diffusion.KIND else model.diffusion
        if gamma is not None:
            diffusion.forward_steps(gamma, inner.n_steps)  # raises outside [0, 1]
            inner = inner.replace(gamma=float(gamma))
        if kind == ida.KIND:
            goals = model.goals
            if n_goals is not None:
                goals = jnp.asarray(ida.candidate_goals(n_goals))
            model = model.replace(diffusion=inner, goals=goals)
        elif n_goals is not None:
            raise EvaluationError(f"{path}: --ida-goals is for IDA copilots; this is diffusion")
        else:
            model = inner
    except (ModelFileError, ValueError) as error:
        if isinstance(error, EvaluationError):
            raise
        raise _load_error(path, error) from error
    if inner.family != family:
        raise EvaluationError(
            f"{path}: a {inner.family} copilot cannot fly {world_name} (a {family} world)"
        )
    world, _ = make(world_name)
    if int(world.action_size) != inner.action_size:
        raise EvaluationError(
            f"{path}: copilot action size {inner.action_size}, {world_name} has "
            f"{int(world.action_size)}: trained for another world?"
        )
    if kind == diffusion.KIND:
        name = f"{path.stem} (diffusion, gamma {inner.gamma:g})"
        act = diffusion.diffusion_act
    else:
        name = f"{path.stem} (IDA, gamma {inner.gamma:g}, {int(model.goals.shape[0])} goals)"
        act = ida.ida_act
    return Copilot(params=model, act=act, name=name, source=str(path))


def _looks_like_run(path: Path) -> bool:
    return any((path / name).exists() for name in ("config.yaml", "config.json", "checkpoints"))


def _copilot_from_run(run: Path, world_name: str) -> Copilot:
    """The copilot of a training run folder (see rsajax.train for the layout): its final
    copilot (RUN/copilot.npz) when the run finished, else the newest other exported
    model file. copilot_best.npz is never picked for the folder: pass it by path."""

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


def pilot_key(seed: int, pilot_kind: str) -> jax.Array:
    """The evaluation key of a pilot kind: every copilot flown with that pilot (matrix rows,
    single runs with the same --seed) meets the same terrains and initial pushes."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), PILOT_KINDS.index(pilot_kind))
