"""How many drone env steps per second, MJX vs the plain-JAX reference step, on CPU?

For each simulator and each batch size (1 .. 16384 envs): one jitted `lax.scan` of
`autoreset_step` over vmapped envs with uniform random actions in [-1, 1]^4 (the way a
training loop drives the world: a crashed env restarts from a fresh key). Compilation
is timed apart (first call); then `--repeats` timed calls, reporting the median.

    mjx        envs/drone.py, DRONE_REACHER: mjx.step of the MuJoCo model + observation,
               reward, termination (the world the project trains in)
    reference  the same world with envs/drone_reference.py's explicit Euler step (plain
               JAX, no MuJoCo) in place of mjx.step

Each (simulator, size) runs in its own subprocess with a wall-clock limit, so a stalled
run (as seen with jax 0.10.2 at 4096 envs, see docs/drone.md) is recorded as such
instead of hanging the benchmark.

    python benchmarks/bench_drone_speed.py --json drone_speed.json
    python benchmarks/bench_drone_speed.py --sizes 1,64,4096 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

SIZES = (1, 4, 16, 64, 256, 1024, 4096, 16384)
ENV_STEPS_PER_CALL = 1 << 17  # scan length = clip(this / n_envs, 20, 1000)


def _scan_length(n_envs: int) -> int:
    return int(min(1000, max(20, ENV_STEPS_PER_CALL // n_envs)))


def measure_one(sim: str, n_envs: int, repeats: int) -> dict:
    """Compile once, time `repeats` calls; runs in the child process."""
    import jax

    from rsajax.envs import autoreset_step, drone
    from rsajax.envs.drone_reference import reference_world

    world = drone.DRONE_REACHER if sim == "mjx" else reference_world(goal_in_reward=True)
    params = world.default_params()
    length = _scan_length(n_envs)

    def run(key):
        keys = jax.random.split(key, n_envs + 1)
        states = jax.vmap(world.reset, in_axes=(0, None))(keys[1:], params)

        def body(carry, _):
            s, k = carry
            k, action_key = jax.random.split(k)
            action = jax.random.uniform(action_key, (n_envs, 4), minval=-1.0, maxval=1.0)
            s = jax.vmap(autoreset_step, in_axes=(None, 0, 0, None))(world, s, action, params)
            return (s, k), s.reward

        (final, _), rewards = jax.lax.scan(body, (states, keys[0]), None, length=length)
        return final.obs, rewards.sum()

    fn = jax.jit(run)
    start = time.perf_counter()
    jax.block_until_ready(fn(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - start
    times, cpu_times = [], []
    for i in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(jax.random.PRNGKey(i + 1)))
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - cpu_start)
    median = statistics.median(times)
    cpu_median = statistics.median(cpu_times)
    return {
        "sim": sim,
        "n_envs": n_envs,
        "scan_length": length,
        "compile_and_first_call_s": compile_s,
        "times_s": times,
        "median_s": median,
        "steps_per_s": n_envs * length / median,
        # CPU seconds of this process (all its threads): on a shared machine wall time
        # includes waiting for cores; steps per CPU-second is the work's own cost.
        "cpu_times_s": cpu_times,
        "steps_per_cpu_s": n_envs * length / cpu_median,
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)))
    parser.add_argument("--sims", default="mjx,reference")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per run")
    parser.add_argument("--json", default=None)
    parser.add_argument("--one", nargs=2, metavar=("SIM", "N_ENVS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.one is not None:
        print(json.dumps(measure_one(args.one[0], int(args.one[1]), args.repeats)))
        return 0

    sizes = [int(s) for s in args.sizes.split(",") if s]
    sims = [s for s in args.sims.split(",") if s]
    if any(s not in ("mjx", "reference") for s in sims):
        parser.error("--sims takes mjx and/or reference")
    if args.repeats < 1 or any(n < 1 for n in sizes):
        parser.error("--repeats and --sizes must be >= 1")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    rows = []
    for n_envs in sizes:
        for sim in sims:
            command = [sys.executable, __file__, "--one", sim, str(n_envs)]
            command += ["--repeats", str(args.repeats)]
            try:
                done = subprocess.run(
                    command, capture_output=True, text=True, timeout=args.timeout, env=env
                )
            except subprocess.TimeoutExpired:
                row = {"sim": sim, "n_envs": n_envs, "error": f"stalled (> {args.timeout:.0f} s)"}
            else:
                lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
                if done.returncode != 0 or not lines:
                    tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
                    row = {"sim": sim, "n_envs": n_envs, "error": tail[0]}
                else:
                    row = json.loads(lines[-1])
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)

    print(
        "| envs | MJX steps/s | reference steps/s | MJX steps/CPU-s | reference steps/CPU-s "
        "| MJX compile s | reference compile s |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n_envs in sizes:
        cells = []
        for key in ("steps_per_s", "steps_per_cpu_s", "compile_and_first_call_s"):
            for sim in ("mjx", "reference"):
                row = next((r for r in rows if r["sim"] == sim and r["n_envs"] == n_envs), None)
                if row is None:
                    cells.append("-")
                elif "error" in row:
                    cells.append(row["error"])
                else:
                    compile_key = key == "compile_and_first_call_s"
                    cells.append(f"{row[key]:.1f}" if compile_key else f"{row[key]:,.0f}")
        print(f"| {n_envs} | " + " | ".join(cells) + " |")
    if args.json:
        payload = {
            "rows": rows,
            "machine": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(),
            "repeats": args.repeats,
        }
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
