"""The worlds of rsajax, pure JAX (installed as `rsajax.envs`).

Use `rsajax.envs.make(name)`; see `core` for the interface every world follows.
"""

from .core import OUTCOME_KEYS, State, World, autoreset_step, brax_env
from .registry import make, names

__all__ = ["OUTCOME_KEYS", "State", "World", "autoreset_step", "brax_env", "make", "names"]
