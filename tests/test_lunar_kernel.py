"""The lander's solver loops as Pallas kernels (`envs/lunar_kernel.py`), checked on a CPU.

The kernels run on a GPU; here they run through Pallas's interpreter
(`solver_kernel="interpret"`), which executes the kernel's own program (the same
per-block code, loops and masks) with XLA:CPU, so the test suite guards the kernel path
without a GPU: the default suite lowers the trainer's step to Triton for a GPU, and the
slow suite (CI runs it) checks that the kernels give the XLA path's states to float32
rounding (here), fly as gymnasium's Box2D flies (tests/test_lunar_gym.py) and land
where the Box2D traces land (tests/test_lunar_replay.py). Every such test has
`gpu_kernel` in its name (`pytest -m "slow or not slow" -k gpu_kernel`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import lunar, lunar_kernel
from rsajax.envs import lunar_physics as phys
from rsajax.envs.core import batched_autoreset_step

LANDER = lunar.LUNAR_LANDER
# fewer sweeps than Box2D's 180 / 60 keep the compiles short; the kernels' code is the
# same for any counts (the full counts are flown by the replay and gymnasium tests)
CHEAP = lunar.LunarParams(velocity_iterations=8, contact_iterations=8, position_iterations=4)


def _near_the_ground(n, seed=7):
    """n reset landers moved over the pad, legs from 3 cm deep to 30 cm above it, falling
    and spinning at random: after one step some have contact points, some legs press
    their joint limits, some are still in the air."""
    states = jax.jit(jax.vmap(LANDER.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(seed), n), CHEAP.replace(solver_kernel="xla")
    )
    ps = states.pipeline_state
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed + 1), 3)
    gap = jnp.linspace(-0.03, 0.3, n)
    leg_bottom = ps.bodies.com[:, 1:, 1] - CHEAP.leg_half_height * jnp.cos(ps.bodies.angle[:, 1:])
    dy = ps.helipad[:, 2] + gap - jnp.min(leg_bottom, axis=1)
    vel = jnp.stack([jax.random.uniform(k1, (n,), minval=-1.0, maxval=1.0),
                     jax.random.uniform(k2, (n,), minval=-3.0, maxval=0.0)], -1)  # fmt: skip
    # legs turned up to 0.6 rad off their reset angles: some past their joint limits
    turn = jax.random.uniform(k3, (n, 2), minval=-0.6, maxval=0.6)
    bodies = ps.bodies.replace(
        com=ps.bodies.com + jnp.stack([jnp.zeros(n), dy], -1)[:, None, :],
        angle=ps.bodies.angle.at[:, 1:].add(turn),
        vel=jnp.broadcast_to(vel[:, None, :], (n, 3, 2)),
        angvel=jax.random.uniform(k2, (n, 3), minval=-2.0, maxval=2.0),
    )
    return ps.replace(bodies=bodies)


def _physics_step(mode):
    params = CHEAP.replace(solver_kernel=mode)
    return jax.jit(jax.vmap(lambda b, m, t: phys.step(b, m, t, params)))


# Float32 rounding, as it shows in each leaf: 1e-5 everywhere but the angular
# velocities, where the legs' inertia (0.0018) turns an impulse's rounding (about 1e-8,
# accumulated over up to 180 sweeps whose order of operations the two compilers fuse
# differently) into up to about 1e-4 rad/s; 1.7e-5 was seen after the reset's 100 sweeps.
ATOL = 1e-5
ATOL_ANGVEL = 1e-4


def _assert_same(x_tree, y_tree):
    """Float leaves within float32 rounding, integer and boolean leaves equal."""
    flat = jax.tree_util.tree_flatten_with_path(x_tree)[0]
    for (path, x), y in zip(flat, jax.tree.leaves(y_tree), strict=True):
        x, y, name = np.asarray(x), np.asarray(y), jax.tree_util.keystr(path)
        if np.issubdtype(x.dtype, np.floating):
            atol = ATOL_ANGVEL if name.endswith("angvel") else ATOL
            np.testing.assert_allclose(y, x, rtol=1e-5, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(y, x, err_msg=name)


# slow: the interpreted kernels compile for about 2 min on 2 cores; the default suite
# lowers them for a GPU (below), and CI's slow step runs these
@pytest.mark.slow
def test_gpu_kernel_step_equals_the_xla_step_on_random_states():
    """One physics step from the same states: every float leaf within float32 rounding,
    every integer and boolean leaf (contact segments and feature ids, limit states,
    begin/end-contact flags, sleep) equal, for landers with contact points, legs at
    their limits and landers in the air alike."""
    n = 48
    ps = _near_the_ground(n)
    out = {m: _physics_step(m)(ps.bodies, ps.memory, ps.terrain) for m in ("xla", "interpret")}
    mem = out["xla"][1]
    touching = np.any(np.asarray(mem.contact_segment) >= 0, axis=(1, 2))
    assert 0 < touching.sum() < n, "the states should hold landers on and off the ground"
    assert np.any(np.asarray(mem.limit_state) != phys.LIMIT_INACTIVE)
    assert np.any(np.abs(np.asarray(mem.normal_impulse)) > 0), "no contact impulse was solved"
    _assert_same(out["xla"], out["interpret"])


@pytest.mark.slow
def test_gpu_kernel_reset_equals_the_xla_reset():
    """The reset's own step (joints only, high above the terrain: Box2D's 100 / 60
    iterations) through the kernels gives the XLA path's fresh states."""
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    fresh = {
        m: jax.jit(jax.vmap(LANDER.reset, in_axes=(0, None)))(
            keys, lunar.LunarParams(solver_kernel=m)
        )
        for m in ("xla", "interpret")
    }
    _assert_same(fresh["xla"], fresh["interpret"])


def _lowered_for_a_gpu(monkeypatch, fn, *args):
    """fn's program as StableHLO for CUDA, traced as on a GPU (jax.default_backend()
    is what the world reads to pick its GPU path): Pallas lowers each kernel to Triton
    here, so an operation Triton cannot take fails on this CPU."""
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    return jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def test_gpu_kernel_lowers_to_triton_for_the_trainers_step(monkeypatch):
    """The auto-reset step the trainer runs, as a GPU would get it: four Pallas kernels
    (velocity sweeps and position passes, for the step and for the reset's own step)
    and, of Box2D's solver loops, only the continuous collision's short ones (3 loops of
    2-4 trips) left as device loops."""
    n = 64
    states = jax.jit(jax.vmap(LANDER.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), n), lunar.LunarParams()
    )
    text = _lowered_for_a_gpu(
        monkeypatch,
        lambda s, a: batched_autoreset_step(LANDER, s, a, lunar.LunarParams()),
        states,
        jnp.zeros((n, 2), jnp.float32),
    )
    assert text.count("__gpu$xla.gpu.triton") == 4
    assert text.count('name = "lunar_solver"') == 4
    assert text.count("stablehlo.while") <= 3


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(solver_kernel="cuda"), "solver_kernel"),
        (dict(kernel_block=48), "kernel_block"),
        (dict(kernel_block=0), "kernel_block"),
    ],
)
def test_gpu_kernel_settings_are_checked(change, message):
    with pytest.raises(ValueError, match=message):
        lunar.validate_params(lunar.LunarParams(**change))


def test_gpu_kernel_forced_on_a_cpu_names_the_problem():
    if jax.default_backend() == "gpu":
        pytest.skip("this machine has a GPU")
    with pytest.raises(ValueError, match="needs a GPU backend.*interpret"):
        lunar_kernel.kernel_mode(lunar.LunarParams(solver_kernel="pallas"))
    assert lunar_kernel.kernel_mode(lunar.LunarParams()) is None  # auto: XLA on a CPU
    assert lunar_kernel.kernel_mode(lunar.LunarParams(solver_kernel="interpret")) == "interpret"
