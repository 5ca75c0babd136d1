"""Env steps per second of the JAX Lunar Lander on CPU, against gymnasium's Box2D.

For each batch size and each solver variant, a jitted lax.scan of `--steps` steps of the
batch's auto-reset step with uniform random actions; compile time is measured apart.
The variants' calls and a gymnasium run of `--gym-steps` steps (LunarLanderContinuous-v3,
one env in a Python loop, random actions, reset on episode end) alternate round by
round (ABBA order), so a shared machine's drift hits them alike; each figure is the
median of `--repeats` rounds, and "x gymnasium" is the median of the rounds' ratios.

Variants (`--variants`, comma-separated):
  exact        the world as the trainer steps it: `batched_autoreset_step` (the finished
               envs reset, a chunk at a time) and `LunarParams()` (the full contact
               sweeps only for envs with contact points); Box2D's outcomes
  plain        the same world without either: `vmap(autoreset_step)` (every env's reset
               computed every step) and `compact_contacts=False` (every env sweeps its
               empty contact slots); what this script measured before 2026-12-18
  closed_form  exact, with the velocity sweeps in closed form where their clamps hold
               (`closed_form_sweeps=True`; not Box2D's outcomes: docs/lunar.md)
  whole        `batched_autoreset_step` resetting the whole batch in steps where any env
               finished (reset_chunk=0), and `compact_contacts=False`: the trainer's
               world before the compaction
  xla          exact, with the solver's loops as XLA loops on any backend
               (`solver_kernel="xla"`; on a CPU this is exact)
  kernel       exact, with the velocity sweeps and position passes as one Pallas kernel
               each (`solver_kernel="pallas"`; GPU only; on a GPU this is exact)

    python benchmarks/bench_lunar_speed.py --sizes 1024,4096 --json out.json
    python benchmarks/bench_lunar_speed.py --sizes 4096 --variants exact,plain,closed_form
    python benchmarks/bench_lunar_speed.py --sizes 32,2048 --variants xla,kernel --gym-steps 0
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402

from rsajax.envs import autoreset_step, lunar  # noqa: E402
from rsajax.envs.core import batched_autoreset_step  # noqa: E402

VARIANTS = {
    "exact": (dict(), "batched"),
    "plain": (dict(compact_contacts=False), "vmap"),
    "closed_form": (dict(closed_form_sweeps=True), "batched"),
    "whole": (dict(compact_contacts=False), "whole"),
    "xla": (dict(solver_kernel="xla"), "batched"),
    "kernel": (dict(solver_kernel="pallas"), "batched"),
}


def compile_variant(n_envs: int, n_steps: int, params, reset: str):
    """(call, compile_s): call() runs one timed scan of n_steps steps and blocks."""
    world = lunar.LUNAR_LANDER

    def step(states, actions):
        if reset == "vmap":
            return jax.vmap(lambda s, a: autoreset_step(world, s, a, params))(states, actions)
        chunk = 0 if reset == "whole" else None  # None: default_reset_chunk
        return batched_autoreset_step(world, states, actions, params, reset_chunk=chunk)

    call, compile_s, _ = compile_rollout(n_envs, n_steps, params, step)
    return call, compile_s


def compile_rollout(n_envs: int, n_steps: int, params, step):
    """(call, compile_s, compiled) for a scan of n_steps calls of step(states, actions)
    on n_envs fresh landers with uniform random actions; call() runs it once and blocks
    (already warmed up), compiled is the program (for its HLO)."""
    world = lunar.LUNAR_LANDER

    def rollout(states, key):
        def body(carry, _):
            states, key = carry
            key, k = jax.random.split(key)
            actions = jax.random.uniform(k, (n_envs, 2), minval=-1.0, maxval=1.0)
            return (step(states, actions), key), None

        (states, key), _ = jax.lax.scan(body, (states, key), None, length=n_steps)
        return states, key

    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    states = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))(keys, params)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = {"states": states, "key": jax.random.PRNGKey(1)}

    def call():
        state["states"], state["key"] = compiled(state["states"], state["key"])
        jax.block_until_ready(state["states"].obs)

    call()  # warm-up: the first call also allocates
    return call, compile_s, compiled


def gymnasium_call(n_steps: int):
    """call() stepping gymnasium's lander n_steps times, or None without gymnasium."""
    try:
        import gymnasium as gym
    except ImportError:
        return None
    env = gym.make("LunarLanderContinuous-v3")
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def call():
        for a in rng.uniform(-1, 1, (n_steps, 2)).astype(np.float32):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()

    call()
    return call


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1024,4096")
    ap.add_argument("--variants", default="exact,plain")
    ap.add_argument("--steps", type=int, default=50, help="env steps per timed scan")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds")
    ap.add_argument("--gym-steps", type=int, default=3000, help="gymnasium steps per round")
    ap.add_argument("--velocity-iterations", type=int, default=None)
    ap.add_argument("--position-iterations", type=int, default=None)
    ap.add_argument("--sweep-unroll", type=int, default=None, help="LunarParams.sweep_unroll")
    ap.add_argument("--position-unroll", type=int, default=None, help="LunarParams.position_unroll")
    ap.add_argument("--kernel-block", type=int, default=None, help="LunarParams.kernel_block")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        raise SystemExit(f"--variants: unknown {unknown}; known: {sorted(VARIANTS)}")
    base = lunar.LunarParams()
    for field, value in (
        ("velocity_iterations", args.velocity_iterations),
        ("contact_iterations", args.velocity_iterations),
        ("position_iterations", args.position_iterations),
        ("sweep_unroll", args.sweep_unroll),
        ("position_unroll", args.position_unroll),
        ("kernel_block", args.kernel_block),
    ):
        if value is not None:
            base = base.replace(**{field: value})
    lunar.validate_params(base)
    m = benchlib.machine()
    gym = gymnasium_call(args.gym_steps) if args.gym_steps > 0 else None
    rows = []
    for n in benchlib.parse_sizes(args.sizes, "--sizes"):
        calls, compile_s = [], {}
        for name in names:
            overrides, reset = VARIANTS[name]
            call, compile_s[name] = compile_variant(n, args.steps, base.replace(**overrides), reset)
            calls.append(call)
            print(f"  {n} envs, {name}: compiled in {compile_s[name]:.0f} s", flush=True)
        times = benchlib.interleaved_times(calls + ([gym] if gym else []), args.repeats)
        gym_rates = [args.gym_steps / t for t in times[-1]] if gym else None
        first = [n * args.steps / t for t in times[0]]
        for i, name in enumerate(names):
            rates = [n * args.steps / t for t in times[i]]
            row = dict(
                n_envs=n,
                variant=name,
                reset=VARIANTS[name][1],
                params=dict(VARIANTS[name][0]),
                steps=args.steps,
                compile_s=compile_s[name],
                steps_per_s=statistics.median(rates),
                times=times[i],
                gym_steps_per_s=statistics.median(gym_rates) if gym else None,
                x_gymnasium=benchlib.paired_ratio(rates, gym_rates) if gym else None,
                x_first_variant=benchlib.paired_ratio(rates, first),
            )
            rows.append(row)
            print(f"  {n} envs, {name}: {row['steps_per_s']:.0f} steps/s", flush=True)
        benchlib.write_json(args.json, "bench_lunar_speed", m, complete=False, rows=rows,
                            solver=_solver(base))  # fmt: skip
    print(
        f"# Lunar Lander env steps/s, {benchlib.machine_line(m)}; medians of {args.repeats} "
        f"alternated rounds; solver {base.velocity_iterations}/{base.position_iterations} "
        f"iterations, sweep_unroll {base.sweep_unroll}"
    )
    print(
        benchlib.table(
            ["envs", "variant", "steps/s", "x gymnasium (paired)", f"x {names[0]}", "compile s"],
            [
                [
                    r["n_envs"],
                    r["variant"],
                    f"{r['steps_per_s']:,.0f}",
                    "-" if r["x_gymnasium"] is None else f"{r['x_gymnasium']:.2f}",
                    f"{r['x_first_variant']:.2f}",
                    f"{r['compile_s']:.0f}",
                ]  # fmt: skip
                for r in rows
            ],
        )
    )
    if rows and rows[0]["gym_steps_per_s"]:
        print(f"gymnasium (1 env, Python loop): {rows[-1]['gym_steps_per_s']:,.0f} steps/s")
    benchlib.write_json(args.json, "bench_lunar_speed", m, rows=rows, solver=_solver(base),
                        dtype=str(jnp.float32))  # fmt: skip


def _solver(p) -> dict:
    return dict(
        velocity_iterations=p.velocity_iterations,
        position_iterations=p.position_iterations,
        sweep_unroll=p.sweep_unroll,
        position_unroll=p.position_unroll,
        kernel_block=p.kernel_block,
    )


if __name__ == "__main__":
    main()
