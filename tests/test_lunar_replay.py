"""Replays of the recorded Box2D episodes (../shared/box2d_traces) in the JAX world.

Reset from each episode's recorded terrain, pad and initial force must give Box2D's
bodies after reset; open-loop replay of the recorded actions and dispersions must follow
Box2D's bodies to float precision in free flight, flag the first leg contact on the same
step, and (slow test) end most episodes the way Box2D did.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import box2d_replay as replay  # noqa: E402

from rsajax.envs import lunar  # noqa: E402

if not replay.TRACES.exists():
    pytest.skip(f"Box2D traces not found at {replay.TRACES}", allow_module_level=True)


@pytest.fixture(scope="module")
def traces():
    return replay.load_traces()


def test_reset_matches_box2d_for_every_episode(traces):
    ep = replay.padded_episodes(traces)
    params = lunar.LunarParams()

    def reset(draw, pad):
        s = lunar.LUNAR_LANDER.reset_from_draws(
            jax.random.PRNGKey(0), draw[:12], pad, draw[12:14], jnp.zeros(3), params
        )
        return replay.body_table(s.pipeline_state, params), s.obs, s.pipeline_state.terrain

    bodies, obs, terrain = jax.jit(jax.vmap(reset))(
        jnp.asarray(ep["reset_draws"], jnp.float32), jnp.asarray(ep["pad_chunk"])
    )
    ref_bodies, ref_obs = replay.init_reference(ep)
    np.testing.assert_allclose(np.asarray(terrain), ep["terrain"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(bodies), ref_bodies, atol=2e-4)
    np.testing.assert_allclose(np.asarray(obs), ref_obs, atol=2e-5)
    # the legs were driven into their limits (spec: about 0.48 and -0.50 after reset)
    leg_angles = np.asarray(bodies)[:, 1:, 4] - np.asarray(bodies)[:, :1, 4]
    assert np.all((leg_angles[:, 0] > 0.4) & (leg_angles[:, 0] < 0.55))
    assert np.all((leg_angles[:, 1] < -0.4) & (leg_angles[:, 1] > -0.55))


def _replay(traces, episodes, n_steps=None, params=None):
    ep = replay.padded_episodes(traces, episodes)
    if n_steps is not None:
        for key in ("actions", "dispersions", "bodies", "contacts", "obs", "mask", "reward",
                    "done", "success", "crash", "game_over", "hull_awake"):  # fmt: skip
            ep[key] = ep[key][:, :n_steps]
        ep["length"] = np.minimum(ep["length"], n_steps)
    return ep, replay.replay(ep, params)


def test_free_flight_and_first_touchdown_follow_box2d(traces):
    # three expert episodes up to a few steps past touchdown
    ep, res = _replay(traces, [0, 6, 12], n_steps=185)
    rows = replay.summarise(ep, res)
    for row in rows:
        assert row["free_flight_steps"] > 100
        assert row["free_flight_err"] < 1e-3, row
        assert row["first_contact_ours"] == row["first_contact_box2d"], row


@pytest.mark.slow
def test_replay_all_episodes(traces):
    ep, res = _replay(traces, None)
    rows = replay.summarise(ep, res)
    touched = [r for r in rows if r["first_contact_box2d"] >= 0]
    same_touch = np.mean([r["first_contact_ours"] == r["first_contact_box2d"] for r in touched])
    ff_err = np.array([r["free_flight_err"] for r in rows if r["first_contact_box2d"] >= 0])
    outcome = np.mean([r["outcome_ours"] == r["outcome_box2d"] for r in rows])
    assert np.median(ff_err) < 1e-3
    assert same_touch >= 0.9
    assert outcome >= 0.75


# slow: about 3 min on 2 cores through the interpreted kernels (the XLA replay: 1.7 min)
@pytest.mark.slow
def test_gpu_kernel_replay_keeps_the_box2d_outcomes(traces):
    """Every recorded episode through the GPU kernels (Pallas's interpreter on a CPU):
    median free-flight error within 1e-3 of Box2D, the first touchdown on Box2D's step in
    0.95 of the episodes that touch down, and at least 19 of every 20 of Box2D's outcomes
    kept (on 2026-12-24 the kernels and the XLA path both kept 116 of the 120, and both
    touched down on Box2D's step in 0.968 of them)."""
    ep, res = _replay(traces, None, params=lunar.LunarParams(solver_kernel="interpret"))
    rows = replay.summarise(ep, res)
    touched = [r for r in rows if r["first_contact_box2d"] >= 0]
    same_touch = np.mean([r["first_contact_ours"] == r["first_contact_box2d"] for r in touched])
    ff_err = np.array([r["free_flight_err"] for r in touched])
    kept = sum(r["outcome_ours"] == r["outcome_box2d"] for r in rows)
    assert np.median(ff_err) < 1e-3
    assert same_touch >= 0.95
    assert kept >= 0.95 * len(rows), f"{kept} of {len(rows)} outcomes kept"
