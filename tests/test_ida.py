"""IDA (rsajax.models.ida): the candidate goals against the world's pads, the intervention
rule on hand-computed cases, the whole copilot with a hand-built critic, its model file, and
the released expert's critics."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import lunar
from rsajax.evaluation.rollout import EvaluationError
from rsajax.evaluation.sources import load_copilot_source
from rsajax.io.release import load_lunar_expert_q
from rsajax.models import diffusion as D
from rsajax.models import ida

RELEASE_EXPERT = (
    Path(__file__).resolve().parents[1].parent
    / "shared/rsa_release/lunar_lander_agent/ckpts/001000000.pt"
)


def test_nine_candidate_goals_are_the_worlds_pads():
    # pads sit on chunks 1..9 of 11 over the world's width; obs 8 = (x - W/2) / (W/2)
    width = lunar.LunarParams().world_width
    chunk_x = width / (lunar.CHUNKS - 1) * np.arange(lunar.CHUNKS)
    pads = (chunk_x[1:10] - width / 2) / (width / 2)
    np.testing.assert_allclose(ida.candidate_goals(9), pads, atol=1e-6)
    np.testing.assert_allclose(ida.PAD_GOALS, pads, atol=1e-6)
    assert ida.candidate_goals(1).tolist() == [0.0]
    assert len(ida.candidate_goals(33)) == 33
    with pytest.raises(ValueError, match="at least one"):
        ida.candidate_goals(0)


def test_intervention_score_and_rule_by_hand():
    q_c = jnp.asarray([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [3.0, 1.0, 2.0], [1.0, 1.0, 5.0]])
    q_p = jnp.asarray([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0], [1.0, 2.0, 1.0], [1.0, 0.0, 4.0]])
    score = ida.intervention_score(q_c, q_p)
    # signs: (+,+,+), (-,-,-), (+,-,+), (0,+,+)
    np.testing.assert_allclose(np.asarray(score), [1.0, -1.0, 1.0 / 3.0, 2.0 / 3.0], atol=1e-7)
    assert np.asarray(ida.intervene(score, 0.99)).tolist() == [True, False, False, False]
    assert np.asarray(ida.intervene(score, 0.5)).tolist() == [True, False, False, True]


def _distance_critic():
    """QNet params with Q(s | g, a) = -|a_0 - g| exactly (g the raw obs-8 goal)."""
    mean, std = float(lunar.OBS_MEAN[8]), float(max(lunar.OBS_STD[8], 0.01))
    fc1 = np.zeros((11, 256), np.float32)
    b1 = np.zeros((256,), np.float32)
    # unit 0 = a_0 - g, unit 1 = g - a_0; the input holds (g - mean) / std at index 8
    fc1[9, 0], fc1[8, 0], b1[0] = 1.0, -std, -mean
    fc1[9, 1], fc1[8, 1], b1[1] = -1.0, std, mean
    fc2 = np.zeros((256, 256), np.float32)
    fc2[0, 0] = fc2[1, 1] = 1.0
    out = np.zeros((256, 1), np.float32)
    out[0, 0] = out[1, 0] = -1.0

    def dense(k, b):
        return {"kernel": jnp.asarray(k), "bias": jnp.asarray(b)}

    return {
        "params": {
            "fc1": dense(fc1, b1),
            "fc2": dense(fc2, np.zeros(256, np.float32)),
            "qvalue": dense(out, np.zeros(1, np.float32)),
        }
    }


def _model(gamma=1.0, n_goals=9):
    diffusion = D.init_diffusion(
        jax.random.PRNGKey(0), "lunar", 2, D.sigmoid_schedule(), gamma=gamma
    )
    critic = _distance_critic()
    return ida.IDACopilot(diffusion, critic, critic, jnp.asarray(ida.candidate_goals(n_goals)))


def test_the_hand_built_critic_is_minus_the_distance_to_each_goal():
    model = _model()
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (2, 1)))
    action = jnp.asarray([[0.5, 0.0], [-1.0, 0.3]])
    q = np.asarray(ida.expert_q(model, obs, action))
    expected = -np.abs(np.asarray(action)[:, :1] - ida.candidate_goals(9)[None, :])
    np.testing.assert_allclose(q, expected, atol=1e-5)


def test_ida_replaces_the_pilot_only_where_every_goal_prefers_the_copilot():
    model = _model(gamma=1.0)
    n = 512
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (n, 1)))
    # pilots on the span's edges: a copilot action just inside is better for every goal
    edge = jnp.where(jnp.arange(n) < n // 2, 1.0, -1.0)
    pilot = jnp.stack([edge, jnp.zeros(n)], axis=1)
    key = jax.random.PRNGKey(3)
    residual = np.asarray(ida.ida_act(model, obs, pilot, key))
    proposed = np.asarray(D.assist(model.diffusion, obs, pilot, key))
    goals = ida.candidate_goals(9)
    a_p, a_c = np.asarray(pilot)[:, 0], proposed[:, 0]
    # with Q = -|a_0 - g|, every goal prefers a_c iff |a_c - g| < |a_p - g| for all g
    gaps = np.abs(a_p[:, None] - goals) - np.abs(a_c[:, None] - goals)
    clear = np.all(np.abs(gaps) > 1e-4, axis=1)  # ties are decided by float rounding
    prefers = np.all(gaps > 0, axis=1) & clear
    assert 0 < prefers.sum() < clear.sum()  # both cases occur
    np.testing.assert_allclose(
        residual[prefers], (proposed - np.asarray(pilot))[prefers], atol=1e-6
    )
    assert np.all(residual[clear & ~prefers] == 0.0)


def test_ida_with_one_goal_follows_that_goal():
    model = _model(gamma=0.1, n_goals=1)  # goal 0: the copilot wins iff |a_c| < |a_p|
    n = 128
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (n, 1)))
    pilot = jnp.stack([jnp.linspace(-1.0, 1.0, n), jnp.zeros(n)], axis=1)
    key = jax.random.PRNGKey(4)
    residual = np.asarray(ida.ida_act(model, obs, pilot, key))
    proposed = np.asarray(D.assist(model.diffusion, obs, pilot, key))
    margin = np.abs(np.asarray(pilot)[:, 0]) - np.abs(proposed[:, 0])
    clear = np.abs(margin) > 1e-4  # ties are decided by the critic's float rounding
    assert clear.sum() > n // 2 and 0 < (margin[clear] > 0).sum() < clear.sum()
    np.testing.assert_array_equal((residual[:, 0] != 0)[clear], (margin > 0)[clear])


def test_ida_file_round_trip_and_goal_override(tmp_path):
    model = _model(gamma=0.4)
    path = ida.save_ida(tmp_path / "i.npz", model, {"note": "test"})
    copilot = load_copilot_source(path, "lunar_lander")
    assert "IDA" in copilot.name and "9 goals" in copilot.name
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (6, 1)))
    pilot = jnp.full((6, 2), -0.7)
    key = jax.random.PRNGKey(1)
    np.testing.assert_array_equal(
        np.asarray(copilot.act(copilot.params, obs, pilot, key, False)),
        np.asarray(ida.ida_act(model, obs, pilot, key)),
    )
    more = load_copilot_source(path, "lunar_lander", n_goals=33, gamma=0.2)
    assert more.params.goals.shape == (33,) and more.params.diffusion.gamma == 0.2
    with pytest.raises(EvaluationError, match="i.npz"):
        load_copilot_source(path, "drone_stabilizer")


@pytest.mark.skipif(not RELEASE_EXPERT.is_file(), reason="needs ../shared/rsa_release")
def test_released_critics_load_and_see_the_goal():
    critics = load_lunar_expert_q(RELEASE_EXPERT)
    assert critics["q1"]["params"]["fc1"]["kernel"].shape == (11, 256)
    model = ida.IDACopilot(None, critics["q1"], critics["q2"], jnp.asarray(ida.candidate_goals(9)))
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (1, 1)))
    q = np.asarray(ida.expert_q(model, obs, jnp.zeros((1, 2))))
    assert q.shape == (1, 9) and np.all(np.isfinite(q))
    assert np.ptp(q) > 1.0  # the critic's value depends on where the pad is
    low = np.asarray(ida.expert_q(model.replace(critic="min"), obs, jnp.zeros((1, 2))))
    assert np.all(low <= q + 1e-6)
