"""Affine invariance, Galilean invariance, stress sign, and invariance under the modular remap."""

import copy

import numpy as np
import pytest
from helpers import make_case, stepper_for

from cdsim.config import case_from_dict
from cdsim.initial import state_from_arrays


def test_gas_without_contacts_moves_affinely():
    # grains far apart and at rest under an imposed velocity gradient: s never changes, r = h s is affine
    rates = {"xx": {"strain_rate": 0.3}, "yy": {"strain_rate": -0.2}, "xy": {"strain_rate": 0.5}}
    case = make_case(stages=[{"until": {"steps": 50}, "control": rates}], cell={"h": [[20.0, 0.0], [0.0, 20.0]]})
    pos = np.array([[2.0, 3.0], [10.0, 4.0], [6.0, 15.0], [17.0, 9.0]])
    h0 = np.diag([20.0, 20.0])
    st = state_from_arrays(pos, [0.5] * 4, h0)
    s0 = st.s.copy()
    stp = stepper_for(case, st)
    dt = case.simulation.dt
    h = h0.copy()
    for _ in range(50):
        rep = stp.step(st)
        assert rep.n_contacts == 0
        # explicit update of the imposed components: hdot_kl = rate_kl * h_ll(t)
        hdot = np.array([[0.3 * h[0, 0], 0.5 * h[1, 1]], [0.0, -0.2 * h[1, 1]]])
        h = h + dt * hdot
    np.testing.assert_array_equal(st.s, s0)
    np.testing.assert_array_equal(st.v, 0.0)
    np.testing.assert_allclose(st.h, h, rtol=1e-14)
    F = st.h @ np.linalg.inv(h0)
    np.testing.assert_allclose(st.s @ st.h.T, pos @ F.T, rtol=1e-13)


def test_compressed_pair_has_positive_stress():
    # a touching pair along x in a cell compressed along x: the contact pushes, sigma_xx > 0 (compression
    # positive) with the exact rigid-contact value, sigma_yy = sigma_xy = 0
    rates = {"xx": {"strain_rate": -0.1}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": 0.0}}
    case = make_case(stages=[{"until": {"steps": 1}, "control": rates}])
    st = state_from_arrays([[4.0, 5.0], [5.0, 5.0]], [0.5, 0.5], np.diag([10.0, 10.0]))
    stp = stepper_for(case, st)
    rep = stp.step(st)
    m = st.mass[0]
    dt = case.simulation.dt
    u_minus = -0.1 * 1.0  # L_xx l_x: the affine approach of the pair
    Pn = -u_minus / (2.0 / m)
    assert rep.sigma[0, 0] == pytest.approx(Pn * 1.0 / dt / 100.0, rel=1e-12)
    assert rep.sigma[0, 0] > 0
    assert abs(rep.sigma[1, 1]) < 1e-12 and abs(rep.sigma[0, 1]) < 1e-12
    # the pair keeps its distance: the fluctuating velocities cancel the affine approach exactly
    l = (st.s[1] - st.s[0]) @ st.h.T
    assert np.linalg.norm(l) == pytest.approx(1.0, abs=1e-12)


def shear_case(base_case, remap=True, rate=1.0):
    d = base_case.model_dump(mode="json", by_alias=True)
    d["particles"] = {"from": "unused.h5"}
    d["cell"] = {"remap": remap}
    d["detection"] = {"alert": 1e-4}  # fixed: the automatic one depends on the largest speed
    d["solver"] = {"tolerance": 1e-5, "max_iterations": 3000}
    d["stages"] = [{"until": {"steps": 10},
                    "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4}, "xy": {"strain_rate": rate}}}]
    return case_from_dict(d)


def test_galilean_boost_changes_no_force(packed_state):
    base, st0, _ = packed_state
    case = shear_case(base)
    a = copy.deepcopy(st0)
    b = copy.deepcopy(st0)
    b.v += np.array([0.37, -0.21])
    sa = stepper_for(case, a, cell_mass=st0.cell_mass)
    sb = stepper_for(case, b, cell_mass=st0.cell_mass)
    ra, rb = sa.step(a), sb.step(b)
    n = ra.n_active
    assert n == rb.n_active and n > 100
    scale = sa.contacts.P[:n, 0].max()
    np.testing.assert_allclose(sb.contacts.P[:n], sa.contacts.P[:n], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(rb.sigma, ra.sigma, rtol=1e-8)


def test_remap_changes_nothing_physical(packed_tilted):
    """Shear a jammed packing whose cell is tilted by ~0.47 past 1/2, once with the modular remap and once
    without: stresses, contact counts, real positions (modulo the lattice) and velocities must agree."""
    base, st0, _ = packed_tilted
    tilt0 = st0.h[0, 1] / st0.h[0, 0]
    assert 0.2 < abs(tilt0) < 0.5
    a = copy.deepcopy(st0)
    b = copy.deepcopy(st0)
    rate = 10.0 * np.sign(tilt0)  # towards the nearest tilt bound
    sa = stepper_for(shear_case(base, True, rate), a, cell_mass=st0.cell_mass)
    sb = stepper_for(shear_case(base, False, rate), b, cell_mass=st0.cell_mass)
    remapped_at = None
    nsteps = int((0.5 - abs(tilt0)) / (abs(rate) * 1e-4)) + 40
    tol = 1e-5
    for k in range(nsteps):
        ra, rb = sa.step(a), sb.step(b)
        if remapped_at is None:
            # the same computation until the remap (it happens at the end of a step)
            np.testing.assert_array_equal(ra.sigma, rb.sigma)
            if ra.remapped:
                remapped_at = k
        else:
            # the same physical problem in remapped coordinates: equal up to round-off, amplified by the
            # iterative solver within its tolerance; check the first steps after the remap
            np.testing.assert_allclose(ra.sigma, rb.sigma, rtol=0, atol=10 * tol * abs(ra.sigma).max())
            assert ra.n_contacts == rb.n_contacts
            if k >= remapped_at + 5:
                break
    # same real positions modulo the lattice, same velocities
    d = a.s @ a.h.T - b.s @ b.h.T
    n_latt = np.linalg.solve(a.h, d.T).T
    np.testing.assert_allclose(n_latt, np.round(n_latt), atol=1e-9)
    np.testing.assert_allclose(a.v, b.v, atol=1e-4 * np.abs(b.v).max())
    assert sorted(a.ids.tolist()) == list(range(a.n))
