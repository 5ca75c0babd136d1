"""Training configuration: one frozen, typed dataclass tree with the paper's values.

`TrainConfig` is everything `python -m rsajax.train` needs. Defaults are the paper's
Lunar Lander settings (spec-training.md); the drone's differences are set by the
presets in `configs/`. Loading goes YAML preset -> `--set key.sub=value` overrides ->
`validate`, and every problem (unknown key, wrong type, out-of-range value, a
minibatch that does not divide the rollout) raises `ConfigError` naming the key, before
anything is compiled.

The config is plain Python data (strings, numbers, tuples), hashable, so `make_train`
may close over it; `to_dict` / `from_dict` round-trip it through YAML or JSON.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from rsajax.envs import names as world_names  # light: the registry imports no world
from rsajax.io.atomic import write_atomically

# the checkout this package runs from: configs/, models/ and ../shared/ (the paper's release)
REPO_ROOT = Path(__file__).resolve().parents[1]

__all__ = [
    "ConfigError",
    "EnvConfig",
    "PilotConfig",
    "CopilotConfig",
    "PPOConfig",
    "LagrangeConfig",
    "LogConfig",
    "TrainConfig",
    "from_dict",
    "to_dict",
    "load",
    "apply_overrides",
    "validate",
    "save",
    "derived",
    "accelerator_overrides",
    "check_device_split",
    "SweepConfig",
    "SweepVariant",
    "SWEEPABLE_KEYS",
    "load_sweep",
]


class ConfigError(ValueError):
    """A configuration problem; the message names the offending key."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The world the copilot is trained in."""

    name: str = "lunar_lander_general"
    """Registered world name (`rsajax.envs.names()`); the goal-agnostic variant, R_general."""
    n_envs: int = 32
    """Parallel environments per rollout (paper: 32 lunar, 64 drone)."""
    stagger_start: bool = False
    """Start each env's first episode a uniformly drawn number of steps into its time
    limit (0 to limit-1), so the envs' episodes are out of phase. Envs that all start
    together end and restart together; with short rollouts (e.g. 16384 envs x 32 steps
    on a GPU) every update then sees one phase of the episode only. The paper's
    rollouts (1024 steps) span whole episodes and need no stagger."""
    fuel_term: bool = True
    """Add the lunar fuel term min(0, 0.3*(m_applied-m_pilot) + 0.03*(s_applied-s_pilot))
    to the copilot's reward (lunar worlds only)."""
    solver_unroll: int = 1
    """Lunar worlds: Box2D solver passes per rolled loop trip, for the velocity sweeps
    (`LunarParams.sweep_unroll`) and for the early-exit position loop
    (`LunarParams.position_unroll`, whose exit is then tested every k passes; passes
    after it change nothing). The same arithmetic for any value (states agree to
    float32 rounding); a pure speed setting. On a GPU the lander's step is bound by the
    latency of its 240 sequential sweeps, and k passes per trip cut its loop trips
    k-fold at the price of a longer compile (docs/performance.md); on a CPU leave it 1
    (there the position loop's grouped passes would be computed for nothing)."""
    closed_form_sweeps: bool = False
    """Lunar worlds: compute the velocity sweeps in closed form (powers of the sweep's
    affine map) wherever no clamp changes branch, and sequentially elsewhere
    (`LunarParams.closed_form_sweeps`). A speed setting that is not exact: float32
    rounding of the powers moves trajectories off Box2D's (docs/lunar.md), so it is off
    by default and the paper's presets leave it off."""
    solver_kernel: str = "auto"
    """Lunar worlds: where the Box2D solver's loops run (`LunarParams.solver_kernel`):
    "auto" runs the velocity sweeps and the position passes as one Pallas kernel each on
    a GPU and as XLA loops elsewhere; "xla" forces the XLA loops, "pallas" the kernels
    (GPU only), "interpret" the kernels through Pallas's interpreter (slow; for checking
    them on a CPU). The same arithmetic (states agree to float32 rounding); a pure speed
    setting (docs/performance.md)."""
    reset_pool: int = 0
    """Fresh env states made ahead, per rollout (0: off). With P > 0 each rollout first
    resets P envs at once on fresh keys, and an env that finishes during the rollout
    takes the next unused one (each is used once; if the pool runs out, the step resets
    the rest itself). The fresh states have the same distribution as without a pool,
    but they are drawn from other keys, so a run is not bit-identical to one without.
    A pure speed setting: the lander's reset costs a physics step, which without a pool
    the batch pays in every step where any env finished (nearly every step with
    hundreds of envs); with a pool it pays once per rollout. Size it at about the
    episodes a rollout ends (n_envs * rollout_steps / mean episode length)."""


@dataclasses.dataclass(frozen=True)
class PilotConfig:
    """The surrogate pilot the copilot is trained with (see rsajax/pilots/surrogates.py)."""

    kind: str = "noisy"
    """Surrogate: "expert", "laggy", "noisy", "imitation", or "zero" (always acts 0)."""
    source: str = "release"
    """Where the expert / BC models come from: "release" (the paper's .pt files under
    `release_dir`), "project" (this project's own expert, trained with Brax's PPO and
    shipped in models/experts/: lunar_lander.npz, drone_reacher.npz), "scripted" (a
    hand-written controller, lunar only) or "file" (the model named by `model`).
    "project" and "scripted" need no files beside the repository. The pilots are built
    by rsajax.pilots.factory, as `python -m rsajax.evaluate` builds them."""
    model: str = ""
    """Source "file" only: the expert's model file or folder (a release .pt, a converted
    .npz or a project expert .npz from `python -m rsajax.experts`; a folder: its newest
    model, or its ckpts/'s), or for the imitation kind a folder of BC models (release
    layout bc*/ckpts/*.pt, or *.npz files); what `rsajax.evaluate --pilot-model` takes."""
    release_dir: str = "../shared/rsa_release"
    """Folder of the paper's release; relative paths are tried from the working
    directory, then from the repository root."""
    p_repeat: float = 0.8
    """Laggy pilot: probability of repeating the previous action."""
    p_noise: float = 0.5
    """Noisy pilot: probability of a uniform random action instead of the expert's."""
    p_switch: float = 0.001
    """Imitation pilot: per-step probability of switching to another BC model."""
    bc_models: tuple[str, ...] = ()
    """Imitation pilot: the BC models (person names as in the release, e.g. "bc0") the
    surrogate is built from; empty: all of them. Training on some people and scoring
    on the others (`rsajax.evaluate --pilot-models-include`) tests unseen pilots."""
    shared_draws: bool = False
    """Draw the surrogate's randomness once per step for the whole batch of envs, as the
    original code did: the noisy pilot's coin (every env random, or none), the laggy
    pilot's repeat coin, the imitation pilot's switch and model (one model flies every
    env). With it the laggy pilot's held action and the imitation pilot's model also
    carry over an episode's end, as in the original. false (default): independent draws
    per env, re-initialised at every reset; per env both give the same marginal process,
    but shared draws correlate the envs of one batch."""


@dataclasses.dataclass(frozen=True)
class CopilotConfig:
    """What the copilot sees."""

    sees_goal: bool = False
    """Feed the copilot's policy and value nets the goal entries of the observation (lunar:
    index 8, the pad's x; drone: the target vector). The paper calls its copilot
    goal-agnostic, but the original lunar training fed it the whole observation, goal
    included (spec-training.md); true reproduces that. false (default): the goal entries
    are held at the normalisation mean, and the exported copilot has no inputs for them."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Residual PPO settings (spec-training.md, lunar values; drone in the presets)."""

    rollout_steps: int = 1024
    """Steps per env per rollout (the batch is n_envs * rollout_steps)."""
    minibatch_size: int = 256
    """Transitions per gradient step (paper: 256 lunar, 512 drone); must divide the batch."""
    epochs: int = 4
    """Passes over each rollout."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """PPO ratio clip; the value loss is clipped by the same amount (see clip_value_loss)."""
    time_limit: str = "bootstrap"
    """What the value targets do at a time-limit end. "bootstrap" (default): the episode was
    cut, not finished, so the target adds gamma * V(final observation, the pilot's action
    there). "terminal": nothing follows it, as after a crash (the original code's
    behaviour: its rollout masked the bootstrap after any end, time limits included)."""
    loss_form: str = "scaled"
    """How the value and entropy terms enter the copilot's loss. "scaled" (default): inside
    the multiplier's factor, (penalty + lambda (L_surr + vf L_value - ent H)) / (1 +
    lambda). "separate" (the original code): (penalty + lambda L_surr) / (1 + lambda) +
    vf L_value - ent H. The value net is a separate MLP, so for it the two differ by the
    factor lambda / (1 + lambda) (and through the shared gradient-norm clip); the entropy
    bonus's weight against the residual penalty differs by the same factor."""
    clip_value_loss: bool = True
    """Clip the value loss by `clip` around the rollout's values (paper: yes). The clip
    lets a value move by at most `clip` per rollout: the paper's 3052 rollouts absorb
    that, a wide GPU run of 100-200 big rollouts may not (returns are ~100 in size), so
    the GPU runs of docs/training.md turn it off."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient (where it enters: `loss_form`)."""
    vf_coef: float = 0.5
    """Value-loss coefficient (where it enters: `loss_form`)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip of the copilot's (policy + value) gradient."""
    lr: float = 1e-3
    """Adam learning rate of the copilot."""
    adam_eps: float = 1e-5
    """Adam epsilon (copilot and lambda)."""
    lr_decay_factor: float = 0.316
    """Both learning rates are multiplied by this every `lr_decay_every` env steps."""
    lr_decay_every: int = 20_000_000
    """Env steps between learning-rate decays."""
    warmup_steps: int = 100_000
    """First env steps with the residual fixed at 0 (mean, no sampling); only the value
    trains (paper: 100K lunar, 500K drone)."""
    huber_delta: float = 1.0
    """Huber (smooth L1) threshold of the residual penalty (torch's default 1)."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the copilot's policy and value MLPs."""
    normalize_advantages: bool = True
    """Normalise advantages over the whole rollout (paper: yes)."""


@dataclasses.dataclass(frozen=True)
class LagrangeConfig:
    """The Lagrange multiplier that trades the residual penalty against the constraint."""

    method: str = "lagrangian"
    """"lagrangian" (softplus parameter trained by Adam, the paper), "pid" (Stooke et
    al. 2020 PID Lagrangian) or "fixed" (lambda stays at `init`)."""
    init: float = 20.0
    """Initial lambda (the original configs: lunar imitation 20, lunar laggy and noisy 10,
    drone 10); the parameter is stored as this value itself when >= 10, else as its
    inverse softplus."""
    lr: float = 1e-3
    """Adam learning rate of the lambda parameter (paper: 3e-3 BC pilots, 1e-3 laggy/noisy)."""
    threshold: float = -50.0
    """Constraint d on the per-episode return of the copilot's reward (paper: -155 BC,
    -40 laggy, -50 noisy; drone -0.875)."""
    start_step: int = 2_000_000
    """Lambda is frozen until this many env steps (paper: 2M lunar, 5M drone)."""
    pid_kp: float = 1.0
    """PID method: proportional gain on the per-step constraint violation."""
    pid_ki: float = 0.1
    """PID method: integral gain (the integral starts at init / pid_ki)."""
    pid_kd: float = 0.0
    """PID method: derivative gain (on increases of the violation only)."""


@dataclasses.dataclass(frozen=True)
class LogConfig:
    """What the driver does between jitted chunks."""

    updates_per_chunk: int = 4
    """PPO updates (rollout + optimisation) per jitted chunk; the driver logs after each."""
    checkpoint_every_chunks: int = 5
    """Save a checkpoint every this many chunks (and at the end, on SIGINT)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk (oldest are deleted)."""
    tensorboard: bool = True
    """Write TensorBoard event files into the run folder."""
    progress: bool = True
    """Print a progress line after every chunk."""
    best_feasible: bool = True
    """Also keep RUN/copilot_best.npz (and best_feasible.json): the copilot after the
    chunk whose ended episodes met the constraint (their mean return of the copilot's
    reward >= lagrange.threshold) with the lowest mean residual norm so far, warm-up
    chunks excluded. The paper's objective (least residual subject to J >= d) picks
    among the iterates seen, as a guard against a run that meets the constraint and
    later drifts from it."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs."""

    seed: int = 0
    """Seed of the run's key (the key then lives in the train state)."""
    total_steps: int = 100_000_000
    """Env steps to train for (rounded up to whole updates)."""
    n_devices: int = 1
    """Devices the envs are split over (data parallel: params replicated, gradients
    all-reduced); 0 = all of `jax.devices()`. env.n_envs and ppo.minibatch_size must
    divide evenly by it."""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    """The training world."""
    pilot: PilotConfig = dataclasses.field(default_factory=PilotConfig)
    """The surrogate pilot."""
    copilot: CopilotConfig = dataclasses.field(default_factory=CopilotConfig)
    """The copilot's inputs."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO settings."""
    lagrange: LagrangeConfig = dataclasses.field(default_factory=LagrangeConfig)
    """Lagrange multiplier settings."""
    log: LogConfig = dataclasses.field(default_factory=LogConfig)
    """Driver settings (logging, checkpoints)."""
    on_accelerator: tuple[str, ...] = ()
    """KEY=VALUE overrides that `python -m rsajax.train` applies when it finds an
    accelerator (JAX's default backend is not the CPU), before the command line's
    `--set`: a preset can keep the paper's shape on a CPU and name a GPU-sized collection
    here. The config saved with the run is the one that ran (these applied). A run
    started on an accelerator therefore resumes only on one (and a CPU run on a CPU):
    the checkpoint's config would differ. `--cpu-settings` ignores them."""


# Keys in which the members of one sweep may differ: the trainer reads them from the
# train state (rsajax.training.spec.Hyper) or the pilot union (any pilot.* key: each distinct
# pilot section is a member of the union), so one compile serves all members.
SWEEPABLE_KEYS = (
    "seed",
    "pilot.kind",
    "pilot.source",
    "pilot.release_dir",
    "pilot.model",
    "pilot.p_repeat",
    "pilot.p_noise",
    "pilot.p_switch",
    "pilot.bc_models",
    "pilot.shared_draws",
    "copilot.sees_goal",
    "lagrange.threshold",
    "lagrange.lr",
    "lagrange.init",
    "ppo.lr",
    "ppo.ent_coef",
    "ppo.gamma",
    "ppo.time_limit",
    "ppo.loss_form",
)


@dataclasses.dataclass(frozen=True)
class SweepVariant:
    """One arm of a sweep: a preset with overrides of its own, under a name of its own."""

    preset: str = ""
    """The preset (YAML file; a relative path is read from the sweep file's folder)."""
    name: str = ""
    """The arm's name; its runs are <name>_s<seed>. Empty: the preset's file stem."""
    set: tuple[str, ...] = ()
    """KEY=VALUE overrides of this arm, applied after the sweep's own `set`."""
    seeds: tuple[int, ...] = ()
    """This arm's seeds; empty: the sweep's `seeds`."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Several copilots trained in one vmapped, jitted call (`python -m rsajax.sweep`)."""

    members: tuple[str, ...] = ()
    """Presets of the copilots to train (YAML files; a relative path is read from the
    sweep file's folder). They may differ only in SWEEPABLE_KEYS; everything else (world,
    sizes, schedules, total_steps) must be equal, since it shapes the one computation."""
    seeds: tuple[int, ...] = (0,)
    """Seeds: every member is trained once per seed; the presets' own seeds are replaced."""
    set: tuple[str, ...] = ()
    """KEY=VALUE overrides applied to every member, as `--set` of rsajax.train."""
    variants: tuple[SweepVariant, ...] = ()
    """Further arms, each a preset with its own overrides and name (an ablation grid);
    their runs follow the members' runs. The same agreement rule applies to them."""


# ----------------------------------------------------------------------------- dict I/O


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")


def _convert(value: Any, annotation: Any, key: str) -> Any:
    """Check `value` against a field annotation; return it in the field's Python type."""
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _from_dict(annotation, value, key + ".")
    origin = typing.get_origin(annotation)
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        return tuple(_convert(v, item_type, f"{key}[{i}]") for i, v in enumerate(value))
    if annotation in (int, float) and isinstance(value, str) and _NUMBER.match(value.strip()):
        value = float(value)  # PyYAML (YAML 1.1) reads 1e-3 (no dot) as a string
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer() and abs(value) < 2**53:
                return int(value)  # 1e6 in YAML reads as a float; accept whole numbers
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {annotation}")  # pragma: no cover


def _from_dict(cls, data: dict, prefix: str = ""):
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(
                f"{prefix}{k}: unknown key; {cls.__name__} has {', '.join(sorted(names))}"
            )
    kwargs = {k: _convert(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


def from_dict(data: dict) -> TrainConfig:
    """Build a validated `TrainConfig` from nested plain data (missing keys: defaults)."""
    if not isinstance(data, dict):
        raise ConfigError(f"config: expected a mapping at the top level, got {type(data).__name__}")
    config = _from_dict(TrainConfig, data)
    validate(config)
    return config


def to_dict(config) -> dict:
    """Nested plain data (tuples as lists) that `from_dict` reads back to an equal config."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    return plain(config)


def _parse_scalar(text: str) -> Any:
    """`--set` values are YAML scalars: 1e-3, 32, true, "noisy", [64, 64]."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return text if value is None else value


def apply_overrides(data: dict, overrides: list[str], root: type | None = None) -> dict:
    """Apply `key.sub=value` strings to nested plain data (a new dict is returned); keys are
    checked against the dataclass `root` (default TrainConfig)."""
    data = json.loads(json.dumps(data))  # deep copy of plain data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key.sub=value")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        node = data
        cls = TrainConfig if root is None else root
        for depth, part in enumerate(parts):
            names = {f.name: f for f in dataclasses.fields(cls)}
            if part not in names:
                where = ".".join(parts[:depth]) or "the top level"
                raise ConfigError(
                    f"{key}: unknown key {part!r} in {where}; known: {', '.join(sorted(names))}"
                )
            sub_type = _field_types(cls)[part]
            if depth < len(parts) - 1:
                if not dataclasses.is_dataclass(sub_type):
                    raise ConfigError(f"{key}: {'.'.join(parts[: depth + 1])} is not a section")
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"{key}: {'.'.join(parts[: depth + 1])} is not a mapping")
                cls = sub_type
            else:
                if dataclasses.is_dataclass(sub_type):
                    raise ConfigError(f"{key}: is a section; set one of its keys")
                node[part] = _parse_scalar(text)
    return data


def load(
    path: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    accelerator: bool = False,
) -> TrainConfig:
    """Read a YAML preset (or the defaults when `path` is None), apply overrides, validate.

    With `accelerator` the preset's `on_accelerator` overrides are applied first (see
    TrainConfig.on_accelerator); `overrides` always come last."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path}: not found")
        data = read_yaml_mapping(path, "config file")
    if accelerator:
        # the preset's, or one given on the command line (applied after the preset's)
        given = _from_dict(TrainConfig, apply_overrides(data, list(overrides)))
        try:
            data = apply_overrides(data, list(given.on_accelerator))
        except ConfigError as err:
            raise ConfigError(f"on_accelerator: {err}") from err
    data = apply_overrides(data, list(overrides))
    return from_dict(data)


def accelerator_overrides(config: TrainConfig) -> tuple[str, ...]:
    """The `on_accelerator` entries of a config (what `load(..., accelerator=True)` adds)."""
    return tuple(config.on_accelerator)


def read_yaml_mapping(
    path: str | Path, what: str, error: type[Exception] = ConfigError
) -> dict[str, Any]:
    """The top-level mapping of the YAML file `path` (an empty file is {}); raises `error`
    naming `what` and the file when it is not YAML or not a mapping."""
    path = Path(path)
    try:
        loaded = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise error(f"{what} {path}: not valid YAML ({err})") from None
    if not isinstance(loaded, dict):
        raise error(f"{what} {path}: expected a mapping at the top level")
    return loaded


def save(config: TrainConfig, path: str | Path) -> None:
    """Write the resolved config as YAML (`.yaml`/`.yml`) or JSON (anything else)."""
    path = Path(path)
    data = to_dict(config)
    if path.suffix in (".yaml", ".yml"):
        text = yaml.safe_dump(data, sort_keys=False)
    else:
        text = json.dumps(data, indent=2) + "\n"
    write_atomically(path, text)


# ----------------------------------------------------------------------------- validation

PILOT_KINDS = ("expert", "laggy", "noisy", "imitation", "zero")
PILOT_SOURCES = ("release", "project", "scripted", "file")
LAGRANGE_METHODS = ("lagrangian", "pid", "fixed")
TIME_LIMITS = ("bootstrap", "terminal")
LOSS_FORMS = ("scaled", "separate")
MAX_STEPS = 2**31 - 1


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {message}")


def _finite(x: float) -> bool:
    return math.isfinite(x)


def validate(config: TrainConfig) -> None:
    """Raise `ConfigError` naming the first bad key; pure checks, no files touched.

    The `on_accelerator` entries are checked too (each must be a KEY=VALUE of a known key
    with a value of its type), so a misspelt entry is found on a CPU; the checks between
    keys run on the config they make where they apply (a CPU run that changes the world
    with --set is not refused for its GPU settings)."""
    c = config
    if c.on_accelerator:
        for i, item in enumerate(c.on_accelerator):
            key = item.split("=", 1)[0].strip()
            _require(
                not key.startswith("on_accelerator"),
                f"on_accelerator[{i}]",
                "cannot set on_accelerator itself",
            )
        try:
            _from_dict(TrainConfig, apply_overrides(to_dict(c), list(c.on_accelerator)))
        except ConfigError as err:
            raise ConfigError(f"on_accelerator: {err}") from err
    _require(0 <= c.seed < 2**63, "seed", f"must be in [0, 2**63), got {c.seed}")
    _require(c.total_steps > 0, "total_steps", f"must be > 0, got {c.total_steps}")
    # env steps are counted in int32 inside the jitted trainer: larger step counts would
    # wrap around (total_steps) or fail deep inside JAX (the schedule thresholds)
    for key, v in (
        ("total_steps", c.total_steps),
        ("ppo.warmup_steps", c.ppo.warmup_steps),
        ("ppo.lr_decay_every", c.ppo.lr_decay_every),
        ("lagrange.start_step", c.lagrange.start_step),
    ):
        _require(v <= MAX_STEPS, key, f"must be <= {MAX_STEPS:,d} (int32 step counter), got {v}")

    _require(c.n_devices >= 0, "n_devices", f"must be >= 0 (0 = all devices), got {c.n_devices}")
    if c.n_devices > 0:  # 0 is resolved (and checked) where the devices are known
        check_device_split(c, c.n_devices)

    e = c.env

    _require(
        e.name in world_names(), "env.name", f"unknown world {e.name!r}; known: {world_names()}"
    )
    _require(e.n_envs >= 1, "env.n_envs", f"must be >= 1, got {e.n_envs}")
    _require(
        not e.fuel_term or e.name.startswith("lunar"),
        "env.fuel_term",
        f"the fuel term needs a lunar world's engine powers; {e.name!r} has none (set false)",
    )
    _require(e.solver_unroll >= 1, "env.solver_unroll", f"must be >= 1, got {e.solver_unroll}")
    from rsajax.envs.lunar_kernel import MODES as SOLVER_KERNELS

    _require(
        e.solver_kernel in SOLVER_KERNELS,
        "env.solver_kernel",
        f"must be one of {', '.join(SOLVER_KERNELS)}; got {e.solver_kernel!r}",
    )
    _require(
        e.solver_kernel == "auto" or e.name.startswith("lunar"),
        "env.solver_kernel",
        f"only the lunar worlds have a Box2D solver to run as kernels; {e.name!r} has none",
    )
    _require(e.reset_pool >= 0, "env.reset_pool", f"must be >= 0 (0: off), got {e.reset_pool}")
    _require(
        e.solver_unroll == 1 or e.name.startswith("lunar"),
        "env.solver_unroll",
        f"only the lunar worlds have a Box2D solver to unroll; {e.name!r} has none (set 1)",
    )
    _require(
        not e.closed_form_sweeps or e.name.startswith("lunar"),
        "env.closed_form_sweeps",
        f"only the lunar worlds have Box2D velocity sweeps; {e.name!r} has none (set false)",
    )

    p = c.pilot
    _require(p.kind in PILOT_KINDS, "pilot.kind", f"must be one of {PILOT_KINDS}, got {p.kind!r}")
    _require(
        p.source in PILOT_SOURCES,
        "pilot.source",
        f"must be one of {PILOT_SOURCES}, got {p.source!r}",
    )
    _require(
        (p.source == "file") == bool(p.model),
        "pilot.model",
        "names the model of pilot.source file (and only of it); "
        f"got source {p.source!r}, model {p.model!r}",
    )
    _require(
        not p.shared_draws or p.kind in ("laggy", "noisy", "imitation"),
        "pilot.shared_draws",
        f"only the laggy, noisy and imitation surrogates draw anything; {p.kind!r} has no "
        "draws to share (set false)",
    )
    for name in ("p_repeat", "p_noise", "p_switch"):
        v = getattr(p, name)
        _require(0.0 <= v <= 1.0, f"pilot.{name}", f"must be a probability in [0, 1], got {v}")

    o = c.ppo
    _require(o.rollout_steps >= 1, "ppo.rollout_steps", f"must be >= 1, got {o.rollout_steps}")
    _require(o.minibatch_size >= 1, "ppo.minibatch_size", f"must be >= 1, got {o.minibatch_size}")
    batch = e.n_envs * o.rollout_steps
    _require(
        batch % o.minibatch_size == 0,
        "ppo.minibatch_size",
        f"{o.minibatch_size} does not divide the batch env.n_envs * ppo.rollout_steps = "
        f"{e.n_envs} * {o.rollout_steps} = {batch}",
    )
    _require(o.epochs >= 1, "ppo.epochs", f"must be >= 1, got {o.epochs}")
    for name in ("gamma", "gae_lambda"):
        v = getattr(o, name)
        _require(0.0 <= v <= 1.0, f"ppo.{name}", f"must be in [0, 1], got {v}")
    _require(
        o.time_limit in TIME_LIMITS,
        "ppo.time_limit",
        f"must be one of {TIME_LIMITS}, got {o.time_limit!r}",
    )
    _require(
        o.loss_form in LOSS_FORMS,
        "ppo.loss_form",
        f"must be one of {LOSS_FORMS}, got {o.loss_form!r}",
    )
    _require(0.0 < o.clip < 1.0 or o.clip == 0.0, "ppo.clip", f"must be in [0, 1), got {o.clip}")
    for name in ("ent_coef", "vf_coef", "huber_delta"):
        v = getattr(o, name)
        _require(_finite(v) and v >= 0.0, f"ppo.{name}", f"must be >= 0, got {v}")
    _require(_finite(o.huber_delta) and o.huber_delta > 0, "ppo.huber_delta", "must be > 0")
    _require(
        _finite(o.max_grad_norm) and o.max_grad_norm > 0,
        "ppo.max_grad_norm",
        f"must be > 0, got {o.max_grad_norm}",
    )
    _require(_finite(o.lr) and o.lr > 0, "ppo.lr", f"must be > 0, got {o.lr}")
    _require(
        _finite(o.adam_eps) and o.adam_eps > 0, "ppo.adam_eps", f"must be > 0, got {o.adam_eps}"
    )
    _require(
        0.0 < o.lr_decay_factor <= 1.0,
        "ppo.lr_decay_factor",
        f"must be in (0, 1], got {o.lr_decay_factor}",
    )
    _require(o.lr_decay_every >= 1, "ppo.lr_decay_every", f"must be >= 1, got {o.lr_decay_every}")
    _require(o.warmup_steps >= 0, "ppo.warmup_steps", f"must be >= 0, got {o.warmup_steps}")
    _require(
        len(o.hidden) == 2,
        "ppo.hidden",
        f"the copilot's policy and value MLPs have two hidden layers (the released layout); "
        f"got {len(o.hidden)} widths {list(o.hidden)}",
    )
    for i, h in enumerate(o.hidden):
        _require(h >= 1, f"ppo.hidden[{i}]", f"must be >= 1, got {h}")

    g = c.lagrange
    _require(
        g.method in LAGRANGE_METHODS,
        "lagrange.method",
        f"must be one of {LAGRANGE_METHODS}, got {g.method!r}",
    )
    _require(_finite(g.init) and g.init > 0, "lagrange.init", f"must be > 0, got {g.init}")
    _require(_finite(g.lr) and g.lr > 0, "lagrange.lr", f"must be > 0, got {g.lr}")
    _require(_finite(g.threshold), "lagrange.threshold", f"must be finite, got {g.threshold}")
    _require(g.start_step >= 0, "lagrange.start_step", f"must be >= 0, got {g.start_step}")
    for name in ("pid_kp", "pid_ki", "pid_kd"):
        v = getattr(g, name)
        _require(_finite(v) and v >= 0, f"lagrange.{name}", f"must be >= 0, got {v}")
    _require(g.method != "pid" or g.pid_ki > 0, "lagrange.pid_ki", "must be > 0 for the pid method")

    _require(
        derived(c).total_steps <= MAX_STEPS,
        "total_steps",
        f"rounded up to whole updates of {batch} steps it exceeds {MAX_STEPS:,d} (int32)",
    )

    lg = c.log
    _require(
        lg.updates_per_chunk >= 1,
        "log.updates_per_chunk",
        f"must be >= 1, got {lg.updates_per_chunk}",
    )
    _require(
        lg.checkpoint_every_chunks >= 1,
        "log.checkpoint_every_chunks",
        f"must be >= 1, got {lg.checkpoint_every_chunks}",
    )
    _require(
        lg.keep_checkpoints >= 1, "log.keep_checkpoints", f"must be >= 1, got {lg.keep_checkpoints}"
    )


def check_device_split(config: TrainConfig, n_devices: int) -> None:
    """Raise `ConfigError` unless the envs and every minibatch split evenly over
    `n_devices` devices (each device steps n_envs / n envs and computes its share of
    each minibatch's gradient)."""
    for key, size in (
        ("env.n_envs", config.env.n_envs),
        ("ppo.minibatch_size", config.ppo.minibatch_size),
    ):
        _require(
            size % n_devices == 0,
            key,
            f"{size} does not split evenly over n_devices = {n_devices} devices",
        )


def derived(config: TrainConfig) -> types.SimpleNamespace:
    """Quantities that follow from the config: batch size, updates, minibatches."""
    batch = config.env.n_envs * config.ppo.rollout_steps
    n_updates = -(-config.total_steps // batch)
    return types.SimpleNamespace(
        batch_size=batch,
        n_updates=n_updates,
        n_minibatches=batch // config.ppo.minibatch_size,
        total_steps=n_updates * batch,
    )


def _flat(data: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def load_sweep(
    path: str | Path, overrides: list[str] | tuple[str, ...] = ()
) -> tuple[SweepConfig, list[tuple[str, TrainConfig]]]:
    """Read a sweep file; return it and its runs as (name, config): members x seeds in that
    order, then each variant x its seeds; name = the member preset's file stem (or the
    variant's name) + "_s" + seed. `overrides` are applied to every run after the sweep's
    own `set` and the variant's. Refuses (ConfigError, naming the key and
    the members) members that differ outside SWEEPABLE_KEYS, and n_devices other than 1
    (a sweep's members share one device; split the sweep over processes instead)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep file {path}: not found")
    sweep = _from_dict(SweepConfig, read_yaml_mapping(path, "sweep file"))
    if not sweep.members and not sweep.variants:
        raise ConfigError(f"sweep file {path}: members: needs at least one preset (or variants)")
    if not sweep.seeds:
        raise ConfigError(f"sweep file {path}: seeds: needs at least one seed")
    if len(set(sweep.seeds)) != len(sweep.seeds):
        raise ConfigError(f"sweep file {path}: seeds: {list(sweep.seeds)} repeats a seed")
    # (arm name, preset path as written, the arm's own overrides, seeds)
    arms = [(Path(m).stem, m, (), sweep.seeds) for m in sweep.members]
    for i, variant in enumerate(sweep.variants):
        if not variant.preset:
            raise ConfigError(f"sweep file {path}: variants[{i}].preset: names no preset")
        seeds = variant.seeds or sweep.seeds
        if len(set(seeds)) != len(seeds):
            raise ConfigError(
                f"sweep file {path}: variants[{i}].seeds: {list(seeds)} repeats a seed"
            )
        name = variant.name or Path(variant.preset).stem
        if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ConfigError(
                f"sweep file {path}: variants[{i}].name: {name!r} must be letters, digits, "
                "'.', '_' or '-' (it names the run's folder)"
            )
        arms.append((name, variant.preset, tuple(variant.set), seeds))
    stems = [arm[0] for arm in arms]
    if len(set(stems)) != len(stems):
        raise ConfigError(f"sweep file {path}: two arms share a name {stems}")
    runs: list[tuple[str, TrainConfig]] = []
    for stem, member, own, seeds in arms:
        preset = Path(member) if Path(member).is_absolute() else path.parent / member
        for seed in seeds:
            sets = list(sweep.set) + list(own) + list(overrides) + [f"seed={seed}"]
            try:
                config = load(preset, sets)
            except ConfigError as err:
                raise ConfigError(f"sweep member {stem} ({member}): {err}") from err
            runs.append((f"{stem}_s{seed}", config))
    first_name, first = runs[0]
    reference = _flat(to_dict(first))
    for name, config in runs:
        if config.n_devices != 1:
            raise ConfigError(
                f"n_devices: a sweep runs its members on one device (member {name} asks "
                f"for {config.n_devices}); run several sweeps for several devices"
            )
        flat = _flat(to_dict(config))
        for key in reference:
            if key not in SWEEPABLE_KEYS and flat[key] != reference[key]:
                raise ConfigError(
                    f"{key}: sweep members must agree outside {', '.join(SWEEPABLE_KEYS)}; "
                    f"{first_name} has {reference[key]!r}, {name} has {flat[key]!r}"
                )
    return sweep, runs
