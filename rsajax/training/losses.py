"""The losses of constrained residual PPO, as pure functions.

Conventions (time-major rollout arrays, T steps x n envs):
- every loss returned here is a quantity to *minimise*;
- `L_PPO` = clipped-surrogate loss + vf_coef * clipped value loss - ent_coef * entropy,
  the usual PPO objective to minimise (Schulman et al. 2017, as OpenAI baselines combine it);
- the copilot's loss is (penalty + lambda * L_PPO) / (1 + lambda): lambda weighs the task
  (the constraint on the copilot's reward) against the residual penalty, and the
  division keeps the gradient scale bounded as lambda grows (`constrained_loss`; its
  "separate" form, the original code's, keeps the value and entropy terms outside the
  factor: (penalty + lambda * L_surr) / (1 + lambda) + vf * L_value - ent * H);
- lambda = softplus(lambda_param); its loss lambda * (sum of minibatch rewards -
  d * episodes ended in the minibatch) / minibatch size is minimised, so lambda grows
  while the rewards fall short of d per episode (constraint violated) and shrinks
  while they exceed it.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

__all__ = [
    "gae",
    "normalize_advantages",
    "ppo_surrogate_loss",
    "clipped_value_loss",
    "value_loss",
    "safe_norm",
    "smooth_l1",
    "residual_penalty",
    "ppo_loss",
    "constrained_policy_loss",
    "constrained_loss",
    "lagrange_multiplier",
    "lagrange_param_init",
    "inverse_softplus",
    "constraint_margin",
    "lagrange_loss",
    "PIDState",
    "pid_init",
    "pid_update",
]


def gae(
    rewards: jax.Array,
    values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    truncation_values: jax.Array,
    last_values: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation with termination and truncation apart.

    rewards, values, terminated, truncated, truncation_values: [T, n]; last_values: [n].
    `values[t]` is V(s_t). The value of what follows step t is
      - 0 where the episode terminated at t (a crash has no future),
      - `truncation_values[t]` = V(final obs of the episode) where it was truncated at t
        (the time limit is not part of the state: bootstrap through it),
      - `values[t+1]` otherwise (`last_values` after the rollout's last step).
    The advantage recursion stops at every episode end (the next row is another
    episode). Returns (advantages [T, n], value targets = advantages + values).
    """
    chex.assert_rank(rewards, 2)
    chex.assert_equal_shape([rewards, values, terminated, truncated, truncation_values])
    chex.assert_shape(last_values, rewards.shape[1:])
    f32 = jnp.float32
    rewards, values = rewards.astype(f32), values.astype(f32)
    terminated = terminated.astype(f32)
    truncated = truncated.astype(f32)
    done = jnp.maximum(terminated, truncated)
    following = jnp.concatenate([values[1:], last_values[None].astype(f32)], axis=0)
    next_values = jnp.where(
        done > 0.5, jnp.where(truncated > 0.5, truncation_values.astype(f32), 0.0), following
    )
    next_values = next_values * (1.0 - terminated)
    deltas = rewards + gamma * next_values - values

    def backward(carry, x):
        delta, d = x
        advantage = delta + gamma * gae_lambda * (1.0 - d) * carry
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(last_values, f32), (deltas, done), reverse=True
    )
    return advantages, advantages + values


def normalize_advantages(advantages: jax.Array, eps: float = 1e-8) -> jax.Array:
    """(A - mean) / (std + eps) over every element (the whole rollout)."""
    return (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + eps)


def ppo_surrogate_loss(
    log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, clip: float
) -> tuple[jax.Array, jax.Array]:
    """Clipped surrogate, negated to be minimised: -mean(min(r A, clip(r, 1-c, 1+c) A)).

    All inputs [B]. Returns (loss [], fraction of samples where the clip was active []).
    """
    ratio = jnp.exp(log_prob - old_log_prob)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantages
    loss = -jnp.mean(jnp.minimum(unclipped, clipped))
    clip_fraction = jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32))
    return loss, clip_fraction


def clipped_value_loss(
    values: jax.Array, old_values: jax.Array, targets: jax.Array, clip: float
) -> jax.Array:
    """0.5 * mean(max((v - R)^2, (v_old + clip(v - v_old, -c, c) - R)^2)); inputs [B]."""
    clipped = old_values + jnp.clip(values - old_values, -clip, clip)
    return 0.5 * jnp.mean(jnp.maximum(jnp.square(values - targets), jnp.square(clipped - targets)))


def value_loss(values: jax.Array, targets: jax.Array) -> jax.Array:
    """0.5 * mean((v - R)^2), the unclipped value loss; inputs [B]."""
    return 0.5 * jnp.mean(jnp.square(values - targets))


def safe_norm(x: jax.Array) -> jax.Array:
    """L2 norm over the last axis whose gradient at 0 is 0 (not NaN). [..., A] -> [...]."""
    sq = jnp.sum(jnp.square(x), axis=-1)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """torch's smooth_l1_loss(x, 0, beta) per element: 0.5 x^2 / beta where |x| < beta,
    else |x| - beta / 2."""
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * jnp.square(x) / beta, ax - 0.5 * beta)


def residual_penalty(residual_sample: jax.Array, beta: float = 1.0) -> jax.Array:
    """mean over the batch of smooth_l1(||a_r||_2): residual_sample [B, A] -> [].

    `residual_sample` should be a reparameterised draw (mean + std * eps) so that the
    penalty's gradient reaches both the mean and the log-std.
    """
    return jnp.mean(smooth_l1(safe_norm(residual_sample), beta))


def ppo_loss(
    surrogate_loss: jax.Array,
    value_loss: jax.Array,
    entropy: jax.Array,
    vf_coef: float,
    ent_coef: float,
) -> jax.Array:
    """L_PPO = surrogate loss + vf_coef * value loss - ent_coef * mean entropy (minimised)."""
    return surrogate_loss + vf_coef * value_loss - ent_coef * entropy


def constrained_policy_loss(
    penalty: jax.Array, l_ppo: jax.Array, lagrange_multiplier_value: jax.Array
) -> jax.Array:
    """(penalty + lambda * L_PPO) / (1 + lambda); lambda is treated as a constant here."""
    lam = jax.lax.stop_gradient(lagrange_multiplier_value)
    return (penalty + lam * l_ppo) / (1.0 + lam)


def constrained_loss(
    penalty: jax.Array,
    surrogate_loss: jax.Array,
    value_loss: jax.Array,
    entropy: jax.Array,
    lagrange_multiplier_value: jax.Array,
    vf_coef: float,
    ent_coef: float,
    separate: jax.Array | bool = False,
) -> jax.Array:
    """The copilot's total loss in either form (all inputs [] scalars; lambda constant).

    scaled (separate false): (penalty + lambda (L_surr + vf L_value - ent H)) / (1 + lambda),
    the same as `constrained_policy_loss(penalty, ppo_loss(...), lambda)`;
    separate (true, the original code): (penalty + lambda L_surr) / (1 + lambda)
    + vf L_value - ent H. `separate` may be traced (a sweep's 0/1 per run)."""
    lam = jax.lax.stop_gradient(lagrange_multiplier_value)
    task = (penalty + lam * surrogate_loss) / (1.0 + lam)
    rest = vf_coef * value_loss - ent_coef * entropy
    weight = jnp.where(jnp.asarray(separate, bool), 1.0, lam / (1.0 + lam))
    return task + weight * rest


def lagrange_multiplier(lambda_param: jax.Array) -> jax.Array:
    """lambda = softplus(param) >= 0."""
    return jax.nn.softplus(lambda_param)


def inverse_softplus(y: float) -> float:
    """x with softplus(x) = y, for y > 0 (computed stably: y + log(-expm1(-y)))."""
    y = jnp.asarray(y, jnp.float32)
    return y + jnp.log(-jnp.expm1(-y))


def lagrange_param_init(initial_lambda: float | jax.Array) -> jax.Array:
    """The free parameter for an initial lambda: the value itself when >= 10 (as the paper's
    code stores it; softplus(x) = x to within 5e-5 there), else inverse_softplus(value).
    `initial_lambda` may be traced (a sweep's per-run value)."""
    lam = jnp.asarray(initial_lambda, jnp.float32)
    # the inverse is evaluated on a safe argument so that the unused branch is finite
    small = inverse_softplus(jnp.minimum(lam, 10.0))
    return jnp.where(lam >= 10.0, lam, small).astype(jnp.float32)


def constraint_margin(
    reward_sum: jax.Array, episodes_ended: jax.Array, threshold: float, batch_size: int
) -> jax.Array:
    """(sum of rewards - d * episodes ended) / batch size: >= 0 when, per ended episode,
    the rewards reach the threshold d on average (the constraint holds)."""
    return (reward_sum - threshold * episodes_ended) / batch_size


def lagrange_loss(
    lambda_param: jax.Array,
    reward_sum: jax.Array,
    episodes_ended: jax.Array,
    threshold: float,
    batch_size: int,
) -> jax.Array:
    """lambda(param) * constraint margin (minimised): gradient descent raises lambda while
    the margin is negative (constraint violated) and lowers it while positive."""
    margin = jax.lax.stop_gradient(
        constraint_margin(reward_sum, episodes_ended, threshold, batch_size)
    )
    return lagrange_multiplier(lambda_param) * margin


@struct.dataclass
class PIDState:
    """PID Lagrangian state (Stooke, Achiam & Abbeel 2020): integral and last violation."""

    integral: jax.Array  # [] float32, kept >= 0
    previous_violation: jax.Array  # [] float32


def pid_init(initial_lambda: float, ki: float) -> PIDState:
    """Start the integral where lambda = initial_lambda with zero error."""
    return PIDState(
        integral=jnp.asarray(initial_lambda / ki, jnp.float32),
        previous_violation=jnp.zeros((), jnp.float32),
    )


def pid_update(
    state: PIDState, violation: jax.Array, kp: float, ki: float, kd: float
) -> tuple[PIDState, jax.Array]:
    """One PID step on the constraint violation (= -margin; > 0 when violated).

    integral <- max(0, integral + violation); lambda = max(0, kp * violation + ki *
    integral + kd * max(0, violation - previous violation)). Returns (state, lambda).
    """
    violation = jnp.asarray(violation, jnp.float32)
    integral = jnp.maximum(0.0, state.integral + violation)
    derivative = jnp.maximum(0.0, violation - state.previous_violation)
    lam = jnp.maximum(0.0, kp * violation + ki * integral + kd * derivative)
    return PIDState(integral=integral, previous_violation=violation), lam
