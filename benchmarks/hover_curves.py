"""Training curves of copilot runs, grouped into arms: issue 33's hover factors.

    python benchmarks/hover_curves.py --runs RUN [RUN ...] --out docs/results/hover \\
        [--label hover16=2048x16 ...] [--progress-log LOG=LABEL ...] [--only REGEX] \\
        [--at 10,20,30,40]

Each RUN is a sweep folder (its <arm>_s<seed> run folders are read) or one run folder
(`rsajax.train`; its arm is the folder's name, or LABEL from `--label NAME=LABEL`). For
every arm, from each seed's `metrics.jsonl`, in windows of `--window` env steps: the
training episodes' time-limit rate (`timeout_rate`, weighted by the episodes that ended;
runs logged before the trainer recorded it have none), the crash rate, the undiscounted
constraint return J (d per run), lambda and |a_r|. A sweep's console log
(`--progress-log`, e.g. a GPU sweep whose metrics did not come back) gives the same but
the time-limit rate, from its progress lines. Writes OUT.png (the curves, mean over
seeds, the band min-max) and OUT.md / OUT.csv (those means at the `--at` marks, in
millions of env steps).

An arm hovers when its copilot lets most training episodes run into the time limit
(timeout rate above 0.5) while J stays below d: the constraint is violated, not met by
a safe hover.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import statistics
import sys
from pathlib import Path

METRICS = ("timeout", "crash", "J", "lambda", "residual_norm")
TITLES = {
    "timeout": "timeout rate (training episodes)",
    "crash": "crash rate (training episodes)",
    "J": "constraint return J (d dashed)",
    "lambda": "lambda (log scale)",
    "residual_norm": "|a_r|",
}
# a progress block of rsajax.sweep's log: "[###....]   917,504/40,370,176 ..." and then
# one line per run: "  paper_noisy_s0   J -54.51 lambda 10.000 |a_r| 0.777 crash 0.41"
_BLOCK = re.compile(r"^\[[#.]+\]\s+([\d,]+)/", re.M)
_RUN_LINE = re.compile(
    r"^\s+(\S+_s\d+)\s+J\s+(\S+)\s+lambda\s+(\S+)\s+\|a_r\|\s+(\S+)\s+crash\s+(\S+)", re.M
)


def _runs_of(root: Path) -> list[Path]:
    if (root / "metrics.jsonl").is_file():
        return [root]
    return sorted(p for p in root.iterdir() if (p / "metrics.jsonl").is_file())


_SEEDED = re.compile(r"(.+)_s(\d+)")  # a sweep's run name: <arm>_s<seed>


def arm_and_seed(name: str, prefix: str, alone: bool = False) -> tuple[str, int]:
    """('2048x16/noisy', 0) for a sweep's run noisy_s0 under prefix '2048x16'; a run
    folder given by itself (`alone`) is the arm `prefix`, its seed from a '_s<seed>'
    ending (else 0)."""
    match = _SEEDED.fullmatch(name)
    seed = int(match.group(2)) if match else 0
    if alone or not match:
        return prefix, seed
    return f"{prefix}/{match.group(1)}", seed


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
                # runs from before the trainer logged timeout_rate have no timeout rate: in
                # the goal-agnostic world nothing succeeds, so 1 - crash would count the
                # landings (coming to rest) with the time limits
                timed_out = (
                    sum(b["timeout_rate"] * b["episodes"] for b in ended) / n
                    if all("timeout_rate" in b for b in ended)
                    else float("nan")
                )
                crashed = sum(b["crash_rate"] * b["episodes"] for b in ended)
                out.append(
                    {
                        "steps": r["env_steps"],
                        "timeout": timed_out,
                        "crash": crashed / n,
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
        alone = (root / "metrics.jsonl").is_file()
        for run in _runs_of(root):
            arm, seed = arm_and_seed(run.name, prefix, alone)
            rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
            entry = arms.setdefault(arm, {"seeds": {}, "d": threshold_of(run)})
            entry["seeds"][seed] = windows(rows, width)
    return arms


def progress_windows(text: str) -> dict[str, list[dict]]:
    """run name -> windows from a sweep's progress log (rsajax.sweep's console lines):
    J, lambda, |a_r| and crash of each progress line (the chunk's last updates); no
    timeout rate (the lines do not give success)."""
    runs: dict[str, list[dict]] = {}
    starts = [(m.start(), int(m.group(1).replace(",", ""))) for m in _BLOCK.finditer(text)]
    for k, (start, steps) in enumerate(starts):
        end = starts[k + 1][0] if k + 1 < len(starts) else len(text)
        for m in _RUN_LINE.finditer(text, start, end):
            values = [float("nan") if v == "-" else float(v) for v in m.groups()[1:]]
            J, lam, residual, crash = values
            runs.setdefault(m.group(1), []).append(
                {"steps": steps, "timeout": float("nan"), "crash": crash, "J": J,
                 "lambda": lam, "residual_norm": residual}
            )  # fmt: skip
    return runs


def collect_progress(logs: list[str], arms: dict[str, dict]) -> None:
    """Add the runs of progress logs (FILE or FILE=LABEL) to `arms`."""
    for item in logs:
        path, _, label = item.partition("=")
        label = label or Path(path).parent.name
        for run, series in progress_windows(Path(path).read_text()).items():
            arm, seed = arm_and_seed(run, label)
            arms.setdefault(arm, {"seeds": {}, "d": None})["seeds"][seed] = series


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
                    if math.isfinite(near[-1][m]):  # a progress line without episodes
                        values[m].append(near[-1][m])
        out.append(
            {
                "mark": mark,
                "seeds": len(values["lambda"]),
                **{m: statistics.fmean(v) if v else float("nan") for m, v in values.items()},
            }
        )
    return out


def plot(arms: dict[str, dict], path: Path, xmax: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 8), sharex=True)
    for i, (arm, entry) in enumerate(sorted(arms.items())):
        color = f"C{i % 10}"
        series = list(entry["seeds"].values())
        length = min(len(s) for s in series)
        if length == 0:
            continue
        steps = [series[0][k]["steps"] / 1e6 for k in range(length)]
        for ax, m in zip(axes.flat, METRICS, strict=False):
            per_seed = [[s[k][m] for s in series] for k in range(length)]
            ax.plot(steps, [statistics.fmean(v) for v in per_seed], color=color,
                    label=f"{arm} ({len(series)} seeds)")  # fmt: skip
            ax.fill_between(steps, [min(v) for v in per_seed], [max(v) for v in per_seed],
                            color=color, alpha=0.15)  # fmt: skip
            if m == "J" and entry["d"] is not None:
                ax.axhline(entry["d"], color=color, linestyle="--", linewidth=0.8)
    for ax, m in zip(axes.flat, METRICS, strict=False):
        ax.set_title(TITLES[m])
        ax.grid(alpha=0.3)
        ax.set_xlabel("env steps (millions)")
        if xmax:
            ax.set_xlim(0, xmax / 1e6)
        if not any(math.isfinite(w[m]) for e in arms.values() for v in e["seeds"].values()
                   for w in v):  # fmt: skip
            ax.text(0.5, 0.5, "not in these runs' logs", ha="center", transform=ax.transAxes)
    handles, labels = axes[0][0].get_legend_handles_labels()
    axes[1][2].axis("off")
    axes[1][2].legend(handles, labels, fontsize=8, loc="center")
    axes[1][0].set_yscale("log")
    axes[0][2].set_ylim(bottom=-300)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="*", default=[], help="sweep or run folders")
    ap.add_argument(
        "--progress-log",
        action="append",
        default=[],
        metavar="FILE[=LABEL]",
        help="a sweep's console log (no timeout rate): its runs as arms LABEL/<arm>",
    )
    ap.add_argument("--only", default=None, help="keep the arms matching this regex")
    ap.add_argument("--out", required=True, help="output stem (.png, .md, .csv)")
    ap.add_argument("--label", action="append", default=[], metavar="FOLDER=LABEL")
    ap.add_argument("--window", type=float, default=1e6, help="env steps per window")
    ap.add_argument("--at", default="10,20,30,40", help="marks in millions of env steps")
    ap.add_argument("--xmax", type=float, default=None, help="figure: env steps shown")
    args = ap.parse_args(argv)
    labels = dict(item.split("=", 1) for item in args.label)
    arms = collect(args.runs, labels, args.window)
    collect_progress(args.progress_log, arms)
    if args.only:
        arms = {k: v for k, v in arms.items() if re.search(args.only, k)}
    if not arms:
        print("error: no runs in --runs or --progress-log", file=sys.stderr)
        return 2
    marks = [float(x) * 1e6 for x in args.at.split(",")]
    out = Path(args.out)
    plot(arms, out.with_suffix(".png"), args.xmax)
    header = "| arm | seeds | " + " | ".join(
        f"{m / 1e6:g}M: timeout / crash / J / lambda / \\|a_r\\|" for m in marks
    )
    lines = [header + " |", "|---" * (2 + len(marks)) + "|"]
    rows = []
    for arm, entry in sorted(arms.items()):
        cells = at_marks(entry, marks, args.window)
        rows += [{"arm": arm, **c} for c in cells]
        text = [
            f"{c['timeout']:.2f} / {c['crash']:.2f} / {c['J']:.0f} / {c['lambda']:.0f} / "
            f"{c['residual_norm']:.2f}"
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
