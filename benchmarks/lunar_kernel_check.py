"""The lander's kernel path against its XLA path, on the machine this runs on.

From the same states (landers reset on fresh keys, then fallen for `--fall` steps with
little throttle so that some stand on the ground), one auto-reset step of each path
(`solver_kernel` "xla" and the kernels: "pallas" on a GPU, "interpret" elsewhere):
the largest absolute difference of every float leaf, and whether every integer and
boolean leaf (contacts, limit states, done flags) is equal. Then `--steps` steps of
both from those states with the same random actions: the share of envs whose episodes
ended the same way (landed / crashed / timed out) and on the same step.

    python benchmarks/lunar_kernel_check.py --n-envs 256 --json check.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402

from rsajax.envs import lunar  # noqa: E402
from rsajax.envs.core import batched_autoreset_step  # noqa: E402


def fallen_states(n: int, fall: int, seed: int = 7):
    """n landers after `fall` steps of the XLA path with throttle in [-1, 0.1]."""
    world, params = lunar.LUNAR_LANDER, lunar.LunarParams(solver_kernel="xla")
    states = jax.vmap(world.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(seed), n), params
    )

    def body(s, k):
        a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=0.1)
        return batched_autoreset_step(world, s, a, params), None

    keys = jax.random.split(jax.random.PRNGKey(seed + 1), fall)
    return jax.jit(lambda s: jax.lax.scan(body, s, keys)[0])(states)


def compare_one_step(states, mode: str, seed: int = 9) -> dict:
    world = lunar.LUNAR_LANDER
    n = states.obs.shape[0]
    action = jax.random.uniform(jax.random.PRNGKey(seed), (n, 2), minval=-1.0, maxval=1.0)
    out = {}
    for name in ("xla", mode):
        p = lunar.LunarParams(solver_kernel=name)
        out[name] = jax.jit(lambda s, a, p=p: batched_autoreset_step(world, s, a, p))(
            states, action
        )
    worst, unequal = 0.0, []
    flat_x = jax.tree_util.tree_flatten_with_path(out["xla"])[0]
    flat_k = jax.tree.leaves(out[mode])
    for (path, x), y in zip(flat_x, flat_k, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
        elif not np.array_equal(x, y):
            unequal.append(jax.tree_util.keystr(path))
    mem = out["xla"].pipeline_state.memory
    touching = np.any(np.asarray(mem.contact_segment) >= 0, axis=(1, 2))
    return dict(max_abs_diff=worst, unequal_int_leaves=unequal,
                envs_with_contact_points=int(touching.sum()))  # fmt: skip


def compare_rollouts(states, mode: str, steps: int, seed: int = 10) -> dict:
    world = lunar.LUNAR_LANDER
    n = states.obs.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), steps)
    ends = {}
    for name in ("xla", mode):
        p = lunar.LunarParams(solver_kernel=name)

        def body(s, k, p=p):
            a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0)
            s = batched_autoreset_step(world, s, a, p)
            code = (1 * s.info["success"] + 2 * s.info["crash"] + 3 * s.info["timeout"]).astype(
                jnp.int32
            )
            return s, jnp.where(s.done > 0, code, -1)

        _, codes = jax.jit(lambda s, p=p: jax.lax.scan(lambda c, k: body(c, k), s, keys))(states)
        codes = np.asarray(codes)  # [steps, n]: -1 or the ending's code
        first = np.where((codes >= 0).any(0), (codes >= 0).argmax(0), steps)
        kind = np.where(first < steps, codes[np.minimum(first, steps - 1), np.arange(n)], -1)
        ends[name] = (first, kind)
    same = (ends["xla"][0] == ends[mode][0]) & (ends["xla"][1] == ends[mode][1])
    ended = ends["xla"][0] < steps
    return dict(steps=steps, same_first_ending=float(same.mean()),
                envs_ended=int(ended.sum()))  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-envs", type=int, default=256)
    ap.add_argument("--fall", type=int, default=60, help="steps fallen before comparing")
    ap.add_argument("--steps", type=int, default=300, help="steps of the rollout comparison")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    mode = "pallas" if jax.default_backend() == "gpu" else "interpret"
    m = benchlib.machine()
    t0 = time.perf_counter()
    states = fallen_states(args.n_envs, args.fall)
    one = compare_one_step(states, mode)
    print(f"one step, {args.n_envs} envs ({one['envs_with_contact_points']} with contact "
          f"points): max |xla - {mode}| = {one['max_abs_diff']:.3g}; integer leaves "
          f"unequal: {one['unequal_int_leaves'] or 'none'}", flush=True)  # fmt: skip
    roll = compare_rollouts(states, mode, args.steps) if args.steps else None
    if roll:
        share, ended = roll["same_first_ending"], roll["envs_ended"]
        print(f"{args.steps} steps: same first ending (step and kind) for {share:.3f} "
              f"of the envs ({ended} ended)")  # fmt: skip
    benchlib.write_json(args.json, "lunar_kernel_check", m, mode=mode, n_envs=args.n_envs,
                        fall=args.fall, one_step=one, rollout=roll,
                        wall_s=time.perf_counter() - t0)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
