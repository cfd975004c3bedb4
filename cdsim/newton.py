"""Semismooth Newton on the Alart-Curnier formulation of the step's contact problem (Alart & Curnier, CMAME 92
(1991) 353; the method of Siconos' NSN and of LMGC90's Newton variants), with sparse direct linear solves
(scipy.sparse.linalg.splu) and an Armijo line search: the third contact solver, solver.method = "newton".

Unknowns r (n, d) (the contact impulses, frame blocks [n, t1[, t2]]); u = W r + q the law velocities of
contact.py (targets folded in); per contact the scalings rho_n = wn, rho_t = wt (the effective masses of the
local solution), xi_n = r_n - rho_n u_n, xi_t = r_t - rho_t u_t, and

    Phi_n = r_n - max(0, xi_n),    Phi_t = r_t - Proj_{|x| <= mu max(0, xi_n)}(xi_t).

Phi = 0 is the Signorini-Coulomb law, and |Phi| is exactly the scaled natural-map residual of the log
(contact.law_residual_sq): the methods stop on the same measure. The generalized Jacobian is
dPhi = (I - P) dr + P rho W dr with P the block derivative of the projections (normal: 1 if xi_n > 0; stick:
I; slip: (R/|xi_t|)(I - e e') and mu e on the xi_n column, e = xi_t/|xi_t|). u is affine in r, so the line
search needs one product W d per Newton step.

W = H M^-1 H^T (cdsim/export_fc.contact_operator, the grains) plus, when cell components are
stress-controlled, the cell body's rank-ns term G_u G_p' / m_h (du_(k,r)/dhdot_ab = F_kra ds_kb, dhdot_ab /
dr_(k,r) = F_kra J_kab / m_h: cdsim/core/cellbody.py), kept as ns extra unknowns z = G_p' dr / m_h of the
linear system (no dense fill-in). The cell's rate bound (a safety clip) is ignored inside the iteration and
applied when the result goes on the bodies. mu = 0 solves the normal rows only.

Per step it builds W (O(contacts) numpy/scipy, no Python loop over contacts) and factorises one sparse matrix
per Newton iteration: its cost per iteration is that of hundreds of sweeps, so it pays only when Gauss-Seidel
needs many thousands (docs/solver.md).
"""

from __future__ import annotations

import numpy as np

ARMIJO = 1e-4
MIN_STEP = 2.0 ** -30
#: Tikhonov term delta P added to the Newton matrix: a dense packing has more closed contacts than degrees of
#: freedom (self-stress states: W restricted to the active contacts is singular), and without it the direction
#: is undetermined along them (measured: steps of 1e12 x the solution)
REGULARIZATION = 1e-10
#: consecutive line searches at MIN_STEP after which the iteration gives up (unconverged)
STALLS = 5


class _Problem:
    """The fields of a step that export_fc.contact_operator reads."""

    def __init__(self, n, C, inv_m, inv_I):
        self.n, self.C, self.inv_m, self.inv_I = n, C, inv_m, inv_I


def _cell_columns(n, C, cell, d):
    """(G_u, G_p) (n d, ns) of the stress-controlled cell components (module doc)."""
    comps = cell.comps
    F = C.frame[:n]
    Gu = np.empty((n * d, comps.shape[0]))
    Gp = np.empty((n * d, comps.shape[0]))
    for c, (a, b) in enumerate(comps):
        Gu[:, c] = (F[:, :, a] * C.ds[:n, b][:, None]).ravel()
        Gp[:, c] = (F[:, :, a] * C.J[:n, a, b][:, None]).ravel()
    return Gu, Gp


def _phi(r, u, rho, mu, d):
    """Phi (n, d), and the pieces of its Jacobian: the normal indicator, the tangential block data."""
    xi = r - rho * u
    xn = xi[:, 0]
    pos = xn > 0.0
    R = mu * np.where(pos, xn, 0.0)
    proj = np.zeros_like(r)
    proj[:, 0] = np.where(pos, xn, 0.0)
    xt = xi[:, 1:]
    at = np.sqrt((xt * xt).sum(axis=1))
    stick = at <= R
    scale = np.where(stick, 1.0, np.divide(R, at, out=np.zeros_like(at), where=at > 0))
    proj[:, 1:] = xt * scale[:, None]
    return r - proj, pos, stick, scale, xt, at


def _projection_jacobian(pos, stick, scale, xt, at, mu, d, n):
    """P as a sparse block-diagonal (n d, n d) matrix (module doc)."""
    blocks = np.zeros((n, d, d))
    blocks[:, 0, 0] = pos
    if d > 1 and mu != 0.0:
        e = np.divide(xt, at[:, None], out=np.zeros_like(xt), where=at[:, None] > 0)
        eye = np.eye(d - 1)
        slip_tt = scale[:, None, None] * (eye[None] - e[:, :, None] * e[:, None, :])
        blocks[:, 1:, 1:] = np.where(stick[:, None, None], eye[None], slip_tt)
        blocks[:, 1:, 0] = np.where((~stick & pos)[:, None], mu * e, 0.0)
    return _block_diag(blocks)


def _block_diag(blocks):
    """The (n d, n d) CSR block-diagonal matrix of blocks (n, d, d), built from triplets in one call."""
    import scipy.sparse as sps

    n, d, _ = blocks.shape
    rows = (np.arange(n)[:, None, None] * d + np.arange(d)[None, :, None]).repeat(d, 2)
    cols = (np.arange(n)[:, None, None] * d + np.arange(d)[None, None, :]).repeat(d, 1)
    return sps.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(n * d, n * d))


def solve(n, C, v, w, inv_m, inv_I, cell, mu, tol, min_it, max_it):
    """Newton to a scaled natural-map residual < tol: mutates C.P, v, w and the cell like the other solves (the
    warm start C.P is already on the bodies). Returns (iterations, converged, residual)."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    from cdsim.core.apgd import law_velocities, put_on_bodies
    from cdsim.core.contact import DIM
    from cdsim.export_fc import contact_operator

    d = v.shape[1]
    if n == 0:
        return 0, True, 0.0
    dim = DIM[d]
    H, minv = contact_operator(_Problem(n, C, inv_m, inv_I))
    u0 = np.empty((n, d))
    law_velocities(dim, n, C, v, w, cell.hdot, u0)
    rows = slice(None) if mu != 0.0 else slice(0, None, d)     # mu = 0: the normal rows only
    dd = d if mu != 0.0 else 1
    Hs = H[rows]
    Wg = (Hs @ sps.diags(minv) @ Hs.T).tocsr()
    cell_on = cell.comps.shape[0] > 0
    if cell_on:
        Gu, Gp = _cell_columns(n, C, cell, d)
        Gu, Gp = Gu[rows], Gp[rows]
        inv_mh = float(cell.inv_mh)

    def apply_w(x):
        y = Wg @ x
        if cell_on:
            y += Gu @ (Gp.T @ x) * inv_mh
        return y

    r0 = C.P[:n, :dd].ravel().copy() if mu != 0.0 else C.P[:n, 0].copy()
    rho = np.stack([C.wn[:n]] + [C.wt[:n]] * (dd - 1), 1).ravel()
    r = r0.copy()
    u = u0[:, :dd].ravel().copy()

    def measure(phi, rr):
        p = rr.reshape(n, dd)[:, 0]
        npos = int((p > 0).sum())
        sq = float((phi * phi).sum())
        if npos == 0:
            return 0.0 if sq == 0.0 else np.inf
        return float(np.sqrt(sq / npos) / (p[p > 0].sum() / npos))

    phi, *jac = _phi(r.reshape(n, dd), u.reshape(n, dd), rho.reshape(n, dd), mu, dd)
    res = measure(phi, r)
    it = 0
    converged = min_it <= 0 and res < tol
    m = n * dd
    stalls = 0
    while it < max_it and not converged:
        P = _projection_jacobian(*jac, mu, dd, n)
        A = (sps.identity(m, format="csr") - P) + (P @ sps.diags(rho)) @ Wg + REGULARIZATION * P
        rhs = -phi.ravel()
        if cell_on:
            ns = Gu.shape[1]
            PrG = P @ (rho[:, None] * Gu)
            K = sps.bmat([[A, sps.csr_matrix(PrG)], [sps.csr_matrix(Gp.T * inv_mh), -sps.identity(ns)]],
                         format="csc")
            sol = spla.splu(K).solve(np.concatenate([rhs, np.zeros(ns)]))
            step = sol[:m]
        else:
            step = spla.splu(A.tocsc()).solve(rhs)
        Wstep = apply_w(step)
        theta = 0.5 * float((phi * phi).sum())
        alpha = 1.0
        while True:
            rt = r + alpha * step
            ut = u + alpha * Wstep
            phit, *jact = _phi(rt.reshape(n, dd), ut.reshape(n, dd), rho.reshape(n, dd), mu, dd)
            if 0.5 * float((phit * phit).sum()) <= (1.0 - 2.0 * ARMIJO * alpha) * theta or alpha < MIN_STEP:
                break
            alpha *= 0.5
        r, u, phi, jac = rt, ut, phit, jact
        it += 1
        res = measure(phi, r)
        if it >= min_it and res < tol:
            converged = True
        stalls = stalls + 1 if alpha < MIN_STEP else 0
        if stalls >= STALLS:
            break
    R = np.zeros((n, d))
    if mu != 0.0:
        R[:] = r.reshape(n, d)
    else:
        R[:, 0] = r
    put_on_bodies(dim, n, C, R, v, w, inv_m, inv_I, cell)
    return it, converged, res
