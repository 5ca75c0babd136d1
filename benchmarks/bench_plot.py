"""Plot steps/s against the number of envs from benchmark JSON files (log-log PNG).

    python benchmarks/bench_plot.py world_cpu.json world_gpu.json --out docs/img/perf_world.png

Reads the `rows` of bench_world_speed, bench_rollout_speed or bench_train_speed JSON
(each row: n_envs, steps_per_s, and world or config); one line per (world or config,
device), so files from the CPU and a GPU share one figure.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

TITLES = {
    "world_speed": "World steps/s (random actions, auto-reset)",
    "rollout_speed": "Rollout steps/s (world + pilot + copilot, no update)",
    "train_speed": "Training steps/s (rollout + PPO update)",
}


def series(payload: dict) -> dict[str, list[tuple[int, float]]]:
    device = payload.get("machine", {}).get("device_kind", "?")
    lines: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for row in payload.get("rows", []):
        if "steps_per_s" not in row:
            continue  # a failed or stalled run
        name = row.get("world") or row.get("config", "?")
        if row.get("config") and row.get("world"):
            name = f"{Path(row['config']).stem} ({row['world']})"
        lines[f"{name}, {device}"].append((int(row["n_envs"]), float(row["steps_per_s"])))
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", help="benchmark JSON files")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    payloads = [json.loads(Path(p).read_text()) for p in args.json]
    kinds = {p.get("benchmark") for p in payloads}
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for payload in payloads:
        for label, points in series(payload).items():
            points.sort()
            ax.plot([n for n, _ in points], [s for _, s in points], "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("number of envs")
    ax.set_ylabel("env steps per second")
    title = args.title or " / ".join(TITLES.get(k, str(k)) for k in sorted(kinds, key=str))
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
