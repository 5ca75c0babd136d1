"""Table I's no-copilot row (and the released copilot) flown in the JAX Lunar Lander.

Flies the paper's released models (read from ../shared/rsa_release) in the goal world:
expert, laggy expert, noisy expert, imitation (6 BC models, switch p = 0.001), and the
released copilot `pretrained_lunar` (full normalised obs + pilot action, residual sampled
from its Gaussian, applied clip(a_h + a_r)) with the imitation and laggy pilots.
All episodes of a pair fly at once: a jitted scan of max_steps steps over a batch of
envs, each env flying one episode (finished envs are masked, not restarted).

    python benchmarks/lunar_fidelity.py --episodes 1000 [--json out.json]

Prints a Markdown table ours vs the paper; optionally also replays the Box2D traces
(--replay) and prints per-episode agreement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsajax.envs import lunar
from rsajax.pilots import surrogates as pilots_mod

RELEASE = Path(__file__).resolve().parents[2] / "shared" / "rsa_release"

# spec-training.md Table I, row "none" (and the imitation copilot row for the copilot)
PAPER = {
    "expert": (None, None),
    "laggy": (0.389, 0.567),
    "noisy": (0.199, 0.794),
    "imitation": (0.003, 0.996),
    "copilot+imitation": (0.003, 0.015),
    "copilot+laggy": (0.624, 0.293),
}


def load_models(release: Path = RELEASE):
    """(expert pilot, imitation pilot, laggy, noisy, copilot params) from the release."""
    from rsajax.models import copilot as copilot_mod

    expert = pilots_mod.release_lunar_expert(
        release / "lunar_lander_agent" / "ckpts" / "001000000.pt"
    )
    bc = pilots_mod.release_bc_stack(release / "behavioral_cloning_agents_lunar", world="lunar")
    imitation = pilots_mod.imitation(bc, p_switch=0.001, world="lunar")
    copilot, _ = copilot_mod.load_released(
        release / "pretrained_lunar" / "ckpts" / "100007936.pt", "lunar"
    )
    return {
        "expert": expert,
        "laggy": pilots_mod.laggy(expert, 0.8),
        "noisy": pilots_mod.noisy(expert, 0.5),
        "imitation": imitation,
    }, copilot


def hold_finished(finished, new, old):
    """`new` states, except the envs where `finished` [n] keep `old`'s (one episode per
    env: a finished env is masked, not restarted)."""
    return jax.tree.map(
        lambda n, o: jnp.where(finished.reshape(finished.shape + (1,) * (n.ndim - 1)), o, n),
        new,
        old,
    )


def start_episodes(key, pilot, n_episodes: int, params, world=lunar.LUNAR_LANDER):
    """(states [n], pilot state, the key left for the episode loop) for n fresh episodes."""
    k_reset, k_pilot, k_loop = jax.random.split(key, 3)
    states = jax.vmap(world.reset, in_axes=(0, None))(jax.random.split(k_reset, n_episodes), params)
    return states, pilot.init(k_pilot, n_episodes), k_loop


def make_fly(pilot, copilot_params, n_episodes, params, world=lunar.LUNAR_LANDER):
    """A jitted function key -> per-episode (success, crash, timeout, return, length)."""
    from rsajax.models import copilot as copilot_mod

    max_steps = int(params.max_steps)

    def fly(key):
        states, pstate, k_loop = start_episodes(key, pilot, n_episodes, params, world)
        zeros = jnp.zeros((n_episodes,), jnp.float32)
        carry0 = (states, pstate, jnp.zeros((n_episodes,), bool), zeros, zeros, zeros, zeros,
                  zeros, k_loop)  # fmt: skip

        def body(carry, _):
            states, pstate, finished, ret, length, succ, crash, tout, key = carry
            key, k_act, k_res = jax.random.split(key, 3)
            action, pstate = pilot.act(pilot.params, pstate, states.obs, k_act)
            if copilot_params is not None:
                residual = copilot_mod.copilot_act(copilot_params, states.obs, action, k_res)
                action = copilot_mod.apply_residual(action, residual)
            nxt = jax.vmap(world.step, in_axes=(0, 0, None))(states, action, params)
            live = ~finished
            ret = ret + jnp.where(live, nxt.reward, 0.0)
            length = length + live.astype(jnp.float32)
            ended = live & (nxt.done > 0.5)
            succ = jnp.where(ended, nxt.info["success"], succ)
            crash = jnp.where(ended, nxt.info["crash"], crash)
            tout = jnp.where(ended, nxt.info["timeout"], tout)
            # finished envs keep their final state (masked), so nothing after counts
            states = hold_finished(finished, nxt, states)
            finished = finished | ended
            return (states, pstate, finished, ret, length, succ, crash, tout, key), None

        carry, _ = jax.lax.scan(body, carry0, None, length=max_steps - 1)
        _, _, finished, ret, length, succ, crash, tout, _ = carry
        return dict(success=succ, crash=crash, timeout=tout, ret=ret, length=length,
                    finished=finished.astype(jnp.float32))  # fmt: skip

    return jax.jit(fly)


def run_pairs(n_episodes: int, seed: int = 0, params=None, pairs=None) -> dict:
    params = lunar.LunarParams() if params is None else params
    pilots, copilot = load_models()
    table = {}
    for name in pairs or PAPER:
        pilot_name = name.split("+")[-1]
        fly = make_fly(pilots[pilot_name], copilot if "copilot" in name else None, n_episodes,
                       params)  # fmt: skip
        t0 = time.perf_counter()
        out = jax.tree.map(np.asarray, fly(jax.random.PRNGKey(seed)))
        table[name] = dict(
            success=float(out["success"].mean()),
            crash=float(out["crash"].mean()),
            timeout=float(out["timeout"].mean()),
            ret=float(out["ret"].mean()),
            length=float(out["length"].mean()),
            episodes=n_episodes,
            seconds=time.perf_counter() - t0,
        )
        print(f"  {name}: {table[name]}", file=sys.stderr, flush=True)
    return table


def markdown(table: dict) -> str:
    lines = [
        "| pilot | success (ours) | success (paper) | crash (ours) | crash (paper) | "
        "timeout (ours) | mean return (ours) | episodes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        ps, pc = PAPER.get(name, (None, None))
        f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        lines.append(
            f"| {name} | {row['success']:.3f} | {f(ps)} | {row['crash']:.3f} | {f(pc)} | "
            f"{row['timeout']:.3f} | {row['ret']:.1f} | {row['episodes']} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", default=",".join(PAPER))
    ap.add_argument("--velocity-iterations", type=int, default=None)
    ap.add_argument("--position-iterations", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not RELEASE.exists():
        sys.exit(f"release models not found at {RELEASE}")
    params = lunar.LunarParams()
    if args.velocity_iterations is not None:
        params = params.replace(velocity_iterations=args.velocity_iterations)
    if args.position_iterations is not None:
        params = params.replace(position_iterations=args.position_iterations)
    lunar.validate_params(params)
    print(
        f"# Lunar Lander fidelity: {args.episodes} episodes per pair, "
        f"{params.velocity_iterations}/{params.position_iterations} iterations, "
        f"device {jax.devices()[0].platform}"
    )
    table = run_pairs(args.episodes, args.seed, params, args.pairs.split(","))
    print(markdown(table))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2))


if __name__ == "__main__":
    main()
