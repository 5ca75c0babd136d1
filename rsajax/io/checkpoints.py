"""Training checkpoints: orbax-saved train state + resolved config + versions + commit.

Layout of a run folder's checkpoints:

    checkpoints/
      update_00000040/          one checkpoint (a folder, renamed into place when complete)
        state/                  orbax StandardCheckpointHandler output: the state's leaves
        meta.json               config, update, env steps, versions, git commit, leaf
                                shapes/dtypes and a SHA-256 of every leaf's bytes
        config.yaml             the resolved config (human readable copy)
      LATEST                    name of the last good checkpoint (replaced atomically)

A checkpoint is written under a temporary name and renamed when complete, then LATEST
is replaced (os.replace), so a crash mid-save leaves the previous one in force.
`restore` refuses (CheckpointError, nothing deleted or rewritten) a checkpoint whose
leaves do not match their recorded digest (corrupt), whose structure differs from the
state the current config builds, or whose config differs from the current one in
anything but the keys a resumed run may change (total_steps, log.*, n_devices).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata as md
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from rsajax import config as config_lib

__all__ = [
    "CheckpointError",
    "RESUMABLE_KEYS",
    "save",
    "restore",
    "latest",
    "list_checkpoints",
    "versions",
    "git_commit",
]

LATEST = "LATEST"
PREFIX = "update_"
FORMAT_VERSION = 1
# keys a resumed run may change without changing what is being trained (n_devices only
# changes the order of float32 sums across devices). Keys a checkpoint predates are
# taken at their defaults (_with_defaults), not listed here.
RESUMABLE_KEYS = ("total_steps", "log", "n_devices")
_RESUMABLE_TEXT = "total_steps, log.* and n_devices"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the folder and the reason."""


def versions() -> dict[str, str]:
    """Versions of the packages a checkpoint's numbers depend on."""

    out = {"python": platform.python_version()}
    for name in ("rsajax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "brax"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "absent"
    return out


@functools.cache
def git_commit() -> str | None:
    """HEAD of the repository this package runs from, '+dirty' if it has changes; or None.

    Read once per process: the drivers (rsajax.train, rsajax.sweep) call it when they
    start, so every checkpoint and export of a run records the code the process loaded,
    even if the checkout moves on while a long run trains."""
    root = config_lib.REPO_ROOT
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if status else "")


def _leaf_table(state: Any) -> tuple[list[np.ndarray], list[dict]]:
    leaves = [np.asarray(x) for x in jax.tree.leaves(state)]
    table = [{"shape": list(x.shape), "dtype": str(x.dtype)} for x in leaves]
    return leaves, table


def _digest(leaves: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for x in leaves:
        h.update(str(x.dtype).encode())
        h.update(str(x.shape).encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _as_tree(leaves: list[np.ndarray]) -> dict:
    # orbax wants named leaves; zero-padded names keep their order
    return {f"leaf_{i:05d}": x for i, x in enumerate(leaves)}


def _checkpointer():
    """orbax's checkpointer, acting for this process alone: checkpoints hold host arrays
    (gathered first where a run spans several processes; rsajax.training.distributed), written by
    process 0 and read by each process by itself, so no orbax barrier may wait for the
    others."""

    me = jax.process_index()
    alone = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
    handler = ocp.StandardCheckpointHandler(multiprocessing_options=alone)
    return ocp, ocp.Checkpointer(handler, multiprocessing_options=alone)


def list_checkpoints(ckpt_dir: str | Path) -> list[Path]:
    """Complete checkpoints (oldest first) in a checkpoints folder."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    found = [p for p in ckpt_dir.iterdir() if p.is_dir() and p.name.startswith(PREFIX)]
    found = [p for p in found if "." not in p.name and (p / "meta.json").is_file()]
    return sorted(found, key=lambda p: p.name)


def latest(ckpt_dir: str | Path) -> Path | None:
    """The checkpoint LATEST points at, or None when there is none."""
    ckpt_dir = Path(ckpt_dir)
    pointer = ckpt_dir / LATEST
    if not pointer.is_file():
        # a kill between renaming the first checkpoint into place and writing LATEST:
        # that checkpoint is complete (meta.json is written before the rename), use it
        found = list_checkpoints(ckpt_dir)
        return found[-1] if found else None
    name = pointer.read_text().strip()
    path = ckpt_dir / name
    if not path.is_dir():
        raise CheckpointError(f"{pointer}: points at {name!r}, which does not exist")
    return path


def save(
    ckpt_dir: str | Path,
    state: Any,
    config: config_lib.TrainConfig,
    update: int,
    env_steps: int,
    extra: dict | None = None,
    keep: int = 3,
) -> Path:
    """Write one checkpoint atomically, point LATEST at it, keep the newest `keep`."""
    ckpt_dir = Path(ckpt_dir).resolve()  # orbax wants absolute paths
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    name = f"{PREFIX}{int(update):08d}"
    final = ckpt_dir / name
    # temp folders of saves that were killed (another pid) would otherwise pile up
    for stale in ckpt_dir.glob(f"{PREFIX}*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = ckpt_dir / f"{name}.tmp-{os.getpid()}"
    try:
        _write_folder(tmp, state, config, update, env_steps, extra)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # disk full etc.: leave nothing half-written
        raise
    if final.exists():  # re-saving the same update (e.g. SIGINT right after a save)
        shutil.rmtree(final)
    os.rename(tmp, final)
    pointer_tmp = ckpt_dir / f"{LATEST}.tmp-{os.getpid()}"
    try:
        pointer_tmp.write_text(name + "\n")
        os.replace(pointer_tmp, ckpt_dir / LATEST)
    finally:
        pointer_tmp.unlink(missing_ok=True)
    for old in list_checkpoints(ckpt_dir)[:-keep]:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return final


def _write_folder(tmp: Path, state, config, update: int, env_steps: int, extra) -> None:
    tmp.mkdir()
    leaves, table = _leaf_table(state)
    ocp, checkpointer = _checkpointer()
    checkpointer.save(tmp / "state", args=ocp.args.StandardSave(_as_tree(leaves)))
    meta = {
        "format": "rsajax-train-checkpoint",
        "version": FORMAT_VERSION,
        "update": int(update),
        "env_steps": int(env_steps),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": config_lib.to_dict(config),
        "versions": versions(),
        "git_commit": git_commit(),
        "leaves": table,
        "sha256": _digest(leaves),
        "extra": extra or {},
    }
    config_lib.save(config, tmp / "config.yaml")
    # meta.json last: list_checkpoints counts a folder as complete only when it has one
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def _with_defaults(saved: dict) -> dict:
    """The saved config with the fields added to TrainConfig since it was written set to
    their defaults (a default keeps the old behaviour, so such a checkpoint still
    resumes); a config this code cannot read is compared as it stands."""
    try:
        return config_lib.to_dict(config_lib.from_dict(saved))
    except config_lib.ConfigError:
        return saved


def _config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    diffs = []
    for key in sorted(set(saved) | set(current)):
        path = prefix + key
        if not prefix and key in RESUMABLE_KEYS:
            continue
        a, b = saved.get(key, "<absent>"), current.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _config_differences(a, b, path + ".")
        elif a != b:
            diffs.append(f"{path}: checkpoint {a!r}, now {b!r}")
    return diffs


def config_differences(saved: dict, current: dict) -> list[str]:
    """What differs between a checkpoint's saved config (fields it predates at their
    defaults) and the current one, outside the keys a resumed run may change."""
    return _config_differences(_with_defaults(saved), current)


def read_meta(path: str | Path) -> dict:
    """The meta.json of a checkpoint folder (CheckpointError when unreadable)."""
    path = Path(path)
    meta_path = path / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: meta.json unreadable ({err})") from err
    if not isinstance(meta, dict) or meta.get("format") != "rsajax-train-checkpoint":
        raise CheckpointError(f"checkpoint {path}: not an rsajax training checkpoint")
    for field, kind in (("config", dict), ("leaves", list), ("sha256", str), ("update", int)):
        if not isinstance(meta.get(field), kind):
            raise CheckpointError(f"checkpoint {path}: meta.json has no valid {field!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {meta.get('version')!r}, this code reads "
            f"{FORMAT_VERSION} (written by commit {meta.get('git_commit')}, now {git_commit()})"
        )
    return meta


def restore(path: str | Path, template: Any, config: config_lib.TrainConfig) -> tuple[Any, dict]:
    """Load a checkpoint into the structure of `template` (a state, or its
    `jax.eval_shape`, built by the current config); refuse corrupt or mismatched ones.
    Returns (state, meta)."""
    path = Path(path).resolve()
    meta = read_meta(path)
    diffs = config_differences(meta.get("config", {}), config_lib.to_dict(config))
    if diffs:
        raise CheckpointError(
            f"checkpoint {path} was trained with another config (only {_RESUMABLE_TEXT} "
            "may change on resume):\n  " + "\n  ".join(diffs)
        )
    template_leaves, treedef = jax.tree.flatten(template)  # arrays or ShapeDtypeStructs
    table = [{"shape": list(x.shape), "dtype": str(np.dtype(x.dtype))} for x in template_leaves]
    saved_table = meta.get("leaves")
    if table != saved_table:
        saved_table = saved_table if isinstance(saved_table, list) else []
        first = next(
            (i for i, (a, b) in enumerate(zip(saved_table, table, strict=False)) if a != b),
            min(len(saved_table), len(table)),
        )
        raise CheckpointError(
            f"checkpoint {path}: its state has another structure than this code builds "
            f"({len(saved_table)} leaves saved, {len(table)} expected; first difference at "
            f"leaf {first}: saved {saved_table[first] if first < len(saved_table) else None}, "
            f"expected {table[first] if first < len(table) else None}; written by commit "
            f"{meta.get('git_commit')}, now {git_commit()})"
        )
    ocp, checkpointer = _checkpointer()
    # host (numpy) targets: restored on this process alone, whatever devices the run spans
    abstract = _as_tree([np.zeros(tuple(t["shape"]), np.dtype(t["dtype"])) for t in table])
    try:
        restored = checkpointer.restore(path / "state", args=ocp.args.StandardRestore(abstract))
    except Exception as err:  # orbax/tensorstore raise many types for damaged files
        raise CheckpointError(f"checkpoint {path}: state unreadable ({err})") from err
    leaves = [np.asarray(restored[f"leaf_{i:05d}"]) for i in range(len(table))]
    if _digest(leaves) != meta.get("sha256"):
        raise CheckpointError(f"checkpoint {path}: state does not match its SHA-256 (corrupt)")
    if jax.process_count() > 1:
        # host arrays: every process passes the same values, which the jitted trainer
        # splits over the mesh (device arrays of one process could not span the others)
        state = jax.tree.unflatten(treedef, leaves)
    else:
        state = jax.tree.unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])
    return state, meta
