"""rsajax's XLA:CPU flags (rsajax/xla_cpu.py): what it adds, what it leaves alone, and
that XLA takes them (a small loop compiles to one kernel)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from rsajax import xla_cpu


def test_the_flags_are_appended_to_the_users_own():
    flags = xla_cpu.defaults_for("--xla_cpu_enable_fast_math=false")
    assert flags.startswith("--xla_cpu_enable_fast_math=false ")
    for _, flag in xla_cpu.FLAGS:
        assert flag in flags
    assert f"byte_threshold={xla_cpu.SMALL_LOOP_BYTES}" in flags


def test_an_option_the_user_set_is_left_as_it_is():
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"
    flags = xla_cpu.defaults_for(mine)
    assert flags.count("xla_backend_extra_options") == 1
    assert mine in flags
    assert "--xla_cpu_experimental_ynn_fusion_type=-reduce" in flags
    both = mine + " --xla_cpu_experimental_ynn_fusion_type=+reduce"
    assert xla_cpu.defaults_for(both) == both


@pytest.mark.parametrize("value", ["0", "false", "OFF", " no "])
def test_the_opt_out_leaves_xla_flags_untouched(value):
    assert xla_cpu.defaults_for("", value) == ""
    assert xla_cpu.defaults_for("--xla_dump_to=/tmp/x", value) == "--xla_dump_to=/tmp/x"
    assert xla_cpu.defaults_for("", "1") != ""


def test_apply_sets_the_environment_it_is_given():
    environ = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    if xla_cpu._backend_started():  # the suite has run jax: apply must not pretend
        with pytest.warns(RuntimeWarning, match="new process"):
            assert xla_cpu.apply(environ) == "--xla_dump_to=/tmp/x"
        assert environ == {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    else:
        xla_cpu.apply(environ)
        assert environ["XLA_FLAGS"] == xla_cpu.defaults_for("--xla_dump_to=/tmp/x")


PROBE = textwrap.dedent(
    """
    import os
    import jax
    import jax.numpy as jnp
    import rsajax  # after `import jax`, before any computation: still in time

    def loop(x):
        return jax.lax.fori_loop(0, 50, lambda i, v: jnp.sin(v) * 1.01 + 0.1 * i, x)

    text = jax.jit(loop).lower(jnp.ones(2048)).compile().as_text()
    print(os.environ.get("XLA_FLAGS", ""))
    print("SMALL" if "xla_cpu_small_call" in text else "THUNKS")
    """
)


def _probe(**env):
    # the probe starts from no XLA_FLAGS and no opt-out, whatever this process was given
    environ = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_cpu.OPT_OUT)}
    environ.update(env, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=environ, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


def test_importing_rsajax_makes_a_small_loop_one_kernel():
    flags, kernel = _probe()
    assert flags == xla_cpu.defaults_for("")
    assert kernel == "SMALL"


def test_without_the_defaults_the_loop_runs_thunk_by_thunk():
    # a loop over 2048 floats moves more than XLA's own 1 kB threshold a trip
    flags, kernel = _probe(**{xla_cpu.OPT_OUT: "0"})
    assert flags == ""
    assert kernel == "THUNKS"
