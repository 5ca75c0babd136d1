"""Training env steps per second of constrained residual PPO against the number of envs.

    python benchmarks/bench_train_speed.py --json train.json
    python benchmarks/bench_train_speed.py --config configs/lunar_default.yaml \\
        --n-envs 8,32 --updates 2 --json out.json [--set ppo.rollout_steps=128 ...]

For every config (`--config`, comma-separated or repeated; default the lunar and drone
presets) and env count, it builds the trainer (`rsajax.training.crppo.make_trainer`), compiles a
chunk of `--updates` updates ahead of time (`jax.jit(...).lower(...).compile()`, the
compile time reported apart), runs it once to warm up and then `--repeats` times from
the state it reached, and reports steps/s = updates * n_envs * rollout_steps / median
seconds. The minibatch size is kept when it divides the batch, else the largest divisor
of the batch below it (benchlib.fit_minibatch). Every other setting is the preset's
(`--set` overrides); the warm-up phase is skipped (`ppo.warmup_steps=0`) so the timed
updates train the policy as most of a run does.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import benchlib

CONFIGS = ("configs/lunar_default.yaml", "configs/drone_noisy.yaml")


def bench_config(path: str, n_envs: int, overrides=()):
    """The config at `path` with `n_envs` envs, a fitting minibatch, no warm-up phase."""
    from rsajax import config as config_lib

    path = benchlib.config_path(path)
    # minibatch 1 divides any batch, so this load validates whatever the env count
    base = config_lib.load(path, [*overrides, f"env.n_envs={n_envs}", "ppo.minibatch_size=1"])
    wanted = config_lib.load(path).ppo.minibatch_size
    for item in overrides:  # the last override of the minibatch size wins, as in load
        key, _, value = item.partition("=")
        if key.strip() == "ppo.minibatch_size":
            wanted = int(value)
    batch = n_envs * base.ppo.rollout_steps
    minibatch = benchlib.fit_minibatch(batch, wanted)
    sets = ["ppo.warmup_steps=0", *overrides, f"env.n_envs={n_envs}"]
    return config_lib.load(path, sets + [f"ppo.minibatch_size={minibatch}"])


def prepare(config, updates: int, pilot=None):
    """Compile `updates` training updates of `config` and warm them up.

    Returns (call, row): call() runs one timed chunk and blocks until it is done;
    row(times) is the result row for the seconds measured of such calls. Split so that
    two programs can be timed in alternation (benchlib.interleaved_times)."""
    import jax

    from rsajax.config import derived
    from rsajax.training import crppo

    d = derived(config)
    start = time.perf_counter()
    trainer = crppo.make_trainer(config, pilot)
    state = benchlib.block(trainer.init(jax.random.PRNGKey(config.seed)))
    init_s = time.perf_counter() - start
    start = time.perf_counter()
    compiled = jax.jit(trainer.run_updates, static_argnums=1).lower(state, updates).compile()
    compile_s = time.perf_counter() - start
    box = {"state": state}

    def call():
        box["state"], box["metrics"] = benchlib.block(compiled(box["state"]))

    call()  # warm-up
    steps = updates * d.batch_size
    chunk_flops = benchlib.cost_flops(compiled)

    def row(times) -> dict:
        median = statistics.median(times)
        return {
            "world": config.env.name,
            "pilot": trainer.pilot.name,
            "n_envs": config.env.n_envs,
            "rollout_steps": config.ppo.rollout_steps,
            "minibatch_size": config.ppo.minibatch_size,
            "n_minibatches": d.n_minibatches,
            "epochs": config.ppo.epochs,
            "hidden": list(config.ppo.hidden),
            "updates_timed": updates,
            "steps_per_call": steps,
            "init_s": round(init_s, 3),
            "compile_s": round(compile_s, 3),
            "times_s": [round(t, 4) for t in times],
            "median_s": median,
            "steps_per_s": steps / median,
            # XLA's estimate for the compiled chunk; loops (scans) may be counted once,
            # not per trip: bench_ceiling.py counts per env step from loop-free pieces.
            "flops_per_call_xla": chunk_flops,
            "final_value_loss": float(box["metrics"]["value_loss"][-1]),
        }

    return call, row


def measure(config, updates: int, repeats: int, pilot=None) -> dict:
    """Training env steps/s of `config`: the median of `repeats` warm calls."""
    call, row = prepare(config, updates, pilot)
    return row(benchlib.median_time(call, repeats)[1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", default=None, help="preset(s), comma-separated")
    p.add_argument("--n-envs", default="16,64", help="comma-separated env counts")
    p.add_argument("--updates", type=int, default=1, help="updates per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    if args.updates < 1:
        p.error("--updates must be >= 1")
    configs = [c for arg in (args.config or [",".join(CONFIGS)]) for c in arg.split(",") if c]
    sizes = benchlib.parse_sizes(args.n_envs)
    m = benchlib.machine()
    rows = []
    for path in configs:
        for n in sizes:
            config = bench_config(path, n, args.set)
            r = dict(config=path, **measure(config, args.updates, args.repeats))
            rows.append(r)
            benchlib.write_json(args.json, "train_speed", m, False, overrides=args.set, rows=rows)
            print(
                f"  {path} {n} envs x {r['rollout_steps']}: {r['steps_per_s']:,.0f} steps/s "
                f"(compile {r['compile_s']:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
    print(f"# Training env steps/s, medians of {args.repeats}: {benchlib.machine_line(m)}")
    print(
        benchlib.table(
            ["config", "envs x rollout", "epochs x minibatches", "steps/s", "compile s"],
            [
                (
                    r["config"],
                    f"{r['n_envs']} x {r['rollout_steps']}",
                    f"{r['epochs']} x {r['n_minibatches']}",
                    r["steps_per_s"],
                    r["compile_s"],
                )
                for r in rows
            ],
        )
    )
    benchlib.write_json(
        args.json,
        "train_speed",
        m,
        overrides=args.set,
        updates=args.updates,
        repeats=args.repeats,
        rows=rows,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
