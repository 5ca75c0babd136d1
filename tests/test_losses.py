"""rsajax.training.losses against numbers worked out by hand (in the comments)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.training import losses

GAMMA, LAM = 0.5, 0.5  # round numbers keep the hand arithmetic exact


def _gae(rewards, values, terminated, truncated, trunc_values, last):
    col = lambda x: jnp.asarray(x, jnp.float32)[:, None]  # noqa: E731  [T] -> [T, 1]
    adv, ret = losses.gae(
        col(rewards),
        col(values),
        col(terminated),
        col(truncated),
        col(trunc_values),
        jnp.asarray([last], jnp.float32),
        GAMMA,
        LAM,
    )
    return np.asarray(adv[:, 0]), np.asarray(ret[:, 0])


REWARDS, VALUES, LAST = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5], 2.0


def test_gae_without_episode_end():
    # deltas: 1 + .5*1 - .5 = 1.0; 2 + .5*1.5 - 1 = 1.75; 3 + .5*2 - 1.5 = 2.5
    # A2 = 2.5; A1 = 1.75 + .25*2.5 = 2.375; A0 = 1 + .25*2.375 = 1.59375
    adv, ret = _gae(REWARDS, VALUES, [0, 0, 0], [0, 0, 0], [0, 0, 0], LAST)
    np.testing.assert_allclose(adv, [1.59375, 2.375, 2.5], rtol=1e-6)
    np.testing.assert_allclose(ret, np.array([1.59375, 2.375, 2.5]) + VALUES, rtol=1e-6)


def test_gae_termination_does_not_bootstrap():
    # terminated at t=1: delta1 = 2 + 0 - 1 = 1, A1 = 1 (t=2 is another episode);
    # A2 = 2.5 as before; A0 = 1 + .25*1 = 1.25
    adv, _ = _gae(REWARDS, VALUES, [0, 1, 0], [0, 0, 0], [0, 9.0, 0], LAST)
    np.testing.assert_allclose(adv, [1.25, 1.0, 2.5], rtol=1e-6)


def test_gae_truncation_bootstraps_from_final_obs_value():
    # truncated at t=1 with V(final obs) = 4: delta1 = 2 + .5*4 - 1 = 3, A1 = 3;
    # A0 = 1 + .25*3 = 1.75; the next episode's value (1.5) is not used at t=1
    adv, _ = _gae(REWARDS, VALUES, [0, 0, 0], [0, 1, 0], [0, 4.0, 0], LAST)
    np.testing.assert_allclose(adv, [1.75, 3.0, 2.5], rtol=1e-6)


def test_normalize_advantages_over_everything():
    a = jnp.asarray([[1.0, 2.0], [3.0, 6.0]])
    n = np.asarray(losses.normalize_advantages(a))
    # mean 3, population std sqrt((4+1+0+9)/4) = sqrt(3.5)
    np.testing.assert_allclose(n, (np.array([[1, 2], [3, 6]]) - 3) / np.sqrt(3.5), rtol=1e-5)


def test_clipped_surrogate():
    # ratio 1.5, A=2: min(3, 1.2*2) = 2.4; ratio 0.5, A=-2: min(-1, 0.8*-2) = -1.6
    # loss = -mean(2.4, -1.6) = -0.4; both ratios are outside [0.8, 1.2]
    logp_old = jnp.zeros(2)
    logp = jnp.log(jnp.asarray([1.5, 0.5]))
    loss, frac = losses.ppo_surrogate_loss(logp, logp_old, jnp.asarray([2.0, -2.0]), 0.2)
    assert float(loss) == pytest.approx(-0.4, rel=1e-6)
    assert float(frac) == 1.0
    # inside the clip range the loss is -ratio*A: ratio 1.1, A=1 -> -1.1
    loss, frac = losses.ppo_surrogate_loss(jnp.log(jnp.asarray([1.1])), jnp.zeros(1),
                                           jnp.ones(1), 0.2)  # fmt: skip
    assert float(loss) == pytest.approx(-1.1, rel=1e-6) and float(frac) == 0.0


def test_clipped_value_loss():
    # v=3, v_old=1, R=2: (3-2)^2 = 1, clipped v = 1.2 -> (0.8)^2 = 0.64, max 1
    # v=1.1, v_old=1, R=3: both 1.9^2 = 3.61; loss = 0.5 * mean(1, 3.61) = 1.1525
    loss = losses.clipped_value_loss(
        jnp.asarray([3.0, 1.1]), jnp.asarray([1.0, 1.0]), jnp.asarray([2.0, 3.0]), 0.2
    )
    assert float(loss) == pytest.approx(1.1525, rel=1e-5)


def test_unclipped_value_loss():
    # the same two samples as above without the clip: 0.5 * mean(1, 1.9^2) = 1.1525, and
    # a case the clip would change: v=3, v_old=1, R=5 -> unclipped 4 (clipped 3.8^2)
    assert float(
        losses.value_loss(jnp.asarray([3.0, 1.1]), jnp.asarray([2.0, 3.0]))
    ) == pytest.approx(1.1525, rel=1e-5)
    v, old, target = jnp.asarray([3.0]), jnp.asarray([1.0]), jnp.asarray([5.0])
    assert float(losses.value_loss(v, target)) == pytest.approx(2.0, rel=1e-6)
    assert float(losses.clipped_value_loss(v, old, target, 0.2)) == pytest.approx(
        0.5 * 3.8**2, rel=1e-6
    )


def test_smooth_l1_matches_torch_definition():
    # torch.nn.functional.smooth_l1_loss(x, 0, beta=1): 0.5x^2 below 1, |x| - 0.5 above
    x = jnp.asarray([0.5, -0.5, 2.0, -3.0, 1.0])
    np.testing.assert_allclose(losses.smooth_l1(x), [0.125, 0.125, 1.5, 2.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(losses.smooth_l1(jnp.asarray([1.0]), beta=2.0), [0.25])


def test_residual_penalty_of_l2_norm():
    # norms 5 and 0.5: smooth_l1 = 4.5 and 0.125; mean 2.3125
    sample = jnp.asarray([[3.0, 4.0], [0.3, 0.4]])
    assert float(losses.residual_penalty(sample)) == pytest.approx(2.3125, rel=1e-6)


def test_safe_norm_gradient_at_zero_is_finite():
    g = jax.grad(lambda x: losses.residual_penalty(x))(jnp.zeros((3, 2)))
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g) == 0.0)


def test_ppo_loss_and_constrained_combination():
    # L_PPO = 0.3 + 0.5*2 - 0.01*4 = 1.26
    assert float(losses.ppo_loss(0.3, 2.0, 4.0, 0.5, 0.01)) == pytest.approx(1.26)
    # (penalty 2 + lambda 3 * L_PPO 1) / (1 + 3) = 1.25, and no gradient reaches lambda
    total = losses.constrained_policy_loss(jnp.float32(2.0), jnp.float32(1.0), jnp.float32(3.0))
    assert float(total) == pytest.approx(1.25)
    g = jax.grad(lambda lam: losses.constrained_policy_loss(2.0, 1.0, lam))(jnp.float32(3.0))
    assert float(g) == 0.0
    # the gradients reaching penalty and L_PPO are 1/(1+lambda) and lambda/(1+lambda)
    gp, gl = jax.grad(losses.constrained_policy_loss, argnums=(0, 1))(2.0, 1.0, 3.0)
    assert float(gp) == pytest.approx(0.25) and float(gl) == pytest.approx(0.75)


def test_lagrange_param_init():
    assert float(losses.lagrange_param_init(20.0)) == 20.0  # stored as itself
    p = losses.lagrange_param_init(5.0)
    assert float(p) == pytest.approx(np.log(np.expm1(5.0)), rel=1e-6)
    assert float(losses.lagrange_multiplier(p)) == pytest.approx(5.0, rel=1e-6)
    assert float(losses.lagrange_multiplier(jnp.float32(20.0))) == pytest.approx(20.0, abs=1e-6)


def test_constraint_margin_and_lambda_loss_value():
    # rewards -100 over 10 transitions, 1 episode ended, d = -50: (-100 + 50) / 10 = -5
    assert float(losses.constraint_margin(-100.0, 1.0, -50.0, 10)) == pytest.approx(-5.0)
    p = jnp.float32(0.0)  # lambda = softplus(0) = log 2
    loss = losses.lagrange_loss(p, -100.0, 1.0, -50.0, 10)
    assert float(loss) == pytest.approx(-5.0 * np.log(2.0), rel=1e-6)
    # d loss / d param = sigmoid(0) * (-5) = -2.5
    g = jax.grad(losses.lagrange_loss)(p, -100.0, 1.0, -50.0, 10)
    assert float(g) == pytest.approx(-2.5, rel=1e-6)


@pytest.mark.parametrize(
    "reward_sum, grows",
    [(-100.0, True), (0.0, False)],  # episode returns -100 (< d = -50) vs 0 (> d)
)
def test_lambda_grows_when_the_constraint_is_violated(reward_sum, grows):
    p = jnp.float32(1.0)
    lam0 = float(losses.lagrange_multiplier(p))
    g = jax.grad(losses.lagrange_loss)(p, reward_sum, 1.0, -50.0, 10)
    p_next = p - 0.1 * g  # one gradient-descent step on the minimised loss
    lam1 = float(losses.lagrange_multiplier(p_next))
    assert (lam1 > lam0) == grows and lam1 != lam0


def test_pid_lagrangian():
    state = losses.pid_init(2.0, ki=0.5)  # integral 4 -> lambda = 0.5*4 = 2 with no error
    assert float(state.integral) == 4.0
    # violation 1: integral 5, lambda = kp*1 + ki*5 + kd*max(0, 1-0) = 1 + 2.5 + 0.2 = 3.7
    state, lam = losses.pid_update(state, 1.0, kp=1.0, ki=0.5, kd=0.2)
    assert float(lam) == pytest.approx(3.7)
    # violation -10: integral max(0, 5-10) = 0, lambda = max(0, -10 + 0 + 0) = 0
    state, lam = losses.pid_update(state, -10.0, kp=1.0, ki=0.5, kd=0.2)
    assert float(state.integral) == 0.0 and float(lam) == 0.0
