"""Training throughput of constrained residual PPO: env steps per second, compilation apart.

    python benchmarks/bench_train_speed.py --config configs/lunar_default.yaml \\
        --n-envs 8,32 --updates 2 --json out.json [--set ppo.rollout_steps=128 ...]

For every env count it builds the trainer, runs one chunk of `--updates` updates (compile
+ run), then the same chunk again from the resulting state (run only, timed), and
reports steps/s = updates * n_envs * rollout_steps / seconds of the second call. The
minibatch size is kept when it divides the batch, else set to batch / (batch //
minibatch). Prints a table and writes JSON (machine, versions, config, figures).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time


def measure(config, updates: int) -> dict:
    import jax

    from rsajax import crppo
    from rsajax.config import derived

    d = derived(config)
    t0 = time.perf_counter()
    trainer = crppo.make_trainer(config)
    state = trainer.init(jax.random.PRNGKey(config.seed))
    jax.block_until_ready(state)
    t1 = time.perf_counter()
    state, metrics = trainer.run_chunk(state, updates)
    jax.block_until_ready((state, metrics))
    t2 = time.perf_counter()
    state, metrics = trainer.run_chunk(state, updates)
    jax.block_until_ready((state, metrics))
    t3 = time.perf_counter()
    steps = updates * d.batch_size
    run_s = t3 - t2
    return {
        "n_envs": config.env.n_envs,
        "rollout_steps": config.ppo.rollout_steps,
        "minibatch_size": config.ppo.minibatch_size,
        "epochs": config.ppo.epochs,
        "updates_timed": updates,
        "steps_timed": steps,
        "init_s": round(t1 - t0, 3),
        "compile_and_first_chunk_s": round(t2 - t1, 3),
        "compile_s_estimate": round((t2 - t1) - run_s, 3),
        "run_s": round(run_s, 3),
        "steps_per_s": round(steps / run_s, 1),
        "final_value_loss": float(metrics["value_loss"][-1]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/lunar_default.yaml")
    p.add_argument("--n-envs", default="8,32", help="comma-separated env counts")
    p.add_argument("--updates", type=int, default=2, help="updates per timed chunk")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)

    import jax

    from rsajax import config as config_lib

    results = []
    for n_envs in [int(x) for x in args.n_envs.split(",")]:
        base = config_lib.load(args.config, args.set)
        wanted = base.ppo.minibatch_size
        batch = n_envs * base.ppo.rollout_steps
        minibatch = wanted if batch % wanted == 0 else batch // max(1, batch // wanted)
        while batch % minibatch:
            minibatch -= 1
        config = config_lib.load(
            args.config, args.set + [f"env.n_envs={n_envs}", f"ppo.minibatch_size={minibatch}"]
        )
        r = measure(config, args.updates)
        results.append(r)
        print(
            f"n_envs {r['n_envs']:>5}  batch {batch:>7}  compile ~{r['compile_s_estimate']:7.1f} s"
            f"  run {r['run_s']:7.2f} s  {r['steps_per_s']:>10,.0f} steps/s",
            flush=True,
        )
    out = {
        "benchmark": "train_speed",
        "config": args.config,
        "overrides": args.set,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "jax_backend": jax.default_backend(),
            "devices": [str(dev) for dev in jax.devices()],
        },
        "versions": {"jax": jax.__version__, "python": sys.version.split()[0]},
        "results": results,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
