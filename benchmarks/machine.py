"""Which host a timing was measured on: CPU model, cores, vector extensions and a matmul rate.

    python benchmarks/machine.py            # prints one JSON object
    python benchmarks/machine.py --peaks    # XLA's matmul and convolution peaks on every core

The peaks are what ``benchmarks/speed.py`` reports a fit's GFLOP/s against: the rate XLA reaches on
large float32 matmuls (1024 x 1024) and on the Nature-CNN convolutions of the frame methods (a batch
of 64 stacks of 4 84x84 frames through 8x8/4, 4x4/2 and 3x3/1 layers), one program per XLA CPU
device (one device per core, as icil trains), all devices at once.

The project's "2-core machine" is not always the same host (docs/timings.md, "Which machine"), and timings
from two hosts do not compare: every timing records ``host()``, and timings from hosts with another
``identity()`` are not added up.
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


def identity() -> str:
    """The host's name for timings: CPU model, cores and vector extensions."""
    model, flags = cpu_flags()
    extensions = [name for name in VECTOR_EXTENSIONS if name in flags.split()]
    return f"{model}, {os.cpu_count()} cores, {'+'.join(extensions) or 'no AVX'}"


def host() -> dict:
    """``identity()`` with a reading of the moment: the load and the one-core matmul rate, both of
    which change with what else runs, so neither is part of the identity."""
    return {
        "identity": identity(),
        "load": round(os.getloadavg()[0], 2),
        "matmul_gflops_one_core": matmul_gflops(),
    }


def xla_peaks(seconds: float = 2.0) -> dict[str, float]:
    """XLA's float32 GFLOP/s on this host's cores, all at once: ``matmul`` and ``conv``, measured in a
    child process (its own XLA devices, one per core, whatever the caller's JAX set up)."""
    child = subprocess.run(
        [sys.executable, __file__, "--peaks-child", str(seconds)], capture_output=True, text=True, check=True
    )
    return json.loads(child.stdout.strip().splitlines()[-1])


def _xla_peaks(seconds: float) -> dict[str, float]:
    from icil.runtime.backend import use_all_cores

    use_all_cores()
    import jax
    import jax.numpy as jnp

    def matmuls(x, w):
        for _ in range(8):  # unrolled: a loop's body would be counted once by the cost analysis
            x = jnp.tanh(x @ w)
        return x

    def convolutions(x, w1, w2, w3):
        for w, stride in ((w1, 4), (w2, 2), (w3, 1)):
            x = jax.nn.relu(jax.lax.conv_general_dilated(x, w, (stride, stride), "VALID"))
        return x

    key = jax.random.key(0)
    shapes = {
        "matmul": (matmuls, [(1024, 1024), (1024, 1024)]),
        "conv": (convolutions, [(64, 4, 84, 84), (32, 4, 8, 8), (64, 32, 4, 4), (64, 64, 3, 3)]),
    }
    return {
        name: _rate(fn, [0.01 * jax.random.normal(key, s) for s in args], seconds)
        for name, (fn, args) in shapes.items()
    }


def _rate(fn, args, seconds: float) -> float:
    """GFLOP/s of ``fn`` run on every device at once (``pmap``), its FLOPs from XLA's cost analysis."""
    import jax
    import numpy as np

    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    flops = (analysis[0] if isinstance(analysis, list) else analysis)["flops"]
    n = jax.device_count()
    program = jax.pmap(fn)
    stacked = [np.stack([np.asarray(a)] * n) for a in args]
    program(*stacked).block_until_ready()
    count, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        program(*stacked).block_until_ready()
        count += 1
    return round(flops * n * count / (time.perf_counter() - started) / 1e9, 1)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--matmul"]:
        print(_matmul_rate(float(sys.argv[2]), int(sys.argv[3])))
    elif sys.argv[1:2] == ["--peaks-child"]:
        print(json.dumps(_xla_peaks(float(sys.argv[2]))))
    elif sys.argv[1:2] == ["--peaks"]:
        print(json.dumps({"identity": identity(), "load": round(os.getloadavg()[0], 2), **xla_peaks()}))
    else:
        print(json.dumps(host()))
