"""Sweeps: several runs (presets x seeds) vmapped in one jitted program, and their
driver. Command, files and exit codes: rsajax.sweep.
"""

from __future__ import annotations

import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from rsajax import config as config_lib
from rsajax.io import checkpoints as ckpt
from rsajax.io.atomic import write_atomically
from rsajax.pilots import factory as pilot_factory
from rsajax.pilots import surrogates as pilots
from rsajax.training import crppo
from rsajax.training import spec as train_spec
from rsajax.training.driver import Job, device_line, drive, format_progress
from rsajax.training.export import ExportError, write_copilot
from rsajax.training.run_folder import (
    COPILOT_FILE,
    SWEEP_FILE,
    Member,
    check_checkpoints,
    checkpoint_dir,
    part_dirs,
)

__all__ = [
    "SweepTrainer",
    "make_sweep_trainer",
    "run_sweep",
    "export_sweep",
    "part_runs",
    "checkpoint_dir",
]

log = logging.getLogger(__name__)

RUNS_AXIS = "runs"  # the vmap axis of the sweep's runs (envs.core.any_across reads it)


class SweepTrainer:
    """`init(keys) -> stacked TrainState`; `run_chunk(state, n) -> (state, metrics)` with
    metrics leaves [n_runs, n]; `run_updates` the same unjitted. `names[i]`, `configs[i]`
    describe run i, `pilot_index[i]` its pilot in the union."""

    def __init__(self, runs: list[tuple[str, config_lib.TrainConfig]]):
        self.names = [name for name, _ in runs]
        self.configs = [config for _, config in runs]
        first = self.configs[0]
        world, world_params = train_spec.make_config_world(first.env)
        # one pilot per distinct pilot section, shared by the runs that ask for it
        sections: list[dict] = []
        built = []
        self.pilot_index = []
        for config in self.configs:
            section = config_lib.to_dict(config.pilot)
            if section not in sections:
                sections.append(section)
                built.append(pilot_factory.pilot_from_config(config, world_params))
            self.pilot_index.append(sections.index(section))
        pilot = pilots.union(built) if len(built) > 1 else built[0]
        self.trainer = crppo.make_trainer(first, pilot=pilot, axis_name=RUNS_AXIS)
        self.n_updates = self.trainer.n_updates
        hypers = [
            train_spec.hyper_from_config(c, i if len(built) > 1 else 0)
            for c, i in zip(self.configs, self.pilot_index, strict=True)
        ]
        self.hypers = jax.tree.map(lambda *xs: jnp.stack(xs), *hypers)
        self.init = jax.jit(lambda keys: jax.vmap(self.trainer.init)(keys, self.hypers))
        self.run_updates = jax.vmap(
            self.trainer.run_updates, in_axes=(0, None), axis_name=RUNS_AXIS
        )
        self._jitted = jax.jit(self.run_updates, static_argnums=1)

    def keys(self):
        return jnp.stack([jax.random.PRNGKey(c.seed) for c in self.configs])

    def run_chunk(self, state, n_updates: int):
        if int(n_updates) < 1:
            raise ValueError(f"n_updates must be >= 1, got {n_updates}")
        return self._jitted(state, int(n_updates))


def make_sweep_trainer(runs: list[tuple[str, config_lib.TrainConfig]]) -> SweepTrainer:
    """The vmapped trainer of a sweep's runs (`rsajax.config.load_sweep`)."""
    return SweepTrainer(runs)


def part_runs(runs: list, part: tuple[int, int]) -> list:
    """The runs process `part[0]` of `part[1]` trains: every N-th run from its index."""
    index, count = part
    if count < 1 or not 0 <= index < count:
        raise config_lib.ConfigError(
            f"--process-index {index} --process-count {count}: need 0 <= index < count"
        )
    if count > len(runs):
        raise config_lib.ConfigError(
            f"--process-count {count}: more processes than the sweep's {len(runs)} runs"
        )
    return runs[index::count]


def _member(state, i: int):
    return jax.tree.map(lambda x: x[i], state)


def _sweep_record(sweep: config_lib.SweepConfig, runs) -> dict:
    return {
        "sweep": config_lib.to_dict(sweep),
        "runs": {name: config_lib.to_dict(config) for name, config in runs},
    }


def _unresumable(saved: dict, now: dict) -> list[str]:
    """Differences between a checkpoint's sweep record and now, outside the keys a resumed
    run may change."""
    diffs = []
    saved_runs, now_runs = saved.get("runs", {}), now["runs"]
    if list(saved_runs) != list(now_runs):
        return [f"runs: checkpoint {list(saved_runs)}, now {list(now_runs)}"]
    for name in now_runs:
        for d in ckpt.config_differences(saved_runs[name], now_runs[name]):
            diffs.append(f"{name}: {d}")
    return diffs


def run_sweep(
    sweep: config_lib.SweepConfig,
    runs: list[tuple[str, config_lib.TrainConfig]],
    run_dir: str | Path,
    resume: bool = False,
    max_chunks: int | None = None,
    part: tuple[int, int] = (0, 1),
):
    """Train (or resume) every run of a sweep into `run_dir`, or with `part` = (I, N) the
    runs of process I of N (`part_runs`). Returns (stacked state, code)."""
    run_dir = Path(run_dir)
    all_runs = runs
    runs = part_runs(runs, part)
    ckpt_dir = checkpoint_dir(run_dir, part)
    check_checkpoints(run_dir, resume, part)
    ckpt.git_commit()  # the commit of the code loaded now is what the runs record
    run_dir.mkdir(parents=True, exist_ok=True)
    names = [name for name, _ in runs]
    first = runs[0][1]
    trainer = make_sweep_trainer(runs)  # builds the pilots (reads model files) first
    record = _sweep_record(sweep, runs)
    if part[1] > 1:
        record["part"] = list(part)
    d = config_lib.derived(first)
    where, _ = device_line()
    log.info(
        f"found {where}; compiling {len(runs)} runs x {trainer.n_updates:,d} updates of "
        f"{d.batch_size:,d} env steps in one program: the first progress line follows the "
        "first chunk"
    )
    resume_update = None
    if resume:
        path = ckpt.latest(ckpt_dir)
        meta = ckpt.read_meta(path)
        diffs = _unresumable(meta.get("extra", {}).get("sweep", {}), record)
        if diffs:
            raise ckpt.CheckpointError(
                f"checkpoint {path} was trained with another sweep (only total_steps, log.* "
                "and n_devices may change on resume):\n  " + "\n  ".join(diffs)
            )
        state, meta = ckpt.restore(path, jax.eval_shape(trainer.init, trainer.keys()), first)
        resume_update = meta["update"]
        log.info(
            f"resumed from {path} (update {meta['update']}, {meta['env_steps']:,d} steps per run)"
        )
    else:
        state = trainer.init(trainer.keys())
    members = [Member(name, config, run_dir / name) for name, config in runs]
    for member in members:
        member.start(resume_update)
    # every process of a split sweep writes the same file: the whole sweep's record
    sweep_yaml = yaml.safe_dump(_sweep_record(sweep, all_runs), sort_keys=False)
    write_atomically(run_dir / SWEEP_FILE, sweep_yaml)

    def run_chunk(state, n):
        new_state, metrics = trainer.run_chunk(state, n)
        return new_state, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}

    def save(state):
        return ckpt.save(
            ckpt_dir,
            jax.device_get(state),
            first,
            int(np.asarray(state.update)[0]),
            int(np.asarray(state.env_steps)[0]),
            extra={"sweep": record},
            keep=first.log.keep_checkpoints,
        )

    job = Job(
        members=members,
        n_updates=trainer.n_updates,
        batch=d.batch_size,
        ckpt_dir=ckpt_dir,
        run_chunk=run_chunk,
        per_member=lambda m: [{k: v[i] for k, v in m.items()} for i in range(len(runs))],
        member_state=_member,
        update_of=lambda state: int(np.asarray(state.update)[0]),
        save=save,
        progress=lambda _rows, per_run, rate: _progress(
            names, per_run, d.total_steps, len(runs), rate
        ),
        nonfinite=lambda name, metric, update, last: (
            f"run {name}: non-finite {metric} at update {update} (env step "
            f"{update * d.batch_size:,d}); stopping the sweep. Last good checkpoint: "
            f"{last if last else 'none'}"
        ),
        done=lambda state, rate: (
            f"done: {len(runs)} runs x {int(np.asarray(state.env_steps)[0]):,d} steps; "
            f"{rate:,.0f} steps/s over all runs after compilation"
        ),
    )
    return drive(job, state, max_chunks)


def is_sweep_folder(path: str | Path) -> bool:
    return (Path(path) / SWEEP_FILE).is_file()


def export_sweep(run_dir: str | Path) -> list[Path]:
    """Write RUN/<run>/copilot.npz for every run of a sweep folder from its latest
    checkpoint (each part's, for a sweep split over processes; the configs come from the
    checkpoints' records; nothing is compiled). Refuses to overwrite a run's existing
    copilot.npz (rsajax.training.export.ExportError)."""
    run_dir = Path(run_dir)
    try:
        record = yaml.safe_load((run_dir / SWEEP_FILE).read_text())
        all_runs = [(name, config_lib.from_dict(c)) for name, c in record["runs"].items()]
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as err:
        raise ExportError(f"{run_dir / SWEEP_FILE}: unreadable sweep record ({err!r})") from err
    sources = part_dirs(run_dir) or [run_dir / "checkpoints"]
    jobs = []
    for folder in sources:
        path = ckpt.latest(folder)
        if path is None:
            raise ExportError(f"{folder}: holds no complete checkpoint")
        saved = ckpt.read_meta(path).get("extra", {}).get("sweep", {}).get("runs", {})
        by_name = dict(all_runs)
        runs = [(name, by_name[name]) for name in saved if name in by_name] or all_runs
        jobs.append((path, runs))
    targets = [run_dir / name / COPILOT_FILE for _, runs in jobs for name, _ in runs]
    existing = [str(t) for t in targets if t.exists()]
    if existing:
        raise ExportError(f"{', '.join(existing)}: already exist(s); move them away first")
    written = []
    for path, runs in jobs:
        trainer = make_sweep_trainer(runs)
        try:
            state, _ = ckpt.restore(path, jax.eval_shape(trainer.init, trainer.keys()), runs[0][1])
        except ckpt.CheckpointError as error:
            raise ExportError(str(error)) from error
        for i, (name, config) in enumerate(runs):
            target = run_dir / name / COPILOT_FILE
            target.parent.mkdir(exist_ok=True)
            extra = {"checkpoint": path.name, "sweep": str(run_dir)}
            written.append(write_copilot(target, config, _member(state, i), extra))
    return written


def _progress(names, per_run, total_steps: int, n_runs: int, rate) -> str:
    """The chunk's progress bar (env steps per run) and one short line per run."""
    last = {k: v[-1] for k, v in per_run[0].items()}
    per_run_rate = None if rate is None else rate / n_runs
    head = format_progress(last, total_steps, per_run_rate).split(" | ")[0]
    lines = [f"{head} per run ({n_runs} runs)"]
    width = max(len(n) for n in names)
    for name, m in zip(names, per_run, strict=True):
        episodes = int(m["episodes"][-1])
        ret = f"{m['constraint_return'][-1]:8.2f}" if episodes else "       -"
        crash = f"{m['crash_rate'][-1]:.2f}" if episodes else "   -"
        lines.append(
            f"  {name:<{width}} J {ret} lambda {m['lambda'][-1]:8.3f} "
            f"|a_r| {m['residual_norm'][-1]:.3f} crash {crash}"
        )
    return "\n".join(lines)
