"""Training checkpoints: orbax-saved train state + resolved config + versions + commit.

orbax's `CheckpointManager` keeps them: it writes each checkpoint under a temporary
name and renames it into place when complete (a crash mid-save leaves the previous
one in force), keeps the newest `keep` and finds the latest complete one. Layout:

    checkpoints/
      update_00000040/          one checkpoint (step 40: the update it was taken after)
        state/                  orbax StandardCheckpointHandler output: the state's leaves
        meta/meta.json          config, update, env steps, versions, git commit, leaf
                                shapes/dtypes and a SHA-256 of every leaf's bytes
        _CHECKPOINT_METADATA    orbax's own record of the step

`restore` refuses (CheckpointError, nothing deleted or rewritten) a checkpoint whose
leaves do not match their recorded digest (corrupt), whose structure differs from the
state the current config builds, or whose config differs from the current one in
anything but the keys a resumed run may change (total_steps, log.*, n_devices).
Checkpoints hold host arrays (gathered first where a run spans several processes;
rsajax.training.distributed), written by process 0 and read by each process by itself,
so every orbax object here acts for its own process alone: no barrier waits for others.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata as md
import json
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

PREFIX = "update_"
META_FILE = "meta.json"
FORMAT_VERSION = 2  # written; 1 (meta.json beside state/, a LATEST file) is still read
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


def _alone() -> ocp.options.MultiprocessingOptions:
    me = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})


def _manager(ckpt_dir: Path, keep: int | None = None) -> ocp.CheckpointManager:
    """orbax's manager of a checkpoints folder, for this process alone. With `keep` it
    writes (creating the folder first, keeping the newest `keep`, clearing the temp folders
    of killed saves); without, it only reads."""
    alone = _alone()
    if keep is not None:
        # the folder is made here, not by orbax: orbax-checkpoint 0.11.20 and older
        # refuse create=True together with active_processes ("Please create the root
        # directory yourself"), so a writer built that way dies at its first save
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        step_prefix=PREFIX.rstrip("_"),
        step_format_fixed_length=8,
        create=False,
        # a reader never saves; not read_only, whose warnings would reach the console
        cleanup_tmp_directories=keep is not None,
        enable_async_checkpointing=False,
        save_root_metadata=False,
        multiprocessing_options=alone,
    )
    handlers = {
        "state": ocp.StandardCheckpointHandler(multiprocessing_options=alone),
        "meta": ocp.JsonCheckpointHandler(filename=META_FILE, multiprocessing_options=alone),
    }
    return ocp.CheckpointManager(ckpt_dir.resolve(), options=options, item_handlers=handlers)


def _step_dir(ckpt_dir: Path, step: int) -> Path:
    return Path(ckpt_dir) / f"{PREFIX}{int(step):08d}"


def list_checkpoints(ckpt_dir: str | Path) -> list[Path]:
    """Complete checkpoints (oldest first) in a checkpoints folder."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    manager = _manager(ckpt_dir)
    try:
        return [_step_dir(ckpt_dir, step) for step in sorted(manager.all_steps())]
    finally:
        manager.close()


def latest(ckpt_dir: str | Path) -> Path | None:
    """The latest complete checkpoint, or None when there is none."""
    found = list_checkpoints(ckpt_dir)
    return found[-1] if found else None


def save(
    ckpt_dir: str | Path,
    state: Any,
    config: config_lib.TrainConfig,
    update: int,
    env_steps: int,
    extra: dict | None = None,
    keep: int = 3,
) -> Path:
    """Write the checkpoint of `update` (orbax: atomically; the newest `keep` are kept).
    A checkpoint of that update already there (SIGINT right after a save) is the same
    state and is kept as it is."""
    ckpt_dir = Path(ckpt_dir)
    leaves, table = _leaf_table(state)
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
    manager = _manager(ckpt_dir, keep)
    try:
        if int(update) not in manager.all_steps():
            args = ocp.args.Composite(
                state=ocp.args.StandardSave(_as_tree(leaves)), meta=ocp.args.JsonSave(meta)
            )
            manager.save(int(update), args=args, force=True)
            manager.wait_until_finished()
    except BaseException:
        # disk full etc.: leave no half-written folder (orbax clears it only at the next
        # save, and a resume must not meet it first)
        for tmp in ckpt_dir.glob(f"{PREFIX}{int(update):08d}.*"):
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        manager.close()
    return _step_dir(ckpt_dir, update)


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


def _is_version_1(path: Path) -> bool:
    """A checkpoint in the layout before orbax's CheckpointManager: meta.json beside
    state/ (and a LATEST file in the folder above). Still read, so runs started before
    the change resume and export; new checkpoints are always written as version 2."""
    return not (path / "meta" / META_FILE).exists() and (path / META_FILE).exists()


def read_meta(path: str | Path) -> dict:
    """The meta.json of a checkpoint folder (CheckpointError when unreadable)."""
    path = Path(path)
    version_1 = _is_version_1(path)
    meta_path = path / META_FILE if version_1 else path / "meta" / META_FILE
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: meta.json unreadable ({err})") from err
    if not isinstance(meta, dict) or meta.get("format") != "rsajax-train-checkpoint":
        raise CheckpointError(f"checkpoint {path}: not an rsajax training checkpoint")
    for field, kind in (("config", dict), ("leaves", list), ("sha256", str), ("update", int)):
        if not isinstance(meta.get(field), kind):
            raise CheckpointError(f"checkpoint {path}: meta.json has no valid {field!r}")
    if meta.get("version") != (1 if version_1 else FORMAT_VERSION):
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
    # host (numpy) targets: restored on this process alone, whatever devices the run spans
    abstract = _as_tree([np.zeros(tuple(t["shape"]), np.dtype(t["dtype"])) for t in table])
    try:
        if meta["version"] == 1:  # state/ is a StandardCheckpointHandler folder of its own
            with ocp.StandardCheckpointer(multiprocessing_options=_alone()) as reader:
                restored = reader.restore(path / "state", abstract)
        else:
            manager = _manager(path.parent)
            try:
                args = ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
                restored = manager.restore(int(meta["update"]), args=args)["state"]
            finally:
                manager.close()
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
