"""Grain numbering for memory locality: the grains of a state renumbered in cell-list bin order.

Why: the Gauss-Seidel sweep visits the contacts in bin order (the broad phase emits them so), and each
contact reads and writes v, w, 1/m, 1/I of its two grains. With the generator's numbering (random in
space) the two grains of consecutive contacts are far apart in memory; once the grain arrays outgrow the
cache (about 2 MiB of L2 per core here: ~1.6 x 10^4 spheres at ~120 B of per-grain data touched per
sweep) the sweep becomes memory-bound. Measured (docs/performance.md, same captured problems): bin order
gains 3 % / 23 % / 37 % at 10^3 / 10^4 / 10^5 disks and 0 % / 19 % / 2.2x at 10^3 / 10^4 / 10^5 spheres.

When: a fresh run (never a resume: the checkpoint holds the run's numbering, and renumbering again would
break the bitwise resume) renumbers its initial state once when it has at least ``SPATIAL_ORDER_MIN``
grains. Below that the gain is at most ~20 % and the numbering is left as generated, so that every result
published for smaller samples (docs/, earlier versions) stays bitwise reproducible; the threshold goes
when the solver's stopping rule changes (issue 13), which changes every trajectory anyway.

What changes for a user: the row order of the state and of every snapshot (which carry the stable ``id``
of each grain: join on ``id``, never on the row), and, because the Gauss-Seidel order changes, the
trajectory at round-off level (statistically the same run). Everything else (ids, pairs, warm-start
impulses, the 3D contact tangents) is carried over exactly.
"""

from __future__ import annotations

import copy

import numpy as np

#: a fresh run with at least this many grains is renumbered by bin (module doc)
SPATIAL_ORDER_MIN = 16384

#: the per-grain arrays of a SimState (first axis N), all permuted together
GRAIN_ARRAYS = ("s", "v", "w", "radius", "mass", "inertia", "ids", "image", "disp")


def swapped_warm_start(pairs, swap: np.ndarray) -> None:
    """The warm start of pairs seen from the other grain (rows ``swap`` of the first len(swap)).

    The normal and the world impulse flip; 2D: t = z x n flips too, so (P_n, P_t) is unchanged; 3D: t1 is
    kept (it spans the same tangent plane), t2 = n x t1 flips, so P_t1 changes sign and P_t2 does not.
    """
    if pairs.P.shape[1] == 3:
        m = swap.shape[0]
        pairs.P[:m, 1][swap] *= -1.0


def renumber(st, order: np.ndarray):
    """A copy of st in which grain order[k] becomes grain k; pairs, ids and warm-start impulses carried over
    (a pair whose ends swap order keeps pi < pj: its shift and warm start are seen from the other grain)."""
    order = np.asarray(order, np.int64)
    if order.shape != (st.n,) or not np.array_equal(np.sort(order), np.arange(st.n)):
        raise ValueError("renumber: order must be a permutation of 0..N-1")
    out = copy.deepcopy(st)
    inv = np.empty(st.n, np.int64)
    inv[order] = np.arange(st.n)
    for k in GRAIN_ARRAYS:
        setattr(out, k, np.ascontiguousarray(getattr(st, k)[order]))
    p = out.pairs
    m = p.n
    a, b = inv[p.pi[:m]], inv[p.pj[:m]]
    swap = a > b
    p.pi[:m] = np.where(swap, b, a)
    p.pj[:m] = np.where(swap, a, b)
    p.shift[:m][swap] *= -1
    swapped_warm_start(p, swap)
    return out


def bin_order(st) -> np.ndarray:
    """The grains' order by cell-list bin (row-major over the reduced axes, stable inside a bin), with bins
    of the detection's size (2 r_max + margin, at least one per axis)."""
    from cdsim.cell import perpendicular_widths
    from cdsim.core.broadphase import bin_particles

    cutoff = 2.0 * float(st.radius.max()) + float(st.pairs.margin)
    nbins = np.maximum(1, np.floor(perpendicular_widths(st.h) / cutoff)).astype(np.int64)
    bin_of = np.zeros(st.n, np.int64)
    order = np.zeros(st.n, np.int64)
    s = np.ascontiguousarray(st.s - np.floor(st.s))
    bin_particles(s, nbins, bin_of, np.zeros(int(np.prod(nbins)) + 1, np.int64), order)
    return order


def renumber_by_bin(st):
    """A copy of st with the grains renumbered in bin order (neighbours close in memory)."""
    return renumber(st, bin_order(st))


def spatially_ordered(st):
    """The state a fresh run starts from: st renumbered by bin when it has >= SPATIAL_ORDER_MIN grains,
    else st itself (module doc)."""
    if st.n < SPATIAL_ORDER_MIN or st.walls is not None:   # (walls: their per-grain warm starts and the glued
        return st                                          # grains' place at the end are not renumbered yet)
    return renumber_by_bin(st)
