"""The run folder: its file names and everything the drivers write into it.

    RUN/config.yaml           the resolved config
    RUN/metrics.jsonl         one JSON line per update (`write_metric_rows`)
    RUN/tb/                   TensorBoard events (`log.tensorboard`)
    RUN/checkpoints/          orbax checkpoints (rsajax.io.checkpoints)
    RUN/copilot.npz           the finished run's copilot (rsajax.models.copilot's file)
    RUN/copilot_best.npz      the best feasible copilot so far, and its record
    RUN/best_feasible.json    (`keep_if_best`, with `log.best_feasible`)

A sweep's folder holds RUN/sweep.yaml and RUN/checkpoints/ (the stacked state of its
runs) and one such folder per run, RUN/<preset>_s<seed>/, without checkpoints.
`Member` is one run's folder as the driver (rsajax.training.driver) keeps it: a single
run is a sweep of one whose member folder is RUN itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rsajax import config as config_lib
from rsajax.io import checkpoints as ckpt
from rsajax.io.atomic import write_atomically
from rsajax.models.copilot import write_copilot

__all__ = [
    "CONFIG_FILE",
    "METRICS_FILE",
    "TB_DIR",
    "CHECKPOINTS_DIR",
    "COPILOT_FILE",
    "BEST_COPILOT_FILE",
    "BEST_FEASIBLE_FILE",
    "SWEEP_FILE",
    "Member",
    "best_feasible_candidate",
    "write_metric_rows",
    "check_checkpoints",
    "checkpoint_dir",
    "part_dirs",
]

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"
CHECKPOINTS_DIR = "checkpoints"
COPILOT_FILE = "copilot.npz"
BEST_COPILOT_FILE = "copilot_best.npz"
BEST_FEASIBLE_FILE = "best_feasible.json"
SWEEP_FILE = "sweep.yaml"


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


def read_best(path: Path) -> dict | None:
    """A run's best-feasible record (None when it has none); CheckpointError when it is
    unreadable: refused rather than restarted, a fresh record could replace the kept
    copilot with a worse one."""
    if not path.is_file():
        return None
    try:
        best = json.loads(path.read_text())
        float(best["residual_norm"])
        return best
    except (ValueError, KeyError, TypeError) as err:
        raise ckpt.CheckpointError(
            f"{path}: unreadable best-feasible record ({err!r}); fix or move it (and "
            f"{BEST_COPILOT_FILE} beside it) away to resume"
        ) from err


def write_metric_rows(folder: Path, rows: list[dict], writer=None) -> None:
    """Append one JSON line per update to FOLDER/metrics.jsonl (and the TensorBoard writer)."""
    with (folder / METRICS_FILE).open("a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    if writer is not None:
        for row in rows:
            for k, v in row.items():
                if k not in ("update", "env_steps", "wall_s"):
                    writer.add_scalar(f"train/{k}", v, row["env_steps"])
        writer.flush()


def truncate_metrics(path: Path, last_update: int) -> None:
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
    write_atomically(path, "".join(x + "\n" for x in kept))


def checkpoint_dir(run_dir: str | Path, part: tuple[int, int] = (0, 1)) -> Path:
    """RUN/checkpoints for a run or a sweep trained by one process,
    RUN/checkpoints/part_I_of_N for process I of N of a sweep split over processes."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    return root if part[1] == 1 else root / f"part_{part[0]}_of_{part[1]}"


def part_dirs(run_dir: Path) -> list[Path]:
    """The checkpoint folders of a sweep's parts (none unless split over processes)."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    return sorted(root.glob("part_*_of_*")) if root.is_dir() else []


def check_checkpoints(run_dir: Path, resume: bool, part: tuple[int, int] = (0, 1)) -> None:
    """Refuse (CheckpointError), before anything is built or written, a fresh start over
    any checkpoint of RUN, a resume without one in this process's checkpoint folder
    (`checkpoint_dir`), and a resume of a sweep with another process count than it was
    trained with."""
    single = ckpt.list_checkpoints(run_dir / CHECKPOINTS_DIR)
    parts = [p for p in part_dirs(run_dir) if ckpt.list_checkpoints(p)]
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


class Member:
    """One run's folder: `start` prepares it (a fresh start removes what an earlier start
    left, a resume drops the metric lines after its checkpoint and reads the best
    record), then the driver appends metrics, keeps the best feasible copilot and writes
    the final copilot."""

    def __init__(self, name: str, config: config_lib.TrainConfig, folder: str | Path):
        self.name = name
        self.config = config
        self.folder = Path(folder)
        self.best: dict | None = None
        self.writer = None

    def start(self, resume_update: int | None) -> None:
        """Prepare the folder; `resume_update` is the update of the checkpoint a resumed
        run continues from, None for a fresh start."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if resume_update is None:
            for stale in (METRICS_FILE, BEST_FEASIBLE_FILE, BEST_COPILOT_FILE):
                (self.folder / stale).unlink(missing_ok=True)
        else:
            # a resumed run compares against what it found before the stop; replayed
            # chunks reproduce the same candidates, so nothing is found twice
            self.best = read_best(self.folder / BEST_FEASIBLE_FILE)
            truncate_metrics(self.folder / METRICS_FILE, resume_update)
        config_lib.save(self.config, self.folder / CONFIG_FILE)

    def open_writer(self) -> None:
        if self.config.log.tensorboard:
            # optional: the GPU hosts' images lack tensorboardX, and runs there set
            # log.tensorboard=false rather than carry its wheel (benchmarks/device/)
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(self.folder / TB_DIR))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def record_chunk(self, state, metrics: dict[str, np.ndarray], rows: list[dict]) -> None:
        """Append the chunk's metric rows and keep its copilot if it is the best feasible
        one so far (`best_feasible_candidate`, less residual is better)."""
        write_metric_rows(self.folder, rows, self.writer)
        if not self.config.log.best_feasible:
            return
        candidate = best_feasible_candidate(metrics, self.config.lagrange.threshold)
        if candidate is None or (
            self.best is not None and not candidate["residual_norm"] < self.best["residual_norm"]
        ):
            return
        write_copilot(
            self.folder / BEST_COPILOT_FILE,
            self.config,
            state,
            extra={"selected": "best_feasible", "best_feasible": candidate},
            replace=True,
        )
        write_atomically(self.folder / BEST_FEASIBLE_FILE, json.dumps(candidate, indent=1) + "\n")
        self.best = candidate

    def write_final_copilot(self, state) -> Path:
        return write_copilot(self.folder / COPILOT_FILE, self.config, state, replace=True)
