"""3D kinematics: affine motion without contacts, Galilean invariance, and the symmetry of the whole step
under a cyclic permutation of the axes (a proper rotation of the packing)."""

import copy

import numpy as np
import pytest
from helpers import make_case3, stepper_for

from cdsim.config import COMPONENTS, case_from_dict
from cdsim.initial import state_from_arrays

RATES = {"xx": 0.3, "yy": -0.2, "zz": 0.1, "xy": 0.5, "xz": -0.4, "yz": 0.25}


def test_gas_without_contacts_moves_affinely():
    """Grains far apart at rest under an imposed velocity gradient with all six components: s never changes,
    h follows hdot_kl = rate_kl h_ll exactly, r = h s is affine."""
    case = make_case3(stages=[{"until": {"steps": 50}, "control": {c: {"strain_rate": r} for c, r in RATES.items()}}],
                      cell={"h": (20.0 * np.eye(3)).tolist()})
    pos = np.array([[2.0, 3.0, 4.0], [10.0, 4.0, 12.0], [6.0, 15.0, 7.0], [17.0, 9.0, 16.0], [3.0, 16.0, 15.0]])
    h0 = 20.0 * np.eye(3)
    st = state_from_arrays(pos, [0.5] * 5, h0)
    s0 = st.s.copy()
    stp = stepper_for(case, st)
    dt = case.simulation.dt
    h = h0.copy()
    rate = np.zeros((3, 3))
    for c, r in RATES.items():
        rate["xyz".index(c[0]), "xyz".index(c[1])] = r
    for _ in range(50):
        rep = stp.step(st)
        assert rep.n_contacts == 0
        h = h + dt * rate * np.diag(h)[None, :]
    np.testing.assert_array_equal(st.s, s0)
    np.testing.assert_array_equal(st.v, 0.0)
    np.testing.assert_allclose(st.h, h, rtol=1e-14)
    F = st.h @ np.linalg.inv(h0)
    np.testing.assert_allclose(st.s @ st.h.T, pos @ F.T, rtol=1e-13)


def shear_case3(base_case, controls, tol=1e-10):
    d = base_case.model_dump(mode="json", by_alias=True)
    d["particles"] = {"from": "unused.h5"}
    d["cell"] = {}
    d["detection"] = {"alert": 1e-4}  # fixed: the automatic one depends on the largest speed
    d["solver"] = {"tolerance": tol, "max_iterations": 20000}
    d["stages"] = [{"until": {"steps": 5}, "control": controls}]
    return case_from_dict(d)


def test_galilean_boost_changes_no_force(packed3d):
    base, st0, _ = packed3d
    controls = {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4}, "zz": {"stress": 1e4},
                "xy": {"strain_rate": 1.0}, "xz": {"strain_rate": 0.0}, "yz": {"strain_rate": 0.0}}
    case = shear_case3(base, controls, tol=1e-5)
    a = copy.deepcopy(st0)
    b = copy.deepcopy(st0)
    b.v += np.array([0.37, -0.21, 0.11])
    sa = stepper_for(case, a, cell_mass=st0.cell_mass)
    sb = stepper_for(case, b, cell_mass=st0.cell_mass)
    ra, rb = sa.step(a), sb.step(b)
    n = ra.n_active
    assert n == rb.n_active and n > 200
    scale = sa.contacts.P[:n, 0].max()
    np.testing.assert_allclose(sb.contacts.P[:n], sa.contacts.P[:n], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(rb.sigma, ra.sigma, rtol=1e-8)


def permuted_state(st, perm):
    """The same packing with new axis b = old axis perm[b] (perm cyclic: a rotation, so angular velocities,
    pseudo-vectors, permute like vectors). h must be diagonal."""
    assert np.count_nonzero(st.h - np.diag(np.diag(st.h))) == 0
    q = copy.deepcopy(st)
    q.s = np.ascontiguousarray(st.s[:, perm])
    q.v = np.ascontiguousarray(st.v[:, perm])
    q.w = np.ascontiguousarray(st.w[:, perm])
    q.image = np.ascontiguousarray(st.image[:, perm])
    q.disp = np.ascontiguousarray(st.disp[:, perm])
    for name in ("h", "h0_run", "h0_stage", "h_ref"):
        setattr(q, name, np.diag(np.diag(getattr(st, name))[perm]))
    q.hdot = st.hdot[np.ix_(perm, perm)].copy()
    q.pairs.shift = np.ascontiguousarray(st.pairs.shift[:, perm])
    q.pairs.tangent[:] = 0.0  # frames are rebuilt; warm-start tangential components would refer to them
    q.pairs.P[:, 1:] = 0.0
    st.pairs.tangent[:] = 0.0
    st.pairs.P[:, 1:] = 0.0
    return q


@pytest.mark.parametrize("perm", [[1, 2, 0], [2, 0, 1]])
def test_cyclic_permutation_of_axes_permutes_the_answer(packed3d, perm):
    """Compress along one axis at an imposed rate with the two others at constant stress: the same step on the
    axis-permuted packing (controls permuted too) gives the permuted stress, to the solver's tolerance."""
    base, st0, _ = packed3d
    perm = np.array(perm)
    axes = "xyz"
    ctrl = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "zz": {"strain_rate": -0.5},
            "xy": {"strain_rate": 0.0}, "xz": {"strain_rate": 0.0}, "yz": {"strain_rate": 0.0}}
    inv = np.argsort(perm)  # old axis a sits at new index inv[a]
    ctrl_p = {}
    for c in COMPONENTS[3]:
        a, b = axes.index(c[0]), axes.index(c[1])
        na, nb = sorted((inv[a], inv[b]))
        ctrl_p[axes[na] + axes[nb]] = ctrl[c]
    a = copy.deepcopy(st0)
    b = permuted_state(a, perm)
    sa = stepper_for(shear_case3(base, ctrl), a, cell_mass=st0.cell_mass)
    sb = stepper_for(shear_case3(base, ctrl_p), b, cell_mass=st0.cell_mass)
    for _ in range(3):
        ra, rb = sa.step(a), sb.step(b)
        assert ra.n_contacts == rb.n_contacts
        np.testing.assert_allclose(rb.sigma, ra.sigma[np.ix_(perm, perm)], rtol=0, atol=1e-6 * abs(ra.sigma).max())
    np.testing.assert_allclose(b.v, a.v[:, perm], rtol=0, atol=1e-6 * abs(a.v).max())
    np.testing.assert_allclose(np.diag(b.h), np.diag(a.h)[perm], rtol=1e-12)
