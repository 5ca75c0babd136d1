"""The benchmark scripts run at tiny sizes and write the JSON their docs describe.

Each script runs as a subprocess through its CLI (as docs/performance.md runs it), on
the zero-cost affine world where the script allows one, so the quick tests stay within
seconds of compiling; the lunar scripts at tiny sizes are `slow`. The persistent
compilation cache of tests/conftest.py is passed on to the subprocesses.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
sys.path.insert(0, str(BENCH))

TINY_AFFINE = [
    "env.fuel_term=false",
    "ppo.rollout_steps=16",
    "ppo.minibatch_size=32",
    "ppo.epochs=1",
    "ppo.hidden=[16, 16]",
]


def run_script(name: str, args: list[str], tmp_path: Path, timeout: float = 600) -> dict:
    out = tmp_path / f"{name}.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    done = subprocess.run(
        [sys.executable, str(BENCH / f"{name}.py"), *args, "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=tmp_path,  # not the repo root: config paths must resolve anyway
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "|---|" in done.stdout, done.stdout  # the printed table
    payload = json.loads(out.read_text())
    machine = payload["machine"]
    for key in ("cpu_model", "cpu_cores", "load_average_start", "jax", "device_kind"):
        assert machine[key] not in (None, ""), key
    return payload


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_world_speed_writes_rows(tmp_path):
    payload = run_script(
        "bench_world_speed",
        ["--worlds", "affine", "--n-envs", "2,8", "--env-steps", "64", "--repeats", "2"],
        tmp_path,
    )
    rows = payload["rows"]
    assert [(r["world"], r["n_envs"]) for r in rows] == [("affine", 2), ("affine", 8)]
    assert [r["scan_length"] for r in rows] == [32, 10]  # 64 // n, at least min-length 10
    for r in rows:
        assert positive(r["steps_per_s"]) and len(r["times_s"]) == 2
        assert r["steps_per_s"] == pytest.approx(r["n_envs"] * r["scan_length"] / r["median_s"])


def test_world_speed_rejects_unknown_world(tmp_path):
    done = subprocess.run(
        [sys.executable, str(BENCH / "bench_world_speed.py"), "--worlds", "moon"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0 and "unknown ['moon']" in done.stderr


def test_rollout_speed_writes_rows(tmp_path):
    args = ["--configs", "configs/affine_test.yaml", "--n-envs", "4", "--length", "8"]
    args += ["--repeats", "1"] + [x for s in TINY_AFFINE for x in ("--set", s)]
    payload = run_script("bench_rollout_speed", args, tmp_path)
    (row,) = payload["rows"]
    assert row["world"] == "affine" and row["n_envs"] == 4 and row["scan_length"] == 8
    assert positive(row["steps_per_s"])


@pytest.mark.slow
def test_rollout_matches_the_trainers(tmp_path):
    """The benchmark's rollout step is the trainer's: from the same key, one rollout of
    `rollout_steps` steps leaves the worlds and the pilot's action where the trainer's
    first update leaves them (warm-up off, so both draw residuals)."""
    import bench_rollout_speed

    from rsajax import config as config_lib
    from rsajax.training import crppo

    sets = TINY_AFFINE + ["env.name=affine", "env.n_envs=4", "ppo.warmup_steps=0"]
    config = config_lib.load(REPO / "configs" / "affine_test.yaml", sets)
    trainer = crppo.make_trainer(config)
    key = jax.random.PRNGKey(3)
    ts, _ = trainer.run_chunk(trainer.init(key), 1)
    init, run = bench_rollout_speed.make_rollout(config, trainer.pilot)
    k_roll = jax.random.split(jax.random.split(key, 5)[0])[1]
    (_, env_state, _, pilot_action), _ = jax.jit(run, static_argnums=2)(
        init(key), k_roll, config.ppo.rollout_steps
    )
    np.testing.assert_array_equal(env_state.obs, ts.env_state.obs)
    np.testing.assert_array_equal(env_state.info["steps"], ts.env_state.info["steps"])
    np.testing.assert_array_equal(pilot_action, ts.pilot_action)


@pytest.mark.slow
def test_train_speed_writes_rows(tmp_path):
    args = ["--config", "configs/affine_test.yaml", "--n-envs", "4,6", "--repeats", "1"]
    args += [x for s in TINY_AFFINE for x in ("--set", s)]
    payload = run_script("bench_train_speed", args, tmp_path)
    rows = payload["rows"]
    assert [r["n_envs"] for r in rows] == [4, 6]
    # 6 x 16 = 96 steps: 32 divides it; 4 x 16 = 64 too
    assert [r["minibatch_size"] for r in rows] == [32, 32]
    assert [r["n_minibatches"] for r in rows] == [2, 3]
    for r in rows:
        assert positive(r["steps_per_s"]) and r["compile_s"] >= 0
        assert r["steps_per_call"] == r["n_envs"] * 16


@pytest.mark.slow  # a vmapped and a single trainer compiled in a subprocess (~35 s)
def test_sweep_speed_writes_both_rates(tmp_path):
    args = ["--config", "configs/sweep_affine_test.yaml", "--repeats", "1"]
    args += [x for s in TINY_AFFINE for x in ("--set", s)] + ["--set", "env.n_envs=4"]
    payload = run_script("bench_sweep_speed", args, tmp_path)
    assert payload["runs"] == ["affine_test_s0", "affine_test_s1"]
    assert payload["steps_per_run_per_call"] == 4 * 16
    assert positive(payload["sweep"]["steps_per_s"])
    assert [r["run"] for r in payload["alone"]] == ["affine_test_s0"]
    ratio = payload["sweep"]["steps_per_s"] / payload["alone"][0]["steps_per_s"]
    assert payload["ratio_sweep_to_alone"] == pytest.approx(ratio)


def test_fit_minibatch():
    import benchlib

    assert benchlib.fit_minibatch(1024, 256) == 256
    assert benchlib.fit_minibatch(96, 64) == 48
    assert benchlib.fit_minibatch(7, 4) == 1
    assert benchlib.fit_minibatch(100, 256) == 100


def test_ceiling_twin_of_an_unrolled_lander_is_a_valid_config():
    """The solver unroll is a lander setting (refused on other worlds), so the affine
    twin of a preset trained with it must drop it rather than carry an invalid config."""
    import bench_ceiling
    import bench_train_speed

    from rsajax import config as config_lib

    unrolled = ["env.solver_unroll=8"]
    preset = bench_train_speed.bench_config("configs/lunar_default.yaml", 8, unrolled)
    assert preset.env.solver_unroll == 8
    twin = bench_ceiling.affine_twin(preset)
    assert (twin.env.name, twin.env.solver_unroll, twin.env.fuel_term) == ("affine", 1, False)
    config_lib.validate(twin)  # raises on an invalid config
    assert twin.ppo == preset.ppo and twin.env.n_envs == preset.env.n_envs


@pytest.mark.slow
def test_ceiling_writes_fractions(tmp_path):
    """On the affine preset the 'preset' and its affine twin are the same computation,
    so the hand FLOP counts agree and the matmul rates are positive."""
    args = ["--config", "configs/affine_test.yaml", "--n-envs", "4", "--repeats", "1"]
    args += ["--matmul-chain", "20"] + [x for s in TINY_AFFINE for x in ("--set", s)]
    payload = run_script("bench_ceiling", args, tmp_path)
    (row,) = payload["rows"]
    assert row["preset"]["hand_flops"] == row["affine"]["hand_flops"]
    hand = row["preset"]["hand_flops"]
    # copilot 8 inputs, hidden 16: policy 2*(8*16 + 16*16 + 2*16*2), value 2*(8*16 + 16*16 + 16)
    assert hand["policy_forward"] == 2 * (8 * 16 + 16 * 16 + 2 * 16 * 2)
    assert hand["value_forward"] == 2 * (8 * 16 + 16 * 16 + 16)
    assert hand["pilot_forward"] == 0  # the affine expert has no network
    assert hand["update_per_step"] == 3 * (hand["policy_forward"] + hand["value_forward"])
    for m in payload["matmul"].values():
        assert positive(m["flops_per_s"])
    assert positive(row["train_fraction_of_ceiling"])
    xla = row["preset"]["xla_flops"]
    if xla["available"]:  # XLA counts at least the dense layers' multiply-adds
        assert xla["train_per_step"] >= 0.9 * hand["train_per_step"]


def test_original_pipeline_theirs_only(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("gymnasium")
    args = ["--no-ours", "--n-envs", "2", "--rollout-steps", "16", "--repeats", "1"]
    payload = run_script("bench_original_pipeline", args, tmp_path)
    theirs = payload["theirs"]
    assert theirs["backend"] == "torch" and theirs["n_envs"] == 2
    assert positive(theirs["rollout_steps_per_s"]) and positive(theirs["train_steps_per_s"])
    assert theirs["train_steps_per_s"] < theirs["rollout_steps_per_s"]
    assert payload["ours"] == []


def test_original_pipeline_subprocess_envs(tmp_path):
    """The paper's own execution model (a worker process per env) is measured beside the
    Python loop, and the ratios are taken against the faster of the two."""
    pytest.importorskip("torch")
    pytest.importorskip("gymnasium")
    args = ["--no-ours", "--n-envs", "2", "--rollout-steps", "16", "--repeats", "1"]
    payload = run_script(
        "bench_original_pipeline", args + ["--theirs-envs", "loop,subproc"], tmp_path
    )
    variants = payload["theirs_variants"]
    assert [v["envs"] for v in variants] == ["loop", "subproc"]
    for v in variants:
        assert v["n_envs"] == 2 and positive(v["train_steps_per_s"])
    fastest = max(v["train_steps_per_s"] for v in variants)
    assert payload["theirs"]["train_steps_per_s"] == fastest


@pytest.mark.slow
@pytest.mark.long  # ~160 s warm: the benchmark script end to end; CI's time goes elsewhere
def test_original_pipeline_with_ours(tmp_path):
    pytest.importorskip("torch")
    args = ["--n-envs", "2", "--rollout-steps", "128", "--repeats", "1"]
    payload = run_script("bench_original_pipeline", args, tmp_path, timeout=1800)
    (ours,) = payload["ours"]
    assert positive(ours["train_ratio"]) and positive(ours["rollout_ratio"])


def test_plot_writes_png(tmp_path):
    import bench_plot

    rows = [{"world": "affine", "n_envs": n, "steps_per_s": 10.0 * n} for n in (1, 4, 16)]
    data = {"benchmark": "world_speed", "machine": {"device_kind": "cpu"}, "rows": rows}
    src = tmp_path / "world.json"
    src.write_text(json.dumps(data))
    out = tmp_path / "perf_world.png"
    bench_plot.main([str(src), "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_interleaved_times_alternate_and_pair():
    """Calls alternate in ABBA order, each program gets `repeats` timings, and the paired
    ratio is the median of the per-round ratios."""
    import benchlib

    order = []
    calls = [lambda: order.append("a"), lambda: order.append("b")]
    times = benchlib.interleaved_times(calls, 3)
    assert order == ["a", "b", "b", "a", "a", "b"]
    assert [len(t) for t in times] == [3, 3] and all(x >= 0 for t in times for x in t)
    assert benchlib.paired_ratio([2.0, 3.0, 10.0], [1.0, 1.0, 2.0]) == 3.0
    with pytest.raises(ValueError):
        benchlib.paired_ratio([1.0], [1.0, 2.0])
    with pytest.raises(ValueError):
        benchlib.interleaved_times(calls, 0)


def _ceiling_payload(device, fractions):
    rows = []
    for n, fraction in fractions:
        twin = 1000.0 * n
        rows.append(
            {
                "n_envs": n,
                "rollout_steps": 32768 // n,
                "preset": {
                    "world": "lunar_lander_general",
                    "train": {"steps_per_s": twin * fraction},
                },
                "affine": {"world": "affine", "train": {"steps_per_s": twin}},
                "train_fraction_of_ceiling": fraction,
            }
        )
    return {"benchmark": "ceiling", "machine": {"device_kind": device}, "rows": rows}


def test_plot_reads_ceiling_rows(tmp_path):
    """A ceiling file gives the preset's and the twin's lines, or with --ceiling-fraction
    one line of fractions per device; other benchmarks are refused in that mode."""
    import bench_plot

    cpu = _ceiling_payload("cpu", [(1024, 0.3), (32, 0.2)])
    lines = bench_plot.ceiling_series(cpu)
    assert lines["lunar_lander_general, cpu"] == [(1024, 307_200.0), (32, 6_400.0)]
    assert lines["zero-cost twin, cpu"] == [(1024, 1_024_000.0), (32, 32_000.0)]
    assert bench_plot.fraction_series(cpu) == {"cpu": [(1024, 0.3), (32, 0.2)]}
    cpu["rows"][0]["train_fraction_paired"] = 0.25  # preferred where the run paired calls
    assert bench_plot.fraction_series(cpu) == {"cpu": [(1024, 0.25), (32, 0.2)]}
    paths = []
    for name, payload in (("cpu", cpu), ("gpu", _ceiling_payload("NVIDIA H100", [(512, 0.4)]))):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(payload))
    for extra in ([], ["--ceiling-fraction"]):
        out = tmp_path / f"ceiling{len(extra)}.png"
        bench_plot.main([*map(str, paths), "--out", str(out), *extra])
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    world = tmp_path / "world.json"
    world.write_text(json.dumps({"benchmark": "world_speed", "machine": {}, "rows": []}))
    with pytest.raises(SystemExit):
        bench_plot.main([str(world), "--out", str(tmp_path / "x.png"), "--ceiling-fraction"])


@pytest.mark.slow  # two trainer programs compiled in a subprocess: ~27 s with a cold cache
def test_ceiling_holds_the_batch_with_transitions(tmp_path):
    """--transitions gives each env count the rollout length that keeps the update's
    batch fixed; --skip-rollout leaves the rollout-alone rows out rather than faking them;
    an env count that does not divide the batch is refused."""
    args = ["--config", "configs/affine_test.yaml", "--n-envs", "4,8", "--transitions", "64"]
    args += ["--repeats", "1", "--matmul-chain", "5", "--skip-rollout"]
    args += [x for s in TINY_AFFINE if "rollout_steps" not in s for x in ("--set", s)]
    payload = run_script("bench_ceiling", args, tmp_path)
    assert [(r["n_envs"], r["rollout_steps"]) for r in payload["rows"]] == [(4, 16), (8, 8)]
    for row in payload["rows"]:
        assert row["preset"]["rollout"] is None and row["rollout_fraction_of_ceiling"] is None
        assert positive(row["train_fraction_of_ceiling"]) and positive(row["train_fraction_paired"])
        assert row["preset"]["train"]["steps_per_call"] == 64
        assert len(row["preset"]["train"]["times_s"]) == len(row["affine"]["train"]["times_s"]) == 1
    bad = subprocess.run(
        [sys.executable, str(BENCH / "bench_ceiling.py"), "--n-envs", "3", "--transitions", "64"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2
    assert "--transitions 64 is not a multiple of env counts [3]" in bad.stderr


@pytest.mark.slow  # two child processes compile the trainer: ~40 s
def test_memory_writes_rows_and_a_fit(tmp_path):
    args = ["--config", "configs/affine_test.yaml", "--n-envs", "4,64"]
    args += [x for s in TINY_AFFINE for x in ("--set", s)]
    payload = run_script("bench_memory", args, tmp_path)
    rows = payload["rows"]
    assert [r["n_envs"] for r in rows] == [4, 64] and all("error" not in r for r in rows)
    for r in rows:
        assert positive(r["xla_program_bytes"]) and positive(r["host_peak_bytes"])
    # more envs, more memory: the [rollout, n_envs] buffers grow with the count
    assert rows[1]["xla_program_bytes"] > rows[0]["xla_program_bytes"]
    fit = payload["fits"]["configs/affine_test.yaml"]
    assert fit["from_sizes"] == [4, 64] and positive(fit["bytes_per_env"])
    # the line through both sizes gives back the larger size's bytes
    predicted = fit["fixed_bytes"] + fit["bytes_per_env"] * 64
    assert predicted == pytest.approx(rows[1]["xla_program_bytes"])
    assert fit["largest_n_envs_extrapolated"] > 64


def test_largest_fit_arithmetic():
    import bench_memory

    rows = [
        {"n_envs": 10, "xla_program_bytes": 1_000 + 10 * 50},
        {"n_envs": 30, "xla_program_bytes": 1_000 + 30 * 50},
        {"n_envs": 20, "error": "timed out"},
    ]
    fit = bench_memory.largest_fit(rows, limit=1_000 + 50 * 1_000)
    assert fit["bytes_per_env"] == pytest.approx(50) and fit["fixed_bytes"] == pytest.approx(1_000)
    assert fit["largest_n_envs_extrapolated"] == 1_000
    assert bench_memory.largest_fit(rows[:1], limit=10**9) is None  # one size: no line


def test_lunar_constraint_parts_discounts_by_hand():
    import lunar_constraint_parts as parts

    rewards = np.array([[1.0, 1.0, 1.0, 5.0], [2.0, -4.0, 8.0, 8.0]])
    alive = np.array([[True, True, True, False], [True, True, False, False]])
    start, v_mean = parts.discounted(rewards, alive, 0.5)
    # episode 0: to-go 1.75, 1.5, 1 (the step after its end counts 0); episode 1: 0, -4
    np.testing.assert_allclose(start, [1.75, 0.0])
    np.testing.assert_allclose(v_mean, [(1.75 + 1.5 + 1.0) / 3, (0.0 - 4.0) / 2])


@pytest.mark.slow
@pytest.mark.long  # ~160 s warm: the benchmark script end to end
def test_lunar_constraint_parts_adds_up(tmp_path):
    out = tmp_path / "parts.json"
    done = subprocess.run(
        [sys.executable, str(BENCH / "lunar_constraint_parts.py"), "--episodes", "6",
         "noisy=none", "noisy=release", "--json", str(out)],
        capture_output=True, text=True, timeout=900, cwd=tmp_path,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(r["pilot"], r["copilot"]) for r in rows] == [("noisy", "none"), ("noisy", "release")]
    for r in rows:
        # every episode ends in exactly one way
        assert r["crash"] + r["rest"] + r["timeout"] == pytest.approx(1.0)
        assert 0.0 <= r["legs_down_at_end"] <= 2.0 and r["fuel_charged"] >= 0.0
    # without a copilot the applied action is the pilot's: the fuel term is 0, J = R_general
    assert rows[0]["residual_norm"] == 0.0 and rows[1]["residual_norm"] > 0.0
    assert rows[0]["J"] == pytest.approx(rows[0]["R_general"], abs=1e-4)
    assert rows[1]["J"] <= rows[1]["R_general"] + 1e-4  # the fuel term is never positive
    for r in rows:  # the discounted columns are reported at the presets' gamma
        assert r["gamma"] == 0.99 and math.isfinite(r["J_discounted"] + r["V_mean"])
