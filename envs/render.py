"""`render(world_name, state, params) -> np.ndarray [H, W, 3] uint8` for every world.

Dispatches on the world name: the lunar worlds draw with `render_lunar` (numpy
rasterisation, 600 x 400, no pygame), the drone worlds with `render_drone` (MuJoCo's
renderer). A batched state needs `env_index` (which env to draw).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

import jax
import numpy as np

__all__ = ["render", "render_sequence", "renderable"]

_RENDERERS = {
    "lunar_lander": "render_lunar",
    "lunar_lander_general": "render_lunar",
    "lunar_reacher": "render_lunar",
    "drone_reacher": "render_drone",
    "drone_stabilizer": "render_drone",
}


def _module(world_name: str):
    if world_name not in _RENDERERS:
        raise ValueError(
            f"no renderer for world {world_name!r}; renderable worlds: {', '.join(_RENDERERS)}"
        )
    return importlib.import_module(f"{__package__}.{_RENDERERS[world_name]}")


def renderable(world_name: str) -> bool:
    """Whether `render` can draw this world in this installation."""
    try:
        _module(world_name)
    except (ValueError, ImportError):  # not a world with a renderer, or MuJoCo's missing
        return False
    return True


def render(
    world_name: str, state: Any, params: Any, env_index: int | None = None, **kwargs: Any
) -> np.ndarray:
    """Draw one env of `state` as an RGB frame [H, W, 3] uint8 (lunar: 400 x 600).

    Extra keywords go to the world's renderer (lunar: `action`, the last step's action,
    for the side flame's direction)."""
    module = _module(world_name)
    if "env_index" in inspect.signature(module.render).parameters:
        frame = module.render(state, params, env_index=env_index, **kwargs)
    else:  # a renderer of one env (render_drone): index the batch here
        if env_index is not None:
            state = jax.tree.map(lambda x: np.asarray(x)[env_index], state)
        frame = module.render(state, params)
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
        raise RuntimeError(f"renderer of {world_name!r} returned {frame.dtype} {frame.shape}")
    return frame


def render_sequence(
    world_name: str, states: Any, params: Any, actions: Any = None
) -> list[np.ndarray]:
    """Frames of a state sequence (leaves [T, ...]); `actions` [T, act] are the actions
    that led to each state (the lunar side flame's direction), or None."""
    module = _module(world_name)
    if hasattr(module, "render_sequence"):
        return list(module.render_sequence(states, params, actions))
    count = int(np.asarray(states.obs).shape[0])
    return [render(world_name, states, params, env_index=t) for t in range(count)]
