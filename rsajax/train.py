"""`python -m rsajax.train`: train a copilot with constrained residual PPO.

    python -m rsajax.train --config configs/lunar_default.yaml --run-dir runs/demo \\
        [--set total_steps=1000000 --set ppo.lr=3e-4] [--resume]

The driver runs jitted chunks of `log.updates_per_chunk` updates (rsajax.crppo) and,
between chunks, prints a progress line, appends one JSON line per update to
`metrics.jsonl`, writes TensorBoard events (`tb/`) and, every
`log.checkpoint_every_chunks` chunks and at the end, a checkpoint (rsajax.checkpoint).
The run folder also holds `config.yaml`, the resolved config, and, once the run has
finished, `copilot.npz`: the trained copilot as one small model file (rsajax.export)
that `rsajax.evaluate --copilot RUN`, `rsajax.play` and `rsajax.study` read. With
`log.best_feasible` (default on) it also keeps `copilot_best.npz` and
`best_feasible.json`: the copilot after the chunk whose ended episodes met the
constraint (mean return >= d) with the least mean residual so far
(`best_feasible_candidate`).

- `--resume` continues from the last good checkpoint; the key lives in the train state,
  so the result equals the run that never stopped. Metric lines written after that
  checkpoint are dropped first.
- A non-finite loss stops the run with exit code 3, naming the update and the metric;
  the last good checkpoint is kept (nothing is saved from the bad chunk).
- SIGINT (Ctrl-C) finishes the running chunk, saves a checkpoint and exits with 130.
- Several processes (`--coordinator host:port --num-processes N --process-id I`, one per
  host or GPU; rsajax.distributed) train one run over all their devices; process 0 writes
  the run folder. A process that dies makes the others exit with code 6, naming the last
  good checkpoint; a resume needs the same process and device counts.
- Config problems exit with code 2 before anything is compiled; an unusable checkpoint
  with 4; an I/O error (unwritable run folder, disk full) with 5, keeping the last good
  checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from rsajax import config as config_lib

__all__ = ["main", "run", "format_progress", "TrainingStopped"]

LOSS_METRICS = ("loss", "surrogate_loss", "value_loss", "entropy", "penalty", "lambda_loss")


class TrainingStopped(RuntimeError):
    """Training stopped on a non-finite loss (the message names update and metric)."""


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:d}:{s:02d}"


def format_progress(row: dict, total_steps: int, steps_per_s: float | None) -> str:
    """One progress line from the last update's metrics."""
    steps = int(row["env_steps"])
    frac = steps / total_steps if total_steps else 1.0
    width = 20
    filled = int(round(width * min(frac, 1.0)))
    bar = "#" * filled + "." * (width - filled)
    rate = "?" if not steps_per_s else f"{steps_per_s:,.0f}"
    eta = (total_steps - steps) / steps_per_s if steps_per_s else float("nan")
    episodes = int(row["episodes"])
    ret = f"{row['episode_return']:8.2f}" if episodes else "       -"
    rates = (
        f"succ {row['success_rate']:.2f} crash {row['crash_rate']:.2f}"
        if episodes
        else "succ    - crash    -"
    )
    phase = " warm-up" if row["warmup"] else ""
    return (
        f"[{bar}] {steps:>11,d}/{total_steps:,d} {rate:>8} steps/s ETA {format_duration(eta):>8}"
        f" | ret {ret} margin {row['constraint_margin']:+.4f} lambda {row['lambda']:7.3f}"
        f" |a_r| {row['residual_norm']:.3f} {rates}{phase}"
    )


def _first_nonfinite(metrics: dict[str, np.ndarray]) -> tuple[int, str] | None:
    names = list(LOSS_METRICS) + ["lambda", "grad_norm"]
    n = len(metrics["update"])
    for i in range(n):
        for name in names:
            if not np.isfinite(metrics[name][i]):
                return int(metrics["update"][i]), name
    return None


def _rows(metrics: dict[str, np.ndarray], wall: float) -> list[dict]:
    n = len(metrics["update"])
    rows = []
    for i in range(n):
        row = {}
        for k, v in metrics.items():
            x = v[i].item()
            if k in ("update", "env_steps", "episodes"):
                x = int(x)
            row[k] = x
        row["wall_s"] = round(wall, 3)
        rows.append(row)
    return rows


BEST_FEASIBLE_FILE = "best_feasible.json"
BEST_COPILOT_FILE = "copilot_best.npz"


def best_feasible_candidate(metrics: dict[str, np.ndarray], threshold: float) -> dict | None:
    """The chunk's summary if it qualifies for copilot_best.npz, else None.

    A chunk qualifies when none of its updates was a warm-up update (the warm-up copilot
    is flown at its mean, the exported one samples), some episodes ended in it, and the
    mean return of those episodes (the copilot's reward, weighted by episodes) is at least
    `threshold` (d): J >= d as the paper states the constraint. The per-step margin is
    not the test: it counts + |d| for every episode that ends, so an update in which a
    wave of long episodes ends shows a positive margin whatever their returns.
    Candidates are ranked by their mean residual norm, lower is better."""
    if np.any(metrics["warmup"] > 0):
        return None
    episodes = np.asarray(metrics["episodes"], np.float64)
    if not episodes.sum() > 0:
        return None
    returns = np.asarray(metrics["constraint_return"], np.float64)
    episode_return = float(np.sum(returns * episodes) / episodes.sum())
    if not episode_return >= threshold:
        return None
    return {
        "update": int(metrics["update"][-1]),
        "env_steps": int(metrics["env_steps"][-1]),
        "constraint_return": episode_return,
        "episodes": int(episodes.sum()),
        "constraint_margin": float(np.mean(metrics["constraint_margin"])),
        "residual_norm": float(np.mean(metrics["residual_norm"])),
        "crash_rate": float(np.sum(np.asarray(metrics["crash_rate"]) * episodes) / episodes.sum()),
        "lambda": float(metrics["lambda"][-1]),
    }


def _read_best(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        best = json.loads(path.read_text())
        float(best["residual_norm"])
        return best
    except (ValueError, KeyError, TypeError) as err:
        from rsajax.checkpoint import CheckpointError

        # refused rather than restarted: a fresh record could replace the kept copilot
        # with a worse one
        raise CheckpointError(
            f"{path}: unreadable best-feasible record ({err!r}); fix or move it (and "
            f"{BEST_COPILOT_FILE} beside it) away to resume"
        ) from err


def keep_if_best(run_dir: Path, config, state, metrics: dict, best: dict | None) -> dict | None:
    """Write RUN/copilot_best.npz and best_feasible.json when this chunk's `metrics` make a
    better best-feasible candidate than `best` (`best_feasible_candidate`, fewer residual
    is better); returns the best record now."""
    candidate = best_feasible_candidate(metrics, config.lagrange.threshold)
    if candidate is None or (
        best is not None and not candidate["residual_norm"] < best["residual_norm"]
    ):
        return best
    from rsajax.export import write_copilot

    write_copilot(
        run_dir / BEST_COPILOT_FILE,
        config,
        state,
        extra={"selected": "best_feasible", "best_feasible": candidate},
        replace=True,
    )
    config_lib.write_text_atomically(
        run_dir / BEST_FEASIBLE_FILE, json.dumps(candidate, indent=1) + "\n"
    )
    return candidate


def write_metric_rows(run_dir: Path, rows: list[dict], writer=None) -> None:
    """Append one JSON line per update to RUN/metrics.jsonl (and the TensorBoard writer)."""
    with (run_dir / "metrics.jsonl").open("a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    if writer is not None:
        for row in rows:
            for k, v in row.items():
                if k not in ("update", "env_steps", "wall_s"):
                    writer.add_scalar(f"train/{k}", v, row["env_steps"])
        writer.flush()


class InterruptFlag:
    """Between `install()` and `restore()`, the first SIGINT sets `.raised` (the driver
    finishes its chunk, checkpoints and exits 130); a second one interrupts at once."""

    def __init__(self, out):
        self.raised = False
        self._out = out
        self._previous = None

    def _handle(self, signum, frame):
        if self.raised:
            raise KeyboardInterrupt
        self.raised = True
        print(
            "\nSIGINT: finishing this chunk, then saving a checkpoint", file=self._out, flush=True
        )

    def install(self) -> InterruptFlag:
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread
            self._previous = None
        return self

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def checkpoint_after_chunk(save, state, interrupted: InterruptFlag, finished: bool,
                           chunks: int, every: int, out) -> bool:  # fmt: skip
    """After a chunk: `save(state)` if a checkpoint is due (a SIGINT, the last update, or
    every `every` chunks). True when a SIGINT asks the driver to stop (it exits 130)."""
    if interrupted.raised or finished or chunks % every == 0:
        path = save(state)
        if interrupted.raised:
            where = path if path is not None else "by process 0"
            print(f"saved {where}; continue with --resume", file=out, flush=True)
            return True
    return False


def check_checkpoints(run_dir: Path, resume: bool) -> None:
    """Refuse (CheckpointError) a fresh start over RUN/checkpoints, or a resume without
    one, before anything is built or written."""
    from rsajax import checkpoint as ckpt

    ckpt_dir = run_dir / "checkpoints"
    if not resume and ckpt.list_checkpoints(ckpt_dir):
        raise ckpt.CheckpointError(
            f"{run_dir} already holds checkpoints; pass --resume to continue it or choose "
            "another --run-dir"
        )
    if resume and ckpt.latest(ckpt_dir) is None:
        raise ckpt.CheckpointError(f"--resume: no checkpoint in {ckpt_dir}")


def _truncate_metrics(path: Path, last_update: int) -> None:
    """Drop metric lines written after the checkpoint a resumed run continues from."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["update"] <= last_update:
                kept.append(line)
        except (ValueError, KeyError):
            continue
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(x + "\n" for x in kept))
    tmp.replace(path)


def _check_processes(meta: dict, path: Path) -> None:
    """Refuse (CheckpointError) a resume with another process or device count than the
    checkpoint was written with (the env split, and so the run, would differ)."""
    import jax

    from rsajax import checkpoint as ckpt
    from rsajax import distributed

    extra = meta.get("extra", {})
    saved = (extra.get("processes", 1), extra.get("devices"))
    now = (distributed.process_count(), len(jax.devices()))
    if saved[0] != now[0] or (saved[1] is not None and saved[1] != now[1]):
        raise ckpt.CheckpointError(
            f"{path} was written by {saved[0]} process(es) with {saved[1]} device(s) in "
            f"all; this resume has {now[0]} process(es) with {now[1]}: resume with the "
            "same processes and devices"
        )


def run(
    config: config_lib.TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    max_chunks: int | None = None,
    out=None,
):
    """Train (or resume) into `run_dir`. Returns (final train state, exit code).

    `max_chunks` stops after that many chunks this call (tests use it to simulate a stop).
    With several processes (rsajax.distributed) every process calls this with the same
    arguments; process 0 alone writes the run folder.
    """
    import jax

    from rsajax import checkpoint as ckpt
    from rsajax import crppo, distributed

    out = sys.stdout if out is None else out
    main = distributed.is_main()
    several = distributed.process_count() > 1
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    metrics_path = run_dir / "metrics.jsonl"
    check_checkpoints(run_dir, resume)
    ckpt.git_commit()  # the commit of the code loaded now is what the run records

    if main:
        # an unwritable run folder fails here, before anything is compiled (OSError -> 5)
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume and metrics_path.exists():
            # lines of an earlier start that never reached a checkpoint (it was killed):
            # this fresh start replaces them rather than appending after them
            metrics_path.unlink()
    d = config_lib.derived(config)
    trainer = crppo.make_trainer(config)  # builds pilot (reads model files) before compiling
    key = jax.random.PRNGKey(config.seed)
    print(
        f"compiling the training program ({d.n_updates:,d} updates of {d.batch_size:,d} env "
        f"steps; {config.log.updates_per_chunk} per chunk): the first progress line follows "
        "the first chunk (on a CPU the lunar worlds' compile takes a few minutes)",
        file=out,
        flush=True,
    )
    if resume:
        path = ckpt.latest(ckpt_dir)
        state, meta = ckpt.restore(path, jax.eval_shape(trainer.init, key), config)
        _check_processes(meta, path)
        if main:
            _truncate_metrics(metrics_path, meta["update"])
        print(
            f"resumed from {path} (update {meta['update']}, {meta['env_steps']:,d} steps)", file=out
        )
    else:
        state = trainer.init(key)
    best_path = run_dir / BEST_FEASIBLE_FILE
    # a resumed run compares against what it found before the stop; replayed chunks
    # reproduce the same candidates, so nothing is found twice
    best = _read_best(best_path) if resume else None
    if main:
        config_lib.save(config, run_dir / "config.yaml")  # after restore: a refusal changes nothing
        if not resume:
            best_path.unlink(missing_ok=True)
            (run_dir / BEST_COPILOT_FILE).unlink(missing_ok=True)

    writer = None
    if config.log.tensorboard and main:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))

    def save_checkpoint(state):
        host = distributed.gather(state)  # every process: the env-split state is gathered
        if not main:
            return None
        return ckpt.save(
            ckpt_dir,
            host,
            config,
            int(host.update),
            int(host.env_steps),
            extra={"processes": distributed.process_count(), "devices": len(jax.devices())},
            keep=config.log.keep_checkpoints,
        )

    exit_code = 0
    chunks = 0
    steps_timed, seconds_timed = 0, 0.0
    start_wall = time.time()
    interrupted = InterruptFlag(out).install()
    try:
        while int(state.update) < trainer.n_updates:
            if max_chunks is not None and chunks >= max_chunks:
                break
            n = min(config.log.updates_per_chunk, trainer.n_updates - int(state.update))
            t0 = time.time()
            try:
                new_state, metrics = trainer.run_chunk(state, n)
                metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
            except jax.errors.JaxRuntimeError as error:
                if not several:
                    raise
                last = ckpt.latest(ckpt_dir)
                raise distributed.PeerLost(
                    f"process {distributed.process_index()} of {distributed.process_count()}: "
                    f"a collective failed in the chunk after update {int(state.update)}, so "
                    f"another process has most likely died ({str(error).splitlines()[0]}). "
                    f"Last good checkpoint: {last if last else 'none'}; start every process "
                    "again with --resume"
                ) from error
            elapsed = time.time() - t0
            if chunks > 0:  # the first chunk compiles; keep it out of the rate
                steps_timed += n * d.batch_size
                seconds_timed += elapsed
            bad = _first_nonfinite(metrics)
            if bad is not None:
                update, name = bad
                last = ckpt.latest(ckpt_dir)
                raise TrainingStopped(
                    f"non-finite {name} at update {update} (env step {update * d.batch_size:,d});"
                    f" stopping. Last good checkpoint: {last if last else 'none'}"
                )
            state = new_state
            chunks += 1
            if main:
                rows = _rows(metrics, time.time() - start_wall)
                write_metric_rows(run_dir, rows, writer)
                if config.log.best_feasible:
                    best = keep_if_best(run_dir, config, state, metrics, best)
                if config.log.progress:
                    rate = steps_timed / seconds_timed if seconds_timed > 0 else None
                    print(format_progress(rows[-1], d.total_steps, rate), file=out, flush=True)
            # a SIGINT to any process stops them all after this chunk
            interrupted.raised = distributed.any_process(interrupted.raised)
            finished = int(state.update) >= trainer.n_updates
            every = config.log.checkpoint_every_chunks
            if checkpoint_after_chunk(
                save_checkpoint, state, interrupted, finished, chunks, every, out
            ):
                exit_code = 130
                break
    except TrainingStopped as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        exit_code = 3
    except distributed.PeerLost as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        exit_code = 6
    finally:
        if writer is not None:
            writer.close()
        interrupted.restore()
    if exit_code == 0 and int(state.update) >= trainer.n_updates and main:
        # the finished run's copilot as one small model file for evaluate/play/study
        from rsajax.export import COPILOT_FILE, write_copilot

        write_copilot(run_dir / COPILOT_FILE, config, state, replace=True)
    if exit_code == 0 and seconds_timed > 0:
        print(
            f"done: {int(state.env_steps):,d} steps; {steps_timed / seconds_timed:,.0f} steps/s "
            "after compilation",
            file=out,
        )
    return state, exit_code


DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "lunar_default.yaml"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m rsajax.train",
        description="Train a residual copilot with constrained PPO (Schaff & Walter 2020).",
    )
    p.add_argument(
        "--config",
        default=str(DEFAULT_CONFIG),
        help="YAML preset (configs/*.yaml); default: configs/lunar_default.yaml, which needs "
        "nothing but the repository",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set total_steps=1e6 --set ppo.lr=3e-4",
    )
    p.add_argument(
        "--run-dir",
        default="runs/default",
        help="folder for metrics, events, checkpoints (default: runs/default)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the resolved config, exit")
    p.add_argument(
        "--cpu-settings",
        action="store_true",
        help="on an accelerator, ignore the preset's on_accelerator settings",
    )
    g = p.add_argument_group(
        "several processes (one per host or GPU; docs/training.md, 'Several devices and hosts')"
    )
    g.add_argument("--coordinator", default=None, help="host:port of process 0")
    g.add_argument("--num-processes", type=int, default=None, help="processes of the run")
    g.add_argument("--process-id", type=int, default=None, help="this process's index")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="let JAX find the processes itself (SLURM, Open MPI, Kubernetes)",
    )
    g.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=100,
        help="seconds without a heartbeat after which a process counts as dead (default 100)",
    )
    return p


def device_line() -> tuple[str, bool]:
    """('gpu: NVIDIA H100 80GB HBM3 (1 device)', True) for what JAX found; True when it is
    an accelerator (the default backend is not the CPU)."""
    import jax

    devices = jax.devices()
    backend = jax.default_backend()
    kind = getattr(devices[0], "device_kind", str(devices[0]))
    count = f"{len(devices)} device{'s' if len(devices) != 1 else ''}"
    return f"{backend}: {kind} ({count})", backend != "cpu"


def _start_processes(args) -> int:
    """jax.distributed for --coordinator/--num-processes/--process-id (or the RSAJAX_*
    variables, or --distributed); the process count (1 when alone)."""
    from rsajax import distributed

    distributed.initialize(
        args.coordinator,
        args.num_processes,
        args.process_id,
        auto=args.distributed,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )
    return distributed.process_count()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        processes = _start_processes(args)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    overrides = list(args.set)
    if processes > 1 and not any(o.split("=", 1)[0].strip() == "n_devices" for o in overrides):
        # several processes train one run only over all their devices
        overrides.append("n_devices=0")
    try:
        where, accelerator = device_line()
        use_accelerator = accelerator and not args.cpu_settings
        config = config_lib.load(args.config, overrides, accelerator=use_accelerator)
    except config_lib.ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    if processes > 1:
        from rsajax import distributed

        where += f", process {distributed.process_index()} of {processes}"
    if not args.print_config:
        extra = config_lib.accelerator_overrides(config)
        if use_accelerator and extra:
            print(
                f"found {where}: using the preset's on_accelerator settings "
                f"({', '.join(extra)}); --cpu-settings keeps the CPU's",
                flush=True,
            )
        else:
            print(f"found {where}", flush=True)
    if args.print_config:
        import yaml

        print(yaml.safe_dump(config_lib.to_dict(config), sort_keys=False))
        return 0
    code = exit_code_of(lambda: run(config, args.run_dir, resume=args.resume)[1])
    if processes > 1 and code == 6:
        # a peer died: JAX's shutdown at exit would wait for it and then abort; leave now,
        # with the error already printed
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def exit_code_of(call) -> int:
    """Run `call()`, a driver that returns its exit code, and turn the drivers' errors
    into the documented codes (module docstring): 2 config, 4 checkpoint, 5 I/O."""
    from rsajax.checkpoint import CheckpointError

    try:
        return call()
    except config_lib.ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    except CheckpointError as err:
        print(f"checkpoint error: {err}", file=sys.stderr)
        return 4
    except OSError as err:  # unwritable run folder, disk full, ...
        print(
            f"i/o error: {err}; the last good checkpoint (if any) is kept, continue with "
            "--resume once the problem is fixed",
            file=sys.stderr,
        )
        return 5


if __name__ == "__main__":
    sys.exit(main())
