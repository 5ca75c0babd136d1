"""rsajax.io.compile_cache: one cache folder per kind of host CPU, and no false SIGILL
alarm when a same-host entry loads.

The alarm is reproduced without a second processor: an entry this host wrote is given
the tuning preferences LLVM adds on some processors (`+prefer-no-gather`,
`+prefer-no-scatter`) in its recorded compile features, in place of disabled features
of the same length, so the entry stays well formed. Loaded by plain JAX, it prints XLA's
alarm; loaded through `compile_cache.enable`, it prints neither that nor the version
note, and the program still comes from the cache with the same result.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

from rsajax.io import compile_cache

REPO = Path(__file__).resolve().parents[1]

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: AMD EPYC 7763 64-Core Processor
cpu MHz\t\t: 2445.406
flags\t\t: fpu sse sse2 avx avx2 fma

processor\t: 1
vendor_id\t: AuthenticAMD
cpu MHz\t\t: 2100.000
"""


def test_host_key_follows_the_processor_not_its_clock_or_flag_order():
    key = compile_cache.host_key(CPUINFO)
    assert re.fullmatch(r"[a-z0-9_]+-amd-epyc-7763-64-core-processor-[0-9a-f]{12}", key)
    reordered = CPUINFO.replace("fpu sse sse2 avx avx2 fma", "fma avx2 avx sse2 sse fpu")
    other_clock = CPUINFO.replace("2445.406", "1500.000")
    assert compile_cache.host_key(reordered) == key
    assert compile_cache.host_key(other_clock) == key
    # another feature set, family or model: another folder
    assert compile_cache.host_key(CPUINFO.replace("avx2 fma", "avx2 avx512f fma")) != key
    assert compile_cache.host_key(CPUINFO.replace("family\t: 25", "family\t: 23")) != key
    assert compile_cache.host_key(CPUINFO.replace("7763", "9654")) != key


def test_folder_is_the_hosts_subfolder(tmp_path):
    assert compile_cache.folder(tmp_path) == tmp_path / compile_cache.host_key()
    assert compile_cache.folder(None) == compile_cache.DEFAULT_BASE / compile_cache.host_key()


ALARM = (
    "E1224 07:42:33.738506    5579 cpu_aot_loader.cc:220] Loading XLA:CPU AOT result. "
    "Target machine feature +prefer-no-gather is not  supported on the host machine. "
    "Machine type used for XLA:CPU compilation doesn't match the machine type for "
    "execution. Compile machine features: [+64bit,+avx] vs host machine features: [+64bit]\n"
)
REAL_MISMATCH = ALARM.replace("+prefer-no-gather", "+avx512f")
NOTE = (
    "W1224 07:42:33.736866    5567 pjrt_executable.cc:642] Assume version compatibility. "
    "PjRt-IFRT does not track XLA executable versions.\n"
)


def test_drop_noise_keeps_everything_but_the_two_messages():
    text = "first\n" + NOTE + ALARM + ALARM.replace("gather", "scatter") + REAL_MISMATCH + "last"
    assert compile_cache.drop_noise(text) == "first\n" + REAL_MISMATCH + "last"


def test_filtered_stderr_writes_the_rest_back_in_order():
    code = f"""
import os, sys
from rsajax.io import compile_cache
os.write(2, b"before\\n")
with compile_cache._filtered_stderr():
    os.write(2, {ALARM.encode()!r})
    print("python line", file=sys.stderr)
    os.write(2, {REAL_MISMATCH.encode()!r} + {NOTE.encode()!r} + b"c line\\n")
os.write(2, b"after\\n")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stderr == "before\npython line\n" + REAL_MISMATCH + "c line\nafter\n"


PROGRAM = r"""
import logging, sys
import jax, jax.numpy as jnp
from rsajax.io import compile_cache
if sys.argv[2] == "quiet":
    compile_cache.enable(sys.argv[1], min_compile_secs=0.0)
else:  # the same folder, given to JAX directly
    jax.config.update("jax_compilation_cache_dir", str(compile_cache.folder(sys.argv[1])))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
logging.basicConfig(level=logging.WARNING, stream=sys.stdout)
logging.getLogger("jax._src.compiler").setLevel(logging.DEBUG)

def f(x):
    x = jax.lax.fori_loop(0, 50, lambda i, x: jnp.sin(x * 1.01 + i), x)
    return jnp.sum(x @ x.T)

print("result", float(jax.jit(f)(jnp.ones((16, 16)))))
"""


def _fly(base: Path, mode: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.run(
        [sys.executable, "-c", PROGRAM, str(base), mode],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300,
    )  # fmt: skip


def _plant_tuning_features(entry: Path) -> bool:
    """Give a cache entry's recorded compile features '+prefer-no-gather' (and
    '+prefer-no-scatter') in place of disabled features of the same length."""
    data = zlib.decompress(entry.read_bytes())
    found = re.search(rb"\+64bit,[+\-a-z0-9._,]+", data)
    if not found:
        return False
    tokens = found.group().split(b",")
    targets = [b"+prefer-no-gather,+prefer-no-scatter", b"+prefer-no-gather"]
    for target in targets:
        for width in (1, 2, 3):
            for i in range(len(tokens) - width + 1):
                window = tokens[i : i + width]
                if all(t.startswith(b"-") for t in window):
                    old = b"," + b",".join(window)
                    if len(old) == len(target) + 1:
                        data = data.replace(old, b"," + target)
                        entry.write_bytes(zlib.compress(data))
                        return True
    return False


def test_a_same_host_entry_with_tuning_features_loads_without_the_alarm(tmp_path):
    first = _fly(tmp_path, "plain")
    assert first.returncode == 0, first.stderr
    entries = sorted(compile_cache.folder(tmp_path).glob("jit_f-*"))
    assert len(entries) == 1
    if not _plant_tuning_features(entries[0]):
        pytest.skip("no x86 feature list of disabled features to plant tuning flags in")
    result = re.search(r"result (\S+)", first.stdout).group(1)

    plain = _fly(tmp_path, "plain")
    assert plain.returncode == 0, plain.stderr
    assert "Target machine feature +prefer-no-gather is not" in plain.stderr
    assert "Persistent compilation cache hit for 'jit_f'" in plain.stdout

    quiet = _fly(tmp_path, "quiet")
    assert quiet.returncode == 0, quiet.stderr
    assert "Persistent compilation cache hit for 'jit_f'" in quiet.stdout
    assert f"result {result}" in quiet.stdout
    assert "cpu_aot_loader" not in quiet.stderr
    assert "Assume version compatibility" not in quiet.stderr
