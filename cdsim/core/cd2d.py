"""Contact Dynamics kernels for disks (d = 2): narrow phase, local problems, Gauss-Seidel, reports.

Notation (see also broadphase.py):
  v       (N, 2) fluctuating velocity (h sdot), periodic; w (N,) angular velocity about z
  hdot    (2, 2) cell velocity dh/dt (upper triangular); affine velocity of a branch: hdot @ ds
  ds      reduced branch vector s_j + n - s_i;  l = h @ ds
  n, t    contact frame: n = l/|l| (from i towards j), t = (-n_y, n_x)
  P       impulse of i on j over the step, P = (Pn, Pt) in the (n, t) frame; force f = P / dt
  u       relative velocity of j's contact point w.r.t. i's (seed eq. 12, periodic form of physics-notes):
          u = (v_j - v_i) + hdot ds - (r_i w_i + r_j w_j) t      [c_i = +r_i n, c_j = -r_j n]
  W       local Delassus block; for disks W_nt = 0 (contact vectors along n, seed eq. 18):
          W_nn = 1/m_i + 1/m_j (+ cell part), W_tt = W_nn + r_i^2/I_i + r_j^2/I_j (+ cell part)

Contact law per contact (seed §2.1 with the predicted-gap unilateral condition of physics-notes):
  normal:      0 <= Pn  _|_  (u_n - c) >= 0
  tangential:  |Pt| <= mu Pn;  |Pt| < mu Pn => u_t + c_t = 0;  else Pt opposes (u_t + c_t)
  with, from the gap g and the left (start-of-step) velocity u^- of the contact:
   - impacting contact (g + dt u_n^- < 0, i.e. the left velocity closes the gap within the step):
         c = max(-e_n u_n^-, -g/dt),  c_t = e_t u_t^-   (Signorini/Coulomb on the formal velocities,
         eqs. 4-5: (u^+ + e u^-)/(1+e) = 0 at a colliding contact gives u^+ = -e u^-)
   - otherwise (a potential contact that may close): c = -g_e/dt, c_t = 0
  where g_e = g for g >= 0 (the predicted-gap condition: the end-of-step gap g + dt u_n stays >= 0),
  g_e = 0 for -delta <= g < 0 (an overlap within the allowance delta does not grow) and g_e = g + delta
  for g < -delta (a deeper overlap is brought back to -delta within the step). Overlaps come from the
  finite solver tolerance (~ tol * p dt^2 / (rho d) per step at a loaded contact); without the pull-back
  they could accumulate step after step, with a pull-back to zero (delta = 0) the correction velocities
  keep a packing at rest jittering forever. delta = solver.overlap_tolerance x mean diameter.
  Velocity restitution is exact for binary collisions with any gap; positions are explicit, so a
  rebound can happen up to one step's travel early (the well-known coarse-time CD picture, seed §2.4).

Exact local solution (seed §2.3, eqs. 25-26 with W_nt = 0): with the current velocities,
  Pn <- max(0, Pn - (u_n - c)/W_nn);  Pt <- clip(Pt - (u_t + c_t)/W_tt, -mu Pn, mu Pn).
The cell's stress-controlled components are one more body in the sweep (seed §4, eqs. 60-66): a change
dP of a contact's impulse changes  hdot_kl  by  dP_k J_kl / m_h  (J: see the module docstring of cdsim/control.py;
J = ds for the usual controls), which changes the affine term hdot ds at every other contact.
"""

import math

import numba
import numpy as np

from cdsim.core import jit, pjit


@jit
def narrow_prepare_2d(npairs, pi, pj, pshift, s, v, w, radius, inv_m, inv_I, h, hinv, hdot0, dt, alert,
                      overlap_tol, e_n, e_t, mu, pairPn, pairPt, cell_on, smask, inv_mh,
                      k_pair, ci, cj, nx, ny, dsx, dsy, lx, ly, gap, rci, rcj, wn, wt, cn, ct, Pn, Pt,
                      Jxx, Jxy, Jyy):
    """Fill the active-contact arrays (k_pair ... Jyy) from the Verlet pairs; zero pairPn/pairPt of
    inactive pairs. Returns (n_active, min_gap over all pairs, n_impacting).

    A pair is active (enters the solver) when its gap is below ``alert``. smask (2, 2) float: 1.0 on
    stress-controlled components. hdot0: cell velocity at the start of the step (left velocities).
    """
    n = 0
    min_gap = np.inf
    n_imp = 0
    h00 = h[0, 0]
    h01 = h[0, 1]
    h11 = h[1, 1]
    a00 = hdot0[0, 0]
    a01 = hdot0[0, 1]
    a11 = hdot0[1, 1]
    for p in range(npairs):
        i = pi[p]
        j = pj[p]
        ddx = s[j, 0] + pshift[p, 0] - s[i, 0]
        ddy = s[j, 1] + pshift[p, 1] - s[i, 1]
        bx = h00 * ddx + h01 * ddy
        by = h11 * ddy
        dist = math.sqrt(bx * bx + by * by)
        ri = radius[i]
        rj = radius[j]
        g = dist - ri - rj
        if g < min_gap:
            min_gap = g
        if g >= alert:
            pairPn[p] = 0.0
            pairPt[p] = 0.0
            continue
        k = n
        n += 1
        k_pair[k] = p
        ci[k] = i
        cj[k] = j
        if dist > 0.0:
            nxk = bx / dist
            nyk = by / dist
        else:  # coincident centres: any direction (never happens for a valid state)
            nxk = 1.0
            nyk = 0.0
        txk = -nyk
        tyk = nxk
        nx[k] = nxk
        ny[k] = nyk
        dsx[k] = ddx
        dsy[k] = ddy
        lx[k] = bx
        ly[k] = by
        gap[k] = g
        rci[k] = ri
        rcj[k] = rj
        # left relative velocity (start of step), incl. the affine term hdot ds
        dvx = v[j, 0] - v[i, 0] + a00 * ddx + a01 * ddy
        dvy = v[j, 1] - v[i, 1] + a11 * ddy
        un_m = dvx * nxk + dvy * nyk
        ut_m = dvx * txk + dvy * tyk - (ri * w[i] + rj * w[j])
        # end-of-step gap >= -overlap_tol: gaps may close, overlaps within the allowance stay as they
        # are, deeper ones are pushed back to the allowance within the step
        ge = g + overlap_tol if g < -overlap_tol else (0.0 if g < 0.0 else g)
        if g + dt * un_m < 0.0:
            cn[k] = max(-e_n * un_m, -ge / dt)
            ct[k] = e_t * ut_m
            n_imp += 1
        else:
            cn[k] = -ge / dt
            ct[k] = 0.0
        wnn = inv_m[i] + inv_m[j]
        wtt = wnn + ri * ri * inv_I[i] + rj * rj * inv_I[j]
        if cell_on:
            # J_kl = sum_{m >= l, (k,m) stress-controlled} l_m hinv[l, m]
            jxx = smask[0, 0] * (bx * hinv[0, 0] + smask[0, 1] * by * hinv[0, 1])
            jxy = smask[0, 1] * by * hinv[1, 1]
            jyy = smask[1, 1] * by * hinv[1, 1]
            Jxx[k] = jxx
            Jxy[k] = jxy
            Jyy[k] = jyy
            # diagonal cell compliance seen by this contact: d u_a / d P_a along a in {n, t}
            cnn = inv_mh * (nxk * nxk * (jxx * ddx + jxy * ddy) + nyk * nyk * jyy * ddy)
            ctt = inv_mh * (txk * txk * (jxx * ddx + jxy * ddy) + tyk * tyk * jyy * ddy)
            if cnn > 0.0:
                wnn += cnn
            if ctt > 0.0:
                wtt += ctt
        wn[k] = 1.0 / wnn
        wt[k] = 1.0 / wtt
        # warm start, projected on the friction cone of this scene: a no-op for a pair solved at the same mu
        # (|Pt| <= mu Pn exactly), Pt = 0 at mu = 0 whatever state the run started from
        pn = pairPn[p]
        Pn[k] = pn
        Pt[k] = min(max(pairPt[p], -mu * pn), mu * pn)
    return n, min_gap, n_imp


@jit
def apply_impulses_2d(n, ci, cj, nx, ny, rci, rcj, Pn, Pt, v, w, inv_m, inv_I,
                      cell_on, Jxx, Jxy, Jyy, inv_mh, hdot_raw):
    """Add the impulses Pn, Pt of n contacts to v, w (and to hdot_raw of the stress-controlled
    components when cell_on): used to apply the warm start before the sweeps."""
    for k in range(n):
        pn = Pn[k]
        pt = Pt[k]
        if pn == 0.0 and pt == 0.0:
            continue
        i = ci[k]
        j = cj[k]
        px = pn * nx[k] - pt * ny[k]
        py = pn * ny[k] + pt * nx[k]
        v[j, 0] += px * inv_m[j]
        v[j, 1] += py * inv_m[j]
        v[i, 0] -= px * inv_m[i]
        v[i, 1] -= py * inv_m[i]
        w[j] -= rcj[k] * pt * inv_I[j]
        w[i] -= rci[k] * pt * inv_I[i]
        if cell_on:
            hdot_raw[0, 0] += px * Jxx[k] * inv_mh
            hdot_raw[0, 1] += px * Jxy[k] * inv_mh
            hdot_raw[1, 1] += py * Jyy[k] * inv_mh


@jit
def clip_cell_rate(hdot, hdot_raw, hbound):
    """hdot <- clip(hdot_raw, -hbound, hbound) componentwise (upper triangle). Returns True if any bound binds."""
    bound = False
    d = hdot.shape[0]
    for a in range(d):
        for b in range(a, d):
            x = hdot_raw[a, b]
            lim = hbound[a, b]
            if x > lim:
                x = lim
                bound = True
            elif x < -lim:
                x = -lim
                bound = True
            hdot[a, b] = x
    return bound


@jit
def nlgs_sweep_2d(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w, inv_m, inv_I,
                  hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax):
    """One forward Gauss-Seidel sweep: updates Pn, Pt, v, w (and hdot, hdot_raw) in place.

    Each contact gets the exact local solution with the current velocities, applied at once.
    Returns (sum of squared impulse changes, largest change, sum of Pn, number of contacts with Pn > 0).
    The projections are branch-free min/max: measured 2x faster than if/else where half the contacts
    open (unpredictable branches); a reversible loop direction cost 20 % more and was dropped.
    """
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    h00 = hdot[0, 0]
    h01 = hdot[0, 1]
    h11 = hdot[1, 1]
    b00 = hbound[0, 0]
    b01 = hbound[0, 1]
    b11 = hbound[1, 1]
    for k in range(n):
        i = ci[k]
        j = cj[k]
        nxk = nx[k]
        nyk = ny[k]
        ddx = dsx[k]
        ddy = dsy[k]
        dvx = v[j, 0] - v[i, 0] + h00 * ddx + h01 * ddy
        dvy = v[j, 1] - v[i, 1] + h11 * ddy
        un = dvx * nxk + dvy * nyk
        ut = -dvx * nyk + dvy * nxk - (rci[k] * w[i] + rcj[k] * w[j])
        pn0 = Pn[k]
        pt0 = Pt[k]
        pn = max(pn0 - relax * (un - cn[k]) * wn[k], 0.0)
        lim = mu * pn
        pt = min(max(pt0 - relax * (ut + ct[k]) * wt[k], -lim), lim)
        sum_pn += pn
        n_pos += pn > 0.0
        dpn = pn - pn0
        dpt = pt - pt0
        Pn[k] = pn
        Pt[k] = pt
        ch = dpn * dpn + dpt * dpt
        dsq += ch
        dmax = max(dmax, ch)
        px = dpn * nxk - dpt * nyk
        py = dpn * nyk + dpt * nxk
        imj = inv_m[j]
        imi = inv_m[i]
        v[j, 0] += px * imj
        v[j, 1] += py * imj
        v[i, 0] -= px * imi
        v[i, 1] -= py * imi
        w[j] -= rcj[k] * dpt * inv_I[j]
        w[i] -= rci[k] * dpt * inv_I[i]
        if cell_on:
            r00 = hdot_raw[0, 0] + px * Jxx[k] * inv_mh
            r01 = hdot_raw[0, 1] + px * Jxy[k] * inv_mh
            r11 = hdot_raw[1, 1] + py * Jyy[k] * inv_mh
            hdot_raw[0, 0] = r00
            hdot_raw[0, 1] = r01
            hdot_raw[1, 1] = r11
            h00 = min(max(r00, -b00), b00)
            h01 = min(max(r01, -b01), b01)
            h11 = min(max(r11, -b11), b11)
    if cell_on:
        hdot[0, 0] = h00
        hdot[0, 1] = h01
        hdot[1, 1] = h11
    return dsq, math.sqrt(dmax), sum_pn, n_pos


@jit
def nlgs_solve_2d(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w, inv_m, inv_I,
                  hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax,
                  tol, min_it, max_it, use_max):
    """Nonlinear Gauss-Seidel to convergence: mutates Pn, Pt, v, w, hdot, hdot_raw.

    Stopping rule (a robust form of seed eq. 27, which divides by a force that can vanish): after at
    least min_it sweeps, stop when  change / <Pn>  < tol, where <Pn> is the mean normal impulse over the
    contacts that carry one, and change is the rms (use_max=False, 'quad') or the largest (use_max=True)
    impulse change of the last sweep. Returns (iterations, converged, last criterion value).
    """
    it = 0
    crit = np.inf
    converged = False
    if n == 0:
        return 0, True, 0.0
    while it < max_it:
        dsq, dmax, sum_pn, n_pos = nlgs_sweep_2d(
            n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w, inv_m, inv_I,
            hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax)
        it += 1
        if n_pos > 0:
            mean_pn = sum_pn / n_pos
            change = dmax if use_max else math.sqrt(dsq / n_pos)
            crit = change / mean_pn
        else:
            crit = 0.0 if dsq == 0.0 else np.inf
        if it >= min_it and crit < tol:
            converged = True
            break
    return it, converged, crit


@jit
def contact_report_2d(n, ci, cj, nx, ny, dsx, dsy, lx, ly, gap, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu,
                      v, w, hdot, dt, M):
    """Diagnostics of the solved step; fills M (2, 2) with sum P (x) l (impulse moment, add to it).

    Returns (res_sq, res_max, sum_pn, n_pos, sum_Pu, dissip_friction, min_end_gap, n_sliding):
    res_*: natural-map residual of the contact laws at the final velocities (impulse units), i.e. the
    change a Jacobi sweep would still make; sum_Pu = sum_c P . u_c (for the energy balance);
    dissip_friction = -sum Pt u_t; min_end_gap: smallest end-of-step gap g + |l + dt U| - |l| exactly
    (positions advance as l' = l + dt U with U the centre relative velocity).
    """
    res_sq = 0.0
    res_max = 0.0
    sum_pn = 0.0
    n_pos = 0
    sum_pu = 0.0
    dfric = 0.0
    min_end_gap = np.inf
    n_slide = 0
    h00 = hdot[0, 0]
    h01 = hdot[0, 1]
    h11 = hdot[1, 1]
    for k in range(n):
        i = ci[k]
        j = cj[k]
        nxk = nx[k]
        nyk = ny[k]
        ddx = dsx[k]
        ddy = dsy[k]
        dvx = v[j, 0] - v[i, 0] + h00 * ddx + h01 * ddy
        dvy = v[j, 1] - v[i, 1] + h11 * ddy
        un = dvx * nxk + dvy * nyk
        ut = -dvx * nyk + dvy * nxk - (rci[k] * w[i] + rcj[k] * w[j])
        pn = Pn[k]
        pt = Pt[k]
        qn = pn - (un - cn[k]) * wn[k]
        if qn < 0.0:
            qn = 0.0
        qt = pt - (ut + ct[k]) * wt[k]
        lim = mu * qn
        if qt > lim:
            qt = lim
        elif qt < -lim:
            qt = -lim
        r2 = (qn - pn) ** 2 + (qt - pt) ** 2
        res_sq += r2
        if r2 > res_max:
            res_max = r2
        if pn > 0.0:
            sum_pn += pn
            n_pos += 1
            if mu > 0.0 and abs(pt) >= mu * pn * (1.0 - 1e-12) and abs(ut + ct[k]) > 0.0:
                n_slide += 1
        sum_pu += pn * un + pt * ut
        dfric -= pt * ut
        M[0, 0] += (pn * nxk - pt * nyk) * lx[k]
        M[0, 1] += (pn * nxk - pt * nyk) * ly[k]
        M[1, 0] += (pn * nyk + pt * nxk) * lx[k]
        M[1, 1] += (pn * nyk + pt * nxk) * ly[k]
        ex = lx[k] + dt * dvx
        ey = ly[k] + dt * dvy
        ge = math.sqrt(ex * ex + ey * ey) - rci[k] - rcj[k]
        if ge < min_end_gap:
            min_end_gap = ge
    return res_sq, math.sqrt(res_max), sum_pn, n_pos, sum_pu, dfric, min_end_gap, n_slide


@jit
def store_warm_start(n, k_pair, Pn, Pt, pairPn, pairPt):
    """pairPn[k_pair[k]] <- Pn[k] (and Pt): keep the impulses per Verlet pair for the next step."""
    for k in range(n):
        p = k_pair[k]
        pairPn[p] = Pn[k]
        pairPt[p] = Pt[k]


# ---------------------------------------------------------------------------------------------------
# Solver variants (issue 6). The default path above is unchanged; these are selected by
# the scene (mu = 0: normal-only sweep) or solver.threads (cdsim/step.py), or called by the benchmarks.


@jit
def nlgs_sweep_2d_n(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, cn, Pn, Pt, v, inv_m,
                    hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax):
    """Frictionless forward sweep (mu = 0): updates Pn, v (and hdot, hdot_raw) in place; Pt is set to 0.

    The same exact local solution as nlgs_sweep_2d with mu = 0 (Pt = clip(., -0, 0) = 0, so no tangential
    impulse and no rotation), without computing u_t, W_tt or touching w. Returns the same tuple.
    """
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    h00 = hdot[0, 0]
    h01 = hdot[0, 1]
    h11 = hdot[1, 1]
    b00 = hbound[0, 0]
    b01 = hbound[0, 1]
    b11 = hbound[1, 1]
    for k in range(n):
        i = ci[k]
        j = cj[k]
        nxk = nx[k]
        nyk = ny[k]
        ddx = dsx[k]
        ddy = dsy[k]
        un = (v[j, 0] - v[i, 0] + h00 * ddx + h01 * ddy) * nxk + (v[j, 1] - v[i, 1] + h11 * ddy) * nyk
        pn0 = Pn[k]
        pn = max(pn0 - relax * (un - cn[k]) * wn[k], 0.0)
        sum_pn += pn
        n_pos += pn > 0.0
        dpn = pn - pn0
        Pn[k] = pn
        ch = dpn * dpn
        dsq += ch
        dmax = max(dmax, ch)
        px = dpn * nxk
        py = dpn * nyk
        imj = inv_m[j]
        imi = inv_m[i]
        v[j, 0] += px * imj
        v[j, 1] += py * imj
        v[i, 0] -= px * imi
        v[i, 1] -= py * imi
        if cell_on:
            r00 = hdot_raw[0, 0] + px * Jxx[k] * inv_mh
            r01 = hdot_raw[0, 1] + px * Jxy[k] * inv_mh
            r11 = hdot_raw[1, 1] + py * Jyy[k] * inv_mh
            hdot_raw[0, 0] = r00
            hdot_raw[0, 1] = r01
            hdot_raw[1, 1] = r11
            h00 = min(max(r00, -b00), b00)
            h01 = min(max(r01, -b01), b01)
            h11 = min(max(r11, -b11), b11)
    if cell_on:
        hdot[0, 0] = h00
        hdot[0, 1] = h01
        hdot[1, 1] = h11
    return dsq, math.sqrt(dmax), sum_pn, n_pos


@jit
def nlgs_solve_2d_auto(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w, inv_m, inv_I,
                       hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax,
                       tol, min_it, max_it, use_max, skip_tangential):
    """nlgs_solve_2d, with the frictionless sweep when skip_tangential (requires mu = 0 and Pt = 0 on entry,
    as narrow_prepare_2d leaves it): mutates Pn, Pt, v, w, hdot, hdot_raw.
    Returns (iterations, converged, criterion)."""
    if not skip_tangential:
        return nlgs_solve_2d(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w, inv_m,
                             inv_I, hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax,
                             tol, min_it, max_it, use_max)
    it = 0
    crit = np.inf
    converged = False
    if n == 0:
        return 0, True, 0.0
    while it < max_it:
        dsq, dmax, sum_pn, n_pos = nlgs_sweep_2d_n(
            n, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, cn, Pn, Pt, v, inv_m,
            hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax)
        it += 1
        if n_pos > 0:
            mean_pn = sum_pn / n_pos
            change = dmax if use_max else math.sqrt(dsq / n_pos)
            crit = change / mean_pn
        else:
            crit = 0.0 if dsq == 0.0 else np.inf
        if it >= min_it and crit < tol:
            converged = True
            break
    return it, converged, crit


@jit
def nlgs_sweep_perm_2d(q0, q1, dq, perm, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w,
                       inv_m, inv_I, hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax):
    """One Gauss-Seidel sweep over contacts perm[q] for q in range(q0, q1, dq) (dq = +1 or -1): the same
    local update as nlgs_sweep_2d in another order. Mutates Pn, Pt, v, w (hdot, hdot_raw when cell_on).
    Returns (sum of squared changes, largest squared change, sum of Pn, number with Pn > 0)."""
    dsq = 0.0
    dmax = 0.0
    sum_pn = 0.0
    n_pos = 0
    h00 = hdot[0, 0]
    h01 = hdot[0, 1]
    h11 = hdot[1, 1]
    b00 = hbound[0, 0]
    b01 = hbound[0, 1]
    b11 = hbound[1, 1]
    for q in range(q0, q1, dq):
        k = perm[q]
        i = ci[k]
        j = cj[k]
        nxk = nx[k]
        nyk = ny[k]
        ddx = dsx[k]
        ddy = dsy[k]
        dvx = v[j, 0] - v[i, 0] + h00 * ddx + h01 * ddy
        dvy = v[j, 1] - v[i, 1] + h11 * ddy
        un = dvx * nxk + dvy * nyk
        ut = -dvx * nyk + dvy * nxk - (rci[k] * w[i] + rcj[k] * w[j])
        pn0 = Pn[k]
        pt0 = Pt[k]
        pn = max(pn0 - relax * (un - cn[k]) * wn[k], 0.0)
        lim = mu * pn
        pt = min(max(pt0 - relax * (ut + ct[k]) * wt[k], -lim), lim)
        sum_pn += pn
        n_pos += pn > 0.0
        dpn = pn - pn0
        dpt = pt - pt0
        Pn[k] = pn
        Pt[k] = pt
        ch = dpn * dpn + dpt * dpt
        dsq += ch
        dmax = max(dmax, ch)
        px = dpn * nxk - dpt * nyk
        py = dpn * nyk + dpt * nxk
        imj = inv_m[j]
        imi = inv_m[i]
        v[j, 0] += px * imj
        v[j, 1] += py * imj
        v[i, 0] -= px * imi
        v[i, 1] -= py * imi
        w[j] -= rcj[k] * dpt * inv_I[j]
        w[i] -= rci[k] * dpt * inv_I[i]
        if cell_on:
            r00 = hdot_raw[0, 0] + px * Jxx[k] * inv_mh
            r01 = hdot_raw[0, 1] + px * Jxy[k] * inv_mh
            r11 = hdot_raw[1, 1] + py * Jyy[k] * inv_mh
            hdot_raw[0, 0] = r00
            hdot_raw[0, 1] = r01
            hdot_raw[1, 1] = r11
            h00 = min(max(r00, -b00), b00)
            h01 = min(max(r01, -b01), b01)
            h11 = min(max(r11, -b11), b11)
    if cell_on:
        hdot[0, 0] = h00
        hdot[0, 1] = h01
        hdot[1, 1] = h11
    return dsq, dmax, sum_pn, n_pos


@jit
def strip_blocks_2d(n, ci, cj, s, nblocks, perm, bstart):
    """Order the n contacts for the block-parallel sweep: block b (< nblocks) holds the contacts whose two
    grains both lie in the reduced strip b/nblocks <= s_x < (b+1)/nblocks, block nblocks the others
    (interface). Blocks touch disjoint grains, so sweeping them concurrently is an exact Gauss-Seidel sweep
    in the order (block 0, ..., block nblocks-1, interface). Stable (original order inside a block).
    Mutates perm (n,) and bstart (nblocks + 2,). Returns the number of interface contacts."""
    for b in range(nblocks + 2):
        bstart[b] = 0
    for k in range(n):
        a = min(int(s[ci[k], 0] * nblocks), nblocks - 1)
        c = min(int(s[cj[k], 0] * nblocks), nblocks - 1)
        key = a if a == c else nblocks
        bstart[key + 1] += 1
    for b in range(nblocks + 1):
        bstart[b + 1] += bstart[b]
    fill = bstart[:nblocks + 1].copy()
    for k in range(n):
        a = min(int(s[ci[k], 0] * nblocks), nblocks - 1)
        c = min(int(s[cj[k], 0] * nblocks), nblocks - 1)
        key = a if a == c else nblocks
        perm[fill[key]] = k
        fill[key] += 1
    return bstart[nblocks + 1] - bstart[nblocks]


@jit
def nlgs_solve_perm_2d(n, perm, symmetric, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w,
                       inv_m, inv_I, hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax,
                       tol, min_it, max_it, use_max):
    """Serial NLGS over the contacts in the order perm (symmetric: alternately forward and backward
    sweeps, i.e. symmetric Gauss-Seidel), same stopping rule as nlgs_solve_2d. Mutates Pn, Pt, v, w,
    hdot, hdot_raw. Returns (iterations, converged, criterion)."""
    it = 0
    crit = np.inf
    converged = False
    if n == 0:
        return 0, True, 0.0
    while it < max_it:
        if symmetric and it % 2 == 1:
            dsq, dmax, sum_pn, n_pos = nlgs_sweep_perm_2d(
                n - 1, -1, -1, perm, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w,
                inv_m, inv_I, hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax)
        else:
            dsq, dmax, sum_pn, n_pos = nlgs_sweep_perm_2d(
                0, n, 1, perm, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt, mu, v, w,
                inv_m, inv_I, hdot, hdot_raw, hbound, cell_on, Jxx, Jxy, Jyy, inv_mh, relax)
        it += 1
        if n_pos > 0:
            mean_pn = sum_pn / n_pos
            change = math.sqrt(dmax) if use_max else math.sqrt(dsq / n_pos)
            crit = change / mean_pn
        else:
            crit = 0.0 if dsq == 0.0 else np.inf
        if it >= min_it and crit < tol:
            converged = True
            break
    return it, converged, crit


@pjit
def nlgs_solve_blocks_2d(n, perm, bstart, nblocks, part, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct,
                         Pn, Pt, mu, v, w, inv_m, inv_I, hdot, hdot_raw, hbound, relax, tol, min_it, max_it,
                         use_max):
    """Block-parallel NLGS (cell_on = False only: no cell body shared by the blocks): the blocks of
    strip_blocks_2d are swept concurrently (prange), then the interface contacts serially. Each sweep is an
    exact Gauss-Seidel sweep, so the iterates equal those of nlgs_solve_perm_2d(perm) bit for bit, for any
    thread count. part (nblocks, 4) is work space. Mutates Pn, Pt, v, w, part.
    Returns (iterations, converged, criterion)."""
    it = 0
    crit = np.inf
    converged = False
    if n == 0:
        return 0, True, 0.0
    zJ = np.zeros(1)
    while it < max_it:
        for b in numba.prange(nblocks):
            r0, r1, r2, r3 = nlgs_sweep_perm_2d(
                bstart[b], bstart[b + 1], 1, perm, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct, Pn, Pt,
                mu, v, w, inv_m, inv_I, hdot, hdot_raw, hbound, False, zJ, zJ, zJ, 0.0, relax)
            part[b, 0] = r0
            part[b, 1] = r1
            part[b, 2] = r2
            part[b, 3] = r3
        dsq, dmax, sum_pn, n_pos = nlgs_sweep_perm_2d(
            bstart[nblocks], bstart[nblocks + 1], 1, perm, ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct,
            Pn, Pt, mu, v, w, inv_m, inv_I, hdot, hdot_raw, hbound, False, zJ, zJ, zJ, 0.0, relax)
        for b in range(nblocks):  # fixed order: deterministic
            dsq += part[b, 0]
            dmax = max(dmax, part[b, 1])
            sum_pn += part[b, 2]
            n_pos += int(part[b, 3])
        it += 1
        if n_pos > 0:
            mean_pn = sum_pn / n_pos
            change = math.sqrt(dmax) if use_max else math.sqrt(dsq / n_pos)
            crit = change / mean_pn
        else:
            crit = 0.0 if dsq == 0.0 else np.inf
        if it >= min_it and crit < tol:
            converged = True
            break
    return it, converged, crit


@jit
def natural_residual_2d(n, ci, cj, nx, ny, dsx, dsy, rci, rcj, cn, ct, Pn, Pt, mu, v, w, hdot):
    """Solver-independent natural-map residual of the Coulomb problem at the current velocities, in the
    Siconos convention (De Saxce modified velocity): with u_n' = u_n - c_n, u_t' = u_t + c_t and
    y = r - (u_n' + mu |u_t'|, u_t'), e_c = r_c - Proj_K(y) (K the cone |r_t| <= mu r_n).
    Returns sum_c |e_c|^2 (velocity units: compare with the same formula on W r + q). Mutates nothing."""
    h00 = hdot[0, 0]
    h01 = hdot[0, 1]
    h11 = hdot[1, 1]
    tot = 0.0
    for k in range(n):
        i = ci[k]
        j = cj[k]
        nxk = nx[k]
        nyk = ny[k]
        dvx = v[j, 0] - v[i, 0] + h00 * dsx[k] + h01 * dsy[k]
        dvy = v[j, 1] - v[i, 1] + h11 * dsy[k]
        un = dvx * nxk + dvy * nyk - cn[k]
        ut = -dvx * nyk + dvy * nxk - (rci[k] * w[i] + rcj[k] * w[j]) + ct[k]
        yn = Pn[k] - (un + mu * abs(ut))
        yt = Pt[k] - ut
        at = abs(yt)
        if at <= mu * yn:
            pn_ = yn
            pt_ = yt
        elif mu * at <= -yn:
            pn_ = 0.0
            pt_ = 0.0
        else:
            pn_ = (yn + mu * at) / (1.0 + mu * mu)
            pt_ = mu * pn_ * (1.0 if yt > 0.0 else -1.0)
        tot += (Pn[k] - pn_) ** 2 + (Pt[k] - pt_) ** 2
    return tot
