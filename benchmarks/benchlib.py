"""What every benchmark script shares: the machine record, timing, tables, JSON.

The scripts run as `python benchmarks/<name>.py`, so this module is imported by its
bare name (the script's folder is first on sys.path). Nothing here imports jax at
module level except `machine()`, so `--help` stays fast.

Conventions (docs/performance.md):
- a figure is the median of `repeats` timed calls after one compile (timed apart);
- the machine is written down with every result: CPU model, cores, the load average
  before and after the run (the CPU may be shared), jax version, backend and device kind;
- comparisons are ratios of figures measured in the same run.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    """The CPU's model name (lscpu's 'Model name', else /proc/cpuinfo, else platform)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> list[float] | None:
    """1, 5 and 15 minute load averages, or None where the OS has none."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            cwd=REPO_ROOT,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def host_memory_bytes() -> int | None:
    """The host's MemTotal (Linux), or None where /proc/meminfo is not there."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def machine() -> dict[str, Any]:
    """The record of where a benchmark ran (imports jax)."""
    import jax
    import numpy as np

    import rsajax  # noqa: F401  (its XLA:CPU flags, rsajax/xla_cpu.py, before JAX starts)

    device = jax.devices()[0]
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu_model": cpu_model(),
        "cpu_cores": os.cpu_count(),
        "host_memory_bytes": host_memory_bytes(),
        "load_average_start": load_average(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "device_kind": device.device_kind,
        "device_count": jax.device_count(),
        "git_commit": _git_commit(),
        # with a persistent cache, a program compiled by an earlier run loads instead of
        # compiling: its compile_s is then the load time
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir or None,
        # rsajax sets XLA:CPU flags on import (rsajax/xla_cpu.py); they change CPU speed
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def machine_line(m: dict[str, Any]) -> str:
    """One line naming the machine, for the top of a table."""
    load = m.get("load_average_start")
    load_s = f"load average {load[0]:.1f}" if load else "load average unknown"
    return (
        f"{m['device_kind']} ({m['jax_backend']}, {m['device_count']} device(s)); host "
        f"{m['cpu_model']}, {m['cpu_cores']} cores, {load_s}; jax {m['jax']}"
    )


def median_time(call: Callable[[], Any], repeats: int) -> tuple[float, list[float]]:
    """(median seconds, all seconds) of `repeats` calls of `call`, which must block until
    its work is done (e.g. end in jax.block_until_ready)."""
    times = interleaved_times([call], repeats)[0]
    return statistics.median(times), times


def interleaved_times(calls: Sequence[Callable[[], Any]], repeats: int) -> list[list[float]]:
    """Seconds of `repeats` calls of each of `calls`, taken in alternation (ABBA order,
    so neither program always runs first): on a shared machine whose speed drifts
    within minutes, the programs then see the same drift and their ratio stays fair.
    Each call must block until its work is done; warm them up before."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    times: list[list[float]] = [[] for _ in calls]
    for r in range(repeats):
        order = range(len(calls)) if r % 2 == 0 else reversed(range(len(calls)))
        for i in order:
            start = time.perf_counter()
            calls[i]()
            times[i].append(time.perf_counter() - start)
    return times


def paired_ratio(numerator: Sequence[float], denominator: Sequence[float]) -> float:
    """The median of the ratios of paired measurements (round i of each)."""
    if len(numerator) != len(denominator) or not numerator:
        raise ValueError("paired_ratio needs two equally long, non-empty sequences")
    return statistics.median(a / b for a, b in zip(numerator, denominator, strict=True))


def parse_sizes(text: str, what: str = "--n-envs") -> list[int]:
    """'1,16,256' -> [1, 16, 256]; a clear error for anything that is not a positive int."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as exc:
        raise SystemExit(f"{what}: expected comma-separated integers, got {text!r}") from exc
    if not sizes or any(n < 1 for n in sizes):
        raise SystemExit(f"{what}: expected positive integers, got {text!r}")
    return sizes


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table; floats get 3 significant figures (thousands separated)."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            if v != v:  # NaN
                return "-"
            if abs(v) >= 1000:
                return f"{v:,.0f}"
            return f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_json(
    path: str | os.PathLike | None, benchmark: str, m: dict, complete: bool = True, **payload
) -> None:
    """Write {"benchmark", "complete", "machine" (with the load average now), **payload}.

    The scripts write after every measured row with complete=False, so a run stopped
    by a time limit still leaves what it measured; the file is replaced atomically."""
    if not path:
        return
    m = dict(m, load_average_end=load_average())
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"benchmark": benchmark, "complete": complete, "machine": m, **payload})
    tmp = Path(f"{path}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def config_path(path: str) -> str:
    """A preset path as given, or relative to the repository root when it is not found
    from the working directory (so `configs/lunar_default.yaml` works from anywhere)."""
    if Path(path).exists() or Path(path).is_absolute():
        return str(path)
    return str(REPO_ROOT / path)


def fit_minibatch(batch: int, wanted: int) -> int:
    """The minibatch size to use for a batch that `wanted` may not divide: `wanted`
    when it divides, else the largest divisor of batch not above `wanted` (so the
    number of minibatches stays close to the preset's)."""
    size = min(wanted, batch)
    while batch % size:
        size -= 1
    return size


def block(tree: Any) -> Any:
    import jax

    return jax.block_until_ready(tree)


def cost_flops(compiled: Any) -> float | None:
    """XLA's flop estimate of a compiled computation (None where the backend gives none)."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning nothing
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def scan_speed_row(
    world: str,
    n_envs: int,
    scan_length: int,
    compile_s: float,
    median: float,
    times: Sequence[float],
    **extra: Any,
) -> dict[str, Any]:
    """One result row of a benchmark timing a scan of `scan_length` steps over `n_envs`
    envs: the timings as measured and env steps/s from the median call; `extra` adds
    the benchmark's own fields."""
    return {
        "world": world,
        "n_envs": n_envs,
        "scan_length": scan_length,
        "compile_s": round(compile_s, 3),
        "times_s": [round(t, 5) for t in times],
        "median_s": median,
        "steps_per_s": n_envs * scan_length / median,
        **extra,
    }
