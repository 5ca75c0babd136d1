"""Human data survives a kill: the demonstration recorder and the study logs.

A subprocess runs the real recording path, `rsajax.human.play_loop.PlayLoop` ->
`rsajax.human.play_loop.EpisodeRecorder` -> `rsajax.pilots.bc.write_episode`, plus the study's
per-episode log (`rsajax.human.study_protocol.append_jsonl`), with scripted input. The world is a
numpy stand-in with the lander's shapes (obs 31, action 2; episodes of 20-40 steps) because the
lunar and drone worlds take minutes to compile on this machine; the play loop, the recorder and the
writers are the production code. The process is killed with SIGKILL in the middle of an episode, and
in the middle of writing an episode file; every finished episode must then read back, bit for bit,
through rsajax.pilots.bc's reader.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from rsajax.human import study_protocol as protocol
from rsajax.pilots import bc

REPO = Path(__file__).resolve().parents[1]

RECORDER = r"""
import os, sys, time
from pathlib import Path
import numpy as np
from rsajax.human import play_loop
from rsajax.human import study_protocol as protocol
from rsajax.pilots import bc

out = Path(sys.argv[1])
slow_write = float(os.environ.get("SLOW_WRITE_S", "0"))
if slow_write:
    real_savez = np.savez
    def savez(f, **arrays):  # the bytes are in the temp file, not yet fsync'd or linked
        real_savez(f, **arrays)
        f.flush()
        time.sleep(slow_write)
    bc.np.savez = savez

def episode_arrays(index):
    rng = np.random.default_rng(index)
    t = int(rng.integers(20, 41))
    obs = rng.normal(size=(t, 31)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(t, 2)).astype(np.float32)
    return obs, action

class ScriptedWorld:
    # stands in for play_loop.Stepper: replays episode_arrays(i) for the i-th episode
    def __init__(self, first):
        self.next_index = first
    def reset(self):
        self.obs, self.actions = episode_arrays(self.next_index)
        self.next_index += 1
        self.t = 0
    def step(self, pilot_action):
        obs = self.obs[self.t]
        self.t += 1
        done = self.t == len(self.obs)
        time.sleep(0.002)  # a frame: the process is mid-episode almost all the time
        return play_loop.StepResult(obs=obs, pilot_action=np.asarray(pilot_action, np.float32),
                               residual=np.zeros(2, np.float32),
                               applied_action=np.asarray(pilot_action, np.float32),
                               reward=-1.0, done=done, success=done, crash=False, timeout=False)

recorder = play_loop.EpisodeRecorder(out / "demos", "lunar_lander", "p01")
first = recorder._next_index()
world = ScriptedWorld(first)
log = out / "study" / "p01" / "episodes.jsonl"

def on_end(outcome, trajectory):
    recorder(outcome, trajectory)
    protocol.append_jsonl(log, {"index": first + outcome.index, "steps": outcome.steps,
                             "file": recorder.written[-1].name})

loop = play_loop.PlayLoop(world, 10_000, auto_start=True, end_hold_s=0.0, on_episode_end=on_end)
print("ready", flush=True)
while not loop.finished:
    # scripted input: the recorded action is the scripted pilot's own
    loop.tick(world.actions[min(world.t, len(world.actions) - 1)])
"""


def episode_arrays(index):  # the same generator as the subprocess
    rng = np.random.default_rng(index)
    t = int(rng.integers(20, 41))
    obs = rng.normal(size=(t, 31)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(t, 2)).astype(np.float32)
    return obs, action


def start(out: Path, slow_write=0.0):
    env = dict(os.environ, SLOW_WRITE_S=str(slow_write), JAX_PLATFORMS="cpu")
    return subprocess.Popen(
        [sys.executable, "-c", RECORDER, str(out)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def episode_files(out: Path) -> list[Path]:
    folder = out / "demos" / "p01"
    return sorted(folder.glob("episode_*.npz")) if folder.is_dir() else []


def temp_files(out: Path) -> list[Path]:
    folder = out / "demos" / "p01"
    return sorted(folder.glob(".episode_*.tmp")) if folder.is_dir() else []


def wait_for(proc, predicate, what, timeout=120.0):
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"recorder ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.003)


def sigkill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def check_intact(out: Path) -> int:
    """Every finished episode reads back exactly; the study log is readable. Returns n."""
    files = episode_files(out)
    demos = bc.read_demonstrations(out / "demos")  # raises DemoError on any damage
    episodes = demos["p01"]
    assert len(episodes) == len(files)
    for path, ep in zip(files, episodes, strict=True):
        index = int(path.stem.split("_")[1])
        obs, action = episode_arrays(index)
        assert np.array_equal(ep.obs, obs) and np.array_equal(ep.action, action)
        assert ep.flags.tolist() == [1, 0, 0] and ep.world == "lunar"
    # numbering has no gaps: episodes 0..n-1
    assert [int(p.stem.split("_")[1]) for p in files] == list(range(len(files)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no truncated line either: whole records only
        records = protocol.read_jsonl(out / "study" / "p01" / "episodes.jsonl")
    # the log line follows the file: a kill between them loses at most that one line
    assert len(files) - 1 <= len(records) <= len(files)
    assert [r["file"] for r in records] == [p.name for p in files[: len(records)]]
    return len(files)


def test_sigkill_mid_episode_keeps_every_finished_episode(tmp_path):
    proc = start(tmp_path)
    wait_for(proc, lambda: len(episode_files(tmp_path)) >= 4, "4 episodes")
    time.sleep(0.03)  # into the next episode (20-40 frames of 2 ms)
    sigkill(proc)
    n = check_intact(tmp_path)
    assert n >= 4
    # a second session continues the numbering, never overwrites, and survives a kill too
    proc = start(tmp_path)
    wait_for(proc, lambda: len(episode_files(tmp_path)) >= n + 3, f"{n + 3} episodes")
    sigkill(proc)
    assert check_intact(tmp_path) >= n + 3


def test_sigkill_while_an_episode_file_is_written(tmp_path):
    proc = start(tmp_path, slow_write=30.0)
    wait_for(
        proc,
        lambda: any(p.stat().st_size > 1000 for p in temp_files(tmp_path)),
        "a half-written episode file",
    )
    sigkill(proc)
    assert temp_files(tmp_path) and not episode_files(tmp_path)  # only the temp file exists
    # the reader ignores the leftover temp file; nothing is readable yet, said clearly
    with pytest.raises(bc.DemoError, match="no episode_"):
        bc.read_demonstrations(tmp_path / "demos")
    proc = start(tmp_path)
    wait_for(proc, lambda: len(episode_files(tmp_path)) >= 2, "2 episodes")
    sigkill(proc)
    assert check_intact(tmp_path) >= 2


def test_append_after_a_cut_short_record_keeps_the_log_readable(tmp_path):
    """A crash mid-append (disk full, power loss) leaves a partial last line. The next
    append used to glue its record onto it, making the line malformed *mid-file*
    (read_jsonl then raised); now the partial, never-acknowledged record is dropped."""
    log = tmp_path / "episodes.jsonl"
    protocol.append_jsonl(log, {"index": 0})
    protocol.append_jsonl(log, {"index": 1})
    with log.open("a") as f:
        f.write('{"index": 2, "ste')  # cut short
    with pytest.warns(UserWarning, match="truncated last line"):
        assert [r["index"] for r in protocol.read_jsonl(log)] == [0, 1]
    protocol.append_jsonl(log, {"index": 2})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [r["index"] for r in protocol.read_jsonl(log)] == [0, 1, 2]
    assert log.read_text().endswith("\n") and json.loads(log.read_text().splitlines()[-1])
