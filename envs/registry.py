"""`make(name) -> (world, default_params)`: one lookup table for every world."""

from __future__ import annotations

import importlib
from typing import Any

# name -> (module inside rsajax.envs, attribute holding the World)
_WORLDS: dict[str, tuple[str, str]] = {
    "lunar_lander": ("lunar", "LUNAR_LANDER"),
    "lunar_lander_general": ("lunar", "LUNAR_LANDER_GENERAL"),
    "lunar_reacher": ("lunar", "LUNAR_REACHER"),
    "drone_reacher": ("drone", "DRONE_REACHER"),
    "drone_stabilizer": ("drone", "DRONE_STABILIZER"),
    "affine": ("affine", "AFFINE"),  # zero-cost linear test world (envs/affine.py)
}


def names() -> tuple[str, ...]:
    """The names `make` accepts."""
    return tuple(_WORLDS)


def make(name: str) -> tuple[Any, Any]:
    """Return `(world, world.default_params())` for a registered world name."""
    if name not in _WORLDS:
        raise ValueError(f"unknown world {name!r}; known worlds: {', '.join(_WORLDS)}")
    module_name, attr = _WORLDS[name]
    module = importlib.import_module(f"{__package__}.{module_name}")
    world = getattr(module, attr)
    return world, world.default_params()
