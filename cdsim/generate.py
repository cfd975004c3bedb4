"""Initial samples: radii from a distribution, a cell, and non-overlapping positions (a granular gas).

The Python layer validates and allocates; the hot loops are the numba kernels of
:mod:`cdsim.core.generate`. All randomness comes from one ``numpy.random.Generator``, consumed in a fixed
order (radii, then positions), and the kernels are sequential: the same seed gives bitwise identical
radii, cell and positions on every run.

Conventions (physics-notes.md): the cell matrix h has the basis vectors as COLUMNS, is upper triangular,
``r = h s`` with reduced coordinates ``s`` in [0, 1)^d; a grain interacts with the images of the others
shifted by integer vectors n. Grain "volume" is pi r^2 in 2D (disks) and 4/3 pi r^3 in 3D (spheres).
"""

from __future__ import annotations

import math

import numpy as np

from cdsim.config import Bidisperse, Lognormal, Mono, Uniform
from cdsim.core import generate as _k

__all__ = [
    "GenerationError",
    "sample_radii",
    "grain_volumes",
    "cell_for_packing_fraction",
    "perpendicular_widths",
    "min_perpendicular_width",
    "generate_positions",
    "generate_sample",
]

#: default bound on the overlap-removal sweeps of :func:`generate_positions`
DEFAULT_MAX_SWEEPS = 20000
#: initial over-relaxation of the pushes, and the sweeps without progress before it is halved towards 1
_RELAX = 1.8
_PATIENCE = 100
#: lognormal truncation by resampling gives up after this many rounds (acceptance far too low)
_MAX_RESAMPLE_ROUNDS = 1000


class GenerationError(ValueError):
    """The generator cannot produce the requested sample (bad input, or no non-overlapping state found)."""


# --------------------------------------------------------------------------- radii
def sample_radii(radius_model, count: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``count`` radii (float64, shape (count,)) from a :mod:`cdsim.config` radius model.

    - ``Mono(value)``: all radii equal to ``value``; consumes no random numbers.
    - ``Uniform(min, max)``: uniform in RADIUS on [min, max] (``rng.uniform``; not uniform in volume).
    - ``Bidisperse(small, large, large_fraction)``: exactly ``round(count * large_fraction)`` (Python's
      ``round``, halves to even) grains of radius ``large``, the rest ``small``, in a random order
      (``rng.permutation``).
    - ``Lognormal(median, sigma, min, max)``: ``ln r ~ N(ln median, sigma)``, truncated to [min, max]
      (a missing bound is no bound) by RESAMPLING the draws that fall outside (never clipping), so the
      result follows the truncated distribution exactly. If the bounds leave so little probability that
      1000 rounds of resampling do not fill the sample, GenerationError is raised.
    """
    count = int(count)
    if count < 0:
        raise GenerationError(f"count must be >= 0, got {count}")
    if isinstance(radius_model, Mono):
        return np.full(count, float(radius_model.value))
    if isinstance(radius_model, Uniform):
        return rng.uniform(float(radius_model.min), float(radius_model.max), count)
    if isinstance(radius_model, Bidisperse):
        n_large = int(round(count * radius_model.large_fraction))
        r = np.full(count, float(radius_model.small))
        r[:n_large] = float(radius_model.large)
        return rng.permutation(r)
    if isinstance(radius_model, Lognormal):
        lo = 0.0 if radius_model.min is None else float(radius_model.min)
        hi = math.inf if radius_model.max is None else float(radius_model.max)
        mu, sig = math.log(radius_model.median), float(radius_model.sigma)
        r = np.exp(rng.normal(mu, sig, count))
        bad = np.flatnonzero((r < lo) | (r > hi))
        rounds = 0
        while bad.size:
            rounds += 1
            if rounds > _MAX_RESAMPLE_ROUNDS:
                raise GenerationError(
                    f"lognormal radii: the bounds [{lo}, {hi}] keep too little of the distribution "
                    f"(median {radius_model.median}, sigma {sig}) to be sampled by resampling; widen them"
                )
            r[bad] = np.exp(rng.normal(mu, sig, bad.size))
            bad = bad[(r[bad] < lo) | (r[bad] > hi)]
        return r
    raise GenerationError(f"unknown radius model {type(radius_model).__name__}: expected Mono, Uniform, "
                          "Bidisperse or Lognormal from cdsim.config")


def grain_volumes(radii, dim: int) -> np.ndarray:
    """pi r^2 (2D disks) or 4/3 pi r^3 (3D spheres), per grain."""
    r = np.asarray(radii, dtype=float)
    if dim == 2:
        return math.pi * r * r
    if dim == 3:
        return (4.0 / 3.0) * math.pi * r**3
    raise GenerationError(f"dimension must be 2 or 3, got {dim}")


# --------------------------------------------------------------------------- cell
def cell_for_packing_fraction(radii, dim: int, packing_fraction: float) -> np.ndarray:
    """Square (2D) or cubic (3D) h = L I with sum(grain volume) / det(h) == packing_fraction."""
    if not (0.0 < packing_fraction < 1.0):
        raise GenerationError(f"packing_fraction must lie in (0, 1), got {packing_fraction}")
    vol = float(np.sum(grain_volumes(radii, dim)))
    if not vol > 0.0:
        raise GenerationError("cannot size a cell for zero grain volume (no grains?)")
    side = (vol / packing_fraction) ** (1.0 / dim)
    return side * np.eye(dim)


def _check_h(h, dim: int | None = None) -> np.ndarray:
    h = np.array(h, dtype=float)
    if h.ndim != 2 or h.shape[0] != h.shape[1] or h.shape[0] not in (2, 3):
        raise GenerationError(f"h must be a 2x2 or 3x3 matrix, got shape {h.shape}")
    if dim is not None and h.shape[0] != dim:
        raise GenerationError(f"h is {h.shape[0]}x{h.shape[0]} but dimension is {dim}")
    if not np.all(np.isfinite(h)):
        raise GenerationError("h has non-finite entries")
    if np.any(np.tril(h, -1) != 0.0):
        raise GenerationError("h must be upper triangular (columns are the basis vectors; rotation removed)")
    if np.any(np.diag(h) <= 0.0):
        raise GenerationError(f"the diagonal of h must be > 0, got {np.diag(h)}")
    return h


def perpendicular_widths(h) -> np.ndarray:
    """w_k = 1 / |row k of h^-1|: the distance between the two faces of the cell spanned by the other axes."""
    h = np.asarray(h, dtype=float)
    return 1.0 / np.linalg.norm(np.linalg.inv(h), axis=1)


def min_perpendicular_width(h) -> float:
    """The smallest perpendicular width of the cell, min_k 1 / |row k of h^-1|."""
    return float(np.min(perpendicular_widths(h)))


# --------------------------------------------------------------------------- positions
def _bin_counts(widths: np.ndarray, cutoff: float, n: int) -> np.ndarray:
    """Bins per reduced axis: reduced size 1/nb_k with w_k / nb_k >= cutoff, total capped near 4 N."""
    nb = np.maximum(1, np.floor(widths / (cutoff * (1.0 + 1e-9))).astype(np.int64))
    cap = max(27, 4 * n)
    while int(np.prod(nb)) > cap:
        nb = np.maximum(1, nb // 2)  # fewer, larger bins stay correct
    return nb.astype(np.int64)


def generate_positions(radii, h, rng: np.random.Generator, gap: float | None = None, *,
                       max_sweeps: int = DEFAULT_MAX_SWEEPS) -> np.ndarray:
    """Reduced coordinates (N, d) in [0, 1) of grains that overlap nowhere, every periodic image included.

    Guarantee: every pair, through every image, has centre distance >= r_i + r_j + gap (default
    gap = 1e-6 x mean radius, so that grains start strictly apart). Raises GenerationError if no such
    state is reached within ``max_sweeps`` sweeps or the relaxation stalls (packing fraction too high;
    at 0.95 in 2D it gives up after ~2000 sweeps, about 1 s per 10^3 grains), or if the cell is
    narrower than the largest interaction distance 2 r_max + gap along some axis (a grain would touch
    its own image).

    Algorithm (random gas + iterative overlap removal, all loops in numba, O(N) per sweep):
      1. centres uniform in the reduced cell (``rng.random((N, d))``), then the grains renumbered once
         by bin (stable counting sort) so that neighbours sit close in memory (about 2x faster sweeps at
         10^5 grains); the result comes back in the input order of ``radii``;
      2. sweeps, each: wrap into [0, 1); counting-sort the grains into a cell list binned in REDUCED
         coordinates, the bin count along axis k set by the perpendicular width w_k so that the reduced
         bin size covers the cutoff 2 r_max + gap (correct in tilted cells); for every pair (i < j,
         image n) found in the 3^d neighbour (bin, shift) combinations with gap below ``gap``, push the
         two grains apart along their centre line, at once (Gauss-Seidel, sequential in bin order:
         deterministic), to a gap of 2 x ``gap`` (target slightly above the threshold so that round-off
         cannot leave pairs hovering at it), the correction shared in inverse proportion to the grain
         volumes (a small grain moves more than a large one) and OVER-RELAXED by a factor 1.8 (as in
         SOR: 5-20x fewer sweeps than plain pushes for a dense gas), with a safeguard: after 100 sweeps
         without a new lowest largest-overlap the factor is halved towards 1 (1.8 -> 1.4 -> 1.2 ...),
         so an oscillating over-relaxed sweep still ends up converging;
      3. stop after the first sweep that finds no pair with gap < ``gap``: that sweep moved nothing, so
         its cell list was exact and the guarantee holds for all pairs and images (tiny cells too: with
         one or two bins along an axis the neighbour combinations are all 3 images of each candidate).
    """
    r = np.ascontiguousarray(radii, dtype=np.float64)
    if r.ndim != 1:
        raise GenerationError("radii must be a 1-D array")
    h = _check_h(h)
    dim = h.shape[0]
    n = r.shape[0]
    if n == 0:
        return np.zeros((0, dim))
    if not np.all(r > 0.0) or not np.all(np.isfinite(r)):
        raise GenerationError("radii must be finite and > 0")
    if gap is None:
        gap = 1e-6 * float(np.mean(r))
    gap = float(gap)
    if not gap >= 0.0:
        raise GenerationError(f"gap must be >= 0, got {gap}")
    cutoff = 2.0 * float(np.max(r)) + gap
    widths = perpendicular_widths(h)
    if np.min(widths) < cutoff:
        raise GenerationError(
            f"the cell is too small: its narrowest perpendicular width {np.min(widths):.6g} is below the "
            f"largest interaction distance 2 r_max + gap = {cutoff:.6g}, so a grain would overlap its own "
            "periodic image"
        )
    phi = float(np.sum(grain_volumes(r, dim))) / float(np.linalg.det(h))
    if phi >= 1.0:
        raise GenerationError(f"packing fraction {phi:.4g} >= 1: the grains cannot fit in the cell")
    nbins = _bin_counts(widths, cutoff + 1e-12 * float(np.max(np.abs(h))), n)
    nb_total = int(np.prod(nbins))

    s0 = np.ascontiguousarray(rng.random((n, dim)))
    hinv = np.ascontiguousarray(np.linalg.inv(h))
    bin_of = np.empty(n, np.int64)
    bin_start = np.empty(nb_total + 1, np.int64)
    order = np.empty(n, np.int64)
    stats = np.zeros(4)
    # Work on a copy sorted by bin (stable counting sort): neighbours sit close in memory, which keeps a
    # sweep over 10^5 grains in cache (~2x faster); grains move little, so one sort at the start is enough.
    _k.bin_particles(s0, nbins, bin_of, bin_start, order)
    perm = order.copy()
    s = np.ascontiguousarray(s0[perm])
    rw = np.ascontiguousarray(r[perm])
    # The kernel tests gaps against a threshold raised by a few ulps of the cell size, so that the
    # guarantee survives a differently rounded evaluation of the same distances (e.g. a numpy oracle).
    check_gap = gap + 1e-12 * float(np.max(np.abs(h)))
    target_gap = 2.0 * check_gap if gap > 0.0 else check_gap + 1e-9 * float(np.mean(r))
    sweeps = _k.remove_overlaps(s, rw, rw**dim, np.ascontiguousarray(h), hinv, nbins, check_gap, target_gap,
                                _RELAX, _PATIENCE, int(max_sweeps), bin_of, bin_start, order, stats)
    if sweeps > max_sweeps or sweeps < 0:
        why = f"within {max_sweeps} sweeps" if sweeps > 0 else f"(stalled after {-sweeps} sweeps)"
        raise GenerationError(
            f"could not remove the overlaps of {n} grains at packing fraction {phi:.4g} in {dim}D {why}: "
            f"{int(stats[0])} pairs still closer than the gap {gap:.3g}, deepest overlap "
            f"{max(0.0, stats[2] - gap):.3g}; lower the packing fraction (the generator reaches about "
            "0.80 in 2D and 0.55 in 3D) and compress the gas in a first stage instead"
        )
    out = np.empty_like(s)
    out[perm] = s
    return out


def generate_sample(radius_model, count: int, dim: int, seed: int, packing_fraction: float | None = None,
                    h=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(radii, h, s) of a generated gas: radii from ``radius_model``, the cell, non-overlapping positions.

    Give exactly one of ``packing_fraction`` (square/cubic cell sized by :func:`cell_for_packing_fraction`)
    or ``h`` (upper-triangular cell matrix, columns = basis vectors). ``rng = np.random.default_rng(seed)``
    feeds radii then positions: the same arguments give bitwise identical arrays.
    """
    if dim not in (2, 3):
        raise GenerationError(f"dimension must be 2 or 3, got {dim}")
    if (packing_fraction is None) == (h is None):
        raise GenerationError("give exactly one of packing_fraction or h")
    rng = np.random.default_rng(seed)
    radii = sample_radii(radius_model, count, rng)
    if h is None:
        cell = cell_for_packing_fraction(radii, dim, packing_fraction)
    else:
        cell = _check_h(h, dim)
    s = generate_positions(radii, cell, rng)
    return radii, cell, s
