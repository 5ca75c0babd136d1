"""Exporting a trained copilot (rsajax.export, and driver.run's RUN/copilot.npz)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_affine import TINY_AFFINE

from rsajax import config as config_lib
from rsajax import export
from rsajax.evaluation import rollout, sources
from rsajax.io.model_files import load_model
from rsajax.models import copilot as cp
from rsajax.training import driver, run_folder
from rsajax.training import export as export_lib

PRESET = str(Path(__file__).resolve().parents[1] / "configs" / "affine_test.yaml")


def tiny(*extra):
    return config_lib.load(PRESET, list(TINY_AFFINE) + ["log.progress=false", *extra])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("export") / "run"
    state, code = driver.run(tiny("total_steps=128"), run_dir)
    assert code == 0
    return run_dir, state


def test_finished_run_writes_its_copilot(finished):
    run_dir, state = finished
    header, trees = load_model(run_dir / run_folder.COPILOT_FILE, "copilot")
    assert header["env_steps"] == int(state.env_steps)
    assert header["update"] == int(state.update)
    assert header["config"]["env"]["name"] == "affine"
    assert header["lambda"] == pytest.approx(float(jax.nn.softplus(state.lambda_param)))
    # the trainer's gated full layout, goal gate closed: the file has no goal inputs
    assert header["full_obs"] is False
    kernel = np.asarray(state.copilot.policy["params"]["fc1"]["kernel"])
    keep = [i for i in range(kernel.shape[0]) if i != 6]  # affine GOAL_OBS_INDICES = (6,)
    assert trees["policy"]["params"]["fc1"]["kernel"].shape[0] == kernel.shape[0] - 1
    np.testing.assert_array_equal(trees["policy"]["params"]["fc1"]["kernel"], kernel[keep])
    np.testing.assert_array_equal(
        trees["value"]["params"]["vf_fc1"]["kernel"],
        np.asarray(state.copilot.value["params"]["vf_fc1"]["kernel"])[keep],
    )
    want_tree = cp.to_model_layout(jax.device_get(state.copilot)).policy
    for got, want in zip(jax.tree.leaves(trees["policy"]), jax.tree.leaves(want_tree), strict=True):
        np.testing.assert_array_equal(got, np.asarray(want))


def test_exported_copilot_acts_as_the_trained_one(finished, tmp_path):
    """Exported from the checkpoint (as for a run copied back from a GPU machine) and
    loaded the way evaluate loads a run folder: same residual mean as the train state's
    own copilot on the same inputs (the file's goal-free layout against the state's gated
    full one, equal up to the order of the first layer's float32 sums)."""
    run_dir, state = finished
    out = export_lib.export_run(run_dir, tmp_path / "c.npz")
    loaded = sources.load_copilot_source(out, "affine")
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, state.env_state.obs.shape[-1]))
    pilot_action = jax.random.uniform(jax.random.PRNGKey(2), (5, 2), minval=-1, maxval=1)
    assert loaded.params.full_obs is False
    want = cp.policy_dist(state.copilot, obs, pilot_action)
    got = cp.policy_dist(loaded.params, obs, pilot_action)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    # the value net trained in the warm-up (the policy's head is still zero): the same
    # function in both layouts, and the goal entry is an input of neither
    moved = obs.at[:, 6].add(5.0)
    want_v = np.asarray(cp.value(state.copilot, obs, pilot_action))
    assert np.std(want_v) > 1e-3  # a value that depends on the inputs
    for o in (obs, moved):
        np.testing.assert_allclose(
            np.asarray(cp.value(loaded.params, o, pilot_action)), want_v, rtol=1e-5, atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(cp.value(state.copilot, o, pilot_action)), want_v, rtol=1e-5, atol=1e-5
        )


def test_export_refuses_to_overwrite_and_names_missing_runs(finished, tmp_path, capsys):
    run_dir, _ = finished
    assert export.main([str(run_dir), "--out", str(run_dir / run_folder.COPILOT_FILE)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert export.main([str(tmp_path / "nope")]) == 2
    assert "no such run folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert export.main([str(tmp_path / "empty")]) == 2
    assert "holds no complete checkpoint" in capsys.readouterr().err


def test_a_run_folder_means_its_final_copilot_not_the_best_one(finished, tmp_path):
    """copilot_best.npz sorts after copilot.npz; the folder still loads the final one."""
    import shutil

    run_dir, _ = finished
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    header, trees = load_model(run / run_folder.COPILOT_FILE, "copilot")
    zeroed = jax.tree.map(np.zeros_like, trees["policy"])
    from rsajax.io.model_files import save_model

    save_model(
        run / run_folder.BEST_COPILOT_FILE, header, {"policy": zeroed, "value": trees["value"]}
    )
    loaded = sources.load_copilot_source(run, "affine")
    assert Path(loaded.source).name == run_folder.COPILOT_FILE
    (run / run_folder.COPILOT_FILE).unlink()
    with pytest.raises(rollout.EvaluationError, match="copilot_best.npz"):
        sources.load_copilot_source(run, "affine")
    best = sources.load_copilot_source(run / run_folder.BEST_COPILOT_FILE, "affine")  # by path
    assert Path(best.source).name == run_folder.BEST_COPILOT_FILE
