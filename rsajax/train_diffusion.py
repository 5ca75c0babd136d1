"""`python -m rsajax.train_diffusion`: train a diffusion copilot (and build its IDA copilot).

    python -m rsajax.train_diffusion --config configs/diffusion_lunar.yaml \\
        --out models/copilots/lunar_diffusion.npz --ida-out models/copilots/lunar_ida.npz

1. The expert (default the paper's TD3 lunar expert) flies `data.n_episodes` episodes of the
   world; the landed episodes' (goal-free state, expert action) pairs are the data
   (rsajax.training.diffusion.collect_pairs).
2. A DDPM is fitted to them (rsajax.training.diffusion.fit; rsajax.models.diffusion).
3. The model file `--out` (kind "diffusion_copilot") is written with the resolved config,
   the data's and the fit's facts in its header; with `--ida-out` also an IDA copilot (kind
   "ida_copilot": the same denoiser, the expert's critics and the candidate goals).

Fly them with `python -m rsajax.evaluate --copilot FILE` (its kind is read from the file).
Existing files are never overwritten.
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

from rsajax import config as config_lib
from rsajax.config import ConfigError
from rsajax.console import to_console
from rsajax.envs import make
from rsajax.evaluation.rollout import EvaluationError
from rsajax.evaluation.sources import DEFAULT_RELEASE, load_pilot, world_family
from rsajax.io import checkpoints as ckpt
from rsajax.io.model_files import ModelFileError
from rsajax.io.release import load_lunar_expert_q
from rsajax.io.torch_pickle import CheckpointError
from rsajax.models import diffusion, ida
from rsajax.pilots import factory as pilot_factory
from rsajax.training import diffusion as training

__all__ = ["train", "build_ida", "main"]

RELEASE_EXPERT = DEFAULT_RELEASE / pilot_factory.RELEASE_EXPERT["lunar"]


def _expert_file(config: training.DiffusionConfig) -> Path:
    """The expert's model file: the release's newest TD3 checkpoint, or `config.expert`."""
    source = RELEASE_EXPERT if config.expert == "release" else Path(config.expert)
    try:
        return pilot_factory.model_file(source, "expert")
    except pilot_factory.PilotSourceError as error:
        raise ConfigError(f"expert: {error}") from None


def train(
    config: training.DiffusionConfig, log=print, expert_path: Path | None = None
) -> tuple[diffusion.DiffusionCopilot, dict]:
    """Collect the expert's pairs and fit the DDPM: (model, facts for the file's header).
    `expert_path`: the expert's file when the caller has resolved it already."""
    world, params = make(config.world)
    family = world_family(config.world)
    expert_path = _expert_file(config) if expert_path is None else expert_path
    expert = load_pilot("expert", config.world, expert_path)
    key = jax.random.PRNGKey(config.seed)
    key_data, key_init, key_fit = jax.random.split(key, 3)
    start = time.perf_counter()
    pairs = training.collect_pairs(
        world,
        params,
        expert,
        family,
        config.data.n_episodes,
        key_data,
        keep=config.data.keep,
        random_action_prob=config.data.random_action_prob,
        max_steps=config.data.max_steps,
    )
    collect_s = time.perf_counter() - start
    log(
        f"data: {pairs.kept} of {pairs.episodes} episodes kept (expert success "
        f"{pairs.success_rate:.3f}), {len(pairs.states)} pairs, {collect_s:.0f} s"
    )
    schedule = diffusion.sigmoid_schedule(
        config.model.n_steps, config.model.beta_start, config.model.beta_end
    )
    model = diffusion.init_diffusion(
        key_init, family, int(world.action_size), schedule, config.model.hidden, config.model.gamma
    )
    start = time.perf_counter()

    def progress(entry):
        log(f"step {entry['step']:>6}  loss {entry['loss']:.4f}  {entry['seconds']:.0f} s")

    model, losses = training.fit(
        model,
        pairs,
        key_fit,
        steps=config.optim.steps,
        batch_size=config.optim.batch_size,
        learning_rate=config.optim.learning_rate,
        grad_clip=config.optim.grad_clip,
        chunk=config.optim.chunk,
        log=progress,
    )
    fit_s = time.perf_counter() - start
    facts = {
        "trained_in": config.world,
        "expert": str(expert_path),
        "data": {
            "episodes": pairs.episodes,
            "kept": pairs.kept,
            "pairs": int(len(pairs.states)),
            "expert_success": pairs.success_rate,
            "seconds": collect_s,
        },
        "fit": {
            "steps": int(len(losses)),
            "final_loss": float(np.mean(losses[-min(500, len(losses)) :])),
            "seconds": fit_s,
            "device": str(jax.devices()[0].device_kind),
        },
        "config": config_lib.to_dict(config),
        "git_commit": ckpt.git_commit(),
        "versions": ckpt.versions(),
    }
    return model, facts


def build_ida(
    model: diffusion.DiffusionCopilot, config: training.DiffusionConfig, critics: dict
) -> ida.IDACopilot:
    """The IDA copilot of a trained diffusion copilot, with the expert's `critics`
    (rsajax.io.release.load_lunar_expert_q's {"q1", "q2"})."""
    return ida.IDACopilot(
        diffusion=model.replace(gamma=float(config.ida.gamma)),
        q1=jax.tree.map(jnp.asarray, critics["q1"]),
        q2=jax.tree.map(jnp.asarray, critics["q2"]),
        goals=jnp.asarray(ida.candidate_goals(config.ida.n_goals)),
        margin=float(config.ida.margin),
        critic=config.ida.critic,
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m rsajax.train_diffusion", description=__doc__.split("\n")[0]
    )
    p.add_argument("--config", default=None, help="YAML preset (configs/diffusion_lunar.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any field")
    p.add_argument("--out", required=True, help="diffusion copilot file to write (.npz)")
    p.add_argument("--ida-out", default=None, help="also write the IDA copilot (.npz)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    to_console()
    try:
        config = training.load_config(args.config, args.set)
        outs = [Path(args.out)] + ([Path(args.ida_out)] if args.ida_out else [])
        for out in outs:
            if out.suffix != ".npz":
                raise ConfigError(f"{out}: model files end in .npz")
            if out.exists():
                raise ConfigError(f"{out}: already exists; refusing to overwrite it")
        expert_path = _expert_file(config)
        # the critics are read before training, so an expert without them (a project
        # expert) is refused at once rather than after the fit
        critics = load_lunar_expert_q(expert_path) if args.ida_out else None
        model, facts = train(config, expert_path=expert_path)
        written = [diffusion.save_diffusion(args.out, model, facts)]
        if args.ida_out:
            written.append(ida.save_ida(args.ida_out, build_ida(model, config, critics), facts))
    except (
        ConfigError,
        EvaluationError,
        ModelFileError,
        CheckpointError,
        FloatingPointError,
    ) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps({"written": [str(w) for w in written]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
