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
the bodies moved with it. The bodies' velocities (and the cell's rate) are affine in P, so they are
extrapolated with the same coefficients from their own history, a stream over the bodies; only what the
projection changes is applied contact by contact (contact.apply_impulse, cellbody.absorb), and at the end of
the solve (finish) the bodies are recomputed from their state at the start of the acceleration and the total
impulse change since,
contact by contact as a sweep does, so that velocities and impulses leave the solve consistent to the
round-off of plain Gauss-Seidel (the extrapolated velocities drift from the impulses by 1e-12 to 1e-10,
relative, through the coefficients' cancellations). One extrapolation every PERIOD sweeps (Anderson
acceleration of G^PERIOD), after START plain ones: an extrapolation costs 0.5-0.7 sweep; extrapolating after
every sweep saved 10-17 % of the sweeps but was slower with friction and as fast without, every third sweep
was slower at 10^5 disks (docs/solver.md).

Safeguard: the iteration is nonsmooth (contacts open, close, stick and slip), where Anderson's linear model
does not hold and has no convergence proof. When the change f_k of a block is larger than the previous
block's, the history is dropped (a restart) and that block is not extrapolated, so the solve falls back to
plain Gauss-Seidel until the model is good again. The stopping rules are checked on the swept iterate, before
any extrapolation, as without acceleration; the change rules measure ||G(x) - x|| of the sweep after the
extrapolated point, the fixed-point residual there. The error rule's estimate assumes Gauss-Seidel's own
decay of the change and is not offered with it (config.Solver).

On solver.threads > 1 (the strip-parallel solve, sweep.sweep_blocks) the extrapolation runs in parallel too
(extrapolate_blocks): its first pass and the bodies' extrapolation in fixed chunks, their dot products summed in
chunk order, and the projection's changes applied strip by strip as a sweep applies its updates, each strip
with its own copy of the cell. The serial extrapolation had cost what the parallel sweeps saved on 10^5 disks
with friction (docs/solver.md).

The least-squares problem is solved by its m x m normal equations (the Gram matrix of dF, updated by one row
per block) with a Tikhonov term 1e-10 of its mean diagonal: m <= 10 here, so a Cholesky factorisation written out is
cheaper than a library call and needs no LAPACK.
"""

import math
from typing import NamedTuple

import numba
import numpy as np

from cdsim.core import cellbody, jit, pjit
from cdsim.core.bodies import friction_of
from cdsim.core.contact import apply_impulse

#: depth m: how many past blocks the extrapolation combines (on the genuine 10^4-disk problems 10 needed the same
#: sweeps as 5, and 3 1-3 % more, in a prototype of this module)
DEPTH = 5
#: sweeps per extrapolation
PERIOD = 2
#: the acceleration starts after this many plain sweeps (begin): a solve that stops sooner pays nothing for it
#: (measured: a 9-sweep solve of 10^4 spheres ran 11 % slower with it from the first sweep)
START = 8
#: the Tikhonov term of the normal equations, relative to the Gram matrix's mean diagonal
REGULARISATION = 1e-10


class AndersonWork(NamedTuple):
    """The history of one solve, for up to ``capacity`` contacts with nc impulse components each (1: the normal
    only, frictionless scenes; d: all) and nb bodies with nv velocity components (d, and the rotation's when
    nc > 1: 1 in 2D, 3 in 3D), then the cell's d x d rate. Allocated once per Stepper (anderson_work)."""
    d_f: np.ndarray     # (DEPTH, capacity * nc) differences of the blocks' changes f
    d_g: np.ndarray     # (DEPTH, capacity * nc) differences of the blocks' results G(x)
    d_v: np.ndarray     # (DEPTH, nb * nv + d * d) differences of the bodies' state at G(x) (cell: hdot_raw)
    f_prev: np.ndarray  # (capacity * nc,)
    g_prev: np.ndarray  # (capacity * nc,)
    v_prev: np.ndarray  # (nb * nv + d * d,)
    x: np.ndarray       # (capacity * nc,) the impulses at the start of the current block
    p0: np.ndarray      # (capacity * nc,) the impulses at the start of the solve
    v0: np.ndarray      # (nb * nv + d * d,) the bodies at the start of the solve
    gram: np.ndarray    # (DEPTH, DEPTH) dF_i . dF_j
    rhs: np.ndarray     # (DEPTH,) dF_i . f_k, then gamma
    chol: np.ndarray    # (DEPTH, DEPTH) work space of the factorisation
    state: np.ndarray   # int64 (6,): columns filled, next column to write, 1 if the *_prev hold a block, the period
                        # (sweeps per extrapolation), extrapolations in this solve, the sweeps before the start
    fnorm: np.ndarray   # (1,) ||f|| of the previous block


def _body_size(nc: int, nb: int, d: int) -> tuple[int, int]:
    nv = d + ((1 if d == 2 else 3) if nc > 1 else 0)
    return nv, nb * nv + d * d


def anderson_work(capacity: int, nc: int, nb: int, d: int, period: int = PERIOD, start: int = START) -> AndersonWork:
    """The work space of a solve of up to `capacity` contacts (nc components each) between nb bodies in d
    dimensions, extrapolating every `period` sweeps after the first `start`."""
    size = capacity * nc
    bsize = _body_size(nc, nb, d)[1]
    return AndersonWork(np.zeros((DEPTH, size)), np.zeros((DEPTH, size)), np.zeros((DEPTH, bsize)), np.zeros(size),
                        np.zeros(size), np.zeros(bsize), np.zeros(size), np.zeros(size), np.zeros(bsize),
                        np.zeros((DEPTH, DEPTH)), np.zeros(DEPTH), np.zeros((DEPTH, DEPTH)),
                        np.array([0, 0, 0, period, 0, start], np.int64), np.zeros(1))


@jit
def _nv(aw, v):
    """Velocity components per body in aw's layout (d, or d plus the rotation's)."""
    return (aw.v0.shape[0] - v.shape[1] * v.shape[1]) // v.shape[0]


def fits(aw: AndersonWork | None, capacity: int, nc: int, nb: int, d: int) -> bool:
    """Whether aw is the work space anderson_work(capacity, nc, nb, d) would make (its layout depends on all)."""
    return (aw is not None and aw.x.shape[0] == capacity * nc
            and aw.v_prev.shape[0] == _body_size(nc, nb, d)[1])


@jit
def _bodies_to(v, w, raw, nv, out):
    """out <- the bodies' state: per body its velocity (d) and, when nv > d, its rotation (2D: w[:, 2]; 3D:
    w[:, :3]), then the cell's hdot_raw (d x d)."""
    nb, d = v.shape
    for b in range(nb):
        for r in range(d):
            out[b * nv + r] = v[b, r]
        if nv > d:
            if d == 2:
                out[b * nv + 2] = w[b, 2]
            else:
                for r in range(3):
                    out[b * nv + d + r] = w[b, r]
    o = nb * nv
    for a in range(d):
        for e in range(d):
            out[o + a * d + e] = raw[a, e]


@jit
def _bodies_from(src, nv, v, w, raw):
    """The inverse of _bodies_to: v, w (the components _bodies_to takes) and raw <- src."""
    nb, d = v.shape
    for b in range(nb):
        for r in range(d):
            v[b, r] = src[b * nv + r]
        if nv > d:
            if d == 2:
                w[b, 2] = src[b * nv + 2]
            else:
                for r in range(3):
                    w[b, r] = src[b * nv + d + r]
    o = nb * nv
    for a in range(d):
        for e in range(d):
            raw[a, e] = src[o + a * d + e]


@jit
def begin(n, nc, P, v, w, cell, aw):
    """Start the acceleration (after aw.state[5] plain sweeps of the solve): no history; x, p0 <- P, v0 <- the
    bodies (consistent with P: plain sweeps so far)."""
    aw.state[0] = 0
    aw.state[1] = 0
    aw.state[2] = 0
    for k in range(n):
        for r in range(nc):
            aw.x[k * nc + r] = P[k, r]
            aw.p0[k * nc + r] = P[k, r]
    _bodies_to(v, w, cell.hdot_raw, _nv(aw, v), aw.v0)


@jit
def finish(dim, n, nc, C, v, w, inv_m, inv_I, cell, aw):
    """End a solve that extrapolated: the bodies <- their state at the start of the acceleration plus the total
    impulse change P - p0 since, applied contact by contact (apply_impulse, absorb), as Gauss-Seidel's own
    sweeps would have left them. Mutates v, w, cell.hdot(_raw)."""
    if aw.state[4] == 0:
        return
    d = len(dim)
    _bodies_from(aw.v0, _nv(aw, v), v, w, cell.hdot_raw)
    cellbody.clip_stress_controlled(cell)
    dP = np.zeros(d)
    pw = np.zeros(3)
    cell_on = cell.comps.shape[0] > 0
    for k in range(n):
        moved = False
        for r in range(nc):
            dP[r] = C.P[k, r] - aw.p0[k * nc + r]
            moved = moved or dP[r] != 0.0
        if moved:
            apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
            if cell_on:
                cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])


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


#: layout of the first pass's sums (_history_pass): the new Gram row (DEPTH), dF' f (DEPTH), ||f||^2, dF_new'
#: dF_new, f' dF_new
NSUM = 2 * DEPTH + 3


@jit
def _history_pass(k0, k1, nc, P, aw, sums):
    """The first pass over contacts k0 <= k < k1 after a block of sweeps (C.P = G(x)): f = G(x) - x, the new
    columns dF, dG (overwriting the oldest when the history is full), x <- G(x); sums (NSUM,) <- this range's
    part of the new column's dot products with the others and with f (the layout of NSUM). Mutates aw's
    history rows, f_prev, g_prev, x."""
    m = aw.d_f.shape[0]
    filled = aw.state[0]
    c = aw.state[1]
    dF = aw.d_f
    dG = aw.d_g
    x = aw.x
    fp = aw.f_prev
    gp = aw.g_prev
    gr = np.zeros(m)   # the new Gram row
    rh = np.zeros(m)   # dF' f
    f2 = 0.0
    cc = 0.0
    cf = 0.0
    for k in range(k0, k1):
        for r in range(nc):
            q = k * nc + r
            g = P[k, r]
            f = g - x[q]
            f2 += f * f
            df = f - fp[q]
            for j in range(filled):   # column c is read before it is overwritten: its entry is replaced below
                col = dF[j, q]
                gr[j] += df * col
                rh[j] += f * col
            cc += df * df
            cf += f * df
            dF[c, q] = df
            dG[c, q] = g - gp[q]
            fp[q] = f
            gp[q] = g
            x[q] = g
    for j in range(m):
        sums[j] = gr[j]
        sums[m + j] = rh[j]
    sums[2 * m] = f2
    sums[2 * m + 1] = cc
    sums[2 * m + 2] = cf


@jit
def _close_history(v, w, raw, aw, sums):
    """After the first pass (sums: its totals): the bodies' new column (dV <- state - v_prev, v_prev <- state),
    the restart test, the Gram matrix's new row and gamma (in aw.rhs). Returns the number of columns to combine,
    0 for no extrapolation (the first block, a restart, or a failed factorisation). Mutates aw."""
    m = aw.d_f.shape[0]
    filled = aw.state[0]
    c = aw.state[1]
    have_prev = aw.state[2] == 1
    row = aw.d_v[c]
    vp = aw.v_prev
    _bodies_to(v, w, raw, _nv(aw, v), row)   # the state written into dV's row first
    for q in range(vp.shape[0]):
        b = row[q]
        row[q] = b - vp[q]
        vp[q] = b
    fn = math.sqrt(sums[2 * m])
    restart = have_prev and fn > aw.fnorm[0]
    aw.fnorm[0] = fn
    if not have_prev or restart:
        # no difference to form (the first block), or the model failed: drop the history; this block (x = P,
        # set by the first pass) starts a new one
        aw.state[0] = 0
        aw.state[1] = 0
        aw.state[2] = 1
        return 0
    if filled < m:
        filled += 1
    sums[c] = sums[2 * m + 1]
    sums[m + c] = sums[2 * m + 2]
    for j in range(filled):
        aw.gram[c, j] = sums[j]
        aw.gram[j, c] = sums[j]
        aw.rhs[j] = sums[m + j]
    aw.state[0] = filled
    aw.state[1] = (c + 1) % m
    if not _solve_gram(aw, filled):
        return 0
    aw.state[4] += 1
    return filled


@jit
def _extrapolate_bodies(b0, b1, filled, v, w, aw):
    """Bodies b0 <= b < b1: state <- state(G(x)) - dV gamma (gamma in aw.rhs). Mutates v, w."""
    d = v.shape[1]
    nv = _nv(aw, v)
    dV = aw.d_v
    gamma = aw.rhs
    for b in range(b0, b1):
        o = b * nv
        for r in range(nv):
            s = 0.0
            for j in range(filled):
                s += gamma[j] * dV[j, o + r]
            if r < d:
                v[b, r] -= s
            elif d == 2:
                w[b, 2] -= s
            else:
                w[b, r - d] -= s


@jit
def _extrapolate_cell(filled, o, cell, aw):
    """The cell's rate: hdot_raw <- hdot_raw(G(x)) - dV gamma (its entries from o on in aw's body layout),
    clipped to its bound after. Mutates cell.hdot(_raw)."""
    d = cell.hdot.shape[0]
    dV = aw.d_v
    gamma = aw.rhs
    raw = cell.hdot_raw
    for a in range(d):
        for e in range(d):
            s = 0.0
            for j in range(filled):
                s += gamma[j] * dV[j, o + a * d + e]
            raw[a, e] -= s
    cellbody.clip_stress_controlled(cell)


@jit
def _project_pass(dim, q0, q1, perm, nc, filled, C, v, w, inv_m, inv_I, cell, mu, aw):
    """Contacts k = perm[q] (q when perm is empty) for q0 <= q < q1: x <- G(x) - dG gamma (x holds G(x)),
    projected on P_n >= 0, |P_t| <= mu P_n (the set the Gauss-Seidel update keeps); P <- x; what the projection
    changed is applied to the bodies and the cell, contact by contact (apply_impulse, absorb). One call per
    range (a call per contact cost 6x the pass). Mutates C.P, aw.x, v, w, cell."""
    x = aw.x
    dG = aw.d_g
    gamma = aw.rhs
    P = C.P
    d = len(dim)
    cell_on = cell.comps.shape[0] > 0
    use_perm = perm.shape[0] > 0
    dP = np.zeros(d)
    pw = np.zeros(3)
    for q in range(q0, q1):
        k = perm[q] if use_perm else q
        o = k * nc
        for r in range(nc):
            s = x[o + r]
            for j in range(filled):
                s -= gamma[j] * dG[j, o + r]
            x[o + r] = s
            dP[r] = s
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
            dP[r] = x[o + r] - dP[r]
            moved = moved or dP[r] != 0.0
            P[k, r] = x[o + r]
        if moved:
            apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
            if cell_on:
                cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])


@jit
def extrapolate(dim, n, nc, C, v, w, inv_m, inv_I, cell, mu, aw):
    """After a block of sweeps (C.P = G(x)): update the history and, unless the block's change grew (restart),
    replace P by the projected extrapolation and the bodies by theirs (module docstring). Two passes over the
    contacts (_history_pass, _project_pass; at 10^5 contacts the history no longer fits in cache: an
    extrapolation is bound by memory traffic), two over the bodies. Mutates C.P, v, w, cell.hdot(_raw) and aw.
    Returns 1 if it extrapolated, 0 if not. The serial form; extrapolate_blocks is the strip-parallel one."""
    sums = np.zeros(NSUM)
    _history_pass(0, n, nc, C.P, aw, sums)
    filled = _close_history(v, w, cell.hdot_raw, aw, sums)
    if filled == 0:
        return 0
    _extrapolate_bodies(0, v.shape[0], filled, v, w, aw)
    cell_on = cell.comps.shape[0] > 0
    if cell_on:
        _extrapolate_cell(filled, v.shape[0] * _nv(aw, v), cell, aw)
    _project_pass(dim, 0, n, np.zeros(0, np.int64), nc, filled, C, v, w, inv_m, inv_I, cell, mu, aw)
    return 1


#: the first pass and the bodies' extrapolation of extrapolate_blocks run in this many chunks per strip: fixed
#: chunk bounds, so that its sums, and the iterates, are the same for every run at a given thread count
CHUNKS_PER_STRIP = 4


@pjit
def extrapolate_blocks(dim, n, nc, C, v, w, inv_m, inv_I, cell, mu, aw, perm, bstart, nblocks):
    """extrapolate on nblocks threads, for the strip-parallel solve (sweep.sweep_blocks; perm, bstart: its strip
    blocks). The first pass and the bodies' extrapolation in fixed chunks of the contacts and the bodies
    (prange), their sums added in chunk order; the projection pass block by block as a sweep (the contacts of a
    strip move only its grains; the interface contacts serially after), each strip with its own copy of the
    cell (cellbody.strip_copies, summed after the strips). Not the serial iterates (another summation order
    of the dot products, and the cell's Jacobi across strips), the same method. Mutates as extrapolate; returns
    as extrapolate."""
    nchunk = CHUNKS_PER_STRIP * nblocks
    part = np.zeros((nchunk, NSUM))
    for b in numba.prange(nchunk):
        _history_pass(n * b // nchunk, n * (b + 1) // nchunk, nc, C.P, aw, part[b])
    sums = np.zeros(NSUM)
    for b in range(nchunk):   # fixed order: deterministic
        for q in range(NSUM):
            sums[q] += part[b, q]
    filled = _close_history(v, w, cell.hdot_raw, aw, sums)
    if filled == 0:
        return 0
    nb = v.shape[0]
    for b in numba.prange(nchunk):
        _extrapolate_bodies(nb * b // nchunk, nb * (b + 1) // nchunk, filled, v, w, aw)
    cell_on = cell.comps.shape[0] > 0
    if cell_on:
        _extrapolate_cell(filled, nb * _nv(aw, v), cell, aw)
    raw0, hd_b, raw_b = cellbody.strip_copies(cell, nblocks)
    for b in numba.prange(nblocks):
        if cell_on:
            _project_pass(dim, bstart[b], bstart[b + 1], perm, nc, filled, C, v, w, inv_m, inv_I,
                          cellbody.strip_copy(cell, hd_b, raw_b, b), mu, aw)
        else:
            _project_pass(dim, bstart[b], bstart[b + 1], perm, nc, filled, C, v, w, inv_m, inv_I, cell, mu, aw)
    if cell_on:
        cellbody.merge_strip_copies(cell, raw0, raw_b, nblocks)
    _project_pass(dim, bstart[nblocks], bstart[nblocks + 1], perm, nc, filled, C, v, w, inv_m, inv_I, cell, mu,
                  aw)
    return 1
