"""`python -m rsajax.sweep`: several copilots (presets x seeds) in one vmapped, jitted call.

    python -m rsajax.sweep --config configs/sweep_lunar_3x3.yaml --run-dir runs/sweep \\
        [--set total_steps=1e6] [--resume]

A sweep file (`rsajax.config.SweepConfig`) names member presets and seeds. The members
may differ only in `rsajax.config.SWEEPABLE_KEYS` (the pilot, the threshold d, the
learning rates, the entropy coefficient, the seed): those live in each member's train
state (`rsajax.crppo.Hyper`) and the pilots sit behind one union pilot
(`rsajax.pilots.union`), so a single compile of the trainer is vmapped over all of
them and every update of every member runs in one jitted chunk. Under the vmap each
step evaluates every distinct pilot and selects each member's: a few MLPs more per step
against the world's cost.

Each member's result equals the same preset trained alone with `rsajax.train` (same
seed, same data order), to float32 rounding: vmapping changes how XLA batches the sums
(tests/test_sweep.py: metrics, params and world states within 1e-5 after 4 updates).

Run folder:

    RUN/sweep.yaml          the sweep file as resolved: members, seeds and each run's config
    RUN/checkpoints/        the stacked train state of all runs (rsajax.checkpoint)
    RUN/<preset>_s<seed>/   one folder per run, laid out as rsajax.train's: config.yaml,
                            metrics.jsonl, tb/, copilot.npz at the end, copilot_best.npz
                            and best_feasible.json; `rsajax.evaluate --copilot` reads it

`python -m rsajax.export RUN` writes every run's copilot.npz from the sweep's latest
checkpoint (`export_sweep`), e.g. after a stop or for a sweep copied back from a GPU.

Several processes (hosts, or GPUs of one host) share a sweep's runs with
`--process-index I --process-count N`: process I trains runs I, I+N, I+2N, ... as its own
vmapped program and keeps its checkpoints in RUN/checkpoints/part_I_of_N/; the runs need
no collective between them, so the processes need not see each other. Every process
writes into the same run folder (one folder per run, and the same RUN/sweep.yaml), so
RUN must be a folder they all reach (a shared file system across hosts). A resume must
use the same N; `python -m rsajax.export RUN` exports every part.

Exit codes as rsajax.train: 2 config, 3 non-finite loss (the run is named), 4 checkpoint,
5 I/O, 130 SIGINT (checkpoint saved).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from rsajax import config as config_lib
from rsajax import train as train_lib

__all__ = [
    "SweepTrainer",
    "make_sweep_trainer",
    "run_sweep",
    "export_sweep",
    "part_runs",
    "checkpoint_dir",
    "main",
]

SWEEP_FILE = "sweep.yaml"
RUNS_AXIS = "runs"  # the vmap axis of the sweep's runs (envs.core.any_across reads it)


class SweepTrainer:
    """`init(keys) -> stacked TrainState`; `run_chunk(state, n) -> (state, metrics)` with
    metrics leaves [n_runs, n]; `run_updates` the same unjitted. `names[i]`, `configs[i]`
    describe run i, `pilot_index[i]` its pilot in the union."""

    def __init__(self, runs: list[tuple[str, config_lib.TrainConfig]]):
        import jax
        import jax.numpy as jnp

        from rsajax import crppo, pilot_factory, pilots

        self.names = [name for name, _ in runs]
        self.configs = [config for _, config in runs]
        first = self.configs[0]
        world, world_params = crppo.make_config_world(first.env)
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
            crppo.hyper_from_config(c, i if len(built) > 1 else 0)
            for c, i in zip(self.configs, self.pilot_index, strict=True)
        ]
        self.hypers = jax.tree.map(lambda *xs: jnp.stack(xs), *hypers)
        self.init = jax.jit(lambda keys: jax.vmap(self.trainer.init)(keys, self.hypers))
        self.run_updates = jax.vmap(
            self.trainer.run_updates, in_axes=(0, None), axis_name=RUNS_AXIS
        )
        self._jitted = jax.jit(self.run_updates, static_argnums=1)

    def keys(self):
        import jax
        import jax.numpy as jnp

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


def checkpoint_dir(run_dir: str | Path, part: tuple[int, int] = (0, 1)) -> Path:
    """RUN/checkpoints for a sweep trained by one process, RUN/checkpoints/part_I_of_N for
    process I of N."""
    root = Path(run_dir) / "checkpoints"
    return root if part[1] == 1 else root / f"part_{part[0]}_of_{part[1]}"


def _part_dirs(run_dir: Path) -> list[Path]:
    root = run_dir / "checkpoints"
    return sorted(root.glob("part_*_of_*")) if root.is_dir() else []


def _member(state, i: int):
    import jax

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
        for d in _config_diffs(saved_runs[name], now_runs[name]):
            diffs.append(f"{name}: {d}")
    return diffs


def _config_diffs(a: dict, b: dict) -> list[str]:
    from rsajax import checkpoint as ckpt

    return ckpt._config_differences(ckpt._with_defaults(a), b)


def _check_part_checkpoints(run_dir: Path, part: tuple[int, int], resume: bool) -> None:
    """As `train.check_checkpoints`, for the checkpoints of this process's part: a fresh
    start over any checkpoint of the sweep is refused, a resume needs this part's, and a
    resume with another process count is refused naming both counts."""
    from rsajax import checkpoint as ckpt

    single = ckpt.list_checkpoints(run_dir / "checkpoints")
    parts = [p for p in _part_dirs(run_dir) if ckpt.list_checkpoints(p)]
    if not resume:
        if single or parts:
            raise ckpt.CheckpointError(
                f"{run_dir} already holds checkpoints; pass --resume to continue it or choose "
                "another --run-dir"
            )
        return
    counts = sorted({int(p.name.rsplit("_of_", 1)[1]) for p in parts} | ({1} if single else set()))
    if counts and counts != [part[1]]:
        raise ckpt.CheckpointError(
            f"--resume: {run_dir} was trained by {', '.join(map(str, counts))} process(es), "
            f"this resume has --process-count {part[1]}; resume with the same count"
        )
    if ckpt.latest(checkpoint_dir(run_dir, part)) is None:
        raise ckpt.CheckpointError(f"--resume: no checkpoint in {checkpoint_dir(run_dir, part)}")


def run_sweep(
    sweep: config_lib.SweepConfig,
    runs: list[tuple[str, config_lib.TrainConfig]],
    run_dir: str | Path,
    resume: bool = False,
    max_chunks: int | None = None,
    out=None,
    part: tuple[int, int] = (0, 1),
):
    """Train (or resume) every run of a sweep into `run_dir`, or with `part` = (I, N) the
    runs of process I of N (`part_runs`). Returns (stacked state, code)."""
    import jax

    from rsajax import checkpoint as ckpt
    from rsajax.export import COPILOT_FILE, write_copilot

    out = sys.stdout if out is None else out
    run_dir = Path(run_dir)
    all_runs = runs
    runs = part_runs(runs, part)
    ckpt_dir = checkpoint_dir(run_dir, part)
    _check_part_checkpoints(run_dir, part, resume)
    ckpt.git_commit()  # the commit of the code loaded now is what the runs record
    run_dir.mkdir(parents=True, exist_ok=True)
    names = [name for name, _ in runs]
    configs = [config for _, config in runs]
    first = configs[0]
    folders = [run_dir / name for name in names]
    trainer = make_sweep_trainer(runs)  # builds the pilots (reads model files) first
    record = _sweep_record(sweep, runs)
    if part[1] > 1:
        record["part"] = list(part)
    batch = config_lib.derived(first).batch_size
    where, _ = train_lib.device_line()
    print(
        f"found {where}; compiling {len(runs)} runs x {trainer.n_updates:,d} updates of "
        f"{batch:,d} env steps in one program: the first progress line follows the first chunk",
        file=out,
        flush=True,
    )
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
        print(
            f"resumed from {path} (update {meta['update']}, {meta['env_steps']:,d} steps per run)",
            file=out,
        )
        bests = [train_lib._read_best(f / train_lib.BEST_FEASIBLE_FILE) for f in folders]
        for folder in folders:
            train_lib._truncate_metrics(folder / "metrics.jsonl", meta["update"])
    else:
        state = trainer.init(trainer.keys())
        bests = [None] * len(runs)
    for folder, config in zip(folders, configs, strict=True):
        folder.mkdir(exist_ok=True)
        if not resume:
            for stale in ("metrics.jsonl", train_lib.BEST_FEASIBLE_FILE):
                (folder / stale).unlink(missing_ok=True)
            (folder / train_lib.BEST_COPILOT_FILE).unlink(missing_ok=True)
        config_lib.save(config, folder / "config.yaml")
    # every process of a split sweep writes the same file: the whole sweep's record
    sweep_yaml = yaml.safe_dump(_sweep_record(sweep, all_runs), sort_keys=False)
    config_lib.write_text_atomically(run_dir / SWEEP_FILE, sweep_yaml)

    writers = [None] * len(runs)
    if first.log.tensorboard:
        from tensorboardX import SummaryWriter

        writers = [SummaryWriter(str(f / "tb")) for f in folders]

    def save_checkpoint(state):
        return ckpt.save(
            ckpt_dir,
            jax.device_get(state),
            first,
            int(np.asarray(state.update)[0]),
            int(np.asarray(state.env_steps)[0]),
            extra={"sweep": record},
            keep=first.log.keep_checkpoints,
        )

    exit_code, chunks = 0, 0
    steps_timed, seconds_timed = 0, 0.0
    start_wall = time.time()
    total_steps = config_lib.derived(first).total_steps
    interrupted = train_lib.InterruptFlag(out).install()
    try:
        while int(np.asarray(state.update)[0]) < trainer.n_updates:
            if max_chunks is not None and chunks >= max_chunks:
                break
            done_updates = int(np.asarray(state.update)[0])
            n = min(first.log.updates_per_chunk, trainer.n_updates - done_updates)
            t0 = time.time()
            new_state, metrics = trainer.run_chunk(state, n)
            metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
            elapsed = time.time() - t0
            if chunks > 0:  # the first chunk compiles
                steps_timed += n * batch * len(runs)
                seconds_timed += elapsed
            per_run = [{k: v[i] for k, v in metrics.items()} for i in range(len(runs))]
            for name, m in zip(names, per_run, strict=True):
                bad = train_lib._first_nonfinite(m)
                if bad is not None:
                    update, metric = bad
                    last = ckpt.latest(ckpt_dir)
                    raise train_lib.TrainingStopped(
                        f"run {name}: non-finite {metric} at update {update} (env step "
                        f"{update * batch:,d}); stopping the sweep. Last good checkpoint: "
                        f"{last if last else 'none'}"
                    )
            state = new_state
            chunks += 1
            wall = time.time() - start_wall
            for i, (folder, config, m) in enumerate(zip(folders, configs, per_run, strict=True)):
                rows = train_lib._rows(m, wall)
                train_lib.write_metric_rows(folder, rows, writers[i])
                if config.log.best_feasible:
                    member = _member(state, i)
                    bests[i] = train_lib.keep_if_best(folder, config, member, m, bests[i])
            if first.log.progress:
                rate = steps_timed / seconds_timed if seconds_timed > 0 else None
                print(_progress(names, per_run, total_steps, len(runs), rate), file=out, flush=True)
            finished = int(np.asarray(state.update)[0]) >= trainer.n_updates
            every = first.log.checkpoint_every_chunks
            if train_lib.checkpoint_after_chunk(
                save_checkpoint, state, interrupted, finished, chunks, every, out
            ):
                exit_code = 130
                break
    except train_lib.TrainingStopped as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        exit_code = 3
    finally:
        for w in writers:
            if w is not None:
                w.close()
        interrupted.restore()
    if exit_code == 0 and int(np.asarray(state.update)[0]) >= trainer.n_updates:
        for i, (folder, config) in enumerate(zip(folders, configs, strict=True)):
            write_copilot(folder / COPILOT_FILE, config, _member(state, i), replace=True)
    if exit_code == 0 and seconds_timed > 0:
        print(
            f"done: {len(runs)} runs x {int(np.asarray(state.env_steps)[0]):,d} steps; "
            f"{steps_timed / seconds_timed:,.0f} steps/s over all runs after compilation",
            file=out,
        )
    return state, exit_code


def is_sweep_folder(path: str | Path) -> bool:
    return (Path(path) / SWEEP_FILE).is_file()


def export_sweep(run_dir: str | Path) -> list[Path]:
    """Write RUN/<run>/copilot.npz for every run of a sweep folder from its latest
    checkpoint (each part's, for a sweep split over processes; the configs come from the
    checkpoints' records; nothing is compiled). Refuses to overwrite a run's existing
    copilot.npz (rsajax.export.ExportError)."""
    import jax

    from rsajax import checkpoint as ckpt
    from rsajax.export import COPILOT_FILE, ExportError, write_copilot

    run_dir = Path(run_dir)
    try:
        record = yaml.safe_load((run_dir / SWEEP_FILE).read_text())
        all_runs = [(name, config_lib.from_dict(c)) for name, c in record["runs"].items()]
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as err:
        raise ExportError(f"{run_dir / SWEEP_FILE}: unreadable sweep record ({err!r})") from err
    sources = _part_dirs(run_dir) or [run_dir / "checkpoints"]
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
    head = train_lib.format_progress(last, total_steps, per_run_rate).split(" | ")[0]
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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m rsajax.sweep",
        description="Train several copilots (presets x seeds) in one vmapped call.",
    )
    p.add_argument("--config", required=True, help="sweep file (configs/sweep_*.yaml)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key of every member, e.g. --set total_steps=1e6",
    )
    p.add_argument("--run-dir", default="runs/sweep", help="output folder (default runs/sweep)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the runs' configs, exit")
    p.add_argument(
        "--process-index",
        type=int,
        default=0,
        help="this process's share of the runs (with --process-count N: runs I, I+N, ...)",
    )
    p.add_argument(
        "--process-count",
        type=int,
        default=1,
        help="processes that share the sweep's runs (each starts with its own index)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    def call() -> int:
        sweep, runs = config_lib.load_sweep(args.config, args.set)
        if args.print_config:
            print(yaml.safe_dump(_sweep_record(sweep, runs), sort_keys=False))
            return 0
        part = (args.process_index, args.process_count)
        return run_sweep(sweep, runs, args.run_dir, resume=args.resume, part=part)[1]

    return train_lib.exit_code_of(call)


if __name__ == "__main__":
    sys.exit(main())
