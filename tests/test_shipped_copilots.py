"""The shipped copilots against what docs/results.md reports for them (slow: each flies
200 fresh episodes on the CPU and needs the paper's release in ../shared).

One-sided exact binomial tests at the 0.1% level: a copilot whose true crash rate is the
bound fails with probability below 1e-3, one clearly above it fails most of the time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from rsajax import evaluate

REPO = Path(__file__).resolve().parents[1]
RELEASE = REPO.parent / "shared" / "rsa_release"
HELD_OUT = "bc6,bc7,bc8,bc9,bc10,bc11"


def p_at_least(k: int, n: int, p: float) -> float:
    """P(X >= k) for X ~ Binomial(n, p)."""
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k, n + 1))


def p_at_most(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    return 1.0 - p_at_least(k + 1, n, p)


def _scores(tmp_path, model, pilot, n, env="drone_reacher_paper", extra=()):
    """Scores of `model` with `pilot` on n fresh episodes (rsajax.evaluate's JSON)."""
    out = tmp_path / f"{pilot}.json"
    code = evaluate.main(
        ["--env", env, "--pilot", pilot, *extra, "--copilot", str(model),
         "--episodes", str(n), "--seed", "12345",  # not the seed measured
         "--release", str(RELEASE), "--json", str(out)]
    )  # fmt: skip
    assert code == 0
    return json.loads(out.read_text())


def _lunar_counts(tmp_path, name, pilot, n):
    """(scores, successes, crashes) of models/copilots/<name> with `pilot` on n fresh
    lunar_lander episodes; skips where the release's expert (the pilot's base) is absent."""
    if not RELEASE.is_dir():
        pytest.skip(f"{RELEASE} (the release's expert) is not here")
    summary = _scores(tmp_path, REPO / "models" / "copilots" / name, pilot, n, env="lunar_lander")
    return summary, round(summary["success_rate"] * n), round(summary["crash_rate"] * n)


@pytest.mark.slow
def test_held_out_people_do_not_crash_with_the_half_trained_copilot(tmp_path):
    model = REPO / "models" / "copilots" / "drone_imitation_bc0-5.npz"
    if not RELEASE.is_dir():
        pytest.skip(f"{RELEASE} (the BC models) is not here")
    n = 200
    summary = _scores(tmp_path, model, "imitation", n, env="drone_reacher",
                      extra=("--pilot-models-include", HELD_OUT))  # fmt: skip
    crashes = round(summary["crash_rate"] * n)
    # docs/results.md: 0 of 1000 crash (0.95 alone); the drone bound is 0.02
    assert p_at_least(crashes, n, 0.02) > 1e-3, summary
    assert summary["mean_residual_norm"] > 0.0  # the copilot really acted


@pytest.mark.slow
def test_drone_imitation_copilot_meets_both_drone_targets(tmp_path):
    """docs/results.md: with the imitation surrogate crash 0.007 (target <= 0.02), with
    the noisy expert success 0.866 (target >= 0.85), 1000 episodes each."""
    model = REPO / "models" / "copilots" / "drone_imitation.npz"
    if not RELEASE.is_dir():
        pytest.skip(f"{RELEASE} (the release's pilots) is not here")
    n = 200
    people = _scores(tmp_path, model, "imitation", n)
    assert p_at_least(round(people["crash_rate"] * n), n, 0.02) > 1e-3, people
    noisy = _scores(tmp_path, model, "noisy", n)
    successes = round(noisy["success_rate"] * n)
    # P(X <= successes) under success = 0.85: too few successes fail the test
    assert p_at_most(successes, n, 0.85) > 1e-3, noisy


@pytest.mark.slow
def test_lunar_paper_laggy_copilot_helps_the_laggy_pilot_as_the_papers_does(tmp_path):
    """docs/results.md: the paper-exact laggy preset (seed 0, 100M steps at 2048 x 16)
    with the laggy pilot 0.607 success / 0.346 crash on 1000 episodes (paper 0.552 /
    0.397), where the pilot alone gives 0.401 / 0.569 (0.413 / 0.555 on seed 0). On 200
    fresh episodes the copilot must beat the pilot alone significantly: a copilot no
    better than no copilot fails (crash at the 0.1% level, success at 1%); the shipped
    one fails by chance with probability about 0.1% each."""
    n = 200
    name = "lunar_paper_laggy_2048x16.npz"
    laggy, successes, crashes = _lunar_counts(tmp_path, name, "laggy", n)
    assert p_at_least(successes, n, 0.413) < 1e-2, laggy
    assert p_at_most(crashes, n, 0.555) < 1e-3, laggy


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        # seed 5 of the GPU sweep (64.7M): 0.888 / 0.054 (seed 0), 0.899 / 0.057 (seed 1)
        "lunar_noisy_gamma999_s5.npz",
        # the CPU run's final copilot (100M): 0.817 / 0.071 (seed 0), 0.839 / 0.074 (seed 1)
        "lunar_noisy_gamma999.npz",
        # its best-feasible copilot (69.6M): 0.819 / 0.078 (seed 0), 0.846 / 0.072 (seed 1)
        "lunar_noisy_gamma999_best.npz",
        # the fast recipe (the main job's, seed 0, 100M at 2048 x 16 on an H200): 0.828 /
        # 0.073 (evaluation seed 2026)
        "lunar_fast_noisy.npz",
    ],
)
def test_lunar_noisy_gamma999_copilot_meets_the_noisy_pilot_targets(tmp_path, name):
    """docs/results.md: with the noisy pilot 0.82-0.90 success and 0.054-0.078 crash on
    1000 episodes per seed, against the issue's targets of >= 0.75 / <= 0.08. On 200
    fresh episodes: too few successes for 0.75, or too many crashes for 0.08, at the 0.1%
    level fail (alone the noisy pilot succeeds 0.237 and crashes 0.759; the gamma 0.99
    copilot: 0.503 / 0.129). 200 episodes cannot tell 0.07 from 0.08; a copilot that
    crashes 0.16 fails two times in three, one at 0.057 about once in a million."""
    n = 200
    noisy, successes, crashes = _lunar_counts(tmp_path, name, "noisy", n)
    assert p_at_most(successes, n, 0.75) > 1e-3, noisy
    assert p_at_least(crashes, n, 0.08) > 1e-3, noisy


@pytest.mark.slow
def test_lunar_fast_noisy_copilot_meets_the_laggy_pilot_targets(tmp_path):
    """docs/results.md: the fast recipe's noisy copilot with the laggy pilot 0.830 success /
    0.068 crash on 1000 episodes (paper 0.828 / 0.073), against the targets of >= 0.75 /
    <= 0.12 (the laggy pilot alone: 0.401 / 0.569). Tested as the noisy-pilot targets
    above, at the 0.1% level on 200 fresh episodes."""
    n = 200
    laggy, successes, crashes = _lunar_counts(tmp_path, "lunar_fast_noisy.npz", "laggy", n)
    assert p_at_most(successes, n, 0.75) > 1e-3, laggy
    assert p_at_least(crashes, n, 0.12) > 1e-3, laggy


# The diffusion and IDA copilots (benchmarks/copilot_kinds.py; docs/results.md, "Three kinds
# of copilot"), trained on an H200 by configs/diffusion_lunar.yaml. Each flies 200 fresh
# episodes on the CPU (evaluation seed 12345; the table's is 2026).


@pytest.mark.slow
def test_lunar_diffusion_copilot_meets_the_success_target_with_the_noisy_pilot(tmp_path):
    """docs/results.md: gamma 0.4 with the paper's noisy pilot 0.741 success / 0.139 crash on
    1000 episodes (alone 0.252 / 0.742), against the issue's >= 0.60 / <= 0.10: the success
    target is met, the crash target is not. On 200 fresh episodes: too few successes for
    0.60 fail at the 0.1% level, and so do crashes no fewer than the pilot's alone."""
    n = 200
    noisy, successes, crashes = _lunar_counts(tmp_path, "lunar_diffusion.npz", "noisy", n)
    assert p_at_most(successes, n, 0.60) > 1e-3, noisy
    assert p_at_most(crashes, n, 0.742) < 1e-3, noisy
    assert noisy["copilot"].endswith("(diffusion, gamma 0.4)"), noisy


@pytest.mark.slow
def test_lunar_ida_copilot_keeps_the_experts_success(tmp_path):
    """IDA's claim: it never degrades a good pilot. docs/results.md: the expert alone 0.977
    success, with IDA 0.979 (1000 episodes); the issue's bound is 0.95 of the expert's,
    0.928. Too few successes for 0.928 fail at the 0.1% level on 200 fresh episodes."""
    n = 200
    expert, successes, _ = _lunar_counts(tmp_path, "lunar_ida.npz", "expert", n)
    assert p_at_most(successes, n, 0.95 * 0.977) > 1e-3, expert
    assert "IDA" in expert["copilot"], expert


@pytest.mark.slow
@pytest.mark.long  # ~4 min on the 2-core CPU; CI flies the IDA copilot with the expert above
def test_lunar_ida_copilot_meets_both_targets_with_the_diffusion_papers_noisy_pilot(tmp_path):
    """docs/results.md: with the diffusion paper's noisy pilot (noise 0.3) IDA 0.914 / 0.075
    and diffusion 0.900 / 0.057 (1000 episodes; alone 0.774 / 0.222): IDA's success at
    least the diffusion copilot's and crash <= 0.10. On 200 fresh episodes: success below
    the diffusion copilot's 0.900 or crash above 0.10 fail at the 0.1% level (200 episodes
    cannot tell 0.914 from 0.900; the test catches an IDA clearly below it)."""
    n = 200
    if not RELEASE.is_dir():
        pytest.skip(f"{RELEASE} (the release's expert) is not here")
    model = REPO / "models" / "copilots" / "lunar_ida.npz"
    noisy = _scores(tmp_path, model, "noisy", n, env="lunar_lander", extra=("--p-noise", "0.3"))
    successes, crashes = round(noisy["success_rate"] * n), round(noisy["crash_rate"] * n)
    assert p_at_most(successes, n, 0.900) > 1e-3, noisy
    assert p_at_least(crashes, n, 0.10) > 1e-3, noisy
