"""Fly many copilots with many pilots in one vmapped program (`evaluate.evaluate_many`).

    python benchmarks/eval_many.py --env lunar_lander --copilots runs/sweep/*/copilot.npz \\
        --pilots laggy,noisy,imitation --episodes 1000 --seed 2026 --json out.json

Each copilot (a model file or a run folder) is flown with each pilot for `--episodes`
episodes of the goal world. Every pair with the same pilot uses the same key (the same
terrains and initial pushes as `rsajax.evaluate --seed S --pilot P`), so copilots are
compared on the same episodes. `--pilots` takes the kinds of `rsajax.evaluate`;
`imitation:bc3+bc4+bc5` is the imitation surrogate built on those people only (unseen
pilots), `noisy@models/experts/lunar_lander.npz` a surrogate built on that expert file
(the project's own; default the release's), and `none` in `--copilots` flies the pilot
alone.

On a GPU all pairs run at once (split with `--pairs-per-call`); on a CPU the same
program runs, slower. The JSON holds one record per pair: the rates with 95% Wilson
intervals, the mean goal return and the mean residual norm, plus the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import benchlib


def _pilot(spec: str, world_name: str, release: str):
    from rsajax.evaluation import sources

    spec, _, model = spec.partition("@")
    kind, _, people = spec.partition(":")
    include = [p for p in people.split("+") if p] or None
    return sources.load_pilot(kind, world_name, model or None, release_dir=release, include=include)


def _copilot(spec: str, world_name: str, release: str):
    from rsajax.evaluation import sources

    if spec == "none":
        return None, "none"
    loaded = sources.load_copilot_source(spec, world_name, release_dir=release)
    return loaded.params, spec


def main(argv=None) -> int:
    from rsajax.evaluation import rollout, sources

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="lunar_lander")
    ap.add_argument("--copilots", nargs="+", required=True, help="model files, run folders, none")
    ap.add_argument("--pilots", default="laggy,noisy,imitation")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2026, help="evaluation seed (pick nothing by it)")
    ap.add_argument("--max-steps", type=int, default=1000)
    ap.add_argument("--pairs-per-call", type=int, default=256)
    ap.add_argument("--release", default=str(sources.DEFAULT_RELEASE))
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import jax

    from rsajax.envs import make
    from rsajax.evaluation import stats

    world, params = make(args.env)
    pilot_specs = [p.strip() for p in args.pilots.split(",") if p.strip()]
    try:
        pilots = [_pilot(s, args.env, args.release) for s in pilot_specs]
        loaded = [_copilot(s, args.env, args.release) for s in args.copilots]
    except rollout.EvaluationError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    copilots = [c for c, _ in loaded]
    names = [n for _, n in loaded]
    pairs = [(p, c) for c in range(len(copilots)) for p in range(len(pilots))]
    # the key of a pilot kind as rsajax.evaluate derives it: the same episodes for every
    # copilot flown with that pilot; people-restricted imitation pilots get their own
    keys = []
    for p, _ in pairs:
        kind = pilot_specs[p].partition("@")[0].partition(":")[0]
        key = sources.pilot_key(args.seed, kind)
        if ":" in pilot_specs[p] or "@" in pilot_specs[p]:
            key = jax.random.fold_in(key, 1 + p)
        keys.append(key)
    records = []
    start = time.perf_counter()
    for lo in range(0, len(pairs), args.pairs_per_call):
        chunk = pairs[lo : lo + args.pairs_per_call]
        t0 = time.perf_counter()
        results = rollout.evaluate_many(
            world,
            params,
            pilots,
            copilots,
            chunk,
            args.episodes,
            keys[lo : lo + len(chunk)],
            args.max_steps,
        )
        print(
            f"{len(chunk)} pairs x {args.episodes} episodes in {time.perf_counter() - t0:.1f} s",
            flush=True,
        )
        for (p, c), result in zip(chunk, results, strict=True):
            summary = stats.summarize(result)
            records.append(
                {
                    "copilot": names[c],
                    "pilot": pilot_specs[p],
                    "episodes": summary["episodes"],
                    "success_rate": summary["success_rate"],
                    "crash_rate": summary["crash_rate"],
                    "timeout_rate": summary["timeout_rate"],
                    "other_rate": summary["other_rate"],
                    "success_wilson": summary["intervals"]["success_rate"]["wilson"],
                    "crash_wilson": summary["intervals"]["crash_rate"]["wilson"],
                    "mean_return": summary["mean_return"],
                    "mean_residual_norm": summary["mean_residual_norm"],
                }
            )
    seconds = time.perf_counter() - start
    width = max(len(n) for n in names)
    for r in records:
        print(
            f"{r['copilot']:<{width}}  {r['pilot']:<22} success {r['success_rate']:.3f} "
            f"crash {r['crash_rate']:.3f} timeout {r['timeout_rate']:.3f} "
            f"|a_r| {r['mean_residual_norm']:.3f}"
        )
    if args.json:
        payload = {
            "env": args.env,
            "seed": args.seed,
            "episodes": args.episodes,
            "max_steps": args.max_steps,
            "seconds": seconds,
            "machine": benchlib.machine(),
            "records": records,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=1, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
