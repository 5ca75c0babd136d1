"""Data parallelism of the trainer: its envs split over a 1-D mesh of devices.

Data parallelism is left to GSPMD: the env-batched arrays are constrained to be split
along their env axis over a 1-D mesh ("envs"), everything else (params, optimiser
state, keys, counters) to be replicated. XLA then runs each device's envs locally and
turns the minibatch means (loss, advantage normalisation, metrics) into all-reduces;
the updated params come out identical on every device. With one device (mesh None) no
constraint is added at all, so the single-device program is exactly the unsharded one.
See docs/training.md, "Several devices and hosts".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rsajax.config import ConfigError, check_device_split

__all__ = ["ENV_AXIS", "env_mesh", "over_envs", "replicated", "place"]

ENV_AXIS = "envs"


def env_mesh(config) -> Mesh | None:
    """The mesh of `config.n_devices` devices (0: all of `jax.devices()`) with the one
    axis "envs", or None for a single device. Raises ConfigError when more devices are
    asked for than exist or the envs / minibatches do not split evenly."""

    available = jax.devices()
    n = config.n_devices or len(available)
    if n > len(available):
        raise ConfigError(
            f"n_devices: {n} requested, {len(available)} available ({available[0].platform})"
        )
    check_device_split(config, n)
    if n == 1:
        return None
    return Mesh(np.asarray(available[:n]), (ENV_AXIS,))


def _constrain(mesh: Mesh | None, tree: Any, spec: P) -> Any:
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, spec)
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


def over_envs(mesh: Mesh | None, tree: Any, axis: int = 0) -> Any:
    """Split every leaf of `tree` along `axis` (its env / batch axis) over the mesh."""
    return _constrain(mesh, tree, P(*([None] * axis), ENV_AXIS))


def replicated(mesh: Mesh | None, tree: Any) -> Any:
    """Every leaf of `tree` whole on every device of the mesh."""
    return _constrain(mesh, tree, P())


def place(mesh: Mesh | None, state: Any, env_fields: Sequence[str]) -> Any:
    """A dataclass `state` (a flax struct) with the fields named in `env_fields` (leaves
    [n_envs, ...]) split over the devices and every other field replicated."""
    if mesh is None:
        return state
    batched = {f: over_envs(mesh, getattr(state, f)) for f in env_fields}
    rest = replicated(mesh, state.replace(**{f: None for f in env_fields}))
    return rest.replace(**batched)
