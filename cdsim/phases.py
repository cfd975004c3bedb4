"""The phases of one time step, as functions over the state's arrays: the CPU (numba) backend.

Each phase takes plain arrays and the small NamedTuples of cdsim/state.py (``Contacts``, ``CellBody``) and calls
the kernels of cdsim/core; :class:`cdsim.step.Stepper` calls them in the order of the step's data flow
(cdsim/step.py). A second backend (numba.cuda, say) provides the same functions; the Stepper takes the backend
as a parameter and Run never sees it. A benchmark wraps a backend to time its phases (cdsim/bench_speed.py).
"""

from __future__ import annotations

import numpy as np

from cdsim.core import apgd, contact, correction, integrate, sweep, walls
from cdsim.core.cellbody import clip_cell_rate
from cdsim.state import CellBody, Contacts, PairList

#: the sweep kernel per dimension (cdsim/core/sweep.py); 0 is the generic reference sweep
SWEEP_KERNEL = {2: 2, 3: 3}


def kinetic(v, w, mass, inertia, K):
    """K (d, d) <- sum m v'(x)v' about the centre-of-mass velocity; returns (KE_t, KE_r, total mass, max |v'|)."""
    return integrate.kinetic_sums(v, w, mass, inertia, K)


def free_velocities(v, L, dt):
    """v <- v - dt L v: seed eq. (57) in the fluctuating frame (no bulk force in a fully periodic cell)."""
    integrate.free_velocity(v, L, dt)


def narrow_phase(pairs: PairList, C: Contacts, s, v, w, radius, inv_m, inv_I, h, hinv, hdot0, dt, alert, overlap_tol,
                 e_n, e_t, mu, cell: CellBody):
    """Active contacts (gap < alert) from the Verlet pairs, with their frames, targets, local W and warm start.
    Returns (n_active, min gap, n_impacting)."""
    return contact.narrow_phase(contact.DIM[s.shape[1]], pairs.n, pairs.pi, pairs.pj, pairs.shift, pairs.P,
                                pairs.tangent, s, v, w, radius, inv_m, inv_I, h, hinv, hdot0, dt, alert, overlap_tol,
                                e_n, e_t, mu, cell, C)


def wall_narrow_phase(n0, C: Contacts, s, v, w, radius, inv_m, inv_I, h, hdot0, wall_pos, wallP, dt, alert, overlap_tol,
                      e_n, e_t, mu_wall, mu, cell_on):
    """Rows n0, ... of C <- the active grain-wall contacts (cdsim/core/walls.py); v, w, inv_m (per axis), inv_I:
    the solve's arrays with the two walls as bodies N, N + 1. Returns (rows, min gap, n_impacting)."""
    ng = wallP.shape[0]           # the mobile grains (the glued ones of rough walls follow them)
    nb = v.shape[0] - 2           # the first wall body
    return walls.wall_narrow_phase(contact.DIM[s.shape[1]], n0, ng, nb, s, v, w, radius, inv_m, inv_I, h, hdot0,
                                   wall_pos, wallP, dt, alert, overlap_tol, e_n, e_t, mu_wall, mu, cell_on, C)


def store_wall_warm_start(n0, n1, C: Contacts, wallP) -> None:
    walls.store_wall_warm_start(contact.DIM[wallP.shape[2]], n0, n1, C, wallP)


def wall_impulses(n, nb, C: Contacts, out) -> None:
    """out (2, d) <- the grains' impulse on each wall over the step (world frame); nb: the first wall body."""
    walls.wall_impulses(contact.DIM[out.shape[1]], n, nb, C, out)


def glue_contacts(n, nm, nb, glued_wall, C: Contacts, with_J: bool, inv_m) -> int:
    """Rough walls: glued grains (index >= nm) become their wall's body (its compliance from inv_m, per axis,
    added to the local W); glued-glued rows dropped."""
    return walls.glue_contacts(contact.DIM[C.ds.shape[1]], n, nm, nb, glued_wall, C, with_J, inv_m)


def wall_crossings(ng, s, h, wall_pos) -> int:
    """The number of the first ng grains whose centre lies beyond a wall."""
    return walls.wall_crossings(contact.DIM[s.shape[1]], ng, s, h, wall_pos)


def warm_start(n, C: Contacts, v, w, inv_m, inv_I, cell: CellBody) -> None:
    """Apply the warm-start impulses to the grains and the cell, then clip the cell rate."""
    contact.apply_warm_start(contact.DIM[v.shape[1]], n, C, v, w, inv_m, inv_I, cell)
    clip_cell_rate(cell.hdot, cell.hdot_raw, cell.bound)


def solve(n, C: Contacts, v, w, inv_m, inv_I, cell: CellBody, mu, tol, min_it, max_it, rule, relax=1.0,
          tangential=True, order=None, symmetric=False, blocks=None, kernel=None, apgd_work=None, newton=False,
          dt=0.0, bound=np.inf, anderson_work=None, reduction=0.0, res_floor=0.0, res_prev=np.inf):
    """Nonlinear Gauss-Seidel (cdsim/core/sweep.py). order: a contact permutation (default: the contact order);
    blocks: (bstart, nblocks, part) of sweep.strip_blocks for the strip-parallel sweep (nblocks > 1; one block
    is the serial sweep over order); kernel: the sweep kernel, None or d the d-specialised one, 0 the generic
    reference sweep. rule: the stopping rule, sweep.RULE_QUAD / RULE_MAX / RULE_ERROR / RULE_RESIDUAL (a bool is
    the older use_max: False quad, True max). apgd_work: an APGDWork selects the accelerated projected gradient instead
    (solve_apgd: rule must be RULE_RESIDUAL; order, symmetric, blocks, kernel, relax unused); newton=True the
    semismooth Newton method (cdsim/newton.py, same conditions). bound (with dt): the overlap allowance [m] that
    a Gauss-Seidel solve stopping before max_it keeps every end-of-step overlap within (sweep.solve; inf: none;
    the APGD and Newton solves do not take one). anderson_work: an AndersonWork (cdsim/core/anderson.py) for
    Anderson acceleration of the Gauss-Seidel solve (not with RULE_ERROR), None for plain sweeps. reduction,
    res_floor [m/s], res_prev [m/s]: the reduction condition of a Gauss-Seidel solve and the non-growth clause of
    its "auto" setting (sweep.solve; reduction 0: off; res_prev inf: no clause). Returns
    (iterations, converged, the rule's last value).

    The variant reaches sweep.solve as argument TYPES (None or not: see there), so that numba compiles, and
    caches, only the sweeps this call runs: a 2D serial run never compiles the 3D, reference or parallel
    sweeps."""
    if apgd_work is not None or newton:
        if newton and int(rule) != sweep.RULE_RESIDUAL:
            raise ValueError("the Newton solve stops on the residual rule only")
        if int(rule) not in (sweep.RULE_RESIDUAL, sweep.RULE_FLOW):
            raise ValueError("the APGD solve stops on the residual or the flow rule only")
        if newton:
            from cdsim import newton as newton_solver

            return newton_solver.solve(n, C, v, w, inv_m, inv_I, cell, mu, tol, min_it, max_it)
        return solve_apgd(n, C, v, w, inv_m, inv_I, cell, mu, tol, min_it, max_it, apgd_work,
                          velocity=int(rule) == sweep.RULE_FLOW)
    d = v.shape[1]
    if kernel is None or kernel == SWEEP_KERNEL[d]:
        reference = None
    elif kernel == 0:
        reference = True
    else:
        raise ValueError(f"kernel {kernel!r}: a {d}D problem takes None, {SWEEP_KERNEL[d]} or 0 (the reference)")
    perm = np.zeros(0, np.int64) if order is None else order
    if blocks is None or blocks[1] <= 1:
        bstart, nblocks, part = None, 1, None
    else:
        bstart, nblocks, part = blocks
    if anderson_work is not None and int(rule) == sweep.RULE_ERROR:
        raise ValueError("Anderson acceleration does not take the error rule (its estimate assumes plain sweeps)")
    return sweep.solve(n, contact.DIM[d], reference, perm, True if symmetric else None, bstart, nblocks, part, C, v,
                       w, inv_m, inv_I, cell, mu, relax, tangential, tol, min_it, max_it, int(rule), float(dt),
                       float(bound), anderson_work, float(reduction), float(res_floor), float(res_prev))


class APGDWork:
    """The work space of solve_apgd for up to ``capacity`` contacts and n grains (lip: the Lipschitz estimate of
    the solve, reset at every solve so that a step depends on the state alone: a resumed run stays bitwise)."""

    def __init__(self, dim: int, capacity: int, n_grains: int):
        self.work = np.zeros((6, capacity, dim))
        self.dv = np.zeros((n_grains, dim))
        self.dw = np.zeros((n_grains, 3))
        self.lip = np.zeros(1)
        self.sd = np.zeros(capacity)

    def fits(self, capacity: int, n_grains: int) -> bool:
        return self.work.shape[1] >= capacity and self.dv.shape[0] == n_grains


def solve_apgd(n, C: Contacts, v, w, inv_m, inv_I, cell: CellBody, mu, tol, min_it, max_it, ws: APGDWork | None = None,
               s_every: int = 20, velocity: bool = False):
    """Accelerated projected gradient (cdsim/core/apgd.py) to a scaled natural-map residual < tol (velocity: to
    the flow rule's velocity residual < tol, a speed): mutates C.P, v, w and the cell like solve. ws: an APGDWork
    (one per Stepper; a fresh one when None). Returns (iterations, converged, the measure)."""
    d = v.shape[1]
    if ws is None or not ws.fits(max(n, 1), v.shape[0]):
        ws = APGDWork(d, max(n, 1), v.shape[0])
    ws.lip[0] = 0.0
    scratch = CellBody(np.zeros((d, d)), np.zeros((d, d)), np.full((d, d), np.inf), cell.comps, cell.mask,
                       float(cell.inv_mh))
    return apgd.solve(contact.DIM[d], n, C, v, w, inv_m, inv_I, cell, scratch, float(mu), float(tol), int(min_it),
                      int(max_it), ws.work, ws.dv, ws.dw, ws.lip, ws.sd, int(s_every), bool(velocity))


def contact_report(n, C: Contacts, mu, v, w, hdot, dt, M):
    """Residual, dissipation, overlaps and the impulse moment M (d, d) of the solved step (contact.contact_report)."""
    return contact.contact_report(contact.DIM[v.shape[1]], n, C, mu, v, w, hdot, dt, M)


def store_warm_start(n, C: Contacts, pairs: PairList) -> None:
    contact.store_warm_start(contact.DIM[pairs.P.shape[1]], n, C, pairs.P, pairs.tangent)


def integrate_positions(s, v, hinv_new, dt, wraps, image, disp, pairs: PairList) -> None:
    """s <- s + dt h(t+dt)^-1 v (seed eqs. 70-71, cdsim/core/integrate.py), wrapped; pair shifts follow."""
    if integrate.advance_positions(s, v, hinv_new, dt, wraps, image, disp):
        integrate.update_pair_shifts(pairs.n, pairs.pi, pairs.pj, pairs.shift, wraps)


class CorrectionWork:
    """The work space of position_correction, regrown with the contact capacity: the pseudo-impulses and the
    targets of the position problem, the pseudo-velocities vc (N, d), wc (N, 3) (unused: the normal-only sweep
    moves no rotation) and the pseudo cell velocity hdotc (d, d)."""

    def __init__(self, dim: int, capacity: int, n_grains: int):
        self.P = np.zeros((capacity, dim))
        self.target = np.zeros((capacity, dim))
        self.vc = np.zeros((n_grains, dim))
        self.wc = np.zeros((n_grains, 3))
        self.hdotc = np.zeros((dim, dim))

    def fits(self, capacity: int) -> bool:
        return self.P.shape[0] >= capacity


def position_correction(n, C: Contacts, v, hdot, dt, allowance, inv_m, inv_I, cell: CellBody, ws: CorrectionWork,
                        mu, max_it, tol=1e-4):
    """The split-impulse correction (cdsim/core/correction.py): ws.vc (N, d) and ws.hdotc (d, d), the
    pseudo-velocities that bring every end-of-step gap to >= -allowance, without changing v, w or hdot. The
    position problem is the step's frictionless problem from rest with the targets c' = -(g' + allowance)/dt,
    solved by the normal-only sweep to a residual of tol (the cell body of the step takes part). Returns
    (corrected contacts, sweeps, converged, smallest end gap after the correction, work of the contact impulses
    along it); (0, 0, True, inf, 0) and zero pseudo-velocities when no end gap is deeper than the allowance."""
    d = v.shape[1]
    dim = contact.DIM[d]
    ws.vc[:] = 0.0
    ws.hdotc[:] = 0.0
    n_corr = correction.correction_targets(dim, n, C, v, hdot, dt, allowance, ws.target)
    if n_corr == 0:
        return 0, 0, True, np.inf, 0.0
    ws.P[:n] = 0.0
    ws.wc[:] = 0.0
    Cc = C._replace(P=ws.P, target=ws.target)
    cellc = CellBody(ws.hdotc, np.zeros((d, d)), np.full((d, d), np.inf), cell.comps, cell.mask, cell.inv_mh)
    it, conv, _ = sweep.solve(n, dim, None, np.zeros(0, np.int64), None, None, 1, None, Cc, ws.vc, ws.wc, inv_m,
                              inv_I, cellc, mu, 1.0, mu != 0.0, tol, 1, max_it, sweep.RULE_RESIDUAL)
    gap, work = correction.correction_report(dim, n, C, v, ws.vc, hdot, ws.hdotc, dt, C.P)
    return n_corr, int(it), bool(conv), gap, work


def add_rows(a, b, out) -> None:
    correction.add_rows(a, b, out)


def remap(s, Tinv, wraps, pairs: PairList, image) -> None:
    """Modular remap h <- h T: s <- wrap(T^-1 s), image shifts and counters remapped (contacts unchanged)."""
    integrate.remap_reduced(s, Tinv, wraps)
    integrate.remap_pair_shifts(pairs.n, pairs.pi, pairs.pj, pairs.shift, Tinv, wraps)
    image[:] = (Tinv @ image.T).T + wraps


def remove_drift(v, mass) -> float:
    return integrate.remove_drift(v, mass)


def velocity_jump(v1, w1, v0, w0, mass, inertia) -> float:
    return integrate.delta_kinetic(v1, w1, v0, w0, mass, inertia)
