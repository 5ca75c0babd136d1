"""Interventional diffusion assistance (IDA; McMahan et al., NeurIPS 2024) as a copilot.

IDA flies the diffusion copilot (:mod:`rsajax.models.diffusion`) only where an expert's
goal-conditioned Q-function prefers its action to the pilot's for every goal the pilot might
have. With candidate goals g_1..g_N (the lunar pad positions),

    A(s, a_c, a_p) = (1/N) sum_j sign(Q(s | g_j, a_c) - Q(s | g_j, a_p)),

and the copilot's action replaces the pilot's iff A > margin (default 0.99: with N <= 100
goals, iff every goal prefers it); otherwise the pilot's action goes through unchanged. A
pilot the expert agrees with is never overridden, which is the method's claim.

The Q-function is the paper's released TD3 lunar expert's critic (`qf1`, as IDA used its
expert's first critic; "min" takes the smaller of the twin critics), on concat(the expert's 9
normalised values, action): the goal is the pad's x, normalised observation index 8, and
`candidate_goals` sets it to each candidate. The lunar pads sit at raw x in
{-0.8, -0.6, ..., 0.8} (chunks 1..9); `candidate_goals(n)` spaces n goals over that range,
so n = 9 is exactly the pads the world draws.

The copilot contract (`ida_act`) is the residual copilot's: residual = where(intervene,
a_c - a_p, 0), with a_p clipped to [-1, 1].

Cost: per agent step the diffusion copilot's k denoiser passes plus 2 N critic passes
(256 x 256), so the rule's cost grows linearly in N (benchmarks/copilot_kinds.py measures it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rsajax.io.model_files import ModelFileError, save_model
from rsajax.models import diffusion
from rsajax.models.networks import QNet
from rsajax.pilots.surrogates import obs_normalisation

__all__ = [
    "IDACopilot",
    "PAD_GOALS",
    "candidate_goals",
    "intervention_score",
    "intervene",
    "expert_q",
    "ida_act",
]

F32 = jnp.float32

# The raw observation index-8 values of the lunar pads (chunk 1..9 of 11 over a world
# 20 units wide: (x - 10) / 10).
PAD_GOALS = tuple(round(-0.8 + 0.2 * i, 6) for i in range(9))
_GOAL_INDEX = 8
_EXPERT_INPUTS = 9


def candidate_goals(n: int) -> np.ndarray:
    """n candidate goals [n] (raw obs index 8) evenly over the pads' span [-0.8, 0.8];
    n = 9 gives the world's 9 pads exactly, n = 1 the middle one."""
    if int(n) < 1:
        raise ValueError(f"need at least one candidate goal, got {n}")
    if int(n) == 1:
        return np.zeros((1,), np.float32)
    return np.linspace(-0.8, 0.8, int(n)).astype(np.float32)


@struct.dataclass
class IDACopilot:
    """The diffusion copilot, the expert's critics and the candidate goals."""

    diffusion: diffusion.DiffusionCopilot
    q1: dict  # QNet params
    q2: dict  # QNet params (used with critic="min")
    goals: jax.Array  # [N] float32, raw obs index-8 values
    margin: float = struct.field(pytree_node=False, default=0.99)
    critic: str = struct.field(pytree_node=False, default="q1")  # "q1" or "min"


def expert_q(model: IDACopilot, obs_raw: jax.Array, action: jax.Array) -> jax.Array:
    """Q(s | g, a) for every candidate goal: obs_raw [n, obs], action [..., n, 2] -> [..., n, N]
    (leading dims of `action`, e.g. the copilot's and the pilot's actions stacked, share one
    pass of the critic)."""
    mean, scale = obs_normalisation("lunar")
    mean, scale = jnp.asarray(mean[:_EXPERT_INPUTS]), jnp.asarray(scale[:_EXPERT_INPUTS])
    x = obs_raw[:, :_EXPERT_INPUTS].astype(F32)
    n, n_goals = x.shape[0], model.goals.shape[0]
    x = jnp.broadcast_to(x[:, None, :], (n, n_goals, _EXPERT_INPUTS))
    x = x.at[:, :, _GOAL_INDEX].set(jnp.broadcast_to(model.goals[None, :], (n, n_goals)))
    lead = action.shape[:-2]
    states = jnp.broadcast_to((x - mean) / scale, lead + (n, n_goals, _EXPERT_INPUTS))
    actions = jnp.broadcast_to(action[..., None, :].astype(F32), lead + (n, n_goals, 2))
    inputs = jnp.concatenate([states, actions], axis=-1)
    q = QNet().apply(model.q1, inputs)
    if model.critic == "min":
        q = jnp.minimum(q, QNet().apply(model.q2, inputs))
    return q


def intervention_score(q_copilot: jax.Array, q_pilot: jax.Array) -> jax.Array:
    """A = mean over goals of sign(Q_c - Q_p): [n, N], [n, N] -> [n] in [-1, 1]."""
    return jnp.mean(jnp.sign(q_copilot - q_pilot), axis=-1)


def intervene(score: jax.Array, margin: float = 0.99) -> jax.Array:
    """Whether the copilot's action replaces the pilot's: A > margin ([n] bool)."""
    return score > margin


def ida_act(
    model: IDACopilot,
    obs_raw: jax.Array,
    pilot_action: jax.Array,
    key: jax.Array,
    deterministic: bool = False,
) -> jax.Array:
    """The copilot contract: residual [n, 2] = a_c - a_p where IDA intervenes, else 0."""
    del deterministic  # the diffusion copilot is a sampler
    pilot = jnp.clip(pilot_action.astype(F32), -1.0, 1.0)
    proposed = diffusion.assist(model.diffusion, obs_raw, pilot, key)
    q_copilot, q_pilot = expert_q(model, obs_raw, jnp.stack([proposed, pilot]))
    score = intervention_score(q_copilot, q_pilot)
    return jnp.where(intervene(score, model.margin)[:, None], proposed - pilot, 0.0)


# ------------------------------------------------------------------------ the model file

KIND = "ida_copilot"


def save_ida(path, model: IDACopilot, extra: dict | None = None):
    """Write an IDA copilot model file (kind "ida_copilot"): the diffusion copilot's trees,
    the critics and the goals; never overwrites."""
    trees = {
        **diffusion.model_trees(model.diffusion),
        "q1": jax.tree.map(np.asarray, model.q1),
        "q2": jax.tree.map(np.asarray, model.q2),
        "goals": {"values": np.asarray(model.goals, np.float32)},
    }
    header = {
        "kind": KIND,
        **diffusion.model_header(model.diffusion),
        "margin": float(model.margin),
        "critic": model.critic,
        "n_goals": int(model.goals.shape[0]),
        **(extra or {}),
    }
    return save_model(path, header, trees)


def from_trees(header: dict, trees: dict, where: str = "?") -> IDACopilot:
    """Rebuild an IDA copilot from a model file's header and trees."""
    model = diffusion.from_trees(header, trees, where)
    try:
        q1 = jax.tree.map(jnp.asarray, trees["q1"])
        q2 = jax.tree.map(jnp.asarray, trees["q2"])
        goals = jnp.asarray(trees["goals"]["values"], F32)
        margin = float(header["margin"])
        critic = str(header["critic"])
    except (KeyError, TypeError, ValueError) as error:
        raise ModelFileError(f"{where}: not an IDA copilot ({error!r})") from None
    if critic not in ("q1", "min"):
        raise ModelFileError(f"{where}: critic {critic!r}, expected 'q1' or 'min'")
    if goals.ndim != 1 or goals.shape[0] < 1:
        raise ModelFileError(f"{where}: goals must be a non-empty vector, got {goals.shape}")
    shapes = jax.tree.map(lambda x: x.shape, q1)
    if shapes != jax.tree.map(lambda x: x.shape, q2) or shapes["params"]["fc1"]["kernel"][0] != 11:
        raise ModelFileError(f"{where}: critics of unexpected shapes {shapes}")
    return IDACopilot(model, q1, q2, goals, margin, critic)
