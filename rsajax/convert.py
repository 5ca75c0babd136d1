"""`python -m rsajax.convert SRC_DIR DST_DIR`: the paper's release models as the project's
model files (the conversion: rsajax.io.convert).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rsajax.console import to_console
from rsajax.io import torch_pickle
from rsajax.io.convert import ConvertError, convert_release

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    to_console()
    parser = argparse.ArgumentParser(
        prog="python -m rsajax.convert",
        description="Convert the paper's release models (.pt) into rsajax .npz model files.",
    )
    parser.add_argument("src", type=Path, help="release folder (ppo/models)")
    parser.add_argument("dst", type=Path, help="new, empty output folder")
    args = parser.parse_args(argv)
    try:
        manifest = convert_release(args.src, args.dst)
    except (ConvertError, torch_pickle.CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for entry in manifest["models"]:
        print(f"{entry['file']:<28} {entry['kind']:<13} {entry['world']:<6} <- {entry['source']}")
    print(f"wrote {len(manifest['models'])} models and manifest.json to {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
