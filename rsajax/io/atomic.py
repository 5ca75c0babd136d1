"""The one atomic write: a file appears whole or not at all.

Every file the project writes for later reading (configs, model files, demonstrations,
best-feasible records, manifests, gamepad mappings, study assignments, checkpoint
pointers) goes through `write_atomically`: the content goes to a temp file beside the
target (its name carries the process id, so processes writing the same file never share
one), is flushed to disk, and is then renamed over the target, or, with
`overwrite=False`, linked to it, which fails rather than replace a file that appeared
meanwhile. A kill or a full disk mid-write leaves the old file (or none) and no temp file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["write_atomically", "fsync_dir"]


def write_atomically(
    path: str | os.PathLike,
    data: bytes | str | Callable[[BinaryIO], None],
    *,
    overwrite: bool = True,
) -> Path:
    """Write `data` (bytes, text as UTF-8, or a function that writes into a binary file)
    to `path` atomically; returns the path. With `overwrite=False` an existing `path`
    raises FileExistsError and is left as it is. The file is readable by all (0644)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent
    )
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(data, str):
                f.write(data.encode("utf-8"))
            elif isinstance(data, bytes | bytearray):
                f.write(data)
            else:
                data(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; these files are meant to be shared
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)  # FileExistsError if the target exists: nothing replaced
    finally:
        with contextlib.suppress(FileNotFoundError):  # gone after a successful rename
            os.unlink(tmp)
    fsync_dir(path.parent)
    return path


def fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
