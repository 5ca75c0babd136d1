"""benchmarks/hover_curves.py: the windows of a run's metrics, the progress-log reader and
the table at the marks, on hand-made logs whose values are worked out here."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import hover_curves  # noqa: E402


def _row(steps, episodes, crash, timeout, J, lam, residual):
    return {"env_steps": steps, "episodes": episodes, "success_rate": 0.0,
            "crash_rate": crash, "timeout_rate": timeout, "constraint_return": J,
            "lambda": lam, "residual_norm": residual}  # fmt: skip


def test_windows_weight_the_rates_and_J_by_the_episodes_that_ended():
    rows = [
        _row(500, 1, 1.0, 0.0, -200.0, 10.0, 0.5),  # one crash
        _row(1000, 3, 0.0, 1.0, -100.0, 20.0, 1.5),  # three time limits
        _row(1500, 0, 0.0, 0.0, 0.0, 30.0, 1.0),  # nothing ended
        _row(2000, 2, 0.5, 0.5, -50.0, 40.0, 2.0),
    ]
    first, second = hover_curves.windows(rows, 1000)
    assert first["steps"] == 1000
    assert first["crash"] == 0.25 and first["timeout"] == 0.75
    assert first["J"] == (-200.0 + 3 * -100.0) / 4
    assert first["lambda"] == 15.0 and first["residual_norm"] == 1.0
    # the window without ended episodes adds its updates to lambda and |a_r| only
    assert second["J"] == -50.0 and second["crash"] == 0.5
    assert second["lambda"] == 35.0 and second["residual_norm"] == 1.5


def test_windows_without_timeout_rate_give_none():
    rows = [dict(_row(1000, 2, 0.5, 0.0, -80.0, 10.0, 0.4))]
    del rows[0]["timeout_rate"]  # a run logged before the trainer recorded it
    (window,) = hover_curves.windows(rows, 1000)
    assert math.isnan(window["timeout"]) and window["crash"] == 0.5


PROGRESS = """found gpu: NVIDIA H200 (1 device); compiling 2 runs
[....................]     917,504/40,370,176        ? steps/s ETA        ? per run (2 runs)
  noisy_s0           J   -54.51 lambda   10.000 |a_r| 0.777 crash 0.41
  noisy_s1           J        - lambda   10.000 |a_r| 0.000 crash    -
[#...................]   1,835,008/40,370,176  188,639 steps/s ETA     8:40 per run (2 runs)
  noisy_s0           J   -60.00 lambda   12.000 |a_r| 0.800 crash 0.30
  noisy_s1           J   -70.00 lambda   14.000 |a_r| 0.900 crash 0.10
"""


def test_progress_log_lines_become_windows():
    runs = hover_curves.progress_windows(PROGRESS)
    assert sorted(runs) == ["noisy_s0", "noisy_s1"]
    assert [w["steps"] for w in runs["noisy_s0"]] == [917_504, 1_835_008]
    assert runs["noisy_s0"][1]["J"] == -60.0 and runs["noisy_s0"][1]["lambda"] == 12.0
    assert math.isnan(runs["noisy_s1"][0]["J"]) and math.isnan(runs["noisy_s1"][0]["crash"])


def test_cli_table_means_over_seeds_at_the_marks(tmp_path):
    sweep = tmp_path / "sweep"
    for seed, J in ((0, -40.0), (1, -60.0)):
        run = sweep / f"noisy_s{seed}"
        run.mkdir(parents=True)
        rows = [_row(k * 500_000, 4, 0.25, 0.5, J, 10.0 + k, 0.5) for k in range(1, 5)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (run / "config.yaml").write_text("lagrange:\n  threshold: -50\n")
    log = tmp_path / "gpu.log"
    log.write_text(PROGRESS)
    out = tmp_path / "curves"
    done = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "hover_curves.py"), "--runs", str(sweep),
         "--label", "sweep=512x64", "--progress-log", f"{log}=2048x16", "--out", str(out),
         "--at", "1,2"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    table = out.with_suffix(".md").read_text()
    # the windows ending at 1M and 2M (updates at 0.5M and 1M, 1.5M and 2M): lambda 11.5
    # and 13.5 print as 12 and 14; J the mean of the seeds' -40 and -60
    row = "| 512x64/noisy | 2 | 0.50 / 0.25 / -50 / 12 / 0.50 | 0.50 / 0.25 / -50 / 14 / 0.50 |"
    assert row in table
    # the progress lines nearest each mark; a line without episodes gives no J or crash
    row = "| 2048x16/noisy | 2 | nan / 0.41 / -55 / 10 / 0.39 | nan / 0.20 / -65 / 13 / 0.85 |"
    assert row in table
    assert out.with_suffix(".png").stat().st_size > 10_000
