"""Neighbour (Verlet) list management: when to rebuild, the rebuild itself, and warm-start transfer.

The list holds every pair with gap < margin at the rebuild. It stays valid while no unlisted pair can
have come closer than the solver's alert distance. For an unlisted pair, |l0| >= R + margin at the
rebuild (R = r_i + r_j <= 2 r_max); since then the cell deformed by F = h h_ref^-1 and the grains moved
by their fluctuating displacements D (tracked per particle), so
    |l| >= s_min(F) |l0| - |F| |D_j - D_i| >= s_min (R + margin) - 2 |F| max|D|,
and the gap is >= min(0, (s_min - 1) 2 r_max) + s_min margin - 2 |F| max|D|. The list is rebuilt as soon
as this lower bound drops below the alert distance: no contact is ever missed, and a packing at rest
in a cell under slow strain is not rebuilt every step.
"""

from __future__ import annotations

import numpy as np

from cdsim.cell import perpendicular_widths
from cdsim.core.broadphase import (
    bin_particles,
    candidate_pairs,
    candidate_pairs_2d,
    candidate_pairs_parallel_2d,
    neighbour_offsets,
)
from cdsim.core.integrate import max_norm_rows
from cdsim.state import PairList, SimState


class CellTooSmallError(RuntimeError):
    """The cell became narrower than two largest diameters plus the margin (one pair would touch through
    two images)."""


def min_width_required(radius: np.ndarray, margin: float) -> float:
    return 4.0 * float(radius.max()) + margin


def unlisted_gap_bound(st: SimState) -> float:
    """Lower bound of the gap of any pair not in the list (see module docstring)."""
    F = st.h @ np.linalg.inv(st.h_ref)
    sv = np.linalg.svd(F, compute_uv=False)
    smin, smax = float(sv[-1]), float(sv[0])
    dmax = max_norm_rows(st.disp)
    rmax2 = 2.0 * float(st.radius.max())
    return min(0.0, (smin - 1.0) * rmax2) + smin * st.pairs.margin - 2.0 * smax * dmax


def pair_keys(pi: np.ndarray, pj: np.ndarray, shift: np.ndarray, n_particles: int) -> np.ndarray:
    """Unique int64 key of (i, j, shift): shifts are in {-1,0,1} for close pairs; base 5 leaves room."""
    d = shift.shape[1]
    code = np.zeros(len(pi), np.int64)
    for k in range(d):
        code = code * 5 + (shift[:, k].astype(np.int64) + 2)
    return (pi.astype(np.int64) * n_particles + pj.astype(np.int64)) * (5 ** d) + code


class Detector:
    """Owns the broad-phase work arrays; ``rebuild(state, margin)`` replaces ``state.pairs``."""

    def __init__(self, dim: int, n: int, threads: int = 1):
        self.dim = dim
        #: "2d" (serial, d = 2 specialised), "parallel" (numba prange, 2D) or "generic" (any d); all give
        #: the same pairs in the same order
        self.kernel = ("parallel" if threads > 1 else "2d") if dim == 2 else "generic"
        self.counts = np.zeros(n + 1, np.int64)
        self.offsets = neighbour_offsets(dim)
        self.bin_of = np.zeros(n, np.int64)
        self.order = np.zeros(n, np.int64)
        self.bin_start = np.zeros(2, np.int64)
        self.capacity = max(16, 6 * n)

    def rebuild(self, st: SimState, margin: float) -> None:
        widths = perpendicular_widths(st.h)
        need = min_width_required(st.radius, margin)
        if widths.min() < need:
            raise CellTooSmallError(
                f"the cell is {widths.min():.4g} wide (perpendicular width) but must be at least "
                f"{need:.4g} = 2 largest diameters + margin: at step {st.step} it has shrunk too much "
                "(too few grains across for this compression)"
            )
        cutoff = 2.0 * float(st.radius.max()) + margin
        nbins = np.maximum(1, np.floor(widths / cutoff)).astype(np.int64)
        nb = int(np.prod(nbins))
        if self.bin_start.shape[0] != nb + 1:
            self.bin_start = np.zeros(nb + 1, np.int64)
        bin_particles(st.s, nbins, self.bin_of, self.bin_start, self.order)
        while True:
            new = PairList.empty(self.dim, self.capacity)
            if self.kernel == "parallel":
                count = candidate_pairs_parallel_2d(st.s, st.radius, st.h, nbins, margin, self.bin_of,
                                                    self.bin_start, self.order, self.counts, new.pi, new.pj,
                                                    new.shift)
            elif self.kernel == "2d":
                count = candidate_pairs_2d(st.s, st.radius, st.h, nbins, margin, self.bin_of, self.bin_start,
                                           self.order, new.pi, new.pj, new.shift)
            else:
                count = candidate_pairs(st.s, st.radius, st.h, nbins, self.offsets, margin, self.bin_of,
                                        self.bin_start, self.order, new.pi, new.pj, new.shift)
            if count <= new.pi.shape[0]:
                break
            self.capacity = int(count * 1.3) + 16
        new.n = count
        new.margin = margin
        transfer_warm_start(st.pairs, new, st.n)
        st.pairs = new
        st.disp[:] = 0.0
        st.h_ref = st.h.copy()
        st.n_rebuilds += 1


def transfer_warm_start(old: PairList, new: PairList, n_particles: int) -> int:
    """Copy impulses from old to new rows with the same (i, j, shift). Returns the number carried."""
    if old.n == 0 or new.n == 0:
        return 0
    ko = pair_keys(old.pi[:old.n], old.pj[:old.n], old.shift[:old.n], n_particles)
    kn = pair_keys(new.pi[:new.n], new.pj[:new.n], new.shift[:new.n], n_particles)
    order = np.argsort(ko, kind="stable")
    kos = ko[order]
    pos = np.searchsorted(kos, kn)
    pos_c = np.minimum(pos, len(kos) - 1)
    hit = kos[pos_c] == kn
    src = order[pos_c[hit]]
    dst = np.nonzero(hit)[0]
    new.P[dst] = old.P[src]
    new.tangent[dst] = old.tangent[src]
    return int(hit.sum())
