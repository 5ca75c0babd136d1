"""How often the lander's step takes its fast paths, by pilot (docs/lunar.md).

Each of the released pilots (expert, laggy, noisy, imitation; ../shared/rsa_release)
flies `--episodes` episodes alone, all at once (a finished env is masked, not restarted),
and every live env step is counted:

- in flight: no manifold slot has contact points. Such a step takes the compacted
  solver's fast path (`LunarParams.compact_contacts`, exact): its velocity sweeps are the
  joint-only sweeps, and its position passes the joints' alone; the others are gathered
  and solved in full;
- closed form: the step's velocity sweeps came from their closed form
  (`closed_form_sweeps=True`, flown as a second world; not Box2D's outcomes).

    python benchmarks/lunar_fast_path.py --episodes 256 --json fast_path.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402
import lunar_fidelity  # noqa: E402

from rsajax.envs import lunar  # noqa: E402


def make_count(pilot, n_episodes: int, params, world=lunar.LUNAR_LANDER):
    """A jitted key -> (live steps, steps in flight, steps in closed form) [] sums."""
    max_steps = int(params.max_steps)

    def fly(key):
        states, pstate, k_loop = lunar_fidelity.start_episodes(
            key, pilot, n_episodes, params, world
        )
        finished = jnp.zeros((n_episodes,), bool)
        zero = jnp.zeros((), jnp.float32)

        def body(carry, _):
            states, pstate, finished, live_steps, in_flight, closed, key = carry
            key, k_act = jax.random.split(key)
            action, pstate = pilot.act(pilot.params, pstate, states.obs, k_act)
            nxt = jax.vmap(world.step, in_axes=(0, 0, None))(states, action, params)
            memory = nxt.pipeline_state.memory
            live = (~finished).astype(jnp.float32)
            # the step records the manifolds it swept: a segment per slot with points
            flying = ~jnp.any(memory.contact_segment >= 0, axis=(1, 2))
            live_steps = live_steps + jnp.sum(live)
            in_flight = in_flight + jnp.sum(live * flying)
            if memory.closed_form is not None:  # recorded with closed_form_sweeps only
                closed = closed + jnp.sum(live * memory.closed_form)
            states = lunar_fidelity.hold_finished(finished, nxt, states)
            finished = finished | (nxt.done > 0.5)
            return (states, pstate, finished, live_steps, in_flight, closed, key), None

        carry0 = (states, pstate, finished, zero, zero, zero, k_loop)
        carry, _ = jax.lax.scan(body, carry0, None, length=max_steps)
        return carry[3], carry[4], carry[5]

    return jax.jit(fly)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--pilots", default="expert,laggy,noisy,imitation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not lunar_fidelity.RELEASE.exists():
        raise SystemExit(f"the paper's release is not at {lunar_fidelity.RELEASE}")
    m = benchlib.machine()
    pilots, _ = lunar_fidelity.load_models()
    exact, closed = lunar.LunarParams(), lunar.LunarParams(closed_form_sweeps=True)
    rows = []
    for name in args.pilots.split(","):
        if name not in pilots:
            raise SystemExit(f"--pilots: unknown {name!r}; known: {sorted(pilots)}")
        key = jax.random.PRNGKey(args.seed)
        live, flying, _ = (float(x) for x in make_count(pilots[name], args.episodes, exact)(key))
        live_cf, _, closed_steps = (
            float(x) for x in make_count(pilots[name], args.episodes, closed)(key)
        )
        rows.append(
            dict(
                pilot=name,
                episodes=args.episodes,
                env_steps=live,
                in_flight_share=flying / live,
                env_steps_closed_form_world=live_cf,
                closed_form_share=closed_steps / live_cf,
            )
        )
        print(f"  {rows[-1]}", flush=True)
        benchlib.write_json(args.json, "lunar_fast_path", m, complete=False, rows=rows)
    print(f"# Lunar Lander fast paths by pilot, {args.episodes} episodes each; "
          f"{benchlib.machine_line(m)}")  # fmt: skip
    print(
        benchlib.table(
            [
                "pilot",
                "env steps",
                "in flight (compacted solver's fast path)",
                "velocity sweeps in closed form (closed_form_sweeps)",
            ],  # fmt: skip
            [
                [
                    r["pilot"],
                    f"{r['env_steps']:,.0f}",
                    f"{r['in_flight_share']:.1%}",
                    f"{r['closed_form_share']:.1%}",
                ]  # fmt: skip
                for r in rows
            ],
        )
    )
    benchlib.write_json(args.json, "lunar_fast_path", m, rows=rows)


if __name__ == "__main__":
    main()
