"""The released TD3 expert lands in the JAX Lunar Lander (slow; needs ../shared).

In the paper's Box2D world the expert lands nearly always (20/20 in the traces).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import lunar_fidelity  # noqa: E402

from rsajax.envs import lunar  # noqa: E402


@pytest.mark.slow
def test_expert_lands_nearly_always():
    if not lunar_fidelity.RELEASE.exists():
        pytest.skip(f"release models not found at {lunar_fidelity.RELEASE}")
    pilots, _ = lunar_fidelity.load_models()
    fly = lunar_fidelity.make_fly(pilots["expert"], None, 100, lunar.LunarParams())
    out = jax.tree.map(np.asarray, fly(jax.random.PRNGKey(0)))
    assert out["finished"].mean() == 1.0
    assert out["success"].mean() >= 0.9, out["success"].mean()
    assert out["crash"].mean() <= 0.05
