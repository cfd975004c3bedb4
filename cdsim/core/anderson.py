"""Anderson acceleration of the nonlinear Gauss-Seidel solve (solver.acceleration = "anderson").

Gauss-Seidel is a fixed-point iteration P_{k+1} = G(P_k) on the contact impulses (G: one sweep; the grains'
and the cell's velocities follow P linearly). On dense packings it converges slowly because a few smooth,
collective modes of the error decay slowly (docs/solver.md: its change decays like a power law, not
geometrically). Anderson's extrapolation (D. G. Anderson, J. ACM 12 (1965) 547; in the form of H. F. Walker
& P. Ni, SIAM J. Numer. Anal. 49 (2011) 1715, "type II") takes those modes out: with the changes
f_j = G(x_j) - x_j of the last m + 1 blocks of sweeps and their differences dF_j = f_j - f_{j-1},
dG_j = G(x_j) - G(x_{j-1}),

    gamma = argmin || f_k - dF gamma ||_2,    x_{k+1} = G(x_k) - dG gamma,

then projected contact by contact on the set the Gauss-Seidel update keeps (P_n >= 0, |P_t| <= mu P_n), and
the change applied to the bodies (contact.apply_impulse, cellbody.absorb), so that velocities and impulses stay
consistent. One extrapolation every PERIOD sweeps (Anderson acceleration of G^PERIOD): an extrapolation costs
about one sweep, and every second sweep needs 10-15 % more sweeps than every sweep (measured, docs/solver.md).

Safeguard: the iteration is nonsmooth (contacts open, close, stick and slip), where Anderson's linear model
does not hold and has no convergence proof. When the change f_k of a block is larger than the previous
block's, the history is dropped (a restart) and that block is not extrapolated, so the solve falls back to
plain Gauss-Seidel until the model is good again. The stopping rules are checked on the swept iterate, before
any extrapolation, as without acceleration; the change rules measure ||G(x) - x|| of the sweep after the
extrapolated point, the fixed-point residual there. The error rule's estimate assumes Gauss-Seidel's own
decay of the change and is not offered with it (config.Solver).

The least-squares problem is solved by its m x m normal equations (the Gram matrix of dF, updated by one row
per block) with a Tikhonov term 1e-10 of its trace: m <= 10 here, so a Cholesky factorisation written out is
cheaper than a library call and needs no LAPACK.
"""

import math
from typing import NamedTuple

import numpy as np

from cdsim.core import cellbody, jit
from cdsim.core.bodies import friction_of
from cdsim.core.contact import apply_impulse

#: depth m: how many past blocks the extrapolation combines (5 and 10 needed the same sweeps, 3 a few more:
#: docs/solver.md)
DEPTH = 5
#: sweeps per extrapolation
PERIOD = 2
#: the Tikhonov term of the normal equations, relative to the Gram matrix's mean diagonal
REGULARISATION = 1e-10


class AndersonWork(NamedTuple):
    """The history of one solve, for up to ``capacity`` contacts with nc impulse components each (1: the normal
    only, frictionless scenes; d: all). Allocated once per Stepper (anderson_work)."""
    d_f: np.ndarray     # (DEPTH, capacity * nc) differences of the blocks' changes f
    d_g: np.ndarray     # (DEPTH, capacity * nc) differences of the blocks' results G(x)
    f_prev: np.ndarray  # (capacity * nc,)
    g_prev: np.ndarray  # (capacity * nc,)
    x: np.ndarray       # (capacity * nc,) the impulses at the start of the current block
    gram: np.ndarray    # (DEPTH, DEPTH) dF_i . dF_j
    rhs: np.ndarray     # (DEPTH,) dF_i . f_k, then gamma
    chol: np.ndarray    # (DEPTH, DEPTH) work space of the factorisation
    state: np.ndarray   # int64 (4,): columns filled, next column to write, 1 if f_prev / g_prev hold a block,
                        # the period (sweeps per extrapolation)
    fnorm: np.ndarray   # (1,) ||f|| of the previous block


def anderson_work(capacity: int, nc: int, period: int = PERIOD) -> AndersonWork:
    size = capacity * nc
    return AndersonWork(np.zeros((DEPTH, size)), np.zeros((DEPTH, size)), np.zeros(size), np.zeros(size),
                        np.zeros(size), np.zeros((DEPTH, DEPTH)), np.zeros(DEPTH), np.zeros((DEPTH, DEPTH)),
                        np.array([0, 0, 0, period], np.int64), np.zeros(1))


def fits(aw: AndersonWork | None, capacity: int, nc: int) -> bool:
    """Whether aw is the work space anderson_work(capacity, nc) would make (its layout depends on both)."""
    return aw is not None and aw.x.shape[0] == capacity * nc


@jit
def begin(n, nc, P, aw):
    """Start a solve: no history; x <- P (the warm start)."""
    aw.state[0] = 0
    aw.state[1] = 0
    aw.state[2] = 0
    for k in range(n):
        for r in range(nc):
            aw.x[k * nc + r] = P[k, r]


@jit
def _solve_gram(aw, filled):
    """gamma <- (gram + lambda I)^-1 rhs over the first `filled` columns (Cholesky; the history's own order is
    irrelevant to the solution). Returns False if the factorisation fails (then no extrapolation)."""
    G = aw.gram
    L = aw.chol
    b = aw.rhs
    tr = 0.0
    for i in range(filled):
        tr += G[i, i]
    if not tr > 0.0:
        return False
    lam = REGULARISATION * tr / filled
    for i in range(filled):
        for j in range(i + 1):
            s = G[i, j] + (lam if i == j else 0.0)
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for i in range(filled):          # L y = b
        s = b[i]
        for q in range(i):
            s -= L[i, q] * b[q]
        b[i] = s / L[i, i]
    for i in range(filled - 1, -1, -1):  # L' gamma = y
        s = b[i]
        for q in range(i + 1, filled):
            s -= L[q, i] * b[q]
        b[i] = s / L[i, i]
    return True


@jit
def extrapolate(dim, n, nc, C, v, w, inv_m, inv_I, cell, mu, aw):
    """After a block of sweeps (C.P = G(x)): update the history and, unless the block's change grew (restart),
    replace P by the projected extrapolation, its change applied contact by contact to the grains and the cell
    (contact.apply_impulse, cellbody.absorb with the cell's rate bound), as a sweep applies its own: velocities
    and impulses stay consistent to the round-off of plain Gauss-Seidel. (Extrapolating the bodies' velocities
    with the same coefficients from their own history, velocities being affine in P, was no faster here and
    let them drift from the impulses by 1e-12 to 1e-10 relative through the coefficients' cancellations.) The
    passes stream over contiguous rows, the dot products by np.dot. Mutates C.P, v, w, cell.hdot(_raw) and aw.
    Returns 1 if it extrapolated, 0 if not."""
    P = C.P
    d = len(dim)
    m = aw.d_f.shape[0]
    filled = aw.state[0]
    c = aw.state[1]
    have_prev = aw.state[2] == 1
    size = n * nc
    dF = aw.d_f
    dG = aw.d_g
    x = aw.x
    fp = aw.f_prev
    gp = aw.g_prev
    # pass 1: f = G(x) - x and the new columns dF, dG (overwriting the oldest when the history is full); x <- G(x)
    f2 = 0.0
    for k in range(n):
        for r in range(nc):
            q = k * nc + r
            g = P[k, r]
            f = g - x[q]
            f2 += f * f
            dF[c, q] = f - fp[q]
            dG[c, q] = g - gp[q]
            fp[q] = f
            gp[q] = g
            x[q] = g
    fn = math.sqrt(f2)
    restart = have_prev and fn > aw.fnorm[0]
    aw.fnorm[0] = fn
    if not have_prev or restart:
        # no difference to form (the first block), or the model failed: drop the history; this block (x = P,
        # set above) starts a new one
        aw.state[0] = 0
        aw.state[1] = 0
        aw.state[2] = 1
        return 0
    if filled < m:
        filled += 1
    newc = dF[c, :size]
    for j in range(filled):
        col = dF[j, :size]
        gj = np.dot(newc, col)
        aw.gram[c, j] = gj
        aw.gram[j, c] = gj
        aw.rhs[j] = np.dot(fp[:size], col)
    aw.state[0] = filled
    aw.state[1] = (c + 1) % m
    gamma = aw.rhs
    if not _solve_gram(aw, filled):
        return 0
    # pass 2: x <- G(x) - dG gamma
    for j in range(filled):
        gj = gamma[j]
        dgj = dG[j]
        for q in range(size):
            x[q] -= gj * dgj[q]
    # pass 3: x projected on P_n >= 0, |P_t| <= mu P_n (the set the Gauss-Seidel update keeps); P <- x, its change
    # applied to the bodies
    dP = np.zeros(d)
    pw = np.zeros(3)
    cell_on = cell.comps.shape[0] > 0
    for k in range(n):
        o = k * nc
        pn = max(x[o], 0.0)
        x[o] = pn
        if nc > 1:
            lim = friction_of(mu, k) * pn
            at = 0.0
            for r in range(1, nc):
                at += x[o + r] * x[o + r]
            at = math.sqrt(at)
            if at > lim:
                f = lim / at
                for r in range(1, nc):
                    x[o + r] *= f
        moved = False
        for r in range(nc):
            dP[r] = x[o + r] - P[k, r]
            moved = moved or dP[r] != 0.0
            P[k, r] = x[o + r]
        if moved:
            apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
            if cell_on:
                cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])
    return 1
