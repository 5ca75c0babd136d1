"""The vectorised evaluator: masking, outcome counting, bad input and the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from flax import struct

from rsajax import evaluate as ev
from rsajax.evaluation import report, rollout, sources, stats

SHARED = Path(__file__).parents[2] / "shared"
RELEASE = SHARED / "rsa_release"

# --------------------------------------------------------------------------------------
# A scripted world with known outcomes: each episode lasts `length` steps (drawn at reset,
# 1..12) and ends with the outcome `code` (0 success, 1 crash, 2 timeout, 3 none). Its
# reward is 1 per step, and it keeps paying (and raising the crash flag) after the episode
# ended, so any leak past the done step shows up in the statistics.


@struct.dataclass
class _Countdown:
    remaining: jax.Array
    code: jax.Array


class _ScriptedParams(NamedTuple):
    max_length: int = 12


class _ScriptedWorld:
    name = "scripted"
    observation_size = 3
    action_size = 2

    def default_params(self):
        return _ScriptedParams()

    def _obs(self, s):
        return jnp.stack([s.remaining, s.code, jnp.float32(0.0)]).astype(jnp.float32)

    def reset(self, key, params):
        k1, k2, k3 = jax.random.split(key, 3)
        s = _Countdown(
            remaining=jax.random.randint(k1, (), 1, params.max_length + 1).astype(jnp.float32),
            code=jax.random.randint(k2, (), 0, 4).astype(jnp.float32),
        )
        zero = jnp.float32(0.0)
        info = dict(
            rng=k3,
            steps=jnp.int32(0),
            terminated=zero,
            truncated=zero,
            success=zero,
            crash=zero,
            timeout=zero,
        )
        return State(s, self._obs(s), zero, zero, {}, info)

    def step(self, state, action, params):
        s = state.pipeline_state.replace(remaining=state.pipeline_state.remaining - 1.0)
        ended = s.remaining <= 0.0
        overrun = s.remaining < 0.0  # past the end: the leak detector
        code = s.code
        flag = lambda c: jnp.where(ended & (code == c), 1.0, 0.0).astype(jnp.float32)  # noqa: E731
        info = dict(state.info)
        info.update(
            steps=state.info["steps"] + 1,
            terminated=jnp.where(ended, 1.0, 0.0).astype(jnp.float32),
            success=jnp.where(overrun, 0.0, flag(0)),
            crash=jnp.where(overrun, 1.0, flag(1)),
            timeout=flag(2),
        )
        done = jnp.where(ended, 1.0, 0.0).astype(jnp.float32)
        return state.replace(
            pipeline_state=s, obs=self._obs(s), reward=jnp.float32(1.0), done=done, info=info
        )


class _Pilot(NamedTuple):
    params: Any
    init: Any
    act: Any
    name: str


def _constant_pilot(action=(0.9, 0.0)):
    """A pilot that always outputs `action`; its state counts the steps it acted."""
    target = jnp.asarray(action, jnp.float32)

    def init(key, n_envs):
        return jnp.zeros((n_envs,), jnp.int32)

    def act(params, pilot_state, obs, key):
        n = obs.shape[0]
        return jnp.broadcast_to(params, (n, params.shape[0])), pilot_state + 1

    return _Pilot(params=target, init=init, act=act, name="constant")


def _constant_copilot(residual=(0.3, 0.4)):
    def act(params, obs, pilot_action, key, deterministic):
        return jnp.broadcast_to(params, pilot_action.shape)

    return rollout.Copilot(params=jnp.asarray(residual, jnp.float32), act=act, name="constant")


def _reference_outcomes(world, params, n, key):
    """The episodes' lengths and codes, read off the reset states as evaluate draws them."""
    reset_key, _, _ = jax.random.split(key, 3)
    states = jax.vmap(world.reset, in_axes=(0, None))(jax.random.split(reset_key, n), params)
    return np.asarray(states.pipeline_state.remaining), np.asarray(states.pipeline_state.code)


def test_masking_stops_statistics_at_the_done_step():
    world = _ScriptedWorld()
    params = world.default_params()
    key = jax.random.PRNGKey(3)
    n = 64
    result = rollout.evaluate(world, params, _constant_pilot(), _constant_copilot(), n, key, 20)
    length, code = _reference_outcomes(world, params, n, key)
    np.testing.assert_array_equal(result.length, length.astype(np.int32))
    np.testing.assert_allclose(result.goal_return, length)  # reward 1 per step, no leak
    np.testing.assert_array_equal(result.success, code == 0)
    np.testing.assert_array_equal(result.crash, code == 1)  # the post-end crash flag is masked
    np.testing.assert_array_equal(result.timeout, code == 2)
    assert not result.unfinished.any()
    np.testing.assert_allclose(result.residual_norm, 0.5, rtol=1e-6)
    # pilot 0.9 + 0.3 clips at 1: the applied change is (0.1, 0.4).
    np.testing.assert_allclose(result.applied_change_norm, np.hypot(0.1, 0.4), rtol=1e-5)
    # alive marks exactly the first `length` steps of each episode.
    np.testing.assert_array_equal(result.alive.sum(axis=1), result.length)
    assert result.alive[:, 0].all()
    # and the stats module turns them into the right rates.
    summary = stats.summarize(result)
    assert summary["success_rate"] == pytest.approx(np.mean(code == 0))
    assert summary["other_rate"] == pytest.approx(np.mean(code == 3))


def test_max_steps_cut_counts_as_unfinished_timeout():
    world = _ScriptedWorld()
    params = world.default_params()
    key = jax.random.PRNGKey(5)
    n = 64
    result = rollout.evaluate(world, params, _constant_pilot(), None, n, key, 5)
    length, code = _reference_outcomes(world, params, n, key)
    cut = length > 5
    assert cut.any() and (~cut).any()
    np.testing.assert_array_equal(result.unfinished, cut)
    np.testing.assert_array_equal(result.timeout, cut | ((code == 2) & ~cut))
    np.testing.assert_array_equal(result.success, (code == 0) & ~cut)
    np.testing.assert_array_equal(result.length, np.minimum(length, 5))
    np.testing.assert_array_equal(result.residual_norm, 0.0)


def test_record_freezes_after_the_end():
    world = _ScriptedWorld()
    params = world.default_params()
    result = rollout.evaluate(
        world,
        params,
        _constant_pilot(),
        None,
        8,
        jax.random.PRNGKey(0),
        15,
        record=lambda s: s.pipeline_state.remaining,
    )
    remaining = result.trajectory  # [n, T]
    assert remaining.shape == (8, 15)
    for i in range(8):
        length = result.length[i]
        np.testing.assert_allclose(remaining[i, :length], np.arange(length)[::-1])
        np.testing.assert_allclose(remaining[i, length:], 0.0)  # frozen at the done state


def test_nan_actions_are_refused_after_the_rollout():
    world = _ScriptedWorld()

    def act(params, obs, pilot_action, key, deterministic):
        return jnp.full(pilot_action.shape, jnp.nan)

    copilot = rollout.Copilot(params=(), act=act, name="nan-copilot")
    with pytest.raises(rollout.EvaluationError, match="non-finite.*nan-copilot"):
        rollout.evaluate(
            world, world.default_params(), _constant_pilot(), copilot, 4, jax.random.PRNGKey(0), 5
        )


def test_mismatched_copilot_is_refused_before_compiling():
    world = _ScriptedWorld()

    def act(params, obs, pilot_action, key, deterministic):
        return obs @ params  # [n, 3] @ [5, 2] cannot work

    copilot = rollout.Copilot(params=jnp.zeros((5, 2)), act=act, name="wrong", source="/x/model.pt")
    with pytest.raises(rollout.EvaluationError, match=r"copilot 'wrong' \(/x/model.pt\)"):
        rollout.evaluate(
            world, world.default_params(), _constant_pilot(), copilot, 4, jax.random.PRNGKey(0), 5
        )
    wrong_action = _constant_pilot(action=(0.1, 0.2, 0.3))
    with pytest.raises(rollout.EvaluationError, match="pilot .constant.: gives actions of shape"):
        rollout.evaluate(
            world, world.default_params(), wrong_action, None, 4, jax.random.PRNGKey(0), 5
        )


def test_bad_sizes_refused():
    world = _ScriptedWorld()
    with pytest.raises(rollout.EvaluationError, match="n_episodes"):
        rollout.evaluate(
            world, world.default_params(), _constant_pilot(), None, 0, jax.random.PRNGKey(0)
        )


# --------------------------------------------------------------------------------------
# The CLI: parsing and refusals (all before anything is compiled, so these are quick).


def _cli_error(argv, capsys) -> str:
    assert ev.main(argv) == 2
    return capsys.readouterr().err


def test_cli_defaults():
    args = ev.build_parser().parse_args([])
    assert args.env == "lunar_lander" and args.episodes == 1000 and args.copilot == "none"
    assert args.pilot == "laggy" and args.seed == 0 and args.max_steps == 1000


def test_cli_unknown_pilot_kind(capsys):
    err = _cli_error(["--pilot", "sleepy"], capsys)
    assert "unknown pilot kind 'sleepy'" in err and "expert" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--p-repeat", "1.5"], "--p-repeat must be in [0, 1]"),
        (["--pilot-model", "/nonexistent/expert.pt"], "/nonexistent/expert.pt does not exist"),
        (["--copilot", "/nonexistent/copilot.pt"], "/nonexistent/copilot.pt does not exist"),
        (["--matrix", "--copilot-run", "sleepy=/tmp"], "expected laggy|noisy|imitation=PATH"),
        (["--pilot-models-include", "bc0"], "apply to --pilot imitation"),
    ],
)
def test_cli_bad_flags(argv, message, capsys):
    assert message in _cli_error(argv, capsys)


def test_cli_missing_release_folder_names_it(tmp_path, capsys):
    err = _cli_error(["--release", str(tmp_path / "nothing"), "--episodes", "2"], capsys)
    assert str(tmp_path / "nothing") in err


def test_cli_malformed_model_file_names_it(tmp_path, capsys):
    bad = tmp_path / "expert.pt"
    bad.write_bytes(b"this is not a torch checkpoint")
    err = _cli_error(["--pilot", "noisy", "--pilot-model", str(bad)], capsys)
    assert str(bad) in err
    empty = tmp_path / "empty_folder"
    empty.mkdir()
    err = _cli_error(["--pilot", "laggy", "--pilot-model", str(empty)], capsys)
    assert str(empty) in err and "no .pt or .npz" in err


def _need_release():
    if not RELEASE.is_dir():
        pytest.skip(f"the paper's release is not at {RELEASE}")


def test_cli_copilot_of_another_world_is_refused(capsys):
    _need_release()
    drone_copilot = next((RELEASE / "pretrained_drone" / "ckpts").glob("*.pt"))
    err = _cli_error(["--env", "lunar_lander", "--copilot", str(drone_copilot)], capsys)
    assert str(drone_copilot) in err
    assert "input size 19" in err and "33" in err


def test_cli_bc_pilot_of_another_world_is_refused(capsys):
    _need_release()
    folder = RELEASE / "behavioral_cloning_agents_drone"
    err = _cli_error(
        ["--env", "lunar_lander", "--pilot", "imitation", "--pilot-model", str(folder)], capsys
    )
    assert str(folder) in err


def test_cli_holdout_names_unknown_people(capsys):
    _need_release()
    err = _cli_error(["--pilot", "imitation", "--pilot-models-exclude", "bc99"], capsys)
    assert "bc99" in err and "bc0" in err


def test_bc_model_files_include_exclude():
    _need_release()
    folder = RELEASE / "behavioral_cloning_agents_lunar"
    every = sources.bc_model_files(folder)
    assert list(every) == [f"bc{i}" for i in range(6)]
    assert list(sources.bc_model_files(folder, include=["bc1", "bc4"])) == ["bc1", "bc4"]
    kept = sources.bc_model_files(folder, exclude=["bc0", "bc1"])
    assert list(kept) == ["bc2", "bc3", "bc4", "bc5"]
    with pytest.raises(rollout.EvaluationError, match="leave no model"):
        sources.bc_model_files(folder, include=["bc1"], exclude=["bc1"])


def test_find_run_by_name(tmp_path):
    for name in ("lunar_laggy", "lunar_noisy_seed1", "drone_imitation"):
        (tmp_path / name).mkdir()
    assert ev._find_run(tmp_path, "laggy", "lunar_lander") == tmp_path / "lunar_laggy"
    assert ev._find_run(tmp_path, "noisy", "lunar_lander") == tmp_path / "lunar_noisy_seed1"
    assert ev._find_run(tmp_path, "imitation", "lunar_lander") == tmp_path / "drone_imitation"
    (tmp_path / "lunar_noisy_seed2").mkdir()
    with pytest.raises(rollout.EvaluationError, match="several runs match 'noisy'"):
        ev._find_run(tmp_path, "noisy", "lunar_lander")


def test_matrix_markdown_puts_paper_beside_ours():
    summary = stats.summarize(
        rollout.EvalResult(
            success=np.array([1, 0, 0, 1], bool),
            crash=np.array([0, 1, 1, 0], bool),
            timeout=np.zeros(4, bool),
            unfinished=np.zeros(4, bool),
            goal_return=np.array([100.0, -100.0, -50.0, 150.0]),
            length=np.full(4, 10),
            residual_norm=np.zeros(4),
            applied_change_norm=np.zeros(4),
        )
    )
    text = report.matrix_markdown("lunar_lander", {"none": {"laggy": summary}}, ["laggy"], 12.0)
    assert "| none | 0.500 [" in text and "| 0.389 |" in text  # ours, then the paper's
    assert "| 0.567 |" in text and "| 86 |" in text
    assert "took 12 s" in text


def test_paper_variant_is_scored_against_its_world_table():
    # drone_reacher_paper (the reference's Coriolis quirk) reproduces Table II, so its
    # matrix puts Table II beside it; worlds without a table stay without one.
    assert report.paper_world("drone_reacher_paper") == "drone_reacher"
    assert report.paper_world("drone_reacher") == "drone_reacher"
    assert report.paper_world("drone_stabilizer_paper") == "drone_stabilizer_paper"
    summary = stats.summarize(
        rollout.EvalResult(
            success=np.array([1, 0], bool),
            crash=np.array([0, 1], bool),
            timeout=np.zeros(2, bool),
            unfinished=np.zeros(2, bool),
            goal_return=np.array([1.0, -1.0]),
            length=np.full(2, 10),
            residual_norm=np.zeros(2),
            applied_change_norm=np.zeros(2),
        )
    )
    text = report.matrix_markdown(
        "drone_reacher_paper", {"none": {"noisy": summary}}, ["noisy"], 1.0
    )
    assert "| 0.772 |" in text and "| 0.212 |" in text  # Table II's none / noisy cell
    assert "compare rates only" in text


def test_unions_share_one_compile_and_pick_members():
    world = _ScriptedWorld()
    params = world.default_params()
    pilots = rollout.PilotUnion([_constant_pilot((0.9, 0.0)), _constant_pilot((-0.5, 0.5))])
    copilots = rollout.CopilotUnion([None, _constant_copilot((0.3, 0.4))])
    key = jax.random.PRNGKey(1)
    before = len(rollout._COMPILED)
    out = {}
    for i in range(2):
        for j in range(2):
            out[i, j] = rollout.evaluate(
                world, params, pilots.select(i), copilots.select(j), 8, key, 20
            )
    assert len(rollout._COMPILED) == before + 1
    np.testing.assert_allclose(out[0, 0].residual_norm, 0.0)
    np.testing.assert_allclose(out[0, 1].residual_norm, 0.5, rtol=1e-6)
    # pilot 1 = (-0.5, 0.5) + (0.3, 0.4) = (-0.2, 0.9): no clipping, change = the residual.
    np.testing.assert_allclose(out[1, 1].applied_change_norm, 0.5, rtol=1e-5)
    np.testing.assert_allclose(out[0, 1].applied_change_norm, np.hypot(0.1, 0.4), rtol=1e-5)
    np.testing.assert_array_equal(out[0, 0].length, out[1, 1].length)  # same key, same episodes


# --------------------------------------------------------------------------------------
# End to end on Lunar Lander (slow: the lunar solver compiles for minutes on a small CPU).


@pytest.mark.slow
def test_matrix_end_to_end_on_lunar(tmp_path, capsys):
    """A two-column matrix: the do-nothing pilot free-falls into the ground (crash, within
    ~2 s of flight) and the laggy expert; rows: no copilot and the released copilot."""
    _need_release()
    out = tmp_path / "eval"
    argv = ["--env", "lunar_lander", "--matrix", "--pilots", "zero,laggy", "--episodes", "24"]
    argv += ["--max-steps", "300", "--out", str(out), "--compile-cache", ""]
    assert ev.main(argv) == 0
    printed = capsys.readouterr().out
    assert "matrix took" in printed and "| 0.389 |" in printed  # paper value beside ours
    payload = json.loads((out / "lunar_lander_matrix.json").read_text())
    cells = payload["cells"]
    assert set(cells) == {"none", "imitation (released)"}
    zero = cells["none"]["zero"]
    assert zero["episodes"] == 24
    assert zero["crash_rate"] >= 0.9 and zero["success_rate"] <= 0.1
    assert zero["mean_length"] < 150 and zero["mean_residual_norm"] == 0.0
    assert cells["imitation (released)"]["laggy"]["mean_residual_norm"] > 0.0
    # the CSV has one line per cell, with the paper's numbers where the paper has them
    lines = (out / "lunar_lander_matrix.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 4
    laggy_none = next(line for line in lines if line.startswith("none,laggy,"))
    assert ",0.389,0.567,86," in laggy_none
    assert (out / "lunar_lander_matrix.md").read_text().startswith("**lunar_lander")


# --------------------------------------------------------------------------------------
# Figures from synthetic results (matplotlib only, no world compiled).


class _Obs(NamedTuple):
    obs: np.ndarray


def _synthetic_lunar_result(n=3, steps=6):
    """Episodes whose observation x, y are known: x_obs = 0.1 * t, y_obs = 1 - 0.1 * t."""
    first = np.zeros((n, 31), np.float32)
    first[:, 1] = 1.0
    first[:, 8] = 0.2  # pad centre at x = 0.2 * 10 + 10 = 12 m
    first[:, 9:31:2] = np.linspace(-1, 1, 11)  # terrain x over the screen
    t = np.arange(1, steps + 1, dtype=np.float32)
    trajectory = np.stack([0.1 * t, 1.0 - 0.1 * t], axis=-1)[None].repeat(n, axis=0)
    alive = np.ones((n, steps), bool)
    alive[0, 3:] = False  # episode 0 ended after 3 steps
    return rollout.EvalResult(
        success=np.array([True, False, False]),
        crash=np.array([False, True, False]),
        timeout=np.array([False, False, True]),
        unfinished=np.zeros(n, bool),
        goal_return=np.zeros(n),
        length=alive.sum(axis=1),
        residual_norm=np.zeros(n),
        applied_change_norm=np.zeros(n),
        initial_state=_Obs(first),
        trajectory=trajectory,
        alive=alive,
    )


def test_lunar_tracks_map_observations_to_metres():
    from rsajax.evaluation import plots

    tracks = plots.lunar_tracks(_synthetic_lunar_result())
    # world x = obs0 * W/2 + W/2; world y = obs1 * H/2 + H/4 + 18/30
    h = 400 / 30
    np.testing.assert_allclose(tracks.paths[1, 0], [10.0, 1.0 * h / 2 + h / 4 + 0.6], rtol=1e-6)
    np.testing.assert_allclose(tracks.paths[1, 2], [12.0, 0.8 * h / 2 + h / 4 + 0.6], rtol=1e-6)
    assert np.isnan(tracks.paths[0, 4:]).all() and not np.isnan(tracks.paths[0, :4]).any()
    np.testing.assert_allclose(tracks.pad_x, 12.0)
    np.testing.assert_allclose(tracks.pad_x1, 10.0)
    assert list(tracks.outcome) == ["success", "crash", "timeout"]
    np.testing.assert_allclose(tracks.terrain[0, :, 0], np.linspace(0, 20, 11), atol=1e-6)


def test_figures_are_written(tmp_path):
    from rsajax.evaluation import plots

    tracks = plots.lunar_tracks(_synthetic_lunar_result())
    reacher = plots.lunar_tracks(_synthetic_lunar_result(), target=np.full((3, 2), 5.0))
    path = plots.trajectory_figure(
        [("lander", tracks), ("reacher", reacher)], tmp_path / "f1.png", marker_every=2
    )
    assert path.stat().st_size > 10_000
    summary = stats.summarize(_synthetic_lunar_result())
    bars = plots.outcome_bars(
        {"none": {"laggy": summary}, "imitation (released)": {"laggy": summary}},
        tmp_path / "f5.png",
        paper={"success": {"none": {"laggy": 0.389}}, "crash": {}},
    )
    assert bars.stat().st_size > 10_000
