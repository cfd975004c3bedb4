"""Dimension-generic per-particle kernels: free velocities, position update, wrapping, sums.

Notation as in broadphase.py; L = hdot h^-1 (velocity gradient, seed eq. 42).

Time scheme (seed eqs. 67-71, explicit positions / implicit velocities), with one correction:
  h(t+dt) = h + dt hdot(t+dt)                                   (67)
  s(t+dt) = s + dt h(t+dt)^-1 v(t+dt)                           (70-71, with h(t+dt)^-1, see below)
so that r(t+dt) = h' s' = r + dt (hdot' s + v') = r + dt rdot(t+dt) exactly (eq. 68), and every branch
vector advances as l' = l + dt U with U = dv + hdot' ds the relative centre velocity the solver used.
Hence the end-of-step gap of a solved contact is >= g + dt u_n >= 0 (|x| >= x.n): the predicted-gap
condition really prevents overlap growth. Eq. (70) as printed uses h(t)^-1 (and has an index slip,
hdot_kl s_l inside a sum over l); that version moves the affine and fluctuating parts inconsistently at
second order in dt, which breaks the non-overlap guarantee.
"""

import math

import numpy as np

from cdsim.core import jit


@jit
def free_velocity(v, L, dt):
    """v <- v - dt L v  (in place).

    The fluctuating velocity v = h sdot obeys m dv/dt = F - m L v: seed eq. (57), m (rddot - hddot s) = F,
    with v = rdot - hdot s gives dv/dt = F/m - L v (the SLLOD/Parrinello-Rahman frame term). It is what
    makes the kinetic stress sum m v (x) v do work -V L : sigma_kin, so that energy balances exactly.
    """
    N, d = v.shape
    tmp = np.empty(d)
    for i in range(N):
        for a in range(d):
            acc = 0.0
            for b in range(d):
                acc += L[a, b] * v[i, b]
            tmp[a] = acc
        for a in range(d):
            v[i, a] -= dt * tmp[a]


@jit
def advance_positions(s, v, hinv_new, dt, wraps, image, disp):
    """s <- wrap(s + dt h'^-1 v); wraps (N, d) int64 <- the integer subtracted; image += wraps;
    disp += dt v (real-space fluctuating displacement since the last neighbour rebuild).
    Returns True if any particle wrapped."""
    N, d = s.shape
    any_wrap = False
    for i in range(N):
        for a in range(d):
            acc = 0.0
            for b in range(a, d):  # h^-1 is upper triangular
                acc += hinv_new[a, b] * v[i, b]
            x = s[i, a] + dt * acc
            q = math.floor(x)
            x -= q
            if x >= 1.0:  # x = -1e-17 gives 1.0 after the subtraction
                x -= 1.0
                q += 1
            s[i, a] = x
            wi = np.int64(q)
            wraps[i, a] = wi
            if wi != 0:
                image[i, a] += wi
                any_wrap = True
            disp[i, a] += dt * v[i, a]
    return any_wrap


@jit
def update_pair_shifts(npairs, pi, pj, pshift, wraps):
    """pshift[p] += wraps[j] - wraps[i]: keeps l = h (s_j + n - s_i) unchanged when s is wrapped."""
    d = pshift.shape[1]
    for p in range(npairs):
        i = pi[p]
        j = pj[p]
        for a in range(d):
            pshift[p, a] += wraps[j, a] - wraps[i, a]


@jit
def remap_reduced(s, Tinv, wraps):
    """s <- wrap(Tinv s) for a modular remap h' = h T (T unimodular, Tinv integer);
    wraps <- the integers subtracted by the wrap (so that Tinv s = s' + wraps)."""
    N, d = s.shape
    tmp = np.empty(d)
    for i in range(N):
        for a in range(d):
            acc = 0.0
            for b in range(d):
                acc += Tinv[a, b] * s[i, b]
            tmp[a] = acc
        for a in range(d):
            x = tmp[a]
            q = math.floor(x)
            x -= q
            if x >= 1.0:
                x -= 1.0
                q += 1
            s[i, a] = x
            wraps[i, a] = np.int64(q)


@jit
def remap_pair_shifts(npairs, pi, pj, pshift, Tinv, wraps):
    """pshift[p] <- Tinv pshift[p] + wraps[j] - wraps[i] (image shifts after a modular remap)."""
    d = pshift.shape[1]
    tmp = np.empty(d, np.int64)
    for p in range(npairs):
        i = pi[p]
        j = pj[p]
        for a in range(d):
            acc = 0
            for b in range(d):
                acc += Tinv[a, b] * pshift[p, b]
            tmp[a] = acc
        for a in range(d):
            pshift[p, a] = tmp[a] + wraps[j, a] - wraps[i, a]


@jit
def kinetic_sums(v, w, mass, inertia, K):
    """K (d, d) <- sum m (v - V)(x)(v - V) about the centre-of-mass velocity V (Galilean invariant: the
    kinetic stress is that of the peculiar velocities). Returns (translational KE about V, rotational KE,
    total mass, largest speed relative to V). w is (N, 3) (2D: only w[:, 2], about z)."""
    N, d = v.shape
    mtot = 0.0
    V = np.zeros(d)
    for i in range(N):
        mtot += mass[i]
        for a in range(d):
            V[a] += mass[i] * v[i, a]
    for a in range(d):
        V[a] /= mtot
    for a in range(d):
        for b in range(d):
            K[a, b] = 0.0
    ke_t = 0.0
    vmax = 0.0
    u = np.empty(d)
    for i in range(N):
        m = mass[i]
        sp = 0.0
        for a in range(d):
            u[a] = v[i, a] - V[a]
            sp += u[a] * u[a]
        for a in range(d):
            for b in range(d):
                K[a, b] += m * u[a] * u[b]
        ke_t += 0.5 * m * sp
        if sp > vmax:
            vmax = sp
    # w (N, 3) in both dimensions; summed component by component, so that a 2D run (w_x = w_y = 0) adds
    # exactly 0.5 I w_z w_z per grain
    ke_r = 0.0
    for i in range(N):
        for a in range(3):
            ke_r += 0.5 * inertia[i] * w[i, a] * w[i, a]
    return ke_t, ke_r, mtot, math.sqrt(vmax)


@jit
def remove_drift(v, mass):
    """v <- v - (sum m v)/(sum m): the co-moving frame of seed eq. (36) and end of §4.

    Mass-weighted, unlike the printed <sdot> = 0: pairwise impulses conserve sum m v, so this only
    removes round-off drift; an unweighted mean would inject momentum into polydisperse samples.
    Returns the removed velocity's norm."""
    N, d = v.shape
    mom = np.zeros(d)
    mtot = 0.0
    for i in range(N):
        mtot += mass[i]
        for a in range(d):
            mom[a] += mass[i] * v[i, a]
    nrm = 0.0
    for a in range(d):
        mom[a] /= mtot
        nrm += mom[a] * mom[a]
    for i in range(N):
        for a in range(d):
            v[i, a] -= mom[a]
    return math.sqrt(nrm)


@jit
def max_norm_rows(x):
    """max_i |x_i| over rows of an (N, d) array."""
    N, d = x.shape
    m = 0.0
    for i in range(N):
        acc = 0.0
        for a in range(d):
            acc += x[i, a] * x[i, a]
        if acc > m:
            m = acc
    return math.sqrt(m)


@jit
def delta_kinetic(v1, w1, v0, w0, mass, inertia):
    """0.5 sum m |v1 - v0|^2 + 0.5 sum I |w1 - w0|^2 (energy of the velocity jump, M-norm)."""
    N, d = v1.shape
    acc = 0.0
    for i in range(N):
        sq = 0.0
        for a in range(d):
            x = v1[i, a] - v0[i, a]
            sq += x * x
        acc += 0.5 * mass[i] * sq
    for i in range(N):
        for a in range(3):
            x = w1[i, a] - w0[i, a]
            acc += 0.5 * inertia[i] * x * x
    return acc
