"""Test-session set-up shared by every test module.

The lunar world's step takes minutes to compile on a 2-core machine, and many tests
compile the same computation (one env's step, a vmapped rollout). JAX's persistent
compilation cache lets every test after the first reuse it, within a run and across
runs on the same machine; its key covers the computation, the jax version and the
flags, so a hit is always the same program. RSAJAX_TEST_JAX_CACHE moves it (or set it
to an empty string to turn it off); the folder used is this host's subfolder of it.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from rsajax.io import compile_cache

# pygame's SDL turns SIGINT and SIGTERM into a window-quit event once it is initialised, so a
# test session that opened a window would ignore `timeout`'s SIGTERM (and end the window
# test it lands in after one frame); with this hint the signals keep their default effect.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

_cache = os.environ.get(
    "RSAJAX_TEST_JAX_CACHE", str(Path.home() / ".cache" / "rsajax" / "jax-test-cache")
)
if _cache:
    # this host's folder under it (rsajax.io.compile_cache), so a home folder shared by
    # several hosts never hands one processor's compiled code to another
    compile_cache.enable(_cache, min_compile_secs=1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# CI runs the property tests on a fixed, derandomised set of examples, so a submission's
# result does not depend on the draw; local runs keep exploring new examples (and keep
# the failures they find in .hypothesis/).
if os.environ.get("CI"):
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, database=None)
    settings.load_profile("ci")
