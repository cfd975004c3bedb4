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

Everything per particle or per contact runs in numba kernels (cdsim/core) called through the phase functions
of a backend (cdsim/phases.py, the CPU one by default); this module only sequences them and does d x d
algebra. The same code runs disks (d = 2) and spheres (d = 3): d is read from the arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdsim import phases as cpu_phases
from cdsim.cell import integer_inverse, inverse, remap_matrix, volume
from cdsim.config import Case
from cdsim.control import CellControl
from cdsim.core import anderson
from cdsim.core.cellbody import clip_cell_rate
from cdsim.core.contact import DIM, PULL_BACK_FRACTION, velocity_residual_rms
from cdsim.core.sweep import RULES, strip_blocks
from cdsim.detect import Detector, unlisted_gap_bound
from cdsim.state import Contacts, Energy, SimState, grain_volume
from cdsim.walls import WallControl, layer_volume, wall_area

#: floor of the automatic alert distance, as a fraction of the mean radius
ALERT_FLOOR = 0.1
#: automatic alert = max(floor, ALERT_SPEED_FACTOR * dt * (largest relative speed estimate))
ALERT_SPEED_FACTOR = 3.0
#: automatic Verlet skin as a fraction of the mean radius
AUTO_MARGIN = 0.5
#: the flow rule's speed scale at rest: the speed of a mean grain whose translational kinetic energy is the
#: equilibrium threshold of until.equilibrium (its default kinetic_tolerance, 1e-6 p <d>^d)
FLOW_REST_KINETIC = 1.0e-6
#: the reduction condition's floor (solver.reduction, sweep.solve): a solve whose residual velocity is within the
#: flow rule's bound at this tolerance needs no further reduction (the level at which the flow rule keeps a packing
#: at rest: docs/solver.md, "At rest")
REDUCTION_FLOOR_FLOW = 1.0e-4
#: solver.reduction = "auto" (the default): this reduction in a stage that imposes no motion (every strain-controlled
#: cell component at rate 0, no wall moved at an imposed velocity: compressions, holds, settling), where a packing
#: must come to rest and the warm-started error otherwise grows from step to step; none in a driven stage (a
#: shear), where the error does not build up and the condition costs what a tighter tolerance costs
#: (docs/solver.md, "The reduction condition"). The error stays bounded when the reduction times the growth of
#: the residual from one step's end to the next step's warm start is below 1: that growth is ~2 with friction
#: (AUTO_REDUCTION) and 16-33 without (measured at rest, 10^3 disks), hence the frictionless value
AUTO_REDUCTION = 0.1
AUTO_REDUCTION_FRICTIONLESS = 0.03
#: the non-growth clause (solver.non_growth; sweep.solve res_prev): a solve's residual velocity also at most the
#: previous solve's end residual (never below min(sweep.REDUCTION_MIN, reduction) x the warm start's), while the
#: grains' fluctuating kinetic energy is within this factor of the rest threshold (FLOW_REST_KINETIC p <d>^d per
#: grain). The growth of the residual from one step's end to the next warm start rises with the time step: ~10 at
#: 0.2 t_i, ~15 at 0.5 t_i with friction (10^3 disks), so 0.1 alone lets a packing at rest consolidate once the time
#: step is raised (docs/solver.md, "The non-growth clause": why it is not part of "auto")
NON_GROWTH_KINETIC = 10.0


def flow_bound(tau: float, n: int, C: Contacts, ke_t: float, mass: np.ndarray, L: np.ndarray, d_mean: float,
               V: float, dt: float) -> float:
    """The flow rule's bound on the step's residual velocity (solver.criterion = "flow", docs/solver.md): the
    rms over the contacts of the natural-map residual in velocity units (contact.velocity_residual_rms: each
    contact's residual impulse times its W, the relative-velocity error it leaves) must be <= tau * v_ref,
    v_ref the fastest of the flow's speeds at the start of the step:
      the grains' rms fluctuating speed sqrt(2 KE_t / M),
      the cell's deformation over one mean diameter |L| <d> (L = hdot h^-1, Frobenius norm),
      the speed at rest: sqrt(2 FLOW_REST_KINETIC p <d>^d / <m>), p the pressure of the warm-start impulses
      of the n active contacts (their normal virial sum P_n |l| / (d V dt): from the state alone, so that a
      resumed run stays bitwise).
    A contact's velocity error is then a fraction tau of how fast things move, and at rest a fraction tau of
    the equilibrium threshold's speed: a packing at rest does not creep (docs/solver.md, "At rest"); per
    contact, so that light grains (small effective masses) are held to the same speed as heavy ones."""
    return tau * max(flow_speeds(n, C, ke_t, mass, L, d_mean, V, dt))


def flow_speeds(n: int, C: Contacts, ke_t: float, mass: np.ndarray, L: np.ndarray, d_mean: float, V: float,
                dt: float) -> tuple[float, float, float]:
    """(v_fluct, v_strain, v_rest) of flow_bound (all 0 without contacts)."""
    if n == 0:
        return 0.0, 0.0, 0.0
    d = L.shape[0]
    v_fluct = float(np.sqrt(2.0 * ke_t / mass.sum()))
    v_strain = float(np.linalg.norm(L)) * d_mean
    pn = C.P[:n, 0]
    p_warm = float(np.dot(pn, C.gap[:n] + C.ri[:n] + C.rj[:n])) / (d * V * dt)
    v_rest = float(np.sqrt(2.0 * FLOW_REST_KINETIC * max(p_warm, 0.0) * d_mean ** d / mass.mean()))
    return v_fluct, v_strain, v_rest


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
    # walls (cases with [walls]): the force per unit area each wall exerts on the layer (2, d) [Pa], world axes
    # (wall_traction[w, d-1] > 0: pushes along +axis), and the number of grain centres found beyond a wall
    wall_traction: np.ndarray | None = None
    wall_crossings: int = 0


class Stepper:
    """Holds the per-case parameters and the solver's work arrays; ``step(state)`` advances one dt.

    backend: the module of phase functions (cdsim/phases.py by default); benchmarks pass a wrapper that
    times them.
    """

    def __init__(self, case: Case, state: SimState, backend=cpu_phases):
        self.case = case
        self.dim = case.dim
        self.backend = backend
        self.mu = float(case.contact.friction)
        self.e_n = float(case.contact.restitution_normal)
        self.e_t = float(case.contact.restitution_tangential)
        sv = case.solver
        self.d_mean = 2.0 * float(state.radius.mean())
        # threads (solver.threads, docs/performance.md): > 1 selects the block-parallel sweep and detection;
        # the default is the serial forward sweep of the Verlet order
        self.threads = int(sv.threads)
        if self.threads > 1:
            import numba

            numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
        # a frictionless scene runs the normal-only sweep (no u_t, W_tt, rotation)
        self.tangential = self.mu != 0.0
        rmean = float(state.radius.mean())
        det = case.detection
        self.margin = AUTO_MARGIN * rmean if det.margin == "auto" else float(det.margin)
        self.alert_fixed = None if det.alert == "auto" else float(det.alert)
        self.alert_floor = ALERT_FLOOR * rmean
        self.v_shape = state.v.shape
        # the stage's controls (set_stage); before one, "auto" settings have no stage to judge (stage_reduction)
        self.control: CellControl | None = None
        self.wall_control: WallControl | None = None
        self.configure_solver(sv)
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
        self.contacts = Contacts.allocate(self.dim, max(16, 3 * n), False)
        self.apgd_work = None   # cpu_phases.APGDWork, sized with the contact capacity (method apgd)
        self.anderson_work = None   # anderson.AndersonWork, sized with the contact capacity (acceleration)
        self.dt = float(case.simulation.dt)
        # gravity (simulation.gravity, cases with walls only): a kick dt g of the free velocities
        g = case.simulation.gravity
        self.gravity = None if g is None else np.array(g, float)
        # walls (cdsim/walls.py): the solve runs on arrays that hold the grains then the two walls as bodies
        # N, N + 1, with a per-axis inverse mass and a per-contact friction coefficient (core/bodies.py); a scene
        # without walls solves on the state's own arrays, with the kernels it always ran
        self.walls_on = case.walls is not None
        # the mobile grains: all of them, but rough walls' glued grains, the last ones (cdsim/walls.py); glued
        # grains are immovable in the narrow phase's W and become their wall's body in the solve
        self.nm = n if state.walls is None else int(state.walls.n_mobile)
        self.glued = self.nm < n
        if self.glued:
            self.inv_mass[self.nm:] = 0.0
            self.inv_inertia[self.nm:] = 0.0
        if self.walls_on:
            self.mu_wall = float(self.mu if case.walls.friction is None else case.walls.friction)
            self.tangential = self.mu != 0.0 or self.mu_wall != 0.0
            self.v_ext = np.zeros((n + 2, self.dim))
            self.w_ext = np.zeros((n + 2, 3))
            self.inv_m_ext = np.zeros((n + 2, self.dim))
            self.inv_m_ext[:n] = self.inv_mass[:, None]
            self.inv_I_ext = np.zeros(n + 2)
            self.inv_I_ext[:n] = self.inv_inertia
            self.mu_contacts = np.zeros(self.contacts.capacity)
            self.wall_imp = np.zeros((2, self.dim))

    def _ensure_capacity(self, n_pairs: int, with_cell: bool) -> None:
        C = self.contacts
        if n_pairs > C.capacity:
            C = Contacts.allocate(self.dim, int(n_pairs * 1.3) + 16, with_cell)
        elif with_cell and C.J.shape[0] < C.capacity:
            C = C._replace(J=np.zeros((C.capacity, self.dim, self.dim)))
        self.contacts = C
        if self.walls_on and self.mu_contacts.shape[0] < C.capacity:
            self.mu_contacts = np.zeros(C.capacity)
        if self.threads > 1 and self.perm.shape[0] < C.capacity:
            self.perm = np.zeros(C.capacity, np.int64)

    def configure_solver(self, sv) -> None:
        """Take the stopping rule, tolerance, iteration limits, method and overlap settings of a [solver] table
        (config.Solver: the case's, or a stage's merge, Case.stage_solver). solver.threads is the case's only:
        it sizes the detector and the strip arrays."""
        self.tol = float(sv.tolerance)
        self.min_it = int(sv.min_iterations)
        self.max_it = int(sv.max_iterations)
        self.rule = RULES[sv.stopping_rule]
        self.flow_rule = sv.stopping_rule == "flow"
        self.step_tolerance = self.tol   # the bound the last solve stopped on (flow: flow_bound's, a speed)
        self.method = sv.method
        self.relax = float(sv.relaxation)
        self.accelerate = sv.acceleration == "anderson"
        # the reduction condition (solver.reduction; Gauss-Seidel only: sweep.solve), "auto" resolved per stage
        # (stage_reduction), its floor set per step
        self.reduction_setting = sv.reduction if sv.method == "nlgs" else 0.0
        self.non_growth = bool(sv.non_growth) and sv.method == "nlgs"
        self.resolve_reduction()
        self.res_floor = 0.0
        rmean = 0.5 * self.d_mean
        # The allowance is a bound: no end-of-step overlap passes it once a solve stops before max_iterations (the
        # solve sweeps on until none does, sweep.solve's bound). The pull-back starts, and aims, at
        # PULL_BACK_FRACTION of it, so that every contact of a solution that meets the stopping rule keeps room
        # below the bound. The auto pull-back level follows the tolerance (the overlap error per step grows with
        # it, and a level below it fires the pull-back every step and keeps a packing at rest jittering:
        # docs/accuracy.md); the flow rule's tolerance is a ratio of speeds, its auto level the floor 1e-4.
        auto = (1e-4 if self.flow_rule else max(1e-4, self.tol)) / PULL_BACK_FRACTION
        allowance = auto if sv.overlap_tolerance == "auto" else float(sv.overlap_tolerance)
        self.overlap_tol = PULL_BACK_FRACTION * allowance * 2.0 * rmean
        # the overlap deeper than the pull-back level is removed by the contact law's velocity target (velocity)
        # or by the split-impulse position correction after the solve (position: the law only keeps overlaps from
        # growing, an infinite level for the velocity target, and no bound on the solve; cdsim/core/correction.py).
        # An allowance of 0 pulls overlaps back to contact and leaves no room for a bound.
        self.position_correction = sv.overlap_correction == "position"
        self.velocity_allowance = np.inf if self.position_correction else self.overlap_tol
        self.overlap_bound = (np.inf if self.position_correction or allowance == 0.0
                              else allowance * 2.0 * rmean)
        self.corr_work = None
        self.v_pos = np.zeros(self.v_shape) if self.position_correction else None

    def _anderson(self, C: Contacts, v: np.ndarray):
        """The Anderson work space for this step's solve (solver.acceleration = "anderson"), None without."""
        if not self.accelerate:
            return None
        nc = self.dim if self.tangential else 1
        if not anderson.fits(self.anderson_work, C.capacity, nc, v.shape[0], self.dim):
            self.anderson_work = anderson.anderson_work(C.capacity, nc, v.shape[0], self.dim)
        return self.anderson_work

    def set_stage(self, control: CellControl, dt: float, walls: WallControl | None = None, solver=None) -> None:
        """Enter a stage: its cell control, time step, wall control and (solver: a config.Solver, the stage's
        Case.stage_solver) its solver settings; without solver the settings stay as they are."""
        self.control = control
        self.dt = float(dt)
        self.wall_control = walls
        if self.walls_on and walls is None:
            raise ValueError("a case with walls needs the stage's WallControl")
        if solver is not None:
            self.configure_solver(solver)   # resolves the reduction for this stage's controls
        else:
            self.resolve_reduction()

    def resolve_reduction(self) -> None:
        """self.reduction (stage_reduction) and self.reduction_adaptive: whether the non-growth clause
        (solver.non_growth, sweep.solve res_prev) applies: only where the stage's solves take a reduction."""
        self.reduction = self.stage_reduction()
        self.reduction_adaptive = self.non_growth and self.reduction > 0.0

    def stage_reduction(self) -> float:
        """The reduction condition this stage's solves take: solver.reduction as given, or for "auto"
        AUTO_REDUCTION (AUTO_REDUCTION_FRICTIONLESS for frictionless grains) when the stage imposes no motion (no
        strain-controlled cell component at a nonzero rate, no wall at a nonzero imposed velocity) and 0 when it
        does, or before any stage is set."""
        setting = self.reduction_setting
        if setting != "auto":
            return float(setting)
        control, walls = self.control, self.wall_control
        if control is None:
            return 0.0
        driven = control.imposes_motion or (walls is not None and walls.imposes_motion)
        if driven:
            return 0.0
        return AUTO_REDUCTION if self.tangential else AUTO_REDUCTION_FRICTIONLESS

    def volume(self, st: SimState) -> float:
        """The volume the stress and the packing fraction refer to: the cell's, or the layer between the walls."""
        return layer_volume(st.h, st.walls) if self.walls_on else volume(st.h)

    # ------------------------------------------------------------------ the step
    def step(self, st: SimState) -> StepReport:
        B = self.backend
        ctl = self.control
        dt = self.dt
        d = self.dim
        h = st.h
        hinv = inverse(h)
        V = self.volume(st)
        pairs = st.pairs
        # warm start was stored as impulses of the previous dt: keep the force, rescale the impulse
        if st.dt_prev > 0.0 and st.dt_prev != dt and pairs.n:
            pairs.P[:pairs.n] *= dt / st.dt_prev
        K0 = np.zeros((d, d))
        nm = self.nm
        ke_t0, ke_r0, _, vmax = B.kinetic(st.v[:nm], st.w[:nm], st.mass[:nm], st.inertia[:nm], K0)
        if self.walls_on:
            # the alert distance bounds relative speeds: with walls the centre of mass moves (gravity, a wall
            # dragging the layer) and the walls move, so the speeds against a wall add those to the fluctuation
            v_com = float(np.linalg.norm(st.mass[:nm] @ st.v[:nm])) / float(st.mass[:nm].sum())
            vmax = vmax + v_com + float(np.linalg.norm(st.walls.vel, axis=1).max())
        hdot0 = st.hdot
        L0 = hdot0 @ hinv
        # ---- 3. alert distance and neighbour list
        rmax = float(st.radius.max())
        if self.alert_fixed is not None:
            alert = self.alert_fixed
        else:
            vrel = 2.0 * vmax + np.linalg.norm(L0) * 2.0 * rmax
            alert = max(self.alert_floor, ALERT_SPEED_FACTOR * dt * vrel)
        margin = max(self.margin, 2.0 * alert)
        # the cell must stay 2 largest diameters (4 rmax) + margin wide (detect.min_width_required): when a fast
        # collapse makes the speed-driven margin larger than the cell allows, use the room there is (more rebuilds)
        # rather than stopping, as long as it still covers the alert distance (docs/hard-cases.md, finding 9)
        if margin > self.margin:  # only a speed-driven margin can outgrow the cell; rmax from above
            room = 1.0 / float(np.sqrt((hinv * hinv).sum(axis=1)).max()) - 4.0 * rmax
            if margin > 0.999 * room > alert:
                margin = 0.999 * room  # (0.999: the width test of the rebuild must pass despite round-off)
        rebuilt = False
        if pairs.n == 0 and pairs.margin == 0.0 or unlisted_gap_bound(st) < alert or margin > pairs.margin * 1.5:
            self.detector.rebuild(st, margin)
            pairs = st.pairs
            rebuilt = True
        # ---- 1. cell: strain-controlled rates imposed, stress-controlled predicted (explicit kinetic part)
        cell_on = ctl.any_stress
        self._ensure_capacity(pairs.n + (2 * st.n if self.walls_on else 0), cell_on)
        C = self.contacts
        cell = ctl.body(ctl.free_hdot(hdot0, K0, V, h, hinv, dt), ctl.bounds(h))
        # ---- narrow phase and local problems (left velocities with the start-of-step hdot)
        n_act, min_gap0, n_imp = B.narrow_phase(pairs, C, st.s, st.v, st.w, st.radius, self.inv_mass,
                                                self.inv_inertia, h, hinv, hdot0, dt, alert,
                                                self.velocity_allowance,
                                                self.e_n, self.e_t, self.mu, cell)
        ws = st.walls
        if self.walls_on:
            # the walls as bodies N, N + 1 of the solve, with their start-of-step velocities (left velocities)
            N = st.n
            wc = self.wall_control
            self.v_ext[:N] = st.v
            self.v_ext[N:] = ws.vel
            self.w_ext[:N] = st.w
            self.inv_m_ext[N:] = wc.inv_mass(ws.mass)
        if self.glued:
            n_act = B.glue_contacts(n_act, nm, st.n, ws.glued_wall, C, cell_on, self.inv_m_ext)
        n_grain_contacts = n_act
        if self.walls_on:
            self.mu_contacts[:n_act] = self.mu
            n_w, min_gap_w, n_imp_w = B.wall_narrow_phase(
                n_act, C, st.s, self.v_ext, self.w_ext, st.radius, self.inv_m_ext, self.inv_I_ext, h, hdot0, ws.pos,
                ws.P, dt, alert, self.velocity_allowance, self.e_n, self.e_t, self.mu_wall, self.mu_contacts, cell_on)
            n_act += n_w
            n_imp += n_imp_w
            min_gap0 = min(min_gap0, min_gap_w)
        # ---- 2. free velocities (and gravity's kick), then the warm start applied as impulses
        B.free_velocities(st.v, L0, dt)
        ke_kick = 0.0
        if self.gravity is not None:
            vm = st.v[:nm]
            ke_before = 0.5 * float(np.dot(st.mass[:nm], np.einsum("ij,ij->i", vm, vm)))
            vm += dt * self.gravity
            ke_kick = 0.5 * float(np.dot(st.mass[:nm], np.einsum("ij,ij->i", vm, vm))) - ke_before
        self.v_free[:] = st.v
        self.w_free[:] = st.w
        if self.walls_on:
            self.v_ext[:N] = st.v
            self.v_ext[N:] = wc.free_velocity(ws.vel, ws.mass, wall_area(h), dt)
            sv, sw, s_im, s_iI, s_mu = self.v_ext, self.w_ext, self.inv_m_ext, self.inv_I_ext, self.mu_contacts
        else:
            sv, sw, s_im, s_iI, s_mu = st.v, st.w, self.inv_mass, self.inv_inertia, self.mu
        # the flow rule's bound for this step, from the warm start (before it is applied: the same numbers
        # after a resume)
        # (the flow speeds once for both the flow rule's bound and the reduction's floor: flow_bound's product)
        speeds = (flow_speeds(n_act, C, ke_t0, st.mass[:nm], L0, self.d_mean, V, dt)
                  if self.flow_rule or self.reduction > 0.0 else None)
        tol = self.tol * max(speeds) if self.flow_rule else self.tol
        self.step_tolerance = tol
        res_prev = np.inf
        if self.reduction > 0.0:
            self.res_floor = REDUCTION_FLOOR_FLOW * max(speeds)
            # the non-growth clause (solver.non_growth) near rest only (the grains' fluctuating kinetic energy
            # within NON_GROWTH_KINETIC x the rest threshold): in a flowing packing the residual may grow with the flow
            if self.reduction_adaptive and speeds[0] ** 2 <= NON_GROWTH_KINETIC * speeds[2] ** 2:
                res_prev = st.res_prev
        else:
            self.res_floor = 0.0
        B.warm_start(n_act, C, sv, sw, s_im, s_iI, cell)
        # ---- 5. nonlinear Gauss-Seidel, the cell one more body of the sweep
        if self.threads > 1:
            # strips of grains swept concurrently: exact GS sweeps without a stress-controlled cell; with one,
            # each strip sweeps with its own copy of the cell, summed after the strips (sweep.sweep_blocks)
            strip_blocks(n_act, C.i, C.j, st.s, self.threads, self.perm, self.bstart)
            iters, conv, crit = B.solve(n_act, C, st.v, st.w, self.inv_mass, self.inv_inertia, cell, self.mu,
                                        tol, self.min_it, self.max_it, self.rule, self.relax,
                                        self.tangential, order=self.perm[:n_act],
                                        blocks=(self.bstart, self.threads, self.part), dt=dt,
                                        bound=self.overlap_bound, anderson_work=self._anderson(C, st.v),
                                        reduction=self.reduction, res_floor=self.res_floor, res_prev=res_prev)
        elif self.method == "newton":
            iters, conv, crit = B.solve(n_act, C, sv, sw, s_im, s_iI, cell, s_mu,
                                        tol, self.min_it, self.max_it, self.rule, newton=True)
        elif self.method == "apgd":
            if self.apgd_work is None or not self.apgd_work.fits(C.capacity, st.n):
                self.apgd_work = cpu_phases.APGDWork(d, C.capacity, st.n)
            iters, conv, crit = B.solve(n_act, C, sv, sw, s_im, s_iI, cell, s_mu,
                                        tol, self.min_it, self.max_it, self.rule, apgd_work=self.apgd_work)
        else:
            iters, conv, crit = B.solve(n_act, C, sv, sw, s_im, s_iI, cell, s_mu,
                                        tol, self.min_it, self.max_it, self.rule, self.relax,
                                        self.tangential, dt=dt, bound=self.overlap_bound,
                                        anderson_work=self._anderson(C, sv), reduction=self.reduction,
                                        res_floor=self.res_floor, res_prev=res_prev)
        if self.reduction_adaptive:
            # the residual velocity this solve ends with: the next step's non-growth clause (sweep.solve res_prev)
            st.res_prev = float(velocity_residual_rms(DIM[d], n_act, C, s_mu, sv, sw, cell.hdot))
        else:
            st.res_prev = np.inf
        hdot = cell.hdot
        rate_limited = bool(clip_cell_rate(hdot, cell.hdot_raw, cell.bound))
        # ---- report of the solved step
        Mc = np.zeros((d, d))
        (res_sq, res_max, sum_pn, n_pos, sum_pu, d_fric, min_end_gap, n_slide, pull_work) = B.contact_report(
            n_act, C, s_mu, sv, sw, hdot, dt, Mc)
        B.store_warm_start(n_grain_contacts, C, pairs)
        work_walls = 0.0
        traction = None
        n_pos_walls = 0
        if self.walls_on:
            st.v[:nm] = self.v_ext[:nm]
            st.w[:nm] = self.w_ext[:nm]
            ws.vel = self.v_ext[N:].copy()
            if self.glued:   # glued grains move with their wall
                st.v[nm:] = ws.vel[ws.glued_wall]
                st.w[nm:] = 0.0
            B.store_wall_warm_start(n_grain_contacts, n_act, C, ws.P)
            B.wall_impulses(n_act, N, C, self.wall_imp)
            on_wall = (C.i[:n_act] >= N) | (C.j[:n_act] >= N)
            n_pos_walls = int(np.count_nonzero(on_wall & (C.P[:n_act, 0] > 0.0)))
            if self.glued:
                self._glue_moment(st, C, n_grain_contacts, on_wall[:n_grain_contacts], Mc)
            # the walls' contact work on the grains: minus the grains' impulse on the walls times their velocity
            work_walls = -float(np.sum(self.wall_imp * ws.vel))
            traction = -self.wall_imp / (dt * wall_area(h))
        mean_pn = sum_pn / n_pos if n_pos else 0.0
        if mean_pn > 0.0:
            residual = float(np.sqrt(res_sq / n_pos) / mean_pn)
            residual_max = float(res_max / mean_pn)
        else:
            residual = 0.0 if res_sq == 0.0 else float("inf")
            residual_max = residual
        # ---- energy terms of this step (README, "Energy bookkeeping"; cdsim/control.py)
        jump = B.velocity_jump(st.v[:nm], st.w[:nm], self.v_free[:nm], self.w_free[:nm], st.mass[:nm],
                               st.inertia[:nm])
        # the velocity pull-back's work (pull_work = sum P_n c_pull >= 0) is energy the correction gives the
        # grains, booked as work_correction and not as negative dissipation (-sum P.u holds -P_n c_pull)
        # (a wall contact's -P.u holds -P.V_wall, and the grains' velocity jump the same term back: -sum P.u + jump
        # is the dissipation with walls too; work_walls is the walls' work on the grains, booked beside it)
        d_total = -sum_pu + jump + pull_work
        # gravity's work along the motion, dt sum m g . v(t+dt) (positions advance with the end velocities: the
        # exact loss of potential energy), not the kinetic energy of its kick: a packing at rest under gravity
        # takes the kick back through its contacts every step and neither works nor dissipates; the difference
        # (1/2 m g^2 dt^2 per free-falling grain) is the scheme's own numerical dissipation
        work_gravity = 0.0
        if self.gravity is not None:
            work_gravity = dt * float(np.dot(st.mass[:nm], st.v[:nm] @ self.gravity))
            d_total -= ke_kick - work_gravity
        M_int = Mc / dt + K0
        e = Energy(
            work_stress=ctl.stress_work(hdot, V, hinv, dt),
            work_strain=ctl.strain_work(hdot, M_int, hinv, dt),
            dissipation_friction=d_fric,
            dissipation_inelastic=d_total - d_fric,
            dissipation_cell=ctl.dissipation(hdot, hdot0, cell.hdot_raw),
            work_correction=pull_work,
            work_walls=work_walls,
            work_gravity=work_gravity,
        )
        # ---- 6. co-moving frame, then positions (with the split-impulse correction: v + v', v unchanged)
        # (with walls the centre of mass moves: the walls and gravity set the frame, nothing is removed)
        drift = 0.0 if self.walls_on else B.remove_drift(st.v, st.mass)
        h_new = h + dt * hdot
        v_move = st.v
        if self.position_correction:
            if self.corr_work is None or not self.corr_work.fits(C.capacity):
                self.corr_work = cpu_phases.CorrectionWork(d, C.capacity, st.n)
            n_corr, _, _, gap_after, work_corr = B.position_correction(
                n_act, C, st.v, hdot, dt, self.overlap_tol, self.inv_mass, self.inv_inertia, cell, self.corr_work,
                self.mu, self.max_it)
            if n_corr:
                min_end_gap = gap_after
                e.work_correction = work_corr
                B.add_rows(st.v, self.corr_work.vc, self.v_pos)
                v_move = self.v_pos
                h_new = h_new + dt * self.corr_work.hdotc
        B.integrate_positions(st.s, v_move, inverse(h_new), dt, self.wraps, st.image, st.disp, pairs)
        crossings = 0
        if self.walls_on:
            ws.pos = ws.pos + dt * ws.vel[:, d - 1]
            ws.disp = ws.disp + dt * ws.vel
            crossings = int(B.wall_crossings(nm, st.s, h_new, ws.pos))
        # ---- 7. modular remap
        remapped = False
        if self.case.cell.remap:
            T = remap_matrix(h_new)
            if T is not None:
                remapped = True
                h_new = h_new @ T
                hdot = hdot @ T
                B.remap(st.s, integer_inverse(T), self.wraps, pairs, st.image)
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
        # ---- 8. observables
        sigma = M_int / V
        K1 = np.zeros((d, d))
        ke_t1, ke_r1, _, _ = B.kinetic(st.v[:nm], st.w[:nm], st.mass[:nm], st.inertia[:nm], K1)
        if self.walls_on:
            # with walls the centre of mass moves (nothing is removed): the kinetic energy of the report is the
            # whole, so that a layer dragged along by a wall is not at rest and the energy balance closes
            mv = st.mass[:nm] @ st.v[:nm]
            ke_t1 += 0.5 * float(mv @ mv) / float(st.mass[:nm].sum())
        return StepReport(
            iterations=int(iters), converged=bool(conv), criterion=float(crit), residual=residual,
            residual_max=residual_max, n_active=int(n_act), n_contacts=int(n_pos), n_sliding=int(n_slide),
            n_impacting=int(n_imp), coordination=(2.0 * n_pos - n_pos_walls) / nm,
            max_overlap=float(max(0.0, -min_end_gap)) if n_act else 0.0, sigma=sigma,
            kinetic_energy=float(ke_t1 + ke_r1), translational_energy=float(ke_t1),
            cell_kinetic_energy=ctl.cell_kinetic_energy(st.hdot),
            energy=e, rebuilt=rebuilt, remapped=remapped, rate_limited=rate_limited, alert=float(alert),
            drift=float(drift), wall_traction=traction, wall_crossings=crossings,
        )

    def _glue_moment(self, st: SimState, C: Contacts, n: int, glued_rows: np.ndarray, M: np.ndarray) -> None:
        """Rough walls: add to the impulse moment M the glue's term of every glued grain g, q_g (x) r_g n_g, with
        q_g the impulse the mobile grains put on g (the glue takes it back: the grain is at rest on its wall)
        and n_g the normal from g towards its plane, so that the mean stress over the layer between the two
        planes is that of all the bodies in it (the Love-Weber sum over mobile and glued grains), which at
        rest equals the walls' normal stress (tests/test_walls.py). Rows of glued grains only (tens)."""
        k = np.nonzero(glued_rows)[0]
        if k.size == 0:
            return
        N = st.n
        nm = self.nm
        pw = np.einsum("kr,kra->ka", C.P[k], C.frame[k])          # impulse of i on j, world axes
        j_side = C.j[k] >= N
        p = C.pair[k]
        g = np.where(j_side, st.pairs.pj[p], st.pairs.pi[p])
        q = np.where(j_side[:, None], pw, -pw)                     # impulse on the glued grain
        sign = np.where(st.walls.glued_wall[g - nm] == 0, -1.0, 1.0)
        a = self.dim - 1
        M[:, a] += (q * (st.radius[g] * sign)[:, None]).sum(axis=0)

    def packing_fraction(self, st: SimState) -> float:
        return self.vol_grains / self.volume(st)
