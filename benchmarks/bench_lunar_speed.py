"""Env steps per second of the JAX Lunar Lander on CPU, against gymnasium's Box2D.

For each batch size, a jitted lax.scan of `--steps` steps of `autoreset_step` (vmapped)
with uniform random actions; compile time is measured apart; the figure is the median
of `--repeats` timed runs. In the same run, gymnasium's LunarLanderContinuous-v3 steps
one env in a Python loop (random actions, reset on episode end). The machine may be
shared: medians are reported and the JSON records the load average.

    python benchmarks/bench_lunar_speed.py --sizes 1,16,256,4096,65536 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsajax.envs import autoreset_step, lunar


def bench_jax(n_envs: int, n_steps: int, repeats: int, params) -> dict:
    world = lunar.LUNAR_LANDER

    def rollout(states, key):
        def body(carry, _):
            states, key = carry
            key, k = jax.random.split(key)
            actions = jax.random.uniform(k, (n_envs, 2), minval=-1.0, maxval=1.0)
            states = jax.vmap(lambda s, a: autoreset_step(world, s, a, params))(states, actions)
            return (states, key), None

        (states, key), _ = jax.lax.scan(body, (states, key), None, length=n_steps)
        return states, key

    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    states = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))(keys, params)
    fn = jax.jit(rollout)
    t0 = time.perf_counter()
    compiled = fn.lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    states, key = compiled(states, jax.random.PRNGKey(1))  # warm-up
    jax.block_until_ready(states.obs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        states, key = compiled(states, key)
        jax.block_until_ready(states.obs)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return dict(
        n_envs=n_envs,
        steps=n_steps,
        compile_s=compile_s,
        median_s=med,
        steps_per_s=n_envs * n_steps / med,
        times=times,
    )


def bench_gymnasium(n_steps: int, repeats: int) -> dict | None:
    try:
        import gymnasium as gym
    except ImportError:
        return None
    env = gym.make("LunarLanderContinuous-v3")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        actions = rng.uniform(-1, 1, (n_steps, 2)).astype(np.float32)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return dict(steps=n_steps, median_s=med, steps_per_s=n_steps / med, times=times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,16,256,4096")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--gym-steps", type=int, default=5000)
    ap.add_argument("--velocity-iterations", type=int, default=None)
    ap.add_argument("--position-iterations", type=int, default=None)
    ap.add_argument("--sweep-unroll", type=int, default=None, help="LunarParams.sweep_unroll")
    ap.add_argument("--position-unroll", type=int, default=None, help="LunarParams.position_unroll")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    params = lunar.LunarParams()
    if args.velocity_iterations is not None:
        params = params.replace(velocity_iterations=args.velocity_iterations)
    if args.position_iterations is not None:
        params = params.replace(position_iterations=args.position_iterations)
    if args.sweep_unroll is not None:
        params = params.replace(sweep_unroll=args.sweep_unroll)
    if args.position_unroll is not None:
        params = params.replace(position_unroll=args.position_unroll)
    lunar.validate_params(params)
    load = os.getloadavg()
    gym_row = bench_gymnasium(args.gym_steps, args.repeats)
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        rows.append(bench_jax(n, args.steps, args.repeats, params))
        print(f"  {n} envs: {rows[-1]['steps_per_s']:.0f} steps/s", flush=True)
    gym_sps = gym_row["steps_per_s"] if gym_row else float("nan")
    print(
        f"# Lunar Lander env steps/s on {jax.devices()[0].platform} "
        f"({os.cpu_count()} cores, load average {load[0]:.1f}; medians of {args.repeats}), "
        f"solver {params.velocity_iterations}/{params.position_iterations} iterations, "
        f"sweep_unroll {params.sweep_unroll}, position_unroll {params.position_unroll}"
    )
    print("| envs | steps/s | x gymnasium | compile s |")
    print("|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['n_envs']} | {r['steps_per_s']:.3g} | {r['steps_per_s'] / gym_sps:.1f} | "
            f"{r['compile_s']:.1f} |"
        )
    print(f"| gymnasium (1 env, Python loop) | {gym_sps:.3g} | 1.0 | - |")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                dict(
                    jax=rows,
                    gymnasium=gym_row,
                    loadavg=load,
                    cpu_count=os.cpu_count(),
                    velocity_iterations=params.velocity_iterations,
                    position_iterations=params.position_iterations,
                    sweep_unroll=params.sweep_unroll,
                    position_unroll=params.position_unroll,
                    jnp_dtype=str(jnp.float32),
                ),
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
