"""rsajax.pilots.factory: training and evaluation build their pilots in one place, and a
config can name every pilot the evaluator can load (an expert file included)."""

from pathlib import Path

import jax
import numpy as np
import pytest

from rsajax import config as C
from rsajax.evaluation import rollout, sources
from rsajax.pilots import factory as pilot_factory

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT.parent / "shared" / "rsa_release"
PROJECT_LUNAR = ROOT / "models" / "experts" / "lunar_lander.npz"
needs_release = pytest.mark.skipif(not RELEASE.is_dir(), reason="the paper's release is absent")


def _actions(pilot, obs_size, steps=4, n=3):
    """The first actions of a pilot on fixed observations and keys: [steps, n, act]."""
    obs = jax.random.normal(jax.random.PRNGKey(7), (steps, n, obs_size))
    state = pilot.init(jax.random.PRNGKey(1), n)
    out = []
    for t in range(steps):
        action, state = pilot.act(pilot.params, state, obs[t], jax.random.PRNGKey(10 + t))
        out.append(np.asarray(action))
    return np.stack(out)


def _config_pilot(*overrides):
    config = C.load(None, list(overrides))
    return pilot_factory.pilot_from_config(config)


def test_an_expert_file_in_the_config_flies_as_the_evaluator_loads_it():
    pilot = _config_pilot(
        "env.name=lunar_lander", "pilot.kind=laggy", "pilot.source=file",
        f"pilot.model={PROJECT_LUNAR}",
    )  # fmt: skip
    loaded = sources.load_pilot("laggy", "lunar_lander", PROJECT_LUNAR)
    assert pilot.source == loaded.source == str(PROJECT_LUNAR)
    np.testing.assert_array_equal(_actions(pilot, 31), _actions(loaded, 31))
    # the project source names the same file
    project = _config_pilot("env.name=lunar_lander", "pilot.kind=laggy", "pilot.source=project")
    np.testing.assert_array_equal(_actions(project, 31), _actions(pilot, 31))


@needs_release
def test_release_and_file_sources_agree_with_the_evaluator():
    ckpt = sorted((RELEASE / "lunar_lander_agent" / "ckpts").glob("*.pt"))[-1]
    released = _config_pilot("env.name=lunar_lander", f"pilot.release_dir={RELEASE}")
    from_file = _config_pilot("env.name=lunar_lander", "pilot.source=file", f"pilot.model={ckpt}")
    loaded = sources.load_pilot("noisy", "lunar_lander", release_dir=RELEASE)
    for other in (from_file, loaded):
        np.testing.assert_array_equal(_actions(released, 31), _actions(other, 31))
    folder = RELEASE / "behavioral_cloning_agents_lunar"
    bc = _config_pilot(
        "env.name=lunar_lander", "pilot.kind=imitation", "pilot.source=file",
        f"pilot.model={folder}", "pilot.bc_models=[bc1, bc3]",
    )  # fmt: skip
    loaded = sources.load_pilot("imitation", "lunar_lander", folder, include=["bc1", "bc3"])
    assert loaded.name == "imitation[bc1,bc3]"
    np.testing.assert_array_equal(_actions(bc, 31), _actions(loaded, 31))


def test_model_belongs_to_the_file_source():
    with pytest.raises(C.ConfigError, match=r"^pilot\.model"):
        C.load(None, ["pilot.source=file"])
    with pytest.raises(C.ConfigError, match=r"^pilot\.model"):
        C.load(None, ["pilot.source=project", f"pilot.model={PROJECT_LUNAR}"])
    assert C.PILOT_SOURCES == pilot_factory.SOURCES
    assert C.PILOT_KINDS == pilot_factory.KINDS == sources.PILOT_KINDS


def test_errors_name_the_config_key_or_the_file(tmp_path):
    missing = tmp_path / "nothing.npz"
    with pytest.raises(C.ConfigError, match=rf"^pilot\.model: {missing} does not exist"):
        _config_pilot("env.name=lunar_lander", "pilot.source=file", f"pilot.model={missing}")
    with pytest.raises(C.ConfigError, match=r"^pilot\.release_dir: .*not found"):
        _config_pilot("env.name=lunar_lander", f"pilot.release_dir={tmp_path / 'absent'}")
    with pytest.raises(C.ConfigError, match=r"^pilot\.source: no scripted drone pilot"):
        _config_pilot("env.name=drone_reacher", "env.fuel_term=false", "pilot.source=scripted")
    with pytest.raises(rollout.EvaluationError, match=str(missing)):
        sources.load_pilot("expert", "lunar_lander", missing)


def test_the_affine_world_has_its_scripted_expert_in_both():
    from rsajax.envs import make

    _, params = make("affine")
    built = _config_pilot("env.name=affine", "env.fuel_term=false", "pilot.kind=expert")
    np.testing.assert_array_equal(
        _actions(built, 7), _actions(pilot_factory.affine_expert(params), 7)
    )
    zero = sources.load_pilot("zero", "affine")
    assert zero.name == "zero" and not _actions(zero, 7).any()
