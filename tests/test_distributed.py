"""One run over two processes (rsajax.training.distributed: JAX's multi-controller runtime, gloo on
CPU): the same result as one process, one writer, a dead process named, and a resume.

Slow: every test starts processes that compile the tiny affine trainer themselves.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rsajax import train
from rsajax.io import checkpoints as ckpt
from rsajax.io.model_files import load_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_affine import TINY_AFFINE  # noqa: E402

pytestmark = pytest.mark.slow

DRIVER = ["log.tensorboard=false", "log.progress=false", "log.checkpoint_every_chunks=1"]


def _sets(*extra):
    out = []
    for item in TINY_AFFINE + DRIVER + list(extra):
        out += ["--set", item]
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(run_dir: Path, n: int, sets: list[str], *flags: str) -> list[subprocess.Popen]:
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1", XLA_FLAGS="")
    procs = []
    for i in range(n):
        argv = [sys.executable, "-m", "rsajax.train", "--run-dir", str(run_dir), *sets,
                "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                "--process-id", str(i), "--heartbeat-timeout", "10", *flags]  # fmt: skip
        procs.append(
            subprocess.Popen(
                argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    return procs


def _finish(procs, timeout=900):
    out = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], out


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]


def test_two_processes_train_as_one_and_only_process_0_writes(tmp_path):
    sets = _sets("total_steps=384")  # 6 updates
    one = tmp_path / "one"
    assert train.main(["--run-dir", str(one), *sets]) == 0
    two = tmp_path / "two"
    codes, out = _finish(_start(two, 2, sets))
    assert codes == [0, 0], out
    assert "process 0 of 2" in out[0][0] and "process 1 of 2" in out[1][0]
    got, want = _rows(two), _rows(one)
    assert len(got) == len(want) == 6  # one writer: no line twice
    for g, w in zip(got, want, strict=True):
        for k in ("update", "env_steps", "episodes"):
            assert g[k] == w[k]
        for k in ("episode_return", "constraint_margin", "value_loss", "lambda", "grad_norm"):
            # the env split changes only the order of float32 sums
            np.testing.assert_allclose(g[k], w[k], rtol=1e-5, atol=1e-6, err_msg=k)
    _, trees_two = load_model(two / "copilot.npz", "copilot")
    _, trees_one = load_model(one / "copilot.npz", "copilot")
    import jax

    for a, b in zip(jax.tree.leaves(trees_two), jax.tree.leaves(trees_one), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # the saved config says what ran: every device of both processes
    assert "n_devices: 0" in (two / "config.yaml").read_text()

    # stopped after 3 updates and resumed by both processes: the uninterrupted run's lines
    split = tmp_path / "split"
    codes, out = _finish(_start(split, 2, _sets("total_steps=192")))
    assert codes == [0, 0], out
    codes, out = _finish(_start(split, 2, sets, "--resume"))
    assert codes == [0, 0], out
    resumed = _rows(split)
    assert [r["update"] for r in resumed] == list(range(1, 7))
    for r, g in zip(resumed, got, strict=True):
        assert {k: v for k, v in r.items() if k != "wall_s"} == {
            k: v for k, v in g.items() if k != "wall_s"
        }


@pytest.mark.long  # ~145 s warm; the two-process run itself stays in CI
def test_a_dead_process_is_named_and_the_checkpoint_resumes(tmp_path, capsys):
    run = tmp_path / "run"
    total = 64 * 3000  # long enough to kill a process in the middle
    sets = _sets(f"total_steps={total}", "log.checkpoint_every_chunks=100")
    procs = _start(run, 2, sets)
    deadline = time.time() + 600
    while (
        ckpt.latest(run / "checkpoints") is None
        and time.time() < deadline
        and procs[0].poll() is None
    ):
        time.sleep(0.2)
    assert ckpt.latest(run / "checkpoints") is not None, "no checkpoint was written"
    procs[1].send_signal(signal.SIGKILL)
    codes, out = _finish(procs, timeout=300)
    assert codes[0] == 6, out[0]
    message = out[0][1]
    assert "another process has most likely died" in message and "--resume" in message
    assert str(run / "checkpoints") in message  # the last good checkpoint, named
    saved = ckpt.read_meta(ckpt.latest(run / "checkpoints"))
    assert saved["extra"]["processes"] == 2 and saved["extra"]["devices"] == 2

    # alone, the run is refused: it was split over two processes
    assert train.main(["--run-dir", str(run), "--resume", *sets]) == 4
    assert "written by 2 process(es)" in capsys.readouterr().err
    # both again: it continues from the checkpoint (to 5 updates past it, to keep the test
    # short: total_steps may change on a resume)
    done = saved["update"] + 5
    short = _sets(f"total_steps={64 * done}", "log.checkpoint_every_chunks=100")
    codes, out = _finish(_start(run, 2, short, "--resume"), timeout=900)
    assert codes == [0, 0], out
    assert f"resumed from {run / 'checkpoints'}" in out[0][0]
    rows = _rows(run)
    assert [r["update"] for r in rows] == list(range(1, done + 1))
    assert (run / "copilot.npz").is_file()
