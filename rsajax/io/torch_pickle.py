"""Read the paper's PyTorch checkpoints without torch and without trusting their pickles.

The release (github.com/cbschaff/rsa, ``ppo/models/``) holds ``.pt`` files written by
``torch.save``. Loading them with ``pickle``/``torch.load`` would run whatever callables the
pickle names, so this module reads them with a restricted ``pickle.Unpickler`` whose
``find_class`` maps the handful of globals a tensor checkpoint needs onto small local
functions that rebuild plain numpy arrays, and refuses every other global with a
:class:`CheckpointError` naming the file and the global.

Two container formats exist, and both are read:

Tensors become numpy arrays honouring storage offset, size, stride and dtype
(`read_checkpoint`). The release's state dicts as parameter trees: rsajax.io.release.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CheckpointError", "read_checkpoint"]

# torch's legacy-format magic number and protocol version (torch/serialization.py).
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001
# Refuse files larger than this before reading them into memory: the release's biggest
# is 3.4 MB, so 2 GiB is only a guard against a path pointing at something else.
_MAX_FILE_BYTES = 2 << 30
# Likewise for one tensor or storage (the release's largest has 65536 elements): a hostile
# file could otherwise ask for a huge zero-stride view or an unbounded zip member.
_MAX_ELEMENTS = 1 << 28


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, unsafe, or does not hold the expected model."""


# --------------------------------------------------------------------------------------
# Placeholders the restricted unpickler builds. Their slots keep pickle's BUILD opcode
# from attaching arbitrary attributes; materialisation turns them into numpy arrays.


class _StorageType:
    """Stands for ``torch.<X>Storage``: only its element dtype matters."""

    __slots__ = ("name", "dtype")

    def __init__(self, name: str, dtype: np.dtype) -> None:
        self.name = name
        self.dtype = dtype

    def __call__(self, *args: Any) -> Any:
        raise _Refused(f"torch.{self.name} called directly (not via a persistent id)")

    def __setstate__(self, state: Any) -> None:
        raise _Refused(f"BUILD on torch.{self.name}")


class _Storage:
    """A flat typed storage: ``numel`` elements of ``dtype``, bytes filled in later."""

    __slots__ = ("key", "dtype", "numel", "data")

    def __init__(self, key: str, dtype: np.dtype, numel: int) -> None:
        self.key = key
        self.dtype = dtype
        self.numel = numel
        self.data: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        raise _Refused("BUILD on a storage")


class _StorageView:
    """Legacy view of a root storage: ``size`` elements from element ``offset``."""

    __slots__ = ("root", "offset", "size")

    def __init__(self, root: _Storage, offset: int, size: int) -> None:
        self.root = root
        self.offset = offset
        self.size = size

    def __setstate__(self, state: Any) -> None:
        raise _Refused("BUILD on a storage view")


class _Tensor:
    """A strided view of a storage, as ``torch._utils._rebuild_tensor_v2`` describes it."""

    __slots__ = ("storage", "offset", "size", "stride")

    def __init__(self, storage: Any, offset: Any, size: Any, stride: Any) -> None:
        if not isinstance(storage, _Storage | _StorageView):
            raise _Refused(f"tensor built from {type(storage).__name__}, not a storage")
        if not _is_int(offset) or offset < 0:
            raise _Refused(f"tensor storage offset {offset!r}")
        if not isinstance(size, tuple) or not all(_is_int(s) and s >= 0 for s in size):
            raise _Refused(f"tensor size {size!r}")
        if (
            not isinstance(stride, tuple)
            or len(stride) != len(size)
            or not all(_is_int(s) and s >= 0 for s in stride)
        ):
            raise _Refused(f"tensor stride {stride!r} for size {size!r}")
        if int(np.prod(size, dtype=object)) > _MAX_ELEMENTS:
            raise _Refused(f"tensor of size {size} is too large for a model")
        self.storage = storage
        self.offset = offset
        self.size = size
        self.stride = stride

    def __setstate__(self, state: Any) -> None:
        raise _Refused("BUILD on a tensor")


class _DType:
    """``numpy.dtype(spec, align, copy)`` followed by BUILD with its byte order."""

    __slots__ = ("spec", "byteorder")

    def __init__(self, spec: Any, align: Any = False, copy: Any = False) -> None:
        if not isinstance(spec, str):
            raise _Refused(f"numpy dtype from {type(spec).__name__}")
        try:
            dtype = np.dtype(spec)
        except TypeError as exc:
            raise _Refused(f"numpy dtype {spec!r}") from exc
        if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
            raise _Refused(f"numpy dtype {spec!r} (only plain numeric dtypes are read)")
        self.spec = spec
        self.byteorder = "="

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) < 2 or state[1] not in "<>|=":
            raise _Refused(f"numpy dtype state {state!r}")
        self.byteorder = state[1]

    def to_numpy(self) -> np.dtype:
        dtype = np.dtype(self.spec)
        return dtype if self.byteorder in "|=" else dtype.newbyteorder(self.byteorder)


class _NdarrayClass:
    """Stands for ``numpy.ndarray`` as the first argument of ``_reconstruct``."""

    __slots__ = ()

    def __setstate__(self, state: Any) -> None:
        raise _Refused("BUILD on numpy.ndarray itself")


_NDARRAY = _NdarrayClass()


class _Ndarray:
    """``numpy.core.multiarray._reconstruct(ndarray, shape, typecode)`` + BUILD(state)."""

    __slots__ = ("array",)

    def __init__(self, cls: Any, shape: Any, typecode: Any) -> None:
        if cls is not _NDARRAY:
            raise _Refused(f"numpy _reconstruct of {type(cls).__name__}")
        self.array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        # (version, shape, dtype, is_fortran, raw bytes) as ndarray.__reduce__ writes it.
        if not isinstance(state, tuple) or len(state) != 5:
            raise _Refused("numpy array state is not a 5-tuple")
        _version, shape, dtype, is_fortran, raw = state
        if not isinstance(dtype, _DType):
            raise _Refused("numpy array state without a plain dtype")
        if not isinstance(shape, tuple) or not all(_is_int(s) and s >= 0 for s in shape):
            raise _Refused(f"numpy array shape {shape!r}")
        if not isinstance(raw, bytes | bytearray):
            raise _Refused("numpy array data is not bytes (object arrays are not read)")
        np_dtype = dtype.to_numpy()
        count = int(np.prod(shape, dtype=object))
        if count > _MAX_ELEMENTS:
            raise _Refused(f"numpy array of shape {shape} is too large for a checkpoint")
        if count * np_dtype.itemsize != len(raw):
            raise _Refused(f"numpy array of shape {shape} holds {len(raw)} bytes")
        flat = np.frombuffer(bytes(raw), dtype=np_dtype, count=count)
        self.array = flat.reshape(shape, order="F" if is_fortran else "C").copy()


class _Refused(Exception):
    """Raised inside the unpickler; re-raised as CheckpointError with the file name."""


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, *rest):
    # requires_grad, backward hooks and metadata do not change the values.
    return _Tensor(storage, storage_offset, size, stride)


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _Tensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *rest):
    if not isinstance(data, _Tensor):
        raise _Refused("parameter built from something other than a tensor")
    return data


def _codecs_encode(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    # Protocol-2 pickles write bytes as _codecs.encode(str, "latin1").
    if not isinstance(text, str) or encoding != "latin1":
        raise _Refused(f"_codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _ordered_dict(*args: Any) -> dict:
    if args:
        raise _Refused("collections.OrderedDict called with arguments")
    return collections.OrderedDict()


_STORAGE_DTYPES = {
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "UntypedStorage": np.dtype(np.uint8),
}

# Every global a tensor checkpoint may name, mapped to the local stand-in it becomes.
_ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): _ordered_dict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("numpy.core.multiarray", "_reconstruct"): _Ndarray,
    ("numpy._core.multiarray", "_reconstruct"): _Ndarray,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _DType,
    ("_codecs", "encode"): _codecs_encode,
}
for _name, _dtype in _STORAGE_DTYPES.items():
    _ALLOWED_GLOBALS[("torch", _name)] = _StorageType(_name, _dtype)
    _ALLOWED_GLOBALS[("torch.storage", _name)] = _ALLOWED_GLOBALS[("torch", _name)]


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only ``_ALLOWED_GLOBALS`` and torch storage ids."""

    def __init__(self, file: io.BytesIO, storages: dict[str, _Storage]) -> None:
        super().__init__(file, encoding="latin1")
        self._storages = storages

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise _Refused(f"refused global {module}.{name}") from None

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, tuple) or len(pid) not in (5, 6) or pid[0] != "storage":
            raise _Refused(f"refused persistent id {str(pid)[:80]!r}")
        storage_type, key, _location, numel = pid[1:5]
        view = pid[5] if len(pid) == 6 else None
        if not isinstance(storage_type, _StorageType):
            raise _Refused("persistent id without a torch storage type")
        if not isinstance(key, str) or not _is_int(numel) or numel < 0:
            raise _Refused(f"malformed storage id {str(pid)[:80]!r}")
        if numel > _MAX_ELEMENTS:
            raise _Refused(f"storage {key} of {numel} elements is too large for a model")
        storage = self._storages.get(key)
        if storage is None:
            storage = _Storage(key, storage_type.dtype, numel)
            self._storages[key] = storage
        elif storage.dtype != storage_type.dtype or storage.numel != numel:
            raise _Refused(f"storage {key} declared twice with different types or sizes")
        if view is None:
            return storage
        if not isinstance(view, tuple) or len(view) != 3:
            raise _Refused(f"malformed storage view {view!r}")
        _view_key, offset, size = view
        if not (_is_int(offset) and _is_int(size)) or offset < 0 or offset + size > numel:
            raise _Refused(f"storage view {view!r} outside storage {key} of {numel}")
        return _StorageView(storage, offset, size)


# --------------------------------------------------------------------------------------
# File formats


def _load_pickle(buf: io.BytesIO, storages: dict[str, _Storage]) -> Any:
    return _RestrictedUnpickler(buf, storages).load()


def _read_legacy(data: bytes) -> tuple[Any, dict[str, _Storage]]:
    buf = io.BytesIO(data)
    no_storages: dict[str, _Storage] = {}
    magic = _load_pickle(buf, no_storages)
    if magic != _LEGACY_MAGIC:
        raise _Refused("not a torch checkpoint (bad magic number)")
    protocol = _load_pickle(buf, no_storages)
    if protocol != _LEGACY_PROTOCOL:
        raise _Refused(f"unsupported legacy torch protocol {protocol!r}")
    sys_info = _load_pickle(buf, no_storages)
    if not isinstance(sys_info, dict):
        raise _Refused("malformed system info record")
    little_endian = bool(sys_info.get("little_endian", True))
    storages: dict[str, _Storage] = {}
    obj = _load_pickle(buf, storages)
    keys = _load_pickle(buf, no_storages)
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise _Refused("malformed storage key list")
    if set(keys) != set(storages):
        raise _Refused("storage key list does not match the storages the object uses")
    order = "<" if little_endian else ">"
    for key in keys:
        storage = storages[key]
        header = buf.read(8)
        if len(header) != 8:
            raise _Refused(f"file ends before storage {key}")
        numel = int(np.frombuffer(header, dtype=order + "i8")[0])
        if numel != storage.numel:
            raise _Refused(f"storage {key} holds {numel} elements, its record says {storage.numel}")
        nbytes = numel * storage.dtype.itemsize
        raw = buf.read(nbytes)
        if len(raw) != nbytes:
            raise _Refused(f"file ends inside storage {key} ({len(raw)} of {nbytes} bytes)")
        storage.data = _storage_array(raw, storage.dtype, order)
    if buf.read(1):
        raise _Refused("trailing bytes after the last storage")
    return obj, storages


def _read_zip(path: Path) -> tuple[Any, dict[str, _Storage]]:
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        pickles = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise _Refused(f"zip holds {len(pickles)} top-level */data.pkl records, expected 1")
        prefix = pickles[0][: -len("data.pkl")]
        order = "<"
        if prefix + "byteorder" in names:
            byteorder = archive.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise _Refused(f"unknown byteorder record {byteorder!r}")
            order = "<" if byteorder == "little" else ">"
        storages: dict[str, _Storage] = {}
        obj = _load_pickle(io.BytesIO(archive.read(pickles[0])), storages)
        for key, storage in storages.items():
            member = f"{prefix}data/{key}"
            if member not in names:
                raise _Refused(f"storage record {member} is missing")
            nbytes = storage.numel * storage.dtype.itemsize
            if archive.getinfo(member).file_size != nbytes:
                raise _Refused(
                    f"storage {member} has {archive.getinfo(member).file_size} bytes, "
                    f"expected {nbytes}"
                )
            storage.data = _storage_array(archive.read(member), storage.dtype, order)
    return obj, storages


def _storage_array(raw: bytes, dtype: np.dtype, order: str) -> np.ndarray:
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(order)
    return np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="))


def _materialise(obj: Any) -> Any:
    """Turn placeholders into numpy arrays and OrderedDicts into dicts, recursively."""
    if isinstance(obj, _Tensor):
        return _tensor_array(obj)
    if isinstance(obj, _Ndarray):
        if obj.array is None:
            raise _Refused("numpy array without state")
        return obj.array
    if isinstance(obj, _Storage):
        return obj.data.copy()
    if isinstance(obj, dict):
        return {k: _materialise(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_materialise(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_materialise(v) for v in obj)
    if obj is None or isinstance(obj, bool | int | float | str | bytes):
        return obj
    raise _Refused(f"unexpected object of type {type(obj).__name__} in the checkpoint")


def _tensor_array(tensor: _Tensor) -> np.ndarray:
    storage, base = tensor.storage, 0
    if isinstance(storage, _StorageView):
        storage, base = storage.root, storage.offset
        limit = tensor.storage.offset + tensor.storage.size
    else:
        limit = storage.numel
    if storage.data is None:
        raise _Refused(f"storage {storage.key} has no data")
    start = base + tensor.offset
    if any(s == 0 for s in tensor.size):
        return np.zeros(tensor.size, dtype=storage.dtype)
    last = start + sum((n - 1) * s for n, s in zip(tensor.size, tensor.stride, strict=True))
    if last >= limit:
        raise _Refused(
            f"tensor of size {tensor.size}, stride {tensor.stride}, offset {tensor.offset} "
            f"reads past the end of storage {storage.key} ({limit} elements)"
        )
    item = storage.data.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage.data[start:],
        shape=tensor.size,
        strides=tuple(s * item for s in tensor.stride),
        writeable=False,
    )
    return np.array(view, copy=True)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Read a torch ``.pt`` checkpoint (zip or legacy) as a nested dict of numpy arrays.

    Tensors become ``np.ndarray`` of their dtype and shape; dicts (including OrderedDict)
    become ``dict``; numbers, strings, lists and tuples stay as they are. Only the globals
    a tensor checkpoint needs are resolved, each to a local function; any other global,
    a malformed record, a truncated file or a storage read out of bounds raises
    :class:`CheckpointError` naming the file and the problem. torch is never imported.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc.strerror})") from exc
    if size > _MAX_FILE_BYTES:
        raise CheckpointError(f"{path}: {size} bytes is too large for a model checkpoint")
    try:
        if zipfile.is_zipfile(path):
            obj, _ = _read_zip(path)
        else:
            obj, _ = _read_legacy(path.read_bytes())
        result = _materialise(obj)
    except _Refused as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    except CheckpointError:
        raise
    except (pickle.UnpicklingError, EOFError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError) as exc:
        # Malformed pickle streams surface as these from the pickle machinery.
        raise CheckpointError(f"{path}: malformed torch checkpoint ({exc!r})") from None
    except MemoryError:
        raise CheckpointError(f"{path}: malformed torch checkpoint (absurd size)") from None
    if not isinstance(result, dict):
        raise CheckpointError(f"{path}: top-level object is {type(result).__name__}, not a dict")
    return result
