"""The XLA:CPU settings rsajax applies when it is imported.

XLA:CPU runs a compiled program as a sequence of thunks, one call per fused kernel. The
lander's solver is a loop of 180 velocity sweeps and up to 60 position passes, each a
chain of small kernels over the batch, so at the paper's 32 envs a step pays the thunk
calls far more than the arithmetic. XLA:CPU compiles a while loop whose body moves fewer
than `xla_cpu_small_while_loop_byte_threshold` bytes (HloCostAnalysis; 1 kB by default)
into one kernel instead. With the threshold at `SMALL_LOOP_BYTES` the solver's loops at
small batches become such kernels, while the update's loops (a minibatch of network
weights, gradients and Adam moments moves several MB) stay thunk by thunk, where the
matrix products use both cores. Measured on the 2-core AMD EPYC host, 2026-12-18: the
lander world at 32 envs 1.54x, lunar training at 32 x 1024 1.59x; at 4096 envs the
world runs 0.93-1.01x (docs/performance.md).

A hoisted loop is emitted by XLA's older emitter, which cannot emit XLA's YNNPACK
reduction fusions ("UNIMPLEMENTED: Fusion kind not implemented on CPU" when such a
loop is small enough), so those fusions are turned off as well
(`--xla_cpu_experimental_ynn_fusion_type=-reduce`; the reductions are then ordinary
loop fusions, at no measured cost here).

XLA reads these flags when JAX starts its CPU backend, so they are set in `XLA_FLAGS`
on import of `rsajax` (before any computation has run), and each only where the user's
`XLA_FLAGS` does not name that option already. `RSAJAX_XLA_CPU_DEFAULTS=0` leaves
`XLA_FLAGS` untouched. On a GPU the options are inert: XLA passes only options without
the `xla_` prefix on to LLVM, and these two concern the CPU backend.

The one-kernel loops round a few operations differently from the thunk path (the
lander's states after a reset or a step agree within about 2e-5, the angular velocities
the furthest apart); the replay, fidelity, gymnasium and world tests pass either way.
"""

from __future__ import annotations

import os
import shlex
import sys
import warnings

SMALL_LOOP_BYTES = 1_000_000
OPT_OUT = "RSAJAX_XLA_CPU_DEFAULTS"

# (the option's name as it appears in XLA_FLAGS, the flag that sets it)
FLAGS = (
    (
        "xla_backend_extra_options",
        f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}",
    ),
    ("xla_cpu_experimental_ynn_fusion_type", "--xla_cpu_experimental_ynn_fusion_type=-reduce"),
)


def _named(flags: str) -> set[str]:
    """The option names that an XLA_FLAGS string sets ('--name=value' or '--name')."""
    try:
        words = shlex.split(flags)
    except ValueError:  # unbalanced quotes: fall back to whitespace
        words = flags.split()
    return {w[2:].split("=", 1)[0] for w in words if w.startswith("--")}


def defaults_for(xla_flags: str, opt_out: str | None = None) -> str:
    """`xla_flags` with rsajax's flags appended where it does not set their options.

    A pure function of the two environment values (XLA_FLAGS, RSAJAX_XLA_CPU_DEFAULTS)."""
    if opt_out is not None and opt_out.strip().lower() in ("0", "false", "no", "off"):
        return xla_flags
    named = _named(xla_flags)
    added = [flag for option, flag in FLAGS if option not in named]
    return " ".join(part for part in (xla_flags.strip(), *added) if part)


def _backend_started() -> bool:
    # jax not imported yet: nothing has started, and importing it here would only slow
    # down rsajax's own import
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else False


def apply(environ=None) -> str:
    """Set rsajax's XLA:CPU flags in `environ` (os.environ) and return XLA_FLAGS.

    Where JAX's backend already runs, XLA has read its flags: then nothing is changed
    and a RuntimeWarning says so."""
    environ = os.environ if environ is None else environ
    before = environ.get("XLA_FLAGS", "")
    after = defaults_for(before, environ.get(OPT_OUT))
    if after != before:
        if _backend_started():  # XLA has read its flags: changing them now would mislead
            warnings.warn(
                "rsajax was imported after JAX started its backend, so its XLA:CPU flags "
                f"({after[len(before) :].strip()}) apply only in a new process; import "
                f"rsajax first, or set them in XLA_FLAGS yourself ({OPT_OUT}=0 silences "
                "this)",
                RuntimeWarning,
                stacklevel=3,
            )
            return before
        environ["XLA_FLAGS"] = after
    return after
