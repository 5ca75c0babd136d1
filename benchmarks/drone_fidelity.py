"""Fidelity of the drone worlds against the paper's Table II, with the released models.

Flies the released drone models (shared/rsa_release) in Drone Reacher:
  pilots   laggy / noisy expert (the PPO drone expert), imitation (the 12 BC models)
  copilot  none, or the released imitation copilot (pretrained_drone; it sees the full
           normalised observation, target vector included, plus the pilot action, and
           its residual is sampled), applied as clip(a_h + a_r, -1, 1)
in three simulators of the same world (same reset, reward, termination, observation):
  mjx        envs/drone.py (MuJoCo MJX, correct rigid-body physics; the default)
  mjx_quirk  the same with DroneParams.coriolis_quirk = 1: the reference code's
             Coriolis error added as a body force
  ref_quirk  envs/drone_reference.py, explicit Euler with the reference code's
             Coriolis quirk (the paper's simulator)
  ref_fixed  the same integrator with the correct Coriolis term

All episodes of one (simulator, pilot, copilot) run at once: one jitted while-loop over
steps, vmapped over episodes, each env flying exactly one episode and masked once done.

    python benchmarks/drone_fidelity.py --episodes 1000 --json out.json

prints Markdown tables (ours vs paper; simulators side by side) and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsajax.envs import drone
from rsajax.envs.drone_reference import reference_world
from rsajax.models.copilot import apply_residual, copilot_act, load_released
from rsajax.pilots import surrogates as pilot_lib

RELEASE = Path(__file__).resolve().parents[2] / "shared" / "rsa_release"

# Paper, Table II (Drone Reacher): (success, crash, reward) per (copilot, pilot).
PAPER = {
    ("none", "laggy"): (0.676, 0.234, -24.0),
    ("none", "noisy"): (0.772, 0.212, -25.0),
    ("none", "imitation"): (0.018, 0.900, -109.0),
    ("imitation", "laggy"): (0.686, 0.200, -21.0),
    ("imitation", "noisy"): (0.868, 0.002, 5.9),
    ("imitation", "imitation"): (0.003, 0.001, -0.1),
}
# The four rows the project's acceptance asks for (the rest are reported, not gated).
ACCEPTANCE = (
    ("none", "laggy"),
    ("none", "noisy"),
    ("none", "imitation"),
    ("imitation", "imitation"),
)
TOLERANCE = 0.05


def simulators() -> dict[str, tuple[drone.DroneWorld, drone.DroneParams]]:
    """name -> (world, params); all Drone Reacher with the default task constants."""
    params = drone.DRONE_REACHER.default_params()
    reference = reference_world(goal_in_reward=True)
    return {
        "mjx": (drone.DRONE_REACHER, params),
        "mjx_quirk": (drone.DRONE_REACHER, params.replace(coriolis_quirk=1.0)),
        "ref_quirk": (reference, params.replace(coriolis_quirk=1.0)),
        "ref_fixed": (reference, params),
    }


def load_models(release: Path):
    expert_file = sorted((release / "drone_reacher_agent" / "ckpts").glob("*.pt"))[-1]
    expert = pilot_lib.release_drone_expert(expert_file)
    bc_stack = pilot_lib.release_bc_stack(release / "behavioral_cloning_agents_drone", "drone")
    copilot_file = sorted((release / "pretrained_drone" / "ckpts").glob("*.pt"))[-1]
    copilot_params, _ = load_released(copilot_file, "drone")
    pilot_by_name = {
        "laggy": pilot_lib.laggy(expert, 0.8),
        "noisy": pilot_lib.noisy(expert, 0.5),
        "imitation": pilot_lib.imitation(bc_stack, 0.001, world="drone"),
    }
    return pilot_by_name, copilot_params


def make_episodes(world, params, pilot, copilot_params, n_episodes: int):
    """-> jitted fn(key) -> dict of [n_episodes] success, crash, timeout, return, length."""
    time_limit = int(params.time_limit)

    def run(key):
        key_reset, key_pilot, key_loop = jax.random.split(key, 3)
        states = jax.vmap(world.reset, in_axes=(0, None))(
            jax.random.split(key_reset, n_episodes), params
        )
        pilot_state = pilot.init(key_pilot, n_episodes)
        zeros = jnp.zeros((n_episodes,), jnp.float32)
        carry = dict(
            t=jnp.int32(0),
            key=key_loop,
            states=states,
            pilot_state=pilot_state,
            alive=jnp.ones((n_episodes,), bool),
            ret=zeros,
            length=jnp.zeros((n_episodes,), jnp.int32),
            success=zeros,
            crash=zeros,
            timeout=zeros,
        )

        def cond(c):
            return (c["t"] < time_limit) & jnp.any(c["alive"])

        def body(c):
            key, k_pilot, k_copilot = jax.random.split(c["key"], 3)
            obs = c["states"].obs
            pilot_action, pilot_state = pilot.act(pilot.params, c["pilot_state"], obs, k_pilot)
            if copilot_params is None:
                action = pilot_action
            else:
                residual = copilot_act(copilot_params, obs, pilot_action, k_copilot, False)
                action = apply_residual(pilot_action, residual)
            new = jax.vmap(world.step, in_axes=(0, 0, None))(c["states"], action, params)
            alive = c["alive"]
            ended = alive & (new.done > 0.5)
            out = dict(
                t=c["t"] + 1,
                key=key,
                states=new,
                pilot_state=pilot_state,
                alive=alive & ~ended,
                ret=c["ret"] + jnp.where(alive, new.reward, 0.0),
                length=c["length"] + alive.astype(jnp.int32),
            )
            for flag in ("success", "crash", "timeout"):
                out[flag] = jnp.where(ended, new.info[flag], c[flag])
            return out

        c = jax.lax.while_loop(cond, body, carry)
        return {k: c[k] for k in ("success", "crash", "timeout", "ret", "length")}

    return jax.jit(run)


def integrator_check(n_envs: int = 256, seconds: float = 5.0, seed: int = 0) -> str:
    """Open-loop deviation of the one-step integrators from a 100-substep MJX solution.

    Every env starts at rest 50 m up and flies the same random action sequence (uniform
    actions, thrust kept near hover, a0 in [-0.3, 0.3], torques in [-1, 1], resampled every
    0.2 s, no action noise) in each integrator; reported: the position and attitude error
    against MJX with 100 substeps (dt = 0.2 ms), median and max over envs, after 1 s and
    after `seconds`. Correct physics throughout (coriolis_quirk = 0).
    """
    from rsajax.envs.drone_reference import ReferenceBody

    n_steps = int(round(seconds / drone.DT))
    hold = 10  # agent steps per action (0.2 s)
    key = jax.random.PRNGKey(seed)
    n_actions = n_steps // hold + 1
    actions = jax.random.uniform(key, (n_actions, n_envs, 4), minval=-1.0, maxval=1.0)
    actions = actions.at[..., 0].multiply(0.3)
    params = drone.DRONE_REACHER.default_params()
    start = jnp.array([0.0, 0.0, -50.0])

    def fly(make_body, substeps):
        def one(env_actions):
            body = make_body(start)

            def step(b, t):
                a = env_actions[t // hold]
                thrust, torque = drone.action_to_force_torque(a, params)
                b = b.advance(thrust, torque, 0.0, substeps=substeps)
                return b, b.ned_state()

            _, traj = jax.lax.scan(step, body, jnp.arange(n_steps))
            return traj

        return jax.jit(jax.vmap(one, in_axes=1))(actions)

    exact = np.asarray(fly(drone.MjxBody.at_rest, 100))
    candidates = {
        "MJX, 1 step of 20 ms (semi-implicit Euler; the world's setting)": (drone.MjxBody, 1),
        "MJX, 10 substeps of 2 ms": (drone.MjxBody, 10),
        "reference explicit Euler, 20 ms": (ReferenceBody, 1),
    }
    lines = [
        f"Open-loop integrator error vs MJX with 100 substeps, {n_envs} random action "
        f"sequences (median / max over envs):\n",
        f"| integrator | position error at 1 s (m) | at {seconds:g} s (m) "
        f"| attitude error at {seconds:g} s (rad) |",
        "|---|---|---|---|",
    ]
    i1 = int(round(1.0 / drone.DT)) - 1
    for name, (cls, substeps) in candidates.items():
        traj = np.asarray(fly(cls.at_rest, substeps))
        pos1 = np.linalg.norm(traj[:, i1, :3] - exact[:, i1, :3], axis=-1)
        pos_end = np.linalg.norm(traj[:, -1, :3] - exact[:, -1, :3], axis=-1)
        att = np.abs(np.angle(np.exp(1j * (traj[:, -1, 6:9] - exact[:, -1, 6:9])))).max(-1)
        lines.append(
            f"| {name} | {np.median(pos1):.4f} / {pos1.max():.4f} "
            f"| {np.median(pos_end):.3f} / {pos_end.max():.3f} "
            f"| {np.median(att):.4f} / {att.max():.4f} |"
        )
    return "\n".join(lines)


def summarise(result: dict) -> dict:
    n = result["success"].shape[0]
    out = {"episodes": int(n)}
    for k in ("success", "crash", "timeout"):
        rate = float(np.mean(result[k]))
        out[k] = rate
        out[f"{k}_se"] = math.sqrt(max(rate * (1 - rate), 1e-12) / n)
    out["return"] = float(np.mean(result["ret"]))
    out["return_se"] = float(np.std(result["ret"]) / math.sqrt(n))
    out["length"] = float(np.mean(result["length"]))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--release", type=Path, default=RELEASE)
    parser.add_argument("--sims", default="mjx,mjx_quirk,ref_quirk,ref_fixed")
    parser.add_argument("--rows", default="all", help="'all', 'acceptance' or copilot:pilot,...")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--integrators", action="store_true", help="only the open-loop integrator check"
    )
    args = parser.parse_args(argv)
    if args.integrators:
        print(integrator_check(seed=args.seed))
        return 0
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if not args.release.is_dir():
        print(f"release models not found at {args.release}; nothing to compare", file=sys.stderr)
        return 2
    sims = simulators()
    sim_names = [s for s in args.sims.split(",") if s]
    unknown = [s for s in sim_names if s not in sims]
    if unknown:
        parser.error(f"unknown simulators {unknown}; known: {list(sims)}")
    if args.rows == "all":
        rows = list(PAPER)
    elif args.rows == "acceptance":
        rows = list(ACCEPTANCE)
    else:
        rows = [tuple(r.split(":")) for r in args.rows.split(",")]
        bad = [r for r in rows if r not in PAPER]
        if bad:
            parser.error(f"unknown rows {bad}; known: {[':'.join(r) for r in PAPER]}")

    pilot_by_name, copilot_params = load_models(args.release)
    results: dict[str, dict[str, dict]] = {s: {} for s in sim_names}
    for sim in sim_names:
        for copilot_name, pilot_name in rows:
            cp = copilot_params if copilot_name == "imitation" else None
            world, params = sims[sim]
            drone.validate_params(params)
            fn = make_episodes(world, params, pilot_by_name[pilot_name], cp, args.episodes)
            start = time.perf_counter()
            raw = jax.device_get(fn(jax.random.PRNGKey(args.seed)))
            seconds = time.perf_counter() - start
            summary = summarise(raw)
            summary["seconds_incl_compile"] = seconds
            results[sim][f"{copilot_name}:{pilot_name}"] = summary
            print(
                f"# {sim:9s} copilot={copilot_name:9s} pilot={pilot_name:9s} "
                f"success={summary['success']:.3f} crash={summary['crash']:.3f} "
                f"return={summary['return']:.1f} ({seconds:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    print(format_tables(results, rows, sim_names))
    if args.json is not None:
        payload = {
            "episodes": args.episodes,
            "seed": args.seed,
            "paper": {f"{c}:{p}": v for (c, p), v in PAPER.items()},
            "results": results,
            "machine": platform.platform(),
            "jax": jax.__version__,
            "device": str(jax.devices()[0]),
        }
        args.json.write_text(json.dumps(payload, indent=2))
    return 0


def format_tables(results, rows, sim_names) -> str:
    lines = []
    main_sim = sim_names[0]
    lines.append(
        f"Ours ({main_sim}) vs paper, Drone Reacher, "
        f"{results[main_sim][':'.join(rows[0])]['episodes']} episodes each "
        "(rates +- one standard error; |ours - paper| <= 0.05 is the acceptance band):\n"
    )
    lines.append(
        "| copilot | pilot | success ours | paper | crash ours | paper | return ours "
        "| within 0.05 |"
    )
    lines.append("|---|---|---|---|---|---|---|---|")
    for row in rows:
        r = results[main_sim][":".join(row)]
        ps, pc, _ = PAPER[row]
        ok = abs(r["success"] - ps) <= TOLERANCE and abs(r["crash"] - pc) <= TOLERANCE
        lines.append(
            f"| {row[0]} | {row[1]} | {r['success']:.3f} +- {r['success_se']:.3f} | {ps:.3f} "
            f"| {r['crash']:.3f} +- {r['crash_se']:.3f} | {pc:.3f} | {r['return']:.1f} "
            f"| {'yes' if ok else 'NO'} |"
        )
    if len(sim_names) > 1:
        lines.append("\nSimulators side by side (success / crash / mean return):\n")
        lines.append("| copilot | pilot | " + " | ".join(sim_names) + " | paper |")
        lines.append("|---|---|" + "---|" * (len(sim_names) + 1))
        for row in rows:
            cells = []
            for sim in sim_names:
                r = results[sim][":".join(row)]
                cells.append(f"{r['success']:.3f} / {r['crash']:.3f} / {r['return']:.1f}")
            ps, pc, pr = PAPER[row]
            lines.append(
                f"| {row[0]} | {row[1]} | " + " | ".join(cells) + f" | {ps} / {pc} / {pr} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
