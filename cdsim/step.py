"""One Contact Dynamics time step in a periodic, dynamic cell.

    1. cell rates: strain-controlled hdot imposed; stress-controlled hdot predicted from the kinetic
       moment and the target (the contact part is added inside the sweep, step 5)
    2. free velocities v - dt L v (seed eq. 57 in the fluctuating frame; no bulk force, seed §3.2)
    3. neighbour list rebuilt when its bound says so; narrow phase -> active contacts (gap < alert),
       warm start from the previous step's impulses of the same (i, j, shift) pair
    4. local Delassus blocks (diagonal for disks) and the contact targets (restitution / predicted gap)
    5. nonlinear Gauss-Seidel with the cell as one more body (seed §4)
    6. h and s advanced from the end-of-step velocities (explicit positions, cdsim/core/integrate.py)
    7. modular remap when a tilt passes 1/2 (contact set and impulses carried over exactly)
    8. observables: stress (seed eq. 55 with its kinetic part), energy terms, overlap, coordination

Everything per particle or per contact runs in numba kernels (cdsim/core); this module only passes
arrays and does d x d algebra.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cdsim.cell import integer_inverse, inverse, remap_matrix, volume
from cdsim.config import Case
from cdsim.control import CellControl
from cdsim.core import cd2d
from cdsim.core.integrate import (
    advance_positions,
    delta_kinetic,
    free_velocity,
    kinetic_sums,
    remap_pair_shifts,
    remap_reduced,
    remove_drift,
    update_pair_shifts,
)
from cdsim.detect import Detector, unlisted_gap_bound
from cdsim.state import Energy, SimState, grain_volume

#: floor of the automatic alert distance, as a fraction of the mean radius
ALERT_FLOOR = 0.1
#: automatic alert = max(floor, ALERT_SPEED_FACTOR * dt * (largest relative speed estimate))
ALERT_SPEED_FACTOR = 3.0
#: automatic Verlet skin as a fraction of the mean radius
AUTO_MARGIN = 0.5


@dataclass
class StepReport:
    """What one step measured. sigma is the full (non-symmetrised) internal stress [Pa] of the step."""

    iterations: int
    converged: bool
    criterion: float
    residual: float          # rms natural-map residual / mean normal impulse
    residual_max: float      # largest natural-map residual / mean normal impulse
    n_active: int            # contacts in the solver (gap < alert)
    n_contacts: int          # force-bearing contacts (Pn > 0)
    n_sliding: int
    n_impacting: int
    coordination: float      # 2 n_contacts / N
    max_overlap: float       # largest overlap at the end of the step [m] (>= 0)
    sigma: np.ndarray        # (d, d)
    kinetic_energy: float    # fluctuating translational + rotational, end of step
    translational_energy: float
    cell_kinetic_energy: float
    energy: Energy           # this step's work and dissipation terms
    rebuilt: bool
    remapped: bool
    rate_limited: bool
    alert: float
    drift: float             # centre-of-mass velocity removed after the solve (round-off only) [m/s]


class Stepper:
    """Holds the per-case parameters and the solver's work arrays; ``step(state)`` advances one dt."""

    def __init__(self, case: Case, state: SimState):
        if case.dim != 2:
            raise NotImplementedError("only 2D kernels are available")
        self.case = case
        self.dim = case.dim
        self.mu = float(case.contact.friction)
        self.e_n = float(case.contact.restitution_normal)
        self.e_t = float(case.contact.restitution_tangential)
        sv = case.solver
        self.tol = float(sv.tolerance)
        self.min_it = int(sv.min_iterations)
        self.max_it = int(sv.max_iterations)
        self.use_max = sv.criterion == "max"
        self.relax = float(sv.relaxation)
        # threads (solver.threads, docs/performance.md): > 1 selects the block-parallel sweep and detection;
        # the default is the serial forward sweep of the Verlet order
        self.threads = int(sv.threads)
        if self.threads > 1:
            import numba

            numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
        # a frictionless scene runs the normal-only sweep (no u_t, W_tt, rotation): set False to measure it
        self.skip_tangential = self.mu == 0.0
        # benchmark instrumentation: wall time of the phases of the last step (detection, narrow phase,
        # solve, rest) [s], and with stats=True the warm-start counts of the last step
        self.stats = False
        self.last_times = (0.0, 0.0, 0.0, 0.0)
        self.n_warm = 0
        self.n_warm_hit = 0
        rmean = float(state.radius.mean())
        det = case.detection
        self.margin = AUTO_MARGIN * rmean if det.margin == "auto" else float(det.margin)
        self.alert_fixed = None if det.alert == "auto" else float(det.alert)
        self.alert_floor = ALERT_FLOOR * rmean
        # the tolerance-induced overlap error per step grows with the tolerance: an allowance below it makes
        # the pull-back fire every step and keeps a packing at rest jittering (docs/accuracy.md)
        allowance = max(1e-4, self.tol) if sv.overlap_tolerance == "auto" else float(sv.overlap_tolerance)
        self.overlap_tol = allowance * 2.0 * rmean
        self.detector = Detector(self.dim, state.n, threads=self.threads)
        self.inv_mass = state.inv_mass
        self.inv_inertia = state.inv_inertia
        self.vol_grains = float(grain_volume(state.radius, self.dim).sum())
        n = state.n
        self.v_free = np.zeros_like(state.v)
        self.w_free = np.zeros_like(state.w)
        self.wraps = np.zeros((n, self.dim), np.int64)
        self.perm = np.zeros(0, np.int64)
        self.bstart = np.zeros(self.threads + 2, np.int64)
        self.part = np.zeros((self.threads, 4))
        self._alloc(max(16, 3 * n))
        self.control: CellControl | None = None
        self.dt = float(case.simulation.dt)

    def _alloc(self, cap: int) -> None:
        self.cap = cap
        f = lambda: np.zeros(cap)  # noqa: E731
        self.k_pair = np.zeros(cap, np.int64)
        self.ci = np.zeros(cap, np.int32)
        self.cj = np.zeros(cap, np.int32)
        (self.nx, self.ny, self.dsx, self.dsy, self.lx, self.ly, self.gap, self.rci, self.rcj, self.wn,
         self.wt, self.cn, self.ct, self.Pn, self.Pt, self.Jxx, self.Jxy, self.Jyy) = (f() for _ in range(18))
        if self.threads > 1:
            self.perm = np.zeros(cap, np.int64)

    def set_stage(self, control: CellControl, dt: float) -> None:
        self.control = control
        self.dt = float(dt)

    # ------------------------------------------------------------------ the step
    def step(self, st: SimState) -> StepReport:
        t_start = time.perf_counter()
        ctl = self.control
        dt = self.dt
        d = self.dim
        h = st.h
        hinv = inverse(h)
        V = volume(h)
        pairs = st.pairs
        # warm start was stored as impulses of the previous dt: keep the force, rescale the impulse
        if st.dt_prev > 0.0 and st.dt_prev != dt and pairs.n:
            pairs.Pn[:pairs.n] *= dt / st.dt_prev
            pairs.Pt[:pairs.n] *= dt / st.dt_prev
        K0 = np.zeros((d, d))
        ke_t0, ke_r0, _, vmax = kinetic_sums(st.v, st.w, st.mass, st.inertia, K0)
        hdot0 = st.hdot
        L0 = hdot0 @ hinv
        # ---- alert distance and neighbour list
        rmax = float(st.radius.max())
        if self.alert_fixed is not None:
            alert = self.alert_fixed
        else:
            vrel = 2.0 * vmax + np.linalg.norm(L0) * 2.0 * rmax
            alert = max(self.alert_floor, ALERT_SPEED_FACTOR * dt * vrel)
        margin = max(self.margin, 2.0 * alert)
        rebuilt = False
        if pairs.n == 0 and pairs.margin == 0.0 or unlisted_gap_bound(st) < alert or margin > pairs.margin * 1.5:
            self.detector.rebuild(st, margin)
            pairs = st.pairs
            rebuilt = True
        if pairs.n > self.cap:
            self._alloc(int(pairs.n * 1.3) + 16)
        t_det = time.perf_counter()
        # ---- cell: strain-controlled rates imposed, stress-controlled predicted (explicit kinetic part)
        cell_on = ctl.any_stress
        hdot_raw = ctl.free_hdot(hdot0, K0, V, h, hinv, dt)
        hbound = ctl.bounds(h)
        hdot = np.zeros((d, d))  # set from hdot_raw once the warm start is applied (nothing reads it before)
        inv_mh = 1.0 / ctl.mass if cell_on else 0.0
        # ---- narrow phase and local problems (left velocities with the start-of-step hdot)
        n_act, min_gap0, n_imp = cd2d.narrow_prepare_2d(
            pairs.n, pairs.pi, pairs.pj, pairs.shift, st.s, st.v, st.w, st.radius, self.inv_mass,
            self.inv_inertia, h, hinv, hdot0, dt, alert, self.overlap_tol, self.e_n, self.e_t, self.mu, pairs.Pn,
            pairs.Pt, cell_on, ctl.mask, inv_mh, self.k_pair, self.ci, self.cj, self.nx, self.ny, self.dsx,
            self.dsy, self.lx, self.ly, self.gap, self.rci, self.rcj, self.wn, self.wt, self.cn, self.ct,
            self.Pn, self.Pt, self.Jxx, self.Jxy, self.Jyy)
        # ---- free velocities, then the warm start applied as impulses
        free_velocity(st.v, L0, dt)
        self.v_free[:] = st.v
        self.w_free[:] = st.w
        cd2d.apply_impulses_2d(n_act, self.ci, self.cj, self.nx, self.ny, self.rci, self.rcj, self.Pn,
                               self.Pt, st.v, st.w, self.inv_mass, self.inv_inertia, cell_on, self.Jxx,
                               self.Jxy, self.Jyy, inv_mh, hdot_raw)
        cd2d.clip_cell_rate(hdot, hdot_raw, hbound)
        if self.stats:
            warm = self.Pn[:n_act] > 0.0
            self.n_warm = int(np.count_nonzero(warm))
        t_narrow = time.perf_counter()
        # ---- nonlinear Gauss-Seidel
        iters, conv, crit = self._solve(st, n_act, hdot, hdot_raw, hbound, cell_on, inv_mh)
        t_solve = time.perf_counter()
        if self.stats:
            self.n_warm_hit = int(np.count_nonzero(warm & (self.Pn[:n_act] > 0.0)))
        rate_limited = bool(cd2d.clip_cell_rate(hdot, hdot_raw, hbound))
        # ---- report of the solved step
        Mc = np.zeros((d, d))
        (res_sq, res_max, sum_pn, n_pos, sum_pu, d_fric, min_end_gap, n_slide) = cd2d.contact_report_2d(
            n_act, self.ci, self.cj, self.nx, self.ny, self.dsx, self.dsy, self.lx, self.ly, self.gap,
            self.rci, self.rcj, self.wn, self.wt, self.cn, self.ct, self.Pn, self.Pt, self.mu, st.v, st.w,
            hdot, dt, Mc)
        cd2d.store_warm_start(n_act, self.k_pair, self.Pn, self.Pt, pairs.Pn, pairs.Pt)
        mean_pn = sum_pn / n_pos if n_pos else 0.0
        if mean_pn > 0.0:
            residual = float(np.sqrt(res_sq / n_pos) / mean_pn)
            residual_max = float(res_max / mean_pn)
        else:
            residual = 0.0 if res_sq == 0.0 else float("inf")
            residual_max = residual
        # ---- energy terms of this step (README, "Energy bookkeeping"; cdsim/control.py)
        jump = delta_kinetic(st.v, st.w, self.v_free, self.w_free, st.mass, st.inertia)
        d_total = -sum_pu + jump
        M_int = Mc / dt + K0
        e = Energy(
            work_stress=ctl.stress_work(hdot, V, hinv, dt),
            work_strain=ctl.strain_work(hdot, M_int, hinv, dt),
            dissipation_friction=d_fric,
            dissipation_inelastic=d_total - d_fric,
            # implicit Euler of the cell, 1/2 m_h |hdot - hdot0|^2, plus the work of the rate bound: the clip
            # removes the impulse m_h (hdot_raw - hdot) from the cell, a constraint force whose work over the
            # step is -m_h (hdot_raw - hdot) : hdot (>= 0 removed, since the clip only shrinks |hdot|)
            dissipation_cell=(ctl.mass * sum(0.5 * (hdot[k, l] - hdot0[k, l]) ** 2
                                             + (hdot_raw[k, l] - hdot[k, l]) * hdot[k, l]
                                             for k, l in ctl.stress_comps) if cell_on else 0.0),
        )
        # ---- co-moving frame, then positions
        drift = remove_drift(st.v, st.mass)
        h_new = h + dt * hdot
        hinv_new = inverse(h_new)
        if advance_positions(st.s, st.v, hinv_new, dt, self.wraps, st.image, st.disp):
            update_pair_shifts(pairs.n, pairs.pi, pairs.pj, pairs.shift, self.wraps)
        remapped = False
        if self.case.cell.remap:
            T = remap_matrix(h_new)
            if T is not None:
                remapped = True
                Tinv = integer_inverse(T)
                h_new = h_new @ T
                hdot = hdot @ T
                remap_reduced(st.s, Tinv, self.wraps)
                remap_pair_shifts(pairs.n, pairs.pi, pairs.pj, pairs.shift, Tinv, self.wraps)
                st.image[:] = (Tinv @ st.image.T).T + self.wraps
                st.T_acc = st.T_acc @ T
                st.h_ref = st.h_ref @ T
                st.n_remaps += 1
        st.h = np.triu(h_new)
        st.hdot = np.triu(hdot)
        st.time += dt
        st.stage_time += dt
        st.step += 1
        st.stage_step += 1
        st.dt_prev = dt
        st.energy_run.add(e)
        st.energy_stage.add(e)
        # ---- observables
        sigma = M_int / V
        K1 = np.zeros((d, d))
        ke_t1, ke_r1, _, _ = kinetic_sums(st.v, st.w, st.mass, st.inertia, K1)
        t_end = time.perf_counter()
        self.last_times = (t_det - t_start, t_narrow - t_det, t_solve - t_narrow, t_end - t_solve)
        return StepReport(
            iterations=int(iters), converged=bool(conv), criterion=float(crit), residual=residual,
            residual_max=residual_max, n_active=int(n_act), n_contacts=int(n_pos), n_sliding=int(n_slide),
            n_impacting=int(n_imp), coordination=2.0 * n_pos / st.n,
            max_overlap=float(max(0.0, -min_end_gap)) if n_act else 0.0, sigma=sigma,
            kinetic_energy=float(ke_t1 + ke_r1), translational_energy=float(ke_t1),
            cell_kinetic_energy=ctl.cell_kinetic_energy(st.hdot),
            energy=e, rebuilt=rebuilt, remapped=remapped, rate_limited=rate_limited, alert=float(alert),
            drift=float(drift),
        )

    def _solve(self, st: SimState, n_act: int, hdot, hdot_raw, hbound, cell_on: bool, inv_mh: float):
        """The NLGS solve of step 5 with the selected variant; returns (iterations, converged, criterion)."""
        args = (self.ci, self.cj, self.nx, self.ny, self.dsx, self.dsy, self.rci, self.rcj, self.wn, self.wt,
                self.cn, self.ct, self.Pn, self.Pt, self.mu, st.v, st.w, self.inv_mass, self.inv_inertia)
        if self.threads > 1 and not cell_on:
            # exact GS sweeps, strips of grains swept concurrently (the cell body, when on, would couple them)
            cd2d.strip_blocks_2d(n_act, self.ci, self.cj, st.s, self.threads, self.perm, self.bstart)
            return cd2d.nlgs_solve_blocks_2d(n_act, self.perm, self.bstart, self.threads, self.part, *args, hdot,
                                             hdot_raw, hbound, self.relax, self.tol, self.min_it, self.max_it,
                                             self.use_max)
        return cd2d.nlgs_solve_2d_auto(n_act, *args, hdot, hdot_raw, hbound, cell_on, self.Jxx, self.Jxy,
                                       self.Jyy, inv_mh, self.relax, self.tol, self.min_it, self.max_it,
                                       self.use_max, self.skip_tangential)

    def packing_fraction(self, st: SimState) -> float:
        return self.vol_grains / volume(st.h)
