"""`python -m rsajax.train`'s driver: resume equality, NaN stop, refusals, SIGINT, CLI."""

import hashlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rsajax import config as C
from rsajax import train
from rsajax.io import checkpoints as ckpt
from rsajax.training import crppo, driver, run_folder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

# the same computation as tests/test_crppo.py's TINY, so the compiled chunk is shared
TINY = TINY_AFFINE + [
    "log.checkpoint_every_chunks=1",
    "log.tensorboard=false",
    "log.progress=false",
    "total_steps=256",
]


def tiny(*extra):
    return C.load(None, TINY + list(extra))


def _metric_rows(run_dir):
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("wall_s")
    return rows


def _tree_digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_resume_equals_uninterrupted_run(tmp_path):
    config = tiny()
    full, code = driver.run(config, tmp_path / "full")
    assert code == 0 and int(full.update) == 4
    part, code = driver.run(config, tmp_path / "split", max_chunks=2)
    assert code == 0 and int(part.update) == 2
    # a metric line written after the last checkpoint (a crash between them) is dropped
    with (tmp_path / "split" / "metrics.jsonl").open("a") as f:
        f.write(json.dumps({"update": 3, "stale": True}) + "\n")
    resumed, code = driver.run(config, tmp_path / "split", resume=True)
    assert code == 0 and int(resumed.update) == 4
    a, b = jax.tree.leaves(full), jax.tree.leaves(resumed)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))  # bit for bit
    assert _metric_rows(tmp_path / "full") == _metric_rows(tmp_path / "split")
    # every checkpoint records the resolved config
    last = ckpt.latest(tmp_path / "split" / "checkpoints")
    meta = ckpt.read_meta(last)
    assert C.from_dict(meta["config"]) == config
    assert meta["update"] == 4 and meta["versions"]["jax"] == jax.__version__


def test_resume_refuses_other_config_and_corruption(tmp_path):
    config = tiny("total_steps=64")
    driver.run(config, tmp_path / "r")
    ckpt_dir = tmp_path / "r" / "checkpoints"
    before = _tree_digest(ckpt_dir)
    with pytest.raises(ckpt.CheckpointError, match="ppo.lr"):
        driver.run(tiny("total_steps=128", "ppo.lr=3e-4"), tmp_path / "r", resume=True)
    with pytest.raises(ckpt.CheckpointError, match="--resume"):
        driver.run(config, tmp_path / "r")  # not resuming into a folder with checkpoints
    assert _tree_digest(ckpt_dir) == before
    # damage the saved state: one flipped byte in the largest data file
    latest = ckpt.latest(ckpt_dir)
    data = max((p for p in (latest / "state").rglob("*") if p.is_file()),
               key=lambda p: p.stat().st_size)  # fmt: skip
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    damaged = _tree_digest(ckpt_dir)
    with pytest.raises(ckpt.CheckpointError, match=str(latest.name)):
        driver.run(tiny("total_steps=128"), tmp_path / "r", resume=True)
    assert _tree_digest(ckpt_dir) == damaged  # left untouched
    assert main_code(["--run-dir", str(tmp_path / "r"), "--resume", *sets("total_steps=128")]) == 4


def test_resume_reads_a_checkpoint_older_than_a_config_field(tmp_path):
    # a checkpoint written before a field existed resumes when the field has its default
    config = tiny("total_steps=64")
    driver.run(config, tmp_path / "r")
    meta_path = ckpt.latest(tmp_path / "r" / "checkpoints") / "meta" / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert meta["config"]["env"].pop("stagger_start") is False
    meta_path.write_text(json.dumps(meta))
    state, code = driver.run(tiny("total_steps=128"), tmp_path / "r", resume=True)
    assert code == 0 and int(state.update) == 2
    # but not when the new field is set to something else than its default
    with pytest.raises(ckpt.CheckpointError, match="env.stagger_start"):
        driver.run(tiny("total_steps=192", "env.stagger_start=true"), tmp_path / "r", resume=True)


def sets(*extra):
    out = []
    for item in TINY + list(extra):
        out += ["--set", item]
    return out


def main_code(argv):
    return train.main(argv)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    config = tiny()
    real = crppo.make_trainer(config)
    calls = {"n": 0}

    def poisoned_chunk(state, n):
        state, metrics = real.run_chunk(state, n)
        calls["n"] += 1
        if calls["n"] == 3:  # the third chunk (update 3) reports a NaN value loss
            metrics = dict(metrics, value_loss=metrics["value_loss"] * np.nan)
        return state, metrics

    monkeypatch.setattr(crppo, "make_trainer", lambda c: real._replace(run_chunk=poisoned_chunk))
    state, code = driver.run(config, tmp_path / "nan")
    assert code == 3 and int(state.update) == 2
    err = capsys.readouterr().err
    assert "value_loss" in err and "update 3" in err
    latest = ckpt.latest(tmp_path / "nan" / "checkpoints")
    assert latest.name == "update_00000002"
    assert len(_metric_rows(tmp_path / "nan")) == 2


def test_sigint_saves_and_exits(tmp_path, monkeypatch):
    config = tiny("log.checkpoint_every_chunks=100")
    real = crppo.make_trainer(config)

    def interrupted_chunk(state, n):
        out = real.run_chunk(state, n)
        signal.raise_signal(signal.SIGINT)  # as if Ctrl-C arrived during the chunk
        return out

    monkeypatch.setattr(crppo, "make_trainer", lambda c: real._replace(run_chunk=interrupted_chunk))
    state, code = driver.run(config, tmp_path / "int")
    assert code == 130 and int(state.update) == 1
    assert ckpt.latest(tmp_path / "int" / "checkpoints").name == "update_00000001"


def test_cli_config_errors_exit_2_before_compiling(tmp_path, capsys):
    assert train.main(["--run-dir", str(tmp_path), "--set", "ppo.lr=-1"]) == 2
    assert "ppo.lr" in capsys.readouterr().err
    assert train.main(["--run-dir", str(tmp_path), "--set", "ppo.minibatch_size=1000"]) == 2
    assert "ppo.minibatch_size" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_cli_writes_run_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative --run-dir (orbax itself wants absolute paths)
    run_dir = tmp_path / "cli"
    code = train.main(["--run-dir", "cli", *sets("total_steps=128", "log.progress=true",
                                                        "log.tensorboard=true")])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "steps/s" in out and "lambda" in out
    assert (run_dir / "config.yaml").is_file() and len(_metric_rows(run_dir)) == 2
    assert any((run_dir / "tb").iterdir())
    assert ckpt.latest(run_dir / "checkpoints").name == "update_00000002"


def test_cli_names_the_device_before_compiling_and_applies_on_accelerator(
    tmp_path, capsys, monkeypatch
):
    """The first lines say what JAX found and that the compile is next; on an accelerator
    (faked here) the preset's on_accelerator settings apply and the run's saved config
    holds them (the command line's --set still wins: env.n_envs=4 here); --cpu-settings
    keeps the CPU's."""
    monkeypatch.chdir(tmp_path)
    argv = sets("total_steps=64", "log.progress=true", "on_accelerator=[log.keep_checkpoints=1]")
    assert train.main(["--run-dir", "cpu", *argv]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("found cpu") and "on_accelerator" not in out[0]
    assert out[1].startswith("compiling the training program")
    assert C.load(tmp_path / "cpu" / "config.yaml").log.keep_checkpoints == 3

    monkeypatch.setattr(train, "device_line", lambda: ("gpu: Fake Card (1 device)", True))
    assert train.main(["--run-dir", "gpu", *argv]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("found gpu: Fake Card") and "(log.keep_checkpoints=1)" in out[0]
    assert C.load(tmp_path / "gpu" / "config.yaml").log.keep_checkpoints == 1
    assert train.main(["--run-dir", "kept", "--cpu-settings", *argv]) == 0
    assert "on_accelerator settings" not in capsys.readouterr().out
    assert C.load(tmp_path / "kept" / "config.yaml").log.keep_checkpoints == 3
    # a bad entry is refused on any machine, naming it
    bad = sets("on_accelerator=[env.n_envz=2]")
    assert train.main(["--run-dir", "bad", *bad]) == 2
    assert "on_accelerator: env.n_envz: unknown key" in capsys.readouterr().err


def test_best_feasible_candidate_rules():
    def chunk(returns, episodes, residual, warmup=0.0):
        return {
            "update": np.array([7, 8]),
            "env_steps": np.array([448, 512]),
            "warmup": np.array([warmup, 0.0], np.float32),
            "episodes": np.array(episodes),
            "constraint_return": np.array(returns, np.float32),
            "constraint_margin": np.array([0.1, -0.3], np.float32),
            "residual_norm": np.array(residual, np.float32),
            "crash_rate": np.array([0.0, 0.5], np.float32),
            "lambda": np.array([3.0, 2.5], np.float32),
        }

    # episode-weighted: (3 x -40 + 1 x -60) / 4 = -45 >= d = -50, though one update missed
    best = run_folder.best_feasible_candidate(chunk([-40.0, -60.0], [3, 1], [0.2, 0.4]), -50.0)
    assert best["update"] == 8 and best["env_steps"] == 512 and best["episodes"] == 4
    assert best["constraint_return"] == pytest.approx(-45.0)
    assert best["residual_norm"] == pytest.approx(0.3)
    assert best["crash_rate"] == pytest.approx(0.125) and best["lambda"] == pytest.approx(2.5)
    assert best["constraint_margin"] == pytest.approx(-0.1)  # recorded, not the test
    # (1 x -40 + 3 x -60) / 4 = -55 < -50
    assert (
        run_folder.best_feasible_candidate(chunk([-40.0, -60.0], [1, 3], [0.2, 0.4]), -50.0) is None
    )
    assert run_folder.best_feasible_candidate(chunk([0.0, 0.0], [0, 0], [0.2, 0.4]), -50.0) is None
    assert (
        run_folder.best_feasible_candidate(chunk([np.nan, -1.0], [1, 1], [0.2, 0.4]), -50.0) is None
    )
    warm = chunk([-1.0, -1.0], [5, 5], [0.0, 0.0], warmup=1.0)
    assert run_folder.best_feasible_candidate(warm, -50.0) is None


def _scripted_constraint_run(monkeypatch, script):
    """A trainer whose chunks report the scripted (episode return, residual norm) per
    update, 5 episodes each, against the tiny setup's d = 100."""
    config = tiny("total_steps=384", "log.keep_checkpoints=6")  # 6 updates, 1 per chunk
    real = crppo.make_trainer(config)

    def scripted_chunk(state, n):
        state, metrics = real.run_chunk(state, n)
        episode_return, residual = script[int(state.update)]
        metrics = dict(
            metrics,
            episodes=metrics["episodes"] * 0 + 5,
            constraint_return=metrics["constraint_return"] * 0 + episode_return,
            residual_norm=metrics["residual_norm"] * 0 + residual,
        )
        return state, metrics

    monkeypatch.setattr(crppo, "make_trainer", lambda c: real._replace(run_chunk=scripted_chunk))
    return config


def test_best_feasible_copilot_is_the_least_residual_chunk_that_met_the_constraint(
    tmp_path, monkeypatch
):
    from rsajax.io.model_files import load_model
    from rsajax.models import copilot as copilot_lib

    # updates 1-2 are warm-up (never chosen, though "met" with no residual); 4 has the
    # least residual but misses the constraint; 5 beats 3; 6 does not beat 5
    script = {1: (150.0, 0.0), 2: (150.0, 0.0), 3: (120.0, 0.5), 4: (99.0, 0.1),
              5: (100.0, 0.3), 6: (140.0, 0.35)}  # fmt: skip
    config = _scripted_constraint_run(monkeypatch, script)
    full = tmp_path / "full"
    state, code = driver.run(config, full)
    assert code == 0 and int(state.update) == 6
    best = json.loads((full / run_folder.BEST_FEASIBLE_FILE).read_text())
    assert best["update"] == 5 and best["residual_norm"] == pytest.approx(0.3)
    assert best["constraint_return"] == pytest.approx(100.0) and best["episodes"] == 5
    header, trees = load_model(full / run_folder.BEST_COPILOT_FILE, kind="copilot")
    assert header["selected"] == "best_feasible" and header["update"] == 5
    # the file holds the copilot as it was after update 5, not the final one
    at5 = ckpt.latest(full / "checkpoints").parent / "update_00000005"
    template = jax.eval_shape(crppo.make_trainer(config).init, jax.random.PRNGKey(0))
    saved, _ = ckpt.restore(at5, template, config)
    _, final_trees = load_model(full / "copilot.npz", kind="copilot")
    best_leaves = jax.tree.leaves(trees["policy"])
    # the file's layout: the trainer's gated copilot with the closed gate's goal rows dropped
    at5_policy = copilot_lib.to_model_layout(jax.device_get(saved.copilot)).policy
    at5_leaves = [np.asarray(x) for x in jax.tree.leaves(at5_policy)]
    final_leaves = jax.tree.leaves(final_trees["policy"])
    assert all(np.array_equal(a, b) for a, b in zip(best_leaves, at5_leaves, strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(best_leaves, final_leaves, strict=True))

    # stopped after update 4 and resumed: the same choice, from the record kept on disk
    split = tmp_path / "split"
    driver.run(config, split, max_chunks=4)
    assert json.loads((split / run_folder.BEST_FEASIBLE_FILE).read_text())["update"] == 3
    driver.run(config, split, resume=True)
    assert json.loads((split / run_folder.BEST_FEASIBLE_FILE).read_text()) == best

    # a damaged record is refused on resume, naming it, and nothing is touched
    (split / run_folder.BEST_FEASIBLE_FILE).write_text("{not json")
    kept = {
        name: (split / name).read_bytes() for name in (run_folder.BEST_COPILOT_FILE, "config.yaml")
    }
    with pytest.raises(ckpt.CheckpointError, match="best_feasible.json"):
        driver.run(tiny("total_steps=448", "log.keep_checkpoints=6"), split, resume=True)
    assert {name: (split / name).read_bytes() for name in kept} == kept


def test_no_best_feasible_copilot_when_the_constraint_is_never_met(tmp_path, monkeypatch):
    config = _scripted_constraint_run(monkeypatch, {u: (99.9, 0.1) for u in range(1, 7)})
    state, code = driver.run(config, tmp_path / "r")
    assert code == 0 and (tmp_path / "r" / "copilot.npz").is_file()
    assert not (tmp_path / "r" / run_folder.BEST_COPILOT_FILE).exists()
    assert not (tmp_path / "r" / run_folder.BEST_FEASIBLE_FILE).exists()


def test_the_lunar_commands_import_without_tensorboardx_brax_or_mujoco():
    """The GPU hosts' images lack tensorboardX, Brax and MuJoCo, and lunar-only calls
    carry none of their wheels (runs there set log.tensorboard=false; benchmarks/device/):
    the drivers and evaluation must import them only when a run needs them."""
    code = (
        "import builtins\n"
        "real = builtins.__import__\n"
        "def guard(name, *a, **k):\n"
        "    if name.split('.')[0] in ('tensorboardX', 'brax', 'mujoco'):\n"
        "        raise ImportError(name + ' blocked')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = guard\n"
        "import rsajax.train, rsajax.sweep, rsajax.evaluate, rsajax.training.driver\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
