"""Plot steps/s against the number of envs from benchmark JSON files (log-log PNG).

    python benchmarks/bench_plot.py world_cpu.json world_gpu.json --out docs/img/perf_world.png

Reads the `rows` of bench_world_speed, bench_rollout_speed or bench_train_speed JSON
(each row: n_envs, steps_per_s, and world or config); one line per (world or config,
device), so files from the CPU and a GPU share one figure. bench_ceiling JSON gives two
lines per file, the preset's and its zero-cost twin's training steps/s; with
`--ceiling-fraction` the figure is instead the preset's fraction of its ceiling against
the env count (linear axis, the issue's 60% drawn as a dashed line).

    python benchmarks/bench_plot.py ceiling_cpu.json ceiling_gpu.json --ceiling-fraction \
        --out docs/img/perf_ceiling_fraction.png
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
    "ceiling": "Training steps/s: the preset and its zero-cost twin",
}
TARGET_FRACTION = 0.6  # issue 8's target share of the zero-cost ceiling


def _device(payload: dict) -> str:
    """The card, or for a CPU its model, as the line's name."""
    m = payload.get("machine", {})
    kind = m.get("device_kind", "?")
    return f"{kind} ({m['cpu_model']})" if kind == "cpu" and m.get("cpu_model") else kind


def ceiling_series(payload: dict) -> dict[str, list[tuple[int, float]]]:
    """bench_ceiling rows: the preset's and the twin's training steps/s against envs."""
    device = _device(payload)
    lines: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for row in payload.get("rows", []):
        for part, name in (("preset", None), ("affine", "zero-cost twin")):
            entry = row.get(part, {})
            sps = entry.get("train", {}).get("steps_per_s")
            if sps is None:
                continue
            label = f"{name or entry.get('world', part)}, {device}"
            lines[label].append((int(row["n_envs"]), float(sps)))
    return lines


def fraction_series(payload: dict) -> dict[str, list[tuple[int, float]]]:
    """bench_ceiling rows: the preset's training fraction of its ceiling against envs,
    the median of paired calls where the file has it, else the ratio of the medians."""
    device = _device(payload)
    points = []
    for r in payload.get("rows", []):
        fraction = r.get("train_fraction_paired")
        if fraction is None:
            fraction = r.get("train_fraction_of_ceiling")
        if fraction is not None:
            points.append((int(r["n_envs"]), float(fraction)))
    return {device: points} if points else {}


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
    ap.add_argument(
        "--ceiling-fraction",
        action="store_true",
        help="bench_ceiling JSON only: plot the preset's fraction of its ceiling",
    )
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    payloads = [json.loads(Path(p).read_text()) for p in args.json]
    kinds = {p.get("benchmark") for p in payloads}
    if args.ceiling_fraction and kinds != {"ceiling"}:
        ap.error(f"--ceiling-fraction reads bench_ceiling JSON only, got {sorted(map(str, kinds))}")
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    used: set[str] = set()
    for path, payload in zip(args.json, payloads, strict=True):
        if args.ceiling_fraction:
            lines = fraction_series(payload)
        elif payload.get("benchmark") == "ceiling":
            lines = ceiling_series(payload)
        else:
            lines = series(payload)
        for label, points in lines.items():
            if label in used:  # two files from the same kind of device: name the file
                label = f"{label} ({Path(path).stem})"
            used.add(label)
            points.sort()
            ax.plot([n for n, _ in points], [s for _, s in points], "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("number of envs")
    if args.ceiling_fraction:
        ax.axhline(TARGET_FRACTION, color="gray", ls="--", lw=1, label="issue 8's target")
        ax.set_ylim(0.0, 1.0)
        ax.set_ylabel("training steps/s, preset / zero-cost twin")
        title = args.title or "Fraction of the zero-cost ceiling at the same update"
    else:
        ax.set_yscale("log")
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
