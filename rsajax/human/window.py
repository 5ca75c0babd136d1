"""The thin pygame layer of play and the study: events -> held keys / buttons, input
source (keyboard or gamepad) -> pilot action, renderer frame + HUD -> screen, 50 Hz
pacing and per-frame timing, and the gamepad calibration.

Keyboard (see rsajax.human.input for the ramp): Space/Enter starts an episode, P pauses,
Esc quits (the episode in flight is not recorded).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rsajax.envs import render as render_mod
from rsajax.human import input as rinput
from rsajax.human.play_loop import FPS, MAX_SKIPPED_DRAWS, Phase, PlayLoop, View

__all__ = ["FrameTimer", "KeyboardSource", "GamepadSource", "Window"]

log = logging.getLogger(__name__)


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


# ----------------------------------------------------------------------------- CLI


def make_source(kind: str, family: str, config: str | None):
    import pygame

    if kind in ("gamepad", "auto"):
        pygame.joystick.init()
        if pygame.joystick.get_count() > 0:
            joy = pygame.joystick.Joystick(0)
            joy.init()
            path = rinput.resolve_config_path(config)
            mapping = rinput.load_mapping(family, path)
            log.info(f"gamepad mapping: {path}")
            log.info(f"gamepad: {joy.get_name()} ({joy.get_numaxes()} axes)")
            return GamepadSource(mapping, joy)
        if kind == "gamepad":
            raise RuntimeError("--input gamepad: no joystick found")
    return KeyboardSource(family)


def parse_script(text: str | None, pygame) -> dict[int, list]:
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
