"""The error stopping rule (solver.criterion = "error", cdsim/core/sweep.py: error_estimate) against an
independent oracle: on frictionless problems the contact problem is the convex QP

    min 1/2 r' W r + q' r   subject to r_n >= 0     (u = W r + q, cdsim/export_fc.py)

solved here by a primal-dual active-set method with a sparse direct solve (scipy), not by Gauss-Seidel. The
rule promises a relative impulse error ||P - P*|| / ||P*|| near its tolerance (docs/solver.md): measured
0.4-1.4 x tol at N = 10^3 and 10^4; asserted here within [tol / 20, 2 tol] at two sizes, so that a rule that
stops too early (the old change rule: 25 % error at 1e-3) or far too late fails.

Packings as in tests/test_solver_variants.py: frictionless, compressed briefly (phi ~ 0.83) and sheared at
constant volume, problems captured from the Stepper with its warm start.
"""

import numpy as np
import pytest

from cdsim import bench_speed as bs
from cdsim import phases
from cdsim.core.sweep import RULE_ERROR, RULE_QUAD, error_estimate
from cdsim.export_fc import export_problem

SIZES = (300, 1200)


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    folder = tmp_path_factory.mktemp("packings")
    out = {}
    for n in SIZES:
        case, st = bs.prepare(n, 0.0, 3, folder, 40, 40, log=lambda *a: None)
        out[n] = bs.capture_problems(case, st, 3, every=2)
    return out


def qp_solution(W, q, r0):
    """Primal-dual active-set solution of min 1/2 r'Wr + q'r, r >= 0 on the normal components (frictionless: the
    tangential rows are dropped). Exact up to the linear solve; raises if it does not settle."""
    import scipy.sparse.linalg as spla

    Wn, qn = W, q
    active = r0 > 0.0
    for _ in range(200):
        r = np.zeros_like(qn)
        idx = np.flatnonzero(active)
        if idx.size:
            r[idx] = spla.spsolve(Wn[idx][:, idx].tocsc(), -qn[idx])
        u = Wn @ r + qn
        new = (r > 0.0) & active | (~active & (u < 0.0))
        if np.array_equal(new, active):
            return r, u
        active = new
    raise AssertionError("active set did not settle")


def normal_problem(pb):
    """(W_nn, q_n, r0_n) of the frictionless problem: the normal rows and columns of export_problem."""
    prob = export_problem(pb, sparse=True)
    d = prob["dim"]
    sel = np.arange(pb.n) * d
    return prob["W"].tocsr()[sel][:, sel], prob["q"][sel], prob["r0"][sel]


def gs_work(pb, tol, rule, max_it=400000):
    """(iterations, converged, rule value, Work) of frictionless Gauss-Seidel on a copy of pb."""
    wk = bs.Work(pb)
    it, conv, est = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, 0.0, tol, 1, max_it, rule,
                                 1.0, False)
    return it, conv, est, wk


def gs(pb, tol, rule, max_it=400000):
    it, conv, est, wk = gs_work(pb, tol, rule, max_it)
    return it, conv, est, wk.C.P[:, 0].copy()


@pytest.mark.parametrize("n", SIZES)
def test_gauss_seidel_reaches_the_qp_solution(problems, n):
    """Gauss-Seidel with the error rule at 1e-9 equals the QP solution to 1e-8 (relative L2), and the QP
    solution satisfies the KKT conditions (r >= 0, u >= 0, r u = 0) to round-off."""
    for pb in problems[n]:
        W, q, r0 = normal_problem(pb)
        r_qp, u_qp = qp_solution(W, q, r0)
        scale_u = np.abs(q).max()
        assert r_qp.min() >= -1e-12 * r_qp.max()
        assert u_qp.min() >= -1e-10 * scale_u
        assert np.abs(r_qp * u_qp).max() <= 1e-10 * scale_u * r_qp.max()
        it, conv, est, p = gs(pb, 1e-9, RULE_ERROR)
        assert conv
        assert np.linalg.norm(p - r_qp) <= 1e-8 * np.linalg.norm(r_qp)


@pytest.mark.parametrize("tol", [1e-2, 1e-3])
def test_error_rule_bounds_the_impulse_error_at_two_sizes(problems, tol):
    """At tolerance tol the error rule stops with a relative impulse error in [tol / 20, 2 tol] at N = 300 and
    1200: the same tolerance means the same error at both sizes."""
    ratios = {}
    for n in SIZES:
        for pb in problems[n]:
            W, q, r0 = normal_problem(pb)
            r_qp, _ = qp_solution(W, q, r0)
            it, conv, est, p = gs(pb, tol, RULE_ERROR)
            assert conv and est < tol
            ratios.setdefault(n, []).append(np.linalg.norm(p - r_qp) / np.linalg.norm(r_qp) / tol)
    for n, rs in ratios.items():
        assert max(rs) <= 2.0, (n, rs)
        assert min(rs) >= 0.05, (n, rs)


def test_change_rule_is_not_an_error_bound(problems):
    """Why the error rule exists: at the old default (rms change / mean normal impulse < 1e-3) the impulses are
    still far from the solution (here more than 10 x the tolerance)."""
    pb = problems[SIZES[1]][0]
    W, q, r0 = normal_problem(pb)
    r_qp, _ = qp_solution(W, q, r0)
    it, conv, crit, p = gs(pb, 1e-3, RULE_QUAD)
    assert conv
    assert np.linalg.norm(p - r_qp) / np.linalg.norm(r_qp) > 1e-2


def test_error_estimate_on_sequences():
    """error_estimate on synthetic change sequences whose tail is known: a geometric sequence c_j = rho^j (tail
    c_k rho / (1 - rho)): never below the tail, 1.15-1.7 x it when k (1 - rho) >> 1, 1.6 x at k (1 - rho) = 4, inf
    when too few sweeps were seen to tell a geometric decay from a stagnation (k (1 - rho) < 1.2); a power law
    c_j = j^-2 (tail ~ c_k k); inf when the change stops decaying (j^-1/2: no finite tail) or grows; 0 for a
    zero change."""
    P = np.ones((4, 2)) / np.sqrt(8.0)          # ||P|| = 1
    k = 400
    for rho, most in ((0.5, 1.7), (0.9, 1.25), (0.99, 1.7)):
        c = rho ** np.arange(1, k + 1)
        est = error_estimate(c, k, 4, P)
        tail = c[-1] * rho / (1.0 - rho)
        assert tail <= est <= most * tail, (rho, est / tail)
    assert error_estimate(0.999 ** np.arange(1, k + 1), k, 4, P) == np.inf
    c = np.arange(1, k + 1, dtype=float) ** -2.0
    tail = (np.arange(k + 1, 10 ** 7, dtype=float) ** -2.0).sum()
    assert tail <= error_estimate(c, k, 4, P) <= 1.3 * tail
    assert error_estimate(np.arange(1, k + 1, dtype=float) ** -0.5, k, 4, P) == np.inf
    assert error_estimate(np.arange(1, k + 1, dtype=float), k, 4, P) == np.inf
    c = np.ones(k)
    c[-1] = 0.0
    assert error_estimate(c, k, 4, P) == 0.0
    assert error_estimate(np.ones(3), 3, 4, P) == np.inf   # fewer sweeps than the window


def solve_with(method, pb, mu, tol, max_it):
    """(iterations, converged, residual, Work) of APGD or Newton on a copy of pb."""
    from cdsim import newton

    wk = bs.Work(pb)
    solver = phases.solve_apgd if method == "apgd" else newton.solve
    it, conv, res = solver(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, mu, tol, 1, max_it)
    return it, conv, res, wk


@pytest.mark.parametrize("method", ["apgd", "newton"])
@pytest.mark.parametrize("n", SIZES)
def test_apgd_and_newton_reach_the_qp_solution(problems, n, method):
    """APGD (cdsim/core/apgd.py) and semismooth Newton (cdsim/newton.py) on the frictionless problem: their
    solution equals the QP solution to 1e-8."""
    for pb in problems[n]:
        W, q, r0 = normal_problem(pb)
        r_qp, _ = qp_solution(W, q, r0)
        it, conv, res, wk = solve_with(method, pb, 0.0, 1e-13, 200000 if method == "apgd" else 100)
        assert conv
        assert np.linalg.norm(wk.C.P[:, 0] - r_qp) <= 1e-8 * np.linalg.norm(r_qp)


@pytest.fixture(scope="module")
def problems_cell(tmp_path_factory):
    """Frictionless and frictional problems with the cell in the sweep (sigma_yy controlled), 2D and 3D."""
    folder = tmp_path_factory.mktemp("packings_cell")
    out = {}
    for dim, n in ((2, 300), (3, 200)):
        for mu in (0.0, 0.5):
            out[dim, mu], _ = bs.sheared_problems(dim, n, mu, 2, folder, seed=5, n_compress=60, n_shear=10,
                                                  log=lambda *a: None)
    return out


def _residual(pb, wk):
    from cdsim.core.contact import DIM, scaled_residual

    return scaled_residual(DIM[pb.dim], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.cell.hdot)


@pytest.mark.parametrize("dim", [2, 3])
def test_apgd_and_gauss_seidel_agree_with_the_cell_in_the_sweep(problems_cell, dim):
    """Frictionless, sigma_yy-controlled cell a body of the solve: APGD, Gauss-Seidel and Newton, converged,
    give the same impulses (1e-7 relative) and the same cell rate; each reaches the residual it reports."""
    for pb in problems_cell[dim, 0.0]:
        assert pb.cell.comps.shape[0] > 0
        it_a, conv_a, res_a, wa = solve_with("apgd", pb, 0.0, 1e-12, 100000)
        assert conv_a and _residual(pb, wa) < 2e-12
        it_g, conv_g, est, wg = gs_work(pb, 1e-10, RULE_ERROR)
        assert conv_g
        p = wg.C.P[:, 0]
        assert np.linalg.norm(wa.C.P[:, 0] - p) <= 1e-7 * np.linalg.norm(p)
        assert np.allclose(wa.cell.hdot, wg.cell.hdot, rtol=0, atol=1e-7 * np.abs(wg.cell.hdot).max())
        it_n, conv_n, res_n, wn = solve_with("newton", pb, 0.0, 1e-12, 100)
        assert conv_n and _residual(pb, wn) < 2e-12
        assert np.linalg.norm(wn.C.P[:, 0] - p) <= 1e-7 * np.linalg.norm(p)
        assert np.allclose(wn.cell.hdot, wg.cell.hdot, rtol=0, atol=1e-7 * np.abs(wg.cell.hdot).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_residual_rule_and_apgd_reach_the_residual_they_claim(problems_cell, dim):
    """On frictional and frictionless problems (cell in the sweep) the Gauss-Seidel residual rule and APGD (and
    Newton, frictionless) stop at a scaled natural-map residual below the tolerance, recomputed from the bodies.
    The Gauss-Seidel check schedule, against the residual of every sweep from the same start: the solve stops at
    the first check (sweep 1, then every max(RESIDUAL_CHECK_MIN, k // RESIDUAL_CHECK_DIV) sweeps) whose residual is
    below the tolerance, and at most max(8, k/10) + 1 sweeps after the sweep k from which the residual stays below
    it. (With friction the residual of Gauss-Seidel is not monotone: it can dip below the tolerance and rise again,
    so "after the first sweep where it held", the test's earlier form, is no bound; it failed on a 3D frictional
    problem whose residual first held at sweep 4428, rose above the tolerance again, and stopped the solve at 5025.)"""
    from cdsim.core.sweep import RESIDUAL_CHECK_DIV, RESIDUAL_CHECK_MIN, RULE_RESIDUAL

    for mu in (0.0, 0.5):
        for pb in problems_cell[dim, mu]:
            tol = 1e-4
            wk = bs.Work(pb)
            it, conv, res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, 100000,
                                         RULE_RESIDUAL, 1.0, mu != 0.0)
            assert conv and res < tol and abs(_residual(pb, wk) - res) <= 1e-12
            # the residual after every sweep, from the same start
            w1 = bs.Work(pb)
            below = np.zeros(it + 1, bool)
            for k in range(1, it + 1):
                phases.solve(pb.n, w1.C, w1.v, w1.w, pb.inv_m, pb.inv_I, w1.cell, w1.mu, 0.0, 1, 1, RULE_QUAD, 1.0,
                             mu != 0.0)
                below[k] = _residual(pb, w1) < tol
            assert below[it]
            checks, k = [], 1
            while k <= it:
                checks.append(k)
                k += max(RESIDUAL_CHECK_MIN, k // RESIDUAL_CHECK_DIV)
            assert it == next(c for c in checks if below[c])
            stays = it
            while stays > 1 and below[stays - 1]:
                stays -= 1
            assert it <= stays + max(8, stays // 10) + 1
            it_a, conv_a, res_a, wa = solve_with("apgd", pb, pb.mu, tol, 100000)
            assert conv_a and res_a < tol and abs(_residual(pb, wa) - res_a) <= 1e-9 * tol
            if mu == 0.0:   # Newton is offered for frictionless scenes only (config: solver.method)
                it_n, conv_n, res_n, wn = solve_with("newton", pb, 0.0, tol, 200)
                assert conv_n and res_n < tol and abs(_residual(pb, wn) - res_n) <= 1e-6 * tol


@pytest.mark.parametrize("dim", [2, 3])
def test_apgd_on_the_flow_rule_reaches_the_velocity_residual_it_claims(problems_cell, dim):
    """APGD with solver.criterion = "flow" (velocity=True): it stops at the flow rule's measure, the rms
    natural-map residual in velocity units, recomputed from the bodies by the Gauss-Seidel rule's own function
    (contact.velocity_residual_rms), below the bound it was given; and a tighter bound is a better solution
    (frictionless: closer to Gauss-Seidel converged to an error of 1e-10)."""
    from cdsim.core.contact import DIM, velocity_residual_rms
    from cdsim.core.sweep import RULE_FLOW

    for mu in (0.0, 0.5):
        for pb in problems_cell[dim, mu]:
            w0 = bs.Work(pb)
            start = velocity_residual_rms(DIM[dim], pb.n, w0.C, w0.mu, w0.v, w0.w, w0.cell.hdot)
            errs = []
            for frac in (1e-1, 1e-3):
                bound = frac * start
                wk = bs.Work(pb)
                it, conv, meas = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, bound, 1,
                                              100000, RULE_FLOW, apgd_work=phases.APGDWork(dim, pb.n, pb.v0.shape[0]))
                if mu == 0.0 or frac == 1e-1:
                    assert conv and it > 1 and meas <= bound
                else:
                    # with friction APGD's De Saxce fixed point may stagnate above 1e-3 of the warm start
                    # (docs/solver.md, "At equal residual": it stagnates like Gauss-Seidel, higher); measured on a
                    # 3D problem: 100000 iterations at 3.6e-2 of it, while 1e-2 took 90505. What it must do
                    # then is report it: not converged only at max_iterations, the measure returned that of the
                    # iterate (checked below), and a converged stop below the bound.
                    assert it > 1 and (meas <= bound if conv else it == 100000)
                again = velocity_residual_rms(DIM[dim], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.cell.hdot)
                assert again == pytest.approx(meas, rel=1e-9, abs=1e-9 * bound)
                errs.append(wk.C.P[:, 0].copy())
            if mu == 0.0:
                _, conv_g, _, wg = gs_work(pb, 1e-10, RULE_ERROR)
                p = wg.C.P[:, 0]
                e1, e3 = (np.linalg.norm(e - p) / np.linalg.norm(p) for e in errs)
                assert conv_g and e3 < e1


@pytest.mark.parametrize("dim", [2, 3])
def test_block_parallel_sweep_with_the_cell_reaches_the_serial_solution(problems_cell, dim):
    """Two threads with the sigma_yy-controlled cell in the sweep (each strip with its own copy of the cell,
    summed after the strips: sweep.sweep_blocks): frictionless, both converged to an estimated error of 1e-9,
    the impulses and the cell rate equal the serial solve's to 1e-7; frictional, at tolerance 1e-4, it reaches
    the residual it reports."""
    import numba

    from cdsim.core.sweep import RULE_RESIDUAL, strip_blocks

    numba.set_num_threads(2)
    try:
        for mu in (0.0, 0.5):
            for pb in problems_cell[dim, mu][:1]:
                wk = bs.Work(pb)
                perm = np.zeros(pb.n, np.int64)
                bstart = np.zeros(4, np.int64)
                strip_blocks(pb.n, wk.C.i, wk.C.j, pb.s, 2, perm, bstart)
                assert 0 < bstart[2] and bstart[2] < pb.n    # both strips hold contacts
                tol, rule = (1e-9, RULE_ERROR) if mu == 0.0 else (1e-4, RULE_RESIDUAL)
                it, conv, res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1,
                                             400000, rule, 1.0, mu != 0.0, order=perm,
                                             blocks=(bstart, 2, np.zeros((2, 4))))
                assert conv
                if mu == 0.0:
                    wg = gs_work(pb, 1e-9, RULE_ERROR)[3]
                    assert np.linalg.norm(wk.C.P[:, 0] - wg.C.P[:, 0]) <= 1e-7 * np.linalg.norm(wg.C.P[:, 0])
                    assert np.allclose(wk.cell.hdot, wg.cell.hdot, rtol=0, atol=1e-7 * np.abs(wg.cell.hdot).max())
                else:
                    assert res < tol and abs(_residual(pb, wk) - res) <= 1e-12
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)


def test_apgd_step_depends_on_its_problem_only(problems_cell):
    """A Stepper reuses its APGD work space from step to step; the solve must not carry anything over (a resumed
    run starts with a fresh one): a problem solved with a work space that just solved another problem gives
    bit for bit what a fresh work space gives."""
    pa, pb = problems_cell[2, 0.5][0], problems_cell[2, 0.5][1]
    ws = phases.APGDWork(2, max(pa.n, pb.n), pa.v0.shape[0])
    fresh = bs.Work(pb)
    phases.solve_apgd(pb.n, fresh.C, fresh.v, fresh.w, pb.inv_m, pb.inv_I, fresh.cell, pb.mu, 1e-5, 1, 5000)
    other = bs.Work(pa)
    phases.solve_apgd(pa.n, other.C, other.v, other.w, pa.inv_m, pa.inv_I, other.cell, pa.mu, 1e-5, 1, 5000, ws)
    reused = bs.Work(pb)
    phases.solve_apgd(pb.n, reused.C, reused.v, reused.w, pb.inv_m, pb.inv_I, reused.cell, pb.mu, 1e-5, 1, 5000, ws)
    assert np.array_equal(fresh.C.P, reused.C.P) and np.array_equal(fresh.v, reused.v)
    assert np.array_equal(fresh.cell.hdot, reused.cell.hdot)


# --------------------------------------------------------------------------- Anderson acceleration
def anderson_work(pb, tol, rule, max_it=200000, period=None, threads=1):
    """(iterations, converged, rule value, Work) of Anderson-accelerated Gauss-Seidel on a copy of pb; threads 2:
    the strip-parallel solve (sweep.sweep_blocks, anderson.extrapolate_blocks)."""
    import numba

    from cdsim.core.sweep import strip_blocks

    wk = bs.Work(pb)
    tangential = wk.mu != 0.0
    aw = wk.anderson_work(period)
    kw = {}
    if threads > 1:
        perm = np.zeros(pb.n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        strip_blocks(pb.n, wk.C.i, wk.C.j, pb.s, threads, perm, bstart)
        assert 0 < bstart[threads] < pb.n    # the strips hold contacts
        kw = {"order": perm, "blocks": (bstart, threads, np.zeros((threads, 4)))}
        numba.set_num_threads(threads)
    try:
        it, conv, crit = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                      rule, 1.0, tangential, anderson_work=aw, **kw)
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return it, conv, crit, wk


@pytest.mark.parametrize("n", SIZES)
def test_anderson_reaches_the_qp_solution(problems, n):
    """Anderson-accelerated Gauss-Seidel (cdsim/core/anderson.py) on the frictionless problem: its solution equals
    the QP solution to 1e-8."""
    from cdsim.core.sweep import RULE_RESIDUAL

    for pb in problems[n]:
        W, q, r0 = normal_problem(pb)
        r_qp, _ = qp_solution(W, q, r0)
        it, conv, res, wk = anderson_work(pb, 1e-13, RULE_RESIDUAL)
        assert conv
        assert np.linalg.norm(wk.C.P[:, 0] - r_qp) <= 1e-8 * np.linalg.norm(r_qp)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dim", [2, 3])
def test_anderson_keeps_velocities_and_impulses_consistent(problems_cell, dim, threads):
    """The extrapolation moves the bodies with the impulses' coefficients (velocities are affine in P) and the
    solve ends by recomputing them from the start-of-solve bodies and the total impulse change (anderson.finish):
    after an accelerated solve (5000 sweeps at most) the grains' velocities, spins and the cell's rate equal those
    obtained by applying its final impulses to the warm-start bodies (apgd.put_on_bodies) to round-off (measured:
    exactly; plain Gauss-Seidel 3e-15 to 9e-14 relative; the extrapolated velocities alone drift by 1e-12 to
    1e-10). The impulses are admissible (P_n >= 0, |P_t| <= mu P_n): the projection after the extrapolation.
    Two threads: the strip-parallel extrapolation (anderson.extrapolate_blocks) keeps the same consistency."""
    from cdsim.core.apgd import put_on_bodies
    from cdsim.core.contact import DIM
    from cdsim.core.sweep import RULE_QUAD

    for mu in (0.0, 0.5):
        for pb in problems_cell[dim, mu]:
            it, conv, crit, wk = anderson_work(pb, 1e-6, RULE_QUAD, max_it=5000, threads=threads)
            assert it > 50
            ref = bs.Work(pb)
            put_on_bodies(DIM[dim], pb.n, ref.C, wk.C.P[:pb.n].copy(), ref.v, ref.w, pb.inv_m, pb.inv_I, ref.cell)
            vs = np.abs(ref.v).max()
            assert np.abs(wk.v - ref.v).max() <= 1e-12 * vs
            assert np.abs(wk.w - ref.w).max() <= 1e-12 * max(np.abs(ref.w).max(), vs / 1e-3)
            assert np.abs(wk.cell.hdot - ref.cell.hdot).max() <= 1e-11 * np.abs(ref.cell.hdot).max()
            # the impulses are admissible: P_n >= 0, |P_t| <= mu P_n
            P = wk.C.P[:pb.n]
            assert P[:, 0].min() >= 0.0
            assert (np.linalg.norm(P[:, 1:], axis=1) <= mu * P[:, 0] * (1 + 1e-12) + 1e-300).all()


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
def test_anderson_extrapolation_moves_the_bodies_with_the_impulses(problems_cell, dim, parallel):
    """Right after each extrapolation (before finish recomputes them) the bodies equal those obtained by applying
    the extrapolated impulses to the warm-start bodies (1e-9 relative: the extrapolated velocities drift by
    1e-12 to 1e-10, module docstring), serial (anderson.extrapolate) and strip-parallel (extrapolate_blocks: the
    cell's copies merged, the projection's changes applied strip by strip), frictional, the sigma_yy-controlled
    cell in the sweep. Without the cell the strip sweep is exact Gauss-Seidel over the strip order, so the
    parallel extrapolation differs from the serial one only in the order of its sums: the same impulses to 1e-9."""
    import numba

    from cdsim.core import anderson, sweep
    from cdsim.core.apgd import put_on_bodies
    from cdsim.core.contact import DIM

    pb = problems_cell[dim, 0.5][0]
    dm = DIM[dim]

    def accelerated(par, cell_off, check):
        """40 sweeps over the strip order (par: strip-parallel sweeps and extrapolations), an extrapolation
        after every second; check(wk) after each one that moved. Returns (impulses, extrapolations)."""
        wk = bs.Work(pb, cell_off=cell_off)
        aw = wk.anderson_work()
        perm = np.zeros(pb.n, np.int64)
        bstart = np.zeros(4, np.int64)
        sweep.strip_blocks(pb.n, wk.C.i, wk.C.j, pb.s, 2, perm, bstart)
        numba.set_num_threads(2)
        try:
            anderson.begin(pb.n, dim, wk.C.P, wk.v, wk.w, wk.cell, aw)
            done = 0
            for k in range(1, 41):
                if par:
                    sweep.sweep_blocks(dm, None, bstart, 2, np.zeros((2, 4)), perm, wk.C, wk.v, wk.w, pb.inv_m,
                                       pb.inv_I, wk.cell, wk.mu, 1.0, True)
                else:
                    sweep.sweep_with(dm, None, 0, pb.n, 1, perm, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell,
                                     wk.mu, 1.0, True)
                if k % 2 == 0:
                    if par:
                        moved = anderson.extrapolate_blocks(dm, pb.n, dim, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I,
                                                            wk.cell, wk.mu, aw, perm, bstart, 2)
                    else:
                        moved = anderson.extrapolate(dm, pb.n, dim, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell,
                                                     wk.mu, aw)
                    if moved:
                        done += 1
                        check(wk, cell_off, k)
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        return wk.C.P[:pb.n].copy(), done

    def bodies_follow_impulses(wk, cell_off, k):
        ref = bs.Work(pb, cell_off=cell_off)
        put_on_bodies(dm, pb.n, ref.C, wk.C.P[:pb.n].copy(), ref.v, ref.w, pb.inv_m, pb.inv_I, ref.cell)
        vs = np.abs(ref.v).max()
        assert np.abs(wk.v - ref.v).max() <= 1e-9 * vs, k
        assert np.abs(wk.w - ref.w).max() <= 1e-9 * max(np.abs(ref.w).max(), vs / 1e-3), k
        assert np.abs(wk.cell.hdot - ref.cell.hdot).max() <= 1e-9 * max(np.abs(ref.cell.hdot).max(), 1e-300), k

    runs = {}
    for cell_off in (False, True):
        runs[cell_off], done = accelerated(parallel, cell_off, bodies_follow_impulses)
        assert done >= 10
    if parallel:
        p = accelerated(False, True, lambda wk, cell_off, k: None)[0]
        assert np.abs(runs[True] - p).max() <= 1e-9 * np.abs(p).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_anderson_stopped_by_max_iterations_returns_a_swept_iterate(problems_cell, dim):
    """A solve that runs into max_iterations ends on a sweep, not on an extrapolation (whose point no rule has
    measured and whose contact laws can be far off: in the full-size mass_ratio_1000 hard case the solves at the
    sweep cap had returned extrapolated points, one with an overlap of 3 % of <d>): the solve equals, bit for bit,
    begin after START sweeps, one extrapolation after every PERIOD sweeps except after the last sweep, finish."""
    from cdsim.core import anderson, sweep
    from cdsim.core.contact import DIM

    pb = problems_cell[dim, 0.5][0]
    dm = DIM[dim]
    for max_it in (30, 31):
        it, conv, crit, got = anderson_work(pb, 0.0, sweep.RULE_QUAD, max_it=max_it)
        assert it == max_it and not conv
        ref = bs.Work(pb)
        aw = ref.anderson_work()
        e = np.zeros(0, np.int64)
        for k in range(1, max_it + 1):
            sweep.sweep_with(dm, None, 0, pb.n, 1, e, ref.C, ref.v, ref.w, pb.inv_m, pb.inv_I, ref.cell, ref.mu, 1.0,
                             True)
            if k == anderson.START:
                anderson.begin(pb.n, dim, ref.C.P, ref.v, ref.w, ref.cell, aw)
            elif k > anderson.START and (k - anderson.START) % anderson.PERIOD == 0 and k < max_it:
                anderson.extrapolate(dm, pb.n, dim, ref.C, ref.v, ref.w, pb.inv_m, pb.inv_I, ref.cell, ref.mu, aw)
        anderson.finish(dm, pb.n, dim, ref.C, ref.v, ref.w, pb.inv_m, pb.inv_I, ref.cell, aw)
        assert np.array_equal(got.C.P[:pb.n], ref.C.P[:pb.n]) and np.array_equal(got.v, ref.v)
        assert np.array_equal(got.cell.hdot, ref.cell.hdot)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dim", [2, 3])
def test_anderson_reaches_the_residual_it_claims_and_the_gauss_seidel_solution(problems_cell, dim, threads):
    """With the residual rule the accelerated solve stops below the tolerance, recomputed from the bodies (the
    rule is checked on the swept iterate, not on an extrapolation). Frictionless, converged: the same impulses as
    Gauss-Seidel (1e-7 relative) and the same cell rate. (Frictional 3D Gauss-Seidel stagnates near 1e-4, with
    or without acceleration: the frictional tolerance is 1e-4, as for the plain rule above.) Two threads: the
    strip-parallel solve and extrapolation, the same claims (the fixed point is the same)."""
    from cdsim.core.sweep import RULE_RESIDUAL

    for mu in (0.0, 0.5):
        for pb in problems_cell[dim, mu]:
            tol = 1e-5 if mu == 0.0 else 1e-4
            it, conv, res, wk = anderson_work(pb, tol, RULE_RESIDUAL, max_it=100000, threads=threads)
            assert conv and res < tol and abs(_residual(pb, wk) - res) <= 1e-12
            if mu == 0.0:
                _, ca, _, wa = anderson_work(pb, 1e-11, RULE_RESIDUAL, threads=threads)
                _, cg, _, wg = gs_work(pb, 1e-10, RULE_ERROR)
                assert ca and cg
                p = wg.C.P[:, 0]
                assert np.linalg.norm(wa.C.P[:, 0] - p) <= 1e-7 * np.linalg.norm(p)
                assert np.allclose(wa.cell.hdot, wg.cell.hdot, rtol=0, atol=1e-7 * np.abs(wg.cell.hdot).max())


def test_anderson_needs_fewer_sweeps(problems_cell):
    """The point of the acceleration, as sweep counts (deterministic; times are benchmarks, docs/solver.md): to
    the same residual on the 2D problems with the cell in the sweep it needs at most half of Gauss-Seidel's sweeps
    frictionless (residual 1e-7) and at most 0.8 of them with friction (1e-5)."""
    from cdsim.core.sweep import RULE_RESIDUAL

    for mu, tol, ratio in ((0.0, 1e-7, 0.5), (0.5, 1e-5, 0.8)):
        for pb in problems_cell[2, mu]:
            wk = bs.Work(pb)
            it_g, conv_g, _ = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1,
                                           200000, RULE_RESIDUAL, 1.0, mu != 0.0)
            it_a, conv_a, _, _ = anderson_work(pb, tol, RULE_RESIDUAL)
            assert conv_g and conv_a
            assert it_a <= ratio * it_g, (mu, it_a, it_g)
