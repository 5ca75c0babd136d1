"""Reports of an evaluation: the summary block, the paper's matrix as Markdown beside
its published values, and the matrix's JSON, CSV and Markdown files.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

from rsajax.evaluation import paper


def _format_rate(summary: dict, metric: str) -> str:
    lo, hi = summary["intervals"][f"{metric}_rate"]["wilson"]
    return f"{summary[f'{metric}_rate']:.3f} [{lo:.3f}, {hi:.3f}]"


def format_summary(summary: dict) -> str:
    """One human-readable block of a `stats.summarize` dict."""
    return (
        f"success {_format_rate(summary, 'success')}  crash {_format_rate(summary, 'crash')}  "
        f"timeout {_format_rate(summary, 'timeout')}  (95% Wilson)\n"
        f"return {summary['mean_return']:.1f} +- {summary['return_se']:.1f} (se)  "
        f"length {summary['mean_length']:.0f}  |a_r| {summary['mean_residual_norm']:.3f}  "
        f"episodes {summary['episodes']}"
    )


def _write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=float) + "\n")


def paper_world(world_name: str) -> str:
    """The world whose paper table scores `world_name`: a `<world>_paper` variant (the
    reference simulator's quirks, e.g. drone_reacher_paper) is scored against <world>."""
    base = world_name.removesuffix("_paper")
    return base if base in paper.PAPER_TABLES else world_name


def _paper_cell(world_name: str, metric: str, row: str, pilot: str) -> float | None:
    return paper.paper_value(paper_world(world_name), metric, row.split(" ")[0], pilot)


def matrix_markdown(world_name: str, cells: dict, pilots: Sequence[str], seconds: float) -> str:
    """Three Markdown tables (success, crash, return), ours beside the paper's."""
    has_paper = paper_world(world_name) in paper.PAPER_TABLES
    lines = []
    for metric, label in (
        ("success", "success rate"),
        ("crash", "crash rate"),
        ("reward", "mean goal return"),
    ):
        header = ["copilot"]
        for p in pilots:
            header.append(f"{p} pilot")
            if has_paper:
                header.append("paper")
        lines.append(
            f"**{world_name}: {label}**" + (" (95% Wilson)" if metric != "reward" else " (+- se)")
        )
        lines.append("")
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        for row, by_pilot in cells.items():
            out = [row]
            for p in pilots:
                s = by_pilot.get(p)
                if s is None:
                    out.append("-")
                elif metric == "reward":
                    out.append(f"{s['mean_return']:.1f} +- {s['return_se']:.1f}")
                else:
                    out.append(_format_rate(s, metric))
                if has_paper:
                    ref = _paper_cell(world_name, metric, row, p)
                    out.append("-" if ref is None else f"{ref:g}")
            lines.append("| " + " | ".join(out) + " |")
        lines.append("")
    if has_paper and not paper.RETURNS_COMPARABLE.get(paper_world(world_name), True):
        lines.append(
            "The paper's drone return column is not this goal return (spec-training.md): "
            "compare rates only."
        )
    episodes = {s["episodes"] for row in cells.values() for s in row.values()}
    lines.append(
        f"{', '.join(map(str, sorted(episodes)))} episodes per cell; took {seconds:.0f} s in all."
    )
    return "\n".join(lines) + "\n"


def write_matrix_files(stem: Path, payload: dict, markdown: str) -> None:
    """STEM.json (the payload of `python -m rsajax.evaluate --matrix`), STEM.csv (one row
    per cell, the paper's values beside ours) and STEM.md (`matrix_markdown`)."""
    env, cells = payload["env"], payload["cells"]
    _write_json(stem.with_suffix(".json"), payload)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "copilot",
                "pilot",
                "episodes",
                "success_rate",
                "success_low",
                "success_high",
                "crash_rate",
                "crash_low",
                "crash_high",
                "timeout_rate",
                "mean_return",
                "return_se",
                "mean_length",
                "mean_residual_norm",
                "paper_success",
                "paper_crash",
                "paper_reward",
                "seconds",
            ]
        )
        for row, by_pilot in cells.items():
            for kind, s in by_pilot.items():
                iv = s["intervals"]
                refs = [_paper_cell(env, m, row, kind) for m in paper.METRICS]
                writer.writerow(
                    [
                        row,
                        kind,
                        s["episodes"],
                        s["success_rate"],
                        *iv["success_rate"]["wilson"],
                        s["crash_rate"],
                        *iv["crash_rate"]["wilson"],
                        s["timeout_rate"],
                        s["mean_return"],
                        s["return_se"],
                        s["mean_length"],
                        s["mean_residual_norm"],
                        *["" if v is None else v for v in refs],
                        s["seconds"],
                    ]
                )
    stem.with_suffix(".md").write_text(markdown)
