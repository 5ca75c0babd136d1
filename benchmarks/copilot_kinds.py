"""Three kinds of copilot on one world, one set of pilots and the same episodes: the residual
copilot (the paper's and ours), diffusion shared autonomy and IDA.

    python benchmarks/copilot_kinds.py --env lunar_lander --episodes 1000 --seed 2026 \\
        --row "none=none" --row "residual (released)=release" \\
        --row "residual (ours, fast noisy)=models/copilots/lunar_fast_noisy.npz" \\
        --row "diffusion 0.4=models/copilots/lunar_diffusion.npz?gamma=0.4" \\
        --row "IDA=models/copilots/lunar_ida.npz" \\
        --json docs/results/copilot_kinds_lunar.json

Rows are `NAME=SOURCE[?gamma=G][&goals=N]`: any copilot `rsajax.evaluate --copilot` takes (its
kind is read from the file), with a diffusion / IDA copilot's gamma and an IDA copilot's
candidate goals overridden. In `lunar_reacher` the pilots are the project's reacher expert
(models/experts/lunar_reacher.npz, which sees the target) and its laggy and noisy
surrogates, and the copilots, trained in the lander, see the world's observation only.
Columns (`--columns`; default all, and in the reacher expert, laggy 0.8, noisy 0.5): the
expert, the paper's laggy (repeat 0.8) and noisy (noise 0.5) surrogates, the imitation
people (all BC models), and the diffusion paper's laggy (0.85) and noisy (0.3) settings.
Every row of a column flies the same episodes (the key is the seed folded with the column's
index), so rows differ by the copilot alone. One compiled rollout serves the whole table
(rsajax.evaluation.rollout's unions).

`--merge A.json B.json ...` joins tables of the same rows flown over different columns (one
call per column group) into one, written with --json / --markdown.

`--cost` instead times each copilot kind's act on its own (no world): `--cost-envs` envs,
median of `--cost-repeats` calls, for IDA at each of `--cost-goals` candidate-goal counts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from urllib.parse import parse_qs

import benchlib

COLUMNS = {
    "expert": ("expert", {}),
    "laggy 0.8": ("laggy", {"p_repeat": 0.8}),
    "noisy 0.5": ("noisy", {"p_noise": 0.5}),
    "imitation": ("imitation", {}),
    "laggy 0.85 (DfSA)": ("laggy", {"p_repeat": 0.85}),
    "noisy 0.3 (DfSA)": ("noisy", {"p_noise": 0.3}),
}


def parse_row(text: str) -> tuple[str, str, dict]:
    """'NAME=SOURCE?gamma=0.4&goals=9' -> (name, source, {"gamma": 0.4, "n_goals": 9})."""
    name, sep, rest = text.partition("=")
    if not sep or not name or not rest:
        raise SystemExit(f"--row {text!r}: expected NAME=SOURCE[?gamma=G][&goals=N]")
    source, _, query = rest.partition("?")
    options: dict = {}
    for key, values in parse_qs(query, strict_parsing=bool(query)).items():
        if key == "gamma":
            options["gamma"] = float(values[-1])
        elif key == "goals":
            options["n_goals"] = int(values[-1])
        else:
            raise SystemExit(f"--row {text!r}: unknown option {key!r} (gamma, goals)")
    return name, source, options


def _cell(summary: dict) -> dict:
    out = {}
    for rate in ("success", "crash", "timeout"):
        out[rate] = summary[f"{rate}_rate"]
        out[f"{rate}_wilson"] = summary["intervals"][f"{rate}_rate"]["wilson"]
    out["mean_residual_norm"] = summary["mean_residual_norm"]
    return out


REACHER_EXPERT = Path(__file__).resolve().parents[1] / "models" / "experts" / "lunar_reacher.npz"


def _reacher_pilot(kind: str, options: dict):
    """A Lunar Reacher surrogate on the project's reacher expert, which sees the target
    (rsajax.pilots.expert_files.TargetVisibleWorld's 33 values)."""
    from rsajax.pilots import expert_files
    from rsajax.pilots import surrogates as pilot_lib

    expert = expert_files.load_expert(REACHER_EXPERT)
    if kind == "expert":
        return expert
    if kind == "laggy":
        return pilot_lib.laggy(expert, options.get("p_repeat", 0.8))
    if kind == "noisy":
        return pilot_lib.noisy(expert, options.get("p_noise", 0.5))
    raise SystemExit(f"lunar_reacher: no {kind!r} column (the people fly the lander)")


def _world_obs_only(copilot):
    """A copilot reading the world's own 31 values of TargetVisibleWorld's 33: it is not
    shown the target."""
    if copilot is None:
        return None

    def act(params, obs, pilot_action, key, deterministic):
        return copilot.act(params, obs[..., :31], pilot_action, key, deterministic)

    return copilot._replace(act=act)


def run_table(args) -> dict:
    import jax

    from rsajax.envs import make
    from rsajax.evaluation import rollout, sources, stats
    from rsajax.pilots.expert_files import TargetVisibleWorld

    world, params = make(args.env)
    reacher = args.env == "lunar_reacher"
    if reacher:
        # the reacher's pilots must see the target; the copilots are shown the world's obs
        world = TargetVisibleWorld(world)
    default = ["expert", "laggy 0.8", "noisy 0.5"] if reacher else list(COLUMNS)
    columns = [c for c in args.columns.split(",") if c] if args.columns else default
    for column in columns:
        if column not in COLUMNS:
            raise SystemExit(f"--columns: unknown column {column!r} ({', '.join(COLUMNS)})")
    pilots = []
    for column in columns:
        kind, options = COLUMNS[column]
        if reacher:
            pilots.append(_reacher_pilot(kind, options))
        else:
            pilots.append(sources.load_pilot(kind, args.env, release_dir=args.release, **options))
    rows = [parse_row(r) for r in args.row]
    copilots = [
        sources.load_copilot_source(src, args.env, release_dir=args.release, **opts)
        for _, src, opts in rows
    ]
    if reacher:
        copilots = [_world_obs_only(c) for c in copilots]
    for pilot in pilots:
        for copilot in copilots:
            rollout.check_pair(world, params, pilot, copilot)
    pilot_union = rollout.PilotUnion(pilots)
    copilot_union = rollout.CopilotUnion(copilots)
    table: dict = {}
    start = time.perf_counter()
    for r, (row, source, options) in enumerate(rows):
        table[row] = {"source": source, **options, "cells": {}}
        for c, column in enumerate(columns):
            key = jax.random.fold_in(jax.random.PRNGKey(args.seed), c)
            t0 = time.perf_counter()
            result = rollout.evaluate(
                world,
                params,
                pilot_union.select(c),
                copilot_union.select(r),
                args.episodes,
                key,
                args.max_steps,
            )
            cell = _cell(stats.summarize(result))
            cell["seconds"] = time.perf_counter() - t0
            table[row]["cells"][column] = cell
            print(
                f"{row:>32} | {column:<18} success {cell['success']:.3f} crash "
                f"{cell['crash']:.3f} timeout {cell['timeout']:.3f}  ({cell['seconds']:.0f} s)",
                flush=True,
            )
    return {
        "env": args.env,
        "episodes": args.episodes,
        "seed": args.seed,
        "columns": {c: {"pilot": COLUMNS[c][0], **COLUMNS[c][1]} for c in columns},
        "rows": table,
        "seconds": time.perf_counter() - start,
        "machine": benchlib.machine(),
        "command": " ".join(sys.argv),
    }


def run_cost(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from rsajax.envs import lunar
    from rsajax.evaluation import sources
    from rsajax.models import ida

    n = args.cost_envs
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (n, 1)), jnp.float32)
    pilot = jax.random.uniform(jax.random.PRNGKey(0), (n, 2), minval=-1.0, maxval=1.0)
    out = {"envs": n, "repeats": args.cost_repeats, "kinds": {}}

    def time_it(copilot) -> float:
        act = jax.jit(lambda p, o, a, k: copilot.act(p, o, a, k, False))
        act(copilot.params, obs, pilot, jax.random.PRNGKey(1)).block_until_ready()
        times = []
        for i in range(args.cost_repeats):
            t0 = time.perf_counter()
            act(copilot.params, obs, pilot, jax.random.PRNGKey(i)).block_until_ready()
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    for row in args.row:
        name, source, options = parse_row(row)
        copilot = sources.load_copilot_source(source, args.env, release_dir=args.release, **options)
        if copilot is None:
            continue
        if isinstance(copilot.params, ida.IDACopilot):
            for goals in [int(g) for g in args.cost_goals.split(",")]:
                c = sources.load_copilot_source(
                    source, args.env, release_dir=args.release, **{**options, "n_goals": goals}
                )
                seconds = time_it(c)
                out["kinds"][f"{name} ({goals} goals)"] = {"goals": goals, "seconds": seconds}
                print(f"{name:>24} {goals:>4} goals  {seconds * 1e3:8.2f} ms per step", flush=True)
        else:
            seconds = time_it(copilot)
            out["kinds"][name] = {"seconds": seconds}
            print(f"{name:>24}             {seconds * 1e3:8.2f} ms per step", flush=True)
    out["machine"] = benchlib.machine()
    out["command"] = " ".join(sys.argv)
    return out


def markdown(result: dict) -> str:
    """The table: one row per copilot, success / crash / timeout per column."""
    columns = list(result["columns"])
    lines = [
        "| copilot | " + " | ".join(columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    for row, entry in result["rows"].items():
        cells = []
        for column in columns:
            c = entry["cells"][column]
            cells.append(f"{c['success']:.3f} / {c['crash']:.3f} / {c['timeout']:.3f}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def merge(paths: list[str]) -> dict:
    """Tables of the same rows, env, episodes and seed over different columns -> one."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    first = parts[0]
    out = {**first, "columns": {}, "rows": {}, "parts": []}
    for part in parts:
        for key in ("env", "episodes", "seed"):
            if part[key] != first[key]:
                raise SystemExit(f"--merge: {key} differs ({part[key]} vs {first[key]})")
        if list(part["rows"]) != list(first["rows"]):
            raise SystemExit("--merge: the tables have different rows")
        out["columns"].update(part["columns"])
        for row, entry in part["rows"].items():
            merged = out["rows"].setdefault(row, {**entry, "cells": {}})
            merged["cells"].update(entry["cells"])
        # a merged table keeps its parts' commands
        out["parts"].extend(
            part.get("parts") or [{"command": part["command"], "seconds": part["seconds"]}]
        )
    order = [c for c in COLUMNS if c in out["columns"]]
    out["columns"] = {c: out["columns"][c] for c in order}
    out["seconds"] = sum(p["seconds"] for p in parts)
    out.pop("command", None)
    return out


def gamma_plot(result: dict, path: str) -> None:
    """The diffusion copilot's trade-off: success, crash and the mean change to the pilot's
    action against gamma, one line per pilot column. Rows "none" (gamma 0) and those with a
    gamma option that load a diffusion file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = []
    for row, entry in result["rows"].items():
        if row == "none":
            points.append((0.0, entry))
        elif "gamma" in entry and "ida" not in entry["source"].lower():
            points.append((float(entry["gamma"]), entry))
    points.sort(key=lambda p: p[0])
    if len(points) < 2:
        raise SystemExit("--gamma-plot: needs the 'none' row and diffusion rows with ?gamma=")
    gammas = [g for g, _ in points]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for column in result["columns"]:
        for ax, key in zip(axes, ("success", "crash", "mean_residual_norm"), strict=True):
            ax.plot(gammas, [e["cells"][column][key] for _, e in points], marker="o", label=column)
    for ax, title in zip(axes, ("success", "crash", "mean |applied - pilot|"), strict=True):
        ax.set_title(title)
        ax.set_xlabel("gamma (forward-diffusion ratio)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(
        f"Diffusion copilot in {result['env']}: {result['episodes']} episodes a point, "
        f"seed {result['seed']}, {result['machine'].get('device_kind', '')}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    from rsajax.evaluation import sources

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="lunar_lander")
    ap.add_argument("--row", action="append", default=[], help="NAME=SOURCE[?gamma=G][&goals=N]")
    ap.add_argument("--columns", default=None, help=f"comma list of {', '.join(COLUMNS)}")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2026, help="evaluation seed (pick nothing by it)")
    ap.add_argument("--max-steps", type=int, default=1000)
    ap.add_argument("--release", default=str(sources.DEFAULT_RELEASE))
    ap.add_argument("--json", default=None, help="write the table (or the costs) here")
    ap.add_argument("--markdown", default=None, help="write the table as markdown here")
    ap.add_argument("--cost", action="store_true", help="time each copilot's act instead")
    ap.add_argument("--merge", nargs="+", default=None, help="join these table JSON files")
    ap.add_argument("--gamma-plot", default=None, help="draw the diffusion rows against gamma")
    ap.add_argument("--cost-envs", type=int, default=1000)
    ap.add_argument("--cost-repeats", type=int, default=20)
    ap.add_argument("--cost-goals", default="1,3,9,17,33,65")
    args = ap.parse_args(argv)
    if args.merge:
        result = merge(args.merge)
    elif not args.row:
        ap.error("give at least one --row")
    else:
        result = run_cost(args) if args.cost else run_table(args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.markdown and not args.cost:
        Path(args.markdown).write_text(markdown(result))
    if args.gamma_plot and not args.cost:
        gamma_plot(result, args.gamma_plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
