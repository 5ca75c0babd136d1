"""Peak memory of training against the number of envs, and the largest count that fits.

    python benchmarks/bench_memory.py --json memory.json
    python benchmarks/bench_memory.py --config configs/lunar_default.yaml --n-envs 32,512

For every config and env count a fresh child process (so each peak is its own) builds
the trainer as `bench_train_speed.py` does (the preset, `--n-envs` envs, a fitting
minibatch, no warm-up phase), compiles one update ahead of time and runs it once. It
reports:

- XLA's memory analysis of the compiled update (`compiled.memory_analysis()`):
  argument, output and temporary bytes, the device memory the program needs besides
  its code;
- the device's own peak (`device.memory_stats()["peak_bytes_in_use"]`, GPUs only);
- the child's peak resident host memory (`ru_maxrss`), which on the CPU backend holds
  the device buffers too.

The largest env count that fits is extrapolated from the two largest sizes measured:
the program's bytes grow linearly with the env count at a fixed rollout length (every
per-env array is [n_envs] or [rollout, n_envs]), so bytes = a + b * n_envs is solved for
the device's memory (GPU: `bytes_limit`; CPU: the host's MemTotal). The figure is an
extrapolation and labelled so; `--check-fit` compiles at that size to confirm it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import benchlib

CONFIGS = ("configs/lunar_default.yaml", "configs/drone_noisy.yaml")


def child(path: str, n_envs: int, overrides: list[str], run: bool) -> dict:
    import jax
    from bench_train_speed import bench_config

    from rsajax.training import crppo

    config = bench_config(path, n_envs, overrides)
    trainer = crppo.make_trainer(config)
    state = benchlib.block(trainer.init(jax.random.PRNGKey(config.seed)))
    start = time.perf_counter()
    compiled = jax.jit(trainer.run_updates, static_argnums=1).lower(state, 1).compile()
    compile_s = time.perf_counter() - start
    analysis = compiled.memory_analysis()
    row = {
        "config": path,
        "world": config.env.name,
        "n_envs": n_envs,
        "rollout_steps": config.ppo.rollout_steps,
        "minibatch_size": config.ppo.minibatch_size,
        "compile_s": round(compile_s, 2),
    }
    for name in ("argument", "output", "temp", "alias", "generated_code"):
        value = getattr(analysis, f"{name}_size_in_bytes", None) if analysis else None
        row[f"xla_{name}_bytes"] = None if value is None else int(value)
    if analysis is not None:
        row["xla_program_bytes"] = (
            row["xla_argument_bytes"] + row["xla_output_bytes"] + row["xla_temp_bytes"]
            - (row["xla_alias_bytes"] or 0)
        )  # fmt: skip
    if run:
        benchlib.block(compiled(state))
    device = jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    row["device"] = device.device_kind
    row["device_peak_bytes"] = int(stats["peak_bytes_in_use"]) if stats else None
    row["device_limit_bytes"] = int(stats["bytes_limit"]) if stats else None
    # ru_maxrss is in kB on Linux
    row["host_peak_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return row


def run_child(path: str, n_envs: int, overrides: list[str], run: bool, timeout: float) -> dict:
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        path,
        str(n_envs),
        "--child-run",
        str(int(run)),
    ]
    for item in overrides:
        cmd += ["--set", item]
    try:
        out = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=Path(__file__).resolve().parent,
        )
    except subprocess.TimeoutExpired:
        return {"config": path, "n_envs": n_envs, "error": f"timed out after {timeout:.0f} s"}
    lines = [x for x in out.stdout.splitlines() if x.startswith("{")]
    if out.returncode != 0 or not lines:
        tail = (out.stderr or "").strip().splitlines()[-3:]
        return {"config": path, "n_envs": n_envs, "error": " | ".join(tail) or "no output"}
    return json.loads(lines[-1])


def largest_fit(rows: list[dict], limit: int | None) -> dict | None:
    """bytes = a + b * n_envs through the two largest measured sizes, solved for `limit`."""
    ok = [r for r in rows if "error" not in r and r.get("xla_program_bytes")]
    if limit is None or len(ok) < 2:
        return None
    lo, hi = sorted(ok, key=lambda r: r["n_envs"])[-2:]
    slope = (hi["xla_program_bytes"] - lo["xla_program_bytes"]) / (hi["n_envs"] - lo["n_envs"])
    if slope <= 0:
        return None
    base = hi["xla_program_bytes"] - slope * hi["n_envs"]
    return {
        "bytes_per_env": slope,
        "fixed_bytes": base,
        "limit_bytes": limit,
        "largest_n_envs_extrapolated": int((limit - base) / slope),
        "from_sizes": [lo["n_envs"], hi["n_envs"]],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", default=None, help="preset(s), comma-separated")
    p.add_argument("--n-envs", default="32,256", help="comma-separated env counts")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-run", action="store_true", help="compile only (no device peak)")
    p.add_argument("--check-fit", action="store_true", help="compile at the extrapolated size")
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per child")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--child", nargs=2, metavar=("CONFIG", "N_ENVS"), help=argparse.SUPPRESS)
    p.add_argument("--child-run", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        row = child(args.child[0], int(args.child[1]), args.set, bool(args.child_run))
        print(json.dumps(row))
        return 0
    configs = [c for arg in (args.config or [",".join(CONFIGS)]) for c in arg.split(",") if c]
    sizes = benchlib.parse_sizes(args.n_envs)
    m = benchlib.machine()
    rows, fits = [], {}
    for path in configs:
        mine = []
        for n in sizes:
            r = run_child(path, n, args.set, not args.no_run, args.timeout)
            rows.append(r)
            mine.append(r)
            benchlib.write_json(args.json, "memory", m, False, rows=rows, fits=fits)
            print(f"  {path} {n} envs: {r.get('error') or _gib(r.get('xla_program_bytes'))}",
                  file=sys.stderr, flush=True)  # fmt: skip
        limit = next((r["device_limit_bytes"] for r in mine if r.get("device_limit_bytes")), None)
        fit = largest_fit(mine, limit or benchlib.host_memory_bytes())
        if fit is not None and args.check_fit:
            check = run_child(path, fit["largest_n_envs_extrapolated"], args.set, False,
                              args.timeout)  # fmt: skip
            fit["check"] = {k: check.get(k) for k in ("n_envs", "xla_program_bytes", "error")}
        fits[path] = fit
        benchlib.write_json(args.json, "memory", m, False, rows=rows, fits=fits)
    print(f"# Peak memory of one training update: {benchlib.machine_line(m)}")
    print(
        benchlib.table(
            ["config", "envs x rollout", "XLA program GiB", "device peak GiB", "host peak GiB"],
            [
                (
                    r["config"],
                    f"{r['n_envs']} x {r.get('rollout_steps', '?')}",
                    r.get("error") or _gib(r.get("xla_program_bytes")),
                    _gib(r.get("device_peak_bytes")),
                    _gib(r.get("host_peak_bytes")),
                )
                for r in rows
            ],
        )
    )
    for path, fit in fits.items():
        if fit:
            print(
                f"{path}: {fit['bytes_per_env'] / 2**20:.2f} MiB per env; about "
                f"{fit['largest_n_envs_extrapolated']:,d} envs fit in "
                f"{_gib(fit['limit_bytes'])} GiB (extrapolated from {fit['from_sizes']})"
            )
    benchlib.write_json(args.json, "memory", m, True, rows=rows, fits=fits)
    return 0


def _gib(x) -> str:
    return "-" if x is None else f"{x / 2**30:.3f}"


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
