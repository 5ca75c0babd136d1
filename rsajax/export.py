"""A trained copilot as one small model file: `python -m rsajax.export RUN [--out FILE]`.

A training checkpoint holds the whole train state (world states, pilot state and
optimiser moments of thousands of envs: megabytes, and orbax's folder layout). What
evaluation, play and the study need is the copilot's policy and value networks, so a
run's copilot is exported as a project model file (`rsajax.checkpoint_io`, kind
`copilot`, about 0.2 MB) whose header records the world, the training config, the
env steps, the multiplier and the code version. `rsajax.train` writes
`RUN/copilot.npz` when a run finishes; this command exports any checkpoint of a run
(the latest by default), e.g. one copied back from a GPU machine.

    python -m rsajax.export runs/lunar_noisy                      # -> runs/lunar_noisy/copilot.npz
    python -m rsajax.export runs/lunar_noisy --out models/copilots/lunar_noisy.npz
    python -m rsajax.export runs/lunar_3x3      # a sweep: RUN/<run>/copilot.npz for each run
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

COPILOT_FILE = "copilot.npz"


class ExportError(RuntimeError):
    """A run or checkpoint that cannot be exported; the message names it and why."""


def copilot_header(config, state, extra: dict | None = None) -> dict:
    """The model-file header of the copilot in train `state` trained with `config`."""
    from rsajax import checkpoint as ckpt
    from rsajax import config as config_lib
    from rsajax.copilot import to_model_layout, world_family

    lam = float(np.logaddexp(0.0, float(np.asarray(state.lambda_param))))  # softplus
    layout = to_model_layout(state.copilot)
    header = {
        "kind": "copilot",
        "world": world_family(config.env.name),
        "trained_in": config.env.name,
        # the copilot's input layout: the goal entries are among its inputs or not
        "full_obs": bool(layout.full_obs),
        "env_steps": int(np.asarray(state.env_steps)),
        "update": int(np.asarray(state.update)),
        "lambda": lam,
        "config": config_lib.to_dict(config),
        "git_commit": ckpt.git_commit(),
        "versions": ckpt.versions(),
    }
    header.update(extra or {})
    return header


def write_copilot(
    path: str | Path, config, state, extra: dict | None = None, replace: bool = False
) -> Path:
    """Write the copilot of train `state` to model file `path`.

    Refuses to overwrite unless `replace` (the training driver's own RUN/copilot.npz,
    replaced atomically so a reader never sees half a file)."""
    import jax

    from rsajax.checkpoint_io import save_model
    from rsajax.copilot import to_model_layout

    # only what the file holds comes to the host: the copilot and three scalars, all
    # replicated (the env-batched state may be split over several processes' devices)
    host = state.replace(
        copilot=jax.device_get(state.copilot),
        lambda_param=np.asarray(state.lambda_param),
        env_steps=np.asarray(state.env_steps),
        update=np.asarray(state.update),
    )
    layout = to_model_layout(host.copilot)  # a closed goal gate: the goal rows dropped
    trees = {
        "policy": jax.tree.map(np.asarray, layout.policy),
        "value": jax.tree.map(np.asarray, layout.value),
    }
    header = copilot_header(config, host, extra)
    path = Path(path)
    if not replace:
        return save_model(path, header, trees)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.npz")
    tmp.unlink(missing_ok=True)
    save_model(tmp, header, trees)
    os.replace(tmp, path)
    return path


def restore_run(run_dir: str | Path, checkpoint: str | Path | None = None) -> tuple[Any, Any, Path]:
    """(config, train state, checkpoint folder) of a run's latest (or given) checkpoint.

    The config is the one saved beside the checkpoint, so the state is rebuilt exactly
    as it was trained (world, pilot, env count) without compiling anything."""
    import jax

    from rsajax import checkpoint as ckpt
    from rsajax import config as config_lib
    from rsajax import crppo

    run_dir = Path(run_dir)
    if checkpoint is None:
        if not run_dir.is_dir():
            raise ExportError(f"{run_dir}: no such run folder")
        path = ckpt.latest(run_dir / "checkpoints")
        if path is None:
            raise ExportError(f"{run_dir}: holds no complete checkpoint under checkpoints/")
    else:
        path = Path(checkpoint)
    config_path = path / "config.yaml"
    if not config_path.is_file():
        raise ExportError(f"{path}: no config.yaml beside the checkpoint")
    config = config_lib.load(config_path)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m rsajax.export", description=__doc__.splitlines()[0]
    )
    ap.add_argument("run_dir", help="a training run folder (python -m rsajax.train --run-dir)")
    ap.add_argument("--out", default=None, help=f"model file to write (default RUN/{COPILOT_FILE})")
    ap.add_argument("--checkpoint", default=None, help="a checkpoint folder (default: latest)")
    args = ap.parse_args(argv)
    from rsajax import sweep
    from rsajax.checkpoint_io import ModelFileError
    from rsajax.config import ConfigError

    try:
        if sweep.is_sweep_folder(args.run_dir):
            if args.out or args.checkpoint:
                raise ExportError(
                    f"{args.run_dir} is a sweep: its runs' copilots go to RUN/<run>/"
                    f"{COPILOT_FILE} from the latest checkpoint (no --out, --checkpoint)"
                )
            written = sweep.export_sweep(args.run_dir)
        else:
            written = [export_run(args.run_dir, args.out, args.checkpoint)]
    except (ExportError, ModelFileError, ConfigError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
