"""Bad input, fuzzed with hypothesis: config data, `--set` overrides, the training CLI,
demonstration files, training checkpoints and model files.

Each property: the input is either accepted (and then is what it claims to be) or
rejected with the project's own error type (ConfigError, SystemExit(2) / exit code 2,
DemoError, CheckpointError, ModelFileError) whose message names the problem; never an
exception from deep inside numpy, orbax or JAX. Nothing here compiles a trainer.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import tempfile
import typing
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rsajax import config as C
from rsajax import train
from rsajax.io import checkpoints as ckpt
from rsajax.io import model_files as checkpoint_io
from rsajax.io import torch_pickle
from rsajax.pilots import bc

SETTINGS = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
SHARED = Path(__file__).resolve().parents[2] / "shared"


def _keys(cls, prefix=""):
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += _keys(hints[f.name], prefix + f.name + ".")
        else:
            out.append(prefix + f.name)
    return out


KEYS = _keys(C.TrainConfig)
SECTIONS = ["env", "pilot", "ppo", "lagrange", "log"]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["affine", "noisy", "release", "pid", "1e-3", "[1, 2]", ".nan", "yes"]),
)
values = st.one_of(
    scalars,
    st.lists(scalars, max_size=3),
    st.dictionaries(st.text(max_size=5), scalars, max_size=2),
)


@st.composite
def config_data(draw):
    """Nested plain data near the real schema: known keys with random values, some
    unknown keys, sections replaced by non-mappings."""
    data: dict = {}
    for key in draw(st.lists(st.sampled_from(KEYS + ["bogus", "ppo.bogus"]), max_size=6)):
        *parents, leaf = key.split(".")
        node = data
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                break
        else:
            node[leaf] = draw(values)
    if draw(st.booleans()):
        data[draw(st.sampled_from(SECTIONS))] = draw(scalars)
    return data


def assert_names_a_key(err: Exception):
    message = str(err)
    assert message and ":" in message, message
    head = message.split(":", 1)[0]
    assert head.split("[")[0].split(" ")[-1] in KEYS + SECTIONS + ["config", "--set"] or any(
        k in message for k in KEYS + SECTIONS
    ), message


@SETTINGS
@given(config_data())
def test_config_data_is_accepted_or_rejected_with_config_error(data):
    try:
        config = C.from_dict(data)
    except C.ConfigError as err:
        assert_names_a_key(err)
        return
    # accepted: it validates, round-trips, and every number in it is finite
    C.validate(config)
    assert C.from_dict(C.to_dict(config)) == config
    for key in KEYS:
        node = config
        for part in key.split("."):
            node = getattr(node, part)
        if isinstance(node, float):
            assert math.isfinite(node), key


OVERRIDE_VALUES = st.one_of(
    st.text(max_size=10),
    st.sampled_from(["1e9", "-1", "[64, x]", "{a: 1}", "nan", "3e9", "true", "!!binary x"]),
)
OVERRIDE_KEYS = st.sampled_from(KEYS + ["ppo", "nope.x", "env.n_envs.x"])
OVERRIDES = st.builds(lambda k, v: f"{k}={v}", OVERRIDE_KEYS, OVERRIDE_VALUES)


@SETTINGS
@given(st.lists(st.one_of(OVERRIDES, st.text(max_size=15)), max_size=4))
def test_overrides_are_accepted_or_rejected_with_config_error(overrides):
    try:
        config = C.load(None, overrides)
    except C.ConfigError as err:
        assert str(err)
        return
    assert isinstance(config, C.TrainConfig)


@pytest.mark.parametrize(
    "override, key",
    [
        ("total_steps=3e9", "total_steps"),
        ("ppo.warmup_steps=3000000000", "ppo.warmup_steps"),
        ("lagrange.start_step=1e12", "lagrange.start_step"),
        ("seed=9223372036854775808", "seed"),
        ("ppo.gamma=.nan", "ppo.gamma"),
        ("ppo.lr=.inf", "ppo.lr"),
    ],
)
def test_step_counts_beyond_int32_and_non_finite_values_are_config_errors(override, key):
    """Found while fuzzing: step counts >= 2**31 used to pass validation and then wrap
    around in the int32 step counter or fail inside JAX with an OverflowError."""
    with pytest.raises(C.ConfigError, match=key.replace(".", r"\.")):
        C.load(None, [override])


TOKENS = st.sampled_from([
    "--config", "--set", "--run-dir", "--resume", "--print-config", "--help-me", "-x",
    "ppo.lr=-1", "ppo.lr=3e-4", "env.n_envs=0", "bogus=1", "configs/affine_test.yaml",
    "configs/nope.yaml", "README.md", "", "=", "--set=ppo.epochs=2", "total_steps=1e6",
])  # fmt: skip


@SETTINGS
@given(st.lists(st.one_of(TOKENS, st.text(max_size=8)), max_size=6))
def test_cli_arguments_exit_0_or_2(tmp_path, capsys, argv):
    """Always with --print-config, so an accepted command line prints and never trains.
    Bad arguments: SystemExit(2) from argparse or exit code 2 naming the problem."""
    run_dir = tmp_path / "cli"
    argv = ["--run-dir", str(run_dir), *argv, "--print-config"]
    try:
        code = train.main(argv)
    except SystemExit as exc:
        assert exc.code == 2
        assert "usage:" in capsys.readouterr().err
        return
    err = capsys.readouterr().err
    assert code in (0, 2)
    if code == 2:
        assert err.startswith("config error: ")
    assert not run_dir.exists()  # nothing written either way


# --------------------------------------------------------------------- demonstrations


def _valid_episode(folder: Path, t: int = 5) -> Path:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(t, 31)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(t, 2)).astype(np.float32)
    return bc.write_episode(folder, 0, obs, action, np.array([1, 0, 0], np.uint8), "lunar")


def _mutate(raw: bytes, data) -> bytes:
    how = data.draw(st.sampled_from(["truncate", "flip", "random", "splice"]))
    if how == "truncate":
        return raw[: data.draw(st.integers(0, len(raw) - 1))]
    if how == "flip":
        out = bytearray(raw)
        for i in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            out[i] ^= data.draw(st.integers(1, 255))
        return bytes(out)
    if how == "splice":
        i = data.draw(st.integers(0, len(raw)))
        return raw[:i] + data.draw(st.binary(max_size=64)) + raw[i:]
    return data.draw(st.binary(max_size=2048))


@pytest.fixture(scope="module")
def episode_bytes(tmp_path_factory):
    path = _valid_episode(tmp_path_factory.mktemp("demo"))
    return path.read_bytes(), bc.read_episode(path)


@SETTINGS
@given(data=st.data())
def test_damaged_episode_files_raise_demo_error(tmp_path, episode_bytes, data):
    raw, original = episode_bytes
    path = tmp_path / "episode_00000.npz"
    path.write_bytes(_mutate(raw, data))
    try:
        episode = bc.read_episode(path)
    except bc.DemoError as err:
        assert str(path) in str(err)
        return
    # accepted despite the damage (bytes outside the arrays): it is still valid
    assert episode.obs.shape[1] == 31 and np.isfinite(episode.obs).all()
    assert np.abs(episode.action).max() <= 1 and episode.obs.shape[0] == episode.action.shape[0]


arrays = st.one_of(
    st.builds(np.zeros, st.tuples(st.integers(0, 4), st.integers(0, 40))),
    st.builds(lambda n: np.full((n, 31), np.nan, np.float32), st.integers(1, 3)),
    st.builds(lambda n: np.full((n, 2), 7.0, np.float32), st.integers(1, 3)),
    st.builds(lambda n: np.ones((n, 31), np.int32), st.integers(1, 3)),
    st.just(np.array("lunar")),
    st.just(np.array(["a", "b"])),
    st.just(np.int64(bc.DEMO_VERSION)),
    st.just(np.int64(99)),
    st.just(np.array([1, 0, 0], np.uint8)),
    st.just(np.array([2, 0, 0], np.uint8)),
)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["version", "world", "obs", "action", "flags", "x"]),
                       arrays, max_size=6))  # fmt: skip
def test_episode_files_with_wrong_fields_raise_demo_error(tmp_path, fields):
    path = tmp_path / "episode_00000.npz"
    with path.open("wb") as f:
        np.savez(f, **fields)
    try:
        episode = bc.read_episode(path)
    except bc.DemoError as err:
        assert str(path) in str(err)
        return
    assert episode.world in ("lunar", "drone") and np.isfinite(episode.obs).all()


def test_demonstrations_folder_ignores_temp_files_and_names_a_bad_episode(tmp_path):
    person = tmp_path / "demos" / "p1"
    _valid_episode(person)
    (person / ".episode_00001.abc.tmp").write_bytes(b"half")  # an interrupted write
    assert len(bc.read_demonstrations(tmp_path / "demos")["p1"]) == 1
    (person / "episode_00001.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(bc.DemoError, match="episode_00001.npz"):
        bc.read_demonstrations(tmp_path / "demos")
    # a bare .npy array under an episode's name (used to raise TypeError from `with`)
    with (person / "episode_00001.npz").open("wb") as f:
        np.save(f, np.zeros((3, 31), np.float32))
    with pytest.raises(bc.DemoError, match="episode_00001.npz: not an .npz"):
        bc.read_demonstrations(tmp_path / "demos")


# --------------------------------------------------------------------- training checkpoints


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    """A real checkpoint of a small stand-in state (no trainer needed)."""
    rng = np.random.default_rng(1)
    state = {
        "w": rng.normal(size=(8, 4)).astype(np.float32),
        "key": np.array([1, 2], np.uint32),
        "update": np.int32(3),
    }
    config = C.load(None, ["env.name=affine", "env.fuel_term=false"])
    path = ckpt.save(tmp_path_factory.mktemp("ck"), state, config, 3, 300)
    return path, state, config


@settings(SETTINGS, max_examples=30)
@given(data=st.data())
def test_damaged_training_checkpoints_raise_checkpoint_error(tmp_path, small_checkpoint, data):
    src, state, config = small_checkpoint
    dst = Path(tempfile.mkdtemp(dir=tmp_path)) / src.name
    shutil.copytree(src, dst)
    files = sorted(p for p in dst.rglob("*") if p.is_file())
    victim = data.draw(st.sampled_from(files))
    if data.draw(st.integers(0, 9)) == 0:
        victim.unlink()
    else:
        victim.write_bytes(_mutate(victim.read_bytes() or b"\0", data))
    try:
        restored, meta = ckpt.restore(dst, state, config)
    except ckpt.CheckpointError as err:
        assert str(dst) in str(err)
        return
    for k in state:  # accepted: then it is bit for bit the saved state (the digest holds)
        assert np.array_equal(np.asarray(restored[k]), state[k])


@pytest.mark.parametrize(
    "meta_edit",
    [
        lambda m: m.update(config=["not", "a", "mapping"]),
        lambda m: m.update(leaves="nope"),
        lambda m: m.pop("sha256"),
        lambda m: m.update(format="something-else"),
    ],
)
def test_checkpoint_meta_of_wrong_types_is_refused(tmp_path, small_checkpoint, meta_edit):
    src, state, config = small_checkpoint
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    meta = json.loads((dst / "meta" / "meta.json").read_text())
    meta_edit(meta)
    (dst / "meta" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="meta.json|not an rsajax"):
        ckpt.restore(dst, state, config)


def test_checkpoint_with_wrong_shapes_is_refused(tmp_path, small_checkpoint):
    src, state, config = small_checkpoint
    wrong = dict(state, w=np.zeros((4, 8), np.float32))
    with pytest.raises(ckpt.CheckpointError, match="first difference at leaf 2"):
        ckpt.restore(src, wrong, config)  # leaves sort as key, update, w


# --------------------------------------------------------------------- model files


@pytest.fixture(scope="module")
def model_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "m.npz"
    trees = {"policy": {"params": {"fc1": {"kernel": np.ones((3, 4), np.float32)}}}}
    checkpoint_io.save_model(path, {"kind": "bc_pilot", "world": "lunar"}, trees)
    return path.read_bytes()


@SETTINGS
@given(data=st.data())
def test_damaged_model_files_raise_model_file_error(tmp_path, model_bytes, data):
    path = tmp_path / "m.npz"
    path.write_bytes(_mutate(model_bytes, data))
    try:
        header, trees = checkpoint_io.load_model(path, kind="bc_pilot")
    except checkpoint_io.ModelFileError as err:
        assert str(path) in str(err)
        return
    assert header["kind"] == "bc_pilot" and isinstance(trees, dict)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["__header__", "policy/params/fc1/kernel", "a", "a/b"]),
                       arrays, max_size=4))  # fmt: skip
def test_model_files_with_wrong_entries_raise_model_file_error(tmp_path, fields):
    path = tmp_path / "m.npz"
    with path.open("wb") as f:
        np.savez(f, **fields)
    with pytest.raises(checkpoint_io.ModelFileError, match=str(path)):
        checkpoint_io.load_model(path)  # no valid header can arise from these arrays


@SETTINGS
@given(data=st.data())
def test_damaged_release_checkpoints_raise_checkpoint_error(tmp_path, data):
    """The paper's torch .pt files (read without torch): a released file, damaged."""
    release = SHARED / "rsa_release"
    if not release.is_dir():
        pytest.skip(f"{release} absent (the paper's release, read-only)")
    source = min(release.rglob("*.pt"), key=lambda p: p.stat().st_size)
    path = tmp_path / "damaged.pt"
    path.write_bytes(_mutate(source.read_bytes(), data))
    try:
        tree = torch_pickle.read_checkpoint(path)
    except torch_pickle.CheckpointError as err:
        assert str(path) in str(err) or "damaged.pt" in str(err)
        return
    assert isinstance(tree, dict)


def test_bare_npy_under_a_model_name_raises_model_file_error(tmp_path):
    path = tmp_path / "m.npz"
    with path.open("wb") as f:
        np.save(f, np.zeros(3, np.float32))
    with pytest.raises(checkpoint_io.ModelFileError, match=str(path)):
        checkpoint_io.load_model(path)
