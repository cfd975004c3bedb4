"""Broad phase: candidate pairs (i, j, image shift) of a periodic, possibly tilted cell, by a cell list.

Notation (shared by every module of ``cdsim.core``):
  d       dimension (2 or 3)
  h       (d, d) cell matrix, columns are the basis vectors a_1..a_d, upper triangular
  s       (N, d) reduced coordinates in [0, 1):  r = h s
  n       (d,) int image shift: particle j's image at s_j + n
  l       branch vector from i to the image of j:  l = h (s_j + n - s_i)
  gap     |l| - r_i - r_j

Why bins in reduced coordinates: for a tilted cell the bins are parallelograms, and the bin count
along reduced axis k comes from the perpendicular width w_k = 1/|row k of h^-1|, because
|s_k(j) - s_k(i)| = |(h^-1 l)_k| <= |l| / w_k. With n_k bins of reduced size 1/n_k and
w_k / n_k >= cutoff, every pair closer than ``cutoff`` lies in the same or in adjacent bins along
every axis, with the periodic wrap giving the image shift. This holds for every n_k >= 1: with one or
two bins along an axis the three offsets -1, 0, +1 still reach distinct (bin, shift) combinations, so a
tiny cell (2-4 grains across) is searched correctly through all 3^d images without double counting.
Cost: counting sort O(N) + 3^d bins per particle -> O(N) per rebuild.
"""

import numba
import numpy as np

from cdsim.core import jit, pjit


@jit
def bin_particles(s, nbins, bin_of, bin_start, order):
    """Fill bin_of (N,), bin_start (nb+1,) and order (N,) by a counting sort of reduced coordinates.

    nbins (d,) int64: bins per reduced axis. Bin id is row-major over the axes.
    """
    N, d = s.shape
    nb = 1
    for k in range(d):
        nb *= nbins[k]
    for b in range(nb + 1):
        bin_start[b] = 0
    for i in range(N):
        b = 0
        for k in range(d):
            q = int(s[i, k] * nbins[k])
            if q >= nbins[k]:
                q = nbins[k] - 1
            elif q < 0:
                q = 0
            b = b * nbins[k] + q
        bin_of[i] = b
        bin_start[b + 1] += 1
    for b in range(nb):
        bin_start[b + 1] += bin_start[b]
    # stable fill (ascending particle index inside a bin): deterministic output order
    fill = bin_start[:nb].copy()
    for i in range(N):
        b = bin_of[i]
        order[fill[b]] = i
        fill[b] += 1


@jit
def candidate_pairs(s, radius, h, nbins, offsets, margin, bin_of, bin_start, order,
                    out_i, out_j, out_shift):
    """Fill out_i, out_j (M,) int32 and out_shift (M, d) int32 with pairs whose gap < margin.

    Pairs are unique (i < j; every (bin, shift) combination is visited once), grouped by the bin of i
    in bin order (cache-friendly contact order). offsets (3^d, d) int64 holds all of {-1,0,1}^d.
    Returns the number of pairs found; if it exceeds the capacity M, the arrays hold the first M and
    the caller must regrow and call again (never raises on capacity).
    """
    N, d = s.shape
    cap = out_i.shape[0]
    count = 0
    nb_axis = np.empty(d, np.int64)
    sh = np.empty(d, np.int64)
    ds = np.empty(d)
    l = np.empty(d)
    for oi in range(N):
        i = order[oi]
        b = bin_of[i]
        # decode the bin of i into per-axis indices
        rem = b
        for k in range(d - 1, -1, -1):
            nb_axis[k] = rem % nbins[k]
            rem //= nbins[k]
        ri = radius[i]
        for o in range(offsets.shape[0]):
            nbid = 0
            for k in range(d):
                q = nb_axis[k] + offsets[o, k]
                if q < 0:
                    q += nbins[k]
                    sh[k] = -1
                elif q >= nbins[k]:
                    q -= nbins[k]
                    sh[k] = 1
                else:
                    sh[k] = 0
                nbid = nbid * nbins[k] + q
            for p in range(bin_start[nbid], bin_start[nbid + 1]):
                j = order[p]
                if j <= i:
                    continue
                for k in range(d):
                    ds[k] = s[j, k] + sh[k] - s[i, k]
                dist2 = 0.0
                for r in range(d):
                    acc = 0.0
                    for c in range(r, d):  # h upper triangular
                        acc += h[r, c] * ds[c]
                    l[r] = acc
                    dist2 += acc * acc
                reach = ri + radius[j] + margin
                if dist2 < reach * reach:
                    if count < cap:
                        out_i[count] = i
                        out_j[count] = j
                        for k in range(d):
                            out_shift[count, k] = sh[k]
                    count += 1
    return count


@jit
def brute_force_pairs(s, radius, h, margin, out_i, out_j, out_shift):
    """Oracle for tests: fill out_* with all (i<j, shift in {-1,0,1}^d) pairs with gap < margin."""
    N, d = s.shape
    cap = out_i.shape[0]
    count = 0
    n_off = 3 ** d
    sh = np.empty(d, np.int64)
    ds = np.empty(d)
    for i in range(N):
        for j in range(i + 1, N):
            for o in range(n_off):
                rem = o
                for k in range(d):
                    sh[k] = rem % 3 - 1
                    rem //= 3
                for k in range(d):
                    ds[k] = s[j, k] + sh[k] - s[i, k]
                dist2 = 0.0
                for r in range(d):
                    acc = 0.0
                    for c in range(d):
                        acc += h[r, c] * ds[c]
                    dist2 += acc * acc
                reach = radius[i] + radius[j] + margin
                if dist2 < reach * reach:
                    if count < cap:
                        out_i[count] = i
                        out_j[count] = j
                        for k in range(d):
                            out_shift[count, k] = sh[k]
                    count += 1
    return count


def neighbour_offsets(d):
    """All 3^d integer offsets in {-1, 0, 1}^d, (3^d, d) int64."""
    grids = np.meshgrid(*([np.array([-1, 0, 1])] * d), indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)



@jit
def _pairs_of_2d(oi, s, radius, h, nbins, margin, bin_of, order, bin_start, out_i, out_j, out_shift, at, write):
    """2D, scalar-only body of candidate_pairs for grain i = order[oi]: pairs (i, j > i) with gap < margin in
    the same order as candidate_pairs, written from row ``at`` when ``write`` (rows past the capacity are
    counted, not written). Returns the count."""
    nb0 = nbins[0]
    nb1 = nbins[1]
    h00 = h[0, 0]
    h01 = h[0, 1]
    h11 = h[1, 1]
    i = order[oi]
    b = bin_of[i]
    a0 = b // nb1
    a1 = b % nb1
    ri = radius[i]
    six = s[i, 0]
    siy = s[i, 1]
    count = 0
    for o0 in range(-1, 2):
        q0 = a0 + o0
        sh0 = 0
        if q0 < 0:
            q0 += nb0
            sh0 = -1
        elif q0 >= nb0:
            q0 -= nb0
            sh0 = 1
        for o1 in range(-1, 2):
            q1 = a1 + o1
            sh1 = 0
            if q1 < 0:
                q1 += nb1
                sh1 = -1
            elif q1 >= nb1:
                q1 -= nb1
                sh1 = 1
            nbid = q0 * nb1 + q1
            for p in range(bin_start[nbid], bin_start[nbid + 1]):
                j = order[p]
                if j <= i:
                    continue
                dx = s[j, 0] + sh0 - six
                dy = s[j, 1] + sh1 - siy
                lx = h00 * dx + h01 * dy
                ly = h11 * dy
                reach = ri + radius[j] + margin
                if lx * lx + ly * ly < reach * reach:
                    if write and at + count < out_i.shape[0]:
                        out_i[at + count] = i
                        out_j[at + count] = j
                        out_shift[at + count, 0] = sh0
                        out_shift[at + count, 1] = sh1
                    count += 1
    return count


@jit
def candidate_pairs_2d(s, radius, h, nbins, margin, bin_of, bin_start, order, out_i, out_j, out_shift):
    """candidate_pairs specialised to d = 2 (scalars instead of d-loops): identical output. Mutates out_*.
    Returns the number of pairs (> capacity: regrow and call again; the arrays then hold the first rows)."""
    N = s.shape[0]
    count = 0
    for oi in range(N):
        count += _pairs_of_2d(oi, s, radius, h, nbins, margin, bin_of, order, bin_start, out_i, out_j, out_shift,
                              count, True)
    return count


@pjit
def candidate_pairs_parallel_2d(s, radius, h, nbins, margin, bin_of, bin_start, order, counts,
                                out_i, out_j, out_shift):
    """Two-pass parallel candidate_pairs_2d (numba prange over grains): count per grain, prefix sum, fill.
    The output (rows and their order) is identical to candidate_pairs, for any thread count.
    Mutates counts (N + 1,) and out_*. Returns the number of pairs; if it exceeds the capacity nothing is
    written (regrow and call again)."""
    N = s.shape[0]
    cap = out_i.shape[0]
    for oi in numba.prange(N):
        counts[oi + 1] = _pairs_of_2d(oi, s, radius, h, nbins, margin, bin_of, order, bin_start,
                                      out_i, out_j, out_shift, 0, False)
    counts[0] = 0
    for oi in range(N):
        counts[oi + 1] += counts[oi]
    total = counts[N]
    if total > cap:
        return total
    for oi in numba.prange(N):
        _pairs_of_2d(oi, s, radius, h, nbins, margin, bin_of, order, bin_start, out_i, out_j, out_shift,
                     counts[oi], True)
    return total
