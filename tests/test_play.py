"""rsajax.play: the loop state machine, the window under SDL's dummy driver, recording.

A toy world (1-D point on a line, the World protocol of envs/core.py) keeps these tests
fast and gives outcomes that can be computed by hand; one slow test flies the real Lunar
Lander through the real renderer.
"""

from __future__ import annotations

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from rsajax.human import input as rinput
from rsajax.human import play_loop
from rsajax.human import window as window_lib
from rsajax.pilots import bc

pygame = pytest.importorskip("pygame")
pygame.display.init()  # key names <-> codes need the video subsystem (dummy driver here)


@struct.dataclass
class ToyParams:
    speed: float = 0.1  # x moves by speed * a[0] per step
    goal: float = 1.0  # success at x >= goal
    floor: float = -0.3  # crash at x <= floor
    max_steps: int = struct.field(pytree_node=False, default=60)


@struct.dataclass
class ToyPipeline:
    x: jax.Array


class ToyWorld:
    """Point on a line: x += speed * clip(a0); reward = a0; success/crash/timeout flags."""

    name = "toy"
    observation_size = 31  # lunar-sized, so recordings pass rsajax.pilots.bc's lunar validation
    action_size = 2

    def default_params(self):
        return ToyParams()

    def _state(self, x, steps, rng, reward, done, success, crash, timeout):
        # obs[1] is the elapsed fraction of the episode, so a recording normalised as lunar
        # data stays within a few std of the lander's own observations (obs[1] is its y,
        # mean 0.70, std 0.50): the raw step count reached 31 std, where BC's
        # maximum-likelihood fit diverged for 3 keys in 4 and the BC test passed by luck.
        elapsed = jnp.float32(steps) / jnp.float32(ToyParams().max_steps)
        obs = jnp.zeros(31, jnp.float32).at[0].set(x).at[1].set(elapsed)
        info = {
            "rng": rng,
            "steps": steps,
            "terminated": jnp.maximum(success, crash),
            "truncated": timeout,
            "success": success,
            "crash": crash,
            "timeout": timeout,
        }
        return play_state(ToyPipeline(x), obs, reward, done, info)

    def reset(self, key, params):
        z = jnp.float32(0.0)
        return self._state(jnp.float32(0.0), jnp.int32(0), key, z, z, z, z, z)

    def step(self, state, action, params):
        a = jnp.clip(action, -1.0, 1.0)
        x = state.pipeline_state.x + params.speed * a[0]
        steps = state.info["steps"] + 1
        success = (x >= params.goal - 1e-6).astype(jnp.float32)
        crash = (x <= params.floor).astype(jnp.float32)
        timeout = ((steps >= params.max_steps) & (success + crash == 0)).astype(jnp.float32)
        done = jnp.maximum(jnp.maximum(success, crash), timeout)
        return self._state(x, steps, state.info["rng"], a[0], done, success, crash, timeout)


def play_state(pipeline, obs, reward, done, info):
    from rsajax.envs.core import State

    return State(pipeline_state=pipeline, obs=obs, reward=reward, done=done, metrics={}, info=info)


def toy_render(world_name, state, params, **kwargs):
    """A frame whose brightness encodes x, so screenshots show the state drawn."""
    x = float(state.pipeline_state.x)
    frame = np.zeros((60, 80, 3), np.uint8)
    col = int(np.clip((x + 0.3) / 1.3 * 79, 0, 79))
    frame[:, col] = 255
    return frame


class PushCopilot:
    """A copilot whose residual is a constant push (params = the push vector)."""

    def __init__(self, push):
        self.params = jnp.asarray(push, jnp.float32)
        self.name = "push"

    @staticmethod
    def act(params, obs, pilot_action, key, deterministic):
        return jnp.broadcast_to(params, pilot_action.shape)


def toy_stepper(copilot=None, seed=0):
    world = ToyWorld()
    return play_loop.Stepper("toy", copilot, seed, world=world, params=world.default_params())


def key_event(kind, name):
    return pygame.event.Event(kind, key=pygame.key.key_code(name), mod=0)


def held_up_steps_to_goal(speed=0.1, goal=1.0, rise=5.0, dt=0.02):
    """Closed form of the keyboard ramp: a_k = min(1, k * rise * dt); x_n = speed * sum a_k."""
    x, k = 0.0, 0
    while x < goal - 1e-6:
        k += 1
        x += speed * min(1.0, k * rise * dt)
    return k


# ----------------------------------------------------------------------------- loop logic


def test_loop_state_machine_and_outcomes():
    stepper = toy_stepper()
    ended = []
    loop = play_loop.PlayLoop(
        stepper, 2, end_hold_s=0.1, on_episode_end=lambda o, t: ended.append((o, t.arrays()))
    )
    assert loop.phase is play_loop.Phase.READY
    assert loop.tick(np.array([1.0, 0.0])) is None  # nothing moves before start
    assert float(stepper.state.pipeline_state.x) == 0.0
    loop.press_start()
    for _ in range(10):  # full thrust: 0.1 per step, goal 1.0 at step 10
        loop.tick(np.array([1.0, 0.0], np.float32))
    assert loop.phase is play_loop.Phase.ENDED
    o, traj = ended[0]
    assert (o.success, o.crash, o.steps) == (True, False, 10)
    assert o.episode_return == pytest.approx(10.0)
    assert traj["obs"].shape == (10, 31) and traj["pilot_action"].shape == (10, 2)
    np.testing.assert_allclose(traj["obs"][:, 0], 0.1 * np.arange(10), atol=1e-6)
    assert "Target reached!" in loop.view().message
    for _ in range(5):  # 0.1 s of ENDED -> next episode's READY
        loop.tick(np.zeros(2))
    assert loop.phase is play_loop.Phase.READY and loop.episode == 1
    assert float(stepper.state.pipeline_state.x) == 0.0  # fresh reset
    assert loop.view().hud[0] == "Episode 2/2"
    loop.press_start()
    for _ in range(3):
        loop.tick(np.array([-1.0, 0.0], np.float32))
    assert ended[1][0].crash and ended[1][0].steps == 3
    assert loop.view().message.startswith("Crashed")
    loop.press_start()  # skip the message
    assert loop.finished
    assert loop.view().hud[2] == "Successes 1  Crashes 1"


def test_pause_freezes_the_world():
    stepper = toy_stepper()
    loop = play_loop.PlayLoop(stepper, 1)
    loop.press_start()
    loop.tick(np.array([1.0, 0.0]))
    loop.toggle_pause()
    for _ in range(5):
        assert loop.tick(np.array([1.0, 0.0])) is None
    assert loop.steps == 1 and "Paused" in loop.view().message


def test_stepper_composes_residual_and_placebo_gain():
    stepper = toy_stepper(PushCopilot([0.5, -0.25]))
    stepper.reset()
    r = stepper.step(np.array([0.8, 0.0], np.float32))
    np.testing.assert_allclose(r.residual, [0.5, -0.25])
    np.testing.assert_allclose(r.applied_action, [1.0, -0.25])  # clip(0.8 + 0.5) = 1
    stepper.residual_gain = 0.0  # the placebo: a_r = 0 through the same compiled step
    r = stepper.step(np.array([0.8, 0.0], np.float32))
    np.testing.assert_array_equal(r.residual, [0.0, 0.0])
    np.testing.assert_allclose(r.applied_action, [0.8, 0.0])
    assert stepper._step._cache_size() == 1  # one compilation serves both
    with pytest.raises(ValueError, match="non-finite"):
        stepper.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="shape"):
        stepper.step(np.zeros(3, np.float32))


def test_frame_timer_summary():
    t = window_lib.FrameTimer()
    for i in range(105):
        t.add(float(i), 1.0, 2.0, 3.0)
    s = t.summary(skip=5)
    assert s["frames"] == 100
    assert s["frame_median_ms"] == pytest.approx(np.median(np.arange(5, 105)))
    assert s["frame_p99_ms"] == pytest.approx(np.percentile(np.arange(5, 105), 99))
    assert s["frames_over_20ms"] == 104 - 20


# ----------------------------------------------------------------------------- window


def test_window_keyboard_play_through_real_event_path(tmp_path):
    """Scripted key events go through pygame's queue into the window, the ramp and the loop."""
    k = held_up_steps_to_goal()
    script = {
        1: [key_event(pygame.KEYDOWN, "space")],  # frame 0 shows READY before any input
        2: [key_event(pygame.KEYUP, "space"), key_event(pygame.KEYDOWN, "up")],
    }
    text: list[str] = []
    shot = tmp_path / "shot.png"
    window = window_lib.Window(
        "toy",
        render_fn=toy_render,
        text_log=text,
        event_script=script,
        pace=False,
        screenshot={5: str(shot)},
    )
    outcomes = []
    loop = play_loop.PlayLoop(
        toy_stepper(), 1, end_hold_s=0.04, on_episode_end=lambda o, t: outcomes.append(o)
    )
    try:
        assert window.run(loop, window_lib.KeyboardSource("lunar"), max_frames=500)
    finally:
        window.close()
    # the start press at frame 1 steps once with no key held (action 0); "up" is held from
    # frame 2, so the ramp's closed form gives the success step
    assert outcomes[0].success and outcomes[0].steps == k + 1
    assert "Target reached!  score " + f"{outcomes[0].episode_return:.1f}" in text
    assert "Episode 1/1" in text
    assert shot.exists() and pygame.image.load(str(shot)).get_size() == (80, 60)
    assert window.timer.summary(skip=0)["frames"] == k + 1


def test_window_gamepad_play_with_scripted_joystick():
    joy = rinput.ScriptedJoystick(n_axes=6)
    mapping = rinput.default_mapping("lunar")  # main engine = -axis 4

    class Driver(window_lib.GamepadSource):
        """Presses A at frame 0, then holds the stick at half thrust."""

        frame = 0

        def action(self, held, dt):
            joy.axes[4] = -0.55  # (0.55 - 0.1) / 0.9 = 0.5 after the dead zone
            return super().action(held, dt)

        def start_pressed(self):
            joy.buttons[0] = Driver.frame == 0
            Driver.frame += 1
            return super().start_pressed()

    window = window_lib.Window("toy", render_fn=toy_render, pace=False)
    outcomes = []
    loop = play_loop.PlayLoop(toy_stepper(), 1, on_episode_end=lambda o, t: outcomes.append(t))
    try:
        window.run(loop, Driver(mapping, joy), max_frames=200)
    finally:
        window.close()
    actions = outcomes[0].arrays()["pilot_action"]
    np.testing.assert_allclose(actions[:, 0], 0.5, atol=1e-6)
    assert actions.shape[0] == 20  # 0.05 per step to reach 1.0


def test_escape_quits_and_loses_only_the_episode_in_flight():
    script = {1: [key_event(pygame.KEYDOWN, "space")], 4: [key_event(pygame.KEYDOWN, "escape")]}
    window = window_lib.Window("toy", render_fn=toy_render, event_script=script, pace=False)
    ended = []
    loop = play_loop.PlayLoop(toy_stepper(), 3, on_episode_end=lambda o, t: ended.append(o))
    try:
        assert window.run(loop, window_lib.KeyboardSource("lunar")) is False
    finally:
        window.close()
    assert ended == [] and loop.steps == 3


def test_script_parser_builds_key_events():
    script = window_lib.parse_script("0:space:tap,5:up:down,9:up:up", pygame)
    assert [e.type for e in script[0]] == [pygame.KEYDOWN]
    assert [e.type for e in script[1]] == [pygame.KEYUP]
    assert script[5][0].key == pygame.K_UP and script[9][0].type == pygame.KEYUP


# ----------------------------------------------------------------------------- recording


def test_recording_round_trips_into_bc_dataset(tmp_path):
    folder = tmp_path / "demos"
    recorder = play_loop.EpisodeRecorder(folder, "lunar_toy", pilot_name="tester")
    loop = play_loop.PlayLoop(
        toy_stepper(), 3, end_hold_s=0.0, auto_start=True, on_episode_end=recorder
    )
    script = [np.array([1.0, 0.3]), np.array([-1.0, -0.2]), np.array([0.5, 0.9])]
    trajectories = []
    for ep in range(3):
        while loop.phase is not play_loop.Phase.ENDED:
            loop.tick(script[ep].astype(np.float32))
        trajectories.append(loop.trajectory.arrays())
        loop.press_start()
    assert loop.finished and len(recorder.written) == 3
    demos = bc.read_demonstrations(folder)
    assert list(demos) == ["tester"] and len(demos["tester"]) == 3
    for got, want in zip(demos["tester"], trajectories, strict=True):
        np.testing.assert_array_equal(got.obs, want["obs"])
        np.testing.assert_array_equal(got.action, want["pilot_action"])
        assert got.world == "lunar"
    outcomes = [tuple(ep.flags) for ep in demos["tester"]]
    assert outcomes == [(1, 0, 0), (0, 1, 0), (1, 0, 0)]  # success, crash, success
    # a second session appends after the existing files, never overwriting them
    again = play_loop.EpisodeRecorder(folder, "lunar_toy", pilot_name="tester")
    loop = play_loop.PlayLoop(toy_stepper(), 1, auto_start=True, on_episode_end=again)
    while not loop.outcomes:
        loop.tick(np.array([1.0, 0.0], np.float32))
    assert again.written[0].name == "episode_00003.npz"


@pytest.mark.slow
def test_recorded_folder_trains_a_bc_pilot(tmp_path):
    """The BC trainer takes a recorded folder as it is and its pilot imitates the person."""
    folder = tmp_path / "demos"
    recorder = play_loop.EpisodeRecorder(folder, "lunar_toy", pilot_name="tester")
    loop = play_loop.PlayLoop(
        toy_stepper(), 4, end_hold_s=0.0, auto_start=True, on_episode_end=recorder
    )
    # A steady demonstrator with a hand's tremor: a = (0.6, -0.3) + N(0, 0.02^2) per step.
    # Without the tremor every action is the same and maximum likelihood is degenerate
    # (the std is driven towards the -20 clip and the mean oscillates: its worst error
    # over 12 keys was 0.094); with it the fit is well posed (worst 0.042 over 12 keys).
    tremor = np.random.default_rng(0)
    while not loop.finished:
        loop.tick((np.array([0.6, -0.3]) + 0.02 * tremor.standard_normal(2)).astype(np.float32))
        if loop.phase is play_loop.Phase.ENDED:
            loop.press_start()
    models = bc.train_bc_folder(folder, tmp_path / "models", jax.random.PRNGKey(0), epochs=300)
    assert set(models) == {"tester"} and models["tester"].exists()
    from rsajax.io.model_files import load_model
    from rsajax.models.networks import GaussianPolicy
    from rsajax.pilots.surrogates import obs_normalisation

    header, trees = load_model(models["tester"], "bc_pilot")
    obs = bc.read_demonstrations(folder)["tester"][0].obs
    mean, scale = obs_normalisation("lunar")
    x = (obs[:, :9] - mean[:9]) / scale[:9]
    action_mean, log_std = GaussianPolicy(2).apply(trees["policy"], jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(action_mean), np.tile([0.6, -0.3], (len(x), 1)), atol=0.1)
    # ... and its spread is the person's tremor, within a factor of two.
    assert np.all((np.exp(log_std) > 0.01) & (np.exp(log_std) < 0.04)), np.exp(log_std)


@pytest.mark.slow
def test_real_lunar_lander_window_frame_budget(tmp_path):
    """The real world, renderer and window: a frame's work fits the 20 ms budget.

    Asserted on the process CPU time per frame (median), which a machine shared with other
    jobs does not inflate the way it inflates wall time; the wall figures are printed."""
    stepper = play_loop.Stepper("lunar_lander", None, 0)
    script = {
        1: [key_event(pygame.KEYDOWN, "space")],
        2: [key_event(pygame.KEYDOWN, "up")],
        30: [key_event(pygame.KEYUP, "up")],
    }
    window = window_lib.Window("lunar_lander", event_script=script, pace=False)
    loop = play_loop.PlayLoop(stepper, 1)
    try:
        window.run(loop, window_lib.KeyboardSource("lunar"), max_frames=120)
    finally:
        window.close()
    s = window.timer.summary()
    print(s)
    assert s["frames"] > 50
    assert s["cpu_median_ms"] < 20.0


def test_slow_renderer_skips_drawing_but_keeps_50_steps_per_second():
    import time

    def slow_render(world_name, state, params, **kwargs):
        time.sleep(0.03)  # longer than the 20 ms frame period
        return toy_render(world_name, state, params)

    script = {1: [key_event(pygame.KEYDOWN, "space")]}
    window = window_lib.Window("toy", render_fn=slow_render, event_script=script, pace=True)
    loop = play_loop.PlayLoop(toy_stepper(), 1)  # no key held: the toy times out at step 60
    try:
        window.run(loop, window_lib.KeyboardSource("lunar"), max_frames=400)
    finally:
        window.close()
    assert loop.outcomes[0].timeout and loop.outcomes[0].steps == 60
    drawn, skipped = len(window.timer.frames), window.timer.skipped_draws
    assert drawn + skipped == 60
    assert skipped >= 10  # without skipping every step would wait for a 30 ms draw
    assert skipped <= play_loop.MAX_SKIPPED_DRAWS * drawn


def test_calibration_through_the_window_writes_the_mapping(tmp_path):
    joy = rinput.ScriptedJoystick(n_axes=6)
    wanted = {"MAIN_ENGINE": (1, -1.0), "LATERAL": (0, 1.0)}  # up on the left stick, right

    def person(window):
        """Moves the stick the prompt on screen asks for, lets go when told."""
        text = " ".join(window.screen_text)
        joy.axes = [0.0] * 6
        for name, (axis, value) in wanted.items():
            if f"want for {name}" in text:
                joy.axes[axis] = value
        return []

    window = window_lib.Window(
        "lunar_lander", render_fn=toy_render, pace=False, event_source=person
    )
    try:
        mapping = window_lib.run_calibration(window, "lunar", joy, tmp_path / "pad.yaml")
    finally:
        window.close()
    assert [(b.name, b.axis, b.invert) for b in mapping.bindings] == [
        ("main_engine", 1, True),  # pushed to -1 for full thrust (+1): inverted
        ("lateral", 0, False),
    ]
    assert rinput.load_mapping("lunar", tmp_path / "pad.yaml") == mapping


def test_copilot_for_another_world_is_refused_before_compiling(tmp_path):
    from pathlib import Path

    release = Path(__file__).resolve().parents[2] / "shared" / "rsa_release"
    pt = release / "pretrained_lunar" / "ckpts" / "100007936.pt"
    if not pt.exists():
        pytest.skip(f"released copilot not found at {pt} (../shared is absent)")
    with pytest.raises(ValueError, match="drone"):
        play_loop.load_copilot_spec(str(pt), "drone_reacher")
    with pytest.raises(FileNotFoundError, match="no such file"):
        play_loop.load_copilot_spec(str(tmp_path / "absent.pt"), "lunar_lander")
    assert play_loop.load_copilot_spec("none", "lunar_lander") is None
    copilot = play_loop.load_copilot_spec(str(pt), "lunar_lander")
    assert copilot.params.full_obs and copilot.params.action_size == 2
