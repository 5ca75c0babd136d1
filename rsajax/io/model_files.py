"""The project's model-file format: one ``.npz`` per model, no pickle.

A model file holds flattened parameter arrays (``"<tree>/<path>/<leaf>"``, e.g.
``"policy/params/fc1/kernel"``) and one ``"__header__"`` entry: UTF-8 JSON bytes stored as a
``uint8`` array, so the file loads with ``np.load(..., allow_pickle=False)``. The header says
what the model is::

    {"format": "rsajax-model", "version": 1, "kind": "bc_pilot", "world": "lunar",
     "layout": {"policy": {"module": "GaussianPolicy", "in_size": 9, ...}},
     "obs_normalisation": {"mean": [...], "std": [...], "note": "..."}, ...}

Files are written atomically (temp file, fsync, rename) and never overwritten. Training-run
checkpoints live elsewhere (:mod:`rsajax.io.checkpoints`); this is for finished models.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from rsajax.io.atomic import write_atomically

__all__ = ["FORMAT", "VERSION", "ModelFileError", "save_model", "load_model"]

FORMAT = "rsajax-model"
VERSION = 1
_HEADER = "__header__"


class ModelFileError(ValueError):
    """A model file is missing, malformed, or not the kind of model asked for."""


def _flatten(tree: Any, prefix: str, out: dict[str, np.ndarray]) -> None:
    if isinstance(tree, dict):
        if not tree:
            raise ModelFileError(f"empty sub-tree at {prefix!r}")
        for key, value in tree.items():
            if not isinstance(key, str) or not key or "/" in key:
                raise ModelFileError(f"parameter key {key!r} under {prefix!r} is not a plain name")
            _flatten(value, f"{prefix}/{key}", out)
    else:
        array = np.asarray(tree)
        if array.dtype.kind != "f":
            raise ModelFileError(f"{prefix} has dtype {array.dtype}, expected floats")
        out[prefix] = array.astype(np.float32)


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    trees: dict = {}
    for key, value in flat.items():
        node = trees
        *parents, leaf = key.split("/")
        for name in parents:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ModelFileError(f"parameter {key!r} collides with a leaf")
        node[leaf] = value
    return trees


def save_model(
    path: str | os.PathLike, header: dict, trees: dict[str, Any], overwrite: bool = False
) -> Path:
    """Write ``trees`` (name -> nested dict of arrays) and ``header`` to a new ``.npz`` file
    (atomically: rsajax.io.atomic; with ``overwrite`` it replaces an existing one).

    ``header`` must hold ``kind``; ``format`` and ``version`` are added. Refuses to overwrite
    an existing file. Returns the path written.
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ModelFileError(f"{path}: model files end in .npz")
    if path.exists() and not overwrite:
        raise ModelFileError(f"{path}: already exists; refusing to overwrite it")
    if "kind" not in header:
        raise ModelFileError(f"{path}: header needs a 'kind'")
    full_header = {"format": FORMAT, "version": VERSION, **header}
    flat: dict[str, np.ndarray] = {}
    for name, tree in trees.items():
        if not name or "/" in name or name == _HEADER:
            raise ModelFileError(f"{path}: bad tree name {name!r}")
        _flatten(tree, name, flat)
    header_bytes = json.dumps(full_header, sort_keys=True).encode("utf-8")
    flat[_HEADER] = np.frombuffer(header_bytes, dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        # without `overwrite` the write fails if the target appeared meanwhile
        return write_atomically(path, lambda f: np.savez(f, **flat), overwrite=overwrite)
    except FileExistsError:
        raise ModelFileError(f"{path}: already exists; refusing to overwrite it") from None


# What reading a damaged .npz can raise: zipfile reports a cut or garbled archive as
# BadZipFile/EOFError/OSError/ValueError, an unknown compression method as
# NotImplementedError, an "encrypted" member flag as RuntimeError, a member listed but
# unreadable as KeyError. Every reader of the project's archives turns these into its own
# error type naming the file.
DAMAGED_ARCHIVE_ERRORS = (
    OSError,
    ValueError,
    EOFError,
    zipfile.BadZipFile,
    KeyError,
    NotImplementedError,
    RuntimeError,
)


def load_model(path: str | os.PathLike, kind: str | None = None) -> tuple[dict, dict]:
    """Read a model file -> ``(header, trees)``; with ``kind``, check the header's kind."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        # a bare .npy under a model's name loads as an array, not an archive
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ModelFileError(f"{path}: a bare array, not an rsajax model archive")
        with data:
            flat = {key: data[key] for key in data.files}
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such model file") from None
    except DAMAGED_ARCHIVE_ERRORS as exc:
        raise ModelFileError(f"{path}: not a readable model file ({exc})") from None
    if _HEADER not in flat:
        raise ModelFileError(f"{path}: no {_HEADER} entry; not an rsajax model file")
    try:
        header = json.loads(flat.pop(_HEADER).astype(np.uint8).tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{path}: unreadable header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFileError(f"{path}: header does not name the {FORMAT} format")
    if header.get("version") != VERSION:
        raise ModelFileError(
            f"{path}: model format version {header.get('version')!r}, this code reads {VERSION}"
        )
    if kind is not None and header.get("kind") != kind:
        raise ModelFileError(f"{path}: holds a {header.get('kind')!r} model, expected {kind!r}")
    for key, value in flat.items():
        if value.dtype != np.float32:
            raise ModelFileError(f"{path}: {key} has dtype {value.dtype}, expected float32")
    return header, _unflatten(flat)
