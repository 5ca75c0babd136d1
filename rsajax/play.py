"""`python -m rsajax.play`: fly a world by hand in a pygame window, optionally with a copilot.

The loop: rsajax.human.play_loop; the window: rsajax.human.window.

Keyboard (see rsajax.human.input for the ramp): Space/Enter starts an episode, P pauses,
Esc quits (the episode in flight is not recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rsajax.console import to_console
from rsajax.human import input as rinput
from rsajax.human.play_loop import (
    PLAYABLE_WORLDS,
    EpisodeRecorder,
    PlayLoop,
    Stepper,
    enable_compile_cache,
    load_copilot_spec,
)
from rsajax.human.window import Window, make_source, parse_script, run_calibration

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rsajax.play", description=__doc__.split("\n")[0])
    p.add_argument("--env", choices=PLAYABLE_WORLDS, default="lunar_lander")
    p.add_argument("--copilot", default="none", help="run folder, released .pt file, or none")
    p.add_argument("--record", default=None, help="demonstrations folder to append episodes to")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--input", choices=("auto", "keyboard", "gamepad"), default="auto")
    p.add_argument("--gamepad-config", default=None, help="YAML mapping (default: configs/)")
    p.add_argument("--calibrate", action="store_true", help="write a gamepad mapping and exit")
    p.add_argument("--seed", type=int, default=None, help="default: from the clock")
    p.add_argument("--deterministic-copilot", action="store_true", help="use the residual mean")
    p.add_argument("--scale", type=float, default=1.0, help="window scale factor")
    p.add_argument("--pilot-name", default="human", help="name stored with recordings")
    p.add_argument("--timing-json", default=None, help="write frame-time statistics here")
    p.add_argument("--script", default=None, help="FRAME:KEY:down|up|tap,... scripted keys")
    p.add_argument("--screenshot", action="append", default=[], help="FRAME:PATH (repeatable)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--auto-start", action="store_true", help="start episodes without a key")
    p.add_argument("--no-pace", action="store_true", help="run as fast as possible (testing)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    to_console()
    args = build_parser().parse_args(argv)
    enable_compile_cache()
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    family = rinput.family_of(args.env)
    import pygame

    window = Window(
        args.env,
        caption=f"rsajax play: {args.env}",
        pace=not args.no_pace,
        scale=args.scale,
        screenshot=dict((int(s.split(":", 1)[0]), s.split(":", 1)[1]) for s in args.screenshot),
    )
    window.event_script = parse_script(args.script, pygame)  # key names need pygame up
    try:
        if args.calibrate:
            pygame.joystick.init()
            if pygame.joystick.get_count() == 0:
                raise SystemExit("--calibrate: no joystick found")
            joy = pygame.joystick.Joystick(0)
            joy.init()
            out = args.gamepad_config or str(rinput.USER_CONFIG_PATH)
            mapping = run_calibration(window, family, joy, out)
            print(f"wrote {out}: {rinput.mapping_to_dict(mapping)}")
            return 0
        copilot = load_copilot_spec(args.copilot, args.env)
        seed = args.seed if args.seed is not None else int(time.time_ns() % (2**31))
        stepper = Stepper(args.env, copilot, seed, args.deterministic_copilot)
        print(f"compiling {args.env} ...", flush=True)
        print(f"compiled in {stepper.warm_up():.1f} s", flush=True)
        source = make_source(args.input, family, args.gamepad_config)
        recorder = EpisodeRecorder(args.record, args.env, args.pilot_name) if args.record else None
        label = "copilot: off" if copilot is None else f"copilot: {copilot.name}"
        loop = PlayLoop(
            stepper,
            args.episodes,
            label=label,
            on_episode_end=recorder,
            auto_start=args.auto_start,
        )
        completed = window.run(loop, source, max_frames=args.max_frames)
        for o in loop.outcomes:
            print(
                f"episode {o.index + 1}: {o.outcome} return {o.episode_return:.1f} steps {o.steps}"
            )
        if recorder is not None:
            print(f"recorded {len(recorder.written)} episodes in {args.record}")
        stats = window.timer.summary()
        if stats:
            print(
                f"frame time over {stats['frames']} frames: median {stats['frame_median_ms']:.2f} "
                f"ms, p99 {stats['frame_p99_ms']:.2f} ms (step {stats['step_median_ms']:.2f}, "
                f"render {stats['render_median_ms']:.2f}, blit {stats['blit_median_ms']:.2f} "
                f"median); CPU time median {stats['cpu_median_ms']:.2f} ms, p99 "
                f"{stats['cpu_p99_ms']:.2f} ms; {stats['frames_over_20ms']} frames over 20 ms; "
                f"{stats['skipped_draws']} steps not drawn to keep 50 steps/s"
            )
            if args.timing_json:
                Path(args.timing_json).write_text(json.dumps(stats, indent=2))
        if not completed:
            print("quit before the last episode ended (the episode in flight was not recorded)")
        return 0
    finally:
        window.close()


if __name__ == "__main__":
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    sys.exit(main())
