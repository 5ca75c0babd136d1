"""Flying a world by hand, everything but the drawing (testable without a display):

- `Stepper`: one env and an optional copilot, one jitted function per step
  (copilot residual -> clip(a_h + a_r, -1, 1) -> world.step, rsajax.models.shared_control).
  A `residual_gain` of 0 is the placebo (a_r = 0) and runs the very same compiled code
  as the real copilot.
- `PlayLoop`: the state machine READY -> FLYING -> ENDED -> READY ... -> FINISHED, the
  score, the outcome message and the episode counter; it calls `on_episode_end` with the
  finished episode's trajectory (recording, study logging).
- `EpisodeRecorder`: finished episodes as demonstration files (rsajax.pilots.bc).

The window: rsajax.human.window; the command: rsajax.play.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rsajax import envs
from rsajax.evaluation.sources import load_copilot_source
from rsajax.human import input as rinput
from rsajax.io import compile_cache
from rsajax.models import shared_control
from rsajax.pilots import bc

__all__ = [
    "PLAYABLE_WORLDS",
    "FPS",
    "Stepper",
    "Phase",
    "EpisodeOutcome",
    "Trajectory",
    "PlayLoop",
    "View",
    "load_copilot_spec",
    "EpisodeRecorder",
    "outcome_message",
]

PLAYABLE_WORLDS = ("lunar_lander", "lunar_reacher", "drone_reacher")
FPS = 50  # the worlds' step rate: one agent step per frame
MAX_SKIPPED_DRAWS = 4  # at most this many steps in a row without drawing when behind


# ----------------------------------------------------------------------------- copilot


def load_copilot_spec(spec: str | None, world_name: str):
    """`--copilot` value -> `rsajax.evaluation.rollout.Copilot` (params, act, name), or None.

    Accepts what `python -m rsajax.evaluate --copilot` accepts (resolved by
    `rsajax.evaluation.sources.load_copilot_source`): `none`, `release` (the paper's copilot for
    this world's family), a released `.pt` (it sees the full observation it was trained on), a
    project model file (.npz) or a training run folder. A copilot made for another world is refused,
    naming the file, before anything is compiled.
    """
    if spec is None or str(spec).lower() == "none":
        return None

    if str(spec) != "release" and not Path(spec).exists():
        raise FileNotFoundError(f"--copilot {spec}: no such file or run folder")
    return load_copilot_source(spec, world_name)


# ----------------------------------------------------------------------------- stepper


def enable_compile_cache() -> None:
    """Keep compiled steps on disk (this host's folder under ~/.cache/rsajax/jax, or under
    $JAX_COMPILATION_CACHE_DIR; rsajax.io.compile_cache) so the second session starts
    without recompiling the world (minutes on a busy CPU)."""
    compile_cache.enable(os.environ.get("JAX_COMPILATION_CACHE_DIR") or None)


class Stepper:
    """One env plus an optional copilot, stepped by one jitted function.

    `copilot` is None or anything with `.params` and `.act(params, obs[n, obs],
    pilot_action[n, act], key, deterministic) -> residual[n, act]`
    (rsajax.evaluation.rollout.Copilot).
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

        if world is None:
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


# ----------------------------------------------------------------------------- recording


class EpisodeRecorder:
    """Appends each finished episode to a demonstrations folder in rsajax.pilots.bc's format.

    Episodes go to `folder/<pilot_name>/episode_<n>.npz` through `rsajax.pilots.bc.write_episode`
    (atomic: temp file, fsync, rename, fsync of the folder) the moment the episode ends, so
    a quit or a crash loses at most the episode in flight. Numbering continues after the
    files already there; existing files are never overwritten. The recorded action is the
    human's own (a_h, before any copilot residual), with the observation they acted on, so
    the folder feeds `rsajax.pilots.bc.train_bc_folder` directly. Keep one folder per task: the
    BC reader accepts one world family per folder, and lander and reacher demonstrations
    would mix.
    """

    def __init__(self, folder: str | Path, world_name: str, pilot_name: str = "human"):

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
