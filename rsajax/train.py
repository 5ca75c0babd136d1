"""`python -m rsajax.train`: train a copilot with constrained residual PPO.

    python -m rsajax.train --config configs/lunar_default.yaml --run-dir runs/demo \\
        [--set total_steps=1000000 --set ppo.lr=3e-4] [--resume]

The driver runs jitted chunks of `log.updates_per_chunk` updates (rsajax.training.crppo) and,
between chunks, prints a progress line, appends one JSON line per update to
`metrics.jsonl`, writes TensorBoard events (`tb/`) and, every
`log.checkpoint_every_chunks` chunks and at the end, a checkpoint (rsajax.io.checkpoints).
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
  host or GPU; rsajax.training.distributed) train one run over all their devices; process 0 writes
  the run folder. A process that dies makes the others exit with code 6, naming the last
  good checkpoint; a resume needs the same process and device counts.
- Config problems exit with code 2 before anything is compiled; an unusable checkpoint
  with 4; an I/O error (unwritable run folder, disk full) with 5, keeping the last good
  checkpoint.
"""

from __future__ import annotations

import argparse
import os
import sys

import yaml

from rsajax import config as config_lib
from rsajax.console import to_console
from rsajax.io.checkpoints import CheckpointError
from rsajax.training import distributed
from rsajax.training.driver import device_line, run

__all__ = ["main"]


DEFAULT_CONFIG = config_lib.REPO_ROOT / "configs" / "lunar_default.yaml"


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


def _start_processes(args) -> int:
    """jax.distributed for --coordinator/--num-processes/--process-id (or the RSAJAX_*
    variables, or --distributed); the process count (1 when alone)."""

    distributed.initialize(
        args.coordinator,
        args.num_processes,
        args.process_id,
        auto=args.distributed,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )
    return distributed.process_count()


def main(argv: list[str] | None = None) -> int:
    to_console()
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
