"""rsajax.human.input: keyboard ramps, gamepad mapping and its YAML file, calibration."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from rsajax.human import input as rinput


def _ramp_reference(held_sequence, rise, release, dt, n):
    """Plain scalar re-implementation of the documented slew-rate rule."""
    a = np.zeros(n)
    out = []
    for targets in held_sequence:
        for i, t in enumerate(targets):
            rate = release if (t == 0 or a[i] * t < 0) else rise
            step = max(-rate * dt, min(rate * dt, t - a[i]))
            a[i] = min(1.0, max(-1.0, a[i] + step))
        out.append(a.copy())
    return np.array(out)


def test_keyboard_ramp_rise_and_release_times():
    ramp = rinput.KeyboardRamp("lunar")
    dt = 1.0 / 50
    ups = [ramp.update({"up"}, dt)[0] for _ in range(12)]
    # rise 5/s: +0.1 per 20 ms step, reaching exactly 1.0 at step 10 and staying there
    np.testing.assert_allclose(ups[:10], 0.1 * np.arange(1, 11), atol=1e-6)
    assert ups[10] == 1.0 and ups[11] == 1.0
    downs = [ramp.update(set(), dt)[0] for _ in range(6)]
    # release 10/s: 1 -> 0 in 5 steps, then exactly 0 (the main engine is off at a[0] <= 0)
    np.testing.assert_allclose(downs[:5], [0.8, 0.6, 0.4, 0.2, 0.0], atol=1e-6)
    assert downs[5] == 0.0


def test_keyboard_ramp_matches_reference_on_random_key_sequences():
    rng = np.random.default_rng(0)
    names = [("left", "right"), ("w", "s"), ("up", "down"), ("a", "d")]
    ramp = rinput.KeyboardRamp("drone", rise_rate=3.0, release_rate=7.0)
    held_seq, targets_seq = [], []
    for _ in range(300):
        held = {k for pair in names for k in pair if rng.random() < 0.3}
        held_seq.append(held)
        targets_seq.append(ramp.targets(held))
    got = np.array([ramp.update(h, 0.02) for h in held_seq])
    want = _ramp_reference(targets_seq, 3.0, 7.0, 0.02, 4)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.all(np.abs(got) <= 1.0)


def test_keyboard_layout_signs():
    lunar = rinput.KeyboardRamp("lunar")
    np.testing.assert_array_equal(lunar.targets({"up", "left"}), [1.0, -1.0])
    np.testing.assert_array_equal(lunar.targets({"up", "down"}), [0.0, 0.0])  # cancel
    drone = rinput.KeyboardRamp("drone")
    # W climbs (thrust -1), Right rolls right (+1), Up pitches nose down (-1), D yaws right
    np.testing.assert_array_equal(drone.targets({"w", "right", "up", "d"}), [-1, 1, -1, 1])


def test_dead_zone_is_rescaled_and_continuous():
    dz = 0.2
    v = np.linspace(-1, 1, 401)
    out = rinput.apply_dead_zone(v, dz)
    assert np.all(out[np.abs(v) < dz] == 0.0)
    np.testing.assert_allclose(
        rinput.apply_dead_zone([1.0, -1.0, 0.6], dz), [1, -1, 0.5], atol=1e-6
    )
    # no jump at the edge: the slope is 1 / (1 - dz) everywhere outside the dead zone
    assert np.max(np.abs(np.diff(out))) <= (v[1] - v[0]) / (1 - dz) + 1e-6


def test_gamepad_action_reads_mapped_axes_with_invert():
    mapping = rinput.default_mapping("lunar")  # main = -axis 4, lateral = axis 3
    joy = rinput.ScriptedJoystick(n_axes=6)
    joy.axes[4] = -1.0  # right stick fully up
    joy.axes[3] = 0.55
    joy.axes[0] = 0.9  # unmapped axis
    got = rinput.gamepad_action(mapping, joy)
    np.testing.assert_allclose(got, [1.0, (0.55 - 0.1) / 0.9], atol=1e-6)
    joy.axes[3] = float("nan")
    assert rinput.gamepad_action(mapping, joy)[1] == 0.0


def test_gamepad_with_too_few_axes_is_a_clear_error():
    with pytest.raises(ValueError, match="only 2 axes"):
        rinput.gamepad_action(rinput.default_mapping("lunar"), rinput.ScriptedJoystick(2))


def test_default_yaml_equals_built_in_defaults():
    for family in ("lunar", "drone"):
        assert rinput.load_mapping(family) == rinput.default_mapping(family)
    doc = yaml.safe_load(rinput.DEFAULT_CONFIG_PATH.read_text())
    assert set(doc) == {"lunar", "drone"}


def test_mapping_file_round_trip_and_errors(tmp_path):
    path = tmp_path / "pad.yaml"
    m = rinput.GamepadMapping(
        "drone",
        tuple(
            rinput.AxisBinding(n, a, inv)
            for n, a, inv in (
                ("thrust", 2, True),
                ("roll", 0, False),
                ("pitch", 5, True),
                ("yaw", 1, False),
            )
        ),
        dead_zone=0.05,
        start_button=3,
    )
    rinput.save_mapping(m, path)
    rinput.save_mapping(rinput.default_mapping("lunar"), path)  # a second family, same file
    assert rinput.load_mapping("drone", path) == m
    assert rinput.load_mapping("lunar", path) == rinput.default_mapping("lunar")
    bad = tmp_path / "bad.yaml"
    bad.write_text("lunar:\n  axes:\n    main_engine: {axis: 4}\n")
    with pytest.raises(ValueError, match="missing 'lateral'"):
        rinput.load_mapping("lunar", bad)
    bad.write_text(
        "lunar:\n  dead_zone: 1.5\n  axes:\n    main_engine: {axis: 4}\n    lateral: {axis: 3}\n"
    )
    with pytest.raises(ValueError, match="dead_zone"):
        rinput.load_mapping("lunar", bad)
    bad.write_text("lunar:\n  axes:\n    main_engine: {axis: -1}\n    lateral: {axis: 3}\n")
    with pytest.raises(ValueError, match="main_engine.axis"):
        rinput.load_mapping("lunar", bad)
    with pytest.raises(FileNotFoundError):
        rinput.load_mapping("lunar", tmp_path / "absent.yaml")


def _feed(cal, joy, frames):
    for _ in range(frames):
        cal.update([joy.get_axis(i) for i in range(joy.get_numaxes())], 0.02)


def test_calibration_finds_moved_axes_and_signs(tmp_path):
    # a pad whose triggers rest at -1 (axes 2 and 5), as SDL reports Xbox triggers
    joy = rinput.ScriptedJoystick(rest=[0.0, 0.0, -1.0, 0.0, 0.0, -1.0])
    cal = rinput.Calibrator("drone")
    wanted = [  # (axis moved, value held) for thrust (climb = -1), roll, pitch, yaw
        (2, 1.0),  # trigger pressed: +2 from rest, climb wants -1 -> inverted
        (3, 0.9),  # roll right: +, wanted +1 -> not inverted
        (1, 0.8),  # pitch "nose down" pushed as +0.8, wanted -1 -> inverted
        (0, -0.95),  # yaw right pushed as -0.95, wanted +1 -> inverted
    ]
    for axis, value in wanted:
        _feed(cal, joy, 20)  # at rest: the prompt moves on to "move"
        assert "Move the axis" in cal.prompt
        # a small wobble on another axis must not be picked
        joy.axes[4] = 0.3
        joy.axes[axis] = value
        _feed(cal, joy, 20)
        joy.axes[axis] = [0.0, 0.0, -1.0, 0.0, 0.0, -1.0][axis]
        joy.axes[4] = 0.0
        _feed(cal, joy, 2)
    assert cal.done
    m = cal.mapping()
    assert [(b.name, b.axis, b.invert) for b in m.bindings] == [
        ("thrust", 2, True),
        ("roll", 3, False),
        ("pitch", 1, True),
        ("yaw", 0, True),
    ]
    rinput.save_mapping(m, tmp_path / "pad.yaml")
    # the saved mapping turns those same movements into the intended signs
    loaded = rinput.load_mapping("drone", tmp_path / "pad.yaml")
    joy.axes = [0.8, 0.8, 1.0, 0.9, 0.0, -1.0]
    a = rinput.gamepad_action(loaded, joy)
    assert a[0] < 0 and a[1] > 0 and a[2] < 0 and a[3] < 0  # yaw axis +0.8 -> turn left


def test_calibration_ignores_brief_twitches():
    joy = rinput.ScriptedJoystick(n_axes=4)
    cal = rinput.Calibrator("lunar", hold_s=0.3)
    _feed(cal, joy, 20)
    joy.axes[1] = -1.0
    _feed(cal, joy, 5)  # 0.1 s < hold_s
    joy.axes[1] = 0.0
    _feed(cal, joy, 5)
    assert cal.bindings == []
