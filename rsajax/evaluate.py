"""Score pilot-copilot pairs: `python -m rsajax.evaluate` and `evaluate(...)`.

`evaluate` flies all episodes at once: the world is vmapped over `n_episodes` envs and one
jitted `lax.scan` runs `max_steps` agent steps. Each env stops counting at its first done
step (its state, pilot state and statistics are frozen from then on), so there is no
Python loop over episodes and no auto-reset. The applied action is
clip(pilot_action + residual, -1, 1), stepped by rsajax.models.shared_control.step as in
training and play.

The CLI resolves models (the paper's release under ../shared/rsa_release by default, or the
project's own files), refuses bad input before anything is compiled, prints the rates with
95% Wilson intervals, and can write JSON, the paper's pilot x copilot matrix, figures and
a GIF. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax

from rsajax.console import to_console
from rsajax.envs import make
from rsajax.envs import names as world_names
from rsajax.evaluation import paper, plots, stats
from rsajax.evaluation.media import _single_plots, _single_record, write_video
from rsajax.evaluation.report import (
    _write_json,
    format_summary,
    matrix_markdown,
    paper_world,
    write_matrix_files,
)
from rsajax.evaluation.rollout import (
    Copilot,
    CopilotUnion,
    EvaluationError,
    PilotUnion,
    check_pair,
    evaluate,
)
from rsajax.evaluation.sources import (
    _RELEASE_COPILOT,
    DEFAULT_RELEASE,
    PILOT_KINDS,
    load_copilot_source,
    load_pilot,
    pilot_key,
    world_family,
)
from rsajax.io import compile_cache

__all__ = ["main"]


# ------------------------------------------------------------------------------- CLI


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise EvaluationError(f"empty model list {text!r}")
    return names


def build_parser() -> argparse.ArgumentParser:

    p = argparse.ArgumentParser(
        prog="python -m rsajax.evaluate",
        description="Score a pilot (with or without a copilot) over many episodes: success, "
        "crash and timeout rates with 95%% Wilson intervals, mean goal return, length and "
        "residual norm; or the paper's pilot x copilot matrix (--matrix).",
    )
    p.add_argument("--env", default="lunar_lander", choices=world_names(), help="world")
    p.add_argument("--pilot", default="laggy", help=f"pilot kind: {' | '.join(PILOT_KINDS)}")
    p.add_argument(
        "--pilot-model",
        default=None,
        help="expert/laggy/noisy: the expert's model file or folder (release .pt or project "
        ".npz); imitation: a folder of BC models. Default: the release under --release",
    )
    p.add_argument("--pilot-models-include", default=None, help="imitation: BC models to use (a,b)")
    p.add_argument("--pilot-models-exclude", default=None, help="imitation: BC models to leave out")
    p.add_argument("--p-repeat", type=float, default=0.8, help="laggy pilot repeat probability")
    p.add_argument("--p-noise", type=float, default=0.5, help="noisy pilot noise probability")
    p.add_argument("--p-switch", type=float, default=0.001, help="imitation switch probability")
    p.add_argument(
        "--copilot",
        default="none",
        help="none | release (the paper's imitation copilot) | a released .pt | a project "
        "copilot .npz (residual, diffusion or IDA: read from its header) | a training run folder",
    )
    p.add_argument(
        "--copilot-gamma",
        type=float,
        default=None,
        help="diffusion / IDA copilot: the forward-diffusion ratio in [0, 1] (default the file's)",
    )
    p.add_argument(
        "--ida-goals",
        type=int,
        default=None,
        help="IDA copilot: this many candidate goals, evenly over the pads (default the file's)",
    )
    p.add_argument("--deterministic-copilot", action="store_true", help="use the residual mean")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=1000, help="agent steps per episode at most")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--release", default=str(DEFAULT_RELEASE), help="the paper's release folder")
    p.add_argument("--json", default=None, help="write the scores to this JSON file")
    p.add_argument("--matrix", action="store_true", help="the paper's pilot x copilot table")
    p.add_argument("--copilots", default=None, help="--matrix: folder of trained runs, by name")
    p.add_argument(
        "--copilot-run",
        action="append",
        default=[],
        metavar="ROW=PATH",
        help="--matrix: the copilot of row laggy|noisy|imitation (repeatable)",
    )
    p.add_argument(
        "--no-release-row", action="store_true", help="--matrix: skip the released copilot's row"
    )
    p.add_argument(
        "--pilots",
        default="laggy,noisy,imitation",
        help="--matrix: the pilot columns (default laggy,noisy,imitation)",
    )
    p.add_argument("--out", default="runs/eval", help="--matrix: folder for CSV/JSON/Markdown")
    p.add_argument("--plots", default=None, help="write figures (PNG) into this folder")
    p.add_argument("--plot-episodes", type=int, default=40, help="episodes per trajectory panel")
    p.add_argument("--video", default=None, help="write a GIF of a few episodes here")
    p.add_argument("--video-episodes", type=int, default=3)
    p.add_argument("--video-every", type=int, default=2, help="GIF: keep every k-th step")
    p.add_argument(
        "--compile-cache",
        default=str(compile_cache.DEFAULT_BASE),
        help="JAX persistent compilation cache: this host's subfolder of this folder is "
        "used ('' to disable)",
    )
    return p


def _validate_args(args: argparse.Namespace) -> None:
    """Everything checkable about the flags, before any model is loaded or compiled."""
    if args.pilot not in PILOT_KINDS:
        raise EvaluationError(
            f"--pilot: unknown pilot kind {args.pilot!r}; choose one of {', '.join(PILOT_KINDS)}"
        )
    for flag in ("episodes", "max_steps", "plot_episodes", "video_episodes", "video_every"):
        if getattr(args, flag) < 1:
            raise EvaluationError(f"--{flag.replace('_', '-')} must be >= 1")
    for flag in ("p_repeat", "p_noise", "p_switch"):
        value = getattr(args, flag)
        if not 0.0 <= value <= 1.0 or math.isnan(value):
            raise EvaluationError(f"--{flag.replace('_', '-')} must be in [0, 1], got {value}")
    if (args.pilot_models_include or args.pilot_models_exclude) and args.pilot != "imitation":
        if not args.matrix:
            raise EvaluationError("--pilot-models-include/exclude apply to --pilot imitation")
    if args.pilot_model is not None and not Path(args.pilot_model).exists():
        raise EvaluationError(f"--pilot-model: {args.pilot_model} does not exist")
    if args.copilot not in ("none", "release") and not Path(args.copilot).exists():
        raise EvaluationError(f"--copilot: {args.copilot} does not exist")
    if args.copilots is not None and not Path(args.copilots).is_dir():
        raise EvaluationError(f"--copilots: {args.copilots} is not a folder")
    for item in args.copilot_run:
        row, _, path = item.partition("=")
        if row not in paper.COPILOT_ROWS[1:] or not path:
            raise EvaluationError(f"--copilot-run {item!r}: expected laggy|noisy|imitation=PATH")
        if not Path(path).exists():
            raise EvaluationError(f"--copilot-run {item!r}: {path} does not exist")
    if args.copilot_gamma is not None and not 0.0 <= args.copilot_gamma <= 1.0:
        raise EvaluationError(f"--copilot-gamma must be in [0, 1], got {args.copilot_gamma}")
    if args.ida_goals is not None and args.ida_goals < 1:
        raise EvaluationError(f"--ida-goals must be >= 1, got {args.ida_goals}")
    if (args.copilot_gamma is not None or args.ida_goals is not None) and args.matrix:
        raise EvaluationError("--copilot-gamma / --ida-goals apply to a single --copilot")
    for column in _names(args.pilots) or ():
        if column not in PILOT_KINDS:
            raise EvaluationError(f"--pilots: unknown pilot kind {column!r}")


def _pilot_from_args(args, kind: str | None = None, world_name: str | None = None):
    kind = kind or args.pilot
    model = args.pilot_model
    if args.matrix and kind != args.pilot:
        model = None  # --pilot-model belongs to --pilot's kind
    if args.matrix and model is not None and (kind == "imitation") != (args.pilot == "imitation"):
        model = None
    return load_pilot(
        kind,
        world_name or args.env,
        model,
        release_dir=args.release,
        include=_names(args.pilot_models_include) if kind == "imitation" else None,
        exclude=_names(args.pilot_models_exclude) if kind == "imitation" else None,
        p_repeat=args.p_repeat,
        p_noise=args.p_noise,
        p_switch=args.p_switch,
    )


def _timed_evaluate(
    world, params, pilot, copilot, args, key, record=None, n=None, record_actions=False
):
    start = time.perf_counter()
    result = evaluate(
        world,
        params,
        pilot,
        copilot,
        n or args.episodes,
        key,
        args.max_steps,
        deterministic_copilot=args.deterministic_copilot,
        record=record,
        record_actions=record_actions,
    )
    return result, time.perf_counter() - start


def run_single(args: argparse.Namespace) -> dict:

    world, params = make(args.env)
    family = world_family(args.env)
    pilot = _pilot_from_args(args)
    copilot = load_copilot_source(
        args.copilot,
        args.env,
        release_dir=args.release,
        gamma=args.copilot_gamma,
        n_goals=args.ida_goals,
    )
    check_pair(world, params, pilot, copilot)
    # With figures the pilot also flies without the copilot; a union makes both runs
    # share one compile.
    union = CopilotUnion([None] if copilot is None else [None, copilot])
    chosen = union.select(len(union.members) - 1)
    video_envs = min(args.video_episodes, args.episodes) if args.video else 0
    record = _single_record(family, bool(args.plots) and family == "lunar", video_envs)
    key = pilot_key(args.seed, args.pilot)
    result, seconds = _timed_evaluate(
        world, params, pilot, chosen, args, key, record=record, record_actions=bool(args.video)
    )
    summary = _describe(stats.summarize(result), args, pilot, copilot, seconds)
    print(f"{args.env}  pilot={pilot.name}  copilot={summary['copilot']}  seed={args.seed}")
    print(format_summary(summary))
    print(f"took {seconds:.1f} s (compile + {args.episodes} episodes) on {jax.devices()[0]}")
    if args.json:
        _write_json(args.json, summary)
        print(f"wrote {args.json}")
    if args.video:
        write_video(args.env, params, result, args)
    if args.plots:
        baseline = None
        if copilot is not None:
            baseline, _ = _timed_evaluate(
                world,
                params,
                pilot,
                union.select(0),
                args,
                key,
                record=record,
                record_actions=bool(args.video),
            )
            print(f"without the copilot: {format_summary(stats.summarize(baseline))}")
        _single_plots(args, pilot, copilot, summary, result, baseline)
    return summary


def _describe(summary: dict, args, pilot, copilot, seconds: float) -> dict:
    summary.update(
        env=args.env,
        pilot=pilot.name,
        pilot_source=getattr(pilot, "source", ""),
        copilot="none" if copilot is None else copilot.name,
        copilot_source="" if copilot is None else copilot.source,
        seed=args.seed,
        max_steps=args.max_steps,
        seconds=seconds,
    )
    return summary


# -------------------------------------------------------------------------- matrix


def _find_run(folder: Path, row: str, world_name: str) -> Path | None:
    """The run folder of `row` in `folder`: exactly `row`, `<world>_<row>`,
    `<family>_<row>`, else the one folder whose name contains `row`."""
    family = world_family(world_name)
    for name in (row, f"{world_name}_{row}", f"{family}_{row}"):
        if (folder / name).exists():
            return folder / name
    matches = [p for p in sorted(folder.iterdir()) if row in p.name and family in p.name]
    if not matches:
        matches = [p for p in sorted(folder.iterdir()) if row in p.name]
    if len(matches) > 1:
        raise EvaluationError(
            f"--copilots: several runs match {row!r} in {folder}: "
            f"{', '.join(p.name for p in matches)}; pick one with --copilot-run {row}=PATH"
        )
    return matches[0] if matches else None


def matrix_copilots(args: argparse.Namespace) -> dict[str, Copilot | None]:
    """Row name -> copilot (loaded and checked) for the matrix."""
    rows: dict[str, Copilot | None] = {"none": None}
    explicit = dict(item.split("=", 1) for item in args.copilot_run)
    for row in paper.COPILOT_ROWS[1:]:
        source = explicit.get(row)
        if source is None and args.copilots is not None:
            found = _find_run(Path(args.copilots), row, args.env)
            source = None if found is None else str(found)
        if source is not None:
            rows[row] = load_copilot_source(source, args.env, release_dir=args.release)
    family = world_family(args.env)
    release = Path(args.release) / _RELEASE_COPILOT.get(family, "")
    if not args.no_release_row and family in _RELEASE_COPILOT and release.exists():
        rows["imitation (released)"] = load_copilot_source(
            "release", args.env, release_dir=args.release
        )
    return rows


def run_matrix(args: argparse.Namespace) -> dict:

    world, params = make(args.env)
    pilot_kinds = _names(args.pilots) or list(paper.PILOT_COLUMNS)
    start = time.perf_counter()
    pilots = {kind: _pilot_from_args(args, kind) for kind in pilot_kinds}
    copilots = matrix_copilots(args)
    for pilot in pilots.values():  # every pair traced before any compile
        for copilot in copilots.values():
            check_pair(world, params, pilot, copilot)
    print(
        f"{args.env}: rows {', '.join(copilots)}; pilots {', '.join(pilot_kinds)}; "
        f"{args.episodes} episodes per cell"
    )
    # One compiled rollout serves every cell (see PilotUnion).
    pilot_union = PilotUnion(list(pilots.values()))
    copilot_union = CopilotUnion(list(copilots.values()))
    cells: dict[str, dict[str, dict]] = {}
    for r, (row, copilot) in enumerate(copilots.items()):
        cells[row] = {}
        for c, (kind, pilot) in enumerate(pilots.items()):
            # One key per pilot column: rows of a column fly the same terrains and initial
            # pushes, so they differ by the copilot alone.
            key = pilot_key(args.seed, kind)
            result, seconds = _timed_evaluate(
                world, params, pilot_union.select(c), copilot_union.select(r), args, key
            )
            summary = stats.summarize(result)
            summary.update(
                pilot=pilot.name,
                pilot_source=getattr(pilot, "source", ""),
                copilot=row,
                copilot_source="" if copilot is None else copilot.source,
                seconds=seconds,
            )
            cells[row][kind] = summary
            print(
                f"  [{r * len(pilots) + c + 1}/{len(pilots) * len(copilots)}] copilot {row:>20}"
                f"  pilot {kind:>9}: success {summary['success_rate']:.3f}  crash "
                f"{summary['crash_rate']:.3f}  return {summary['mean_return']:7.1f}  "
                f"({seconds:.1f} s)",
                flush=True,
            )
    total = time.perf_counter() - start
    markdown = matrix_markdown(args.env, cells, pilot_kinds, total)
    print()
    print(markdown)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{args.env}_matrix"
    payload = {
        "env": args.env,
        "episodes": args.episodes,
        "seed": args.seed,
        "max_steps": args.max_steps,
        "seconds": total,
        "device": str(jax.devices()[0]),
        "cells": cells,
        "paper": paper.PAPER_TABLES.get(paper_world(args.env)),
    }
    write_matrix_files(stem, payload, markdown)
    print(f"wrote {stem}.json, .csv, .md")
    print(f"matrix took {total:.1f} s on {jax.devices()[0]}")
    if args.plots:
        path = plots.outcome_bars(
            cells,
            Path(args.plots) / f"{args.env}_matrix_bars.png",
            paper=paper.PAPER_TABLES.get(paper_world(args.env)),
            title=f"{args.env}: {args.episodes} episodes per bar",
        )
        print(f"wrote {path}")
    if args.json:
        _write_json(args.json, payload)
    return payload


def _enable_compile_cache(base: str | None) -> None:
    """JAX's persistent compilation cache in this host's folder under `base`
    (rsajax.io.compile_cache): a second run of the same evaluation skips the world's long
    compile (minutes for the lunar solver on a small CPU)."""
    if not base:
        return
    compile_cache.enable(base, min_compile_secs=5.0)


def main(argv: Sequence[str] | None = None) -> int:
    to_console()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _validate_args(args)
        _enable_compile_cache(args.compile_cache)
        if args.matrix:
            run_matrix(args)
        else:
            run_single(args)
    except EvaluationError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
