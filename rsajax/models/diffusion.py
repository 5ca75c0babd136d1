"""Diffusion shared autonomy (Yoneda et al., RSS 2023) as a copilot: a DDPM over the expert's
actions given the goal-free state, and its partial forward diffusion of the pilot's action.

The model
    A DDPM with `n_steps` (T = 50) steps and the sigmoid beta schedule
    ``beta_t = sigmoid(linspace(-6, 6, T))_t * (beta_end - beta_start) + beta_start``
    (1e-4 to 0.26), trained to predict the noise eps of a noised expert action
    ``x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps`` from (state, x_t, t) with a mean squared
    error (`ddpm_loss`). The denoiser (`Denoiser`) is three 128-unit layers, each a dense layer
    multiplied by a learned per-timestep embedding and passed through softplus, then a dense
    output of the action's size; the state is the world's normalised observation without its
    goal entries, cut to the expert-visible values (lunar: obs[:8], the pad's x removed).

Shared autonomy (`assist`)
    With ratio gamma in [0, 1], k = int(gamma * (T - 1)) forward steps: the pilot's action is
    noised in closed form to level k (``abar_{k-1}``), then denoised k steps, t = k-1 .. 0,
    with ``x_{t-1} = (x_t - beta_t / sqrt(1 - abar_t) eps_theta) / sqrt(alpha_t) + sigma_t z``,
    sigma_t^2 = beta_t and no noise on the last step. gamma = 0 returns the pilot's action;
    gamma = 1 samples the expert's action distribution, nearly ignoring the pilot. The copilot
    needs no goal, reward or Q-function. The result is clipped to [-1, 1] (the world's range).

    Two choices differ from the original code (ripl/diffusion-for-shared-autonomy) and are
    the textbook DDPM: there the action is noised to level k but denoised from level k-1
    (one step short), and noise is added on the last step too. Both move the sample by much
    less than the pilot's noise.

The copilot contract (`diffusion_act`) is the residual copilot's, so the evaluator, play and
the matrix fly it unchanged: ``residual = assist(...) - clip(pilot_action)``, and the world
gets ``clip(pilot_action + residual) = assist(...)``.

Shapes: obs_raw [n, obs], pilot_action [n, act]; everything is batched over n.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rsajax.io.model_files import ModelFileError, save_model
from rsajax.models import copilot as cp

__all__ = [
    "Schedule",
    "sigmoid_schedule",
    "Denoiser",
    "DiffusionCopilot",
    "STATE_SIZES",
    "diffusion_state",
    "init_diffusion",
    "noise_action",
    "ddpm_loss",
    "denoise_step",
    "assist",
    "forward_steps",
    "diffusion_act",
]

F32 = jnp.float32

# The number of leading observation values the denoiser reads, per world family: the lunar
# expert's 9 values without the pad's x (index 8), i.e. position, velocity, angle, angular
# velocity and the two leg contacts; the drone's 12 goal-free values.
STATE_SIZES = {"lunar": 8, "drone": 12}


@struct.dataclass
class Schedule:
    """A DDPM noise schedule, each array [T] float32 (index t = step t + 1 of the paper)."""

    betas: jax.Array
    alphas: jax.Array  # 1 - beta_t
    alpha_bars: jax.Array  # prod_{s <= t} alpha_s


def sigmoid_schedule(n_steps: int = 50, beta_start: float = 1e-4, beta_end: float = 0.26):
    """The sigmoid beta schedule: ``sigmoid(linspace(-6, 6, T)) * (end - start) + start``."""
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    if not 0.0 < beta_start < beta_end < 1.0:
        raise ValueError(f"need 0 < beta_start < beta_end < 1, got {beta_start}, {beta_end}")
    grid = np.linspace(-6.0, 6.0, n_steps, dtype=np.float64)
    betas = 1.0 / (1.0 + np.exp(-grid)) * (beta_end - beta_start) + beta_start
    alphas = 1.0 - betas
    return Schedule(
        betas=jnp.asarray(betas, F32),
        alphas=jnp.asarray(alphas, F32),
        alpha_bars=jnp.asarray(np.cumprod(alphas), F32),
    )


class _TimeScaled(nn.Module):
    """``dense(x) * embedding[t]``: a layer whose output each timestep scales by its own
    learned vector (the conditional layer of the original denoiser)."""

    features: int
    n_steps: int

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array) -> jax.Array:
        h = nn.Dense(self.features, name="dense")(x)
        embed = nn.Embed(
            self.n_steps,
            self.features,
            embedding_init=nn.initializers.uniform(1.0),
            name="time",
        )(t)
        return h * embed


class Denoiser(nn.Module):
    """eps_theta(state[..., s], x_t[..., a], t[...] int) -> predicted noise [..., a]."""

    action_size: int
    n_steps: int = 50
    hidden: Sequence[int] = (128, 128, 128)

    @nn.compact
    def __call__(self, state: jax.Array, noisy_action: jax.Array, t: jax.Array) -> jax.Array:
        h = jnp.concatenate([state, noisy_action], axis=-1)
        for i, width in enumerate(self.hidden):
            h = nn.softplus(_TimeScaled(width, self.n_steps, name=f"layer{i}")(h, t))
        return nn.Dense(self.action_size, name="out")(h)


@struct.dataclass
class DiffusionCopilot:
    """A diffusion copilot: denoiser params and schedule (leaves), layout and gamma (static)."""

    denoiser: dict  # flax params of Denoiser ({"params": {...}})
    schedule: Schedule
    family: str = struct.field(pytree_node=False, default="lunar")
    action_size: int = struct.field(pytree_node=False, default=2)
    hidden: tuple = struct.field(pytree_node=False, default=(128, 128, 128))
    gamma: float = struct.field(pytree_node=False, default=0.4)

    @property
    def n_steps(self) -> int:
        return int(self.schedule.betas.shape[-1])

    def module(self) -> Denoiser:
        return Denoiser(self.action_size, self.n_steps, tuple(self.hidden))


def diffusion_state(family: str, obs_raw: jax.Array) -> jax.Array:
    """The denoiser's state: the normalised goal-free leading values, [..., obs] -> [..., s]."""
    normalize, goal = cp.obs_spec(family)
    size = STATE_SIZES[family]
    if any(i < size for i in goal):
        raise ValueError(f"{family}: the denoiser's first {size} values include goal entries")
    return normalize(obs_raw)[..., :size].astype(F32)


def init_diffusion(
    key: jax.Array,
    family: str,
    action_size: int,
    schedule: Schedule,
    hidden: Sequence[int] = (128, 128, 128),
    gamma: float = 0.4,
) -> DiffusionCopilot:
    """A fresh (untrained) diffusion copilot."""
    n_steps = int(schedule.betas.shape[-1])
    module = Denoiser(action_size, n_steps, tuple(hidden))
    state = jnp.zeros((1, STATE_SIZES[family]), F32)
    params = module.init(key, state, jnp.zeros((1, action_size), F32), jnp.zeros((1,), jnp.int32))
    return DiffusionCopilot(params, schedule, family, action_size, tuple(hidden), float(gamma))


def noise_action(schedule: Schedule, action: jax.Array, t: jax.Array, eps: jax.Array):
    """q(x_t | x_0) in closed form: sqrt(abar_t) a + sqrt(1 - abar_t) eps; t [...] int."""
    abar = schedule.alpha_bars[t][..., None]
    return jnp.sqrt(abar) * action + jnp.sqrt(1.0 - abar) * eps


def ddpm_loss(
    denoiser_params: dict,
    module: Denoiser,
    schedule: Schedule,
    state: jax.Array,
    action: jax.Array,
    key: jax.Array,
) -> jax.Array:
    """Mean squared error of the predicted noise over a batch: state [b, s], action [b, a].

    Timesteps are drawn in antithetic pairs (t, T-1-t) so every batch spans the schedule."""
    batch = action.shape[0]
    key_t, key_eps = jax.random.split(key)
    n_steps = schedule.betas.shape[-1]
    half = jax.random.randint(key_t, ((batch + 1) // 2,), 0, n_steps)
    t = jnp.concatenate([half, n_steps - 1 - half])[:batch]
    eps = jax.random.normal(key_eps, action.shape, F32)
    noisy = noise_action(schedule, action, t, eps)
    predicted = module.apply(denoiser_params, state, noisy, t)
    return jnp.mean(jnp.square(predicted - eps))


def denoise_step(
    model: DiffusionCopilot, state: jax.Array, x_t: jax.Array, t: jax.Array, z: jax.Array
) -> jax.Array:
    """One reverse step x_t -> x_{t-1} at integer step t ([] or [n]); z ~ N(0, I) [n, a] is
    used with sigma_t = sqrt(beta_t) except at t = 0."""
    s = model.schedule
    t_batch = jnp.broadcast_to(t, x_t.shape[:-1])
    eps = model.module().apply(model.denoiser, state, x_t, t_batch)
    beta, alpha, abar = s.betas[t], s.alphas[t], s.alpha_bars[t]
    mean = (x_t - beta / jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(alpha)
    return mean + jnp.where(t > 0, jnp.sqrt(beta), 0.0) * z


def forward_steps(gamma: float, n_steps: int) -> int:
    """k = int(gamma * (T - 1)): how many steps the pilot's action is noised and denoised."""
    gamma = float(gamma)
    if not np.isfinite(gamma) or not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    return int(gamma * (n_steps - 1))


def assist(
    model: DiffusionCopilot,
    obs_raw: jax.Array,
    pilot_action: jax.Array,
    key: jax.Array,
    gamma: float | None = None,
) -> jax.Array:
    """The copilot's action [n, a] in [-1, 1]: the pilot's action [n, a] noised k steps and
    denoised k steps given the state (gamma: the model's own when None; static)."""
    k = forward_steps(model.gamma if gamma is None else gamma, model.n_steps)
    x0 = jnp.clip(pilot_action.astype(F32), -1.0, 1.0)
    if k == 0:
        return x0
    state = diffusion_state(model.family, obs_raw)
    key_fwd, key_rev = jax.random.split(key)
    x = noise_action(
        model.schedule, x0, jnp.full(x0.shape[:-1], k - 1), jax.random.normal(key_fwd, x0.shape)
    )
    z = jax.random.normal(key_rev, (k,) + x0.shape, F32)

    def body(x, inputs):
        t, z_t = inputs
        return denoise_step(model, state, x, t, z_t), None

    x, _ = jax.lax.scan(body, x, (jnp.arange(k - 1, -1, -1), z))
    return jnp.clip(x, -1.0, 1.0)


def diffusion_act(
    model: DiffusionCopilot,
    obs_raw: jax.Array,
    pilot_action: jax.Array,
    key: jax.Array,
    deterministic: bool = False,
) -> jax.Array:
    """The copilot contract: residual [n, a] = assist(...) - clip(pilot_action, -1, 1).

    The method is a sampler, so `deterministic` does not apply: the draw is always made."""
    del deterministic
    return assist(model, obs_raw, pilot_action, key) - jnp.clip(pilot_action, -1.0, 1.0)


# ------------------------------------------------------------------------ the model file

KIND = "diffusion_copilot"


def model_trees(model: DiffusionCopilot) -> dict:
    """The arrays a model file holds: the denoiser and the schedule."""
    schedule = {
        "betas": np.asarray(model.schedule.betas),
        "alphas": np.asarray(model.schedule.alphas),
        "alpha_bars": np.asarray(model.schedule.alpha_bars),
    }
    return {"denoiser": jax.tree.map(np.asarray, model.denoiser), "schedule": schedule}


def model_header(model: DiffusionCopilot) -> dict:
    """The header facts `from_trees` needs to rebuild the copilot."""
    return {
        "world": model.family,
        "gamma": float(model.gamma),
        "n_steps": model.n_steps,
        "hidden": list(model.hidden),
        "action_size": int(model.action_size),
        "state_size": STATE_SIZES[model.family],
    }


def save_diffusion(path, model: DiffusionCopilot, extra: dict | None = None):
    """Write a diffusion copilot model file (kind "diffusion_copilot"); never overwrites."""
    return save_model(
        path, {"kind": KIND, **model_header(model), **(extra or {})}, model_trees(model)
    )


def from_trees(header: dict, trees: dict, where: str = "?") -> DiffusionCopilot:
    """Rebuild a diffusion copilot from a model file's header and trees, checking shapes."""
    try:
        family = str(header["world"])
        gamma = float(header["gamma"])
        hidden = tuple(int(h) for h in header["hidden"])
        action_size = int(header["action_size"])
        schedule = Schedule(
            betas=jnp.asarray(trees["schedule"]["betas"], F32),
            alphas=jnp.asarray(trees["schedule"]["alphas"], F32),
            alpha_bars=jnp.asarray(trees["schedule"]["alpha_bars"], F32),
        )
        denoiser = jax.tree.map(jnp.asarray, trees["denoiser"])
    except (KeyError, TypeError, ValueError) as error:
        raise ModelFileError(f"{where}: not a diffusion copilot ({error!r})") from None
    if family not in STATE_SIZES:
        raise ModelFileError(f"{where}: no diffusion state layout for world {family!r}")
    n_steps = int(schedule.betas.shape[-1])
    forward_steps(gamma, n_steps)  # raises on a gamma outside [0, 1]
    model = DiffusionCopilot(denoiser, schedule, family, action_size, hidden, gamma)
    expected = jax.eval_shape(
        lambda k: init_diffusion(k, family, action_size, schedule, hidden).denoiser,
        jax.random.PRNGKey(0),
    )
    got = jax.tree.map(lambda x: x.shape, denoiser)
    if jax.tree.map(lambda x: x.shape, expected) != got:
        raise ModelFileError(f"{where}: denoiser shapes {got} do not match its header")
    return model
