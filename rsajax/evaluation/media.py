"""Figures and video of an evaluation: the paper's Figure 1 (lunar trajectories, also in
the other lunar world) and Figure 5 (outcome bars) of one pilot, and a GIF of episodes.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rsajax.envs import make, render, render_lunar
from rsajax.evaluation import paper, plots, stats
from rsajax.evaluation.report import format_summary, paper_world
from rsajax.evaluation.rollout import (
    Copilot,
    CopilotUnion,
    EvalResult,
    EvaluationError,
    evaluate,
)
from rsajax.evaluation.sources import world_family

log = logging.getLogger(__name__)


def _single_record(family: str, positions: bool, video_envs: int):
    """The `record` function of a single evaluation: lunar positions for the figures and
    the whole state of the first `video_envs` envs for the GIF (None if neither)."""
    if not positions and not video_envs:
        return None

    def record(states):
        out = {}
        if positions:
            out["position"] = states.obs[:, :2]
        if video_envs:
            out["video"] = jax.tree.map(lambda x: x[:video_envs], states)
        return out

    return record


# ------------------------------------------------------------------- figures and video

_OTHER_LUNAR = {"lunar_lander": "lunar_reacher", "lunar_reacher": "lunar_lander"}


def _tracks(world_name: str, result: EvalResult, limit: int):
    """LunarTracks of the first `limit` episodes of a result recorded with positions."""

    k = min(limit, int(result.length.shape[0]))
    first = jax.tree.map(lambda x: np.asarray(x)[:k], result.initial_state)
    sub = result._replace(
        success=result.success[:k],
        crash=result.crash[:k],
        timeout=result.timeout[:k],
        initial_state=first,
        trajectory=np.asarray(result.trajectory["position"])[:k],
        alive=result.alive[:k],
    )
    target = render_lunar.targets_of(first, None) if world_name == "lunar_reacher" else None
    return plots.lunar_tracks(sub, target=target)


def _single_plots(args, pilot, copilot, summary, result, baseline) -> None:
    """Figure 1 (trajectories, lunar worlds) and Figure 5 (bars) of one pilot."""

    out = Path(args.plots)
    out.mkdir(parents=True, exist_ok=True)
    label = _copilot_label(copilot)
    if world_family(args.env) == "lunar":
        panels = []
        if baseline is not None:
            panels.append(
                (
                    f"{args.env}, {pilot.name}, no copilot",
                    _tracks(args.env, baseline, args.plot_episodes),
                )
            )
        panels.append(
            (f"{args.env}, {pilot.name}, {label}", _tracks(args.env, result, args.plot_episodes))
        )
        other = _OTHER_LUNAR.get(args.env)
        if other is not None:
            # The same pilot and copilot in the other lunar world (a lander-trained copilot
            # flying the Reacher is the paper's generalisation test).
            world_o, params_o = make(other)
            pilot_o = pilot  # the lunar worlds share the observation layout
            entries = [None] if copilot is None else [None, copilot]
            union = CopilotUnion(entries)
            record = _single_record("lunar", True, 0)
            key = jax.random.PRNGKey(args.seed + 1)
            for index, name in enumerate(["no copilot", label][: len(entries)]):
                res = evaluate(
                    world_o,
                    params_o,
                    pilot_o,
                    union.select(index),
                    args.plot_episodes,
                    key,
                    args.max_steps,
                    deterministic_copilot=args.deterministic_copilot,
                    record=record,
                )
                s = stats.summarize(res)
                log.info(f"{other} ({args.plot_episodes} episodes, {name}): {format_summary(s)}")
                panels.append(
                    (f"{other}, {pilot.name}, {name}", _tracks(other, res, args.plot_episodes))
                )
        path = plots.trajectory_figure(
            panels,
            out / f"{args.env}_{args.pilot}_trajectories.png",
            columns=2 if copilot is not None else 1,
            suptitle=f"{pilot.name} pilot: paths coloured by outcome",
        )
        log.info(f"wrote {path}")
    rows = {label: {args.pilot: summary}}
    if baseline is not None:
        rows = {"none": {args.pilot: stats.summarize(baseline)}, label: {args.pilot: summary}}
    path = plots.outcome_bars(
        rows,
        out / f"{args.env}_{args.pilot}_bars.png",
        paper=paper.PAPER_TABLES.get(paper_world(args.env)),
        title=f"{args.env}, {args.episodes} episodes per bar",
    )
    log.info(f"wrote {path}")


def _copilot_label(copilot: Copilot | None) -> str:
    return "no copilot" if copilot is None else copilot.name


def episode_frames(
    world_name: str, result: EvalResult, params: Any, every: int = 2
) -> list[list[np.ndarray]]:
    """RGB frames of the episodes whose whole states were recorded (`trajectory["video"]`):
    for each, its reset state then every `every`-th state after a step, the last included."""

    video = result.trajectory["video"]
    count = int(np.asarray(jax.tree.leaves(video)[0]).shape[0])
    episodes = []
    for i in range(count):
        length = int(result.length[i])
        index = list(range(0, length + 1, every))
        if index[-1] != length:
            index.append(length)  # always show the last state
        index = np.asarray(index)

        def one(first, steps, i=i, length=length, index=index):
            seq = np.concatenate([np.asarray(first)[i][None], np.asarray(steps)[i, :length]])
            return seq[index]

        seq = jax.tree.map(one, result.initial_state, video)
        actions = None
        if result.applied_action is not None:  # the action that led to each state
            applied = np.asarray(result.applied_action)[i, :length]
            actions = np.concatenate([np.zeros_like(applied[:1]), applied])[index]
        episodes.append(render.render_sequence(world_name, seq, params, actions))
    return episodes


def write_video(world_name: str, params: Any, result: EvalResult, args) -> Path | None:
    """A GIF of the first `--video-episodes` episodes of `result` (pillow writes it)."""

    if not render.renderable(world_name):
        log.info(f"no renderer for {world_name} yet: --video skipped")
        return None
    try:
        from PIL import Image
    except ImportError as error:  # pragma: no cover - pillow comes with matplotlib
        raise EvaluationError("--video needs pillow (pip install pillow)") from error
    frames = []
    for episode in episode_frames(world_name, result, params, args.video_every):
        frames.extend(episode)
        frames.extend([episode[-1]] * 15)  # a pause between episodes
    images = [Image.fromarray(f) for f in frames]
    path = Path(args.video)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=20 * args.video_every, loop=0
    )
    k = len(frames) and int(np.asarray(jax.tree.leaves(result.trajectory["video"])[0]).shape[0])
    outcomes = [
        "success" if s else "crash" if c else "timeout" if t else "neither"
        for s, c, t in zip(result.success[:k], result.crash[:k], result.timeout[:k], strict=True)
    ]
    log.info(f"wrote {path} ({len(images)} frames; episodes: {', '.join(outcomes)})")
    return path
