"""Grain-wall contacts: two flat walls bound the last axis a = d - 1 (y in 2D, z in 3D; cdsim/walls.py).

Wall contacts are ordinary rows of the step's Contacts (cdsim/state.py), appended after the grain-grain rows,
so that the same Gauss-Seidel sweep solves both with the same exact local solution. Row k of a grain i
touching wall w (0 bottom, 1 top):
  i = i, j = N + w      the wall is body N + w of the solve's arrays (its velocity, per-axis inverse mass:
                        core/bodies.py; no rotation: w = 0, 1/I = 0)
  frame                 n = -e_a (bottom) or +e_a (top), from the grain towards the wall; 2D t = z x n;
                        3D t1 = e_x, t2 = n x t1: fixed, so the warm start keeps its meaning
  ds = 0                the wall moves with the affine field of the periodic directions (it stretches with
                        h_xx, like the grains); its velocity is relative to that field, as the grains' are
  branch = (r_i + g) n  the grain centre to the wall along n: the contact's term of the layer's stress
                        moment (sum P (x) l) is P (x) (r_i + g) n, and contact_report's end gap
                        |branch + dt U| - r_i equals the planar g + dt U.n to second order in dt U_t
  ri = r_i, rj = 0      (no lever arm on the wall side)
  J = 0                 a wall contact does not drive the periodic cell (its branch has no periodic component)
  pair = 2 i + w        the wall warm-start slot (wallP (N, 2, d))
"""

import numpy as np

from cdsim.core import jit
from cdsim.core.contact import coulomb_disk, relative_velocity, set_targets


@jit
def wall_narrow_phase(dim, n0, ng, nb, s, v, w, radius, inv_m, inv_I, h, hdot0, wall_pos, wallP, dt, alert,
                      overlap_tol, e_n, e_t, mu_w, mu, cell_on, C):
    """Rows n0, n0 + 1, ... of C <- the grain-wall contacts with gap < alert of the ng mobile grains (the walls
    are bodies nb, nb + 1); mu[k] <- mu_w on
    them; wallP (ng, 2, d) <- 0 for the grain-wall pairs that are not active. v, w: the solve's arrays (grains
    then the two walls, with the walls' start-of-step velocities: the left velocities of the targets); inv_m
    (ng + 2, d) per axis. Returns (rows written, min gap, n_impacting)."""
    d = len(dim)
    a = d - 1
    n = n0
    min_gap = np.inf
    n_imp = 0
    u = np.empty(d)
    U = np.empty(d)
    haa = h[a, a]
    for i in range(ng):
        y = haa * s[i, a]
        r = radius[i]
        for wall in range(2):
            g = (y - wall_pos[0] - r) if wall == 0 else (wall_pos[1] - y - r)
            if g < min_gap:
                min_gap = g
            if g >= alert:
                for c in range(d):
                    wallP[i, wall, c] = 0.0
                continue
            k = n
            n += 1
            sign = -1.0 if wall == 0 else 1.0
            C.pair[k] = 2 * i + wall
            C.i[k] = i
            C.j[k] = nb + wall
            for r1 in range(d):
                for c in range(d):
                    C.frame[k, r1, c] = 0.0
            C.frame[k, 0, a] = sign
            if d == 2:
                C.frame[k, 1, 0] = -sign   # t = z x n = (-n_y, n_x)
            else:
                C.frame[k, 1, 0] = 1.0
                C.frame[k, 2, 1] = sign    # t2 = n x t1 = sign e_z x e_x = sign e_y
            for c in range(d):
                C.ds[k, c] = 0.0
                C.branch[k, c] = 0.0
            C.branch[k, a] = sign * (r + g)
            C.gap[k] = g
            C.ri[k] = r
            C.rj[k] = 0.0
            if cell_on:
                for r1 in range(d):
                    for c in range(d):
                        C.J[k, r1, c] = 0.0
            relative_velocity(dim, C, k, v, w, hdot0, u, U)   # (ds = 0: hdot0 does not enter)
            n_imp += set_targets(dim, C, k, g, u, dt, overlap_tol, e_n, e_t)
            wb = nb + wall
            wnn = inv_m[i, a] + inv_m[wb, a]
            # one tangential compliance for the tangent plane (the larger wall inverse mass), so that W_tt stays
            # isotropic and the local solution the Coulomb-disk projection (the cell does the same)
            iw = inv_m[wb, 0]
            for c in range(1, a):
                iw = max(iw, inv_m[wb, c])
            wtt = inv_m[i, 0] + r * r * inv_I[i] + iw
            C.wn[k] = 1.0 / wnn
            C.wt[k] = 1.0 / wtt
            mu[k] = mu_w
            pn = wallP[i, wall, 0]
            C.P[k, 0] = pn
            pt1, pt2 = coulomb_disk(wallP[i, wall, 1], wallP[i, wall, 2] if d == 3 else 0.0, mu_w * pn)
            C.P[k, 1] = pt1
            if d == 3:
                C.P[k, 2] = pt2
    return n - n0, min_gap, n_imp


@jit
def store_wall_warm_start(dim, n0, n1, C, wallP):
    """wallP[i, w] <- C.P[k] for the wall rows n0 <= k < n1 (pair = 2 i + w)."""
    d = len(dim)
    for k in range(n0, n1):
        p = C.pair[k]
        i = p // 2
        wall = p - 2 * i
        for c in range(d):
            wallP[i, wall, c] = C.P[k, c]


@jit
def wall_impulses(dim, n, nb, C, out):
    """out (2, d) <- the world impulse of the grains on each wall over the step: over the n rows, P_r F_r (the
    impulse of i on j) added to wall j - nb when j is a wall body (j >= nb: a plane contact, or a grain glued
    to the wall) and subtracted from wall i - nb when i is one (a glued grain on the i side)."""
    d = len(dim)
    for wall in range(2):
        for c in range(d):
            out[wall, c] = 0.0
    for k in range(n):
        i = C.i[k]
        j = C.j[k]
        if i < nb and j < nb:
            continue
        for c in range(d):
            acc = 0.0
            for r in range(d):
                acc += C.P[k, r] * C.frame[k, r, c]
            if j >= nb:
                out[j - nb, c] += acc
            if i >= nb:
                out[i - nb, c] -= acc


@jit
def glue_contacts(dim, n, nm, nb, glued_wall, C, with_J, inv_m):
    """Rough walls: in the n grain-grain rows of C, a grain glued to a wall (index >= nm; glued_wall[g - nm] its
    wall) becomes that wall's body nb + w, so that its contact impulses move the wall; rows between two glued
    grains are dropped (rows compacted in order). The narrow phase took the glued grain as immovable (inverse
    mass and inertia 0); the wall's per-axis compliance (inv_m (nb + 2, d), its rows nb, nb + 1) is added to
    the local W here: along n, sum_a n_a^2 / M_a, and one tangential value for the tangent plane (the largest
    of the t_r), as for the cell body. Returns the rows kept."""
    d = len(dim)
    m = 0
    for k in range(n):
        i = C.i[k]
        j = C.j[k]
        if i >= nm and j >= nm:
            continue
        if m != k:
            C.pair[m] = C.pair[k]
            C.gap[m] = C.gap[k]
            C.ri[m] = C.ri[k]
            C.rj[m] = C.rj[k]
            C.wn[m] = C.wn[k]
            C.wt[m] = C.wt[k]
            C.pull[m] = C.pull[k]
            for a in range(d):
                C.ds[m, a] = C.ds[k, a]
                C.branch[m, a] = C.branch[k, a]
                C.target[m, a] = C.target[k, a]
                C.P[m, a] = C.P[k, a]
                for b in range(d):
                    C.frame[m, a, b] = C.frame[k, a, b]
                    if with_J:
                        C.J[m, a, b] = C.J[k, a, b]
        bi = (nb + glued_wall[i - nm]) if i >= nm else i
        bj = (nb + glued_wall[j - nm]) if j >= nm else j
        C.i[m] = bi
        C.j[m] = bj
        b = bi if i >= nm else bj
        cnn = 0.0
        ctt = 0.0
        for r in range(d):
            acc = 0.0
            for a in range(d):
                acc += C.frame[m, r, a] * C.frame[m, r, a] * inv_m[b, a]
            if r == 0:
                cnn = acc
            else:
                ctt = max(ctt, acc)
        if cnn > 0.0:
            C.wn[m] = 1.0 / (1.0 / C.wn[m] + cnn)
        if ctt > 0.0:
            C.wt[m] = 1.0 / (1.0 / C.wt[m] + ctt)
        m += 1
    return m


@jit
def wall_crossings(dim, ng, s, h, wall_pos):
    """Number of the first ng grains whose centre lies beyond a wall (a solver that lets a grain through a wall is
    a failure the run stops on)."""
    a = len(dim) - 1
    bad = 0
    for i in range(ng):
        y = h[a, a] * s[i, a]
        if y <= wall_pos[0] or y >= wall_pos[1]:
            bad += 1
    return bad
