"""Record what training, sweeping, evaluation and play compute, and compare two records.

    python benchmarks/behaviour_snapshot.py record OUT [--no-lunar]
    python benchmarks/behaviour_snapshot.py compare OUT_A OUT_B

A refactor that should not change behaviour records before and after and compares: every
number of every record must match exactly (the command says which differ and by how much
otherwise). Recorded, each with fixed seeds:

- pilots.json: the first actions of every pilot the config can name (crppo.make_pilot) and
  every pilot evaluation can load (sources.load_pilot), on fixed observations;
- train_*.json: the metrics of a few updates and a digest of the final train state, for
  variants of the tests' tiny affine setup (in process) and for the CLI
  (python -m rsajax.train) on the affine setup and the lunar paper preset at tiny size;
- sweep.json: the metrics of a two-run sweep (python -m rsajax.sweep);
- eval_*.json: per-episode outcomes of evaluate() and the CLI's summary on the lander
  with the release's pilots and copilot;
- play.json: a few steps of play_loop.Stepper with a copilot.

Wall-clock fields (wall_s, seconds, took...) are dropped. Needs the paper's release in
../shared/rsa_release for the lunar records (--no-lunar skips them).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's rsajax, not another editable install's
RELEASE = (ROOT.parent / "shared" / "rsa_release").resolve()  # one path from any checkout
TIME_KEYS = {"wall_s", "seconds", "compile_s", "elapsed_s", "steps_per_s", "took_s"}

sys.path.insert(0, str(ROOT / "tests"))
from tiny_affine import TINY_AFFINE as _TESTS_TINY_AFFINE  # noqa: E402  the tests' setup

TINY_AFFINE = [*_TESTS_TINY_AFFINE, "total_steps=320"]
AFFINE_VARIANTS = {
    "default": [],
    "reset_pool": ["env.reset_pool=8", "env.stagger_start=true"],
    "pid": ["lagrange.method=pid", "lagrange.pid_kp=0.1", "lagrange.pid_ki=0.01"],
    "laggy_shared": ["pilot.kind=laggy", "pilot.shared_draws=true", "ppo.loss_form=separate"],
    "bootstrap_goal": ["ppo.time_limit=bootstrap", "copilot.sees_goal=true"],
    "expert_fixed": ["pilot.kind=expert", "lagrange.method=fixed"],
    "zero": ["pilot.kind=zero", "ppo.normalize_advantages=false"],
}
EVAL_FIELDS = ("success", "crash", "timeout", "unfinished", "goal_return", "length",
               "residual_norm", "applied_change_norm", "alive", "pilot_action",
               "applied_action")  # fmt: skip
LUNAR_TINY = [
    "total_steps=1024",
    "env.n_envs=8",
    "ppo.rollout_steps=32",
    "ppo.minibatch_size=64",
    "ppo.epochs=2",
    "ppo.warmup_steps=256",
    "lagrange.start_step=512",
    "log.updates_per_chunk=2",
]


def _numbers(tree):
    """Nested lists / floats of a pytree of arrays (for JSON)."""
    import jax

    return [np.asarray(x).tolist() for x in jax.tree.leaves(tree)]


def _digest(tree) -> str:
    import jax

    h = hashlib.sha256()
    for x in jax.tree.leaves(tree):
        a = np.asarray(x)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def _write(out: Path, name: str, payload) -> None:
    (out / name).write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out / name}", flush=True)


def _run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def record_pilots(out: Path, lunar: bool) -> None:
    import jax
    import jax.numpy as jnp

    from rsajax import config as C
    from rsajax.evaluation import sources
    from rsajax.training import crppo
    from rsajax.training import spec as train_spec

    def roll(pilot, obs_size, n=3, steps=6):
        obs = jax.random.normal(jax.random.PRNGKey(7), (steps, n, obs_size), jnp.float32)
        state = pilot.init(jax.random.PRNGKey(1), n)
        actions = []
        for t in range(steps):
            a, state = pilot.act(pilot.params, state, obs[t], jax.random.PRNGKey(10 + t))
            actions.append(np.asarray(a).tolist())
        done = jnp.asarray([True, False, True][:n])
        from rsajax.pilots import surrogates as P

        state = P.reset_done(pilot, state, done, jax.random.PRNGKey(99))
        a, _ = pilot.act(pilot.params, state, obs[0], jax.random.PRNGKey(100))
        return {"name": pilot.name, "actions": actions, "after_reset": np.asarray(a).tolist()}

    records = {}
    cases = {
        "affine_noisy": ["env.name=affine", "pilot.kind=noisy"],
        "affine_laggy": ["env.name=affine", "pilot.kind=laggy"],
        "affine_expert": ["env.name=affine", "pilot.kind=expert"],
        "affine_zero": ["env.name=affine", "pilot.kind=zero"],
        "lunar_scripted_noisy": ["env.name=lunar_lander", "pilot.source=scripted"],
        "lunar_scripted_laggy_shared": [
            "env.name=lunar_lander",
            "pilot.source=scripted",
            "pilot.kind=laggy",
            "pilot.shared_draws=true",
        ],
        "lunar_project_expert": [
            "env.name=lunar_lander",
            "pilot.source=project",
            "pilot.kind=expert",
        ],
        "drone_project_noisy": ["env.name=drone_reacher", "pilot.source=project"],
    }
    if lunar:
        rel = f"pilot.release_dir={RELEASE}"
        cases.update(
            {
                "lunar_release_noisy": ["env.name=lunar_lander", rel],
                "lunar_release_imitation": ["env.name=lunar_lander", rel, "pilot.kind=imitation"],
                "lunar_release_imitation_sub": [
                    "env.name=lunar_lander",
                    rel,
                    "pilot.kind=imitation",
                    "pilot.bc_models=[bc0, bc2]",
                    "pilot.shared_draws=true",
                ],
                "drone_release_laggy": ["env.name=drone_reacher", rel, "pilot.kind=laggy"],
                "drone_release_imitation": ["env.name=drone_reacher", rel, "pilot.kind=imitation"],
            }
        )
    sizes = {"affine": 7, "lunar": 31, "drone": 15}
    for name, overrides in cases.items():
        if not name.startswith("lunar"):
            overrides = [*overrides, "env.fuel_term=false"]  # the lander's term alone
        config = C.load(None, overrides)
        world, params = train_spec.make_config_world(config.env)
        if hasattr(crppo, "make_pilot"):  # before issue 22's pilot factory
            pilot = crppo.make_pilot(config, world, params)
        else:
            from rsajax.pilots.factory import pilot_from_config

            pilot = pilot_from_config(config, params)
        records[f"config:{name}"] = roll(pilot, sizes[name.split("_")[0]])
    loads = [("lunar_lander", k) for k in ("expert", "laggy", "noisy", "imitation", "zero")]
    loads += [("drone_reacher", k) for k in ("expert", "noisy", "imitation")]
    if lunar:
        for world_name, kind in loads:
            pilot = sources.load_pilot(kind, world_name, release_dir=RELEASE)
            records[f"load:{world_name}:{kind}"] = roll(pilot, sizes[world_name.split("_")[0]])
    expert_file = ROOT / "models" / "experts" / "lunar_lander.npz"
    pilot = sources.load_pilot("laggy", "lunar_lander", expert_file)
    records["load:lunar_lander:laggy:project_file"] = roll(pilot, 31)
    _write(out, "pilots.json", records)


def record_training(out: Path) -> None:
    import jax

    from rsajax import config as C
    from rsajax.training import crppo

    for name, extra in AFFINE_VARIANTS.items():
        config = C.load(None, TINY_AFFINE + extra)
        trainer = crppo.make_trainer(config)
        state = trainer.init(jax.random.PRNGKey(3))
        state, m1 = trainer.run_chunk(state, 2)
        state, m2 = trainer.run_chunk(state, 3)
        metrics = {k: np.concatenate([np.asarray(m1[k]), np.asarray(m2[k])]).tolist() for k in m1}
        _write(
            out,
            f"train_api_{name}.json",
            {"metrics": metrics, "state": _digest(state), "copilot": _numbers(state.copilot)[:2]},
        )
    # one rollout alone (Trainer.rollout, used by benchmarks)
    config = C.load(None, TINY_AFFINE)
    trainer = crppo.make_trainer(config)
    state = trainer.init(jax.random.PRNGKey(5))
    state, traj, last_value = trainer.rollout(state, jax.numpy.asarray(False))
    _write(out, "rollout_api.json", {"traj": _digest(traj), "last": _digest(last_value),
                                     "state": _digest(state)})  # fmt: skip


def _metrics_rows(path: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIME_KEYS} for row in _jsonl(path)]


def record_cli(out: Path, lunar: bool) -> None:
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sets = [a for s in TINY_AFFINE for a in ("--set", s)]
        _run([py, "-m", "rsajax.train", "--config", "configs/affine_test.yaml", *sets,
              "--run-dir", str(tmp / "affine")])  # fmt: skip
        _write(out, "train_cli_affine.json", _metrics_rows(tmp / "affine" / "metrics.jsonl"))
        _run([py, "-m", "rsajax.sweep", "--config", "configs/sweep_affine_test.yaml",
              "--set", "total_steps=20480", "--run-dir", str(tmp / "sweep")])  # fmt: skip
        sweep = {}
        for path in sorted((tmp / "sweep").rglob("metrics.jsonl")):
            sweep[str(path.relative_to(tmp / "sweep"))] = _metrics_rows(path)
        _write(out, "sweep.json", sweep)
        if not lunar:
            return
        sets = [a for s in LUNAR_TINY for a in ("--set", s)]
        release = f"pilot.release_dir={RELEASE}"
        _run([py, "-m", "rsajax.train", "--config", "configs/paper/lunar_noisy.yaml", *sets,
              "--set", release, "--run-dir", str(tmp / "lunar")])  # fmt: skip
        _write(out, "train_cli_lunar_noisy.json", _metrics_rows(tmp / "lunar" / "metrics.jsonl"))
        _run([py, "-m", "rsajax.evaluate", "--env", "lunar_lander", "--pilot", "noisy",
              "--copilot", "release", "--episodes", "6", "--max-steps", "150", "--seed", "2",
              "--release", str(RELEASE), "--json", str(tmp / "eval.json"),
              "--compile-cache", ""])  # fmt: skip
        summary = json.loads((tmp / "eval.json").read_text())
        _write(out, "eval_cli.json", {k: v for k, v in summary.items() if k not in TIME_KEYS})


def record_eval_api(out: Path) -> None:
    import jax

    from rsajax.envs import make
    from rsajax.evaluation import rollout, sources

    world, params = make("lunar_lander")
    pilot = sources.load_pilot("laggy", "lunar_lander", release_dir=RELEASE)
    copilot = sources.load_copilot_source("release", "lunar_lander", release_dir=RELEASE)
    result = rollout.evaluate(
        world, params, pilot, copilot, 5, jax.random.PRNGKey(4), 120, record_actions=True
    )
    payload = {k: np.asarray(getattr(result, k)).tolist() for k in EVAL_FIELDS}
    _write(out, "eval_api.json", payload)


def record_play(out: Path) -> None:
    import jax

    from rsajax.envs import make
    from rsajax.evaluation import rollout
    from rsajax.human import play_loop
    from rsajax.models import copilot as cp

    world, params = make("affine")
    copilot_params = cp.init_copilot(jax.random.PRNGKey(0), "affine", 7, 2, (16, 16), True, 1.0)
    copilot = rollout.Copilot(copilot_params, cp.copilot_act, "random")
    rows = []
    for gain in (1.0, 0.0):
        stepper = play_loop.Stepper("affine", copilot, 3, world=world, params=params)
        stepper.residual_gain = gain
        stepper.reset()
        for t in range(8):
            r = stepper.step(np.asarray([0.3 * np.sin(t), -0.2], np.float32))
            rows.append([r.obs.tolist(), r.residual.tolist(), r.applied_action.tolist(), r.reward,
                         r.done])  # fmt: skip
    _write(out, "play.json", rows)


def record(out: Path, lunar: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    record_pilots(out, lunar)
    record_play(out)
    record_training(out)
    record_cli(out, lunar)
    if lunar:
        record_eval_api(out)


def _diff(a, b, where: str, found: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                found.append((f"{where}/{k}", "missing on one side", None))
            else:
                _diff(a[k], b[k], f"{where}/{k}", found)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            found.append((where, f"lengths {len(a)} != {len(b)}", None))
        else:
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                _diff(x, y, f"{where}[{i}]", found)
    elif a != b:
        gap = None
        if isinstance(a, float | int) and isinstance(b, float | int):
            gap = abs(a - b)
        found.append((where, f"{a!r} != {b!r}", gap))


def compare(a: Path, b: Path) -> int:
    names = sorted({p.name for p in a.glob("*.json")} | {p.name for p in b.glob("*.json")})
    bad = 0
    for name in names:
        if not (a / name).is_file() or not (b / name).is_file():
            print(f"{name}: only in one record")
            bad += 1
            continue
        found: list = []
        _diff(json.loads((a / name).read_text()), json.loads((b / name).read_text()), "", found)
        if found:
            bad += 1
            gaps = [g for _, _, g in found if g is not None]
            print(f"{name}: {len(found)} differences, largest gap {max(gaps, default=None)}")
            for where, what, _ in found[:5]:
                print(f"  {where}: {what}")
        else:
            print(f"{name}: identical")
    print("all identical" if not bad else f"{bad} of {len(names)} records differ")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record")
    r.add_argument("out")
    r.add_argument("--no-lunar", action="store_true")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args(argv)
    if args.command == "record":
        record(Path(args.out), not args.no_lunar)
        return 0
    return compare(Path(args.a), Path(args.b))


if __name__ == "__main__":
    sys.exit(main())
