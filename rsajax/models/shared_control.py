"""Shared control: the one place where a pilot's action and a copilot's residual become the
world's action and the world steps.

    pilot acts -> copilot adds its residual -> clip(a_h + a_r, -1, 1) -> world steps

Training (rsajax.training.crppo's rollout), evaluation (rsajax.evaluate's rollout engine) and
play (rsajax.human.play_loop.Stepper) all fly through `step`, and evaluation and play take their
residuals from `copilot_residual`; they differ only in what they do around it (training
samples the residual it learns from and auto-resets, evaluation freezes finished
episodes, play is one env driven by a person). Shapes: a batch of n envs, [n, act]
actions (play: n = 1, or one env's [act]; the clip is elementwise).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rsajax.models.copilot import apply_residual

__all__ = ["SharedStep", "copilot_residual", "step"]


class SharedStep(NamedTuple):
    """What `step` gives back."""

    stepped: Any  # what `world_step` returned (the new state, or a tuple holding it)
    applied: jax.Array  # [..., act] the action the world got
    finite: jax.Array  # [...] bool: the clipped sum was finite (else 0 was applied)


def copilot_residual(
    copilot_act: Callable | None,
    copilot_params: Any,
    obs: jax.Array,
    pilot_action: jax.Array,
    key: jax.Array,
    deterministic: bool = False,
) -> jax.Array:
    """The copilot's residual [n, act] for `obs` [n, obs] and `pilot_action` [n, act]:
    `copilot_act(params, obs, pilot_action, key, deterministic)` (the contract of
    rsajax.models.copilot.copilot_act), or zeros when there is no copilot."""
    if copilot_act is None:
        return jnp.zeros_like(pilot_action)
    return copilot_act(copilot_params, obs, pilot_action, key, deterministic)


def step(
    world_step: Callable[[Any, jax.Array], Any],
    state: Any,
    pilot_action: jax.Array,
    residual: jax.Array,
    *,
    guard_nonfinite: bool = False,
) -> SharedStep:
    """Step the world with clip(pilot_action + residual, -1, 1).

    `world_step(state, applied)` is the caller's world step (batched, auto-resetting or
    one env's). With `guard_nonfinite` an env whose clipped sum is not finite gets the
    action 0 instead, so NaN never enters the world (evaluation reports those envs)."""
    applied = apply_residual(pilot_action, residual)
    finite = jnp.all(jnp.isfinite(applied), axis=-1)
    if guard_nonfinite:
        applied = jnp.where(finite[..., None], applied, 0.0)
    return SharedStep(world_step(state, applied), applied, finite)
