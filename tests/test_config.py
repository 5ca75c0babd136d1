"""rsajax.config: paper defaults, presets, overrides and validation (no compilation)."""

import dataclasses
import json
from pathlib import Path

import pytest

from rsajax import config as C

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRAIN_PRESETS = sorted(
    p for p in CONFIGS.glob("*.yaml") if p.stem.split("_")[0] in ("lunar", "drone", "affine")
)


def test_defaults_are_the_papers_lunar_settings():
    c = C.TrainConfig()
    assert (c.env.n_envs, c.ppo.rollout_steps, c.ppo.minibatch_size, c.ppo.epochs) == (
        32,
        1024,
        256,
        4,
    )
    assert (c.ppo.gamma, c.ppo.gae_lambda, c.ppo.clip) == (0.99, 0.95, 0.2)
    assert (c.ppo.ent_coef, c.ppo.vf_coef, c.ppo.max_grad_norm) == (0.01, 0.5, 0.5)
    assert (c.ppo.lr, c.ppo.adam_eps) == (1e-3, 1e-5)
    assert (c.ppo.lr_decay_factor, c.ppo.lr_decay_every) == (0.316, 20_000_000)
    assert c.ppo.warmup_steps == 100_000 and c.total_steps == 100_000_000
    assert (c.lagrange.init, c.lagrange.start_step) == (20.0, 2_000_000)
    assert c.ppo.huber_delta == 1.0


def test_every_field_has_a_docstring():
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(C))
    for node in tree.body:
        if not (isinstance(node, ast.ClassDef) and node.name.endswith("Config")):
            continue
        body = node.body
        for i, stmt in enumerate(body):
            if isinstance(stmt, ast.AnnAssign):
                nxt = body[i + 1] if i + 1 < len(body) else None
                documented = isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                assert documented, f"{node.name}.{stmt.target.id} has no docstring"


@pytest.mark.parametrize("path", TRAIN_PRESETS, ids=lambda p: p.stem)
def test_presets_load(path):
    c = C.load(path)
    family = path.stem.split("_")[0]
    assert c.env.name.startswith(family)


def test_drone_presets_use_the_bracketed_values():
    c = C.load(CONFIGS / "drone_noisy.yaml")
    assert (c.env.n_envs, c.ppo.minibatch_size, c.ppo.warmup_steps) == (64, 512, 500_000)
    assert (c.lagrange.init, c.lagrange.threshold, c.lagrange.start_step) == (10.0, -0.875, 5e6)
    assert not c.env.fuel_term


@pytest.mark.parametrize(
    "stem, threshold, lr", [("laggy", -40, 1e-3), ("noisy", -50, 1e-3), ("imitation", -155, 3e-3)]
)
def test_lunar_presets_thresholds(stem, threshold, lr):
    c = C.load(CONFIGS / f"lunar_{stem}.yaml")
    assert (c.pilot.kind, c.lagrange.threshold, c.lagrange.lr) == (stem, threshold, lr)


def test_overrides_and_yaml_scalars():
    c = C.load(None, ["ppo.lr=3e-4", "env.n_envs=8", "total_steps=1e6", "ppo.hidden=[64, 64]"])
    assert c.ppo.lr == 3e-4 and c.env.n_envs == 8 and c.total_steps == 1_000_000
    assert c.ppo.hidden == (64, 64)
    assert C.load(None, ["pilot.kind=laggy"]).pilot.kind == "laggy"


def test_round_trip_through_json(tmp_path):
    c = C.load(None, ["ppo.lr=2e-4", "lagrange.method=pid"])
    C.save(c, tmp_path / "c.json")
    C.save(c, tmp_path / "c.yaml")
    assert C.from_dict(json.loads((tmp_path / "c.json").read_text())) == c
    assert C.load(tmp_path / "c.yaml") == c


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        C.TrainConfig().seed = 3


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["ppo.learning_rate=1e-3"], "ppo.learning_rate"),  # unknown key
        (["nonsense=1"], "nonsense"),
        (["ppo.epochs=four"], "ppo.epochs"),  # wrong type
        (["ppo.epochs=2.5"], "ppo.epochs"),
        (["env.fuel_term=1"], "env.fuel_term"),  # an int is not a bool
        (["ppo.lr=-1e-3"], "ppo.lr"),  # negative learning rate
        (["lagrange.lr=0"], "lagrange.lr"),
        (["ppo.minibatch_size=300"], "ppo.minibatch_size"),  # does not divide 32*1024
        (["pilot.p_noise=1.5"], "pilot.p_noise"),
        (["env.name=moon"], "env.name"),
        (["env.name=drone_stabilizer"], "env.fuel_term"),  # no engine powers there
        (["env.solver_unroll=0"], "env.solver_unroll"),
        (["env.fuel_term=false", "env.name=affine", "env.solver_unroll=4"], "env.solver_unroll"),
        (["env.reset_pool=-1"], "env.reset_pool"),
        (["env.solver_kernel=cuda"], "env.solver_kernel"),
        (["env.fuel_term=false", "env.name=affine", "env.solver_kernel=xla"], "env.solver_kernel"),
        (
            ["env.fuel_term=false", "env.name=affine", "env.closed_form_sweeps=true"],
            "env.closed_form_sweeps",
        ),  # fmt: skip
        (["ppo=3"], "ppo"),  # a section set to a scalar
        (["ppo.gamma=1.5"], "ppo.gamma"),
        (["pilot.kind=clever"], "pilot.kind"),
    ],
)
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(C.ConfigError) as err:
        C.load(None, overrides)
    assert str(err.value).startswith(key), str(err.value)


def test_unknown_key_in_yaml(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("ppo:\n  epochs: 4\n  epoch: 3\n")
    with pytest.raises(C.ConfigError, match=r"^ppo\.epoch: unknown key"):
        C.load(p)
    p.write_text("- a list\n")
    with pytest.raises(C.ConfigError, match="mapping"):
        C.load(p)
    with pytest.raises(C.ConfigError, match="not found"):
        C.load(tmp_path / "absent.yaml")


def test_derived_sizes():
    d = C.derived(C.load(None, ["total_steps=100000"]))
    assert (d.batch_size, d.n_minibatches, d.n_updates) == (32768, 128, 4)
    assert d.total_steps == 4 * 32768  # rounded up to whole updates


def test_closed_form_sweeps_reaches_the_lander_params():
    from rsajax.training.spec import make_config_world

    on = C.load(None, ["env.closed_form_sweeps=true"])
    assert make_config_world(on.env)[1].closed_form_sweeps is True
    assert make_config_world(C.load(None, []).env)[1].closed_form_sweeps is False
