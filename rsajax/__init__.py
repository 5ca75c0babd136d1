"""rsajax: Residual Policy Learning for Shared Autonomy, in JAX."""

from rsajax import xla_cpu as _xla_cpu

# before anything starts JAX's backend, which reads XLA_FLAGS once (rsajax/xla_cpu.py)
_xla_cpu.apply()

__version__ = "0.1.0"
