"""A zero-cost linear world: the test bed and the speed "ceiling" of the trainer.

state' = A state + B action + noise; obs = [M state, goal]; reward = -|state|.
The goal entry is a per-episode draw that nothing depends on, so it plays the role of
Lunar Lander's pad position (index 8): the copilot must be blind to it. An episode
ends by termination (|state| > bound: a crash, reward -crash_penalty) or by
truncation (the step limit: a timeout). Nothing counts as success.

Shapes are for one env (vmap for a batch): state [4], action [2], obs [7].
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .core import State, first_info

__all__ = [
    "AffineParams",
    "AffineState",
    "AFFINE",
    "OBS_MEAN",
    "OBS_STD",
    "GOAL_OBS_INDICES",
    "normalize_obs",
    "expert_action",
]

STATE_SIZE = 4
ACTION_SIZE = 2
OBS_SIZE = 7
GOAL_OBS_INDICES = (6,)
OBS_MEAN = np.zeros(OBS_SIZE, np.float32)
OBS_STD = np.ones(OBS_SIZE, np.float32)


def _default_matrices():
    rng = np.random.default_rng(20200712)  # fixed: the world is the same in every process
    c, s = np.cos(0.1), np.sin(0.1)
    rot = np.array([[c, -s], [s, c]])
    a = np.zeros((4, 4))
    a[:2, :2] = 1.01 * rot  # slightly unstable, so an idle pilot eventually crashes
    a[2:, 2:] = 0.99 * rot.T
    b = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 0.1], [0.0, 0.0]])
    obs_map = rng.normal(size=(OBS_SIZE - 1, STATE_SIZE)) / np.sqrt(STATE_SIZE)
    return a.astype(np.float32), b.astype(np.float32), obs_map.astype(np.float32)


@struct.dataclass
class AffineParams:
    """Constants of the affine world (a pytree: vmap or randomise per env)."""

    a: jax.Array  # [4, 4] state transition
    b: jax.Array  # [4, 2] action effect
    obs_map: jax.Array  # [6, 4] state -> observation (the goal is appended)
    noise_scale: jax.Array  # [] std of the per-step process noise
    init_scale: jax.Array  # [] reset state ~ U(-init_scale, init_scale)
    bound: jax.Array  # [] |state| above this terminates the episode (crash)
    crash_penalty: jax.Array  # [] subtracted from the reward on a crash
    # fault injection for reliability tests: at this episode step (>= 1) the observation /
    # the reward is NaN; -1 (the default) never
    nan_obs_at_step: jax.Array = struct.field(default_factory=lambda: jnp.asarray(-1, jnp.int32))
    nan_reward_at_step: jax.Array = struct.field(default_factory=lambda: jnp.asarray(-1, jnp.int32))
    max_steps: int = struct.field(pytree_node=False, default=200)  # truncation limit


@struct.dataclass
class AffineState:
    """The physical state of one env."""

    x: jax.Array  # [4] float32
    goal: jax.Array  # [] float32, observed, affects nothing


def _observe(x: jax.Array, goal: jax.Array, params: AffineParams) -> jax.Array:
    return jnp.concatenate([params.obs_map @ x, goal[None]]).astype(jnp.float32)


def normalize_obs(obs: jax.Array) -> jax.Array:
    """(obs - OBS_MEAN) / max(OBS_STD, 0.01): the identity here. obs [..., 7]."""
    return (obs - OBS_MEAN) / np.maximum(OBS_STD, 0.01)


def expert_action(obs: jax.Array, params: AffineParams) -> jax.Array:
    """A scripted pilot: recover the state from obs[..., :6], pick the action that
    minimises |A x + B a|, clip to [-1, 1]. obs [..., 7] -> action [..., 2]."""
    x = obs[..., :-1] @ jnp.linalg.pinv(params.obs_map).T
    action = -(x @ params.a.T) @ jnp.linalg.pinv(params.b).T
    return jnp.clip(action, -1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class AffineWorld:
    """The world namespace (see envs/core.py `World`)."""

    name: str = "affine"
    observation_size: int = OBS_SIZE
    action_size: int = ACTION_SIZE

    def default_params(self) -> AffineParams:
        a, b, obs_map = _default_matrices()
        f32 = jnp.float32
        return AffineParams(
            a=jnp.asarray(a),
            b=jnp.asarray(b),
            obs_map=jnp.asarray(obs_map),
            noise_scale=jnp.asarray(0.01, f32),
            init_scale=jnp.asarray(1.0, f32),
            bound=jnp.asarray(5.0, f32),
            crash_penalty=jnp.asarray(10.0, f32),
            max_steps=200,
        )

    def reset(self, key: jax.Array, params: AffineParams) -> State:
        key_x, key_goal, key_next = jax.random.split(key, 3)
        x = jax.random.uniform(key_x, (STATE_SIZE,), jnp.float32, -1.0, 1.0) * params.init_scale
        goal = jax.random.uniform(key_goal, (), jnp.float32, -1.0, 1.0)
        zero = jnp.zeros((), jnp.float32)
        obs = _observe(x, goal, params)
        info = first_info(key_next, obs)
        return State(
            pipeline_state=AffineState(x=x, goal=goal),
            obs=obs,
            reward=zero,
            done=zero,
            metrics={},
            info=info,
        )

    def step(self, state: State, action: jax.Array, params: AffineParams) -> State:
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        rng, key_noise = jax.random.split(state.info["rng"])
        ps = state.pipeline_state
        noise = jax.random.normal(key_noise, (STATE_SIZE,), jnp.float32) * params.noise_scale
        x = params.a @ ps.x + params.b @ action + noise
        steps = state.info["steps"] + 1
        norm = jnp.linalg.norm(x)
        crash = norm > params.bound
        timeout = jnp.logical_and(steps >= params.max_steps, jnp.logical_not(crash))
        reward = -0.1 * norm - jnp.where(crash, params.crash_penalty, 0.0)
        f32 = jnp.float32
        obs = _observe(x, ps.goal, params)
        obs = jnp.where(steps == params.nan_obs_at_step, jnp.nan, obs).astype(f32)
        reward = jnp.where(steps == params.nan_reward_at_step, jnp.nan, reward)
        info = dict(state.info)
        info.update(
            rng=rng,
            steps=steps,
            terminated=crash.astype(f32),
            truncated=timeout.astype(f32),
            success=jnp.zeros((), f32),
            crash=crash.astype(f32),
            timeout=timeout.astype(f32),
        )
        new_ps = AffineState(x=x, goal=ps.goal)
        return state.replace(
            pipeline_state=new_ps,
            obs=obs,
            reward=reward.astype(f32),
            done=jnp.logical_or(crash, timeout).astype(f32),
            info=info,
        )


AFFINE = AffineWorld()
