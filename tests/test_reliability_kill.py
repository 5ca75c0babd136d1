"""Kill `python -m rsajax.train` (SIGKILL, SIGINT) at chosen points and resume it.

Every scenario trains the same tiny affine config (8 updates, a checkpoint every 2) in
subprocesses and asserts that, after the kill and a resume (or a fresh restart when no
checkpoint was reached), the final train state (every leaf, bit for bit) and every line of
metrics.jsonl equal those of one uninterrupted run with the same seed, and that the run
folder stays usable at the moment of the kill.

Kill points are made deterministic by a small wrapper (below, run with `python -c`) that
only slows the real code down: RELIABILITY_PRE_SAVE_SLEEP sleeps before each checkpoint
(the metrics of the chunk are already on disk, the checkpoint is not), and
RELIABILITY_MID_SAVE_SLEEP sleeps inside orbax's save, after the state and the meta are
in its temporary folder and before that is renamed into place. The production code has
no test hooks.

The processes share a JAX persistent compilation cache (one compile, then ~15 s per
process on the shared 2-core machine); all tests here are slow.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rsajax.io import checkpoints as ckpt

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]

SETTINGS = TINY_AFFINE + [
    "log.checkpoint_every_chunks=2",
    "log.keep_checkpoints=2",
    "log.tensorboard=false",
    "total_steps=512",  # 8 updates of 64 steps
]
N_UPDATES = 8
TMP = ".orbax-checkpoint-tmp"  # the suffix of orbax's temporary checkpoint folders

WRAPPER = r"""
import os, sys, time
import orbax.checkpoint as ocp
from rsajax.io import checkpoints as ck
pre = float(os.environ.get("RELIABILITY_PRE_SAVE_SLEEP", "0"))
mid = float(os.environ.get("RELIABILITY_MID_SAVE_SLEEP", "0"))
real_save, real_finalize = ck.save, ocp.CompositeCheckpointHandler.finalize
def save(*args, **kwargs):
    time.sleep(pre)
    return real_save(*args, **kwargs)
def finalize(self, directory):  # every item written, the folder not yet renamed
    time.sleep(mid)
    return real_finalize(self, directory)
ck.save, ocp.CompositeCheckpointHandler.finalize = save, finalize
from rsajax import train
sys.exit(train.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


def start(run_dir: Path, cache: Path, resume=False, pre_sleep=0.0, mid_sleep=0.0):
    preset = str(REPO / "configs" / "affine_test.yaml")  # explicit: the CLI default may change
    argv = [sys.executable, "-c", WRAPPER, "--config", preset, "--run-dir", str(run_dir)]
    for item in SETTINGS:
        argv += ["--set", item]
    if resume:
        argv.append("--resume")
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        RELIABILITY_PRE_SAVE_SLEEP=str(pre_sleep),
        RELIABILITY_MID_SAVE_SLEEP=str(mid_sleep),
    )
    return subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc, timeout=400):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def wait_for(proc, predicate, what: str, timeout=400.0):
    """Poll every 5 ms until predicate() holds; fail if the process ends first."""
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def kill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL


def latest_name(run_dir: Path) -> str | None:
    """The newest checkpoint renamed into place (orbax renames a folder only when it is
    complete); read from the file system directly, as it is polled every 5 ms."""
    folder = run_dir / "checkpoints"
    names = [p.name for p in folder.glob("update_*")] if folder.is_dir() else []
    names = sorted(n for n in names if re.fullmatch(r"update_\d{8}", n))
    return names[-1] if names else None


def metric_lines(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    return path.read_text().count("\n") if path.is_file() else 0


def metric_rows(run_dir: Path) -> list[dict]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("wall_s")
    return rows


def final_leaves(run_dir: Path):
    """The leaves of the last checkpoint, restored without building a trainer."""
    path = ckpt.latest(run_dir / "checkpoints")
    meta = ckpt.read_meta(path)
    import jax

    template = [
        jax.ShapeDtypeStruct(tuple(t["shape"]), np.dtype(t["dtype"])) for t in meta["leaves"]
    ]
    from rsajax import config as C

    state, meta = ckpt.restore(path, template, C.from_dict(meta["config"]))
    return meta, [np.asarray(x) for x in state]


def assert_usable(run_dir: Path):
    """At any kill point: the latest checkpoint (if any) is complete and its digest holds."""
    path = ckpt.latest(run_dir / "checkpoints")
    if path is not None:
        final_leaves(run_dir)  # raises CheckpointError on damage
        names = [p.name for p in ckpt.list_checkpoints(run_dir / "checkpoints")]
        assert path.name in names


def resume_to_end(run_dir: Path, cache: Path):
    resume = ckpt.latest(run_dir / "checkpoints") is not None
    code, out, err = finish(start(run_dir, cache, resume=resume))
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory, jax_cache):
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    code, out, err = finish(start(run_dir, jax_cache))
    assert code == 0, err
    meta, leaves = final_leaves(run_dir)
    assert meta["update"] == N_UPDATES
    rows = metric_rows(run_dir)
    assert [r["update"] for r in rows] == list(range(1, N_UPDATES + 1))
    return meta, leaves, rows


def assert_equals_reference(run_dir: Path, reference):
    ref_meta, ref_leaves, ref_rows = reference
    meta, leaves = final_leaves(run_dir)
    assert meta["update"] == N_UPDATES and meta["sha256"] == ref_meta["sha256"]
    assert len(leaves) == len(ref_leaves)
    for a, b in zip(leaves, ref_leaves, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)  # bit for bit
    assert metric_rows(run_dir) == ref_rows


def test_sigkill_after_checkpoints_twice_then_resume(tmp_path, jax_cache, reference):
    run_dir = tmp_path / "run"
    proc = start(run_dir, jax_cache)
    wait_for(proc, lambda: latest_name(run_dir) == "update_00000002", "checkpoint 2")
    kill(proc)
    assert_usable(run_dir)
    proc = start(run_dir, jax_cache, resume=True)
    wait_for(proc, lambda: latest_name(run_dir) == "update_00000006", "checkpoint 6")
    kill(proc)
    assert_usable(run_dir)
    out = resume_to_end(run_dir, jax_cache)
    assert "resumed from" in out and "update 6" in out
    assert_equals_reference(run_dir, reference)
    # keep_checkpoints=2: only the two newest remain
    names = [p.name for p in ckpt.list_checkpoints(run_dir / "checkpoints")]
    assert names == ["update_00000006", "update_00000008"]


@pytest.mark.long  # ~95 s warm; the other kill tests stay in CI
def test_sigkill_during_checkpoint_write(tmp_path, jax_cache, reference):
    run_dir = tmp_path / "run"
    ckpt_dir = run_dir / "checkpoints"
    proc = start(run_dir, jax_cache, mid_sleep=30.0)
    # the second checkpoint is written into orbax's temp folder, not yet renamed
    wait_for(
        proc,
        lambda: any((p / "state").is_dir() for p in ckpt_dir.glob(f"update_00000004{TMP}*")),
        "the temp folder of checkpoint 4",
    )
    kill(proc)
    assert latest_name(run_dir) == "update_00000002"
    assert [p.name for p in ckpt.list_checkpoints(ckpt_dir)] == ["update_00000002"]
    assert list(ckpt_dir.glob(f"*{TMP}*"))  # the half-written folder is there ...
    assert_usable(run_dir)
    resume_to_end(run_dir, jax_cache)
    assert not list(ckpt_dir.glob(f"*{TMP}*"))  # ... and cleaned up by the next save
    assert_equals_reference(run_dir, reference)


def test_sigkill_between_metrics_and_checkpoint(tmp_path, jax_cache, reference):
    """Metric lines of updates 3-4 are on disk, checkpoint 4 is not: they are dropped."""
    run_dir = tmp_path / "run"
    proc = start(run_dir, jax_cache, pre_sleep=3.0)
    wait_for(proc, lambda: metric_lines(run_dir) >= 4, "4 metric lines")
    kill(proc)
    assert latest_name(run_dir) == "update_00000002" and metric_lines(run_dir) == 4
    assert_usable(run_dir)
    resume_to_end(run_dir, jax_cache)
    assert_equals_reference(run_dir, reference)


def test_sigkill_before_first_checkpoint_restarts_fresh(tmp_path, jax_cache, reference):
    """No checkpoint yet: --resume says so (exit 4); a fresh start replaces the stale
    metric lines instead of appending after them."""
    run_dir = tmp_path / "run"
    proc = start(run_dir, jax_cache, pre_sleep=30.0)
    wait_for(proc, lambda: metric_lines(run_dir) >= 2, "2 metric lines")
    kill(proc)
    assert latest_name(run_dir) is None and metric_lines(run_dir) == 2
    code, _, err = finish(start(run_dir, jax_cache, resume=True))
    assert code == 4 and "no checkpoint" in err
    code, _, err = finish(start(run_dir, jax_cache))
    assert code == 0, err
    assert_equals_reference(run_dir, reference)


def test_sigint_saves_exits_130_and_resumes(tmp_path, jax_cache, reference):
    run_dir = tmp_path / "run"
    proc = start(run_dir, jax_cache, pre_sleep=1.0)
    wait_for(proc, lambda: metric_lines(run_dir) >= 3, "3 metric lines")
    proc.send_signal(signal.SIGINT)
    code, out, err = finish(proc)
    assert code == 130, err
    assert "continue with --resume" in out
    saved = latest_name(run_dir)
    update = int(saved.split("_")[1])
    assert update >= 3 and metric_lines(run_dir) == update  # saved where it stopped
    assert_usable(run_dir)
    resume_to_end(run_dir, jax_cache)
    assert_equals_reference(run_dir, reference)
