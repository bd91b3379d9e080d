"""Which host a timing was measured on: CPU model, cores, vector extensions and a matmul rate.

    python benchmarks/machine.py            # prints one JSON object

The project's "2-core machine" is not always the same host. On 2026-12-16 it was an AVX2 host whose
single-core float32 matmul ran at 35-37 GFLOP/s, and figure-3 cells and the test suite took 1.6-2.8x
as long as on the earlier host (131-134 GFLOP/s per core). So every timing here records ``host()``,
and timings from hosts with another ``identity`` are not added up.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

VECTOR_EXTENSIONS = ("avx512f", "avx512_bf16", "avx512_vnni", "avx2", "fma", "avx")


def cpu_flags() -> tuple[str, str]:
    """The CPU's model name and flags from ``/proc/cpuinfo`` (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor(), ""
    first_cpu = [line.split(":", 1) for line in text.split("\n\n")[0].splitlines() if ":" in line]
    fields = {key.strip(): value.strip() for key, value in first_cpu}
    return fields.get("model name", platform.processor()), fields.get("flags", "")


def matmul_gflops(seconds: float = 2.0, size: int = 512) -> float:
    """Single-thread float32 matmul rate of one core, in a child process (BLAS threads are fixed when
    numpy loads, so the caller's numpy may use more than one)."""
    child = subprocess.run(
        [sys.executable, __file__, "--matmul", str(seconds), str(size)],
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        check=True,
    )
    return float(child.stdout)


def _matmul_rate(seconds: float, size: int) -> float:
    import numpy as np

    rng = np.random.default_rng(0)
    a, b = rng.random((size, size), np.float32), rng.random((size, size), np.float32)
    a @ b
    count, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        a @ b
        count += 1
    return round(2 * size**3 * count / (time.perf_counter() - started) / 1e9, 1)


def host(measure: bool = True) -> dict:
    """``identity`` (model, cores, vector extensions) names the host; the matmul rate is a reading,
    lower when the machine is busy, so it is recorded with the load but not part of the identity."""
    model, flags = cpu_flags()
    extensions = [name for name in VECTOR_EXTENSIONS if name in flags.split()]
    identity = f"{model}, {os.cpu_count()} cores, {'+'.join(extensions) or 'no AVX'}"
    reading = {"identity": identity, "load": round(os.getloadavg()[0], 2)}
    if measure:
        reading["matmul_gflops_one_core"] = matmul_gflops()
    return reading


if __name__ == "__main__":
    if sys.argv[1:2] == ["--matmul"]:
        print(_matmul_rate(float(sys.argv[2]), int(sys.argv[3])))
    else:
        print(json.dumps(host()))
