"""`python -m rsajax.export RUN [--out FILE] [--checkpoint DIR]`: a run's (or every run of a
sweep's) copilot as a model file (rsajax.training.export).
"""

from __future__ import annotations

import argparse
import sys

from rsajax.config import ConfigError
from rsajax.console import to_console
from rsajax.io.model_files import ModelFileError
from rsajax.training.export import ExportError, export_run
from rsajax.training.run_folder import COPILOT_FILE
from rsajax.training.sweep import export_sweep, is_sweep_folder


def main(argv=None) -> int:
    to_console()
    ap = argparse.ArgumentParser(
        prog="python -m rsajax.export",
        description="Export a trained copilot as a model file.",
    )
    ap.add_argument("run_dir", help="a training run folder (python -m rsajax.train --run-dir)")
    ap.add_argument("--out", default=None, help=f"model file to write (default RUN/{COPILOT_FILE})")
    ap.add_argument("--checkpoint", default=None, help="a checkpoint folder (default: latest)")
    args = ap.parse_args(argv)
    try:
        if is_sweep_folder(args.run_dir):
            if args.out or args.checkpoint:
                raise ExportError(
                    f"{args.run_dir} is a sweep: its runs' copilots go to RUN/<run>/"
                    f"{COPILOT_FILE} from the latest checkpoint (no --out, --checkpoint)"
                )
            written = export_sweep(args.run_dir)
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
