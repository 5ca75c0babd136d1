"""One rsajax world as a `gymnasium.Env`: numpy float32 in and out, one env, no batch.

    from rsajax.envs.gymnasium_adapter import RsajaxEnv
    env = RsajaxEnv("lunar_lander", render_mode="rgb_array")
    obs, info = env.reset(seed=0)            # obs [observation_size] float32
    obs, reward, terminated, truncated, info = env.step(action)   # action [action_size]

or, through gymnasium's registry (importing this module registers the ids in
`ENV_IDS`; registering writes five entries in a dict and imports no world):

    import gymnasium, rsajax.envs.gymnasium_adapter
    env = gymnasium.make("rsajax/LunarLander-v0")

The world is the pure JAX one of `rsajax.envs.make(name)`: `reset` and `step` are
jitted once per world and process (all instances of a world share the compiled code),
and every call moves one small pytree to the host. This is the path for gymnasium and
Stable-Baselines3 users; training at speed keeps thousands of envs on the device
instead (rsajax.training.crppo). See docs/gymnasium.md.

Seeding: `reset(seed=s)` seeds gymnasium's `np_random`, which draws a base JAX key
[2] uint32; episode k after that seeding starts from `fold_in(base, k)`, so each reset
gets a fresh key and the sequence of episodes is a function of the seed. An unseeded
first reset draws the base key from fresh entropy, as gymnasium's own envs do. The
key of the current episode is `info["episode_key"]` of `reset`: the pure world started
from that key with the same actions gives the same trajectory bit for bit.

Episodes end the world's way: `terminated` by an event of the world (crash, landing,
target reached, coming to rest), `truncated` by its time limit alone (LunarParams.
max_steps, DroneParams.time_limit), never both. No `TimeLimit` wrapper is added.
Actions go to the world unchanged (cast to float32), so NaN and +-inf components are
handled as the world handles them (replaced by 0, then clipped to [-1, 1]).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from . import registry
from . import render as render_module

__all__ = ["RsajaxEnv", "ENV_IDS", "register_envs"]

# gymnasium id -> registry name of the world
ENV_IDS = {
    "rsajax/LunarLander-v0": "lunar_lander",
    "rsajax/LunarLanderGeneral-v0": "lunar_lander_general",
    "rsajax/LunarReacher-v0": "lunar_reacher",
    "rsajax/DroneReacher-v0": "drone_reacher",
    "rsajax/DroneStabilizer-v0": "drone_stabilizer",
}

# info keys of the world's State that stay inside the adapter: the world's own key
# chain, and the finished episode's last obs (the same as the returned obs here)
_PRIVATE_INFO = ("rng", "final_obs")
# observation components with bounds the world guarantees: the lunar legs' contact flags
_BOUNDED_OBS = {"lunar": {6: (0.0, 1.0), 7: (0.0, 1.0)}}


# The world is a static argument: one compiled program per world (and params structure),
# shared by every instance in the process. `episode` is traced, so it never recompiles.
@functools.partial(jax.jit, static_argnums=0)
def _reset(world, base_key, episode, params):
    key = jax.random.fold_in(base_key, episode)
    return key, world.reset(key, params)


@functools.partial(jax.jit, static_argnums=0)
def _step(world, state, action, params):
    return world.step(state, action, params)


def _observation_space(world_name: str, size: int) -> spaces.Box:
    """Unbounded except where the world bounds a component: positions, velocities and
    angles are not clipped by the worlds, so finite bounds would be false."""
    low = np.full((size,), -np.inf, np.float32)
    high = np.full((size,), np.inf, np.float32)
    family = world_name.split("_")[0]
    for i, (lo, hi) in _BOUNDED_OBS.get(family, {}).items():
        low[i], high[i] = lo, hi
    return spaces.Box(low, high, (size,), np.float32)


def _host_info(info: dict) -> dict[str, Any]:
    """The world's info on the host: scalars as Python floats / ints, vectors as
    fresh numpy arrays (never shared between calls)."""
    out = {}
    for k, v in info.items():
        if k in _PRIVATE_INFO:
            continue
        v = np.asarray(v)
        out[k] = v.item() if v.ndim == 0 else np.array(v)
    return out


class RsajaxEnv(gymnasium.Env):
    """The registry world `world_name` as a gymnasium env (see the module docstring).

    observation_space: Box [observation_size] float32, unbounded except the lunar leg
    contact flags [0, 1]; action_space: Box [action_size] float32 in [-1, 1].
    `params` replaces the world's default params (a dataclass of the world's module).
    `render_mode`: None or "rgb_array" (frames [H, W, 3] uint8 from envs/render.py).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}  # one agent step: 1/50 s

    def __init__(
        self,
        world_name: str = "lunar_lander",
        render_mode: str | None = None,
        params: Any = None,
    ):
        if not isinstance(world_name, str):
            raise TypeError(f"world_name must be a str, got {type(world_name).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'"
            )
        if render_mode is not None and not render_module.renderable(world_name):
            raise ValueError(f"world {world_name!r} has no renderer; use render_mode=None")
        self.world, default_params = registry.make(world_name)  # unknown names: ValueError
        self.world_name = world_name
        self.params = default_params if params is None else params
        self.render_mode = render_mode
        self.observation_space = _observation_space(world_name, self.world.observation_size)
        self.action_space = spaces.Box(-1.0, 1.0, (self.world.action_size,), np.float32)
        self._base_key: np.ndarray | None = None  # [2] uint32, drawn at a seeded reset
        self._episode = 0  # resets since the last seeding
        self._state = None  # the world's State of the current episode (on the device)
        self._last_action = np.zeros((self.world.action_size,), np.float32)
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: (obs [observation_size] float32, info). `options` takes no
        keys (an unknown key is an error). info: the world's first-state flags and
        counters, plus "episode_key" [2] uint32, the JAX key the episode started from."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset options {sorted(options)} are not supported (none are)")
        if seed is not None or self._base_key is None:
            self._base_key = self.np_random.integers(0, 2**32, size=2, dtype=np.uint32)
            self._episode = 0
        key, state = _reset(self.world, self._base_key, self._episode, self.params)
        self._episode += 1
        self._state = state
        self._last_action = np.zeros((self.world.action_size,), np.float32)
        self._ended = False
        key, obs, info = jax.device_get((key, state.obs, state.info))
        info = _host_info(info)
        info["episode_key"] = np.array(key)
        return np.array(obs, np.float32), info

    def step(self, action):
        """One agent step (1/50 s): action [action_size] -> (obs, reward, terminated,
        truncated, info); info holds the world's flags (success, crash, timeout, ...)."""
        if self._state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        action = np.asarray(action, np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}, got {action.shape}"
            )
        state = _step(self.world, self._state, action, self.params)
        self._state = state
        self._last_action = action.copy()
        obs, reward, info = jax.device_get((state.obs, state.reward, state.info))
        info = _host_info(info)
        terminated = bool(info["terminated"] > 0.5)
        truncated = bool(info["truncated"] > 0.5)
        self._ended = terminated or truncated
        return np.array(obs, np.float32), float(reward), terminated, truncated, info

    def render(self):
        """The current state as an RGB frame [H, W, 3] uint8 (render_mode "rgb_array"),
        or None when render_mode is None."""
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("render() before reset(): call reset() first")
        return render_module.render(
            self.world_name, self._state, self.params, action=self._last_action
        )

    @property
    def state(self):
        """The world's State of the current episode (a JAX pytree), or None."""
        return self._state


def register_envs() -> None:
    """Register the ids of `ENV_IDS` with gymnasium (idempotent). The world's own time
    limit truncates episodes, so no `max_episode_steps` (no TimeLimit wrapper)."""
    for env_id, world_name in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=f"{__name__}:RsajaxEnv",
                kwargs={"world_name": world_name},
                nondeterministic=False,
            )


register_envs()
