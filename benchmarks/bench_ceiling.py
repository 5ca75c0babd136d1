"""How close the lunar pipeline runs to its own network cost: the zero-cost-world ceiling.

In one run, on one device:
1. training steps/s of a preset (default configs/lunar_default.yaml) and of its twin on
   the zero-cost affine world (envs/affine.py: a 4x4 matrix step) with everything else
   the same: env count, rollout length, minibatch size and count, epochs, hidden sizes,
   the pilot's surrogate kind; the ratio preset / twin is how much of the ceiling the
   preset reaches. The same for the rollout alone (no update);
2. the FLOPs per env step of training: by hand from the layer sizes (dense layers only:
   2*in*out per sample forward, 3x that for forward+backward), and from XLA's cost
   analysis of loop-free pieces (the rollout's networks on a batch, one minibatch's
   gradient) and of the whole compiled chunk (which may count a scan's body once);
3. the measured rate of a float32 matmul shaped like the update's layers
   ([minibatch, hidden] @ [hidden, hidden]) and of a large one ([1024]^3), each a
   chain of `--matmul-chain` dependent products in one jitted program, so dispatch
   does not count;
   achieved fraction = FLOPs per step * steps/s / matmul rate (the median call's, and
   the fastest call's, which is what the hardware does when a shared CPU lets it).
   XLA's count for the whole chunk is recorded too, but it counts a scan's body once
   (measured: ~2,400 FLOPs per env step where the loop-free pieces give ~1 M).

The twin's copilot reads 8 inputs (affine obs 7 - goal 1 + action 2) where the lander's
reads 32 (31 - 1 + 2), and its pilot has no network where the preset's may: the hand
count is given for both, so the ceiling is the twin's network cost, not the preset's.

    python benchmarks/bench_ceiling.py --json ceiling.json
    python benchmarks/bench_ceiling.py --n-envs 32 --set ppo.rollout_steps=256
    python benchmarks/bench_ceiling.py --n-envs 32,256,1024 --transitions 32768

The preset's and the twin's programs are both compiled before either is timed, and
their timed calls alternate (benchlib.interleaved_times), so a shared machine's drift
within a row hits both; `train_fraction_paired` is the median of the per-round ratios,
`train_fraction_of_ceiling` the ratio of the medians.
"""

from __future__ import annotations

import argparse
import sys
import time

import bench_rollout_speed
import bench_train_speed
import benchlib


def affine_twin(config):
    """The same config on the affine world (no lunar fuel term, the affine expert; the
    solver unroll is a lander setting, so the twin has none)."""
    import dataclasses

    env = dataclasses.replace(config.env, name="affine", fuel_term=False, solver_unroll=1)
    return dataclasses.replace(config, env=env)


def _kernel_macs(tree) -> int:
    """Sum over the dense kernels in a params tree of prod(kernel shape): multiply-adds
    per sample (a stacked [K, in, out] kernel counts all K models, as imitation runs all)."""
    import jax
    import numpy as np

    total = 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if getattr(path[-1], "key", None) == "kernel":
            total += int(np.prod(np.shape(leaf)))
    return total


def _networks(config, pilot=None):
    """(world, pilot, a freshly initialised copilot, family) of a training config."""
    import jax

    from rsajax.models import copilot as cp
    from rsajax.pilots import factory as pilot_factory
    from rsajax.training import spec as train_spec

    world, params = train_spec.make_config_world(config.env)
    if pilot is None:
        pilot = pilot_factory.pilot_from_config(config, params)
    family = cp.world_family(config.env.name)
    copilot = cp.init_copilot(
        jax.random.PRNGKey(0),
        family,
        world.observation_size,
        world.action_size,
        tuple(config.ppo.hidden),
    )
    return world, pilot, copilot, family


def hand_flops(config, pilot=None) -> dict:
    """Dense-layer FLOPs per env step of training, from the layer sizes."""
    from rsajax.models import copilot as cp

    world, pilot, copilot, family = _networks(config, pilot)
    policy_fwd = 2 * _kernel_macs(copilot.policy)
    value_fwd = 2 * _kernel_macs(copilot.value)
    pilot_fwd = 2 * _kernel_macs(pilot.params)
    rollout = policy_fwd + value_fwd + pilot_fwd
    update = config.ppo.epochs * 3 * (policy_fwd + value_fwd)
    n_in = world.observation_size - len(cp.obs_spec(family)[1]) + world.action_size
    return {
        "copilot_inputs": n_in,
        "policy_forward": policy_fwd,
        "value_forward": value_fwd,
        "pilot_forward": pilot_fwd,
        "rollout_per_step": rollout,
        "update_per_step": update,
        "train_per_step": rollout + update,
    }


def xla_flops(config, pilot=None) -> dict:
    """XLA's cost analysis of loop-free pieces, per env step: the rollout's networks on
    a batch of n_envs, and one minibatch's forward+backward of both nets."""
    import jax
    import jax.numpy as jnp

    from rsajax.models import copilot as cp

    world, pilot, copilot, family = _networks(config, pilot)
    n, mb = config.env.n_envs, config.ppo.minibatch_size
    obs_n = jnp.zeros((n, world.observation_size), jnp.float32)
    act_n = jnp.zeros((n, world.action_size), jnp.float32)

    def nets_forward(copilot, obs, action):
        mean, log_std = cp.policy_dist(copilot, obs, action)
        return mean, log_std, cp.value(copilot, obs, action)

    def pilot_forward(obs):
        state = pilot.init(jax.random.PRNGKey(0), n)
        return pilot.act(pilot.params, state, obs, jax.random.PRNGKey(1))[0]

    def nets_grad(nets, obs, action):
        def loss(nets):
            c = copilot.replace(policy=nets["policy"], value=nets["value"])
            mean, log_std, value = nets_forward(c, obs, action)
            return jnp.sum(mean) + jnp.sum(log_std) + jnp.sum(value)

        return jax.grad(loss)(nets)

    def flops(fn, *args):
        return benchlib.cost_flops(jax.jit(fn).lower(*args).compile())

    fwd = flops(nets_forward, copilot, obs_n, act_n)
    pil = flops(pilot_forward, obs_n)
    nets = {"policy": copilot.policy, "value": copilot.value}
    obs_mb = jnp.zeros((mb, world.observation_size), jnp.float32)
    act_mb = jnp.zeros((mb, world.action_size), jnp.float32)
    grad = flops(nets_grad, nets, obs_mb, act_mb)
    if None in (fwd, pil, grad):
        return {"available": False}
    rollout = (fwd + pil) / n
    update = config.ppo.epochs * grad / mb
    return {
        "available": True,
        "nets_forward_per_step": fwd / n,
        "pilot_per_step": pil / n,
        "grad_per_sample": grad / mb,
        "rollout_per_step": rollout,
        "update_per_step": update,
        "train_per_step": rollout + update,
    }


def matmul_rate(m: int, k: int, n: int, chain: int, repeats: int) -> dict:
    """FLOP/s of a float32 [m, k] @ [k, n] matmul, `chain` dependent products in one jit."""
    import jax
    import jax.numpy as jnp

    if k != n:
        raise ValueError("the chained matmul needs a square right factor (k == n)")
    x = jax.random.normal(jax.random.PRNGKey(0), (m, k), jnp.float32)
    # orthogonal w keeps the chain's values bounded without an extra elementwise op
    w, _ = jnp.linalg.qr(jax.random.normal(jax.random.PRNGKey(1), (k, n), jnp.float32))

    def run(x, w):
        # straight-line products, not a loop: XLA:CPU would compile a loop this small as
        # one kernel with naive dot loops (rsajax.xla_cpu), which the update's
        # minibatch loop, moving MBs, never is (measured: 1.7 GFLOP/s that way)
        for _ in range(chain):
            x = x @ w
        return x

    compiled = jax.jit(run).lower(x, w).compile()
    benchlib.block(compiled(x, w))
    median, times = benchlib.median_time(lambda: benchlib.block(compiled(x, w)), repeats)
    flop = 2.0 * m * k * n * chain
    return {
        "shape": [m, k, n],
        "chain": chain,
        "median_s": median,
        "times_s": [round(t, 6) for t in times],
        "flops_per_s": flop / median,
        # the fastest call: what the hardware does when the shared CPU lets it
        "flops_per_s_best": flop / min(times),
    }


def _steps_per_call(row: dict) -> int:
    return row.get("steps_per_call") or row["n_envs"] * row["scan_length"]


def _timed_pair(prepared: dict, repeats: int) -> dict:
    """{name: row} from {name: (call, row)} prepared programs timed in alternation; each
    row also keeps its unrounded seconds under "_seconds" for the paired ratio."""
    names = list(prepared)
    times = benchlib.interleaved_times([prepared[k][0] for k in names], repeats)
    return {k: dict(prepared[k][1](t), _seconds=t) for k, t in zip(names, times, strict=True)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/lunar_default.yaml")
    ap.add_argument("--n-envs", default="32", help="comma-separated env counts")
    ap.add_argument("--updates", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rollout-length", type=int, default=None, help="default: rollout_steps")
    ap.add_argument(
        "--transitions",
        type=int,
        default=None,
        help="hold the update's batch at this many transitions: each env count n gets "
        "ppo.rollout_steps = transitions / n (n must divide it), so the rows compare the "
        "same update collected by more or fewer envs",
    )
    ap.add_argument("--matmul-chain", type=int, default=200)
    ap.add_argument(
        "--skip-rollout",
        action="store_true",
        help="time training only (the rollout-alone programs double a GPU's compile time)",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    sizes = benchlib.parse_sizes(args.n_envs)
    if args.transitions is not None:
        bad = [n for n in sizes if n < 1 or args.transitions % n]
        if args.transitions < 1 or bad:
            ap.error(f"--transitions {args.transitions} is not a multiple of env counts {bad}")
    m = benchlib.machine()
    import jax

    m["jax_default_matmul_precision"] = str(jax.config.jax_default_matmul_precision)

    rows = []
    for n in sizes:
        sets = list(args.set)
        if args.transitions is not None:
            sets.append(f"ppo.rollout_steps={args.transitions // n}")
        preset = bench_train_speed.bench_config(args.config, n, sets)
        twin = affine_twin(preset)
        row = {"n_envs": n, "rollout_steps": preset.ppo.rollout_steps, "config": args.config}
        configs = {"preset": preset, "affine": twin}
        # Both programs are compiled first and their timed calls alternate, so a drift
        # of the shared machine's speed within the row hits both sides alike.
        train = _timed_pair(
            {k: bench_train_speed.prepare(c, args.updates) for k, c in configs.items()},
            args.repeats,
        )
        rollout = {"preset": None, "affine": None}
        if not args.skip_rollout:
            rollout = _timed_pair(
                {
                    k: bench_rollout_speed.prepare(c, args.rollout_length or c.ppo.rollout_steps)
                    for k, c in configs.items()
                },
                args.repeats,
            )
        for name, config in configs.items():
            row[name] = {
                "world": config.env.name,
                "train": train[name],
                "rollout": rollout[name],
                "hand_flops": hand_flops(config),
                "xla_flops": xla_flops(config),
            }
            chunk = train[name]["flops_per_call_xla"]
            row[name]["xla_flops"]["whole_chunk_per_step"] = (
                chunk / train[name]["steps_per_call"] if chunk is not None else None
            )
            r = rollout[name]
            rollout_line = "skipped" if r is None else f"{r['steps_per_s']:,.0f} steps/s"
            print(
                f"  {n} envs {config.env.name}: train {train[name]['steps_per_s']:,.0f} "
                f"steps/s, rollout {rollout_line}",
                file=sys.stderr,
                flush=True,
            )
        for part, timed in (("train", train), ("rollout", rollout)):
            if timed["preset"] is None:
                row[f"{part}_fraction_of_ceiling"] = None
                row[f"{part}_fraction_paired"] = None
                continue
            # ratio of the medians, and the median of the per-round ratios (the same
            # steps per call on both sides, so a ratio of seconds is one of steps/s)
            p, t = timed["preset"], timed["affine"]
            row[f"{part}_fraction_of_ceiling"] = p["steps_per_s"] / t["steps_per_s"]
            t_seconds, p_seconds = t.pop("_seconds"), p.pop("_seconds")
            if _steps_per_call(p) == _steps_per_call(t):
                row[f"{part}_fraction_paired"] = benchlib.paired_ratio(t_seconds, p_seconds)
        rows.append(row)
        benchlib.write_json(args.json, "ceiling", m, False, overrides=args.set, rows=rows)

    mb = preset.ppo.minibatch_size
    hidden = max(preset.ppo.hidden)
    start = time.perf_counter()
    matmuls = {
        "update_layer": matmul_rate(mb, hidden, hidden, args.matmul_chain, args.repeats),
        "large": matmul_rate(1024, 1024, 1024, max(1, args.matmul_chain // 20), args.repeats),
    }
    matmul_s = time.perf_counter() - start
    for row in rows:
        for name in ("preset", "affine"):
            part = row[name]
            sps = part["train"]["steps_per_s"]
            flops = part["hand_flops"]["train_per_step"]
            part["achieved_flops_per_s"] = flops * sps
            part["fraction_of_matmul_rate"] = {
                k: flops * sps / v["flops_per_s"] for k, v in matmuls.items()
            }
            part["fraction_of_best_matmul_rate"] = {
                k: flops * sps / v["flops_per_s_best"] for k, v in matmuls.items()
            }

    print(f"# Ceiling, medians of {args.repeats}: {benchlib.machine_line(m)}")
    print(
        benchlib.table(
            [
                "envs",
                "steps per rollout",
                "world",
                "train steps/s",
                "rollout steps/s",
                "train of ceiling",
                "paired calls",
                "hand FLOP/step",
                "XLA FLOP/step",
                "of layer matmul",
                "of 1024^3 matmul",
            ],
            [
                (
                    r["n_envs"],
                    r["rollout_steps"],
                    r[k]["world"],
                    r[k]["train"]["steps_per_s"],
                    r[k]["rollout"]["steps_per_s"] if r[k]["rollout"] else float("nan"),
                    r["train_fraction_of_ceiling"] if k == "preset" else 1.0,
                    (r["train_fraction_paired"] if k == "preset" else 1.0) or float("nan"),
                    float(r[k]["hand_flops"]["train_per_step"]),
                    float(r[k]["xla_flops"].get("train_per_step", float("nan"))),
                    r[k]["fraction_of_matmul_rate"]["update_layer"],
                    r[k]["fraction_of_matmul_rate"]["large"],
                )
                for r in rows
                for k in ("preset", "affine")
            ],
        )
    )
    for k, v in matmuls.items():
        print(
            f"matmul {k} {v['shape']}: {v['flops_per_s'] / 1e9:.1f} GFLOP/s median, "
            f"{v['flops_per_s_best'] / 1e9:.1f} best"
        )
    benchlib.write_json(
        args.json,
        "ceiling",
        m,
        overrides=args.set,
        updates=args.updates,
        repeats=args.repeats,
        matmul=matmuls,
        matmul_bench_s=matmul_s,
        rows=rows,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
