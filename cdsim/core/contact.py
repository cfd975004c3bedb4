"""Contacts between disks (d = 2) or spheres (d = 3), any dimension: frame, relative velocity, the exact local
Signorini-Coulomb solution, narrow phase, warm start, diagnostics, and the reference Gauss-Seidel sweep.

Notation (see also broadphase.py):
  C        a ``Contacts`` NamedTuple (cdsim/state.py), one row per active contact k:
           i, j (cap,) int32; pair (cap,) int64 the Verlet-pair row; frame (cap, d, d) the orthonormal contact
           frame, rows n (from i towards j), t1, t2 (3D, t2 = n x t1); ds (cap, d) the reduced branch vector
           s_j + shift - s_i; branch (cap, d) l = h ds; gap, ri, rj (cap,); wn, wt (cap,) the inverse local
           Delassus entries 1/W_nn, 1/W_tt; target (cap, d) the formal-velocity targets [c_n, c_t1, c_t2];
           P (cap, d) the impulse of i on j over the step in the frame [P_n, P_t1, P_t2] (force = P / dt);
           J (cap | 1, d, d) the cell Jacobian rows (cellbody.py), allocated when a component is stress-controlled
  v        (N, d) fluctuating velocities h sdot; w (N, 3) angular velocities (2D: only w[:, 2], about z)
  u        relative velocity of j's contact point w.r.t. i's, in the frame (seed eq. 12, periodic form of
           physics-notes):  U = (v_j - v_i) + hdot ds,   u = U - (r_i w_i + r_j w_j) x n
           (c_i = +r_i n, c_j = -r_j n). With Omega = r_i w_i + r_j w_j and t2 = n x t1:
           u_n = U.n,  u_t1 = U.t1 - Omega.t2,  u_t2 = U.t2 + Omega.t1;  2D: u_t = U.t - Omega_z (t = z x n).
  W        local Delassus block. For disks and spheres the contact vectors lie along n, so W_nt = 0 and
           W = diag(W_nn, W_tt, W_tt) with W_nn = 1/m_i + 1/m_j, W_tt = W_nn + r_i^2/I_i + r_j^2/I_j
           (isotropic in the tangent plane: I = m r^2 / 2 for disks, 2/5 m r^2 for spheres), plus the cell's
           compliance when the cell is a body of the sweep (cellbody.py).

Contact law per contact (seed §2.1 with the predicted-gap unilateral condition of physics-notes):
  normal:      0 <= P_n  _|_  (u_n - c_n) >= 0
  tangential:  |P_t| <= mu P_n;  |P_t| < mu P_n => u_t + c_t = 0;  else P_t = -mu P_n (u_t + c_t)/|u_t + c_t|
  with, from the gap g and the left (start-of-step) velocity u^- of the contact:
   - impacting contact (g + dt u_n^- < 0, i.e. the left velocity closes the gap within the step):
         c_n = max(-e_n u_n^-, -g_e/dt),  c_t = e_t u_t^-   (Signorini/Coulomb on the formal velocities,
         eqs. 4-5: (u^+ + e u^-)/(1+e) = 0 at a colliding contact gives u^+ = -e u^-)
   - otherwise (a potential contact that may close): c_n = -g_e/dt, c_t = 0
  where g_e = g for g >= 0 (the predicted-gap condition: the end-of-step gap g + dt u_n stays >= 0),
  g_e = 0 for -delta <= g < 0 (an overlap within the allowance delta does not grow) and g_e = g + delta
  for g < -delta (a deeper overlap is brought back to -delta within the step). Overlaps come from the
  finite solver tolerance; without the pull-back they could accumulate step after step, with a pull-back to
  zero (delta = 0) the correction velocities keep a packing at rest jittering forever.

Exact local solution (seed §2.3, eqs. 25-26 with W_nt = 0 — the printed eq. 26 swaps a_n and a_t): with the
current velocities, P_n <- max(0, P_n - (u_n - c_n)/W_nn), then the sticking tangential impulse
P_t - (u_t + c_t)/W_tt projected on the Coulomb disk |P_t| <= mu P_n (a clip in 2D). Because W_tt is
isotropic this projection IS the exact minimiser: no iteration inside the local problem.

Rotations (seed eqs. 59, 62): the inertia matrix of a disk or a sphere is isotropic, I = k m r^2 1 (k = 1/2, 2/5),
so omega x I omega = 0: the gyroscopic term of eq. 62 vanishes, and omega changes only through the contact
torques, dw = -(r/I) n x dP (apply_impulse). (The printed eq. 62 also lacks the factor dt on that term.)

Tangent basis in 3D: a persisting contact keeps its t1 from step to step, transported onto the new tangent
plane (t1 <- t1 - (t1.n) n, normalised); so the warm-start components (P_t1, P_t2) keep their meaning as the
normal turns. A new contact takes t1 along the coordinate axis least aligned with n (deterministic).
"""

import math

import numpy as np

from cdsim.core import cellbody, jit
from cdsim.core.bodies import axis_inv_mass, friction_of

#: the dimension tag every kernel of this module takes first: a tuple of length d, whose length numba knows
#: at compile time (the loops over d unroll)
DIM = {2: (0, 0), 3: (0, 0, 0)}

#: below this norm the transported tangent is rebuilt from the coordinate axes (the normal turned by > 60 deg)
_TANGENT_MIN = 0.5


@jit
def normal_update(pn0, un, cn, wn, relax):
    """The exact local normal solution: max(0, P_n - relax (u_n - c_n) / W_nn)."""
    return max(pn0 - relax * (un - cn) * wn, 0.0)


@jit
def coulomb_disk(x, y, lim):
    """Projection of the tangential impulse (x, y) on the disk of radius lim. y == 0 (every 2D contact) is a
    clip, exact to the last bit; otherwise a radial scaling."""
    if y == 0.0:
        return min(max(x, -lim), lim), 0.0
    r = math.sqrt(x * x + y * y)
    if r <= lim:
        return x, y
    f = lim / r
    return x * f, y * f


@jit
def cone_projection(d, yn, y1, y2, mu):
    """Euclidean projection of (yn, y1[, y2]) on the Coulomb cone |r_t| <= mu r_n (mu = 0: the half-line
    r_n >= 0, r_t = 0). Returns (r_n, r_1, r_2)."""
    if mu == 0.0:
        return max(yn, 0.0), 0.0, 0.0
    at = math.sqrt(y1 * y1 + y2 * y2) if d == 3 else abs(y1)
    if at <= mu * yn:
        return yn, y1, y2
    if mu * at <= -yn:
        return 0.0, 0.0, 0.0
    pn = (yn + mu * at) / (1.0 + mu * mu)
    f = mu * pn / at
    return pn, f * y1, f * y2


@jit
def local_solve(pn0, pt10, pt20, un, ut1, ut2, cn, ct1, ct2, wn, wt, mu, relax):
    """The exact Signorini-Coulomb solution of one contact (module docstring). Returns (P_n, P_t1, P_t2)."""
    pn = normal_update(pn0, un, cn, wn, relax)
    pt1, pt2 = coulomb_disk(pt10 - relax * (ut1 + ct1) * wt, pt20 - relax * (ut2 + ct2) * wt, mu * pn)
    return pn, pt1, pt2


@jit
def fresh_tangent(dim, n, t):
    """t <- a unit vector normal to n (d,), along the coordinate axis least aligned with n (2D: z x n)."""
    d = len(dim)
    if d == 2:
        t[0] = -n[1]
        t[1] = n[0]
        return
    a = 0
    for b in range(1, d):
        if abs(n[b]) < abs(n[a]):
            a = b
    nrm = 0.0
    for b in range(d):
        t[b] = -n[a] * n[b]
    t[a] += 1.0
    for b in range(d):
        nrm += t[b] * t[b]
    nrm = math.sqrt(nrm)
    for b in range(d):
        t[b] /= nrm


@jit
def set_frame(dim, F, k, l, dist, prev_t1):
    """F[k] <- (n, t1[, t2]) for a branch vector l (d,) of length dist; prev_t1 (d,) the pair's t1 of the last
    step (3D: transported if usable, zeros otherwise)."""
    d = len(dim)
    if dist > 0.0:
        for a in range(d):
            F[k, 0, a] = l[a] / dist
    else:  # coincident centres: any direction (never happens for a valid state)
        for a in range(d):
            F[k, 0, a] = 0.0
        F[k, 0, 0] = 1.0
    n = F[k, 0]
    t = F[k, 1]
    if d == 2:
        fresh_tangent(dim, n, t)
        return
    dot = 0.0
    for a in range(d):
        dot += prev_t1[a] * n[a]
    nrm = 0.0
    for a in range(d):
        t[a] = prev_t1[a] - dot * n[a]
        nrm += t[a] * t[a]
    nrm = math.sqrt(nrm)
    if nrm < _TANGENT_MIN:
        fresh_tangent(dim, n, t)
    else:
        for a in range(d):
            t[a] /= nrm
    # t2 = n x t1 (right-handed frame)
    F[k, 2, 0] = n[1] * t[2] - n[2] * t[1]
    F[k, 2, 1] = n[2] * t[0] - n[0] * t[2]
    F[k, 2, 2] = n[0] * t[1] - n[1] * t[0]


@jit
def relative_velocity(dim, C, k, v, w, hdot, u, U):
    """u (d,) <- the relative velocity of contact k in its frame (module docstring), U (d,) <- the relative
    centre velocity (v_j - v_i) + hdot ds in world coordinates."""
    i = C.i[k]
    j = C.j[k]
    d = len(dim)
    for a in range(d):
        acc = v[j, a] - v[i, a]
        for b in range(a, d):
            acc += hdot[a, b] * C.ds[k, b]
        U[a] = acc
    F = C.frame
    for r in range(d):
        acc = 0.0
        for a in range(d):
            acc += U[a] * F[k, r, a]
        u[r] = acc
    ri = C.ri[k]
    rj = C.rj[k]
    if d == 2:
        u[1] = u[1] - (ri * w[i, 2] + rj * w[j, 2])
    else:
        om0 = ri * w[i, 0] + rj * w[j, 0]
        om1 = ri * w[i, 1] + rj * w[j, 1]
        om2 = ri * w[i, 2] + rj * w[j, 2]
        u[1] -= om0 * F[k, 2, 0] + om1 * F[k, 2, 1] + om2 * F[k, 2, 2]
        u[2] += om0 * F[k, 1, 0] + om1 * F[k, 1, 1] + om2 * F[k, 1, 2]


@jit
def apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw):
    """Add the frame impulse change dP (d,) of contact k to the two grains (+ on j, - on i); pw (d,) <- the
    world impulse (pw has >= d entries). Angular: dw_j = -r_j/I_j n x dP, dw_i = -r_i/I_i n x dP, with
    n x t1 = t2, n x t2 = -t1."""
    i = C.i[k]
    j = C.j[k]
    d = len(dim)
    F = C.frame
    for a in range(d):
        acc = 0.0
        for r in range(d):
            acc += dP[r] * F[k, r, a]
        pw[a] = acc
    for a in range(d):
        v[j, a] += pw[a] * axis_inv_mass(inv_m, j, a)
        v[i, a] -= pw[a] * axis_inv_mass(inv_m, i, a)
    rj = C.rj[k] * inv_I[j]
    ri = C.ri[k] * inv_I[i]
    if d == 2:
        w[j, 2] -= C.rj[k] * dP[1] * inv_I[j]
        w[i, 2] -= C.ri[k] * dP[1] * inv_I[i]
    else:
        for a in range(3):
            x = dP[1] * F[k, 2, a] - dP[2] * F[k, 1, a]
            w[j, a] -= rj * x
            w[i, a] -= ri * x


#: the velocity pull-back starts at, and aims at, this fraction of the overlap allowance (the allowance itself is
#: the bound a solve that stops before max_iterations keeps every end-of-step overlap within: sweep.solve, step.py)
PULL_BACK_FRACTION = 0.5


@jit
def set_targets(dim, C, k, g, u, dt, overlap_tol, e_n, e_t):
    """C.target[k], C.pull[k] of a contact with gap g and left relative velocity u (d,) (module docstring: the
    predicted-gap law with restitution on impacting contacts). Returns 1 if the contact is impacting, else 0."""
    d = len(dim)
    # end-of-step gap >= -overlap_tol: gaps may close, overlaps within the allowance stay as they
    # are, deeper ones are pushed back to the allowance within the step
    ge = g + overlap_tol if g < -overlap_tol else (0.0 if g < 0.0 else g)
    # the same target without the pull-back (an overlap may not grow, nothing more): the difference is
    # the pull-back's correction velocity, kept for the energy books (contact_report)
    ge0 = 0.0 if g < 0.0 else g
    if g + dt * u[0] < 0.0:
        C.target[k, 0] = max(-e_n * u[0], -ge / dt)
        C.pull[k] = C.target[k, 0] - max(-e_n * u[0], -ge0 / dt)
        for r in range(1, d):
            C.target[k, r] = e_t * u[r]
        return 1
    C.target[k, 0] = -ge / dt
    C.pull[k] = C.target[k, 0] + ge0 / dt
    for r in range(1, d):
        C.target[k, r] = 0.0
    return 0


@jit
def narrow_phase(dim, npairs, pi, pj, pshift, pairP, pairT, s, v, w, radius, inv_m, inv_I, h, hinv, hdot0, dt,
                 alert, overlap_tol, e_n, e_t, mu, cell, C):
    """Fill the active-contact rows of C from the Verlet pairs (gap < alert); zero pairP of inactive pairs.
    Returns (n_active, min gap over all pairs, n_impacting).

    pairP (cap, d), pairT (cap, d): the pairs' warm-start impulses and 3D tangents. hdot0: the cell velocity at
    the start of the step (left velocities). cell: the CellBody (its Jacobian rows are filled when it has
    stress-controlled components).
    dim: a tuple of length d (every kernel here takes one): its length is a compile-time constant, so the small
    loops over d unroll — measured 2x faster than d = v.shape[1] on the warm-start loop.
    """
    d = len(dim)
    n = 0
    min_gap = np.inf
    n_imp = 0
    cell_on = cell.comps.shape[0] > 0
    l = np.empty(d)
    u = np.empty(d)
    U = np.empty(d)
    for p in range(npairs):
        i = pi[p]
        j = pj[p]
        for a in range(d):
            C.ds[n, a] = s[j, a] + pshift[p, a] - s[i, a]
        sq = 0.0
        for a in range(d):
            acc = 0.0
            for b in range(a, d):
                acc += h[a, b] * C.ds[n, b]
            l[a] = acc
            sq += acc * acc
        dist = math.sqrt(sq)
        ri = radius[i]
        rj = radius[j]
        g = dist - ri - rj
        if g < min_gap:
            min_gap = g
        if g >= alert:
            for a in range(d):
                pairP[p, a] = 0.0
            continue
        k = n
        n += 1
        C.pair[k] = p
        C.i[k] = i
        C.j[k] = j
        for a in range(d):
            C.branch[k, a] = l[a]
        C.gap[k] = g
        C.ri[k] = ri
        C.rj[k] = rj
        set_frame(dim, C.frame, k, l, dist, pairT[p])
        relative_velocity(dim, C, k, v, w, hdot0, u, U)
        n_imp += set_targets(dim, C, k, g, u, dt, overlap_tol, e_n, e_t)
        wnn = inv_m[i] + inv_m[j]
        wtt = wnn + ri * ri * inv_I[i] + rj * rj * inv_I[j]
        if cell_on:
            cellbody.jacobian_row(dim, C.J, k, l, hinv, cell.mask)
            cnn = cellbody.compliance(dim, C.J, k, C.frame, 0, C.ds, cell.inv_mh)
            # one tangential compliance for the whole tangent plane (the largest), so that W_tt stays
            # isotropic and the local solution stays the Coulomb-disk projection
            ctt = cellbody.compliance(dim, C.J, k, C.frame, 1, C.ds, cell.inv_mh)
            for r in range(2, d):
                ctt = max(ctt, cellbody.compliance(dim, C.J, k, C.frame, r, C.ds, cell.inv_mh))
            if cnn > 0.0:
                wnn += cnn
            if ctt > 0.0:
                wtt += ctt
        C.wn[k] = 1.0 / wnn
        C.wt[k] = 1.0 / wtt
        # warm start, projected on the friction cone of this scene: a no-op for a pair solved at the same mu
        # (|Pt| <= mu Pn exactly), Pt = 0 at mu = 0 whatever state the run started from
        pn = pairP[p, 0]
        C.P[k, 0] = pn
        pt1, pt2 = coulomb_disk(pairP[p, 1], pairP[p, 2] if d == 3 else 0.0, mu * pn)
        C.P[k, 1] = pt1
        if d == 3:
            C.P[k, 2] = pt2
    return n, min_gap, n_imp


@jit
def apply_warm_start(dim, n, C, v, w, inv_m, inv_I, cell):
    """Add the impulses C.P of n contacts to v, w (and to the cell's stress-controlled components): the warm
    start, applied once before the sweeps."""
    d = len(dim)
    cell_on = cell.comps.shape[0] > 0
    pw = np.zeros(3)
    dP = np.empty(d)
    for k in range(n):
        nonzero = False
        for r in range(d):
            dP[r] = C.P[k, r]
            nonzero = nonzero or dP[r] != 0.0
        if not nonzero:
            continue
        apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
        if cell_on:
            cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])


@jit
def store_warm_start(dim, n, C, pairP, pairT):
    """pairP[C.pair[k]] <- C.P[k] and pairT <- the contact's t1: the impulses per Verlet pair for the next step."""
    d = len(dim)
    for k in range(n):
        p = C.pair[k]
        for a in range(d):
            pairP[p, a] = C.P[k, a]
            pairT[p, a] = C.frame[k, 1, a]


@jit
def law_change(pn, p1, p2, un, u1, u2, wn, wt, mu, d):
    """The change (dn, d1, d2) that the exact local solution (a Jacobi step) would make to r = (pn, p1[, p2]) at
    the law velocity (un, u1[, u2]) = (u_n - c_n, u_t + c_t), with the contact's effective masses wn, wt: the
    scaled natural-map residual of one contact (impulse units), zero iff the contact satisfies
    Signorini-Coulomb. d: 2 or 3 (p2, u2 unused in 2D; d2 = 0)."""
    qn = pn - un * wn
    if qn < 0.0:
        qn = 0.0
    y1 = p1 - u1 * wt
    y2 = (p2 - u2 * wt) if d == 3 else 0.0
    q1, q2 = coulomb_disk(y1, y2, mu * qn)
    return qn - pn, q1 - p1, (q2 - p2) if d == 3 else 0.0


@jit
def law_residual_sq(pn, p1, p2, un, u1, u2, wn, wt, mu, d):
    """Squared scaled natural-map residual of one contact (impulse units): |law_change|^2."""
    dn, d1, d2 = law_change(pn, p1, p2, un, u1, u2, wn, wt, mu, d)
    r2 = dn ** 2 + d1 ** 2
    if d == 3:
        r2 += d2 ** 2
    return r2


@jit
def scaled_residual(dim, n, C, mu, v, w, hdot):
    """The log's residual: rms over the contacts of the scaled natural-map residual (law_residual_sq) over the
    mean normal impulse of the contacts that carry one (contact_report, step.py). Mutates nothing."""
    rms, mean_pn = residual_rms(dim, n, C, mu, v, w, hdot)
    if mean_pn > 0.0:
        return rms / mean_pn
    return 0.0 if rms == 0.0 else np.inf


@jit
def end_gap(d, C, k, dt, U):
    """The exact end-of-step gap of contact k, |l + dt U| - r_i - r_j [m] (positions advance as l' = l + dt U, U
    the relative centre velocity of relative_velocity)."""
    sq = 0.0
    for a in range(d):
        e = C.branch[k, a] + dt * U[a]
        sq += e * e
    return math.sqrt(sq) - C.ri[k] - C.rj[k]


@jit
def overlap_excess(dim, n, C, v, w, hdot, dt, bound):
    """How far the deepest end-of-step overlap of the n contacts passes the bound [m]: max over k of
    -(|l + dt U| - r_i - r_j) - bound (<= 0: none does), the end gap of contact_report (the log's max_overlap).
    It is never deeper than the predicted gap + dt u_n that the contact law constrains (set_targets): the distance
    is convex in the relative displacement, and a flat wall's gap linear in it. Mutates nothing."""
    d = len(dim)
    u = np.empty(d)
    U = np.empty(d)
    worst = -np.inf
    for k in range(n):
        relative_velocity(dim, C, k, v, w, hdot, u, U)
        x = -end_gap(d, C, k, dt, U) - bound
        if x > worst:
            worst = x
    return worst


@jit
def velocity_residual_rms(dim, n, C, mu, v, w, hdot):
    """The flow rule's measure: rms over the contacts of the natural-map residual in velocity units (each
    component of law_change divided by its effective mass, normal / wn, tangential / wt: the velocity change
    the contact's residual impulse would make), normalised as the log's residual. Mutates nothing."""
    return residual_rms(dim, n, C, mu, v, w, hdot, True)[0]


@jit
def residual_rms(dim, n, C, mu, v, w, hdot, velocity=False):
    """(rms of the scaled natural-map residual, mean normal impulse of the contacts that carry one): summed over
    the n contacts, divided by the number that carry a normal impulse (by n when none does). In impulse units
    (law_residual_sq), or with velocity in velocity units (velocity_residual_rms). Mutates nothing."""
    d = len(dim)
    u = np.empty(d)
    U = np.empty(d)
    res_sq = 0.0
    sum_pn = 0.0
    n_pos = 0
    for k in range(n):
        relative_velocity(dim, C, k, v, w, hdot, u, U)
        pn = C.P[k, 0]
        un = u[0] - C.target[k, 0]
        u1 = u[1] + C.target[k, 1]
        u2 = (u[2] + C.target[k, 2]) if d == 3 else 0.0
        p2 = C.P[k, 2] if d == 3 else 0.0
        if velocity:
            dn, d1, d2 = law_change(pn, C.P[k, 1], p2, un, u1, u2, C.wn[k], C.wt[k], friction_of(mu, k), d)
            x = dn / C.wn[k]
            res_sq += x * x + (d1 * d1 + d2 * d2) / (C.wt[k] * C.wt[k])
        else:
            res_sq += law_residual_sq(pn, C.P[k, 1], p2, un, u1, u2, C.wn[k], C.wt[k], friction_of(mu, k), d)
        if pn > 0.0:
            sum_pn += pn
            n_pos += 1
    if n_pos == 0:
        return (math.sqrt(res_sq / n) if n > 0 else 0.0), 0.0
    return math.sqrt(res_sq / n_pos), sum_pn / n_pos


@jit
def contact_report(dim, n, C, mu, v, w, hdot, dt, M):
    """Diagnostics of the solved step; adds sum P (x) l (the impulse moment) to M (d, d).

    Returns (res_sq, res_max, sum_pn, n_pos, sum_Pu, dissip_friction, min_end_gap, n_sliding, pull_work):
    res_*: natural-map residual of the contact laws at the final velocities (impulse units), i.e. the
    change a Jacobi sweep would still make; sum_Pu = sum_c P . u_c (for the energy balance);
    dissip_friction = -sum P_t . u_t; min_end_gap: smallest end-of-step gap |l + dt U| - r_i - r_j exactly
    (positions advance as l' = l + dt U with U the centre relative velocity); pull_work = sum P_n C.pull, the
    work of the contact impulses along the velocity pull-back (the kinetic energy it gives the grains).
    """
    d = len(dim)
    res_sq = 0.0
    res_max = 0.0
    sum_pn = 0.0
    n_pos = 0
    sum_pu = 0.0
    dfric = 0.0
    min_end_gap = np.inf
    n_slide = 0
    pull_work = 0.0
    u = np.empty(d)
    U = np.empty(d)
    pw = np.empty(d)
    for k in range(n):
        relative_velocity(dim, C, k, v, w, hdot, u, U)
        pn = C.P[k, 0]
        mu_k = friction_of(mu, k)
        pull_work += pn * C.pull[k]
        r2 = law_residual_sq(pn, C.P[k, 1], C.P[k, 2] if d == 3 else 0.0, u[0] - C.target[k, 0],
                             u[1] + C.target[k, 1], (u[2] + C.target[k, 2]) if d == 3 else 0.0, C.wn[k], C.wt[k],
                             mu_k, d)
        res_sq += r2
        if r2 > res_max:
            res_max = r2
        pt_sq = 0.0
        slip_sq = 0.0
        pu = pn * u[0]
        tu = 0.0
        for r in range(1, d):
            pt_sq += C.P[k, r] * C.P[k, r]
            x = u[r] + C.target[k, r]
            slip_sq += x * x
            tu += C.P[k, r] * u[r]
        pu += tu
        if pn > 0.0:
            sum_pn += pn
            n_pos += 1
            if mu_k > 0.0 and math.sqrt(pt_sq) >= mu_k * pn * (1.0 - 1e-12) and slip_sq > 0.0:
                n_slide += 1
        sum_pu += pu
        dfric -= tu
        for a in range(d):
            acc = 0.0
            for r in range(d):
                acc += C.P[k, r] * C.frame[k, r, a]
            pw[a] = acc
        for a in range(d):
            for b in range(d):
                M[a, b] += pw[a] * C.branch[k, b]
        ge = end_gap(d, C, k, dt, U)
        if ge < min_end_gap:
            min_end_gap = ge
    return res_sq, math.sqrt(res_max), sum_pn, n_pos, sum_pu, dfric, min_end_gap, n_slide, pull_work


@jit
def natural_residual(dim, n, C, mu, v, w, hdot):
    """Solver-independent natural-map residual of the Coulomb problem at the current velocities, in the
    Siconos convention (De Saxce modified velocity): with u_n' = u_n - c_n, u_t' = u_t + c_t and
    y = r - (u_n' + mu |u_t'|, u_t'), e_c = r_c - Proj_K(y) (K the cone |r_t| <= mu r_n).
    Returns sum_c |e_c|^2 (velocity units: compare with the same formula on W r + q). Mutates nothing."""
    d = len(dim)
    u = np.empty(d)
    U = np.empty(d)
    y = np.empty(d)
    tot = 0.0
    for k in range(n):
        relative_velocity(dim, C, k, v, w, hdot, u, U)
        u[0] -= C.target[k, 0]
        ut = 0.0
        for r in range(1, d):
            u[r] += C.target[k, r]
            ut += u[r] * u[r]
        ut = math.sqrt(ut)
        y[0] = C.P[k, 0] - (u[0] + mu * ut)
        for r in range(1, d):
            y[r] = C.P[k, r] - u[r]
        pn_, p1_, p2_ = cone_projection(d, y[0], y[1], y[2] if d == 3 else 0.0, mu)
        e = (C.P[k, 0] - pn_) ** 2 + (C.P[k, 1] - p1_) ** 2
        if d == 3:
            e += (C.P[k, 2] - p2_) ** 2
        tot += e
    return tot


@jit
def sweep_reference(dim, q0, q1, dq, perm, C, v, w, inv_m, inv_I, cell, mu, relax, tangential):
    """Reference Gauss-Seidel sweep for any d, written with the generic helpers above: the d-specialised
    sweeps of sweep.py must agree with it (tests/test_core_reference.py). Same contract as sweep.sweep_2d."""
    d = len(dim)
    cell_on = cell.comps.shape[0] > 0
    u = np.empty(d)
    U = np.empty(d)
    dP = np.zeros(d)
    pw = np.zeros(3)
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    use_perm = perm.shape[0] > 0
    for q in range(q0, q1, dq):
        k = perm[q] if use_perm else q
        relative_velocity(dim, C, k, v, w, cell.hdot, u, U)
        pn0 = C.P[k, 0]
        if tangential:
            pn, pt1, pt2 = local_solve(pn0, C.P[k, 1], C.P[k, 2] if d == 3 else 0.0, u[0], u[1],
                                       u[2] if d == 3 else 0.0, C.target[k, 0], C.target[k, 1],
                                       C.target[k, 2] if d == 3 else 0.0, C.wn[k], C.wt[k], friction_of(mu, k),
                                       relax)
        else:
            pn = normal_update(pn0, u[0], C.target[k, 0], C.wn[k], relax)
            pt1 = 0.0
            pt2 = 0.0
        dP[0] = pn - pn0
        ch = dP[0] * dP[0]
        C.P[k, 0] = pn
        if tangential:
            dP[1] = pt1 - C.P[k, 1]
            C.P[k, 1] = pt1
            ch += dP[1] * dP[1]
            if d == 3:
                dP[2] = pt2 - C.P[k, 2]
                C.P[k, 2] = pt2
                ch += dP[2] * dP[2]
        sum_pn += pn
        n_pos += pn > 0.0
        dsq += ch
        dmax = max(dmax, ch)
        apply_impulse(dim, C, k, dP, v, w, inv_m, inv_I, pw)
        if cell_on:
            cellbody.absorb(cell, C.J, k, pw[0], pw[1], pw[2])
    return dsq, dmax, sum_pn, n_pos
