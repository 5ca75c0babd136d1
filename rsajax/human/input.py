"""Human input for the play and study tools: keyboard ramps, gamepad mapping, calibration.

Everything here is plain Python/numpy with no pygame import, so it can be driven by
scripted input in tests. The window code (rsajax.play) turns pygame events into the
calls below:

- `KeyboardRamp`: the keys held now (pygame key names such as "up", "w") -> a continuous
  action in [-1, 1]^n. A held key moves its action component toward +-1 at
  `rise_rate` units/s; with neither key of a pair held (or both), the component moves
  back to exactly 0 at `release_rate` units/s. Reversing (holding the key opposite to the
  component's sign) also moves at `release_rate` until the target is reached. The change
  per step is clipped, so a component never overshoots its target (a slew-rate limiter,
  not an exponential: it reaches 0 exactly, which matters for Lunar Lander's main engine
  that fires whenever a[0] > 0).
- `GamepadMapping`: which joystick axis drives which action component, its sign, and a
  dead zone; `gamepad_action(mapping, joystick)` reads any object with
  `get_axis(i)` / `get_numaxes()` (a pygame joystick or a scripted one).
- `Calibrator`: the "move the axis you want for thrust" procedure, as a state machine
  fed with axis readings; it produces a `GamepadMapping` to save with `save_mapping`.

Action layouts (component order as the worlds expect):
  lunar  (2): main_engine (+1 = full thrust; <= 0 = off), lateral (+1 pushes right)
  drone  (4): thrust (-1 = full climb, 0 = hover, +1 = descend), roll (+1 = right wing
              down), pitch (+1 = nose up; -1 = nose down, flies forward), yaw (+1 = turn
              right seen from above)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from rsajax.config import REPO_ROOT, read_yaml_mapping
from rsajax.io.atomic import write_atomically

__all__ = [
    "ACTION_NAMES",
    "KEY_BINDINGS",
    "KeyboardRamp",
    "AxisBinding",
    "GamepadMapping",
    "JoystickLike",
    "ScriptedJoystick",
    "apply_dead_zone",
    "gamepad_action",
    "default_mapping",
    "load_mapping",
    "save_mapping",
    "mapping_to_dict",
    "mapping_from_dict",
    "Calibrator",
    "family_of",
    "DEFAULT_CONFIG_PATH",
    "USER_CONFIG_PATH",
    "resolve_config_path",
]

DEFAULT_CONFIG_PATH = REPO_ROOT / "configs" / "gamepad_default.yaml"
# Where `--calibrate` writes when no --gamepad-config is given, and where play looks next.
USER_CONFIG_PATH = Path("~/.config/rsajax/gamepad.yaml").expanduser()


def resolve_config_path(path: str | Path | None) -> Path:
    """The gamepad config to read: `path` if given, else the user's calibrated file if it
    exists, else configs/gamepad_default.yaml."""
    if path is not None:
        return Path(path)
    return USER_CONFIG_PATH if USER_CONFIG_PATH.exists() else DEFAULT_CONFIG_PATH


ACTION_NAMES: dict[str, tuple[str, ...]] = {
    "lunar": ("main_engine", "lateral"),
    "drone": ("thrust", "roll", "pitch", "yaw"),
}

# What the calibration prompt asks the person to do for each component, and which sign
# of the action that movement must produce.
CALIBRATION_PROMPTS: dict[str, dict[str, tuple[str, float]]] = {
    "lunar": {
        "main_engine": ("push it toward FULL THRUST", +1.0),
        "lateral": ("push it toward PUSH RIGHT", +1.0),
    },
    "drone": {
        "thrust": ("push it toward CLIMB", -1.0),
        "roll": ("push it toward ROLL RIGHT", +1.0),
        "pitch": ("push it toward NOSE DOWN / FORWARD", -1.0),
        "yaw": ("push it toward TURN RIGHT", +1.0),
    },
}

# Keyboard: per component, (keys pushing toward -1, keys pushing toward +1).
KEY_BINDINGS: dict[str, tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]] = {
    "lunar": (
        (("down", "s"), ("up", "w")),  # main engine: Up/W fires it
        (("left", "a"), ("right", "d")),  # lateral: Left/A pushes left
    ),
    "drone": (
        (("w",), ("s",)),  # thrust: W climbs (-1), S descends (+1)
        (("left",), ("right",)),  # roll
        (("up",), ("down",)),  # pitch: Up = nose down (-1), flies forward
        (("a",), ("d",)),  # yaw
    ),
}


def family_of(world_name: str) -> str:
    """'lunar' or 'drone' for a registry world name."""
    if world_name.startswith("lunar"):
        return "lunar"
    if world_name.startswith("drone"):
        return "drone"
    raise ValueError(f"no input layout for world {world_name!r} (expected lunar_* or drone_*)")


def _check_family(family: str) -> None:
    if family not in ACTION_NAMES:
        raise ValueError(f"unknown input family {family!r}; expected one of {list(ACTION_NAMES)}")


# ----------------------------------------------------------------------------- keyboard


@dataclasses.dataclass
class KeyboardRamp:
    """Held keys -> analogue-like action. Rates are in action units per second.

    Defaults: rise 5/s (0 -> 1 in 0.2 s, 10 steps at 50 Hz), release 10/s (1 -> 0 in
    0.1 s, 5 steps).
    """

    family: str
    rise_rate: float = 5.0
    release_rate: float = 10.0
    action: np.ndarray = dataclasses.field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        _check_family(self.family)
        if not (self.rise_rate > 0 and self.release_rate > 0):
            raise ValueError(
                f"keyboard rates must be > 0, got rise {self.rise_rate}, "
                f"release {self.release_rate}"
            )
        if self.action is None:
            self.action = np.zeros(len(ACTION_NAMES[self.family]), np.float64)

    def targets(self, held: Iterable[str]) -> np.ndarray:
        """[n] target per component: -1, 0 or +1 from the keys held."""
        held = set(held)
        out = np.zeros(len(ACTION_NAMES[self.family]), np.float32)
        for i, (neg, pos) in enumerate(KEY_BINDINGS[self.family]):
            out[i] = float(any(k in held for k in pos)) - float(any(k in held for k in neg))
        return out

    def update(self, held: Iterable[str], dt: float) -> np.ndarray:
        """Advance by dt seconds with the keys `held`; returns a copy of the [n] action."""
        target = self.targets(held)
        reversing = self.action * target < 0
        rate = np.where((target == 0) | reversing, self.release_rate, self.rise_rate)
        delta = np.clip(target - self.action, -rate * dt, rate * dt)
        action = np.clip(self.action + delta, -1.0, 1.0)
        # float64 state, snapped onto the target when within rounding, so a released key
        # leaves exactly 0 (not a residue whose sign would pick the wrong rate next step)
        self.action = np.where(np.abs(action - target) < 1e-9, target, action)
        return self.action.astype(np.float32)

    def reset(self) -> None:
        self.action = np.zeros_like(self.action)


# ----------------------------------------------------------------------------- gamepad


class JoystickLike(Protocol):
    """What the mapping code reads: pygame.joystick.JoystickType has these methods."""

    def get_numaxes(self) -> int: ...

    def get_axis(self, i: int) -> float: ...

    def get_numbuttons(self) -> int: ...

    def get_button(self, i: int) -> bool: ...


class ScriptedJoystick:
    """A stand-in joystick whose axes and buttons are set by code (tests, replays)."""

    def __init__(self, n_axes: int = 6, n_buttons: int = 12, rest: Sequence[float] | None = None):
        self.axes = list(rest) if rest is not None else [0.0] * n_axes
        self.buttons = [False] * n_buttons

    def get_numaxes(self) -> int:
        return len(self.axes)

    def get_axis(self, i: int) -> float:
        return float(self.axes[i])

    def get_numbuttons(self) -> int:
        return len(self.buttons)

    def get_button(self, i: int) -> bool:
        return bool(self.buttons[i])

    def get_name(self) -> str:
        return "scripted joystick"


@dataclasses.dataclass(frozen=True)
class AxisBinding:
    """One action component read from one axis: value = dead_zone(+-axis)."""

    name: str
    axis: int
    invert: bool = False


@dataclasses.dataclass(frozen=True)
class GamepadMapping:
    family: str
    bindings: tuple[AxisBinding, ...]
    dead_zone: float = 0.1
    start_button: int = 0  # starts the next episode / answers "yes"
    pause_button: int = 7

    def __post_init__(self):
        _check_family(self.family)
        names = tuple(b.name for b in self.bindings)
        if names != ACTION_NAMES[self.family]:
            raise ValueError(
                f"gamepad mapping for {self.family} must bind {ACTION_NAMES[self.family]} "
                f"in that order, got {names}"
            )
        if not 0.0 <= self.dead_zone < 1.0:
            raise ValueError(f"dead_zone must be in [0, 1), got {self.dead_zone}")
        for b in self.bindings:
            if not isinstance(b.axis, int) or b.axis < 0:
                raise ValueError(f"axis for {b.name} must be an integer >= 0, got {b.axis!r}")


def apply_dead_zone(value: float | np.ndarray, dead_zone: float) -> np.ndarray:
    """Rescaled dead zone: 0 inside |v| < dead_zone, then linear from 0 to +-1.

    out = sign(v) * max(|v| - dz, 0) / (1 - dz), clipped to [-1, 1]: continuous at the
    edge of the dead zone, and full deflection still gives +-1.
    """
    v = np.asarray(value, np.float32)
    mag = np.maximum(np.abs(v) - dead_zone, 0.0) / (1.0 - dead_zone)
    return np.clip(np.sign(v) * mag, -1.0, 1.0).astype(np.float32)


def gamepad_action(mapping: GamepadMapping, joystick: JoystickLike) -> np.ndarray:
    """[n] action from the joystick's axes under `mapping` (NaN readings count as 0)."""
    n_axes = joystick.get_numaxes()
    raw = np.zeros(len(mapping.bindings), np.float32)
    for i, b in enumerate(mapping.bindings):
        if b.axis >= n_axes:
            raise ValueError(
                f"gamepad mapping binds {b.name} to axis {b.axis}, but the joystick has "
                f"only {n_axes} axes; run `python -m rsajax.play --calibrate`"
            )
        v = float(joystick.get_axis(b.axis))
        raw[i] = 0.0 if not np.isfinite(v) else (-v if b.invert else v)
    return apply_dead_zone(raw, mapping.dead_zone)


# Defaults follow the paper's joystick scripts (an Xbox-style pad under SDL: axis 0/1 left
# stick x/y, 3/4 right stick x/y, stick up reads -1): lunar on the right stick (main =
# -axis 4, lateral = axis 3), drone with thrust+yaw on the left stick, roll+pitch right.
_DEFAULT_AXES = {
    "lunar": (("main_engine", 4, True), ("lateral", 3, False)),
    "drone": (("thrust", 1, False), ("roll", 3, False), ("pitch", 4, False), ("yaw", 0, False)),
}


def default_mapping(family: str) -> GamepadMapping:
    _check_family(family)
    return GamepadMapping(
        family, tuple(AxisBinding(n, a, inv) for n, a, inv in _DEFAULT_AXES[family])
    )


def mapping_to_dict(mapping: GamepadMapping) -> dict[str, Any]:
    return {
        "dead_zone": float(mapping.dead_zone),
        "start_button": int(mapping.start_button),
        "pause_button": int(mapping.pause_button),
        "axes": {b.name: {"axis": int(b.axis), "invert": bool(b.invert)} for b in mapping.bindings},
    }


def mapping_from_dict(family: str, d: Any, source: str = "<dict>") -> GamepadMapping:
    """Parse one family's section of a gamepad config; errors name the file and key."""
    _check_family(family)
    if not isinstance(d, dict):
        raise ValueError(f"{source}: section {family!r} must be a mapping, got {type(d).__name__}")
    unknown = set(d) - {"dead_zone", "start_button", "pause_button", "axes"}
    if unknown:
        raise ValueError(f"{source}: unknown keys in {family!r}: {sorted(unknown)}")
    axes = d.get("axes")
    if not isinstance(axes, dict):
        raise ValueError(f"{source}: {family}.axes must be a mapping of action name -> axis")
    bindings = []
    for name in ACTION_NAMES[family]:
        if name not in axes:
            raise ValueError(f"{source}: {family}.axes is missing {name!r}")
        entry = axes[name]
        if not isinstance(entry, dict) or "axis" not in entry:
            raise ValueError(f"{source}: {family}.axes.{name} needs an 'axis' integer")
        axis, invert = entry["axis"], entry.get("invert", False)
        if not isinstance(axis, int) or isinstance(axis, bool) or axis < 0:
            raise ValueError(f"{source}: {family}.axes.{name}.axis must be an integer >= 0")
        if not isinstance(invert, bool):
            raise ValueError(f"{source}: {family}.axes.{name}.invert must be true or false")
        bindings.append(AxisBinding(name, axis, invert))
    extra = set(axes) - set(ACTION_NAMES[family])
    if extra:
        raise ValueError(f"{source}: {family}.axes has unknown actions {sorted(extra)}")
    try:
        return GamepadMapping(
            family,
            tuple(bindings),
            dead_zone=float(d.get("dead_zone", 0.1)),
            start_button=int(d.get("start_button", 0)),
            pause_button=int(d.get("pause_button", 7)),
        )
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {family}: {e}") from e


def load_mapping(family: str, path: str | Path | None = None) -> GamepadMapping:
    """Read `family`'s mapping from a YAML file (default configs/gamepad_default.yaml).

    A file without a section for `family` gives the built-in default for it.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if not path.exists():
        if path == DEFAULT_CONFIG_PATH:
            return default_mapping(family)
        raise FileNotFoundError(f"gamepad config {path} does not exist")
    doc = read_yaml_mapping(path, "gamepad config (lunar:/drone: sections)", ValueError)
    if family not in doc:
        return default_mapping(family)
    return mapping_from_dict(family, doc[family], str(path))


def save_mapping(mapping: GamepadMapping, path: str | Path) -> None:
    """Write (or update) `mapping`'s family section in the YAML file at `path`, atomically."""
    path = Path(path)
    doc: dict[str, Any] = {}
    if path.exists():
        loaded = yaml.safe_load(path.read_text())
        if isinstance(loaded, dict):
            doc = loaded
    doc[mapping.family] = mapping_to_dict(mapping)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(
        path,
        "# rsajax gamepad mapping (written by `python -m rsajax.play --calibrate`)\n"
        + yaml.safe_dump(doc, sort_keys=False),
    )


# ----------------------------------------------------------------------------- calibration


class Calibrator:
    """ "Move the axis you want for <action>": one axis per component, in order.

    Feed it `update(axes, dt)` every frame with all axis readings. For each component it
    (1) waits for the sticks to be at rest and records the rest values, (2) waits until one
    axis not yet used has moved more than `threshold` from its rest value for `hold_s`
    seconds, binds that axis (inverted when the movement's sign is opposite to the sign the
    prompt asks for), then (3) waits for the axis to come back before the next prompt.
    """

    def __init__(
        self,
        family: str,
        dead_zone: float = 0.1,
        threshold: float = 0.6,
        hold_s: float = 0.3,
        rest_s: float = 0.3,
    ):
        _check_family(family)
        self.family = family
        self.dead_zone = dead_zone
        self.threshold = threshold
        self.hold_s = hold_s
        self.rest_s = rest_s
        self.bindings: list[AxisBinding] = []
        self._stage = "rest"  # rest -> move -> release -> rest ...
        self._timer = 0.0
        self._rest: np.ndarray | None = None
        self._candidate: tuple[int, float] | None = None

    @property
    def done(self) -> bool:
        return len(self.bindings) == len(ACTION_NAMES[self.family])

    @property
    def current(self) -> str | None:
        return None if self.done else ACTION_NAMES[self.family][len(self.bindings)]

    @property
    def prompt(self) -> str:
        if self.done:
            return "Calibration done."
        name = self.current
        text, _ = CALIBRATION_PROMPTS[self.family][name]
        if self._stage == "rest":
            return f"Let go of the sticks (centre them) ... next: {name}"
        if self._stage == "move":
            return f"Move the axis you want for {name.upper()}: {text}, and hold it"
        return f"Got axis {self.bindings[-1].axis} for {self.bindings[-1].name}; let go"

    def update(self, axes: Sequence[float], dt: float) -> None:
        axes = np.nan_to_num(np.asarray(axes, np.float64))
        if self.done:
            return
        if self._stage == "rest":
            if self._rest is None or np.max(np.abs(axes - self._rest)) > 0.05:
                self._rest, self._timer = axes.copy(), 0.0
            else:
                self._timer += dt
                if self._timer >= self.rest_s:
                    self._stage, self._timer, self._candidate = "move", 0.0, None
            return
        if self._stage == "move":
            dev = axes - self._rest
            used = {b.axis for b in self.bindings}
            for a in used:
                dev[a] = 0.0
            best = int(np.argmax(np.abs(dev)))
            if abs(dev[best]) < self.threshold:
                self._candidate, self._timer = None, 0.0
                return
            if self._candidate is None or self._candidate[0] != best:
                self._candidate, self._timer = (best, float(np.sign(dev[best]))), 0.0
                return
            self._timer += dt
            if self._timer >= self.hold_s:
                _, wanted_sign = CALIBRATION_PROMPTS[self.family][self.current]
                axis, moved_sign = self._candidate
                self.bindings.append(AxisBinding(self.current, axis, moved_sign != wanted_sign))
                self._stage, self._timer = "release", 0.0
            return
        # release: wait for the bound axis to come back near its rest value
        last = self.bindings[-1].axis
        if abs(axes[last] - self._rest[last]) < 0.2:
            self._stage, self._timer, self._rest = "rest", 0.0, None

    def mapping(self, start_button: int = 0, pause_button: int = 7) -> GamepadMapping:
        if not self.done:
            raise RuntimeError(f"calibration not finished (still waiting for {self.current})")
        return GamepadMapping(
            self.family, tuple(self.bindings), self.dead_zone, start_button, pause_button
        )
