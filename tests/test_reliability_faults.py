"""Faults during training: unwritable run folder, disk full, foreign checkpoints, NaN
from the world. Each asserts the exit code, the message and what is left on disk.

The training tests run in-process on the tiny affine config of tests/test_train_cli.py
(one compile per pytest process, shared with that file); the NaN-injection tests build a
differently-parameterised world, so they compile again and are marked slow.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax import config as C
from rsajax import train
from rsajax.envs import affine
from rsajax.io import checkpoints as ckpt
from rsajax.training import crppo, driver

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

TINY = TINY_AFFINE + [
    "log.checkpoint_every_chunks=1",
    "log.tensorboard=false",
    "log.progress=false",
    "total_steps=256",
]


# an explicit preset, so the CLI (whose default preset may change) and tiny() agree
PRESET = str(Path(__file__).resolve().parents[1] / "configs" / "affine_test.yaml")


def sets(*extra):
    out = ["--config", PRESET]
    for item in TINY + list(extra):
        out += ["--set", item]
    return out


def tiny(*extra):
    return C.load(PRESET, TINY + list(extra))


def tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def updates_in_metrics(run_dir: Path) -> list[int]:
    return [json.loads(x)["update"] for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------- unwritable folder


def test_run_folder_below_a_file_exits_5_before_compiling(tmp_path, capsys, monkeypatch):
    """Tests run as root, so chmod does not stop writes: a *file* where the run folder's
    parent should be is used instead (mkdir fails with NotADirectoryError/ENOTDIR)."""
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")

    def no_compile(config, pilot=None):  # the error must come before any compilation
        raise AssertionError("make_trainer was reached")

    monkeypatch.setattr(crppo, "make_trainer", no_compile)
    code = train.main(["--run-dir", str(blocker / "run"), *sets()])
    assert code == 5
    err = capsys.readouterr().err
    assert "i/o error" in err and str(blocker) in err
    assert blocker.read_text() == "x"  # untouched


def test_run_folder_on_read_only_fs_exits_5(tmp_path, capsys, monkeypatch):
    """/sys is mounted read-only here (EPERM/EROFS even for root)."""
    target = Path("/sys/rsajax_reliability_test_run")
    try:
        target.mkdir()
    except OSError:
        pass
    else:  # pragma: no cover - a writable /sys: nothing to test
        target.rmdir()
        pytest.skip("/sys is writable on this machine")
    monkeypatch.setattr(crppo, "make_trainer", lambda c, pilot=None: pytest.fail("compiled"))
    assert train.main(["--run-dir", str(target), *sets()]) == 5
    assert str(target) in capsys.readouterr().err


# --------------------------------------------------------------------- disk full


def test_disk_full_during_a_checkpoint_keeps_the_last_good_one(tmp_path, monkeypatch, capsys):
    """The orbax writer raises ENOSPC on the second checkpoint: exit 5 naming the error,
    no half-written folder, checkpoint 1 still the latest, and --resume finishes the run."""
    run_dir = tmp_path / "full"
    real = ckpt._manager
    calls = {"n": 0}

    class FullDisk:
        def __init__(self, inner, ckpt_dir):
            self.inner, self.ckpt_dir = inner, Path(ckpt_dir)

        def save(self, step, *args, **kwargs):
            calls["n"] += 1
            if calls["n"] == 2:  # orbax's temp folder, half-written
                tmp = self.ckpt_dir / f"update_{step:08d}.orbax-checkpoint-tmp-1"
                (tmp / "state").mkdir(parents=True)
                (tmp / "state" / "partial").write_bytes(b"\0" * 100)
                raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
            return self.inner.save(step, *args, **kwargs)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    def manager(ckpt_dir, keep=None):
        inner = real(ckpt_dir, keep)
        return inner if keep is None else FullDisk(inner, ckpt_dir)  # writers only

    monkeypatch.setattr(ckpt, "_manager", manager)
    code = train.main(["--run-dir", str(run_dir), *sets()])
    assert code == 5
    err = capsys.readouterr().err
    assert "No space left on device" in err and "--resume" in err
    ckpt_dir = run_dir / "checkpoints"
    assert ckpt.latest(ckpt_dir).name == "update_00000001"
    assert sorted(p.name for p in ckpt_dir.iterdir()) == ["update_00000001"]
    assert updates_in_metrics(run_dir) == [1, 2]  # line 2 has no checkpoint yet

    monkeypatch.setattr(ckpt, "_manager", real)  # space again
    assert train.main(["--run-dir", str(run_dir), "--resume", *sets()]) == 0
    assert updates_in_metrics(run_dir) == [1, 2, 3, 4]  # the stale line 2 was replaced once
    assert ckpt.latest(ckpt_dir).name == "update_00000004"


# --------------------------------------------------------------------- foreign checkpoints


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("done") / "run"
    _, code = driver.run(tiny("total_steps=128"), run_dir)
    assert code == 0
    return run_dir


def copy_run(finished_run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(finished_run, dst)
    return dst


@pytest.mark.parametrize(
    "override, named",
    [
        ("env.n_envs=8", "env.n_envs: checkpoint 4, now 8"),
        ("ppo.hidden=[64, 64]", "ppo.hidden"),
        ("seed=1", "seed: checkpoint 0, now 1"),
        ("lagrange.method=pid", "lagrange.method"),
    ],
)
def test_resume_with_another_config_is_refused_naming_it(
    finished_run, tmp_path, capsys, override, named
):
    run_dir = copy_run(finished_run, tmp_path)
    before = tree_digest(run_dir)
    argv = ["--run-dir", str(run_dir), "--resume", *sets("total_steps=256", override)]
    assert train.main(argv) == 4
    assert named in capsys.readouterr().err
    assert tree_digest(run_dir) == before  # config.yaml, metrics, checkpoints unchanged


def _edit_meta(run_dir: Path, edit) -> None:
    path = ckpt.latest(run_dir / "checkpoints") / "meta" / "meta.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def test_checkpoint_saved_before_n_devices_existed_still_resumes(finished_run, tmp_path):
    """Checkpoints written before the `n_devices` key was added lack it in their saved
    config; the device count only changes the order of float32 sums, so such a run (or
    one moved to another device count) resumes instead of being refused."""
    run_dir = copy_run(finished_run, tmp_path)
    _edit_meta(run_dir, lambda m: m["config"].pop("n_devices"))
    argv = ["--run-dir", str(run_dir), "--resume", *sets("total_steps=256")]
    assert train.main(argv) == 0


def test_checkpoint_of_another_code_version_is_refused(finished_run, tmp_path, capsys):
    """Another code version: a state with one leaf more / of another shape, or a newer
    checkpoint format. The message names the difference and both commits."""
    run_dir = copy_run(finished_run, tmp_path)

    def other_shape(meta):
        meta["leaves"][3]["shape"] = [meta["leaves"][3]["shape"][0] + 1]
        meta["git_commit"] = "0123abc"

    _edit_meta(run_dir, other_shape)
    before = tree_digest(run_dir)
    argv = ["--run-dir", str(run_dir), "--resume", *sets("total_steps=256")]
    assert train.main(argv) == 4
    err = capsys.readouterr().err
    assert "another structure" in err and "first difference at leaf 3" in err
    assert "0123abc" in err
    assert tree_digest(run_dir) == before

    _edit_meta(run_dir, lambda m: m["leaves"].append({"shape": [2], "dtype": "float32"}))
    assert train.main(argv) == 4
    assert "leaves saved" in capsys.readouterr().err

    _edit_meta(run_dir, lambda m: m.update(version=3))
    assert train.main(argv) == 4
    assert "format version 3, this code reads 2" in capsys.readouterr().err


def test_a_killed_save_is_neither_listed_nor_resumed_from(finished_run, tmp_path):
    """A kill mid-save leaves orbax's temp folder (renamed into place only when complete):
    the latest checkpoint is still the last complete one, a resume continues from it and
    its first save clears the temp folder."""
    run_dir = copy_run(finished_run, tmp_path)
    ckpt_dir = run_dir / "checkpoints"
    killed = ckpt_dir / "update_00000003.orbax-checkpoint-tmp-7"
    shutil.copytree(ckpt_dir / "update_00000002", killed)
    (killed / "meta" / "meta.json").write_text("{")  # cut short
    assert [p.name for p in ckpt.list_checkpoints(ckpt_dir)] == [
        "update_00000001",
        "update_00000002",
    ]
    assert ckpt.latest(ckpt_dir).name == "update_00000002"
    argv = ["--run-dir", str(run_dir), "--resume", *sets("total_steps=256")]
    assert train.main(argv) == 0
    assert ckpt.latest(ckpt_dir).name == "update_00000004" and not killed.exists()
    assert updates_in_metrics(run_dir) == [1, 2, 3, 4]


def _as_version_1(path: Path) -> None:
    """Rewrite a checkpoint folder in the layout before orbax's CheckpointManager:
    meta.json (version 1) beside state/, no meta/ folder and no orbax step record."""
    meta = json.loads((path / "meta" / "meta.json").read_text())
    meta["version"] = 1
    (path / "meta.json").write_text(json.dumps(meta))
    shutil.rmtree(path / "meta")
    (path / "_CHECKPOINT_METADATA").unlink(missing_ok=True)


def test_a_checkpoint_of_the_old_layout_restores_the_same_state(finished_run, tmp_path):
    """Runs checkpointed before the CheckpointManager (format version 1) still restore,
    leaf for leaf; a version-1 layout claiming another version is refused naming it."""
    run_dir = copy_run(finished_run, tmp_path)
    path = ckpt.latest(run_dir / "checkpoints")
    config = C.load(run_dir / "config.yaml")
    template = jax.eval_shape(crppo.make_trainer(config).init, jax.random.PRNGKey(config.seed))
    new_state, _ = ckpt.restore(path, template, config)
    _as_version_1(path)
    assert ckpt.latest(run_dir / "checkpoints") == path
    old_state, meta = ckpt.restore(path, template, config)
    assert meta["version"] == 1
    for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(old_state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    meta["version"] = 7
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="format version 7"):
        ckpt.read_meta(path)


def test_a_run_of_the_old_layout_resumes(finished_run, tmp_path):
    run_dir = copy_run(finished_run, tmp_path)
    ckpt_dir = run_dir / "checkpoints"
    for path in ckpt.list_checkpoints(ckpt_dir):
        _as_version_1(path)
    argv = ["--run-dir", str(run_dir), "--resume", *sets("total_steps=256")]
    assert train.main(argv) == 0
    assert ckpt.latest(ckpt_dir).name == "update_00000004"
    assert updates_in_metrics(run_dir) == [1, 2, 3, 4]


# --------------------------------------------------------------------- NaN from the world


def _nan_world(monkeypatch, **nan_at):
    real = affine.AffineWorld.default_params

    def params(self):
        return real(self).replace(**{k: jnp.asarray(v, jnp.int32) for k, v in nan_at.items()})

    monkeypatch.setattr(affine.AffineWorld, "default_params", params)
    monkeypatch.setattr(crppo, "_TRAINERS", {})  # build (and compile) with the new world


@pytest.mark.slow
@pytest.mark.parametrize("field", ["nan_reward_at_step", "nan_obs_at_step"])
def test_nan_from_the_world_stops_with_exit_3(tmp_path, monkeypatch, capsys, field):
    """The affine world returns NaN at episode step 40 (all envs start together, 16 steps
    per update): updates 1-2 are good and checkpointed, update 3 is not."""
    _nan_world(monkeypatch, **{field: 40})
    run_dir = tmp_path / "nan"
    code = train.main(["--run-dir", str(run_dir), *sets()])
    assert code == 3
    err = capsys.readouterr().err
    assert "non-finite" in err and "update 3" in err and "env step 192" in err
    named = err.split("non-finite ", 1)[1].split(" ", 1)[0]
    assert named in driver.LOSS_METRICS + ("lambda", "grad_norm")
    assert "update_00000002" in err  # the message points at the last good checkpoint
    assert ckpt.latest(run_dir / "checkpoints").name == "update_00000002"
    assert updates_in_metrics(run_dir) == [1, 2]
    # the kept checkpoint is finite and resumable (with the clean world it runs on)
    state, meta = ckpt.restore(
        ckpt.latest(run_dir / "checkpoints"),
        jax.eval_shape(crppo.make_trainer(tiny()).init, jax.random.PRNGKey(0)),
        tiny(),
    )
    assert meta["update"] == 2
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state) if
               np.asarray(x).dtype.kind == "f")  # fmt: skip
