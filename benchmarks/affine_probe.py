"""Issue 24's probe: the lander world's step latency with the velocity sweeps sequential
(sweep_unroll 8, the GPU setting) against in closed form (LunarParams.affine_sweeps),
same process, alternated; random actions with autoreset, as bench_lunar_speed."""
import json, statistics, sys, time
import jax, jax.numpy as jnp
from rsajax.envs import autoreset_step, lunar

world = lunar.LUNAR_LANDER
sizes = [int(x) for x in sys.argv[1].split(",")]
steps, repeats = 50, 5
rows = []
def make(n, params):
    def rollout(states, key):
        def body(carry, _):
            states, key = carry
            key, k = jax.random.split(key)
            a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0)
            states = jax.vmap(lambda s, a: autoreset_step(world, s, a, params))(states, a)
            return (states, key), jnp.mean(states.pipeline_state.memory.closed_form)
        (states, key), share = jax.lax.scan(body, (states, key), None, length=steps)
        return states, key, jnp.mean(share)
    states = jax.jit(jax.vmap(world.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), n), params)
    t = time.perf_counter()
    f = jax.jit(rollout).lower(states, jax.random.PRNGKey(1)).compile()
    c = time.perf_counter() - t
    s, k, sh = f(states, jax.random.PRNGKey(1)); jax.block_until_ready(s.obs)
    return [f, s, k], c
for n in sizes:
    fs = {}
    for name, aff in (("sequential", False), ("closed_form", True)):
        fs[name], comp = make(n, lunar.LunarParams(affine_sweeps=aff, sweep_unroll=8, position_unroll=8))
        print(name, n, "compile", round(comp, 1), flush=True)
    times = {k: [] for k in fs}; shares = {}
    for _ in range(repeats):
        for name, st in fs.items():
            f, s, k = st
            t = time.perf_counter(); s, k, sh = f(s, k); jax.block_until_ready(s.obs)
            times[name].append(time.perf_counter() - t); st[1], st[2] = s, k; shares[name] = float(sh)
    for name, t in times.items():
        m = statistics.median(t)
        row = dict(n_envs=n, solver=name, ms_per_step=1e3 * m / steps, env_steps_per_s=n * steps / m,
                   closed_form_share=shares[name], device=str(jax.devices()[0].device_kind))
        rows.append(row); print(json.dumps(row), flush=True)
json.dump(rows, open(sys.argv[2], "w"), indent=1)
