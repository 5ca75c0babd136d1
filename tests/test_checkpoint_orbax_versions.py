"""Checkpoints with every orbax-checkpoint release pyproject.toml admits.

orbax-checkpoint 0.11.20 (the lent GPUs' image) refuses a CheckpointManager built with
`create=True` and `active_processes` ("Please create the root directory yourself"); a
writer built that way stops every run at its first checkpoint. Here the tiny affine run
trains 4 updates (checkpoints after 2 and 4), resumes to 8 and is exported, in
subprocesses, with the oldest supported release installed beside the pin (`pip install
--no-deps --target`, put first on PYTHONPATH) and with the pin itself, crossed: a
checkpoint written under one release is resumed under the other, and both releases
export the same model file, bit for bit. Each checkpoint records the orbax-checkpoint it
was written with, so the test also checks that the release under test was imported.

Slow: it downloads the old release from PyPI once (CI reaches PyPI) and starts four
processes a case; RSAJAX_ORBAX_OLD_DIR names a folder where that release is installed.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
OLDEST = "0.11.20"  # the lower bound of orbax-checkpoint in pyproject.toml
OLDEST_NEEDS = ["nest_asyncio"]  # what it requires beyond the pin's requirements
PIN = md.version("orbax-checkpoint")
SETTINGS = TINY_AFFINE + [
    "log.checkpoint_every_chunks=2",
    "log.keep_checkpoints=2",
    "log.tensorboard=false",
]


def test_pyproject_range_names_the_tested_releases():
    text = (REPO / "pyproject.toml").read_text()
    assert f'"orbax-checkpoint>={OLDEST},<={PIN}"' in text


@pytest.fixture(scope="module")
def old_orbax(tmp_path_factory) -> Path:
    given = os.environ.get("RSAJAX_ORBAX_OLD_DIR")
    if given:
        return Path(given)
    target = tmp_path_factory.mktemp("orbax_old")
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile",
           "--target", str(target), f"orbax-checkpoint=={OLDEST}",
           *OLDEST_NEEDS]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"could not install orbax-checkpoint {OLDEST}: {done.stderr}"
    return target


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("jax_cache")


def _run(argv: list[str], orbax_dir: Path | None, cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache))
    if orbax_dir is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(orbax_dir), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", *argv], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip


def _train(run_dir: Path, total_steps: int, orbax_dir, cache, resume=False):
    argv = ["rsajax.train", "--config", "configs/affine_test.yaml", "--run-dir", str(run_dir)]
    for item in SETTINGS + [f"total_steps={total_steps}"]:
        argv += ["--set", item]
    if resume:
        argv.append("--resume")
    done = _run(argv, orbax_dir, cache)
    assert done.returncode == 0, f"train rc {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done


def _orbax_of_latest(run_dir: Path) -> str:
    newest = sorted((run_dir / "checkpoints").glob("update_????????"))[-1]
    meta = json.loads((newest / "meta" / "meta.json").read_text())
    return meta["versions"]["orbax-checkpoint"]


@pytest.mark.parametrize(
    "writer,reader", [("old", "old"), ("old", "pin"), ("pin", "old")], ids=lambda x: x
)
def test_save_resume_export_across_orbax_releases(tmp_path, old_orbax, jax_cache, writer, reader):
    dirs = {"old": old_orbax, "pin": None}
    names = {"old": OLDEST, "pin": PIN}
    run = tmp_path / "run"
    # 4 updates of 64 steps, a checkpoint every 2: stops with checkpoints 2 and 4
    _train(run, 256, dirs[writer], jax_cache)
    assert _orbax_of_latest(run) == names[writer]
    assert [p.name for p in sorted((run / "checkpoints").glob("update_*"))] == [
        "update_00000002",
        "update_00000004",
    ]
    # resumed under the other (or the same) release to 8 updates
    _train(run, 512, dirs[reader], jax_cache, resume=True)
    assert _orbax_of_latest(run) == names[reader]
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == list(range(1, 9))
    # exported under each release: the same model file, bit for bit, from the latest
    models = {}
    for side in ("old", "pin"):
        out = tmp_path / f"copilot_{side}.npz"
        done = _run(["rsajax.export", str(run), "--out", str(out)], dirs[side], jax_cache)
        assert done.returncode == 0, f"export rc {done.returncode}:\n{done.stdout}\n{done.stderr}"
        with np.load(out) as model:
            models[side] = {k: model[k] for k in model.files if k != "__header__"}
    assert "policy/params/fc_mean/kernel" in models["pin"]
    assert models["old"].keys() == models["pin"].keys()
    for name, array in models["pin"].items():
        np.testing.assert_array_equal(models["old"][name], array, err_msg=name)
    # trained past the warm-up: the zero-initialised mean head has moved
    assert np.any(models["pin"]["policy/params/fc_mean/kernel"] != 0)
