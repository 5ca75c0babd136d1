"""World env steps per second against the number of envs (no networks, no learning).

For each world and env count: one jitted `lax.scan` of the trainer's own batched
auto-reset step (`rsajax.envs.core.batched_autoreset_step`, resets computed only in steps
where some env finished) under uniform random actions in [-1, 1]. The scan runs
`--env-steps / n_envs` steps (clipped to [--min-length, --max-length]), so every call
does about the same work. Compilation is timed apart; the figure is the median of
`--repeats` calls. Runs on whatever device JAX sees (CPU here, the GPU on a lent machine).

    python benchmarks/bench_world_speed.py --json world.json
    python benchmarks/bench_world_speed.py --worlds lunar_lander --n-envs 1,64,4096

The older single-world scripts answer narrower questions: bench_lunar_speed.py (the
lander against gymnasium's Box2D, solver iterations) and bench_drone_speed.py (MJX
against the plain-JAX reference step).
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib

WORLDS = ("lunar_lander", "lunar_reacher", "drone_reacher")


def scan_length(n_envs: int, env_steps: int, lo: int, hi: int) -> int:
    return int(min(hi, max(lo, env_steps // n_envs)))


def measure(world_name: str, n_envs: int, length: int, repeats: int) -> dict:
    import jax

    from rsajax.envs import make
    from rsajax.envs.core import batched_autoreset_step

    world, params = make(world_name)
    act = world.action_size

    def run(states, key):
        def body(carry, _):
            states, key = carry
            key, k = jax.random.split(key)
            actions = jax.random.uniform(k, (n_envs, act), minval=-1.0, maxval=1.0)
            states = batched_autoreset_step(world, states, actions, params)
            return (states, key), states.done.sum()

        (states, key), dones = jax.lax.scan(body, (states, key), None, length=length)
        return states, key, dones.sum()

    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    states = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))(keys, params)
    # the auto-reset step adds the finished episode's last obs; give the carry that leaf
    states = states.replace(info={**states.info, "final_obs": states.obs})
    start = time.perf_counter()
    compiled = jax.jit(run).lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - start
    carry = list(compiled(states, jax.random.PRNGKey(1)))  # warm-up
    benchlib.block(carry)

    def call():
        carry[:] = compiled(carry[0], carry[1])
        benchlib.block(carry)

    median, times = benchlib.median_time(call, repeats)
    return benchlib.scan_speed_row(
        world_name, n_envs, length, compile_s, median, times,
        episodes_ended_last_call=int(carry[2]),
    )  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default=",".join(WORLDS), help="registry names, comma-separated")
    ap.add_argument("--n-envs", default="16,256,2048")
    ap.add_argument("--env-steps", type=int, default=1 << 15, help="env steps per timed call")
    ap.add_argument("--min-length", type=int, default=10)
    ap.add_argument("--max-length", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    sizes = benchlib.parse_sizes(args.n_envs)

    from rsajax.envs import names

    worlds = [w for w in args.worlds.split(",") if w]
    unknown = [w for w in worlds if w not in names()]
    if unknown:
        ap.error(f"--worlds: unknown {unknown}; known: {', '.join(names())}")
    m = benchlib.machine()
    rows = []
    for w in worlds:
        for n in sizes:
            length = scan_length(n, args.env_steps, args.min_length, args.max_length)
            rows.append(measure(w, n, length, args.repeats))
            benchlib.write_json(args.json, "world_speed", m, False, repeats=args.repeats, rows=rows)
            r = rows[-1]
            print(
                f"  {w} {n} envs: {r['steps_per_s']:,.0f} steps/s (compile {r['compile_s']:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
    print(f"# World env steps/s, medians of {args.repeats}: {benchlib.machine_line(m)}")
    print(
        benchlib.table(
            ["world", "envs", "scan length", "steps/s", "compile s"],
            [
                (r["world"], r["n_envs"], r["scan_length"], r["steps_per_s"], r["compile_s"])
                for r in rows
            ],
        )
    )
    benchlib.write_json(args.json, "world_speed", m, repeats=args.repeats, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
