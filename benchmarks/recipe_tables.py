"""Issue 21's tables from a sweep folder and an `eval_many.py` JSON.

    python benchmarks/recipe_tables.py --runs RUN [RUN ...] --eval eval_recipe.json \\
        --out docs/results/recipe

Runs are named <arm>_s<seed> (rsajax.sweep). For each arm, over its seeds: the success
and crash rates with each pilot (mean, and min-max over seeds), and from each run's last
50 updates of training: the constraint return J (d per run), lambda and |a_r|; an arm
"hovers" when its copilots with the noisy pilot end neither way in most episodes (a
timeout rate above 0.5 with success below 0.1). Writes OUT.md (the tables) and OUT.csv
(one row per run and pilot).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import sys
from pathlib import Path

# the paper's Table I (spec-training.md): row -> pilot -> (success, crash)
PAPER = {
    "none": {"laggy": (0.389, 0.567), "noisy": (0.199, 0.794), "imitation": (0.003, 0.996)},
    "laggy": {"laggy": (0.552, 0.397), "noisy": (0.493, 0.495), "imitation": (0.009, 0.988)},
    "noisy": {"laggy": (0.828, 0.073), "noisy": (0.866, 0.036), "imitation": (0.147, 0.481)},
    "imitation": {"laggy": (0.624, 0.293), "noisy": (0.602, 0.161), "imitation": (0.003, 0.015)},
}


def arm_of(copilot: str) -> tuple[str, int | None]:
    """('blind_g99_l10', 2) from '.../blind_g99_l10_s2/copilot.npz'; ('none', None) else."""
    match = re.search(r"([A-Za-z0-9._-]+)_s(\d+)/copilot[^/]*\.npz$", copilot)
    if match is None:
        return copilot, None
    return match.group(1), int(match.group(2))


def training_tail(run: Path, last: int = 50) -> dict:
    """Means over the last `last` updates' metrics of a run folder (J, lambda, |a_r|)."""
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    tail = rows[-last:]
    ended = [r for r in tail if r["episodes"] > 0]
    weight = sum(r["episodes"] for r in ended) or 1
    return {
        "env_steps": rows[-1]["env_steps"] if rows else 0,
        "J": sum(r["constraint_return"] * r["episodes"] for r in ended) / weight,
        "lambda": statistics.fmean(r["lambda"] for r in tail) if tail else float("nan"),
        "residual_norm": statistics.fmean(r["residual_norm"] for r in tail)
        if tail
        else float("nan"),
        "train_crash": sum(r["crash_rate"] * r["episodes"] for r in ended) / weight,
    }


def _spread(values: list[float]) -> str:
    if not values:
        return "-"
    mean = statistics.fmean(values)
    if len(values) == 1:
        return f"{mean:.3f}"
    return f"{mean:.3f} ({min(values):.3f}-{max(values):.3f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True, help="sweep folders")
    ap.add_argument("--eval", required=True, help="eval_many.py JSON")
    ap.add_argument("--out", required=True, help="output path stem (.md and .csv)")
    ap.add_argument("--hover-pilot", default="noisy")
    args = ap.parse_args(argv)

    payload = json.loads(Path(args.eval).read_text())
    records = payload["records"]
    folders = {}
    for root in args.runs:
        for run in sorted(Path(root).iterdir()):
            if (run / "metrics.jsonl").is_file():
                folders[run.name] = run
    pilots = list(dict.fromkeys(r["pilot"] for r in records))
    by_arm: dict[str, dict] = {}
    rows = []
    for r in records:
        arm, seed = arm_of(r["copilot"])
        entry = by_arm.setdefault(arm, {"seeds": set(), "cells": {}})
        if seed is not None:
            entry["seeds"].add(seed)
        entry["cells"].setdefault(r["pilot"], []).append(r)
        tail = {}
        if seed is not None and f"{arm}_s{seed}" in folders:
            tail = training_tail(folders[f"{arm}_s{seed}"])
        rows.append({"arm": arm, "seed": seed, **{k: r[k] for k in r if k != "copilot"}, **tail})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.with_suffix(".csv").open("w", newline="") as f:
        fields = sorted({k for row in rows for k in row if not isinstance(row[k], list)})
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)

    lines = [
        f"Evaluation: {payload['episodes']} episodes per cell, seed {payload['seed']}, "
        f"{payload['machine'].get('device_kind', payload['machine'].get('backend', '?'))}; "
        "mean over seeds (min-max).",
        "",
        "| arm | seeds | steps | "
        + " | ".join(f"{p}: success / crash" for p in pilots)
        + " | J (last 50) | lambda | \\|a_r\\| | hovers |",
        "|---" * (5 + len(pilots) + 3) + "|",
    ]
    for arm, entry in by_arm.items():
        seeds = sorted(entry["seeds"])
        tails = [training_tail(folders[f"{arm}_s{s}"]) for s in seeds if f"{arm}_s{s}" in folders]
        cells = []
        for p in pilots:
            got = entry["cells"].get(p, [])
            cells.append(
                f"{_spread([g['success_rate'] for g in got])} / "
                f"{_spread([g['crash_rate'] for g in got])}"
            )
        hover_cells = entry["cells"].get(args.hover_pilot, [])
        hovers = sum(1 for g in hover_cells if g["timeout_rate"] > 0.5 and g["success_rate"] < 0.1)
        steps = f"{tails[0]['env_steps'] / 1e6:.1f}M" if tails else "-"
        lines.append(
            f"| {arm} | {','.join(map(str, seeds)) or '-'} | {steps} | "
            + " | ".join(cells)
            + f" | {_spread([t['J'] for t in tails])} | "
            + f"{_spread([t['lambda'] for t in tails])} | "
            + f"{_spread([t['residual_norm'] for t in tails])} | "
            + (f"{hovers} of {len(hover_cells)}" if hover_cells else "-")
            + " |"
        )
    lines += ["", "The paper's Table I (success / crash):", ""]
    lines += [
        f"| {row} | " + " | ".join(f"{p}: {s:.3f} / {c:.3f}" for p, (s, c) in cells.items()) + " |"
        for row, cells in PAPER.items()
    ]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
