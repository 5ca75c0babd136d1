"""A sweep's runs in one vmapped call against the same runs trained one at a time.

    python benchmarks/bench_sweep_speed.py --json sweep.json
    python benchmarks/bench_sweep_speed.py --config configs/sweep_lunar_3x3.yaml \\
        --set ppo.rollout_steps=64 --updates 1 --repeats 3 --json out.json

For the sweep file (`rsajax.sweep`; default configs/sweep_lunar_3x3.yaml, the paper's
three lunar copilots x three seeds), it compiles ahead of time and times (medians of
`--repeats` calls after a warm-up call) one chunk of `--updates` updates of

- the whole sweep vmapped (`rsajax.training.sweep.make_sweep_trainer`), and
- each distinct member preset alone (`rsajax.training.crppo.make_trainer`, its first seed; only
  the first `--alone` presets when given, where compiling each is costly),

and reports env steps/s summed over runs, and the ratio sweep / alone (mean of the
members' alone rates): how much faster k runs go in one call than in k calls one after
another on this machine. `--set` applies to every run (e.g. a shorter rollout to keep a
CPU measurement short); the warm-up phase is skipped (`ppo.warmup_steps=0`).
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib

SWEEP = "configs/sweep_lunar_3x3.yaml"


def _time_chunk(run_updates, state, updates: int, repeats: int) -> dict:
    import jax

    start = time.perf_counter()
    compiled = jax.jit(run_updates, static_argnums=1).lower(state, updates).compile()
    compile_s = time.perf_counter() - start
    box = {"state": state}

    def call():
        box["state"], _ = benchlib.block(compiled(box["state"]))

    call()  # warm-up
    median, times = benchlib.median_time(call, repeats)
    return {"compile_s": round(compile_s, 3), "times_s": [round(t, 4) for t in times],
            "median_s": median}  # fmt: skip


def main(argv=None) -> int:
    import jax

    from rsajax import config as config_lib
    from rsajax.training import crppo
    from rsajax.training import sweep as sweep_lib

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=SWEEP, help=f"sweep file (default {SWEEP})")
    p.add_argument("--updates", type=int, default=1, help="updates per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--alone", type=int, default=0, help="time only the first N presets alone (0: all)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    if args.updates < 1:
        p.error("--updates must be >= 1")
    overrides = ["ppo.warmup_steps=0", *args.set]
    _, runs = config_lib.load_sweep(benchlib.config_path(args.config), overrides)
    m = benchlib.machine()
    batch = config_lib.derived(runs[0][1]).batch_size
    steps_one = args.updates * batch

    trainer = sweep_lib.make_sweep_trainer(runs)
    state = benchlib.block(trainer.init(trainer.keys()))
    swept = _time_chunk(trainer.run_updates, state, args.updates, args.repeats)
    swept_rate = steps_one * len(runs) / swept["median_s"]
    print(f"  sweep of {len(runs)}: {swept_rate:,.0f} steps/s", file=sys.stderr, flush=True)

    alone = []
    seen = set()
    for name, config in runs:
        preset = name.rsplit("_s", 1)[0]
        if preset in seen or (args.alone and len(seen) >= args.alone):
            continue
        seen.add(preset)
        single = crppo.make_trainer(config)
        single_state = benchlib.block(single.init(jax.random.PRNGKey(config.seed)))
        r = _time_chunk(single.run_updates, single_state, args.updates, args.repeats)
        r.update(run=name, steps_per_s=steps_one / r["median_s"])
        alone.append(r)
        print(f"  {name} alone: {r['steps_per_s']:,.0f} steps/s", file=sys.stderr, flush=True)
    alone_rate = sum(r["steps_per_s"] for r in alone) / len(alone)
    ratio = swept_rate / alone_rate
    c = runs[0][1]
    print(f"# One vmapped sweep vs runs one at a time: {benchlib.machine_line(m)}")
    print(
        benchlib.table(
            ["what", "runs", "envs x rollout per run", "steps/s (all runs)", "compile s"],
            [
                (
                    "sweep, one call",
                    len(runs),
                    f"{c.env.n_envs} x {c.ppo.rollout_steps}",
                    swept_rate,
                    swept["compile_s"],
                )
            ]
            + [
                (
                    f"{r['run']} alone",
                    1,
                    f"{c.env.n_envs} x {c.ppo.rollout_steps}",
                    r["steps_per_s"],
                    r["compile_s"],
                )
                for r in alone
            ],
        )  # fmt: skip
    )
    print(f"sweep / alone (mean of the members alone): {ratio:.2f}x")
    benchlib.write_json(
        args.json,
        "sweep_speed",
        m,
        overrides=overrides,
        sweep_file=args.config,
        runs=[name for name, _ in runs],
        updates_timed=args.updates,
        steps_per_run_per_call=steps_one,
        sweep=dict(swept, steps_per_s=swept_rate),
        alone=alone,
        ratio_sweep_to_alone=ratio,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
