"""The BLAS thread pool of this process, capped (docs/streaming.md, "Threads").

numpy and scipy each load an OpenBLAS with its own thread pool, as wide as the machine. The service
already runs its work in pools of its own (the stream threads, the animation slots, onnxruntime's intra-op
threads), so a matrix product in two stream threads at once asked for four threads on two cores, and the
idle ones spin: measured 1.6x slower (two threads solving ARKit blocks, 0.55 s against 0.34 s). So the
service runs BLAS in the calling thread.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger("imitator.service")

# the entry point's name in each build: OpenBLAS, its 64-bit-integer build (numpy's wheels), scipy-openblas
SETTERS = ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads64_")


def loaded_openblas() -> list[str]:
    """Paths of the OpenBLAS libraries this process has loaded (Linux: /proc/self/maps)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower() and line.rstrip().endswith(".so")}
    except OSError:
        return []
    return sorted(p for p in paths if p.startswith("/"))


def limit_blas_threads(n: int = 1) -> list[str]:
    """Cap every loaded OpenBLAS at `n` threads; -> the libraries capped. Import numpy (and scipy.fft) first."""
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (and scipy's, where it has its own)

    done = []
    for path in loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in SETTERS:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(int(n)))
                done.append(path)
                break
    if not done:
        log.info("no OpenBLAS found to cap; BLAS threads left as they are")
    return done


def blas_threads() -> dict[str, int]:
    """path -> its current thread count (for tests and diagnostics)."""
    out = {}
    for path in loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("openblas_get_num_threads", "openblas_get_num_threads64_", "scipy_openblas_get_num_threads64_"):
            fn = getattr(lib, name, None)
            if fn is not None:
                out[path] = int(fn())
                break
    return out
