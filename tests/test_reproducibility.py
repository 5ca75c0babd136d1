"""Same seed and config -> bitwise-identical metrics and final state on the same machine;
every checkpoint records the package versions and the git commit it was made with.

The default test trains the tiny affine config of tests/test_train_cli.py twice in this
process (a seed change must change the numbers, so the comparison can fail); the slow
one runs `configs/affine_test.yaml` twice as separate `python -m rsajax.train` processes.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rsajax import config as C
from rsajax.io import checkpoints as ckpt
from rsajax.training import driver

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

TINY = TINY_AFFINE + [
    "log.checkpoint_every_chunks=1",
    "log.tensorboard=false",
    "log.progress=false",
    "total_steps=256",
]


def metric_rows(run_dir: Path) -> list[dict]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("wall_s")  # the only wall-clock field
    return rows


def test_same_seed_gives_bitwise_identical_runs(tmp_path):
    config = C.load(None, TINY)
    a, code_a = driver.run(config, tmp_path / "a")
    b, code_b = driver.run(config, tmp_path / "b")
    assert code_a == code_b == 0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    rows_a, rows_b = metric_rows(tmp_path / "a"), metric_rows(tmp_path / "b")
    assert len(rows_a) == 4 and rows_a == rows_b  # float values compared exactly
    meta_a = ckpt.read_meta(ckpt.latest(tmp_path / "a" / "checkpoints"))
    meta_b = ckpt.read_meta(ckpt.latest(tmp_path / "b" / "checkpoints"))
    assert meta_a["sha256"] == meta_b["sha256"]
    # another seed changes the numbers: the comparison above can fail
    c, _ = driver.run(C.load(None, TINY + ["seed=1"]), tmp_path / "c")
    assert metric_rows(tmp_path / "c") != rows_a
    assert ckpt.read_meta(ckpt.latest(tmp_path / "c" / "checkpoints"))["sha256"] != meta_a["sha256"]


def test_checkpoints_record_versions_and_commit(tmp_path):
    driver.run(C.load(None, TINY + ["total_steps=64"]), tmp_path / "r")
    last = ckpt.latest(tmp_path / "r" / "checkpoints")
    meta = ckpt.read_meta(last)
    for name in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy"):
        assert meta["versions"][name] == md.version(name), name
    assert meta["versions"]["python"] == ".".join(map(str, sys.version_info[:3]))
    head = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    assert meta["git_commit"].split("+")[0] == head.stdout.strip()
    assert meta["git_commit"].endswith("+dirty") == bool(
        subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # the checkpoint records the resolved config, the one the run folder holds as YAML
    assert C.from_dict(meta["config"]) == C.load(tmp_path / "r" / "config.yaml")


def test_commit_is_read_once_so_a_run_records_the_code_it_loaded(monkeypatch):
    first = ckpt.git_commit()

    def moved_on(*args, **kwargs):
        raise AssertionError("git was asked again after the process had read its commit")

    # a checkout that changes (or loses git) during a long run must not change what its
    # later checkpoints and exports record
    monkeypatch.setattr(subprocess, "run", moved_on)
    assert ckpt.git_commit() == first


@pytest.mark.slow
def test_affine_preset_twice_as_processes(tmp_path):
    """`configs/affine_test.yaml` (32 envs x 128 steps), 2 updates, in two processes."""
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    digests = []
    for name in ("a", "b"):
        argv = [sys.executable, "-m", "rsajax.train", "--config", "configs/affine_test.yaml",
                "--run-dir", str(tmp_path / name), "--set", "total_steps=8192",
                "--set", "log.updates_per_chunk=1", "--set", "log.tensorboard=false"]  # fmt: skip
        proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=580)
        assert proc.returncode == 0, proc.stderr
        digests.append(ckpt.read_meta(ckpt.latest(tmp_path / name / "checkpoints"))["sha256"])
    assert metric_rows(tmp_path / "a") == metric_rows(tmp_path / "b")
    assert len(metric_rows(tmp_path / "a")) == 2
    assert digests[0] == digests[1]
