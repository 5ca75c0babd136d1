"""`python -m rsajax.play`: fly a world by hand in a pygame window, optionally with a copilot.

    python -m rsajax.play --env lunar_lander|lunar_reacher|drone_reacher \
        [--copilot RUN|none|path.pt] [--record DIR] [--episodes N] [--input keyboard|gamepad]
    python -m rsajax.play --env lunar_lander --calibrate [--gamepad-config FILE]

Three layers, so that everything but the drawing is testable without a display:

- `Stepper`: one env and an optional copilot, one jitted function per step
  (copilot residual -> clip(a_h + a_r, -1, 1) -> world.step, rsajax.shared_control).
  A `residual_gain` of 0 is the placebo (a_r = 0) and runs the very same compiled code
  as the real copilot.
- `PlayLoop`: the state machine READY -> FLYING -> ENDED -> READY ... -> FINISHED, the
  score, the outcome message and the episode counter; it calls `on_episode_end` with the
  finished episode's trajectory (recording, study logging).
- `Window`: the thin pygame layer: events -> held keys / buttons, input source -> pilot
  action, renderer frame + HUD -> screen, 50 Hz pacing and per-frame timing.

Keyboard (see rsajax.input for the ramp): Space/Enter starts an episode, P pauses,
Esc quits (the episode in flight is not recorded).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rsajax import input as rinput

__all__ = [
    "PLAYABLE_WORLDS",
    "FPS",
    "Stepper",
    "Phase",
    "EpisodeOutcome",
    "Trajectory",
    "PlayLoop",
    "View",
    "FrameTimer",
    "KeyboardSource",
    "GamepadSource",
    "Window",
    "load_copilot_spec",
    "EpisodeRecorder",
    "outcome_message",
    "main",
]

PLAYABLE_WORLDS = ("lunar_lander", "lunar_reacher", "drone_reacher")
FPS = 50  # the worlds' step rate: one agent step per frame
MAX_SKIPPED_DRAWS = 4  # at most this many steps in a row without drawing when behind


# ----------------------------------------------------------------------------- copilot


def load_copilot_spec(spec: str | None, world_name: str):
    """`--copilot` value -> `rsajax.evaluate.Copilot` (params, act, name), or None.

    Accepts what `python -m rsajax.evaluate --copilot` accepts (resolved by
    `rsajax.evaluate.load_copilot_source`): `none`, `release` (the paper's copilot for this
    world's family), a released `.pt` (it sees the full observation it was trained on), a
    project model file (.npz) or a training run folder. A copilot made for another world
    is refused, naming the file, before anything is compiled.
    """
    if spec is None or str(spec).lower() == "none":
        return None
    from rsajax.evaluate import load_copilot_source

    if str(spec) != "release" and not Path(spec).exists():
        raise FileNotFoundError(f"--copilot {spec}: no such file or run folder")
    return load_copilot_source(spec, world_name)


# ----------------------------------------------------------------------------- stepper


class Stepper:
    """One env plus an optional copilot, stepped by one jitted function.

    `copilot` is None or anything with `.params` and `.act(params, obs[n, obs],
    pilot_action[n, act], key, deterministic) -> residual[n, act]` (rsajax.evaluate.Copilot).
    `reset() -> state` (fresh key each episode); `step(pilot_action[act]) -> StepResult`.
    `residual_gain` 1.0 applies the copilot's residual, 0.0 replaces it by zeros (the
    placebo) with identical compiled code and timing.
    """

    def __init__(
        self,
        world_name: str,
        copilot=None,
        seed: int = 0,
        deterministic_copilot: bool = False,
        world=None,
        params=None,
    ):
        import jax
        import jax.numpy as jnp

        from rsajax import shared_control

        if world is None:
            from rsajax import envs

            world, params = envs.make(world_name)
        self.world_name = world_name
        self.world, self.params = world, params
        self.copilot_params = None if copilot is None else copilot.params
        copilot_act = None if copilot is None else copilot.act
        self.has_copilot = copilot is not None
        self.action_size = int(world.action_size)
        self.residual_gain = 1.0

        def reset(key):
            return world.reset(key, params)

        def world_step(state, applied):
            return world.step(state, applied, params)

        def step(state, pilot_action, copilot, gain, key):
            key, sub = jax.random.split(key)
            residual = shared_control.copilot_residual(
                copilot_act, copilot, state.obs[None], pilot_action[None], sub,
                deterministic_copilot,
            )[0]  # fmt: skip
            if copilot_act is not None:
                residual = jnp.where(gain > 0.0, residual * gain, jnp.zeros_like(residual))
            new_state, applied, _ = shared_control.step(world_step, state, pilot_action, residual)
            summary = (
                new_state.reward,
                new_state.done,
                new_state.info["success"],
                new_state.info["crash"],
                new_state.info["timeout"],
            )
            return new_state, residual, applied, summary, key

        self._reset = jax.jit(reset)
        self._step = jax.jit(step)
        self._key = jax.random.PRNGKey(seed)
        self._jax = jax
        self.state = None

    def warm_up(self) -> float:
        """Compile reset and step now (one throw-away step), not in the first frame.

        Returns the seconds it took."""
        t0 = time.perf_counter()
        self.reset()
        self.step(np.zeros(self.action_size, np.float32))
        self.state = None
        return time.perf_counter() - t0

    def reset(self):
        self._key, sub = self._jax.random.split(self._key)
        self.state = self._reset(sub)
        return self.state

    def step(self, pilot_action: np.ndarray) -> StepResult:
        pilot_action = np.asarray(pilot_action, np.float32)
        if pilot_action.shape != (self.action_size,):
            raise ValueError(
                f"pilot action must have shape ({self.action_size},), got {pilot_action.shape}"
            )
        if not np.all(np.isfinite(pilot_action)):
            raise ValueError(f"pilot action has non-finite values: {pilot_action}")
        obs = self.state.obs
        new_state, residual, applied, summary, self._key = self._step(
            self.state, pilot_action, self.copilot_params, np.float32(self.residual_gain), self._key
        )
        obs, residual, applied, summary = self._jax.device_get((obs, residual, applied, summary))
        reward, done, success, crash, timeout = (float(x) for x in summary)
        self.state = new_state
        return StepResult(
            obs=np.asarray(obs, np.float32),
            pilot_action=pilot_action,
            residual=np.asarray(residual, np.float32),
            applied_action=np.asarray(applied, np.float32),
            reward=reward,
            done=done > 0.5,
            success=success > 0.5,
            crash=crash > 0.5,
            timeout=timeout > 0.5,
        )


@dataclasses.dataclass(frozen=True)
class StepResult:
    obs: np.ndarray  # [obs] the observation the pilot acted on
    pilot_action: np.ndarray  # [act]
    residual: np.ndarray  # [act]
    applied_action: np.ndarray  # [act]
    reward: float
    done: bool
    success: bool
    crash: bool
    timeout: bool


# ----------------------------------------------------------------------------- loop logic


class Phase(str, enum.Enum):
    READY = "ready"  # first state shown, waiting for start
    FLYING = "flying"
    ENDED = "ended"  # outcome message shown
    FINISHED = "finished"


@dataclasses.dataclass
class Trajectory:
    """One episode, step-major: obs[T, obs], pilot/residual/applied actions [T, act], ..."""

    obs: list = dataclasses.field(default_factory=list)
    pilot_action: list = dataclasses.field(default_factory=list)
    residual: list = dataclasses.field(default_factory=list)
    applied_action: list = dataclasses.field(default_factory=list)
    reward: list = dataclasses.field(default_factory=list)

    def append(self, r: StepResult) -> None:
        self.obs.append(r.obs)
        self.pilot_action.append(r.pilot_action)
        self.residual.append(r.residual)
        self.applied_action.append(r.applied_action)
        self.reward.append(r.reward)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "obs": np.asarray(self.obs, np.float32),
            "pilot_action": np.asarray(self.pilot_action, np.float32),
            "residual": np.asarray(self.residual, np.float32),
            "applied_action": np.asarray(self.applied_action, np.float32),
            "reward": np.asarray(self.reward, np.float32),
        }


@dataclasses.dataclass(frozen=True)
class EpisodeOutcome:
    index: int  # 0-based within this loop
    steps: int
    episode_return: float
    success: bool
    crash: bool
    timeout: bool

    @property
    def outcome(self) -> str:
        if self.success:
            return "success"
        if self.crash:
            return "crash"
        if self.timeout:
            return "timeout"
        return "other"


def outcome_message(world_name: str, o: EpisodeOutcome) -> str:
    if o.success:
        return "Landed!" if world_name == "lunar_lander" else "Target reached!"
    if o.crash:
        return "Crashed"
    if o.timeout:
        return "Time up"
    return "Came to rest off the pad" if world_name.startswith("lunar") else "Episode over"


@dataclasses.dataclass(frozen=True)
class View:
    """What the window draws this frame: the world state plus text."""

    phase: Phase
    state: Any  # world state for the renderer (None only before the first reset)
    hud: tuple[str, ...]
    message: str
    applied_action: np.ndarray | None = None  # the last step's, for the lunar side flame


class PlayLoop:
    """Episodes as a state machine, independent of pygame.

    READY: the episode's first state is shown; `press_start()` (or `auto_start`) -> FLYING.
    FLYING: each `tick(pilot_action)` steps the world once; when the episode ends ->
    ENDED (with `on_episode_end(outcome, trajectory)` called once). ENDED: the outcome
    message shows for `end_hold_s` seconds of ticks or until `press_start()`, then the
    next episode's READY, or FINISHED after `n_episodes`. `paused` freezes FLYING.
    """

    def __init__(
        self,
        stepper: Stepper,
        n_episodes: int,
        label: str = "",
        end_hold_s: float = 1.5,
        auto_start: bool = False,
        on_episode_end: Callable[[EpisodeOutcome, Trajectory], None] | None = None,
        title: str = "",
    ):
        if n_episodes < 1:
            raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
        self.stepper = stepper
        self.n_episodes = int(n_episodes)
        self.label = label
        self.title = title
        self.end_hold_s = float(end_hold_s)
        self.auto_start = auto_start
        self.on_episode_end = on_episode_end
        self.outcomes: list[EpisodeOutcome] = []
        self.paused = False
        self.episode = 0
        self._begin_episode()

    def _begin_episode(self) -> None:
        self.stepper.reset()
        self.phase = Phase.READY
        self.episode_return = 0.0
        self.steps = 0
        self.trajectory = Trajectory()
        self._ended_for = 0.0
        self.last_applied = None

    @property
    def finished(self) -> bool:
        return self.phase is Phase.FINISHED

    def press_start(self) -> None:
        if self.phase is Phase.READY:
            self.phase = Phase.FLYING
        elif self.phase is Phase.ENDED:
            self._advance()

    def toggle_pause(self) -> None:
        if self.phase is Phase.FLYING:
            self.paused = not self.paused

    def _advance(self) -> None:
        self.episode += 1
        if self.episode >= self.n_episodes:
            self.phase = Phase.FINISHED
        else:
            self._begin_episode()

    def tick(self, pilot_action: np.ndarray, dt: float = 1.0 / FPS) -> StepResult | None:
        """One frame. Steps the world only in FLYING (not paused); returns that step."""
        if self.phase is Phase.READY and self.auto_start:
            self.phase = Phase.FLYING
        if self.phase is Phase.ENDED:
            self._ended_for += dt
            if self._ended_for >= self.end_hold_s:
                self._advance()
            return None
        if self.phase is not Phase.FLYING or self.paused:
            return None
        result = self.stepper.step(pilot_action)
        self.last_applied = result.applied_action
        self.trajectory.append(result)
        self.steps += 1
        self.episode_return += result.reward
        if result.done:
            outcome = EpisodeOutcome(
                index=self.episode,
                steps=self.steps,
                episode_return=self.episode_return,
                success=result.success,
                crash=result.crash,
                timeout=result.timeout,
            )
            self.outcomes.append(outcome)
            self.phase = Phase.ENDED
            if self.on_episode_end is not None:
                self.on_episode_end(outcome, self.trajectory)
        return result

    def view(self) -> View:
        n_success = sum(o.success for o in self.outcomes)
        n_crash = sum(o.crash for o in self.outcomes)
        shown = min(self.episode + 1, self.n_episodes)
        hud = [f"Episode {shown}/{self.n_episodes}", f"Score {self.episode_return:8.1f}"]
        hud.append(f"Successes {n_success}  Crashes {n_crash}")
        if self.label:
            hud.append(self.label)
        if self.title:
            hud.insert(0, self.title)
        if self.phase is Phase.READY:
            message = "Press Space (or A) to start"
        elif self.phase is Phase.ENDED:
            o = self.outcomes[-1]
            message = f"{outcome_message(self.stepper.world_name, o)}  score {o.episode_return:.1f}"
        elif self.phase is Phase.FINISHED:
            message = f"Done: {n_success}/{len(self.outcomes)} successes"
        elif self.paused:
            message = "Paused (P to resume)"
        else:
            message = ""
        return View(self.phase, self.stepper.state, tuple(hud), message, self.last_applied)


# ----------------------------------------------------------------------------- input sources


class KeyboardSource:
    """Held keys -> action through rinput.KeyboardRamp (game time: dt = 1/FPS per frame)."""

    kind = "keyboard"

    def __init__(self, family: str):
        self.ramp = rinput.KeyboardRamp(family)

    def action(self, held_keys: set[str], dt: float) -> np.ndarray:
        return self.ramp.update(held_keys, dt)

    def start_pressed(self) -> bool:
        return False

    def pause_pressed(self) -> bool:
        return False

    def reset(self) -> None:
        self.ramp.reset()


class GamepadSource:
    """A joystick (pygame's or rinput.ScriptedJoystick) through a GamepadMapping."""

    kind = "gamepad"

    def __init__(self, mapping: rinput.GamepadMapping, joystick: rinput.JoystickLike):
        self.mapping = mapping
        self.joystick = joystick
        self._was_down = {mapping.start_button: False, mapping.pause_button: False}

    def action(self, held_keys: set[str], dt: float) -> np.ndarray:
        return rinput.gamepad_action(self.mapping, self.joystick)

    def _edge(self, button: int) -> bool:
        down = button < self.joystick.get_numbuttons() and bool(self.joystick.get_button(button))
        pressed = down and not self._was_down[button]
        self._was_down[button] = down
        return pressed

    def start_pressed(self) -> bool:
        return self._edge(self.mapping.start_button)

    def pause_pressed(self) -> bool:
        return self._edge(self.mapping.pause_button)

    def reset(self) -> None:
        pass


# ----------------------------------------------------------------------------- timing


class FrameTimer:
    """Per-frame work time in ms (input + step + render + blit/flip), excluding the pacing
    wait, as wall-clock parts plus the process CPU time of the whole frame (all threads):
    on a machine shared with other jobs, wall time includes waiting for a core, CPU time
    does not."""

    PARTS = ("frame", "step", "render", "blit", "cpu")

    def __init__(self):
        self.frames: list[tuple[float, ...]] = []  # one row of PARTS per drawn frame
        self.skipped_draws = 0  # world steps whose drawing was skipped to keep real time

    def add(
        self, total: float, step: float, render: float, blit: float, cpu: float = math.nan
    ) -> None:
        self.frames.append((total, step, render, blit, cpu))

    def summary(self, skip: int = 5) -> dict[str, float]:
        """Median and 99th percentile (ms) of each part; the first `skip` frames dropped
        (jit compilation)."""
        data = np.asarray(self.frames[skip:] if len(self.frames) > skip else self.frames)
        if data.size == 0:
            return {}
        out = {"frames": int(data.shape[0])}
        for j, name in enumerate(self.PARTS):
            if np.all(np.isnan(data[:, j])):
                continue
            out[f"{name}_median_ms"] = float(np.median(data[:, j]))
            out[f"{name}_p99_ms"] = float(np.percentile(data[:, j], 99))
        out["frames_over_20ms"] = int(np.sum(data[:, 0] > 20.0))
        out["skipped_draws"] = int(self.skipped_draws)
        return out


# ----------------------------------------------------------------------------- window


def _default_render():
    """rsajax.envs.render.render, with an adapter for a world renderer that does not take
    the dispatcher's `env_index` keyword (render_drone.render(state, params) as of
    2026-12-13): such worlds are drawn by calling their module directly."""
    try:
        from rsajax.envs import render as render_mod
    except ImportError as e:
        raise RuntimeError(f"rsajax.envs.render is not importable ({e})") from e

    def render(world_name, state, params, **kwargs):
        try:
            return render_mod.render(world_name, state, params, **kwargs)
        except TypeError as e:
            if "env_index" not in str(e):
                raise
            return np.asarray(render_mod._module(world_name).render(state, params, **kwargs))

    return render


class Window:
    """The pygame window: draws Views, collects input, paces at FPS, times each frame.

    `text_log` (list or None) receives every string drawn, so tests can check what a
    participant was shown. `event_script` maps frame index -> pygame events to post before
    that frame's event poll, and `event_source(window)` (if given) returns more events to
    post every frame, e.g. reacting to `window.screen_text`, the lines drawn last frame
    (scripted play through the real event path).
    """

    def __init__(
        self,
        world_name: str,
        render_fn: Callable | None = None,
        scale: float = 1.0,
        caption: str = "rsajax",
        text_log: list | None = None,
        event_script: dict[int, list] | None = None,
        pace: bool = True,
        screenshot: dict[int, str] | None = None,
        event_source: Callable[[Window], list] | None = None,
    ):
        import pygame

        self.pg = pygame
        self.world_name = world_name
        self.render_fn = render_fn or _default_render()
        self.scale = scale
        self.caption = caption
        self.text_log = text_log
        self.event_script = dict(event_script or {})
        self.pace = pace
        self.screenshot = dict(screenshot or {})
        self.event_source = event_source
        self.screen_text: list[str] = []  # what the last drawn frame showed
        self._drawing: list[str] = []
        self.held: set[str] = set()
        self.quit_requested = False
        self.frame_index = 0
        self.timer = FrameTimer()
        pygame.display.init()
        pygame.font.init()
        self.screen = None
        self.font = pygame.font.Font(None, 22)
        self.big_font = pygame.font.Font(None, 44)
        self._log(caption)
        pygame.display.set_caption(caption)
        self._next_deadline = None

    def _log(self, text: str) -> None:
        self._drawing.append(text)
        if self.text_log is not None:
            self.text_log.append(text)

    def _ensure_screen(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        size = (int(round(w * self.scale)), int(round(h * self.scale)))
        if self.screen is None or self.screen.get_size() != size:
            self.screen = self.pg.display.set_mode(size)

    # events -------------------------------------------------------------------------
    def poll(self) -> tuple[set[str], list[str]]:
        """Process pending events. Returns (held key names, keys pressed this frame)."""
        pg = self.pg
        for ev in self.event_script.pop(self.frame_index, []):
            pg.event.post(ev)
        if self.event_source is not None:
            for ev in self.event_source(self):
                pg.event.post(ev)
        pressed = []
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                self.quit_requested = True
            elif ev.type == pg.KEYDOWN:
                name = pg.key.name(ev.key)
                self.held.add(name)
                pressed.append(name)
                if name == "escape":
                    self.quit_requested = True
            elif ev.type == pg.KEYUP:
                self.held.discard(pg.key.name(ev.key))
            elif ev.type == pg.WINDOWFOCUSLOST:
                self.held.clear()  # keys released outside the window would stick
        return set(self.held), pressed

    # drawing ------------------------------------------------------------------------
    def draw_text(self, text: str, pos, big: bool = False, color=(255, 255, 255), center=False):
        self._log(text)
        font = self.big_font if big else self.font
        surf = font.render(text, True, color)
        rect = surf.get_rect()
        if center:
            rect.center = pos
        else:
            rect.topleft = pos
        shadow = font.render(text, True, (0, 0, 0))
        self.screen.blit(shadow, rect.move(2, 2))
        self.screen.blit(surf, rect)

    def draw(self, view: View, params: Any) -> tuple[float, float]:
        """Render + blit + HUD + flip. Returns (render_ms, blit_ms)."""
        pg = self.pg
        t0 = time.perf_counter()
        extra = {}
        if self.world_name.startswith("lunar") and view.applied_action is not None:
            extra["action"] = view.applied_action  # which side engine fired
        frame = np.asarray(self.render_fn(self.world_name, view.state, params, **extra))
        t1 = time.perf_counter()
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"renderer returned {frame.dtype} {frame.shape}, want uint8 [H,W,3]")
        self._ensure_screen(frame)
        h, w = frame.shape[:2]
        image = pg.image.frombuffer(np.ascontiguousarray(frame).tobytes(), (w, h), "RGB")
        if self.screen.get_size() != (w, h):
            image = pg.transform.smoothscale(image, self.screen.get_size())
        self.screen.blit(image, (0, 0))
        if view.hud:  # a translucent dark box keeps the HUD readable on light frames
            width = max(self.font.size(line)[0] for line in view.hud) + 12
            box = pg.Surface((width, 19 * len(view.hud) + 8), pg.SRCALPHA)
            box.fill((0, 0, 0, 110))
            self.screen.blit(box, (2, 2))
        for i, line in enumerate(view.hud):
            self.draw_text(line, (8, 6 + 19 * i))
        if view.message:
            sw, sh = self.screen.get_size()
            self.draw_text(view.message, (sw // 2, sh // 3), big=True, center=True)
        self._flip()
        t2 = time.perf_counter()
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3

    def draw_lines(self, lines: Sequence[str], background=(20, 20, 40)) -> None:
        """A text-only screen (questions, instructions)."""
        if self.screen is None:
            self.screen = self.pg.display.set_mode((720, 480))
        self.screen.fill(background)
        y = 40
        for i, line in enumerate(lines):
            self.draw_text(line, (30, y), big=(i == 0))
            y += 46 if i == 0 else 30
        self._flip()

    def _flip(self) -> None:
        self.pg.display.flip()
        self.screen_text, self._drawing = self._drawing, []

    def _behind(self) -> bool:
        """More than one frame period late on the 50 Hz schedule (only when pacing)."""
        return (
            self.pace
            and self._next_deadline is not None
            and time.perf_counter() - self._next_deadline > 1.0 / FPS
        )

    def wait_frame(self) -> None:
        """Sleep until the next 1/FPS deadline (no drift; resyncs after a stall)."""
        shot = self.screenshot.pop(self.frame_index, None)
        if shot is not None and self.screen is not None:
            Path(shot).parent.mkdir(parents=True, exist_ok=True)
            self.pg.image.save(self.screen, shot)
        self.frame_index += 1
        if not self.pace:
            return
        now = time.perf_counter()
        if self._next_deadline is None or now - self._next_deadline > 0.1:
            self._next_deadline = now
        self._next_deadline += 1.0 / FPS
        delay = self._next_deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)

    # loops --------------------------------------------------------------------------
    def run(self, loop: PlayLoop, source, max_frames: int | None = None) -> bool:
        """Run `loop` to FINISHED. Returns False if the person quit first."""
        dt = 1.0 / FPS
        self.world_name = loop.stepper.world_name  # a study flies several worlds in one window
        self.draw(loop.view(), loop.stepper.params)  # show READY before reading any key
        self.wait_frame()
        skipped = 0
        while not loop.finished:
            if self.quit_requested or (max_frames is not None and self.frame_index >= max_frames):
                return False
            t0, c0 = time.perf_counter(), time.process_time()
            held, pressed = self.poll()
            if self.quit_requested:
                return False
            if any(k in ("space", "return", "enter") for k in pressed) or source.start_pressed():
                if loop.phase is Phase.READY:
                    source.reset()
                loop.press_start()
            if "p" in pressed or source.pause_pressed():
                loop.toggle_pause()
            stepped = loop.phase is Phase.FLYING and not loop.paused
            action = source.action(held, dt) if stepped else np.zeros(loop.stepper.action_size)
            ts = time.perf_counter()
            loop.tick(np.asarray(action, np.float32), dt)
            te = time.perf_counter()
            if loop.finished:
                break
            if stepped and self._behind() and skipped < MAX_SKIPPED_DRAWS:
                # rendering is slower than 1/FPS: keep the world at 50 steps/s of real time
                # by skipping this frame's drawing (never more than a few in a row)
                skipped += 1
                self.timer.skipped_draws += 1
                self.wait_frame()
                continue
            skipped = 0
            render_ms, blit_ms = self.draw(loop.view(), loop.stepper.params)
            if stepped:
                total_ms = (time.perf_counter() - t0) * 1e3
                cpu_ms = (time.process_time() - c0) * 1e3
                self.timer.add(total_ms, (te - ts) * 1e3, render_ms, blit_ms, cpu_ms)
            self.wait_frame()
        return True

    def ask(self, lines: Sequence[str], choices: dict[str, Any], max_frames: int | None = None):
        """Show `lines`, wait for one of the keys in `choices`; return its value (None if
        the person quit)."""
        self.draw_lines(lines)
        start = self.frame_index
        while True:
            if self.quit_requested:
                return None
            if max_frames is not None and self.frame_index - start >= max_frames:
                return None
            _, pressed = self.poll()
            for k in pressed:
                key = k.strip("[]")  # keypad digits are named "[1]"
                if key in choices:
                    return choices[key]
            self.draw_lines(lines)
            self.wait_frame()

    def close(self) -> None:
        self.pg.display.quit()


# ----------------------------------------------------------------------------- recording


class EpisodeRecorder:
    """Appends each finished episode to a demonstrations folder in rsajax.bc's format.

    Episodes go to `folder/<pilot_name>/episode_<n>.npz` through `rsajax.bc.write_episode`
    (atomic: temp file, fsync, rename, fsync of the folder) the moment the episode ends, so
    a quit or a crash loses at most the episode in flight. Numbering continues after the
    files already there; existing files are never overwritten. The recorded action is the
    human's own (a_h, before any copilot residual), with the observation they acted on, so
    the folder feeds `rsajax.bc.train_bc_folder` directly. Keep one folder per task: the
    BC reader accepts one world family per folder, and lander and reacher demonstrations
    would mix.
    """

    def __init__(self, folder: str | Path, world_name: str, pilot_name: str = "human"):
        from rsajax import bc

        if not pilot_name or "/" in pilot_name or pilot_name.startswith("."):
            raise ValueError(f"pilot name {pilot_name!r} must be a plain folder name")
        self.bc = bc
        self.folder = Path(folder) / pilot_name
        self.family = rinput.family_of(world_name)
        self.written: list[Path] = []

    def _next_index(self) -> int:
        pattern = re.compile(r"episode_(\d{5,})\.npz")
        if not self.folder.is_dir():
            return 0
        found = [int(m.group(1)) for p in self.folder.iterdir() if (m := pattern.fullmatch(p.name))]
        return max(found, default=-1) + 1

    def __call__(self, outcome: EpisodeOutcome, trajectory: Trajectory) -> None:
        arrays = trajectory.arrays()
        flags = np.array([outcome.success, outcome.crash, outcome.timeout], np.uint8)
        index = self._next_index()
        for _ in range(100):  # another recorder may take the same number: move past it
            try:
                path = self.bc.write_episode(
                    self.folder, index, arrays["obs"], arrays["pilot_action"], flags, self.family
                )
                break
            except self.bc.DemoError as e:
                if "already exists" not in str(e):
                    raise
                index += 1
        else:  # pragma: no cover
            raise RuntimeError(f"{self.folder}: could not find a free episode number")
        self.written.append(path)


# ----------------------------------------------------------------------------- CLI


def _make_source(kind: str, family: str, config: str | None):
    import pygame

    if kind in ("gamepad", "auto"):
        pygame.joystick.init()
        if pygame.joystick.get_count() > 0:
            joy = pygame.joystick.Joystick(0)
            joy.init()
            path = rinput.resolve_config_path(config)
            mapping = rinput.load_mapping(family, path)
            print(f"gamepad mapping: {path}")
            print(f"gamepad: {joy.get_name()} ({joy.get_numaxes()} axes)")
            return GamepadSource(mapping, joy)
        if kind == "gamepad":
            raise RuntimeError("--input gamepad: no joystick found")
    return KeyboardSource(family)


def _parse_script(text: str | None, pygame) -> dict[int, list]:
    """'FRAME:KEY:down|up|tap,...' -> {frame: [events]} (scripted demos and screenshots)."""
    script: dict[int, list] = {}
    if not text:
        return script
    for item in text.split(","):
        frame_s, key, kind = item.strip().split(":")
        frame, code = int(frame_s), pygame.key.key_code(key)
        kinds = {"down": [pygame.KEYDOWN], "up": [pygame.KEYUP], "tap": [pygame.KEYDOWN]}[kind]
        for t in kinds:
            script.setdefault(frame, []).append(pygame.event.Event(t, key=code, mod=0))
        if kind == "tap":
            script.setdefault(frame + 1, []).append(pygame.event.Event(pygame.KEYUP, key=code))
    return script


def run_calibration(
    window: Window, family: str, joystick, out: str | Path
) -> rinput.GamepadMapping:
    """Interactive "move the axis you want for ..." calibration; writes the mapping file."""
    cal = rinput.Calibrator(family)
    while not cal.done:
        window.poll()
        if window.quit_requested:
            raise KeyboardInterrupt("calibration aborted")
        axes = [joystick.get_axis(i) for i in range(joystick.get_numaxes())]
        cal.update(axes, 1.0 / FPS)
        window.draw_lines(["Gamepad calibration", cal.prompt, "Esc aborts"])
        window.wait_frame()
    mapping = cal.mapping()
    rinput.save_mapping(mapping, out)
    return mapping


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


def enable_compile_cache() -> None:
    """Keep compiled steps on disk (~/.cache/rsajax/jax, or $JAX_COMPILATION_CACHE_DIR) so
    the second session starts without recompiling the world (minutes on a busy CPU)."""
    import jax

    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        Path("~/.cache/rsajax/jax").expanduser()
    )
    jax.config.update("jax_compilation_cache_dir", folder)


def main(argv: Sequence[str] | None = None) -> int:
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
    window.event_script = _parse_script(args.script, pygame)  # key names need pygame up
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
        source = _make_source(args.input, family, args.gamepad_config)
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
                import json

                Path(args.timing_json).write_text(json.dumps(stats, indent=2))
        if not completed:
            print("quit before the last episode ended (the episode in flight was not recorded)")
        return 0
    finally:
        window.close()


if __name__ == "__main__":
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    sys.exit(main())
