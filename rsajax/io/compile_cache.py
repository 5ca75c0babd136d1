"""JAX's persistent compilation cache, one folder per kind of host CPU.

XLA:CPU compiles for the processor it runs on (LLVM's host CPU and its features), and a
cached executable is machine code for that processor. A cache folder in a home folder
that several hosts share (a cluster's nodes, a laptop and a workstation) would hand one
host's code to another, and XLA then warns that it "could lead to execution errors such
as SIGILL". So every folder rsajax gives JAX is a subfolder named by the host:
`BASE/<machine>-<cpu>-<digest of the CPU's identity and feature flags>` (`host_key`),
and hosts whose processors differ never read each other's entries.

On the same host XLA can still print that warning for every executable it loads. On
processors for which LLVM adds tuning preferences to the compile's feature list
(`+prefer-no-gather`, `+prefer-no-scatter`; reported upstream on an Intel Cascade Lake,
and seen on one of this project's AMD EPYC hosts), XLA's loader compares that list with
the host's detected features, which never carry them, and logs two 2,000-character
errors per executable (upstream: jax-ml/jax#38445, openxla/xla#44565). Under jax 0.9.2
the executable loads and runs all the same (tests/test_compile_cache.py plants such an
entry: a cache hit, the same result). XLA also logs "Assume version compatibility" once
per load, which says nothing either: JAX's cache key already holds the jaxlib version.
Both come from C++ straight to file descriptor 2, which no logging setting of Python
reaches, and XLA's one switch (TF_CPP_MIN_LOG_LEVEL) would hide every error. So
`quiet_cache_loads` captures file descriptor 2 only while JAX reads a cache entry on the
CPU, drops those two messages (a mismatch in any feature other than a `prefer-` tuning
preference is kept) and writes everything else back, in order.

    from rsajax.io import compile_cache
    compile_cache.enable()                     # ~/.cache/rsajax/jax/<host key>
    compile_cache.enable("/scratch/me/jax")    # /scratch/me/jax/<host key>
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import re
import tempfile
from pathlib import Path

__all__ = ["DEFAULT_BASE", "host_key", "folder", "enable", "quiet_cache_loads", "drop_noise"]

DEFAULT_BASE = Path.home() / ".cache" / "rsajax" / "jax"

# the fields of /proc/cpuinfo that say what code a processor runs (x86, then Arm)
_IDENTITY_FIELDS = ("vendor_id", "cpu family", "model", "model name", "flags",
                    "CPU implementer", "CPU architecture", "CPU variant", "CPU part",
                    "Features")  # fmt: skip

# XLA's messages on loading a cached executable that carry no information for a cache
# folder of this host: the tuning-preference "feature" mismatch, and the version note
_TUNING_ALARM = re.compile(
    r"cpu_aot_loader\.cc:\d+\] Loading XLA:CPU AOT result\. Target machine feature "
    r"\+prefer-[a-z0-9-]+ is not +supported on the host machine\."
)
_VERSION_NOTE = re.compile(
    r"pjrt_executable\.cc:\d+\] Assume version compatibility\. "
    r"PjRt-IFRT does not track XLA executable versions\."
)


def _cpu_identity(cpuinfo: str | None = None) -> str:
    """The first processor's identity fields of /proc/cpuinfo (or of `cpuinfo`), one
    'name: value' line each; elsewhere, what `platform` knows of the processor."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    first = cpuinfo.split("\n\n", 1)[0]
    fields = {}
    for line in first.splitlines():
        name, sep, value = line.partition(":")
        name = name.strip()
        if sep and name in _IDENTITY_FIELDS:
            value = value.strip()
            if name in ("flags", "Features"):  # their order says nothing of the processor
                value = " ".join(sorted(value.split()))
            fields[name] = value
    if not fields:
        fields = {"processor": platform.processor(), "system": platform.system()}
    return "\n".join(f"{k}: {fields[k]}" for k in sorted(fields))


def host_key(cpuinfo: str | None = None) -> str:
    """`<machine>-<cpu model>-<12 hex digits>`: equal on hosts whose processors report the
    same identity and feature flags, different otherwise (`cpuinfo`: the text of
    /proc/cpuinfo to use instead of this host's)."""
    identity = _cpu_identity(cpuinfo)
    digest = hashlib.sha256(identity.encode()).hexdigest()[:12]
    model = next(
        (v for k, _, v in (line.partition(": ") for line in identity.splitlines())
         if k in ("model name", "CPU part", "processor") and v),
        "cpu",
    )  # fmt: skip
    slug = re.sub(r"[^a-z0-9]+", "-", model.lower()).strip("-")[:32] or "cpu"
    return f"{platform.machine().lower() or 'unknown'}-{slug}-{digest}"


def folder(base: str | os.PathLike | None = None) -> Path:
    """The cache folder of this host under `base` (default `DEFAULT_BASE`)."""
    return Path(base if base else DEFAULT_BASE).expanduser() / host_key()


def enable(base: str | os.PathLike | None = None, min_compile_secs: float | None = None) -> Path:
    """Point JAX's persistent compilation cache at this host's folder under `base` (made
    if missing), quiet the cache-load messages above, and return the folder.
    `min_compile_secs`: cache only compiles at least this long (JAX's default if None)."""
    import jax

    path = folder(base)
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    if min_compile_secs is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    quiet_cache_loads()
    return path


def drop_noise(text: str) -> str:
    """`text` without the lines of the two uninformative cache-load messages."""
    kept = [
        line
        for line in text.splitlines(keepends=True)
        if not (_TUNING_ALARM.search(line) or _VERSION_NOTE.search(line))
    ]
    return "".join(kept)


@contextlib.contextmanager
def _filtered_stderr():
    """File descriptor 2 goes to a temporary file inside the block; afterwards its
    content, less `drop_noise`'s lines, is written to the real descriptor 2. Should the
    process die inside, the captured text stays in that file (its name starts with
    'rsajax-cache-load-')."""
    import sys

    with contextlib.suppress(Exception):
        sys.stderr.flush()
    saved = os.dup(2)
    capture = tempfile.NamedTemporaryFile(prefix="rsajax-cache-load-", suffix=".log", delete=False)
    try:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, 2)
            capture.flush()
            capture.seek(0)
            text = capture.read().decode(errors="replace")
            kept = drop_noise(text)
            if kept:
                os.write(2, kept.encode())
    finally:
        os.close(saved)
        capture.close()
        with contextlib.suppress(OSError):
            os.unlink(capture.name)


def _quiet(read):
    @functools.wraps(read)
    def quiet_read(cache_key, compile_options, backend, *args, **kwargs):
        if getattr(backend, "platform", None) != "cpu":
            return read(cache_key, compile_options, backend, *args, **kwargs)
        with _filtered_stderr():
            return read(cache_key, compile_options, backend, *args, **kwargs)

    quiet_read.__rsajax_quiet__ = True
    return quiet_read


def quiet_cache_loads() -> bool:
    """Wrap JAX's read of a persistent-cache entry (its internal
    `compilation_cache.get_executable_and_time`) in `_filtered_stderr` on the CPU.
    Idempotent; False, and nothing changed, when this JAX has no such function."""
    try:
        from jax._src import compilation_cache
    except ImportError:
        return False
    read = getattr(compilation_cache, "get_executable_and_time", None)
    if read is None:
        return False
    if not getattr(read, "__rsajax_quiet__", False):
        compilation_cache.get_executable_and_time = _quiet(read)
    return True
