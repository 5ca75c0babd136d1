"""The lander's solver loops as GPU kernels (Pallas), one kernel per loop per batch.

On a GPU the XLA form of `lunar_physics.step` is bound by latency: each of Box2D's 180
velocity sweeps and up to 60 position passes is a trip of a device loop, a chain of
small kernels over a few constraints, so a step of three small bodies costs the card
about what 64k envs cost. Here each loop runs inside one kernel: every program takes a
block of envs (`kernel_block`, one env per GPU thread), loads the constants and the
carried velocities and impulses into registers once, runs every sweep (or pass) there,
and stores the result once.

The kernels run the very functions the XLA path runs (`lunar_physics.
_scalar_sweep_functions`, `_position_pass`): those are written on scalars (every
quantity a 0-d array, vectors as (x, y) tuples), so inside a kernel each scalar becomes
a [block] vector of registers and the same code is straight-line elementwise arithmetic
with the same operations in the same order. What differs is only where the compiler
fuses and contracts them, so a kernel's state equals the XLA path's to float32
rounding.

A solver loop becomes a kernel only under vmap (the batch rule of a `custom_vmap`);
for one env the loop is the XLA path's. With `interpret` the kernel runs through
Pallas's interpreter on any backend: that is how the CPU test suite checks it.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from . import lunar_physics as phys

F32 = jnp.float32

#: `LunarParams.solver_kernel` values: "auto" (the Pallas kernels on a GPU, XLA elsewhere),
#: "xla", "pallas" (the kernels; needs a GPU) and "interpret" (the kernels through
#: Pallas's interpreter, on any backend: slow, for checking them on a CPU).
MODES = ("auto", "xla", "pallas", "interpret")


def check_mode(mode: str) -> None:
    """Raise ValueError naming the problem unless `mode` is one of `MODES`."""
    if mode not in MODES:
        raise ValueError(f"LunarParams.solver_kernel must be one of {MODES}, got {mode!r}")


def kernel_mode(params) -> str | None:
    """How `params` run the solver loops here: None (XLA), "pallas" or "interpret".

    Resolved while tracing: "auto" is "pallas" when the default backend is a GPU."""
    mode = params.solver_kernel
    check_mode(mode)
    if mode == "auto":
        return "pallas" if jax.default_backend() == "gpu" else None
    if mode == "xla":
        return None
    if mode == "pallas" and jax.default_backend() != "gpu":
        raise ValueError(
            "LunarParams.solver_kernel='pallas' needs a GPU backend (this one is "
            f"{jax.default_backend()!r}); use 'interpret' to run the kernels on a CPU"
        )
    return mode


def _call(i, fn, *args):
    """`lunar_physics._segment`'s role inside a kernel: a plain call (a kernel has no
    fusion to bound)."""
    del i
    return fn(*args)


def _kernel_dtype(dt):
    # bool refs are not portable across Pallas backends: carried as int32
    return jnp.int32 if dt == jnp.bool_ else dt


def _to_kernel(x):
    return x.astype(_kernel_dtype(x.dtype))


def _from_kernel(x, dt):
    """A value carried as `_kernel_dtype(dt)` back as dt."""
    return x != 0 if dt == jnp.bool_ else x


def _over_env_blocks(fn, args, n, block, interpret):
    """fn(*args) for n envs, args a tree of [n] leaves, as one pallas_call over blocks.

    fn is written for one env's scalars; inside the kernel each leaf is a [block]
    vector. Padding envs (n rounded up to a block) copy the last env, so they compute
    finite nonsense that is sliced away. Returns fn's output tree, leaves [n]."""
    leaves, treedef = jax.tree.flatten(args)
    for x in leaves:
        if x.shape != (n,):
            raise ValueError(f"a solver kernel's inputs are [n] per-env scalars; got {x.shape}")
    per_env = [jax.ShapeDtypeStruct((), x.dtype) for x in leaves]
    out_struct = jax.eval_shape(lambda *a: fn(*jax.tree.unflatten(treedef, a)), *per_env)
    out_leaves, out_treedef = jax.tree.flatten(out_struct)
    n_pad = block * math.ceil(n / block)
    cols = [_to_kernel(x) for x in leaves]
    if n_pad != n:
        cols = [jnp.pad(x, (0, n_pad - n), mode="edge") for x in cols]
    in_dtypes = [x.dtype for x in leaves]
    out_dtypes = [x.dtype for x in out_leaves]

    def kernel(*refs):
        in_refs, out_refs = refs[: len(cols)], refs[len(cols) :]
        values = [_from_kernel(r[...], dt) for r, dt in zip(in_refs, in_dtypes, strict=True)]
        result = jax.tree.leaves(fn(*jax.tree.unflatten(treedef, values)))
        for r, v in zip(out_refs, result, strict=True):
            r[...] = jnp.broadcast_to(_to_kernel(jnp.asarray(v)), (block,))

    from jax.experimental import pallas as pl

    spec = pl.BlockSpec((block,), lambda i: (i,))
    compiler_params = None
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        # one env per thread: a warp per 32 envs; a kernel this long gains nothing
        # from software pipelining (it loads once and stores once)
        compiler_params = pl_triton.CompilerParams(num_warps=max(1, block // 32), num_stages=1)
    outs = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct((n_pad,), _kernel_dtype(dt)) for dt in out_dtypes],
        grid=(n_pad // block,),
        in_specs=[spec] * len(cols),
        out_specs=[spec] * len(out_leaves),
        compiler_params=compiler_params,
        interpret=interpret,
        name="lunar_solver",
    )(*cols)
    outs = [_from_kernel(o[:n], dt) for o, dt in zip(outs, out_dtypes, strict=True)]
    return jax.tree.unflatten(out_treedef, outs)


def _per_env_kernel(fn, block, interpret):
    """fn for one env (plain JAX); under vmap one kernel over the batch's env blocks.

    fn takes and returns trees of 0-d arrays. The batch rule gives every unbatched leaf
    the batch axis, so a world whose params are shared by all envs still runs one kernel."""
    from jax.custom_batching import custom_vmap

    solve = custom_vmap(fn)

    @solve.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = phys._broadcast_unbatched(axis_size, in_batched, args)
        out = _over_env_blocks(fn, args, axis_size, block, interpret)
        return out, jax.tree.map(lambda _: True, out)

    return solve


def _scalars(tree):
    """Every leaf as a 0-d array (Python numbers included: custom_vmap takes arrays)."""
    return jax.tree.map(lambda x: jnp.asarray(x), tree)


def _kernel_loop(n, body, init):
    # inside a kernel a rolled loop is a loop of the kernel (scf.for on Triton)
    if n == 0:
        return init
    return jax.lax.fori_loop(0, n, body, init)


@functools.cache
def _sweeps_kernel(static, block, interpret):
    block_motor, n_joint_only, n_full, no_contacts, _ = static

    def sweeps(joints, masses, max_motor, mans, friction, carry, contact_impulses):
        joint_sweep, full_sweep = phys._scalar_sweep_functions(
            joints, masses, max_motor, block_motor, mans, friction, segment=_call
        )
        carry = _kernel_loop(n_joint_only, joint_sweep, carry)
        if no_contacts:
            return carry
        bodies, (jimp, motor) = carry
        ni, ti = contact_impulses
        return _kernel_loop(n_full, full_sweep, (bodies, (jimp, motor, ni, ti)))

    return _per_env_kernel(sweeps, block, interpret)


def velocity_sweeps(static, block, interpret, vel, w, impulse, motor_impulse, jc, max_motor,
                    cc, ni, ti, friction):  # fmt: skip
    """`lunar_physics._sequential_sweeps` with its loops in one kernel per batch.

    Same arguments and result: (vel [3, 2], w [3], impulse [2, 3], motor_impulse [2],
    ni, ti [2, 2, 2] or None without contacts)."""
    _, _, _, no_contacts, _ = static
    joints, masses, mans = phys._sweep_consts(jc, cc)
    bodies, jimp, motor = phys._carry_in(vel, w, impulse, motor_impulse)
    contact_impulses = None if no_contacts else (phys._pairs(ni), phys._pairs(ti))
    args = _scalars(
        (joints, masses, max_motor, mans, friction, (bodies, (jimp, motor)), contact_impulses)
    )
    out = _sweeps_kernel(static, block, interpret)(*args)
    if no_contacts:
        bodies, (jimp, motor) = out
        return phys._carry_out(bodies, jimp, motor, None, None)
    bodies, (jimp, motor, ni, ti) = out
    return phys._carry_out(bodies, jimp, motor, ni, ti)


@functools.cache
def _positions_kernel(n, block, interpret):
    def positions(jp, mans, masses, bodies):
        one_pass = phys._position_pass(jp, mans, *masses)
        done = jnp.zeros_like(bodies[0][1], dtype=bool)

        # Box2D's early exit, per block of envs: the loop ends when every env of the
        # block is solved (an env done earlier keeps its bodies: `_position_pass` masks)
        def more(state):
            i, (_, done) = state
            return (i < n) & (jnp.min(done.astype(jnp.int32)) == 0)

        def next_pass(state):
            i, carry = state
            return i + 1, one_pass(i, carry)

        _, (bodies, solved) = jax.lax.while_loop(more, next_pass, (jnp.int32(0), (bodies, done)))
        return bodies, solved

    return _per_env_kernel(positions, block, interpret)


def position_iterations(n, block, interpret, com, ang, jp, mans, ma, ia, mb, ib):
    """`lunar_physics._position_iterations` with its early-exit loop in one kernel per
    batch. com [3, 2], ang [3]; returns com, ang, solved []."""
    if n == 0:
        return com, ang, jnp.zeros((), bool)
    bodies = phys._position_carry_in(com, ang)
    args = _scalars((jp, mans, (ma, ia, mb, ib), bodies))
    bodies, solved = _positions_kernel(int(n), block, interpret)(*args)
    com, ang = phys._position_carry_out(bodies)
    return com, ang, solved
