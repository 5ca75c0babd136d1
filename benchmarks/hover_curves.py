"""Training curves of copilot runs, grouped into arms: issue 33's hover factors.

    python benchmarks/hover_curves.py --runs RUN [RUN ...] --out docs/results/hover \\
        [--label hover16=2048x16 ...] [--at 10,20,30,40]

Each RUN is a sweep folder (its <arm>_s<seed> run folders are read) or one run folder
(`rsajax.train`; its arm is the folder's name, or LABEL from `--label NAME=LABEL`). For
every arm, from each seed's `metrics.jsonl`, in windows of `--window` env steps: the
training episodes' timeout rate (1 - success - crash, weighted by the episodes that ended),
the undiscounted constraint return J (d per run), lambda and |a_r|. Writes OUT.png (the
four curves, mean over seeds, the band min-max) and OUT.md / OUT.csv (those means at the
`--at` marks, in millions of env steps).

An arm hovers when its copilot lets most training episodes run into the time limit
(timeout rate above 0.5) while J stays below d: the constraint is violated, not met by
a safe hover.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import sys
from pathlib import Path

METRICS = ("timeout", "J", "lambda", "residual_norm")
TITLES = {
    "timeout": "timeout rate (training episodes)",
    "J": "constraint return J (d dashed)",
    "lambda": "lambda",
    "residual_norm": "|a_r|",
}


def _runs_of(root: Path) -> list[Path]:
    if (root / "metrics.jsonl").is_file():
        return [root]
    return sorted(p for p in root.iterdir() if (p / "metrics.jsonl").is_file())


def arm_and_seed(run: Path, prefix: str) -> tuple[str, int]:
    """('2048x16/noisy', 0) for a sweep's noisy_s0 under prefix '2048x16'; a run folder of
    its own is its prefix's arm, seed 0."""
    match = re.fullmatch(r"(.+)_s(\d+)", run.name)
    if (run / "metrics.jsonl").is_file() and run.name == prefix or not match:
        return prefix, 0
    return f"{prefix}/{match.group(1)}", int(match.group(2))


def threshold_of(run: Path) -> float | None:
    config = run / "config.yaml"
    if not config.is_file():
        return None
    import yaml

    return yaml.safe_load(config.read_text()).get("lagrange", {}).get("threshold")


def windows(rows: list[dict], width: float) -> list[dict]:
    """The metrics rows in windows of `width` env steps: each window's end (steps) and
    its timeout rate, J (episode-weighted), lambda and |a_r| (means over updates)."""
    out, bucket, edge = [], [], width
    for r in rows:
        bucket.append(r)
        if r["env_steps"] >= edge:
            ended = [b for b in bucket if b["episodes"] > 0]
            n = sum(b["episodes"] for b in ended)
            if n > 0:
                done = sum((b["success_rate"] + b["crash_rate"]) * b["episodes"] for b in ended)
                out.append(
                    {
                        "steps": r["env_steps"],
                        "timeout": 1.0 - done / n,
                        "J": sum(b["constraint_return"] * b["episodes"] for b in ended) / n,
                        "lambda": statistics.fmean(b["lambda"] for b in bucket),
                        "residual_norm": statistics.fmean(b["residual_norm"] for b in bucket),
                    }
                )
            bucket, edge = [], edge + width
    return out


def collect(roots: list[str], labels: dict[str, str], width: float) -> dict[str, dict]:
    """arm -> {"seeds": {seed: windows}, "d": threshold}."""
    arms: dict[str, dict] = {}
    for root in map(Path, roots):
        prefix = labels.get(root.name, root.name)
        for run in _runs_of(root):
            arm, seed = arm_and_seed(run, prefix)
            rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
            entry = arms.setdefault(arm, {"seeds": {}, "d": threshold_of(run)})
            entry["seeds"][seed] = windows(rows, width)
    return arms


def at_marks(entry: dict, marks: list[float], width: float) -> list[dict]:
    """Per mark (env steps): the mean over seeds of each metric in the window ending
    nearest the mark (seeds that reached it), and how many seeds did."""
    out = []
    for mark in marks:
        values = {m: [] for m in METRICS}
        for series in entry["seeds"].values():
            near = [w for w in series if abs(w["steps"] - mark) <= width / 2 + 1]
            if near:
                for m in METRICS:
                    values[m].append(near[-1][m])
        out.append(
            {
                "mark": mark,
                "seeds": len(values["J"]),
                **{m: statistics.fmean(v) if v else float("nan") for m, v in values.items()},
            }
        )
    return out


def plot(arms: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    for i, (arm, entry) in enumerate(sorted(arms.items())):
        color = f"C{i % 10}"
        series = list(entry["seeds"].values())
        length = min(len(s) for s in series)
        if length == 0:
            continue
        steps = [series[0][k]["steps"] / 1e6 for k in range(length)]
        for ax, m in zip(axes.flat, METRICS, strict=True):
            per_seed = [[s[k][m] for s in series] for k in range(length)]
            ax.plot(steps, [statistics.fmean(v) for v in per_seed], color=color,
                    label=f"{arm} ({len(series)} seeds)")  # fmt: skip
            ax.fill_between(steps, [min(v) for v in per_seed], [max(v) for v in per_seed],
                            color=color, alpha=0.15)  # fmt: skip
            if m == "J" and entry["d"] is not None:
                ax.axhline(entry["d"], color=color, linestyle="--", linewidth=0.8)
    for ax, m in zip(axes.flat, METRICS, strict=True):
        ax.set_title(TITLES[m])
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("env steps (millions)")
    axes[0][0].legend(fontsize=7)
    axes[1][1].set_yscale("log")
    axes[0][1].set_ylim(bottom=-300)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True, help="sweep or run folders")
    ap.add_argument("--out", required=True, help="output stem (.png, .md, .csv)")
    ap.add_argument("--label", action="append", default=[], metavar="FOLDER=LABEL")
    ap.add_argument("--window", type=float, default=1e6, help="env steps per window")
    ap.add_argument("--at", default="10,20,30,40", help="marks in millions of env steps")
    args = ap.parse_args(argv)
    labels = dict(item.split("=", 1) for item in args.label)
    arms = collect(args.runs, labels, args.window)
    if not arms:
        print("error: no metrics.jsonl under --runs", file=sys.stderr)
        return 2
    marks = [float(x) * 1e6 for x in args.at.split(",")]
    out = Path(args.out)
    plot(arms, out.with_suffix(".png"))
    header = "| arm | seeds | " + " | ".join(
        f"{m / 1e6:g}M: timeout / J / lambda / \\|a_r\\|" for m in marks
    )
    lines = [header + " |", "|---" * (2 + len(marks)) + "|"]
    rows = []
    for arm, entry in sorted(arms.items()):
        cells = at_marks(entry, marks, args.window)
        rows += [{"arm": arm, **c} for c in cells]
        text = [
            f"{c['timeout']:.2f} / {c['J']:.0f} / {c['lambda']:.0f} / {c['residual_norm']:.2f}"
            if c["seeds"]
            else "-"
            for c in cells
        ]
        lines.append(f"| {arm} | {len(entry['seeds'])} | " + " | ".join(text) + " |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    with out.with_suffix(".csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["arm", "mark", "seeds", *METRICS])
        writer.writeheader()
        writer.writerows(rows)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
