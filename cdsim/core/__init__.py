"""Numba kernels on plain arrays and scalars: the only place where hot loops live.

Contract (checked by tests/test_architecture.py): nothing in ``cdsim.core`` imports from outside
``cdsim.core`` except numpy, numba and math. Kernels take arrays and scalars, mutate the arrays
named in the first line of their docstring, and return counts, flags or residuals. They never
allocate per step in the sweep and never raise on capacity (the Python layer regrows and retries).

All jit options live here:
- ``CDSIM_NUMBA_CACHE`` (default ``1``): on-disk cache of compiled kernels (``cache=True``). The cache
  lives beside the sources in ``__pycache__``; ``cdsim warmup`` fills it once before a parallel batch.
- fastmath is OFF everywhere: the Gauss-Seidel sweep relies on exact IEEE comparisons
  (``max(0, .)``, Coulomb clipping) and on reproducible summation for bitwise determinism.
- ``nogil=True`` so that threads (and the parallel variants) can run kernels concurrently.
- The parallel kernels prefer numba's OpenMP threading layer to TBB (numba's own order is TBB first, whenever a
  libtbb is found, e.g. one that Debian's yade or ParaView packages install): measured on the strip-parallel sweep
  with Anderson extrapolation (a 3D test problem, two threads), TBB took 1.5x OpenMP's time alone, 2.4x with two
  such runs at once, 3x per parallel region (125 against 43 us); in the xdist test suite (two workers, an empty
  cache) the two-thread Anderson tests took 361, 180, 103 and 61 s under TBB, at most 21 s under OpenMP, and the
  whole suite 15 min 14 s against 10 min 15 s. ``NUMBA_THREADING_LAYER`` or ``NUMBA_THREADING_LAYER_PRIORITY`` in the
  environment still decides.
"""

import os

import numba

_CACHE = os.environ.get("CDSIM_NUMBA_CACHE", "1") not in ("0", "false", "False", "no")

if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]


def jit(*args, **kwargs):
    """``numba.njit`` with the project's options (cache, nogil, no fastmath)."""
    kwargs.setdefault("cache", _CACHE)
    kwargs.setdefault("nogil", True)
    kwargs.setdefault("fastmath", False)
    kwargs.setdefault("error_model", "numpy")
    if args and callable(args[0]) and len(args) == 1 and not kwargs.get("_sig"):
        return numba.njit(**kwargs)(args[0])
    return numba.njit(*args, **kwargs)


def pjit(*args, **kwargs):
    """Like :func:`jit` but with ``parallel=True`` (for prange loops without scattered writes)."""
    kwargs.setdefault("parallel", True)
    return jit(*args, **kwargs)
