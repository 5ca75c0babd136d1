"""rsajax.models.shared_control: the clip-and-step that training, evaluation and play share."""

import jax.numpy as jnp
import numpy as np

from rsajax.models import shared_control


def _echo(state, applied):
    """A world step that returns the action it got (and counts the steps)."""
    return state + 1, applied


def test_the_world_gets_the_clipped_sum():
    pilot_action = jnp.asarray([[0.5, -0.9], [1.0, 0.0]])
    residual = jnp.asarray([[0.8, -0.5], [-0.25, 0.3]])
    (state, seen), applied, finite = shared_control.step(_echo, 0, pilot_action, residual)
    np.testing.assert_allclose(applied, [[1.0, -1.0], [0.75, 0.3]], rtol=1e-6)
    np.testing.assert_array_equal(seen, applied)
    assert state == 1 and bool(jnp.all(finite))


def test_a_nonfinite_action_becomes_zero_only_when_guarded():
    pilot_action = jnp.asarray([[0.5, 0.5], [0.1, 0.2]])
    residual = jnp.asarray([[jnp.nan, 0.0], [0.1, 0.1]])
    _, applied, finite = shared_control.step(_echo, 0, pilot_action, residual, guard_nonfinite=True)
    np.testing.assert_array_equal(finite, [False, True])
    np.testing.assert_allclose(applied, [[0.0, 0.0], [0.2, 0.3]])
    _, unguarded, _ = shared_control.step(_echo, 0, pilot_action, residual)
    assert np.isnan(unguarded[0, 0])


def test_no_copilot_adds_nothing():
    pilot_action = jnp.asarray([[0.3, -0.2]])
    residual = shared_control.copilot_residual(None, (), None, pilot_action, None)
    np.testing.assert_array_equal(residual, np.zeros((1, 2)))
