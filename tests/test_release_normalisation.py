"""Which observation normalisation the released lunar BC models were flown with.

The lunar BC checkpoints carry their own `ob_mean`/`ob_std`, which differ from the
spec's table (e.g. mean[1] 0.8651 vs 0.7034). The Box2D traces record the actions those
models took in the original world, so the likelihood of the recorded actions tells which
normalisation produced them: the spec's explains them far better, so the pilots use it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rsajax.io.release import obs_stats_of_checkpoint
from rsajax.io.torch_pickle import read_checkpoint
from rsajax.pilots.surrogates import obs_normalisation

SHARED = Path(__file__).resolve().parents[2] / "shared"
TRACES = SHARED / "box2d_traces" / "traces.npz"
BC_GLOB = "rsa_release/behavioral_cloning_agents_lunar/*/ckpts/*.pt"

pytestmark = pytest.mark.skipif(
    not TRACES.exists() or not list(SHARED.glob(BC_GLOB)),
    reason="needs ../shared/box2d_traces and ../shared/rsa_release (not in a plain clone)",
)


def _log_density(model: dict, x: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Per-step Gaussian log-density [N] of `action` [N, 2] under a BC model on `x` [N, 9]."""
    h = np.maximum(x @ model["fc1.weight"].T + model["fc1.bias"], 0.0)
    h = np.maximum(h @ model["fc2.weight"].T + model["fc2.bias"], 0.0)
    mu = h @ model["dist.fc_mean.weight"].T + model["dist.fc_mean.bias"]
    log_std = np.clip(h @ model["dist.fc_logstd.weight"].T + model["dist.fc_logstd.bias"], -20, 2)
    z = (action - mu) / np.exp(log_std)
    return np.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), axis=1)


def test_spec_normalisation_explains_the_recorded_bc_actions():
    traces = np.load(TRACES)
    columns = list(traces["columns"])
    init_columns = list(traces["init_columns"])
    obs_cols = [columns.index(f"obs{i}") for i in range(9)]
    init_obs_cols = [init_columns.index(f"obs{i}") for i in range(9)]
    act_cols = [columns.index("action0"), columns.index("action1")]
    steps = traces["steps"]
    obs_list, act_list = [], []
    episodes = np.where((traces["ep_pilot"] == "imitation") & ~traces["ep_copilot"])[0]
    for e in episodes:
        s, t = traces["ep_start"][e], traces["ep_end"][e]
        # the action of step k was chosen on the observation left by step k-1
        first = traces["ep_init"][e][init_obs_cols][None]
        obs_list.append(np.vstack([first, steps[s : t - 1, obs_cols]]))
        act_list.append(steps[s:t, act_cols])
    obs, action = np.vstack(obs_list), np.vstack(act_list)
    interior = np.all(np.abs(action) < 1.0, axis=1)  # clipped samples carry no density
    assert interior.sum() > 500

    spec_mean, spec_std = (np.asarray(a)[:9] for a in obs_normalisation("lunar"))
    models, stored = [], []
    for path in sorted(SHARED.glob(BC_GLOB)):
        ckpt = read_checkpoint(path)
        models.append(ckpt["model"])
        stored.append(obs_stats_of_checkpoint(ckpt))

    def mixture_loglik(stats) -> float:
        per_model = np.array(
            [
                _log_density(m, (obs - mean[:9]) / np.maximum(std[:9], 0.01), action)
                for m, (mean, std) in zip(models, stats, strict=True)
            ]
        )
        top = per_model.max(axis=0)
        mixture = top + np.log(np.mean(np.exp(per_model - top), axis=0))
        return float(mixture[interior].mean())

    with_spec = mixture_loglik([(spec_mean, spec_std)] * len(models))
    with_stored = mixture_loglik(stored)
    # measured: 2.67 vs -0.26 nats per step; a margin of 1 nat is decisive either way
    assert with_spec > with_stored + 1.0, (with_spec, with_stored)
