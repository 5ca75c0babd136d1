"""Float operations of the Lunar Lander's velocity sweeps, from XLA's cost analysis.

    python benchmarks/lunar_op_count.py [--json out.json]

Counts one revolute joint's velocity constraint and one leg manifold's (two points,
friction and the block solver), compiled on scalars, then the velocity sweeps of one
world step at the default iteration counts (every sweep visits 2 joints and 2 legs x
N_SLOTS manifold slots). The position iterations, the narrow phase, continuous collision
and resets come on top, so the figure is a lower bound on a step's arithmetic; it is
the basis of docs/lunar.md's bound on CPU steps/s.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from rsajax.envs import lunar
from rsajax.envs import lunar_physics as physics


def _flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


def count() -> dict:
    x = jnp.float32(0.3)
    v = (x, x)
    k = (x,) * 6
    joint_consts = dict(
        ra=v, rb=v, k=k, limit_state=jnp.int32(1), speed=x, motor_mass=x,
        # formed once per step, outside the sweeps (physics._joint_consts)
        k_factors=physics._solve33_factors(k), k_det22=physics._solve22_det(x, x, x),
    )  # fmt: skip
    joint = _flops(
        lambda *a: physics._s_joint_velocity(*a, block=False),
        v, x, v, x, (x, x, x), x, joint_consts, x, x, x, x, x,
    )  # fmt: skip
    manifold_consts = dict(
        normal=v, tangent=v, rb=(v, v), normal_mass=v, tangent_mass=v, k11=x, k12=x, k22=x,
        nm11=x, nm12=x, nm22=x, block=jnp.bool_(True), count=jnp.int32(2),
    )  # fmt: skip
    manifold = _flops(physics._s_contact_velocity, v, x, manifold_consts, v, v, x, x, x)
    params = lunar.LunarParams()
    sweeps = params.velocity_iterations
    contact_sweeps = min(params.contact_iterations, sweeps)
    slots = 2 * physics.N_SLOTS
    per_step = sweeps * 2 * joint + contact_sweeps * slots * manifold
    return dict(
        joint_velocity_flops=joint,
        manifold_velocity_flops=manifold,
        velocity_iterations=sweeps,
        contact_iterations=contact_sweeps,
        manifold_slots=slots,
        velocity_sweep_flops_per_step=per_step,
        backend=jax.default_backend(),
        jax=jax.__version__,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    c = count()
    print(f"one joint's velocity constraint: {c['joint_velocity_flops']:.0f} flops")
    print(f"one leg manifold's velocity constraint: {c['manifold_velocity_flops']:.0f} flops")
    print(
        f"velocity sweeps of one step ({c['velocity_iterations']} sweeps x 2 joints + "
        f"{c['contact_iterations']} x {c['manifold_slots']} manifold slots): "
        f"{c['velocity_sweep_flops_per_step']:,.0f} flops"
    )
    for rate in (1e4, 1e5, 1.4e6):
        gflops = rate * c["velocity_sweep_flops_per_step"] / 1e9
        print(f"  at {rate:,.0f} env steps/s: {gflops:,.1f} GFLOP/s")
    if args.json:
        Path(args.json).write_text(json.dumps(c, indent=2))


if __name__ == "__main__":
    main()
