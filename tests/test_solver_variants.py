"""Solver and detection variants (issue 6): same physics as the default path. No timed assertions.

Dense sheared packings of 300 grains (cdsim.bench_speed.prepare: a gas at phi 0.8 compressed at 1e4 Pa,
then sheared at constant volume), frictional (mu = 0.5) and frictionless (compressed only briefly, to
phi ~ 0.83: a frictionless packing at its jamming density admits no constant-volume shear and its contact
problems have no exact solution); their per-step contact problems are captured as the solver saw them and
solved again by each variant from the same start.
"""

import numpy as np
import pytest

from cdsim import bench_speed as bs
from cdsim.core import cd2d
from cdsim.core.broadphase import candidate_pairs, candidate_pairs_2d, candidate_pairs_parallel_2d
from cdsim.export_fc import contact_velocities, export_problem, natural_map_residual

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
        n_if = cd2d.strip_blocks_2d(pb.n, pb.arrays["ci"], pb.arrays["cj"], pb.s, 2, perm, bstart)
        assert 0 < n_if < pb.n and sorted(perm) == list(range(pb.n))
        # blocks touch disjoint grains
        a = pb.arrays
        g0 = set(a["ci"][perm[bstart[0]:bstart[1]]]) | set(a["cj"][perm[bstart[0]:bstart[1]]])
        g1 = set(a["ci"][perm[bstart[1]:bstart[2]]]) | set(a["cj"][perm[bstart[1]:bstart[2]]])
        assert not g0 & g1
        it_b, wk_b = _solve(pb, "blocks", 1e-6)
        wk = bs.Work(pb)
        z = np.zeros(1)
        it_s, _, _ = cd2d.nlgs_solve_perm_2d(pb.n, perm, False, *wk.common(), wk.hdot, wk.hdot_raw, wk.hbound,
                                            False, z, z, z, 0.0, 1.0, 1e-6, 1, 20000, False)
        assert it_b == it_s
        np.testing.assert_array_equal(wk_b.Pn, wk.Pn)
        np.testing.assert_array_equal(wk_b.Pt, wk.Pt)
        np.testing.assert_array_equal(wk_b.v, wk.v)


@pytest.mark.parametrize("mu", [0.5, 0.0])
def test_the_two_copies_of_the_sweep_body_agree(packings, mu):
    """nlgs_sweep_2d and nlgs_sweep_perm_2d repeat the local update (one shared function measured 4-20x
    slower, docs/performance.md): through the identity permutation the indexed sweep must give the forward
    sweep's iterates bit for bit, the frictional branch included."""
    for pb in packings[mu][2]:
        it_f, wk_f = _solve(pb, "general", 1e-6)
        it_p, wk_p = _solve(pb, "identity_perm", 1e-6)
        assert it_f == it_p
        for name in ("Pn", "Pt", "v", "w"):
            np.testing.assert_array_equal(getattr(wk_f, name), getattr(wk_p, name))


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
            r = np.stack([w.Pn, w.Pt], 1).ravel()
            assert natural_map_residual(prob["W"], prob["q"], prob["mu"], r) < 1e-8
        if mu == 0.0:
            du = contact_velocities(pb, wk.v, wk.w) - contact_velocities(pb, ref.v, ref.w)
            assert np.max(np.abs(du)) < 1e-6 * _scale_u(pb)
        else:
            # the frictional solution need not be unique: compare the total normal impulse only
            assert wk.Pn.sum() == pytest.approx(ref.Pn.sum(), rel=1e-4)


def test_default_rule_leaves_a_small_natural_residual(packings):
    """cdsim's stopping rule (tolerance 1e-3 on the impulse change) ends with a natural-map residual far below
    the size of the problem (|e| / (1 + |q|), the Siconos normalisation)."""
    for mu in (0.5, 0.0):
        for pb in packings[mu][2]:
            prob = export_problem(pb)
            _, wk = _solve(pb, "forward", pb.tol)
            r = np.stack([wk.Pn, wk.Pt], 1).ravel()
            res = natural_map_residual(prob["W"], prob["q"], prob["mu"], r)
            assert res < 1e-2 * np.linalg.norm(prob["q"]) / (1 + np.linalg.norm(prob["q"]))
            # the kernel's residual is the same formula on the grains' velocities
            k = bs.Work(pb)
            k.Pn[:], k.Pt[:], k.v[:], k.w[:] = wk.Pn, wk.Pt, wk.v, wk.w
            r2 = np.sqrt(cd2d.natural_residual_2d(
                pb.n, *(pb.arrays[x] for x in ("ci", "cj", "nx", "ny", "dsx", "dsy", "rci", "rcj", "cn", "ct")),
                k.Pn, k.Pt, k.mu, k.v, k.w, k.hdot)) / (1 + np.linalg.norm(prob["q"]))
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
        r = np.stack([wk.Pn, wk.Pt], 1).ravel()
        np.testing.assert_allclose(contact_velocities(pb, wk.v, wk.w), prob["W"] @ r + prob["q"], rtol=0,
                                   atol=1e-10 * scale)


def test_frictionless_sweep_equals_the_full_sweep(packings):
    """With mu = 0 the normal-only sweep gives the impulses and velocities of the full sweep exactly."""
    for pb in packings[0.0][2]:
        it_a, wa = _solve(pb, "forward", pb.tol)    # normal-only kernel (mu = 0)
        it_b, wb = _solve(pb, "general", pb.tol)
        assert it_a == it_b
        np.testing.assert_array_equal(wa.Pn, wb.Pn)
        np.testing.assert_array_equal(wa.v, wb.v)
        assert not np.any(wa.Pt) and not np.any(wb.Pt)


def test_frictionless_stepper_skips_tangential_work_without_changing_the_run(packings):
    case, st, _ = packings[0.0]
    a, _, sa = bs.run_steps(case, st, 5)
    b, stp, sb = bs.run_steps(case, st, 5, skip_tangential=False)
    assert not stp.skip_tangential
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
