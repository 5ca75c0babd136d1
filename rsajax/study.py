"""`python -m rsajax.study`: the paper's blinded user study, and its analysis.

    python -m rsajax.study run --participant P01 --out study/ --copilot RUN_OR_PT \
        [--tasks lunar_lander,drone_reacher] [--extra-practice ask|yes|no] \
        [--questions window|terminal]
    python -m rsajax.study analyze study/            # -> study/report.md + PNG figures
    python -m rsajax.study synth study_demo/          # a synthetic study with planted effects

The protocol (blocks, counterbalancing, blinding, the files of a session):
rsajax.human.study_protocol; the analysis: rsajax.human.study_analysis.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rsajax.console import to_console
from rsajax.human.input import family_of
from rsajax.human.play_loop import (
    PLAYABLE_WORLDS,
    Stepper,
    enable_compile_cache,
    load_copilot_spec,
)
from rsajax.human.study_analysis import analyze, synthesize
from rsajax.human.study_protocol import TerminalAsker, WindowAsker, run_study
from rsajax.human.window import Window, make_source

__all__ = ["main"]


# ----------------------------------------------------------------------------- CLI


def _copilot_specs(values: Sequence[str], tasks: Sequence[str]) -> dict[str, str]:
    """`--copilot SPEC` (every task) or `--copilot TASK_OR_FAMILY=SPEC` (repeatable)."""

    specs: dict[str, str] = {}
    for v in values:
        if "=" in v:
            name, spec = v.split("=", 1)
            hit = [t for t in tasks if t == name or family_of(t) == name]
            if not hit:
                raise SystemExit(f"--copilot {v}: {name!r} matches none of the tasks {tasks}")
            for t in hit:
                specs[t] = spec
        else:
            for t in tasks:
                specs.setdefault(t, v)
    missing = [t for t in tasks if t not in specs or specs[t].lower() == "none"]
    if missing:
        raise SystemExit(f"--copilot: no learned copilot given for {missing}")
    return specs


def main(argv: Sequence[str] | None = None) -> int:
    to_console()
    p = argparse.ArgumentParser(prog="python -m rsajax.study", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run one participant through the protocol")
    r.add_argument("--participant", required=True)
    r.add_argument("--out", required=True)
    r.add_argument(
        "--copilot",
        action="append",
        required=True,
        help="RUN|path.pt for every task, or TASK_OR_FAMILY=RUN (repeatable)",
    )
    r.add_argument("--tasks", default="lunar_lander,drone_reacher")
    r.add_argument("--extra-practice", choices=("ask", "yes", "no"), default="ask")
    r.add_argument("--questions", choices=("window", "terminal"), default="window")
    r.add_argument("--input", choices=("auto", "keyboard", "gamepad"), default="auto")
    r.add_argument("--gamepad-config", default=None)
    r.add_argument("--practice-episodes", type=int, default=10)
    r.add_argument("--scored-episodes", type=int, default=20)
    r.add_argument("--record", default=None, help="also record practice-alone episodes here")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--scale", type=float, default=1.0)
    a = sub.add_parser("analyze", help="rates, tests and figures for a study folder")
    a.add_argument("dir")
    a.add_argument("--out", default=None, help="default: the study folder")
    s = sub.add_parser("synth", help="write a synthetic study with planted effects")
    s.add_argument("dir")
    s.add_argument("--participants", type=int, default=8)
    s.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    if args.cmd == "analyze":
        res = analyze(args.dir, args.out)
        print(
            f"{len(res['participants'])} participants; wrote "
            f"{Path(args.out or args.dir) / 'report.md'}"
        )
        return 0
    if args.cmd == "synth":
        synthesize(args.dir, args.participants, seed=args.seed)
        print(f"wrote a synthetic study with {args.participants} participants to {args.dir}")
        return 0

    enable_compile_cache()

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in PLAYABLE_WORLDS]
    if bad:
        raise SystemExit(f"--tasks: unknown {bad}; choose from {PLAYABLE_WORLDS}")
    specs = _copilot_specs(args.copilot, tasks)
    copilots = {t: load_copilot_spec(specs[t], t) for t in tasks}  # fail before the window
    seed = args.seed if args.seed is not None else int(time.time_ns() % (2**31))

    steppers = {}
    for task in tasks:  # compile every task's step before the participant sits down
        print(f"compiling {task} ...", flush=True)
        steppers[task] = Stepper(task, copilots[task], seed + tasks.index(task))
        steppers[task].warm_up()

    window = Window(tasks[0], caption="rsajax study", scale=args.scale)
    asker = TerminalAsker() if args.questions == "terminal" else WindowAsker(window)
    try:
        finished = run_study(
            args.participant,
            args.out,
            tasks,
            steppers.__getitem__,
            window,
            asker,
            practice_episodes=args.practice_episodes,
            scored_episodes=args.scored_episodes,
            extra_practice=args.extra_practice,
            make_source=lambda task: make_source(args.input, family_of(task), args.gamepad_config),
            record=args.record,
            meta={"copilots": specs, "seed": seed},
        )
    finally:
        window.close()
    if not finished:
        print("session stopped early; run the same command again to resume")
    return 0


if __name__ == "__main__":
    sys.exit(main())
