"""Solver and detection variants (issue 6): same physics as the default path. No timed assertions.

Dense sheared packings of 300 grains (cdsim.bench_speed.prepare: a gas at phi 0.8 compressed at 1e4 Pa,
then sheared at constant volume), frictional (mu = 0.5) and frictionless (compressed only briefly, to
phi ~ 0.83: a frictionless packing at its jamming density admits no constant-volume shear and its contact
problems have no exact solution); their per-step contact problems are captured as the solve phase received
them (cdsim.bench_speed.CapturePhases) and solved again by each variant from the same start.
"""

import numpy as np
import pytest

from cdsim import bench_speed as bs
from cdsim import phases
from cdsim.core.broadphase import candidate_pairs, candidate_pairs_2d, candidate_pairs_parallel_2d
from cdsim.core.contact import DIM, natural_residual
from cdsim.core.sweep import strip_blocks
from cdsim.export_fc import contact_velocities, export_problem, natural_map_residual
from cdsim.state import CellBody, Contacts

N = 300


@pytest.fixture(scope="module")
def packings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("packings")
    out = {}
    for mu, n_compress in ((0.5, 150), (0.0, 40)):
        case, st = bs.prepare(N, mu, 3, folder, n_compress, 40, log=lambda *a: None)
        out[mu] = (case, st, bs.capture_problems(case, st, 4, every=2))
    return out


def _solve(pb, variant, tol, max_it=20000, threads=2):
    it, _, wk = bs.solve_variant(pb, variant, tol, max_it, threads=threads)
    return it, wk


def _scale_u(pb):
    return float(np.max(np.abs(export_problem(pb)["q"]))) + 1e-300


@pytest.mark.parametrize("mu", [0.5, 0.0])
def test_block_parallel_sweep_is_exact_gauss_seidel(packings, mu):
    """The strips are swept concurrently, yet every sweep is an exact Gauss-Seidel sweep in the order
    (strip 0, strip 1, interface): its iterates equal those of the serial sweep in that order, bit for bit."""
    for pb in packings[mu][2]:
        perm = np.zeros(pb.n, np.int64)
        bstart = np.zeros(4, np.int64)
        n_if = strip_blocks(pb.n, pb.C.i, pb.C.j, pb.s, 2, perm, bstart)
        assert 0 < n_if < pb.n and sorted(perm) == list(range(pb.n))
        # blocks touch disjoint grains
        C = pb.C
        g0 = set(C.i[perm[bstart[0]:bstart[1]]]) | set(C.j[perm[bstart[0]:bstart[1]]])
        g1 = set(C.i[perm[bstart[1]:bstart[2]]]) | set(C.j[perm[bstart[1]:bstart[2]]])
        assert not g0 & g1
        it_b, wk_b = _solve(pb, "blocks", 1e-6)
        wk = bs.Work(pb)
        it_s, _, _ = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 1e-6, 1, 20000, False,
                                  1.0, wk.mu != 0.0, order=perm)
        assert it_b == it_s
        np.testing.assert_array_equal(wk_b.P, wk.P)
        np.testing.assert_array_equal(wk_b.v, wk.v)
        np.testing.assert_array_equal(wk_b.w, wk.w)


@pytest.mark.parametrize("mu", [0.5, 0.0])
@pytest.mark.parametrize("variant", ["general", "identity_perm"])
def test_specialised_sweep_agrees_with_the_reference_sweep(packings, mu, variant):
    """The d-specialised sweep (sweep.sweep_2d, kernel 2, the one a 2D run uses) and the generic reference sweep
    (contact.sweep_reference, kernel 0) give the same iterates BIT FOR BIT in 2D, the frictional branch
    included (general: the tangential update even at mu = 0), in the contact order and through the index
    array. Bitwise and not only to round-off because sweep_2d is the reference with its d-loops unrolled:
    the same local solution (contact.local_solve / normal_update) and the same floating-point operations in
    the same order (relative velocity (v_j - v_i) + hdot_00 ds_0 + hdot_01 ds_1, projections n.U and t.U
    summed component by component from 0, impulse dP_n n + dP_t t), and fastmath is off, so nothing is
    reassociated or fused."""
    for pb in packings[mu][2]:
        kw = {"order": np.arange(pb.n, dtype=np.int64)} if variant == "identity_perm" else {}
        out = []
        for kernel in (2, 0):
            wk = bs.Work(pb)
            it, conv, crit = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 1e-6, 1, 20000,
                                          False, 1.0, True, kernel=kernel, **kw)
            out.append((it, crit, wk))
        (it_s, crit_s, ws), (it_r, crit_r, wr) = out
        assert it_s == it_r and crit_s == crit_r
        for name in ("P", "v", "w"):
            np.testing.assert_array_equal(getattr(ws, name), getattr(wr, name))
        # and the default variant of the benchmark is that sweep
        it_f, wk_f = _solve(pb, "general", 1e-6)
        assert it_f == it_s
        np.testing.assert_array_equal(wk_f.P, ws.P)


@pytest.mark.parametrize("variant", ["blocks", "symmetric", "shuffled"])
@pytest.mark.parametrize("mu", [0.5, 0.0])
def test_variants_reach_the_serial_solution(packings, mu, variant):
    """Solved tightly, every order reaches a solution of the same contact problem: natural-map residual
    ~ 0; frictionless, the contact velocities (unique for a PSD Delassus operator) equal serial NLGS's."""
    for pb in packings[mu][2]:
        prob = export_problem(pb)
        _, ref = _solve(pb, "forward", 1e-8)
        _, wk = _solve(pb, variant, 1e-8)
        for w in (ref, wk):
            assert natural_map_residual(prob["W"], prob["q"], prob["mu"], w.r()) < 1e-8
        if mu == 0.0:
            du = contact_velocities(pb, wk.v, wk.w) - contact_velocities(pb, ref.v, ref.w)
            assert np.max(np.abs(du)) < 1e-6 * _scale_u(pb)
        else:
            # the frictional solution need not be unique: compare the total normal impulse only
            assert wk.P[:, 0].sum() == pytest.approx(ref.P[:, 0].sum(), rel=1e-4)


def test_default_rule_leaves_a_small_natural_residual(packings):
    """cdsim's stopping rule (tolerance 1e-3 on the impulse change) ends with a natural-map residual far below
    the size of the problem (|e| / (1 + |q|), the Siconos normalisation)."""
    for mu in (0.5, 0.0):
        for pb in packings[mu][2]:
            prob = export_problem(pb)
            _, wk = _solve(pb, "forward", pb.tol)
            res = natural_map_residual(prob["W"], prob["q"], prob["mu"], wk.r())
            assert res < 1e-2 * np.linalg.norm(prob["q"]) / (1 + np.linalg.norm(prob["q"]))
            # the kernel's residual is the same formula on the grains' velocities
            r2 = np.sqrt(natural_residual(DIM[wk.v.shape[1]], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.hdot))
            r2 /= 1 + np.linalg.norm(prob["q"])
            assert r2 == pytest.approx(res, rel=1e-6, abs=1e-14)


@pytest.mark.parametrize("mu", [0.5, 0.0])
def test_exported_problem_reproduces_contact_velocities(packings, mu):
    """Oracle of the Siconos export: after a cdsim solve from the warm start, the contact velocities computed
    from the grains equal W r + q (r the solved impulses) to round-off; at r = r0 they are the solver's start."""
    for pb in packings[mu][2]:
        prob = export_problem(pb)
        scale = _scale_u(pb)
        u0 = contact_velocities(pb, pb.v0, pb.w0)
        np.testing.assert_allclose(u0, prob["W"] @ prob["r0"] + prob["q"], rtol=0, atol=1e-10 * scale)
        _, wk = _solve(pb, "forward", pb.tol)
        np.testing.assert_allclose(contact_velocities(pb, wk.v, wk.w), prob["W"] @ wk.r() + prob["q"], rtol=0,
                                   atol=1e-10 * scale)


def _hand_problem_3d(seed=0, n_grains=6, n_contacts=10, mu=0.4):
    """A 3D contact problem built by hand (random frames, branch vectors, targets, warm start, cell rate; no
    packing): the frames through contact.set_frame as the narrow phase sets them, W_loc from the masses."""
    from cdsim.core.contact import DIM, apply_warm_start, set_frame

    rng = np.random.default_rng(seed)
    d = 3
    radius = rng.uniform(0.8, 1.2, n_grains)
    mass = rng.uniform(1.0, 3.0, n_grains)
    inv_m = 1.0 / mass
    inv_I = 1.0 / (0.4 * mass * radius ** 2)
    C = Contacts.allocate(d, n_contacts, False)
    for k in range(n_contacts):
        i, j = sorted(rng.choice(n_grains, 2, replace=False))
        C.i[k], C.j[k] = i, j
        l = rng.normal(size=d)
        dist = float(np.linalg.norm(l))
        set_frame(DIM[d], C.frame, k, l, dist, np.zeros(d))
        C.ds[k] = rng.normal(size=d) * 0.1
        C.ri[k], C.rj[k] = radius[i], radius[j]
        wnn = inv_m[i] + inv_m[j]
        C.wn[k] = 1.0 / wnn
        C.wt[k] = 1.0 / (wnn + radius[i] ** 2 * inv_I[i] + radius[j] ** 2 * inv_I[j])
        C.target[k] = [-abs(rng.normal()) * 0.1, *(rng.normal(size=2) * 0.05)]
        C.P[k] = [abs(rng.normal()), *(rng.normal(size=2) * 0.1 * mu)]
    z = np.zeros((d, d))
    hdot = np.triu(rng.normal(size=(d, d)) * 0.1)
    cell = CellBody(hdot.copy(), hdot.copy(), np.full((d, d), np.inf), np.zeros((0, 2), np.int64), z.copy(), 0.0)
    v_free = rng.normal(size=(n_grains, d))
    w_free = rng.normal(size=(n_grains, 3))
    v0, w0 = v_free.copy(), w_free.copy()
    apply_warm_start(DIM[v0.shape[1]], n_contacts, C, v0, w0, inv_m, inv_I, cell)
    return bs.Problem(n_contacts, C, v0, w0, v_free, w_free, inv_m, inv_I, cell, rng.random((n_grains, d)), mu, 1e-10)


@pytest.mark.parametrize("mu", [0.4, 0.0])
def test_exported_problem_3d_blocks(mu):
    """The export in 3D ([n, t1, t2] blocks, six velocities per grain): W r + q equals the contact velocities
    computed from the grains at the warm start and after a cdsim solve (sweep_3d), and the export's
    natural-map residual is the kernel's (contact.natural_residual) on the same numbers."""
    pb = _hand_problem_3d(mu=mu)
    prob = export_problem(pb)
    assert prob["dim"] == 3 and prob["W"].shape == (3 * pb.n, 3 * pb.n)
    np.testing.assert_allclose(prob["W"], prob["W"].T, rtol=0, atol=1e-14)
    scale = float(np.max(np.abs(prob["q"])))
    np.testing.assert_allclose(contact_velocities(pb, pb.v0, pb.w0), prob["W"] @ prob["r0"] + prob["q"], rtol=0,
                               atol=1e-12 * scale)
    it, _, wk = bs.solve_variant(pb, "forward", 1e-10, 20000)
    assert it > 1
    np.testing.assert_allclose(contact_velocities(pb, wk.v, wk.w), prob["W"] @ wk.r() + prob["q"], rtol=0,
                               atol=1e-12 * scale)
    # the local Delassus blocks of the export are the kernel's: diag(1/wn, 1/wt, 1/wt)
    for k in range(pb.n):
        blk = prob["W"][3 * k:3 * k + 3, 3 * k:3 * k + 3]
        np.testing.assert_allclose(blk, np.diag([1 / pb.C.wn[k], 1 / pb.C.wt[k], 1 / pb.C.wt[k]]), rtol=1e-12,
                                   atol=1e-12 * blk.max())
    q = np.linalg.norm(prob["q"])
    res = natural_map_residual(prob["W"], prob["q"], prob["mu"], wk.r())
    r2 = np.sqrt(natural_residual(DIM[wk.v.shape[1]], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.hdot)) / (1 + q)
    assert r2 == pytest.approx(res, rel=1e-6, abs=1e-14)
    assert res < 1e-6


@pytest.mark.parametrize("tangential", [True, False])
def test_specialised_sweep_3d_agrees_with_the_reference_sweep(tangential):
    """sweep_3d (kernel 3) against contact.sweep_reference (kernel 0) on hand-made 3D problems (no 3D packing
    here): bit for bit as in 2D, for the same reason (unrolled loops, same operation order, no fastmath)."""
    for seed in range(3):
        pb = _hand_problem_3d(seed=seed, n_grains=8, n_contacts=20, mu=0.4 if tangential else 0.0)
        out = []
        for kernel in (3, 0):
            wk = bs.Work(pb)
            res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 1e-12, 1, 20000, False,
                               1.0, tangential, kernel=kernel)
            out.append((res, wk))
        (ra, wa), (rb, wb) = out
        assert ra == rb and ra[0] > 1
        for name in ("P", "v", "w"):
            np.testing.assert_array_equal(getattr(wa, name), getattr(wb, name))


def test_frictionless_sweep_equals_the_full_sweep(packings):
    """With mu = 0 the normal-only sweep gives the impulses and velocities of the full sweep exactly."""
    for pb in packings[0.0][2]:
        it_a, wa = _solve(pb, "forward", pb.tol)    # normal-only sweep (tangential = False at mu = 0)
        it_b, wb = _solve(pb, "general", pb.tol)
        assert it_a == it_b
        np.testing.assert_array_equal(wa.P[:, 0], wb.P[:, 0])
        np.testing.assert_array_equal(wa.v, wb.v)
        assert not np.any(wa.P[:, 1:]) and not np.any(wb.P[:, 1:])


def test_frictionless_stepper_skips_tangential_work_without_changing_the_run(packings):
    case, st, _ = packings[0.0]
    a, stp_a, sa = bs.run_steps(case, st, 5)
    b, stp, sb = bs.run_steps(case, st, 5, tangential=True)
    assert not stp_a.tangential and stp.tangential
    np.testing.assert_array_equal(sa.s, sb.s)
    np.testing.assert_array_equal(sa.v, sb.v)
    assert [r["iters"] for r in a] == [r["iters"] for r in b]


def test_two_thread_stepper_is_deterministic_and_physical(packings):
    """solver.threads = 2 (parallel detection and block-parallel sweep): two runs are bitwise equal, and the
    run stays close to the serial one (another, equally valid, Gauss-Seidel order)."""
    case, st, _ = packings[0.5]
    a, _, sa = bs.run_steps(case, st, 3, threads=2)
    b, _, sb = bs.run_steps(case, st, 3, threads=2)
    c, _, sc = bs.run_steps(case, st, 3)
    np.testing.assert_array_equal(sa.s, sb.s)
    np.testing.assert_array_equal(sa.v, sb.v)
    assert all(r["residual"] < 0.05 for r in a)
    L = float(np.sqrt(abs(np.linalg.det(st.h))))
    ds = (sa.s - sc.s + 0.5) % 1.0 - 0.5
    assert np.max(np.abs(ds)) * L < 1e-2 * float(st.radius.mean())


def test_detection_kernels_give_identical_pairs(packings):
    from cdsim.cell import perpendicular_widths
    from cdsim.core.broadphase import bin_particles, neighbour_offsets

    _, st, _ = packings[0.5]
    margin = 0.5 * float(st.radius.mean())
    cutoff = 2.0 * float(st.radius.max()) + margin
    nbins = np.maximum(1, np.floor(perpendicular_widths(st.h) / cutoff)).astype(np.int64)
    bin_of = np.zeros(st.n, np.int64)
    order = np.zeros(st.n, np.int64)
    bin_start = np.zeros(int(np.prod(nbins)) + 1, np.int64)
    bin_particles(st.s, nbins, bin_of, bin_start, order)
    outs = []
    for kind in ("generic", "2d", "parallel"):
        cap = 10 * st.n
        pi, pj, sh = np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, 2), np.int32)
        if kind == "generic":
            m = candidate_pairs(st.s, st.radius, st.h, nbins, neighbour_offsets(2), margin, bin_of, bin_start, order,
                                pi, pj, sh)
        elif kind == "2d":
            m = candidate_pairs_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, pi, pj, sh)
        else:
            m = candidate_pairs_parallel_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order,
                                            np.zeros(st.n + 1, np.int64), pi, pj, sh)
        outs.append((m, pi[:m].copy(), pj[:m].copy(), sh[:m].copy()))
    for o in outs[1:]:
        assert o[0] == outs[0][0] > st.n
        for x, y in zip(o[1:], outs[0][1:], strict=True):
            np.testing.assert_array_equal(x, y)
    # capacity too small: the count is still right, the caller regrows
    small = np.zeros(5, np.int32)
    m = candidate_pairs_parallel_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order,
                                    np.zeros(st.n + 1, np.int64), small, small.copy(), np.zeros((5, 2), np.int32))
    assert m == outs[0][0]
    m = candidate_pairs_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, small, small.copy(),
                           np.zeros((5, 2), np.int32))
    assert m == outs[0][0]
