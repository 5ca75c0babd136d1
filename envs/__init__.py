"""The worlds of rsajax, pure JAX (installed as `rsajax.envs`).

Use `rsajax.envs.make(name)`; see `core` for the interface every world follows.
"""

from .core import OUTCOME_KEYS, BraxAdapter, State, World, autoreset_step
from .registry import make, names

__all__ = ["OUTCOME_KEYS", "BraxAdapter", "State", "World", "autoreset_step", "make", "names"]
