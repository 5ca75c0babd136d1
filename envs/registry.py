"""`make(name) -> (world, default_params)`: one lookup table for every world."""

from __future__ import annotations

import importlib
from typing import Any

# name -> (module inside rsajax.envs, attribute holding the World[, param overrides])
_WORLDS: dict[str, tuple] = {
    "lunar_lander": ("lunar", "LUNAR_LANDER"),
    "lunar_lander_general": ("lunar", "LUNAR_LANDER_GENERAL"),
    "lunar_reacher": ("lunar", "LUNAR_REACHER"),
    "drone_reacher": ("drone", "DRONE_REACHER"),
    "drone_stabilizer": ("drone", "DRONE_STABILIZER"),
    # The paper's simulator: correct physics plus the reference code's Coriolis error, with
    # which the released drone models were trained (docs/drone.md measures the difference).
    "drone_reacher_paper": ("drone", "DRONE_REACHER", {"coriolis_quirk": 1.0}),
    "drone_stabilizer_paper": ("drone", "DRONE_STABILIZER", {"coriolis_quirk": 1.0}),
    "affine": ("affine", "AFFINE"),  # zero-cost linear test world (envs/affine.py)
}


def names() -> tuple[str, ...]:
    """The names `make` accepts."""
    return tuple(_WORLDS)


def make(name: str) -> tuple[Any, Any]:
    """Return `(world, params)` for a registered world name: its default params, with the
    name's overrides applied for variants such as `drone_reacher_paper`."""
    if name not in _WORLDS:
        raise ValueError(f"unknown world {name!r}; known worlds: {', '.join(_WORLDS)}")
    module_name, attr, *overrides = _WORLDS[name]
    module = importlib.import_module(f"{__package__}.{module_name}")
    world = getattr(module, attr)
    params = world.default_params()
    if overrides:
        params = params.replace(**overrides[0])
    return world, params
