"""`python -m rsajax.experts`: train this project's own expert pilots with Brax's PPO, or fly one.

Training: rsajax.pilots.expert_training; the model files: rsajax.pilots.expert_files.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import jax
import yaml

from rsajax.console import to_console
from rsajax.envs import make
from rsajax.evaluation import rollout as ev
from rsajax.evaluation import stats
from rsajax.evaluation.report import format_summary
from rsajax.pilots.expert_files import (
    EXPERT_ENVS,
    ExpertError,
    TargetVisibleWorld,
    load_expert,
    read_expert,
    save_expert,
)
from rsajax.pilots.expert_training import load_config, train

__all__ = ["evaluate_expert", "main"]


def evaluate_expert(
    path: str | os.PathLike, n_episodes: int = 1000, seed: int = 0, max_steps: int = 1000
) -> dict:
    """Fly the expert `n_episodes` times with `rsajax.evaluation.rollout.evaluate` (no copilot) and
    return `stats.summarize`'s scores, plus the env and file."""

    header, _ = read_expert(path)
    env = header["env"]
    world, params = make(env)
    if env == "lunar_reacher":
        world = TargetVisibleWorld(world)
    pilot = load_expert(path)
    result = ev.evaluate(
        world, params, pilot, None, n_episodes, jax.random.PRNGKey(seed), max_steps
    )
    summary = stats.summarize(result)
    summary.update(env=env, model=str(path), seed=seed)
    return summary


# ------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rsajax.experts", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train an expert with Brax's PPO and write its model file")
    t.add_argument("--env", required=True, choices=EXPERT_ENVS)
    t.add_argument("--out", required=True, help="model file to write (.npz, must not exist)")
    t.add_argument("--preset", default=None, help="YAML preset (default configs/expert_<env>.yaml)")
    t.add_argument("--steps", type=int, default=None, help="num_timesteps")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--num-envs", type=int, default=None)
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any field")
    t.add_argument("--evaluate", type=int, default=0, help="then fly this many episodes")
    t.add_argument("--init", default=None, help="expert file to resume from (its Brax trees)")
    t.add_argument(
        "--time-limit", type=float, default=None, help="seconds; stop at the next progress point"
    )
    t.add_argument(
        "--snapshots", default=None, help="folder for a model file at every progress point"
    )
    e = sub.add_parser("evaluate", help="fly an expert (rsajax.evaluation.rollout.evaluate)")
    e.add_argument("model")
    e.add_argument("--episodes", type=int, default=1000)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", default=None, help="write the scores here")
    return p


def _overrides(args) -> dict:

    out = {"num_timesteps": args.steps, "seed": args.seed, "num_envs": args.num_envs}
    for item in args.set:
        if "=" not in item:
            raise ExpertError(f"--set {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(text)
    return out


def _print_summary(summary: dict) -> None:

    print(f"{summary['env']}  {summary['model']}  seed={summary['seed']}")
    print(format_summary(summary))


def main(argv: list[str] | None = None) -> int:
    to_console()
    args = build_parser().parse_args(argv)
    try:
        if args.command == "train":
            out = Path(args.out)
            if out.exists():
                raise ExpertError(f"{out}: already exists; refusing to overwrite it")
            if out.suffix != ".npz":
                raise ExpertError(f"{out}: model files end in .npz")
            config = load_config(args.env, args.preset, _overrides(args))
            print(f"training {config.env}: {config}", flush=True)
            command = "python -m rsajax.experts " + shlex.join(
                sys.argv[1:] if argv is None else argv
            )
            started = time.perf_counter()

            def snapshot(step: int, params: dict, brax_params: Any) -> None:
                seconds = round(time.perf_counter() - started, 1)
                record = {"steps": step, "seconds": seconds, "brax_params": brax_params}
                record["init_from"] = args.init
                file = Path(args.snapshots) / f"{out.stem}_step{step:011d}.npz"
                save_expert(file, config, params, record, command)

            tanh_params, record = train(
                config,
                progress=lambda s: print(s, flush=True),
                snapshot=snapshot if args.snapshots else None,
                time_limit_s=args.time_limit,
                init_from=args.init,
            )
            save_expert(out, config, tanh_params, record, command)
            print(f"wrote {out} ({out.stat().st_size} bytes) after {record['seconds']:.0f} s")
            if args.evaluate:
                _print_summary(evaluate_expert(out, args.evaluate))
        else:
            summary = evaluate_expert(args.model, args.episodes, args.seed)
            _print_summary(summary)
            if args.json:
                Path(args.json).write_text(json.dumps(summary, indent=1, default=float))
    except ExpertError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
