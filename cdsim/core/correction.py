"""Split-impulse position correction of overlaps: the positions move, the velocities do not (any dimension).

Why. A rigid contact may end a step overlapping: the solver stops at a finite tolerance, so u_n of a closed
contact is zero only to that tolerance. The velocity pull-back (``solver.overlap_correction = "velocity"``,
cdsim/core/contact.py) removes an overlap deeper than the allowance delta by asking the contact for the
separation velocity (-g - delta)/dt: that velocity stays in the grains after the step, as kinetic energy
that no work paid for. In a dense packing at rest, where the tolerance makes such overlaps at every step, it
keeps the packing jittering above the equilibrium threshold and creeping (docs/solver.md, "At rest"). The
split-impulse form (Catto's "split impulse", Box2D; Cline & Pai's post-stabilisation, ICRA 2003) keeps the
velocity problem free of the overlap (target g_e = 0 for g < 0: an overlap may not grow, nothing more) and
removes the excess overlap with a second, position-level problem on pseudo-velocities v' that move the
positions only:

    s <- s + dt h'^-1 (v + v'),   v and w unchanged.

The position problem. After the velocity solve the end-of-step branch vector of contact k is
l'_k = l_k + dt U_k exactly (cdsim/core/contact.py, contact_report), with end gap g'_k. The pseudo-velocities
(v', and the pseudo cell velocity hdot' of the stress-controlled components) must satisfy, to first order in dt,

    0 <= Q_k  _|_  u'_k - c'_k >= 0,   u'_k = ((v'_j - v'_i) + hdot' ds_k) . n_k,   c'_k = -(g'_k + delta) / dt,

with v' and hdot' the responses of the grains and of the cell body to the pseudo-impulses Q, and the Coulomb
law on the pseudo tangential velocities (|Q_t| <= mu Q_n, sticking when inside): the contact problem of the
step itself (same W, same cell body, same sweep, cdsim/core/sweep.py), from rest, with the targets [c', 0].
It brings every end gap to >= -delta and leaves the gaps that are not too deep alone (their c' < 0 lets them
close by no more than their room). Friction matters: a frictionless correction lets the pushed grains slide
past their sticking neighbours. The cell takes part, as in the velocity problem: under stress control an
overlap is relieved partly by the cell's growth. Most steps have no contact with c' > 0 and skip the solve.
The pseudo-rotations it computes move nothing (a disk's or a sphere's orientation carries no geometry).

What it does not do (measured, docs/solver.md "At rest"): it is no cure for a loose solve. An overlap
that the tolerance creates is removed at the position level, but the velocity error that created it is not
fed back into the stress: under stress control the cell keeps contracting at the rate of the solver's error
and the correction pushes the grains into the voids, so phi creeps (2-20x more than with the pull-back at
the residual rule's 1e-4 and 1e-5, as much at the default).

Energy. The correction changes no velocity, so it adds no kinetic energy and does no work on the cell. What is
booked (``work_correction``) is the work the solved contact forces do along the correction displacements,
sum_k (P_n,k / dt) (dt u'_k) = sum_k P_n,k u'_k >= 0: in a soft-contact model it would be the elastic energy
the overlaps release; here it is the size of the geometric correction in energy units, outside the
mechanical balance (README, "Energy bookkeeping").
"""

import math

import numpy as np

from cdsim.core import jit


@jit
def correction_targets(dim, n, C, v, hdot, dt, allowance, target):
    """target (cap, d) <- the position problem's targets [c'_k, 0(, 0)] from the exact end-of-step gaps of the
    solved velocities v and cell velocity hdot. Returns the number of contacts with c'_k > 0 (deeper than the
    allowance at the end of the step)."""
    d = len(dim)
    n_corr = 0
    for k in range(n):
        i = C.i[k]
        j = C.j[k]
        sq = 0.0
        for a in range(d):
            acc = v[j, a] - v[i, a]
            for b in range(a, d):
                acc += hdot[a, b] * C.ds[k, b]
            x = C.branch[k, a] + dt * acc
            sq += x * x
        c = -(math.sqrt(sq) - C.ri[k] - C.rj[k] + allowance) / dt
        target[k, 0] = c
        for r in range(1, d):
            target[k, r] = 0.0
        if c > 0.0:
            n_corr += 1
    return n_corr


@jit
def correction_report(dim, n, C, v, vc, hdot, hdotc, dt, Pn):
    """(smallest end-of-step gap with the correction, work of the solved contact impulses Pn along it,
    sum_k Pn_k u'_k / dt * dt) for the pseudo-velocities vc (N, d) and hdotc (d, d); Pn (cap, d) the velocity
    problem's impulses (column 0 used)."""
    d = len(dim)
    min_gap = np.inf
    work = 0.0
    for k in range(n):
        i = C.i[k]
        j = C.j[k]
        sq = 0.0
        un = 0.0
        for a in range(d):
            acc = v[j, a] - v[i, a]
            accc = vc[j, a] - vc[i, a]
            for b in range(a, d):
                acc += hdot[a, b] * C.ds[k, b]
                accc += hdotc[a, b] * C.ds[k, b]
            x = C.branch[k, a] + dt * (acc + accc)
            sq += x * x
            un += accc * C.frame[k, 0, a]
        g = math.sqrt(sq) - C.ri[k] - C.rj[k]
        if g < min_gap:
            min_gap = g
        work += Pn[k, 0] * un
    return min_gap, work


@jit
def add_rows(a, b, out):
    """out <- a + b (N, d)."""
    N, d = a.shape
    for i in range(N):
        for r in range(d):
            out[i, r] = a[i, r] + b[i, r]
