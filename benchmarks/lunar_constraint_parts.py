"""What a lunar copilot's constraint return is made of, per pilot-copilot pair.

    python benchmarks/lunar_constraint_parts.py --episodes 300 \\
        noisy=none noisy=release noisy=models/copilots/lunar_fast_noisy.npz

Flies each PILOT=COPILOT pair (pilot: expert, laggy, noisy, imitation on the paper's
release; copilot: none, release, a model file or a run folder, as `rsajax.evaluate`
reads them) for `--episodes` episodes in the copilot's training world,
`lunar_lander_general`, and reports per episode:

- J: the copilot's constraint return, R_general plus the fuel term (what d bounds),
  and R_general alone;
- the fuel charged (max of the applied and the pilot's engine cost, summed);
- how episodes end: crash, coming to rest (the lander asleep), or the time limit;
- the legs touching the ground at the end (0 to 2: a hover ends with 0);
- the mean residual norm, and J split by how the episode ended;
- the same per-step return discounted as PPO sees it (`--gamma`, the presets' 0.99):
  from the episode's start (J_discounted) and averaged over every step of the
  episodes (return-to-go, V_mean; cut at the episode's end, no bootstrap at the time
  limit), next to the undiscounted J that d bounds.

It answers whether a copilot lands or hovers, how far that is from d (spec-training.md:
-40 laggy, -50 noisy, -155 imitation), and whether the discounted objective that PPO
maximises ranks two copilots as J does.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def discounted(rewards, alive, gamma: float):
    """rewards, alive [n, T] -> (discounted return from the start [n], mean over alive
    steps of the discounted return-to-go [n]); steps after an episode's end count 0."""
    import numpy as np

    r = np.where(alive, rewards, 0.0).astype(np.float64)
    to_go = np.zeros_like(r)
    acc = np.zeros(r.shape[0])
    for t in range(r.shape[1] - 1, -1, -1):
        acc = r[:, t] + gamma * acc
        to_go[:, t] = acc
    steps = np.maximum(alive.sum(1), 1)
    return to_go[:, 0], np.where(alive, to_go, 0.0).sum(1) / steps


def parts(
    pilot_kind: str, copilot_source: str, episodes: int, seed: int, release: Path,
    gamma: float = 0.99,
) -> dict:  # fmt: skip
    import jax
    import jax.numpy as jnp
    import numpy as np

    from rsajax.envs import make
    from rsajax.envs.lunar import engine_powers
    from rsajax.evaluation import rollout, sources

    world, params = make("lunar_lander_general")
    pilot = sources.load_pilot(pilot_kind, "lunar_lander", release_dir=release)
    copilot = sources.load_copilot_source(copilot_source, "lunar_lander", release_dir=release)

    def record(states):
        return states.obs[:, 6:8], states.reward  # the legs' ground contact, R_general

    start = time.perf_counter()
    r = rollout.evaluate(
        world, params, pilot, copilot, episodes, jax.random.PRNGKey(seed),
        record=record, record_actions=True,
    )  # fmt: skip
    m_a, s_a = engine_powers(jnp.asarray(r.applied_action))
    m_p, s_p = engine_powers(jnp.asarray(r.pilot_action))
    fuel_applied = np.asarray(0.3 * m_a + 0.03 * s_a)
    fuel_pilot = np.asarray(0.3 * m_p + 0.03 * s_p)
    alive = r.alive.astype(np.float64)
    # R_general charges the applied fuel; the fuel term adds min(0, applied - pilot)
    legs_down, reward = r.trajectory
    per_step = np.asarray(reward, np.float64) + np.minimum(0.0, fuel_applied - fuel_pilot)
    j = (per_step * alive).sum(1)
    j_start, v_mean = discounted(per_step, r.alive, gamma)
    charged = (np.maximum(fuel_applied, fuel_pilot) * alive).sum(1)
    last = np.clip(r.length - 1, 0, r.alive.shape[1] - 1)
    legs = np.asarray(legs_down)[np.arange(episodes), last].sum(-1)
    rest = ~r.crash & ~r.timeout

    def mean_where(mask):
        return float(j[mask].mean()) if mask.any() else None

    return {
        "pilot": pilot_kind,
        "copilot": copilot_source,
        "episodes": episodes,
        "J": float(j.mean()),
        "J_median": float(np.median(j)),
        "R_general": float(r.goal_return.mean()),
        "gamma": gamma,
        "J_discounted": float(j_start.mean()),
        "V_mean": float(v_mean.mean()),
        "fuel_charged": float(charged.mean()),
        "crash": float(r.crash.mean()),
        "rest": float(rest.mean()),
        "timeout": float(r.timeout.mean()),
        "legs_down_at_end": float(legs.mean()),
        "length": float(r.length.mean()),
        "residual_norm": float(r.residual_norm.mean()),
        "J_if_crash": mean_where(r.crash),
        "J_if_rest": mean_where(rest),
        "J_if_timeout": mean_where(r.timeout),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("pairs", nargs="+", metavar="PILOT=COPILOT")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--gamma", type=float, default=0.99, help="discount of J_discounted, V_mean")
    p.add_argument("--release", default=str(REPO.parent / "shared" / "rsa_release"))
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args(argv)
    rows = []
    for pair in args.pairs:
        if "=" not in pair:
            p.error(f"{pair!r}: expected PILOT=COPILOT")
        pilot_kind, copilot_source = pair.split("=", 1)
        rows.append(
            parts(pilot_kind, copilot_source, args.episodes, args.seed, Path(args.release),
                  args.gamma)
        )  # fmt: skip
        if args.json:
            Path(args.json).write_text(json.dumps({"rows": rows}, indent=1) + "\n")
        r = rows[-1]
        print(
            f"{pilot_kind:9s} {copilot_source:40s} J {r['J']:7.1f}"
            f" J_disc {r['J_discounted']:7.2f} V_mean {r['V_mean']:7.2f}"
            f" fuel {r['fuel_charged']:6.1f}"
            f" crash {r['crash']:.3f} rest {r['rest']:.3f} timeout {r['timeout']:.3f}"
            f" legs {r['legs_down_at_end']:.2f} |a_r| {r['residual_norm']:.2f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
