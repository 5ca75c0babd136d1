"""A trained copilot as one small model file: `python -m rsajax.export RUN [--out FILE]`.

A training checkpoint holds the whole train state (world states, pilot state and
optimiser moments of thousands of envs: megabytes, and orbax's folder layout). What
evaluation, play and the study need is the copilot's policy and value networks, so a
run's copilot is exported as a project model file (`rsajax.io.model_files`, kind
`copilot`, about 0.2 MB) whose header records the world, the training config, the
env steps, the multiplier and the code version. `rsajax.train` writes
`RUN/copilot.npz` when a run finishes; this command exports any checkpoint of a run
(the latest by default), e.g. one copied back from a GPU machine.

    python -m rsajax.export runs/lunar_noisy                      # -> runs/lunar_noisy/copilot.npz
    python -m rsajax.export runs/lunar_noisy --out my_copilot.npz
    python -m rsajax.export runs/lunar_3x3      # a sweep: RUN/<run>/copilot.npz for each run
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax

from rsajax import config as config_lib
from rsajax.io import checkpoints as ckpt
from rsajax.models.copilot import write_copilot
from rsajax.training import crppo
from rsajax.training.run_folder import CHECKPOINTS_DIR, COPILOT_FILE


class ExportError(RuntimeError):
    """A run or checkpoint that cannot be exported; the message names it and why."""


def restore_run(run_dir: str | Path, checkpoint: str | Path | None = None) -> tuple[Any, Any, Path]:
    """(config, train state, checkpoint folder) of a run's latest (or given) checkpoint.

    The config is the one the checkpoint records (its meta), so the state is rebuilt
    exactly as it was trained (world, pilot, env count) without compiling anything."""

    run_dir = Path(run_dir)
    if checkpoint is None:
        if not run_dir.is_dir():
            raise ExportError(f"{run_dir}: no such run folder")
        path = ckpt.latest(run_dir / CHECKPOINTS_DIR)
        if path is None:
            raise ExportError(f"{run_dir}: holds no complete checkpoint under checkpoints/")
    else:
        path = Path(checkpoint)
    try:
        config = config_lib.from_dict(ckpt.read_meta(path)["config"])
    except (ckpt.CheckpointError, config_lib.ConfigError) as error:
        raise ExportError(f"{path}: no usable config in the checkpoint ({error})") from error
    trainer = crppo.make_trainer(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(config.seed))
    try:
        state, _ = ckpt.restore(path, template, config)
    except ckpt.CheckpointError as error:
        raise ExportError(str(error)) from error
    return config, state, path


def export_run(
    run_dir: str | Path, out: str | Path | None = None, checkpoint: str | Path | None = None
) -> Path:
    """Export a run's copilot; returns the file written (default RUN/copilot.npz)."""
    config, state, path = restore_run(run_dir, checkpoint)
    out = Path(run_dir) / COPILOT_FILE if out is None else Path(out)
    return write_copilot(out, config, state, {"checkpoint": path.name})
