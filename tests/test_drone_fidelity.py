"""The fidelity benchmark's episode runner, and (slow) the paper's Table II rates."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import drone
from rsajax.envs.drone_reference import reference_world

ROOT = Path(__file__).resolve().parents[1]
RELEASE = Path(__file__).resolve().parents[2] / "shared" / "rsa_release"


def _bench():
    spec = importlib.util.spec_from_file_location(
        "drone_fidelity", ROOT / "benchmarks" / "drone_fidelity.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _ConstantPilot(NamedTuple):
    """A stateless pilot with a fixed action, for checking the episode runner."""

    params: jax.Array
    name: str = "constant"

    def init(self, key, n_envs):
        return jnp.zeros((n_envs,))

    def act(self, params, state, obs, key):
        return jnp.broadcast_to(params, (obs.shape[0], 4)), state


@pytest.mark.parametrize(
    "thrust_action, outcome_key",
    [(0.6, "crash"), (0.0, "timeout")],  # sinks to the ground in ~29 steps / hovers
)
def test_episode_runner_masks_finished_episodes(thrust_action, outcome_key):
    """Against a plain Python loop over world.step: one episode per env, outcome flags
    of the ending step, return = sum of rewards up to and including it."""
    bench = _bench()
    world = reference_world(goal_in_reward=True)
    params = world.default_params().replace(time_limit=40)
    action = jnp.array([thrust_action, 0.0, 0.0, 0.0])
    n = 6
    result = bench.make_episodes(world, params, _ConstantPilot(action), None, n)(
        jax.random.PRNGKey(0)
    )
    outcome = np.stack([result[k] for k in ("success", "crash", "timeout")], -1)
    np.testing.assert_array_equal(outcome.sum(-1), np.ones(n))
    np.testing.assert_array_equal(result[outcome_key], np.ones(n))
    # the same episodes, one by one (same reset keys as the runner draws)
    key_reset = jax.random.split(jax.random.PRNGKey(0), 3)[0]
    step = jax.jit(world.step)
    for i, key in enumerate(jax.random.split(key_reset, n)):
        state, total, length = world.reset(key, params), 0.0, 0
        while True:
            state = step(state, action, params)
            total, length = total + float(state.reward), length + 1
            if float(state.done):
                break
        assert int(result["length"][i]) == length
        assert float(result["ret"][i]) == pytest.approx(total, rel=1e-5, abs=1e-3)
        assert float(result["crash"][i]) == float(state.info["crash"])


def _rates(sim, row, episodes=1000, seed=0):
    bench = _bench()
    pilots, copilot = bench.load_models(RELEASE)
    world, params = bench.simulators()[sim]
    copilot_params = copilot if row[0] == "imitation" else None
    fn = bench.make_episodes(world, params, pilots[row[1]], copilot_params, episodes)
    return bench.summarise(jax.device_get(fn(jax.random.PRNGKey(seed))))


_needs_release = pytest.mark.skipif(
    not RELEASE.is_dir(), reason=f"released models not found at {RELEASE}"
)

_PAPER = {
    ("none", "laggy"): (0.676, 0.234),
    ("none", "noisy"): (0.772, 0.212),
    ("none", "imitation"): (0.018, 0.900),
    ("imitation", "imitation"): (0.003, 0.001),
}


@pytest.mark.slow
@_needs_release
@pytest.mark.parametrize(
    "row",
    [("none", "laggy"), ("none", "noisy"), ("none", "imitation"), ("imitation", "imitation")],
)
def test_table2_rates_with_the_reference_coriolis_quirk(row):
    """MJX with coriolis_quirk = 1 (the paper's simulator's dynamics): success and crash
    within 0.05 of Table II on 1000 episodes. The laggy row is the closest call (seed 0:
    0.715 / 0.188 against 0.676 / 0.234, docs/drone.md); it used to be a non-strict xfail,
    which passed whatever it measured."""
    got = _rates("mjx_quirk", row)
    success, crash = _PAPER[row]
    assert abs(got["success"] - success) <= 0.05
    assert abs(got["crash"] - crash) <= 0.05


@pytest.mark.slow
@_needs_release
@pytest.mark.parametrize("row", [("none", "laggy"), ("none", "noisy")])
def test_mjx_quirk_agrees_with_reference_integrator(row):
    """Two implementations of the same dynamics (MJX + quirk force, explicit Euler with
    the quirk): outcome rates agree within 4 combined standard errors."""
    a, b = _rates("mjx_quirk", row, seed=1), _rates("ref_quirk", row, seed=2)
    for k in ("success", "crash"):
        se = math.hypot(a[f"{k}_se"], b[f"{k}_se"])
        assert abs(a[k] - b[k]) <= 4 * se


def test_simulator_table_covers_the_physics_variants():
    sims = _bench().simulators()
    assert float(sims["mjx"][1].coriolis_quirk) == 0.0
    assert float(sims["mjx_quirk"][1].coriolis_quirk) == 1.0
    assert sims["mjx"][0] is drone.DRONE_REACHER
