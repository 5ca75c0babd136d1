"""rsajax: Residual Policy Learning for Shared Autonomy, in JAX."""

__version__ = "0.1.0"
