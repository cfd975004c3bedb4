"""Kernels of the initial-sample generator: overlap removal of a random gas in a periodic (tilted) cell.

Contract (as every module of ``cdsim.core``): plain arrays and scalars in, arrays named in the first
line of each docstring mutated in place, counts/flags returned; no allocation inside the sweep loop
(work arrays come from the caller); nothing imported outside numpy, numba, math and ``cdsim.core``.

Notation:
  d        dimension (2 or 3)
  h        (d, d) cell matrix, columns are the basis vectors, upper triangular; hinv = h^-1
  s        (N, d) reduced coordinates, r = h s, wrapped into [0, 1) between sweeps
  n        integer image shift: the image of j sits at s_j + n
  l        branch vector from i to the image of j: l = h (s_j + n - s_i);  gap = |l| - r_i - r_j

Cell list in reduced coordinates. Along reduced axis k the bins have reduced size 1/nbins[k]; with
w_k = 1/|row k of h^-1| the perpendicular width of the cell, |s_k(j) + n_k - s_k(i)| <= |l| / w_k, so
when w_k / nbins[k] >= the interaction cutoff every interacting image lies in the same or an adjacent
bin along every axis (tilted cells included). For ANY nbins[k] >= 1 the three offsets -1, 0, +1 reach
distinct (bin, shift) combinations (with one bin: bin 0 with shifts -1, 0, +1; with two bins: the other
bin with shift -1 and 0), which is all 3^d images of every candidate in a tiny cell, each visited once.
The only condition is that the cell is wider than the cutoff along every axis (the caller checks it).
"""

import math

import numpy as np

from cdsim.core import jit


@jit
def wrap_unit(s):
    """Mutates s: every reduced coordinate wrapped into [0, 1) (a value that rounds to 1.0 becomes 0.0)."""
    N, d = s.shape
    for i in range(N):
        for k in range(d):
            x = s[i, k]
            x = x - math.floor(x)
            if x >= 1.0 or x < 0.0:
                x = 0.0
            s[i, k] = x


@jit
def bin_particles(s, nbins, bin_of, bin_start, order):
    """Mutates bin_of (N,), bin_start (nb+1,), order (N,): stable counting sort of particles by bin.

    nbins (d,) int64: bins per reduced axis; bin id is row-major over the axes. Inside a bin, particles
    keep ascending index order (deterministic). Returns the number of bins nb.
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
            q = int(math.floor(s[i, k] * nbins[k]))
            if q >= nbins[k]:
                q = nbins[k] - 1
            elif q < 0:
                q = 0
            b = b * nbins[k] + q
        bin_of[i] = b
        bin_start[b + 1] += 1
    for b in range(nb):
        bin_start[b + 1] += bin_start[b]
    # fill from the back with a descending loop so that no extra buffer is needed and order stays stable
    for i in range(N - 1, -1, -1):
        b = bin_of[i]
        bin_start[b + 1] -= 1
        order[bin_start[b + 1]] = i
    # bin_start[b + 1] now holds the start of bin b: shift back by one slot
    for b in range(nb):
        bin_start[b] = bin_start[b + 1]
    bin_start[nb] = N
    return nb


@jit
def _sweep(s, radius, weight, h, hinv, nbins, gap, target_gap, relax, bin_of, bin_start, order, stats):
    """Mutates s, stats: one Gauss-Seidel sweep of pairwise pushes over the cell list (built by the caller).

    Every pair (i < j, image n) whose gap is below ``gap`` is pushed apart along its centre line so that
    its gap becomes ``target_gap`` (times ``relax`` >= 1 on the correction, over-relaxation): i moves by
    weight[j]/(weight[i]+weight[j]) of the correction, j by the rest. Positions are updated at once
    (Gauss-Seidel), in bin order, sequentially: deterministic.
    stats[0] = number of pairs found with gap < gap, stats[1] = smallest gap seen among the candidates,
    stats[2] = largest deficit (``gap`` minus the pair's gap) among the pushed pairs.
    """
    N, d = s.shape
    n_over = 0
    min_gap = np.inf
    max_def = 0.0
    n_comb = 3**d
    # small fixed-size scratch (3 doubles each): not per-particle
    bi = np.empty(3, np.int64)
    ds = np.empty(3)
    lv = np.empty(3)
    for oi in range(N):
        i = order[oi]
        b = bin_of[i]
        rem = b
        for k in range(d - 1, -1, -1):
            bi[k] = rem % nbins[k]
            rem //= nbins[k]
        ri = radius[i]
        for c in range(n_comb):
            cc = c
            nbflat = 0
            for k in range(d):
                o = cc % 3 - 1
                cc //= 3
                t = bi[k] + o
                if t < 0:
                    t += nbins[k]
                    ds[k] = -1.0
                elif t >= nbins[k]:
                    t -= nbins[k]
                    ds[k] = 1.0
                else:
                    ds[k] = 0.0
                nbflat = nbflat * nbins[k] + t
            for oj in range(bin_start[nbflat], bin_start[nbflat + 1]):
                j = order[oj]
                if j <= i:
                    continue
                # branch vector l = h (s_j + n - s_i)
                dist2 = 0.0
                for a in range(d):
                    acc = 0.0
                    for k in range(a, d):
                        acc += h[a, k] * (s[j, k] + ds[k] - s[i, k])
                    lv[a] = acc
                    dist2 += acc * acc
                rsum = ri + radius[j]
                cut = rsum + gap
                if dist2 >= cut * cut:
                    g = math.sqrt(dist2) - rsum
                    if g < min_gap:
                        min_gap = g
                    continue
                dist = math.sqrt(dist2)
                g = dist - rsum
                if g < min_gap:
                    min_gap = g
                n_over += 1
                corr = (target_gap - g) * relax
                if gap - g > max_def:
                    max_def = gap - g
                if dist > 0.0:
                    for a in range(d):
                        lv[a] /= dist
                else:  # coincident centres: push along reduced axis 0's basis vector, deterministic
                    for a in range(d):
                        lv[a] = 0.0
                    lv[0] = 1.0
                wi = weight[j] / (weight[i] + weight[j])
                wj = 1.0 - wi
                # displacement in reduced coordinates: hinv (corr * u)
                for k in range(d):
                    acc = 0.0
                    for a in range(k, d):
                        acc += hinv[k, a] * lv[a]
                    acc *= corr
                    s[i, k] -= wi * acc
                    s[j, k] += wj * acc
    stats[0] = n_over
    stats[1] = min_gap
    stats[2] = max_def


@jit
def remove_overlaps(s, radius, weight, h, hinv, nbins, gap, target_gap, relax, patience, max_sweeps,
                    bin_of, bin_start, order, stats):
    """Mutates s, bin_of, bin_start, order, stats: sweeps of pairwise pushes until no gap is below ``gap``.

    Each sweep wraps s into [0, 1), rebuilds the cell list (O(N)) and runs one Gauss-Seidel sweep of
    pushes (O(N)). The loop ends after the first sweep that finds no pair with gap < ``gap``: that sweep
    moved nothing, so its cell list was exact and its verdict holds for all pairs and all images.

    Over-relaxation with a safeguard: the pushes start over-relaxed by ``relax`` (SOR-like, 1 <= relax < 2;
    ~1.8 removes the overlaps of a dense gas 5-20x faster than plain pushes), and whenever ``patience``
    sweeps pass without a new lowest value of the largest overlap (the deepest pair; the COUNT of
    overlapping pairs is no measure of progress near jamming, where it stays high while every overlap
    shrinks geometrically), the sweep is taken to oscillate and relax is halved towards 1:
    relax <- 1 + (relax - 1) / 2. Once relax is within 0.01 of 1, 3 x ``patience`` more sweeps without
    progress mean a stall (the gas is too dense to be relaxed): the loop gives up early.
    Deterministic (sequential, no timing involved).
    Returns the number of sweeps done when converged; max_sweeps + 1 if the sweeps ran out; minus the
    number of sweeps done if it stalled.
    stats: [pairs below gap in the last sweep, smallest gap in the last sweep, largest deficit, final relax].
    """
    best = np.inf
    since = 0
    for sweep in range(max_sweeps):
        wrap_unit(s)
        bin_particles(s, nbins, bin_of, bin_start, order)
        _sweep(s, radius, weight, h, hinv, nbins, gap, target_gap, relax, bin_of, bin_start, order, stats)
        if stats[0] == 0:
            stats[3] = relax
            return sweep + 1
        if stats[2] < best:
            best = stats[2]
            since = 0
        else:
            since += 1
            if relax - 1.0 < 0.01:
                if since >= 3 * patience:
                    wrap_unit(s)
                    stats[3] = relax
                    return -(sweep + 1)
            elif since >= patience:
                relax = 1.0 + 0.5 * (relax - 1.0)
                best = stats[2]
                since = 0
    wrap_unit(s)
    stats[3] = relax
    return max_sweeps + 1
