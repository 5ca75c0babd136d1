"""The training driver: one loop for a single run and for a sweep's runs.

`run` trains (or resumes) one run; `rsajax.training.sweep.run_sweep` trains a sweep's
runs vmapped in one program. Both hand `drive` a job: the runs as run-folder members
(rsajax.training.run_folder; a single run is a sweep of one whose folder is RUN), the
jitted chunk, how to save a checkpoint and what to print. `drive` runs chunks of
`log.updates_per_chunk` updates and, between chunks, stops on a non-finite loss,
appends every run's metrics, keeps its best feasible copilot, prints progress,
checkpoints (every `log.checkpoint_every_chunks` chunks, at the end, on SIGINT) and,
when training is done, writes every run's copilot.npz. The command, the files and the
exit codes: rsajax.train and rsajax.sweep.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rsajax import config as config_lib
from rsajax.io import checkpoints as ckpt
from rsajax.training import crppo, distributed
from rsajax.training.run_folder import CHECKPOINTS_DIR, Member, check_checkpoints

__all__ = [
    "run",
    "drive",
    "Job",
    "format_progress",
    "metric_rows",
    "TrainingStopped",
    "InterruptFlag",
    "device_line",
]

log = logging.getLogger(__name__)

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


def metric_rows(metrics: dict[str, np.ndarray], wall: float) -> list[dict]:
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


class InterruptFlag:
    """Between `install()` and `restore()`, the first SIGINT sets `.raised` (the driver
    finishes its chunk, checkpoints and exits 130); a second one interrupts at once."""

    def __init__(self):
        self.raised = False
        self._previous = None

    def _handle(self, signum, frame):
        if self.raised:
            raise KeyboardInterrupt
        self.raised = True
        log.info("SIGINT: finishing this chunk, then saving a checkpoint")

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
                           chunks: int, every: int) -> bool:  # fmt: skip
    """After a chunk: `save(state)` if a checkpoint is due (a SIGINT, the last update, or
    every `every` chunks). True when a SIGINT asks the driver to stop (it exits 130)."""
    if interrupted.raised or finished or chunks % every == 0:
        path = save(state)
        if interrupted.raised:
            where = path if path is not None else "by process 0"
            log.info(f"saved {where}; continue with --resume")
            return True
    return False


@dataclasses.dataclass
class Job:
    """What `drive` needs to train one run or a sweep's runs.

    members          the runs' folders (one for a single run)
    n_updates        updates of every run; `batch` env steps per update of one run
    run_chunk        (state, n) -> (state, metrics as numpy arrays)
    per_member       metrics -> one metrics dict (leaves [n]) per member
    member_state     (state, i) -> member i's train state
    update_of        state -> the updates done (every run has done as many)
    save             state -> the checkpoint written (None on processes that write none)
    progress         (rows per member, metrics per member, steps/s or None) -> text
    nonfinite        (member name, metric, update, last checkpoint) -> the error message
    done             (state, steps/s) -> the closing line
    writes           whether this process writes the members' folders
    """

    members: list[Member]
    n_updates: int
    batch: int
    ckpt_dir: Path
    run_chunk: Callable
    per_member: Callable
    member_state: Callable
    update_of: Callable
    save: Callable
    progress: Callable
    nonfinite: Callable
    done: Callable
    writes: bool = True

    @property
    def log(self) -> config_lib.LogConfig:
        return self.members[0].config.log  # log.* is one for all runs of a sweep


def drive(job: Job, state: Any, max_chunks: int | None = None) -> tuple[Any, int]:
    """Train `state` to `job.n_updates` updates (or `max_chunks` chunks: tests simulate a
    stop with it). Returns (state, exit code: 0, 3 non-finite, 6 peer lost, 130 SIGINT)."""
    exit_code, chunks = 0, 0
    steps_timed, seconds_timed = 0, 0.0
    start_wall = time.time()
    if job.writes:
        for member in job.members:
            member.open_writer()
    interrupted = InterruptFlag().install()
    try:
        while job.update_of(state) < job.n_updates:
            if max_chunks is not None and chunks >= max_chunks:
                break
            n = min(job.log.updates_per_chunk, job.n_updates - job.update_of(state))
            t0 = time.time()
            new_state, metrics = job.run_chunk(state, n)
            elapsed = time.time() - t0
            if chunks > 0:  # the first chunk compiles; keep it out of the rate
                steps_timed += n * job.batch * len(job.members)
                seconds_timed += elapsed
            per_member = job.per_member(metrics)
            for member, m in zip(job.members, per_member, strict=True):
                bad = _first_nonfinite(m)
                if bad is not None:
                    update, name = bad
                    last = ckpt.latest(job.ckpt_dir)
                    raise TrainingStopped(job.nonfinite(member.name, name, update, last))
            state = new_state
            chunks += 1
            if job.writes:
                wall = time.time() - start_wall
                rows = [metric_rows(m, wall) for m in per_member]
                for i, (member, m, r) in enumerate(zip(job.members, per_member, rows, strict=True)):
                    best = member.config.log.best_feasible
                    member.record_chunk(job.member_state(state, i) if best else None, m, r)
                if job.log.progress:
                    rate = steps_timed / seconds_timed if seconds_timed > 0 else None
                    log.info(job.progress(rows, per_member, rate))
            # a SIGINT to any process of a run stops them all after this chunk
            interrupted.raised = distributed.any_process(interrupted.raised)
            finished = job.update_of(state) >= job.n_updates
            every = job.log.checkpoint_every_chunks
            if checkpoint_after_chunk(job.save, state, interrupted, finished, chunks, every):
                exit_code = 130
                break
    except TrainingStopped as err:
        log.error(f"error: {err}")
        exit_code = 3
    except distributed.PeerLost as err:
        log.error(f"error: {err}")
        exit_code = 6
    finally:
        for member in job.members:
            member.close()
        interrupted.restore()
    if exit_code == 0 and job.update_of(state) >= job.n_updates and job.writes:
        # the finished runs' copilots as small model files for evaluate/play/study
        for i, member in enumerate(job.members):
            member.write_final_copilot(job.member_state(state, i))
    if exit_code == 0 and seconds_timed > 0:
        log.info(job.done(state, steps_timed / seconds_timed))
    return state, exit_code


def _check_processes(meta: dict, path: Path) -> None:
    """Refuse (CheckpointError) a resume with another process or device count than the
    checkpoint was written with (the env split, and so the run, would differ)."""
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
):
    """Train (or resume) into `run_dir`. Returns (final train state, exit code).

    `max_chunks` stops after that many chunks this call (tests use it to simulate a stop).
    With several processes (rsajax.training.distributed) every process calls this with the
    same arguments; process 0 alone writes the run folder.
    """
    main = distributed.is_main()
    several = distributed.process_count() > 1
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / CHECKPOINTS_DIR
    check_checkpoints(run_dir, resume)
    ckpt.git_commit()  # the commit of the code loaded now is what the run records
    if main:
        # an unwritable run folder fails here, before anything is compiled (OSError -> 5)
        run_dir.mkdir(parents=True, exist_ok=True)
    d = config_lib.derived(config)
    trainer = crppo.make_trainer(config)  # builds pilot (reads model files) before compiling
    key = jax.random.PRNGKey(config.seed)
    log.info(
        f"compiling the training program ({d.n_updates:,d} updates of {d.batch_size:,d} env "
        f"steps; {config.log.updates_per_chunk} per chunk): the first progress line follows "
        "the first chunk (on a CPU the lunar worlds' compile takes a few minutes)"
    )
    resume_update = None
    if resume:
        path = ckpt.latest(ckpt_dir)
        state, meta = ckpt.restore(path, jax.eval_shape(trainer.init, key), config)
        _check_processes(meta, path)
        resume_update = meta["update"]
        log.info(f"resumed from {path} (update {meta['update']}, {meta['env_steps']:,d} steps)")
    else:
        state = trainer.init(key)
    member = Member("run", config, run_dir)
    if main:
        member.start(resume_update)  # after restore: a refusal changes nothing

    def run_chunk(state, n):
        try:
            new_state, metrics = trainer.run_chunk(state, n)
            return new_state, {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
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

    def save(state):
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

    job = Job(
        members=[member],
        n_updates=trainer.n_updates,
        batch=d.batch_size,
        ckpt_dir=ckpt_dir,
        run_chunk=run_chunk,
        per_member=lambda metrics: [metrics],
        member_state=lambda state, i: state,
        update_of=lambda state: int(state.update),
        save=save,
        progress=lambda rows, _m, rate: format_progress(rows[0][-1], d.total_steps, rate),
        nonfinite=lambda _name, metric, update, last: (
            f"non-finite {metric} at update {update} (env step {update * d.batch_size:,d});"
            f" stopping. Last good checkpoint: {last if last else 'none'}"
        ),
        done=lambda state, rate: (
            f"done: {int(state.env_steps):,d} steps; {rate:,.0f} steps/s after compilation"
        ),
        writes=main,
    )
    return drive(job, state, max_chunks)


def device_line() -> tuple[str, bool]:
    """('gpu: NVIDIA H100 80GB HBM3 (1 device)', True) for what JAX found; True when it is
    an accelerator (the default backend is not the CPU)."""
    devices = jax.devices()
    backend = jax.default_backend()
    kind = getattr(devices[0], "device_kind", str(devices[0]))
    count = f"{len(devices)} device{'s' if len(devices) != 1 else ''}"
    return f"{backend}: {kind} ({count})", backend != "cpu"
