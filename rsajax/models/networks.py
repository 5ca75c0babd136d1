"""The paper's networks as flax linen modules.

Parameter names mirror the released PyTorch models so that importing them is a rename and a
transpose (:mod:`rsajax.io.release`): ``fc1``, ``fc2``, ``fc_mean``, ``fc_logstd`` (Gaussian
policies), ``vf_fc1``, ``vf_fc2``, ``vf_out`` (value net), ``linear`` (TD3 head). Dense kernels
are ``[in, out]``, i.e. torch's ``weight.T``; ``y = x @ kernel + bias``.

All modules take a batch ``x[..., in]`` (any leading dims) of already-normalised inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = [
    "LOG_STD_MIN",
    "LOG_STD_MAX",
    "GaussianPolicy",
    "ValueNet",
    "TanhPolicy",
    "QNet",
    "gaussian_sample",
    "gaussian_log_prob",
    "gaussian_entropy",
]

# The released Gaussian heads clamp their log-std to this range.
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


# torch nn.Linear's default kernel init (uniform +-1/sqrt(fan_in)); biases start at zero.
_KERNEL_INIT = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _dense(features: int, name: str, zero: bool = False) -> nn.Dense:
    if zero:
        return nn.Dense(
            features,
            name=name,
            kernel_init=nn.initializers.zeros_init(),
            bias_init=nn.initializers.zeros_init(),
        )
    return nn.Dense(
        features, name=name, kernel_init=_KERNEL_INIT, bias_init=nn.initializers.zeros_init()
    )


class GaussianPolicy(nn.Module):
    """MLP with a diagonal-Gaussian head: ``x[..., in] -> (mean[..., A], log_std[..., A])``.

    ``relu(fc1) -> relu(fc2) -> (fc_mean, clip(fc_logstd, -20, 2))``. With ``zero_head`` the
    mean and log-std layers start at zero weights and bias (the copilot's initialisation, so
    an untrained copilot's mean residual is 0 and its std is 1). Used by the BC pilots, the
    PPO drone expert and the copilot policy.
    """

    action_size: int
    hidden: Sequence[int] = (128, 128)
    zero_head: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        if len(self.hidden) != 2:
            raise ValueError(f"GaussianPolicy needs two hidden sizes, got {self.hidden}")
        h = nn.relu(_dense(self.hidden[0], "fc1")(x))
        h = nn.relu(_dense(self.hidden[1], "fc2")(h))
        mean = _dense(self.action_size, "fc_mean", self.zero_head)(h)
        log_std = _dense(self.action_size, "fc_logstd", self.zero_head)(h)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class ValueNet(nn.Module):
    """State-value MLP ``x[..., in] -> value[...]``: ``relu(vf_fc1) -> relu(vf_fc2) -> vf_out``."""

    hidden: Sequence[int] = (128, 128)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if len(self.hidden) != 2:
            raise ValueError(f"ValueNet needs two hidden sizes, got {self.hidden}")
        h = nn.relu(_dense(self.hidden[0], "vf_fc1")(x))
        h = nn.relu(_dense(self.hidden[1], "vf_fc2")(h))
        return _dense(1, "vf_out")(h)[..., 0]


class TanhPolicy(nn.Module):
    """Deterministic TD3 actor: ``x[..., in] -> tanh(linear(relu(fc2(relu(fc1(x))))))[..., A]``."""

    action_size: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if len(self.hidden) != 2:
            raise ValueError(f"TanhPolicy needs two hidden sizes, got {self.hidden}")
        h = nn.relu(_dense(self.hidden[0], "fc1")(x))
        h = nn.relu(_dense(self.hidden[1], "fc2")(h))
        return jnp.tanh(_dense(self.action_size, "linear")(h))


class QNet(nn.Module):
    """TD3 critic ``x[..., in] -> q[...]``, x = concat(obs, action):
    ``relu(fc1) -> relu(fc2) -> qvalue``."""

    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if len(self.hidden) != 2:
            raise ValueError(f"QNet needs two hidden sizes, got {self.hidden}")
        h = nn.relu(_dense(self.hidden[0], "fc1")(x))
        h = nn.relu(_dense(self.hidden[1], "fc2")(h))
        return _dense(1, "qvalue")(h)[..., 0]


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Reparameterised sample ``mean + exp(log_std) * eps``, ``eps ~ N(0, I)``; ``mean``'s shape."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return mean + jnp.exp(log_std) * eps


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the last axis: ``[..., A] -> [...]``."""
    z = (x - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * jnp.square(z) - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    return jnp.sum(per_dim, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian, summed over the last axis: ``[..., A] -> [...]``."""
    return jnp.sum(log_std + 0.5 * (1.0 + jnp.log(2.0 * jnp.pi)), axis=-1)
