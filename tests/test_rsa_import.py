"""The restricted torch-checkpoint reader and the release loaders (rsajax.io.release).

References: plain numpy forward passes of the raw torch weights (y = x @ W.T + b), files
written here in torch's own two layouts (legacy stream and zip) through stand-in `torch`
modules, and hostile files that must be refused without running anything.
"""

from __future__ import annotations

import collections
import io
import itertools
import os
import pickle
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rsajax.io import release as rsa
from rsajax.io import torch_pickle
from rsajax.io.torch_pickle import CheckpointError

SHARED = Path(__file__).parents[2] / "shared"
RELEASE = SHARED / "rsa_release"

needs_release = pytest.mark.skipif(
    not RELEASE.is_dir(), reason=f"release models not found at {RELEASE} (../shared absent)"
)


def release_files(pattern: str) -> list[Path]:
    return sorted(RELEASE.glob(pattern)) if RELEASE.is_dir() else []


BC_LUNAR = "behavioral_cloning_agents_lunar/*/ckpts/*.pt"
BC_DRONE = "behavioral_cloning_agents_drone/*/ckpts/*.pt"
LUNAR_EXPERT = "lunar_lander_agent/ckpts/001000000.pt"
DRONE_EXPERT = "drone_reacher_agent/ckpts/010485760.pt"
COPILOTS = {
    "lunar": "pretrained_lunar/ckpts/100007936.pt",
    "drone": "pretrained_drone/ckpts/100007936.pt",
}


# ----------------------------------------------------------------------------------------
# numpy references


def np_linear(x, state, prefix):
    return x @ state[f"{prefix}.weight"].T + state[f"{prefix}.bias"]


def np_relu(x):
    return np.maximum(x, 0.0)


def np_gaussian(x, state, base=""):
    h = np_relu(np_linear(x, state, f"{base}fc1"))
    h = np_relu(np_linear(h, state, f"{base}fc2"))
    mean = np_linear(h, state, f"{base}dist.fc_mean")
    log_std = np.clip(np_linear(h, state, f"{base}dist.fc_logstd"), -20.0, 2.0)
    return mean, log_std


def np_value(x, state):
    h = np_relu(np_linear(x, state, "base.vf_fc1"))
    h = np_relu(np_linear(h, state, "base.vf_fc2"))
    return np_linear(h, state, "base.vf_out")[:, 0]


def np_td3(x, state):
    h = np_relu(np_linear(x, state, "base.fc1"))
    h = np_relu(np_linear(h, state, "base.fc2"))
    return np.tanh(np_linear(h, state, "base.dist.linear"))


UNIT_ROUNDOFF = float(np.finfo(np.float32).eps) / 2  # 2**-24, round to nearest


def as64(state):
    return {k: np.asarray(v, np.float64) for k, v in state.items()}


def rounding_bound(x, state, prefixes):
    """First-order bound [n, out] on the float32 rounding error of a ReLU MLP's outputs
    (hidden layers `prefixes[:-1]` with ReLU, then the head), from the exact activations:
    a layer's error is at most gamma_n (|W| |h| + |b|), n its inputs plus its bias and
    gamma_n = n u / (1 - n u) (u = 2**-24, Higham's bound for a dot product), plus |W|
    times the error it was given. ReLU, clip and tanh are
    1-Lipschitz, so the bound holds after them. Two float32 forwards that sum in
    different orders (XLA's and numpy's matmuls, which differ between CPUs) may each be
    this far from the exact result, so each is compared with the float64 forward."""
    h = np.asarray(x, np.float64)
    bound = np.zeros_like(h)
    for i, p in enumerate(prefixes):
        w = np.asarray(state[f"{p}.weight"], np.float64)
        b = np.asarray(state[f"{p}.bias"], np.float64)
        n_u = (w.shape[1] + 1) * UNIT_ROUNDOFF
        gamma = n_u / (1.0 - n_u)
        bound = gamma * (np.abs(h) @ np.abs(w).T + np.abs(b)) + bound @ np.abs(w).T
        h = h @ w.T + b
        if i < len(prefixes) - 1:
            h = np.maximum(h, 0.0)
    return bound


def assert_within_rounding(actual, exact, bound):
    err = np.abs(np.asarray(actual, np.float64) - np.asarray(exact, np.float64))
    bound = np.broadcast_to(bound, err.shape)
    worst = np.unravel_index(np.argmax(err - bound), err.shape)
    assert np.all(err <= bound), (
        f"error {err[worst]:.3g} at {worst} exceeds float32's rounding bound {bound[worst]:.3g}"
    )


def gaussian_bounds(x, state, base=""):
    body = [f"{base}fc1", f"{base}fc2"]
    return (
        rounding_bound(x, state, body + [f"{base}dist.fc_mean"]),
        rounding_bound(x, state, body + [f"{base}dist.fc_logstd"]),
    )


def value_bound(x, state):
    return rounding_bound(x, state, ["base.vf_fc1", "base.vf_fc2", "base.vf_out"])[:, 0]


def assert_gaussian_forward(mean, log_std, x, state, base=""):
    """(mean, log_std) of a float32 forward against the float64 reference forward."""
    exact_mean, exact_log_std = np_gaussian(x.astype(np.float64), as64(state), base)
    mean_bound, log_std_bound = gaussian_bounds(x, state, base)
    assert_within_rounding(mean, exact_mean, mean_bound)
    assert_within_rounding(log_std, exact_log_std, log_std_bound)


def inputs(n_in, seed=0, n=64):
    # Normalised inputs: mostly within a few units, some far out to reach the clamps.
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, n_in)) * rng.choice([0.5, 2.0, 8.0], (n, 1))).astype(np.float32)


# ----------------------------------------------------------------------------------------
# Writing torch-format files without torch: stand-in modules named like torch's, so that
# the standard pickler emits exactly the globals torch.save emits.


class FakeTensor:
    """A tensor to write: `values` seen through (offset, size, stride) of a flat storage."""

    def __init__(self, storage, offset, size, stride, dtype=np.float32):
        self.storage = np.asarray(storage, dtype=dtype).ravel()
        self.offset, self.size, self.stride = offset, tuple(size), tuple(stride)

    @staticmethod
    def of(array):
        array = np.ascontiguousarray(array)
        strides = tuple(s // array.itemsize for s in array.strides)
        return FakeTensor(array.ravel(), 0, array.shape, strides, array.dtype)


class _FakeStorage:
    def __init__(self, data, key):
        self.data, self.key = data, key


def _fake_torch_modules():
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    classes = {}
    for name in ("FloatStorage", "DoubleStorage", "LongStorage", "ByteStorage"):
        cls = type(name, (), {"__module__": "torch"})
        cls.__qualname__ = name
        setattr(torch, name, cls)
        classes[name] = cls

    def _rebuild_tensor_v2(*args):  # never called: only its name is pickled
        raise AssertionError

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch._utils = utils
    return torch, utils, classes


_STORAGE_NAME = {
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.int64): "LongStorage",
    np.dtype(np.uint8): "ByteStorage",
}


def write_torch_file(path, obj, fmt="zip", byteorder="little", prefix="archive"):
    """Write `obj` (dicts/lists/numbers with FakeTensor leaves) as torch.save would."""
    torch, utils, classes = _fake_torch_modules()
    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules["torch"], sys.modules["torch._utils"] = torch, utils
    storages = {}
    counter = itertools.count()
    order = "<" if byteorder == "little" else ">"

    class Pickler(pickle.Pickler):
        def persistent_id(self, o):
            if isinstance(o, _FakeStorage):
                cls = classes[_STORAGE_NAME[o.data.dtype]]
                storages[o.key] = o.data
                pid = ("storage", cls, o.key, "cpu", o.data.size)
                return pid + ((None,) if fmt == "legacy" else ())
            return None

        def reducer_override(self, o):
            if isinstance(o, FakeTensor):
                storage = _FakeStorage(o.storage, str(next(counter)))
                args = (storage, o.offset, o.size, o.stride, False, collections.OrderedDict())
                return utils._rebuild_tensor_v2, args
            return NotImplemented

    try:
        buf = io.BytesIO()
        Pickler(buf, protocol=2).dump(obj)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    if fmt == "zip":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr(f"{prefix}/data.pkl", buf.getvalue())
            z.writestr(f"{prefix}/byteorder", byteorder)
            for key, data in storages.items():
                z.writestr(
                    f"{prefix}/data/{key}", data.astype(data.dtype.newbyteorder(order)).tobytes()
                )
    else:
        out = io.BytesIO()
        for header in (
            0x1950A86A20F9469CFC6C,
            1001,
            {"protocol_version": 1001, "little_endian": byteorder == "little"},
        ):
            pickle.dump(header, out, protocol=2)
        out.write(buf.getvalue())
        keys = sorted(storages)
        pickle.dump(keys, out, protocol=2)
        for key in keys:
            data = storages[key]
            out.write(np.array([data.size], dtype=order + "i8").tobytes())
            out.write(data.astype(data.dtype.newbyteorder(order)).tobytes())
        Path(path).write_bytes(out.getvalue())
    return Path(path)


def bc_state(n_in=9, n_act=2, hidden=128, seed=0):
    rng = np.random.default_rng(seed)

    def lin(o, i):
        return rng.standard_normal((o, i)).astype(np.float32) * 0.3, rng.standard_normal(o).astype(
            np.float32
        )

    state = {}
    for name, (o, i) in {
        "fc1": (hidden, n_in),
        "fc2": (hidden, hidden),
        "dist.fc_mean": (n_act, hidden),
        "dist.fc_logstd": (n_act, hidden),
    }.items():
        state[f"{name}.weight"], state[f"{name}.bias"] = lin(o, i)
    return state


def as_fake(state):
    return collections.OrderedDict((k, FakeTensor.of(v)) for k, v in state.items())


# ----------------------------------------------------------------------------------------
# The release


@needs_release
def test_release_has_the_expected_files():
    assert len(release_files(BC_LUNAR)) == 6
    assert len(release_files(BC_DRONE)) == 12
    assert len(release_files("**/*.pt")) == 6 + 12 + 4


@needs_release
@pytest.mark.parametrize("pattern", [BC_LUNAR, BC_DRONE])
def test_bc_files_key_sets_and_forward(pattern):
    files = release_files(pattern)
    n_in, n_act = (9, 2) if "lunar" in pattern else (15, 4)
    for path in files:
        ckpt = torch_pickle.read_checkpoint(path)
        assert set(ckpt) == {"model", "opt", "sampler", "t", "epochs", "ob_mean", "ob_std", "_rng"}
        state = ckpt["model"]
        assert set(state) == {
            f"{p}.{w}"
            for p in ("fc1", "fc2", "dist.fc_mean", "dist.fc_logstd")
            for w in ("weight", "bias")
        }
        assert state["fc1.weight"].shape == (128, n_in) and state["fc1.weight"].dtype == np.float32
        params = rsa.load_bc_pilot(path)
        from rsajax.models.networks import GaussianPolicy

        x = inputs(n_in, seed=len(str(path)))
        mean, log_std = GaussianPolicy(n_act).apply(params, x)
        assert_gaussian_forward(mean, log_std, x, state)
    # the bound is tight enough to see a bias off by 1e-3
    off = dict(state, **{"dist.fc_mean.bias": state["dist.fc_mean.bias"] + 1e-3})
    exact_off = np_gaussian(x.astype(np.float64), as64(off))[0]
    with pytest.raises(AssertionError, match="rounding bound"):
        assert_within_rounding(mean, exact_off, gaussian_bounds(x, state)[0])


@needs_release
def test_lunar_expert_forward():
    from rsajax.models.networks import TanhPolicy

    path = RELEASE / LUNAR_EXPERT
    ckpt = torch_pickle.read_checkpoint(path)
    assert {"pi", "qf1", "qf2", "target_pi", "env", "t"} <= set(ckpt)
    assert set(ckpt["pi"]) == {
        f"base.{p}.{w}" for p in ("fc1", "fc2", "dist.linear") for w in ("weight", "bias")
    }
    params = rsa.load_lunar_expert(path)
    x = inputs(9, seed=1)
    pi = ckpt["pi"]
    bound = rounding_bound(x, pi, ["base.fc1", "base.fc2", "base.dist.linear"])
    assert_within_rounding(
        TanhPolicy(2).apply(params, x), np_td3(x.astype(np.float64), as64(pi)), bound
    )


@needs_release
def test_drone_expert_forward():
    from rsajax.models.networks import GaussianPolicy, ValueNet

    path = RELEASE / DRONE_EXPERT
    state = torch_pickle.read_checkpoint(path)["pi"]
    assert len(state) == 14
    policy, value = rsa.load_drone_expert(path, with_value=True)
    assert rsa.load_drone_expert(path)["params"].keys() == policy["params"].keys()
    x = inputs(15, seed=2)
    mean, log_std = GaussianPolicy(4).apply(policy, x)
    assert_gaussian_forward(mean, log_std, x, state, "base.")
    exact_value = np_value(x.astype(np.float64), as64(state))
    assert_within_rounding(ValueNet().apply(value, x), exact_value, value_bound(x, state))


@needs_release
@pytest.mark.parametrize("world", ["lunar", "drone"])
def test_copilot_forward_and_lambda(world):
    from rsajax.models.networks import GaussianPolicy, ValueNet

    path = RELEASE / COPILOTS[world]
    ckpt = torch_pickle.read_checkpoint(path)
    copilot = rsa.load_copilot(path)
    n_in, n_act = (33, 2) if world == "lunar" else (19, 4)
    assert copilot["world"] == world
    assert copilot["lambda_param"] == pytest.approx(float(ckpt["lambda_"][0]))
    x = inputs(n_in, seed=3)
    mean, log_std = GaussianPolicy(n_act).apply(copilot["policy"], x)
    assert_gaussian_forward(mean, log_std, x, ckpt["pi"], "base.")
    v = ValueNet().apply(copilot["value"], x)
    exact_value = np_value(x.astype(np.float64), as64(ckpt["pi"]))
    assert_within_rounding(v, exact_value, value_bound(x, ckpt["pi"]))


@needs_release
def test_loaders_check_the_kind_of_model():
    with pytest.raises(CheckpointError, match="missing top-level key 'model'"):
        rsa.load_bc_pilot(RELEASE / LUNAR_EXPERT)
    with pytest.raises(CheckpointError, match="expected a lunar one"):
        rsa.load_bc_pilot(release_files(BC_DRONE)[0], world="lunar")
    with pytest.raises(CheckpointError, match="copilot input size 15"):
        rsa.load_copilot(RELEASE / DRONE_EXPERT)


# ----------------------------------------------------------------------------------------
# Format handling on files written here


@pytest.mark.parametrize("fmt", ["zip", "legacy"])
@pytest.mark.parametrize("byteorder", ["little", "big"])
def test_offsets_strides_dtypes_and_byte_order(tmp_path, fmt, byteorder):
    flat = np.arange(40, dtype=np.float32) * 0.5 - 3.0
    w = np.arange(12, dtype=np.float64).reshape(3, 4) / 7.0
    obj = {
        "transposed": FakeTensor(w.ravel(), 0, (4, 3), (1, 4), np.float64),
        "offset": FakeTensor(flat, 5, (2, 3), (3, 1)),
        "strided": FakeTensor(flat, 1, (3, 2), (10, 4)),
        "scalar": FakeTensor(flat, 7, (), ()),
        "ints": FakeTensor.of(np.array([[1, -2], [3, 2**40]], dtype=np.int64)),
        "bytes": FakeTensor.of(np.arange(5, dtype=np.uint8)),
        "nested": {"list": [1, 2.5, "x"], "tuple": (None, True)},
    }
    path = write_torch_file(tmp_path / "t.pt", obj, fmt=fmt, byteorder=byteorder)
    got = torch_pickle.read_checkpoint(path)
    np.testing.assert_array_equal(got["transposed"], w.T)
    assert got["transposed"].dtype == np.float64
    np.testing.assert_array_equal(got["offset"], flat[5:11].reshape(2, 3))
    np.testing.assert_array_equal(got["strided"], flat[[[1, 5], [11, 15], [21, 25]]])
    assert got["scalar"].shape == () and got["scalar"] == flat[7]
    np.testing.assert_array_equal(got["ints"], [[1, -2], [3, 2**40]])
    np.testing.assert_array_equal(got["bytes"], np.arange(5))
    assert got["nested"] == {"list": [1, 2.5, "x"], "tuple": (None, True)}


def test_zip_with_other_record_prefix(tmp_path):
    path = write_torch_file(
        tmp_path / "m.pt", {"a": FakeTensor.of(np.eye(2, dtype=np.float32))}, prefix="mymodel"
    )
    np.testing.assert_array_equal(torch_pickle.read_checkpoint(path)["a"], np.eye(2))


def test_written_bc_file_loads_and_matches_numpy(tmp_path):
    from rsajax.models.networks import GaussianPolicy

    state = bc_state(15, 4)
    path = write_torch_file(tmp_path / "bc.pt", {"model": as_fake(state)}, fmt="legacy")
    params = rsa.load_bc_pilot(path, world="drone")
    x = inputs(15)
    mean, log_std = GaussianPolicy(4).apply(params, x)
    assert_gaussian_forward(mean, log_std, x, state)


@pytest.mark.parametrize(
    ("key", "change", "message"),
    [
        ("fc2.bias", None, "missing key 'fc2.bias'"),
        (
            "fc2.weight",
            np.zeros((128, 127), np.float32),
            r"fc2.weight has shape \(128, 127\), expected \(128, 128\)",
        ),
        (
            "dist.fc_mean.bias",
            np.zeros(3, np.float32),
            r"dist.fc_mean.bias has shape \(3,\), expected \(2,\)",
        ),
        ("fc1.weight", np.zeros((128, 10), np.float32), "BC pilot input size 10"),
        ("fc1.bias", np.full(128, np.nan, np.float32), "non-finite"),
    ],
)
def test_missing_key_and_wrong_shape(tmp_path, key, change, message):
    state = bc_state()
    if change is None:
        del state[key]
    else:
        state[key] = change
    path = write_torch_file(tmp_path / "bad.pt", {"model": as_fake(state)})
    with pytest.raises(CheckpointError, match=message) as info:
        rsa.load_bc_pilot(path)
    assert str(path) in str(info.value)


def test_tensor_past_end_of_storage_is_refused(tmp_path):
    path = write_torch_file(tmp_path / "oob.pt", {"a": FakeTensor(np.zeros(6), 2, (2, 3), (3, 1))})
    with pytest.raises(CheckpointError, match="past the end of storage"):
        torch_pickle.read_checkpoint(path)


def test_truncated_random_and_missing_files(tmp_path):
    good = write_torch_file(tmp_path / "good.pt", {"model": as_fake(bc_state())}, fmt="legacy")
    data = good.read_bytes()
    for n in (0, 10, 100, len(data) // 2, len(data) - 1):
        cut = tmp_path / f"cut{n}.pt"
        cut.write_bytes(data[:n])
        with pytest.raises(CheckpointError, match="cut"):
            torch_pickle.read_checkpoint(cut)
    noisy = tmp_path / "random.pt"
    noisy.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(CheckpointError, match="random.pt"):
        torch_pickle.read_checkpoint(noisy)
    with pytest.raises(CheckpointError, match="cannot read"):
        torch_pickle.read_checkpoint(tmp_path / "absent.pt")
    zgood = write_torch_file(tmp_path / "z.pt", {"model": as_fake(bc_state())})
    zcut = tmp_path / "zcut.pt"
    zcut.write_bytes(zgood.read_bytes()[: len(zgood.read_bytes()) - 200])
    with pytest.raises(CheckpointError, match="zcut"):
        torch_pickle.read_checkpoint(zcut)


@needs_release
def test_truncated_release_file(tmp_path):
    data = (RELEASE / LUNAR_EXPERT).read_bytes()
    for n in (20, 5000, len(data) - 4):
        cut = tmp_path / "expert.pt"
        cut.write_bytes(data[:n])
        with pytest.raises(CheckpointError, match="expert.pt"):
            rsa.load_lunar_expert(cut)


# ----------------------------------------------------------------------------------------
# Hostile pickles


class _Exploit:
    def __init__(self, func, arg):
        self.func, self.arg = func, arg

    def __reduce__(self):
        return self.func, (self.arg,)


def _hostile_payloads(marker: Path):
    cmd = f"touch {marker}"
    code = f"open({str(marker)!r}, 'w').write('pwned')"
    return {
        "os.system": _Exploit(os.system, cmd),
        "builtins.eval": _Exploit(eval, code),
        "builtins.exec": _Exploit(exec, code),
        "nested-in-state-dict": {"model": collections.OrderedDict(w=_Exploit(eval, code))},
    }


@pytest.mark.parametrize(
    "name", ["os.system", "builtins.eval", "builtins.exec", "nested-in-state-dict"]
)
@pytest.mark.parametrize("fmt", ["zip", "legacy", "bare-pickle"])
def test_malicious_pickle_is_refused_and_not_run(tmp_path, name, fmt):
    marker = tmp_path / "marker"
    payload = _hostile_payloads(marker)[name]
    path = tmp_path / "evil.pt"
    for protocol in (2, 4):
        body = pickle.dumps(payload, protocol=protocol)
        if fmt == "zip":
            with zipfile.ZipFile(path, "w") as z:
                z.writestr("archive/data.pkl", body)
        elif fmt == "legacy":
            out = io.BytesIO()
            for header in (0x1950A86A20F9469CFC6C, 1001, {"little_endian": True}):
                pickle.dump(header, out, protocol=2)
            out.write(body)
            path.write_bytes(out.getvalue())
        else:
            path.write_bytes(body)
        with pytest.raises(CheckpointError, match="refused global") as info:
            torch_pickle.read_checkpoint(path)
        assert str(path) in str(info.value)
        assert not marker.exists()


def test_malicious_header_pickle_is_refused(tmp_path):
    # The legacy stream's first pickle (the magic number) is read with the same restrictions.
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pt"
    path.write_bytes(pickle.dumps(_Exploit(os.system, f"touch {marker}"), protocol=2))
    with pytest.raises(CheckpointError, match=r"refused global (posix|os|nt)\.system"):
        torch_pickle.read_checkpoint(path)
    assert not marker.exists()


def test_allowed_globals_cannot_be_abused(tmp_path):
    # numpy dtype 'O' (object arrays) and _codecs.encode with other codecs are refused.
    body = b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00O8\x89\x88\x87R."
    path = tmp_path / "obj.pt"
    path.write_bytes(body)
    with pytest.raises(CheckpointError, match="numpy dtype"):
        torch_pickle.read_checkpoint(path)
    body = b"\x80\x02c_codecs\nencode\nX\x01\x00\x00\x00xX\x05\x00\x00\x00rot13\x86R."
    path.write_bytes(body)
    with pytest.raises(CheckpointError, match="_codecs.encode"):
        torch_pickle.read_checkpoint(path)


def test_hostile_payload_is_live_under_plain_pickle(tmp_path):
    # Guards the refusal tests above: the same payload does run under pickle.loads.
    marker = tmp_path / "marker"
    body = pickle.dumps(_hostile_payloads(marker)["builtins.eval"], protocol=2)
    pickle.loads(body)  # noqa: S301 -- deliberately, on a payload made here
    assert marker.exists()


# ----------------------------------------------------------------------------------------
# Converted model files (rsajax.convert, rsajax.io.model_files)


def trees_equal(a, b):
    import jax

    flat_a, tree_a = jax.tree.flatten(a)
    flat_b, tree_b = jax.tree.flatten(b)
    return tree_a == tree_b and all(
        np.array_equal(x, y) for x, y in zip(flat_a, flat_b, strict=True)
    )


@needs_release
def test_convert_release_round_trip(tmp_path):
    import json

    from rsajax.convert import main
    from rsajax.io.convert import ConvertError
    from rsajax.pilots import surrogates as pilots

    dst = tmp_path / "models"
    assert main([str(RELEASE), str(dst)]) == 0
    manifest = json.loads((dst / "manifest.json").read_text())
    assert len(manifest["models"]) == 22
    kinds = sorted({m["kind"] for m in manifest["models"]})
    assert kinds == ["bc_pilot", "copilot", "drone_expert", "lunar_expert"]
    for entry in manifest["models"]:
        src, conv = RELEASE / entry["source"], dst / entry["file"]
        if entry["kind"] == "bc_pilot":
            assert trees_equal(
                rsa.load_bc_pilot(src), rsa.load_bc_pilot(conv, world=entry["world"])
            )
        elif entry["kind"] == "lunar_expert":
            assert trees_equal(rsa.load_lunar_expert(src), rsa.load_lunar_expert(conv))
        elif entry["kind"] == "drone_expert":
            assert trees_equal(
                rsa.load_drone_expert(src, with_value=True),
                rsa.load_drone_expert(conv, with_value=True),
            )
        else:
            a, b = rsa.load_copilot(src), rsa.load_copilot(conv)
            assert a["lambda_param"] == b["lambda_param"] and a["world"] == b["world"]
            assert trees_equal((a["policy"], a["value"]), (b["policy"], b["value"]))
    # Converted folders work as BC stacks too.
    assert trees_equal(
        pilots.release_bc_stack(dst / "bc_lunar"),
        pilots.release_bc_stack(RELEASE / "behavioral_cloning_agents_lunar"),
    )
    # Nothing is overwritten.
    assert main([str(RELEASE), str(dst)]) == 1
    with pytest.raises(ConvertError, match="refusing to overwrite"):
        from rsajax.io.convert import convert_release

        convert_release(RELEASE, dst)
    # A converted file of one kind is not accepted as another.
    with pytest.raises(CheckpointError, match="holds a 'lunar_expert' model, expected 'bc_pilot'"):
        rsa.load_bc_pilot(dst / "lunar_expert.npz")


def test_convert_refuses_a_folder_without_models(tmp_path):
    from rsajax.io.convert import ConvertError, convert_release

    (tmp_path / "src").mkdir()
    with pytest.raises(ConvertError, match="no release models"):
        convert_release(tmp_path / "src", tmp_path / "dst")
    assert not (tmp_path / "dst").exists()


def test_model_file_format_checks(tmp_path):
    from rsajax.io.model_files import ModelFileError, load_model, save_model

    params = {
        "params": {"fc1": {"kernel": np.ones((2, 3), np.float32), "bias": np.zeros(3, np.float32)}}
    }
    path = save_model(tmp_path / "m.npz", {"kind": "toy", "world": "lunar"}, {"policy": params})
    header, trees = load_model(path, "toy")
    assert header["version"] == 1 and header["world"] == "lunar"
    assert trees_equal(trees["policy"], params)
    with np.load(path, allow_pickle=False) as data:  # no pickle anywhere in the file
        assert "__header__" in data.files
    with pytest.raises(ModelFileError, match="already exists"):
        save_model(path, {"kind": "toy"}, {"policy": params})
    with pytest.raises(ModelFileError, match="holds a 'toy' model"):
        load_model(path, "copilot")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ModelFileError, match="broken.npz"):
        load_model(broken)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(2, np.float32))
    with pytest.raises(ModelFileError, match="not an rsajax model file"):
        load_model(plain)
    # A converted-format file with a wrong shape fails the same validation as a .pt.
    bad = bc_state()
    bad_params = {
        "params": {
            "fc1": {"kernel": bad["fc1.weight"].T, "bias": bad["fc1.bias"]},
            "fc2": {"kernel": np.zeros((128, 64), np.float32), "bias": np.zeros(64, np.float32)},
            "fc_mean": {"kernel": bad["dist.fc_mean.weight"].T, "bias": bad["dist.fc_mean.bias"]},
            "fc_logstd": {
                "kernel": bad["dist.fc_logstd.weight"].T,
                "bias": bad["dist.fc_logstd.bias"],
            },
        }
    }
    p2 = save_model(tmp_path / "bad_bc.npz", {"kind": "bc_pilot"}, {"policy": bad_params})
    with pytest.raises(
        CheckpointError, match=r"dist.fc_mean.weight has shape \(2, 128\), expected \(2, 64\)"
    ):
        rsa.load_bc_pilot(p2)


def test_absurd_sizes_are_refused_before_allocating(tmp_path):
    # A zero-stride view claiming 2^40 elements of a 1-element storage.
    path = write_torch_file(
        tmp_path / "big.pt", {"a": FakeTensor(np.zeros(1), 0, (2**20, 2**20), (0, 0))}
    )
    with pytest.raises(CheckpointError, match="too large"):
        torch_pickle.read_checkpoint(path)
