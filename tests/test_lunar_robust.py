"""Bad input: random and extreme action sequences never put NaN into the lunar state.

Hypothesis draws action sequences mixing ordinary values with NaN, +-inf, huge and tiny
numbers; a small batch of envs flies them through several episodes (auto-reset), and
every step must leave a finite state, 0/1 flags, and termination and truncation apart.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rsajax.envs import autoreset_step, lunar  # noqa: E402

N_ENVS, N_STEPS = 4, 60
PARAMS = lunar.LunarParams()
# short episodes so the sequences cross several auto-resets
SHORT = PARAMS.replace(max_steps=25)

SPECIAL = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 1e-30, -1e-38, 0.0, 1.0,
           -1.0, 0.5, -0.5, 0.50001, 3.0]  # fmt: skip
values = st.one_of(st.sampled_from(SPECIAL), st.floats(-2.0, 2.0, width=32))


@functools.cache
def _rollout(world):
    def run(key, actions):
        states = jax.vmap(world.reset, in_axes=(0, None))(jax.random.split(key, N_ENVS), SHORT)

        def body(states, a):
            nxt = jax.vmap(lambda s, x: autoreset_step(world, s, x, SHORT))(states, a)
            leaves = jax.tree.leaves(nxt.pipeline_state)
            finite = jnp.all(
                jnp.stack(
                    [
                        jnp.all(jnp.isfinite(x))
                        for x in leaves
                        if jnp.issubdtype(x.dtype, jnp.floating)
                    ]
                )
            )
            finite = finite & jnp.all(jnp.isfinite(nxt.obs)) & jnp.all(jnp.isfinite(nxt.reward))
            flags = jnp.stack([nxt.info[k] for k in ("terminated", "truncated", "success",
                                                     "crash", "timeout")] + [nxt.done])  # fmt: skip
            return nxt, (finite, flags)

        _, (finite, flags) = jax.lax.scan(body, states, actions)
        return finite, flags

    return jax.jit(run)


# the reacher shares the lander's physics; it runs in the slow suite to keep the default
# suite within its 15 minutes on a slow 2-core host
@pytest.mark.parametrize(
    "world", [lunar.LUNAR_LANDER, pytest.param(lunar.LUNAR_REACHER, marks=pytest.mark.slow)]
)
@settings(max_examples=6, deadline=None, derandomize=True)
@given(data=st.data())
def test_extreme_actions_keep_state_finite(world, data):
    flat = data.draw(st.lists(values, min_size=N_STEPS * N_ENVS * 2, max_size=N_STEPS * N_ENVS * 2))
    actions = np.asarray(flat, np.float32).reshape(N_STEPS, N_ENVS, 2)
    seed = data.draw(st.integers(0, 2**31 - 1))
    finite, flags = _rollout(world)(jax.random.PRNGKey(seed), jnp.asarray(actions))
    finite, flags = np.asarray(finite), np.asarray(flags)
    assert finite.all(), f"non-finite state at steps {np.nonzero(~finite)[0]}"
    assert np.isin(flags, (0.0, 1.0)).all()
    terminated, truncated, success, crash, timeout, done = flags.transpose(1, 0, 2)
    assert not np.any((terminated > 0) & (truncated > 0))
    np.testing.assert_array_equal(done, np.maximum(terminated, truncated))
    assert not np.any((success > 0) & (crash > 0))
    np.testing.assert_array_equal(timeout, truncated)
    assert truncated.sum() > 0, "the short time limit should end some episodes"
