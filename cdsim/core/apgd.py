"""Accelerated projected gradient with adaptive restart (APGD; Nesterov 1983, as used for frictional contact by
Mazhar, Heyn, Negrut & Tasora, ACM TOG 34 (2015) 32): a second contact solver beside the nonlinear
Gauss-Seidel sweep of sweep.py, for any d, matrix-free on the same Contacts arrays.

The step's contact problem is u = W r + q with W = H M^-1 H^T (grains and, when a component is
stress-controlled, the cell body) and the law velocity u_c = (u_n - c_n, u_t + c_t) of contact.py (targets
folded in). With the De Saxce modified velocity g_c = u_c + mu |u_t,c| e_n, the Signorini-Coulomb law is the
fixed point r = Proj_K(r - t g(r)) for any t > 0 (K: the Coulomb cones; mu = 0: r_n >= 0, r_t = 0). APGD
iterates that map with Nesterov's extrapolation, in the metric of the per-contact scaling D = diag(wn_c)
(wn_c = 1 / W_nn,c: a scalar per contact keeps the projection on each cone Euclidean):

    gamma' = Proj_K(y - t D g(y)),  t = 1/L,  L increased (x2) until the quadratic upper bound holds
    (backtracking on f(x) = 1/2 x'Wx + (q + s(y))'x, s the De Saxce term frozen at y: for this quadratic it
    reads (gamma' - y)'W(gamma' - y) <= L |gamma' - y|^2_(D^-1)), then decreased (x0.9);
    theta' from theta'^2 = (1 - theta') theta^2, beta = theta (1 - theta) / (theta^2 + theta'),
    y' = gamma' + beta (gamma' - gamma); restart (y' = gamma', theta' = 1) when g(y)'(gamma' - gamma) > 0.

mu = 0: the problem is the convex QP min 1/2 r'Wr + q'r, r_n >= 0, and APGD converges to its solution at the
accelerated rate. mu > 0: the map with s(y) updated at every iteration is the standard fixed-point treatment of
the non-associated law (no convergence proof, as for Gauss-Seidel; measured in docs/solver.md).

W is applied without being formed: scatter the impulses on scratch body velocities (apply_impulse and the
cell's absorb on a scratch cell without rate bound), gather the contact velocities (relative_velocity). u is
affine in r, so u at the extrapolated point is the same combination of the u of the iterates: one
application of W per iteration (plus one per backtracking step). The cell's rate bound (a safety clip) is
ignored inside the iteration and applied when the result is put on the bodies.

Stops when the scaled natural-map residual of the iterate (rms over the contacts / mean normal impulse, the
log's residual column: contact.law_residual_sq) is below tol, or (solver.criterion = "flow") when the same
residual in velocity units (the flow rule's measure, contact.velocity_residual_rms) is below the step's flow
bound, checked at every iteration (it costs a pass over the contacts without body access, ~1/10 of an
application of W).
"""

import math

import numpy as np

from cdsim.core import cellbody, jit
from cdsim.core.contact import apply_impulse, cone_projection, law_change, law_residual_sq, relative_velocity

#: rows of the work array (6, cap, d)
_GAM, _GNEW, _Y, _UG, _UY, _UN = range(6)


@jit
def law_velocities(dim, n, C, v, w, hdot, out):
    """out (n, d) <- the law velocity of every contact: (u_n - c_n, u_t + c_t) at the bodies' velocities."""
    d = len(dim)
    u = np.empty(d)
    U = np.empty(d)
    for k in range(n):
        relative_velocity(dim, C, k, v, w, hdot, u, U)
        out[k, 0] = u[0] - C.target[k, 0]
        for r in range(1, d):
            out[k, r] = u[r] + C.target[k, r]


@jit
def apply_w(dim, n, C, x, out, dv, dw, inv_m, inv_I, scratch):
    """out (n, d) <- W x (no targets, no free velocity) through scratch bodies dv (N, d), dw (N, 3) and the
    scratch cell (its hdot, hdot_raw zeroed here; bound inf). Mutates out, dv, dw, scratch.hdot(_raw)."""
    d = len(dim)
    dv[:] = 0.0
    dw[:] = 0.0
    scratch.hdot[:] = 0.0
    scratch.hdot_raw[:] = 0.0
    cell_on = scratch.comps.shape[0] > 0
    pw = np.zeros(3)
    dP = np.empty(d)
    for k in range(n):
        for r in range(d):
            dP[r] = x[k, r]
        apply_impulse(dim, C, k, dP, dv, dw, inv_m, inv_I, pw)
        if cell_on:
            cellbody.absorb(scratch, C.J, k, pw[0], pw[1], pw[2])
    u = np.empty(d)
    U = np.empty(d)
    for k in range(n):
        relative_velocity(dim, C, k, dv, dw, scratch.hdot, u, U)
        for r in range(d):
            out[k, r] = u[r]


@jit
def _grad_step(dim, n, C, y, uy, sd, t, mu, gnew):
    """gnew <- Proj_K(y - t wn (u_y + sd e_n)), sd (n,) the frozen De Saxce term. Returns nothing."""
    d = len(dim)
    for k in range(n):
        s = t * C.wn[k]
        yn = y[k, 0] - s * (uy[k, 0] + sd[k])
        y1 = y[k, 1] - s * uy[k, 1]
        y2 = (y[k, 2] - s * uy[k, 2]) if d == 3 else 0.0
        pn, p1, p2 = cone_projection(d, yn, y1, y2, mu)
        gnew[k, 0] = pn
        gnew[k, 1] = p1
        if d == 3:
            gnew[k, 2] = p2


@jit
def _residual(dim, n, C, x, ux, mu, velocity):
    """The stopping measure of the iterate x with law velocities ux: the rms scaled natural-map residual / mean
    normal impulse (the log's residual, contact.scaled_residual), or with velocity the flow rule's measure, the
    rms natural-map residual in velocity units (contact.velocity_residual_rms: each component of the law change
    over its effective mass), both over the contacts that carry a normal impulse."""
    d = len(dim)
    res_sq = 0.0
    sum_pn = 0.0
    n_pos = 0
    for k in range(n):
        if velocity:
            dn, d1, d2 = law_change(x[k, 0], x[k, 1], x[k, 2] if d == 3 else 0.0, ux[k, 0], ux[k, 1],
                                    ux[k, 2] if d == 3 else 0.0, C.wn[k], C.wt[k], mu, d)
            e = dn / C.wn[k]
            res_sq += e * e + (d1 * d1 + d2 * d2) / (C.wt[k] * C.wt[k])
        else:
            res_sq += law_residual_sq(x[k, 0], x[k, 1], x[k, 2] if d == 3 else 0.0, ux[k, 0], ux[k, 1],
                                      ux[k, 2] if d == 3 else 0.0, C.wn[k], C.wt[k], mu, d)
        if x[k, 0] > 0.0:
            sum_pn += x[k, 0]
            n_pos += 1
    if n_pos == 0:
        return (math.sqrt(res_sq / n) if velocity and n > 0 else (0.0 if res_sq == 0.0 else np.inf))
    if velocity:
        return math.sqrt(res_sq / n_pos)
    return math.sqrt(res_sq / n_pos) / (sum_pn / n_pos)


@jit
def _de_saxce(dim, n, u, mu, sd):
    """sd (n,) <- mu |u_t| of every contact."""
    d = len(dim)
    for k in range(n):
        sd[k] = mu * math.sqrt(u[k, 1] ** 2 + (u[k, 2] ** 2 if d == 3 else 0.0)) if mu != 0.0 else 0.0


@jit
def solve(dim, n, C, v, w, inv_m, inv_I, cell, scratch, mu, tol, min_it, max_it, work, dv, dw, lip, sd, s_every,
          velocity):
    """APGD to residual < tol (module docstring): mutates C.P, v, w, cell.hdot(_raw), work, dv, dw, scratch,
    lip[0] (the Lipschitz estimate: its start on entry, 0 meaning 1; its last value on exit), sd. C.P: the warm
    start on entry (already applied to v, w, cell), the solution on exit. work (6, >= n, d), dv (N, d),
    dw (N, 3), sd (>= n,): work space; scratch: a CellBody like cell with zeroed rates and an infinite bound;
    s_every: iterations between updates of the De Saxce term; velocity: stop on the flow rule's measure (tol a
    speed [m/s], _residual) instead of the scaled residual. Returns (iterations, converged, the measure)."""
    d = len(dim)
    if n == 0:
        return 0, True, 0.0
    gam = work[_GAM]
    gnew = work[_GNEW]
    y = work[_Y]
    ug = work[_UG]
    uy = work[_UY]
    un = work[_UN]
    for k in range(n):
        for r in range(d):
            gam[k, r] = C.P[k, r]
            y[k, r] = C.P[k, r]
    # u at the warm start, from the bodies; later u's follow by linearity (one application of W per iteration)
    law_velocities(dim, n, C, v, w, cell.hdot, ug)
    for k in range(n):
        for r in range(d):
            uy[k, r] = ug[k, r]
    L = lip[0] if lip[0] > 0.0 else 1.0
    theta = 1.0
    it = 0
    _de_saxce(dim, n, ug, mu, sd)
    res = _residual(dim, n, C, gam, ug, mu, velocity)
    converged = min_it <= 0 and res < tol
    while it < max_it and not converged:
        if mu != 0.0 and it > 0 and it % s_every == 0:
            # outer fixed point on the De Saxce term: frozen for s_every iterations (the problem in between is
            # convex: a QP over the cones), then updated at the current iterate, with a momentum restart
            _de_saxce(dim, n, ug, mu, sd)
            theta = 1.0
            for k in range(n):
                for r in range(d):
                    y[k, r] = gam[k, r]
                    uy[k, r] = ug[k, r]
        while True:
            t = 1.0 / L
            _grad_step(dim, n, C, y, uy, sd, t, mu, gnew)
            # the quadratic upper bound f(x) <= f(y) + g(y)'(x - y) + L/2 |x - y|^2_(D^-1) on f(x) = 1/2 x'Wx +
            # (q + s(y))'x is, f being quadratic, exactly (x - y)'W(x - y) <= L |x - y|^2_(D^-1): tested in this
            # form, free of the cancellation that f(x) - f(y) suffers near convergence
            for k in range(n):
                for r in range(d):
                    un[k, r] = gnew[k, r] - y[k, r]
            quad = 0.0
            dist = 0.0
            apply_w(dim, n, C, un, un, dv, dw, inv_m, inv_I, scratch)
            for k in range(n):
                for r in range(d):
                    dx = gnew[k, r] - y[k, r]
                    quad += dx * un[k, r]
                    dist += dx * dx / C.wn[k]
                    un[k, r] += uy[k, r]     # u(gnew) = u(y) + W (gnew - y)
            if quad <= L * dist or L > 1e12:
                break
            L *= 2.0
        it += 1
        theta_new = 0.5 * (-theta * theta + theta * math.sqrt(theta * theta + 4.0))
        beta = theta * (1.0 - theta) / (theta * theta + theta_new)
        # restart when the step goes against the gradient at y
        dot = 0.0
        for k in range(n):
            dot += sd[k] * (gnew[k, 0] - gam[k, 0])
            for r in range(d):
                dot += uy[k, r] * (gnew[k, r] - gam[k, r])
        if dot > 0.0:
            beta = 0.0
            theta_new = 1.0
        for k in range(n):
            for r in range(d):
                yk = gnew[k, r] + beta * (gnew[k, r] - gam[k, r])
                uy[k, r] = un[k, r] + beta * (un[k, r] - ug[k, r])
                y[k, r] = yk
                gam[k, r] = gnew[k, r]
                ug[k, r] = un[k, r]
        theta = theta_new
        L *= 0.9
        res = _residual(dim, n, C, gam, ug, mu, velocity)
        if it >= min_it and res < tol:
            converged = True
    lip[0] = L
    put_on_bodies(dim, n, C, gam, v, w, inv_m, inv_I, cell)
    return it, converged, res


@jit
def put_on_bodies(dim, n, C, R, v, w, inv_m, inv_I, cell):
    """C.P <- R (n, d), its change applied to the grains and to the cell (absorb: with the rate bound). Mutates
    C.P, v, w, cell.hdot(_raw)."""
    d = len(dim)
    pw = np.zeros(3)
    dP = np.empty(d)
    cell_on = cell.comps.shape[0] > 0
    for k in range(n):
        for r in range(d):
            dP[r] = R[k, r] - C.P[k, r]
            C.P[k, r] = R[k, r]
        apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
        if cell_on:
            cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])
