"""Figures of evaluations (matplotlib, Agg backend, written as PNG).

- `lunar_tracks(result)`: lander paths in world metres from an `EvalResult` recorded with
  `record=lunar_position` (plus the terrain, pad and target of each episode).
- `trajectory_figure(panels, path)`: the paper's Figure 1: x, y paths coloured by outcome
  (success / crash / timeout / neither), a marker every `marker_every` steps, one panel
  per (world, copilot) side by side; Lunar Lander paths are drawn relative to the pad's
  centre, Lunar Reacher paths relative to the target's centre, so that every episode's
  goal sits at the same place (each episode's terrain is drawn faintly, shifted alike).
- `outcome_bars(rows, path)`: the paper's Figure 5: success and crash rates per pilot,
  one bar per copilot, with 95% Wilson intervals, optionally the paper's values as ticks.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "OUTCOME_COLORS",
    "LunarTracks",
    "lunar_position",
    "lunar_tracks",
    "trajectory_figure",
    "outcome_bars",
]

# Lunar constants of the observation layout (spec-lunar.md), to map observations back to
# world metres without importing the world.
_W, _H = 20.0, 400.0 / 30.0
_HELIPAD_Y = _H / 4
_OBS_Y0 = _HELIPAD_Y + 18.0 / 30.0  # helipad_y + LEG_DOWN / SCALE
_CHUNK = _W / 10  # terrain chunk spacing; the pad spans the centre chunk +- one chunk

OUTCOME_COLORS = {
    "success": "#2ca02c",
    "crash": "#d62728",
    "timeout": "#1f77b4",
    "neither": "#7f7f7f",
}


def _pyplot():
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def lunar_position(state: Any) -> Any:
    """`record` function for `evaluate`: the hull's observation x, y ([n, 2])."""
    return state.obs[..., :2]


def _obs_to_world(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    return np.stack([xy[..., 0] * (_W / 2) + _W / 2, xy[..., 1] * (_H / 2) + _OBS_Y0], axis=-1)


@dataclass
class LunarTracks:
    """Paths and scenery of n lunar episodes, world metres.

    paths [n, T+1, 2] (reset position first; NaN after the episode ended), outcome [n]
    ('success' | 'crash' | 'timeout' | 'neither'), pad_x, pad_x1, pad_x2 [n], terrain
    [n, 11, 2], target [n, 2] or None, target_radius.
    """

    paths: np.ndarray
    outcome: np.ndarray
    pad_x: np.ndarray
    pad_x1: np.ndarray
    pad_x2: np.ndarray
    terrain: np.ndarray
    target: np.ndarray | None = None
    target_radius: float = 25.0 / 30.0


def _outcomes(result: Any) -> np.ndarray:
    success = np.asarray(result.success, bool)
    crash = np.asarray(result.crash, bool)
    timeout = np.asarray(result.timeout, bool)
    out = np.full(success.shape, "neither", dtype=object)
    out[timeout] = "timeout"
    out[crash] = "crash"
    out[success] = "success"
    return out


def lunar_tracks(result: Any, target: np.ndarray | None = None) -> LunarTracks:
    """LunarTracks from an EvalResult recorded with `lunar_position`.

    `target` [n, 2] (Lunar Reacher's target centres, not in the observation) may be given;
    otherwise none is drawn.
    """
    if result.trajectory is None or result.alive is None:
        raise ValueError("the result holds no trajectory: evaluate(..., record=lunar_position)")
    first_obs = np.asarray(result.initial_state.obs)
    recorded = np.asarray(result.trajectory)  # [n, T, 2] observation x, y after each step
    alive = np.asarray(result.alive, bool)  # [n, T]
    paths = np.concatenate([first_obs[:, None, :2], recorded], axis=1)
    paths = _obs_to_world(paths)
    shown = np.concatenate([np.ones((alive.shape[0], 1), bool), alive], axis=1)
    paths[~shown] = np.nan
    pad_x = first_obs[:, 8] * (_W / 2) + _W / 2
    terrain_obs = first_obs[:, 9:31].reshape(-1, 11, 2)
    terrain = _obs_to_world(terrain_obs)
    return LunarTracks(
        paths=paths,
        outcome=_outcomes(result),
        pad_x=pad_x,
        pad_x1=pad_x - _CHUNK,
        pad_x2=pad_x + _CHUNK,
        terrain=terrain,
        target=None if target is None else np.asarray(target, np.float64),
    )


def _draw_lunar_panel(ax, tracks: LunarTracks, title: str, marker_every: int) -> None:
    import matplotlib.patches as mpatches

    reacher = tracks.target is not None
    origin = tracks.target if reacher else np.stack([tracks.pad_x, np.zeros_like(tracks.pad_x)], -1)
    for terrain, o in zip(tracks.terrain, origin, strict=True):
        shifted = terrain - (o if reacher else [o[0], 0.0])
        ax.plot(shifted[:, 0], shifted[:, 1], color="0.8", lw=0.6, zorder=1)
    if reacher:
        ax.add_patch(
            mpatches.Circle((0, 0), tracks.target_radius, fill=False, color="#17becf", lw=1.5)
        )
        ax.plot(0, 0, "+", color="#17becf", ms=8, zorder=4)
    else:
        ax.plot([-_CHUNK, _CHUNK], [_HELIPAD_Y, _HELIPAD_Y], color="k", lw=2.5, zorder=3)
        for x in (-_CHUNK, _CHUNK):
            ax.plot([x, x], [_HELIPAD_Y, _HELIPAD_Y + 50 / 30], color="k", lw=1, zorder=3)
            ax.add_patch(
                mpatches.Polygon(
                    [
                        [x, _HELIPAD_Y + 50 / 30],
                        [x, _HELIPAD_Y + 40 / 30],
                        [x + 0.8, _HELIPAD_Y + 45 / 30],
                    ],
                    color="#e6c000",
                    zorder=3,
                )
            )
    for path, outcome, o in zip(tracks.paths, tracks.outcome, origin, strict=True):
        shifted = path - (o if reacher else [o[0], 0.0])
        color = OUTCOME_COLORS[outcome]
        ax.plot(shifted[:, 0], shifted[:, 1], color=color, lw=0.9, alpha=0.8, zorder=2)
        marks = shifted[::marker_every]
        ax.plot(marks[:, 0], marks[:, 1], "o", color=color, ms=2.2, alpha=0.9, zorder=2)
    counts = {k: int(np.sum(tracks.outcome == k)) for k in OUTCOME_COLORS}
    n = len(tracks.outcome)
    summary = ", ".join(f"{k} {v / n:.2f}" for k, v in counts.items() if v)
    ax.set_title(f"{title}\n({n} episodes: {summary})", fontsize=9)
    ax.set_xlabel("x - goal x (m)" if reacher else "x - pad centre (m)")
    ax.set_ylabel("y - goal y (m)" if reacher else "y (m)")
    ax.set_aspect("equal", adjustable="datalim")


def trajectory_figure(
    panels: Sequence[tuple[str, LunarTracks]],
    path: str | Path,
    columns: int = 2,
    marker_every: int = 25,
    suptitle: str | None = None,
) -> Path:
    """Write a grid of trajectory panels (title, tracks), `columns` per row, as a PNG."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    rows = int(np.ceil(len(panels) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(5.2 * columns, 4.2 * rows), squeeze=False)
    for ax, (title, tracks) in zip(axes.ravel(), panels, strict=False):
        _draw_lunar_panel(ax, tracks, title, marker_every)
    for ax in axes.ravel()[len(panels) :]:
        ax.axis("off")
    handles = [
        Line2D([], [], color=c, marker="o", ms=3, label=k) for k, c in OUTCOME_COLORS.items()
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=9, frameon=False)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.text(
        0.99,
        0.01,
        f"markers every {marker_every} steps ({marker_every / 50:.1f} s)",
        ha="right",
        fontsize=7,
        color="0.4",
    )
    fig.tight_layout(rect=(0, 0.05, 1, 0.97 if suptitle else 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def outcome_bars(
    rows: Mapping[str, Mapping[str, Mapping[str, Any]]],
    path: str | Path,
    paper: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
    title: str | None = None,
) -> Path:
    """Success and crash bars: rows[copilot][pilot] = a `stats.summarize` dict.

    One group per pilot, one bar per copilot, 95% Wilson intervals as error bars; the
    paper's value (paper[metric][copilot][pilot], e.g.
    `rsajax.evaluation.paper.PAPER_TABLES[world]`)
    as a black tick where given.
    """
    plt = _pyplot()
    copilots = list(rows)
    pilots: list[str] = []
    for row in rows.values():
        for p in row:
            if p not in pilots:
                pilots.append(p)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    width = 0.8 / max(len(copilots), 1)
    cmap = plt.get_cmap("tab10")
    for ax, metric in zip(axes, ("success", "crash"), strict=True):
        paper_labelled = False
        for j, copilot in enumerate(copilots):
            xs, heights, lows, highs, ticks = [], [], [], [], []
            for i, pilot in enumerate(pilots):
                summary = rows[copilot].get(pilot)
                if summary is None:
                    continue
                x = i + (j - (len(copilots) - 1) / 2) * width
                rate = summary[f"{metric}_rate"]
                lo, hi = summary["intervals"][f"{metric}_rate"]["wilson"]
                xs.append(x)
                heights.append(rate)
                lows.append(rate - lo)
                highs.append(hi - rate)
                ref = None
                if paper is not None:
                    ref = paper.get(metric, {}).get(_paper_row(copilot), {}).get(pilot)
                ticks.append(ref)
            ax.bar(
                xs,
                heights,
                width * 0.95,
                yerr=[lows, highs],
                capsize=2,
                color=cmap(j % 10),
                ecolor="0.45",
                label=copilot,
            )
            for x, ref in zip(xs, ticks, strict=True):
                if ref is not None:
                    ax.plot(
                        [x - width * 0.45, x + width * 0.45],
                        [ref, ref],
                        color="k",
                        lw=2.5,
                        label="paper" if not paper_labelled else None,
                    )
                    paper_labelled = True
        ax.set_xticks(range(len(pilots)))
        ax.set_xticklabels([f"{p} pilot" for p in pilots])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(f"{metric} rate")
        ax.set_title(
            f"{metric} rate (error bars: 95% Wilson; black lines: paper)" if paper else metric,
            fontsize=9,
        )
    axes[0].legend(title="copilot", fontsize=8, title_fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _paper_row(copilot: str) -> str:
    """The paper's row a copilot label compares with: 'imitation (released)' and
    'lunar_imitation_seed0' -> 'imitation', 'no copilot' -> 'none'."""
    if copilot in ("none", "no copilot"):
        return "none"
    for row in ("laggy", "noisy", "imitation"):
        if row in copilot:
            return row
    return copilot
