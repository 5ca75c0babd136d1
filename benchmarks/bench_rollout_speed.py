"""Rollout env steps per second (world + pilot + copilot, no update) against the number of envs.

One rollout step is what the trainer does between updates: the copilot's policy and
value nets on (normalised obs, pilot action), a Gaussian draw of the residual, the
world's batched auto-reset step, the reward (with the lunar fuel term), the truncation
bootstrap value where an episode was cut, the pilot's reset and its next action. The
step here is written from `rsajax.training.crppo`'s rollout (which is a closure inside the
trainer and not importable); tests/test_benchmarks.py checks that it yields the
trainer's own rollout values.

For each config and env count: one jitted `lax.scan` of `--length` steps (default:
`--env-steps / n_envs`, clipped), compiled apart, median of `--repeats` calls.
The pilot and world are the config's (`pilot_factory.pilot_from_config`), the copilot a fresh one.

    python benchmarks/bench_rollout_speed.py --json rollout.json
    python benchmarks/bench_rollout_speed.py --configs configs/affine_test.yaml --n-envs 8
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time

import benchlib

CONFIGS = ("configs/lunar_default.yaml", "configs/drone_noisy.yaml")


def make_rollout(config, pilot=None):
    """(init(key) -> carry, run(carry, key, length) -> (carry, summary)) for a config.

    carry = (copilot, env_state, pilot_state, pilot_action); run is pure and jittable
    with `length` static. summary is a dict of scalars that depend on every step (so
    no step is dead code): the sums of reward, value and log-probability."""
    import jax
    import jax.numpy as jnp

    from rsajax.envs import core
    from rsajax.models import copilot as cp
    from rsajax.models.networks import gaussian_log_prob, gaussian_sample
    from rsajax.pilots import factory as pilot_factory
    from rsajax.pilots import surrogates as pilots
    from rsajax.training import losses
    from rsajax.training import spec as train_spec

    world, params = train_spec.make_config_world(config.env)  # as the trainer steps it
    family = cp.world_family(config.env.name)
    if pilot is None:
        pilot = pilot_factory.pilot_from_config(config, params)
    n_envs, fuel = config.env.n_envs, config.env.fuel_term
    hidden = tuple(config.ppo.hidden)

    def init(key):
        # the trainer's split (crppo.make_trainer's init), so the same key gives the same
        # first state and the rollout can be checked against the trainer's
        _, k_cop, k_env, k_pinit, k_pact = jax.random.split(key, 5)
        copilot = cp.init_copilot(k_cop, family, world.observation_size, world.action_size, hidden)
        env_state = core.make_reset_pool(world, params, k_env, n_envs)
        env_state = env_state.replace(info={**env_state.info, "final_obs": env_state.obs})
        pilot_state = pilot.init(k_pinit, n_envs)
        pilot_action, pilot_state = pilot.act(pilot.params, pilot_state, env_state.obs, k_pact)
        return copilot, env_state, pilot_state, pilot_action.astype(jnp.float32)

    pool_size = config.env.reset_pool

    def one_step(carry, key, pool=None):
        (copilot, env_state, pilot_state, pilot_action), pool_used = carry
        k_res, k_pilot, k_reset, k_trunc = jax.random.split(key, 4)
        obs = env_state.obs
        mean, log_std = cp.policy_dist(copilot, obs, pilot_action)
        raw = gaussian_sample(k_res, mean, log_std)
        log_prob = gaussian_log_prob(raw, mean, log_std)
        value = cp.value(copilot, obs, pilot_action)
        residual = jnp.clip(raw, -cp.RESIDUAL_LIMIT, cp.RESIDUAL_LIMIT)
        applied = cp.apply_residual(pilot_action, residual)
        if pool_size:  # env.reset_pool, as the trainer's rollout does it
            stepped, pool_used = core.pooled_autoreset_step(
                world, env_state, applied, params, pool, pool_used
            )
        else:
            stepped = core.batched_autoreset_step(world, env_state, applied, params)
        reward = stepped.reward
        if fuel:
            reward = reward + train_spec.fuel_term(applied, pilot_action)
        truncated = stepped.info["truncated"]

        def truncation_values(_):
            final_obs = stepped.info["final_obs"]
            final_action, _ = pilot.act(pilot.params, pilot_state, final_obs, k_trunc)
            return cp.value(copilot, final_obs, final_action) * truncated

        trunc_value = jax.lax.cond(
            jnp.any(truncated > 0.5), truncation_values, lambda _: jnp.zeros_like(value), None
        )
        pilot_state = pilots.reset_done(pilot, pilot_state, stepped.done, k_reset)
        next_action, pilot_state = pilot.act(pilot.params, pilot_state, stepped.obs, k_pilot)
        out = (
            jnp.sum(reward),
            jnp.sum(value + trunc_value),
            jnp.sum(log_prob),
            jnp.sum(losses.safe_norm(residual)),
        )
        return ((copilot, stepped, pilot_state, next_action.astype(jnp.float32)), pool_used), out

    def run(carry, key, length: int):
        pool = None
        if pool_size:  # made per call, as the trainer makes one per rollout
            key, k_pool = jax.random.split(key)
            pool = core.make_reset_pool(world, params, k_pool, pool_size)
        carry, sums = jax.lax.scan(
            functools.partial(one_step, pool=pool),
            (carry, jnp.zeros((), jnp.int32)),
            jax.random.split(key, length),
        )
        carry = carry[0]
        names = ("reward", "value", "log_prob", "residual_norm")
        return carry, {k: jnp.sum(v) for k, v in zip(names, sums, strict=True)}

    return init, run


def prepare(config, length: int, pilot=None):
    """Compile a `length`-step rollout of `config` and warm it up; (call, row) as in
    bench_train_speed.prepare."""
    import jax

    init, run = make_rollout(config, pilot)
    carry = jax.jit(init)(jax.random.PRNGKey(config.seed))
    benchlib.block(carry)
    start = time.perf_counter()
    compiled = jax.jit(run, static_argnums=2).lower(carry, jax.random.PRNGKey(1), length).compile()
    compile_s = time.perf_counter() - start
    state = {"carry": carry, "key": jax.random.PRNGKey(1)}

    def call():
        state["key"], k = jax.random.split(state["key"])
        state["carry"], state["summary"] = compiled(state["carry"], k)
        benchlib.block(state["summary"])

    call()  # warm-up
    flops = benchlib.cost_flops(compiled)

    def row(times) -> dict:
        return benchlib.scan_speed_row(
            config.env.name, config.env.n_envs, length, compile_s, statistics.median(times),
            times, flops_per_call_xla=flops,
        )  # fmt: skip

    return call, row


def measure(config, length: int, repeats: int, pilot=None) -> dict:
    """Rollout env steps/s of `config`: the median of `repeats` warm calls."""
    call, row = prepare(config, length, pilot)
    return row(benchlib.median_time(call, repeats)[1])


def load_config(path: str, n_envs: int, overrides=()):
    from rsajax import config as config_lib

    return config_lib.load(benchlib.config_path(path), list(overrides) + [f"env.n_envs={n_envs}"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--n-envs", default="16,256,2048")
    ap.add_argument("--env-steps", type=int, default=1 << 15, help="env steps per timed call")
    ap.add_argument("--length", type=int, default=None, help="scan length (overrides)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    sizes = benchlib.parse_sizes(args.n_envs)
    m = benchlib.machine()
    rows = []
    for path in [c for c in args.configs.split(",") if c]:
        for n in sizes:
            config = load_config(path, n, args.set)
            length = args.length or int(min(1024, max(10, args.env_steps // n)))
            r = dict(measure(config, length, args.repeats), config=path)
            rows.append(r)
            benchlib.write_json(
                args.json, "rollout_speed", m, False, repeats=args.repeats, rows=rows
            )
            print(
                f"  {path} {n} envs: {r['steps_per_s']:,.0f} steps/s "
                f"(compile {r['compile_s']:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
    print(
        f"# Rollout env steps/s (no update), medians of {args.repeats}: {benchlib.machine_line(m)}"
    )
    print(
        benchlib.table(
            ["config", "world", "envs", "scan length", "steps/s", "compile s"],
            [
                (
                    r["config"],
                    r["world"],
                    r["n_envs"],
                    r["scan_length"],
                    r["steps_per_s"],
                    r["compile_s"],
                )
                for r in rows
            ],
        )
    )
    benchlib.write_json(args.json, "rollout_speed", m, repeats=args.repeats, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
