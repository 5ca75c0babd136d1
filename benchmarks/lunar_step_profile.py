"""Where a lander step's time goes on this machine: the solver kernels against the rest.

For each batch size, a jitted scan of `--steps` auto-reset steps with random actions
(`bench_lunar_speed.compile_rollout`, as that script times it), medians of `--repeats` calls, for

- `full`: the world as the trainer steps it (Box2D's 180 / 60 iterations);
- `one_iteration`: the same program with one velocity sweep and one position pass, so
  its time is the step without the solver's loops (narrow phase, warm start, TOI,
  observations, reward, the auto-reset);
- `physics_only`: `lunar_physics.step` alone under vmap (no observations, reward or
  reset);

and, from the compiled program of `full`, the operations of the scan's loop body that
launch work on the device (fusions, custom calls such as the Pallas kernels, library
calls, and nested while loops, each of whose trips is a wait on the host).

    python benchmarks/lunar_step_profile.py --sizes 32,2048 --json profile.json
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402
from bench_lunar_speed import compile_rollout  # noqa: E402

from rsajax.envs import lunar  # noqa: E402
from rsajax.envs import lunar_physics as phys  # noqa: E402
from rsajax.envs.core import batched_autoreset_step  # noqa: E402


def _step(params, physics_only):
    """The step a variant times: the trainer's auto-reset step, or the physics alone."""
    world = lunar.LUNAR_LANDER

    def step(states, actions):
        if not physics_only:
            return batched_autoreset_step(world, states, actions, params)
        ps = states.pipeline_state
        bodies, mem = jax.vmap(lambda b, m, t: phys.step(b, m, t, params))(
            ps.bodies, ps.memory, ps.terrain
        )
        return states.replace(pipeline_state=ps.replace(bodies=bodies, memory=mem))

    return step


def launches(hlo_text: str) -> dict:
    """Device work per trip of the scan's loop, counted in the compiled HLO's text: the
    computations that the largest while loop's body calls are walked recursively."""
    comps, current, entry = {}, None, None
    for line in hlo_text.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            current = m.group(2)
            comps[current] = []
            entry = current if m.group(1) else entry
        elif current is not None:
            comps[current].append(line)
    bodies = [b for line in comps.get(entry, []) for b in re.findall(r"body=%?([\w.\-]+)", line)]
    if not bodies:
        return {}
    main = max(bodies, key=lambda c: len(comps.get(c, [])))
    counts = {"fusion": 0, "custom-call": 0, "while": 0, "other kernels": 0}
    pallas = 0
    seen = set()

    def walk(name, depth=0):
        if name in seen or name not in comps or depth > 3:
            return
        seen.add(name)
        nonlocal pallas
        for line in comps[name]:
            if " fusion(" in line:
                counts["fusion"] += 1
            elif " custom-call(" in line:
                counts["custom-call"] += 1
                pallas += "triton" in line or "lunar_solver" in line
            elif " while(" in line:
                counts["while"] += 1
                m = re.search(r"body=%?([\w.\-]+)", line)
                if m:
                    walk(m.group(1), depth + 1)
            elif re.search(r" (gemm|cublas|sort|scatter|gather)\(", line):
                counts["other kernels"] += 1
            for call in re.findall(r"(?:to_apply|calls|branch_computations)=\{?%?([\w.\-]+)", line):
                if call not in seen and "fused" not in call:
                    walk(call, depth + 1)

    walk(main)
    return dict(counts, pallas_kernels=pallas, loop_body=main)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="32,2048")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hlo-dir", default=None, help="write each compiled program's HLO here")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    m = benchlib.machine()
    base = lunar.LunarParams()
    variants = {
        "full": (base, False),
        "one_iteration": (
            base.replace(velocity_iterations=1, contact_iterations=1, position_iterations=1),
            False,
        ),
        "physics_only": (base, True),
    }
    rows = []
    for n in benchlib.parse_sizes(args.sizes, "--sizes"):
        for name, (params, physics_only) in variants.items():
            call, compile_s, compiled = compile_rollout(
                n, args.steps, params, _step(params, physics_only)
            )
            median, times = benchlib.median_time(call, args.repeats)
            row = dict(n_envs=n, variant=name, compile_s=compile_s, times=times,
                       ms_per_step=1e3 * median / args.steps,
                       steps_per_s=n * args.steps / median)  # fmt: skip
            if name == "full":
                text = compiled.as_text()
                row["launches_per_step"] = launches(text)
                if args.hlo_dir:
                    Path(args.hlo_dir).mkdir(parents=True, exist_ok=True)
                    Path(args.hlo_dir, f"step_{n}.hlo.txt").write_text(text)
            rows.append(row)
            print(f"  {n} envs {name}: {row['ms_per_step']:.3f} ms a step "
                  f"({row['steps_per_s']:,.0f} env steps/s), compile {compile_s:.0f} s"
                  + (f"; per step {row['launches_per_step']}" if name == "full" else ""),
                  flush=True)  # fmt: skip
    print(f"# Lander step profile, {benchlib.machine_line(m)}; medians of {args.repeats}")
    print(benchlib.table(
        ["envs", "variant", "ms a step", "env steps/s"],
        [[r["n_envs"], r["variant"], f"{r['ms_per_step']:.3f}", f"{r['steps_per_s']:,.0f}"]
         for r in rows],
    ))  # fmt: skip
    benchlib.write_json(
        args.json, "lunar_step_profile", m, rows=rows,
        solver_kernel=base.solver_kernel, kernel_block=base.kernel_block,
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
