"""`python -m rsajax.sweep`: several copilots (presets x seeds) in one vmapped, jitted call.

    python -m rsajax.sweep --config configs/sweep_lunar_3x3.yaml --run-dir runs/sweep \\
        [--set total_steps=1e6] [--resume]

A sweep file (`rsajax.config.SweepConfig`) names member presets and seeds. The members
may differ only in `rsajax.config.SWEEPABLE_KEYS` (the pilot, the threshold d, the
learning rates, the entropy coefficient, the seed): those live in each member's train
state (`rsajax.training.spec.Hyper`) and the pilots sit behind one union pilot
(`rsajax.pilots.surrogates.union`), so a single compile of the trainer is vmapped over all of
them and every update of every member runs in one jitted chunk. Under the vmap each
step evaluates every distinct pilot and selects each member's: a few MLPs more per step
against the world's cost.

Each member's result equals the same preset trained alone with `rsajax.train` (same
seed, same data order), to float32 rounding: vmapping changes how XLA batches the sums
(tests/test_sweep.py: metrics, params and world states within 1e-5 after 4 updates).

Run folder:

    RUN/sweep.yaml          the sweep file as resolved: members, seeds and each run's config
    RUN/checkpoints/        the stacked train state of all runs (rsajax.io.checkpoints)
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

import yaml

from rsajax import config as config_lib
from rsajax.console import to_console
from rsajax.train import exit_code_of
from rsajax.training.sweep import _sweep_record, run_sweep

__all__ = ["main"]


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
    to_console()
    args = _parser().parse_args(argv)

    def call() -> int:
        sweep, runs = config_lib.load_sweep(args.config, args.set)
        if args.print_config:
            print(yaml.safe_dump(_sweep_record(sweep, runs), sort_keys=False))
            return 0
        part = (args.process_index, args.process_count)
        return run_sweep(sweep, runs, args.run_dir, resume=args.resume, part=part)[1]

    return exit_code_of(call)


if __name__ == "__main__":
    sys.exit(main())
