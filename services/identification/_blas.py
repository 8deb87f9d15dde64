"""Best-effort single-threaded BLAS for the identification's many small dense operations.

On a shared, loaded machine OpenBLAS threads on (N x 12) QR factorisations and products
spin against each other: measured 40x slower than one thread. :func:`single_thread_blas`
sets the thread count of every OpenBLAS loaded in the process to 1 and restores it.
It is a no-op where the library or its symbols are not found (other BLAS, other OS).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os

_LIBS: list | None = None


def _find() -> list:
    global _LIBS
    if _LIBS is not None:
        return _LIBS
    paths = set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                p = line.split()[-1]
                if "openblas" in os.path.basename(p).lower() and p.endswith(".so") or ".so." in p and "openblas" in p:
                    paths.add(p)
    except OSError:
        import numpy
        import scipy

        for mod in (numpy, scipy):
            base = os.path.dirname(os.path.dirname(mod.__file__))
            paths.update(glob.glob(os.path.join(base, "*.libs", "*openblas*.so*")))
    libs = []
    for p in sorted(paths):
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for suffix in ("64_", ""):
            for prefix in ("scipy_openblas", "openblas"):
                s, g = f"{prefix}_set_num_threads{suffix}", f"{prefix}_get_num_threads{suffix}"
                if hasattr(lib, s) and hasattr(lib, g):
                    libs.append((getattr(lib, s), getattr(lib, g)))
                    break
            else:
                continue
            break
    _LIBS = libs
    return libs


@contextlib.contextmanager
def single_thread_blas():
    """Context manager: OpenBLAS on one thread inside, previous thread counts restored after."""
    saved = []
    try:
        for setter, getter in _find():
            try:
                saved.append((setter, int(getter())))
                setter(1)
            except Exception:  # pragma: no cover - exotic builds
                pass
    except Exception:  # pragma: no cover
        saved = []
    try:
        yield
    finally:
        for setter, n in saved:
            try:
                setter(n)
            except Exception:  # pragma: no cover
                pass
