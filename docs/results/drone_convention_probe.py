"""Probe behind docs/results.md: which pilot action does the drone copilot need to see?

The project's PPO drone expert clips its Gaussian sample to [-1, 1]; the reference's drone
expert actor hands the raw sample to its residual wrapper, which feeds it to the copilot
and clips only the sum clip(a_h + a_r, -1, 1). This flies the laggy and noisy experts both
ways, without a copilot and with the released imitation copilot (sampled and mean), with
the matrix's keys (`evaluate.pilot_key`), and writes the rates to
docs/results/drone_pilot_action_convention_<world>.json.

    python docs/results/drone_convention_probe.py drone_reacher_paper 1000

An investigation record, not part of the package: it rebuilds the expert from
`rsajax.pilots.surrogates` internals to leave out the clip.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from rsajax import evaluate as ev
from rsajax.envs import make
from rsajax.evaluation import rollout, sources, stats
from rsajax.io.release import load_drone_expert
from rsajax.models.networks import GaussianPolicy, gaussian_sample
from rsajax.pilots import surrogates as pl

EXPERT = sources.DEFAULT_RELEASE / "drone_reacher_agent" / "ckpts" / "010485760.pt"


def raw_sample_expert(net) -> pl.Pilot:
    """The PPO drone expert returning its unclipped Gaussian sample (the reference's)."""
    mean, scale = pl._obs_input("drone", 15, "raw expert")
    module = GaussianPolicy(4, hidden=(128, 128))
    params = {"net": net, "obs_mean": mean, "obs_scale": scale}

    def act(params, state, obs, key):
        x = pl._normalised(params, obs, "drone", "raw expert")
        mu, log_std = module.apply(params["net"], x)
        return gaussian_sample(key, mu, log_std).astype(jnp.float32), state

    return pl.Pilot(params, pl._stateless_init, act, "drone_expert_raw", 4)


def main(world_name: str, episodes: int) -> dict:
    world, params = make(world_name)
    net = load_drone_expert(EXPERT)
    clipped, raw = pl.expert("drone", net), raw_sample_expert(net)
    variants = {
        "laggy clipped": pl.laggy(clipped),
        "laggy raw": pl.laggy(raw),
        "noisy clipped": pl.noisy(clipped),
        "noisy raw": pl.noisy(raw),
    }
    # One compile for all pilots and copilots per residual mode (as the matrix does).
    pilot_union = rollout.PilotUnion([ev._named(p, k, "") for k, p in variants.items()])
    copilot_union = rollout.CopilotUnion([None, sources.load_copilot_source("release", world_name)])
    out = {}
    for deterministic in (False, True):
        for i, name in enumerate(variants):
            key = sources.pilot_key(0, name.split()[0])
            for j, copilot_name in enumerate(("none", "release sampled")):
                if deterministic and j == 0:
                    continue  # no copilot: the mode does not matter
                if deterministic:
                    copilot_name = "release mean"
                start = time.perf_counter()
                result = rollout.evaluate(
                    world,
                    params,
                    pilot_union.select(i),
                    copilot_union.select(j),
                    episodes,
                    key,
                    1000,
                    deterministic_copilot=deterministic,
                    record_actions=True,
                )
                s = stats.summarize(result)
                action = result.pilot_action
                alive = np.broadcast_to(result.alive[..., None], action.shape)
                outside = float((np.abs(action) > 1.0)[alive].mean())
                row = {k: s[k] for k in ("success_rate", "crash_rate", "timeout_rate")}
                row.update(
                    mean_return=s["mean_return"],
                    mean_residual_norm=s["mean_residual_norm"],
                    pilot_action_outside_box=outside,
                    seconds=time.perf_counter() - start,
                )
                out[f"{name} / {copilot_name}"] = row
                print(f"{world_name} {name:14s} {copilot_name:16s} {row}", flush=True)
    path = Path(__file__).with_name(f"drone_pilot_action_convention_{world_name}.json")
    path.write_text(json.dumps({"world": world_name, "episodes": episodes, "cells": out}, indent=1))
    return out


if __name__ == "__main__":
    main(
        sys.argv[1] if len(sys.argv) > 1 else "drone_reacher_paper",
        int(sys.argv[2]) if len(sys.argv) > 2 else 1000,
    )
