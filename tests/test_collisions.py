"""Binary collisions of disks against the analytic rigid-body impact laws (seed §2.1, eqs. 4-5)."""

import numpy as np
import pytest
from helpers import make_case, stepper_for, two_disks


def zero_momentum(du, m1, m2):
    """Velocities of two grains with relative velocity du = v2 - v1 and zero total momentum (the periodic
    cell works in the co-moving frame: its centre of mass is at rest, seed eq. 36)."""
    du = np.asarray(du, float)
    return -m2 * du / (m1 + m2), m1 * du / (m1 + m2)


def cross2(a, b):
    return a[0] * b[1] - a[1] * b[0]


def impact_solution(v1, v2, w1, w2, n, m1, m2, I1, I2, r1, r2, e_n, e_t, mu):
    """Analytic impulse of a single rigid-disk impact (Newton restitution on the normal relative velocity,
    Coulomb-limited tangential restitution), from momentum and angular-momentum balance."""
    t = np.array([-n[1], n[0]])
    du = (v2 - v1)
    un = du @ n
    ut = du @ t - (r1 * w1 + r2 * w2)
    Pn = -(1 + e_n) * un / (1 / m1 + 1 / m2)
    Wtt = 1 / m1 + 1 / m2 + r1 ** 2 / I1 + r2 ** 2 / I2
    Pt = -(1 + e_t) * ut / Wtt
    if abs(Pt) > mu * Pn:
        Pt = -np.sign(ut) * mu * Pn
    P = Pn * n + Pt * t
    return (v1 - P / m1, v2 + P / m2, w1 - r1 * Pt / I1, w2 - r2 * Pt / I2, Pn, Pt)


@pytest.mark.parametrize("e_n", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("gap", [0.0, 1e-4])
def test_head_on_restitution_exact(e_n, gap):
    # unequal masses: radii 0.5 and 0.8, approaching along x; with a gap the impact happens within the step
    case = make_case(contact={"restitution_normal": e_n})
    st = two_disks([3.0, 5.0], [3.0 + 1.3 + gap, 5.0], [0, 0], [0, 0], r2=0.8)
    m1, m2 = st.mass
    st.v[0], st.v[1] = zero_momentum([-3.0, 0.0], m1, m2)
    v0 = st.v.copy()
    stp = stepper_for(case, st)
    rep = stp.step(st)
    u_after = (st.v[1] - st.v[0]) @ np.array([1.0, 0.0])
    assert u_after == pytest.approx(3.0 * e_n, rel=1e-12, abs=1e-13)
    # momentum: the impulses conserve it to round-off (the drift removed after the solve is round-off)
    assert rep.drift < 1e-15
    # exact post-impact velocities: each reversed by e_n in the centre-of-mass frame
    np.testing.assert_allclose(st.v, -e_n * v0, rtol=1e-12, atol=1e-15)
    # no spin from a central impact
    assert np.all(st.w == 0.0)


@pytest.mark.parametrize("e_n,e_t,mu", [(0.5, 0.0, 10.0), (1.0, 1.0, 10.0), (0.5, 0.5, 10.0), (0.5, 0.0, 0.05),
                                        (1.0, 0.0, 0.0)])
def test_oblique_impact_spin(e_n, e_t, mu):
    # touching disks at 30 degrees, relative velocity with normal and tangential parts, initial spins
    ang = np.deg2rad(30.0)
    n = np.array([np.cos(ang), np.sin(ang)])
    r1, r2 = 0.5, 0.7
    x1 = np.array([4.0, 4.0])
    x2 = x1 + (r1 + r2) * n
    w1, w2 = 0.4, -1.1
    case = make_case(contact={"restitution_normal": e_n, "restitution_tangential": e_t, "friction": mu})
    st = two_disks(x1, x2, [0, 0], [0, 0], r1=r1, r2=r2, w=np.array([w1, w2]))
    v1, v2 = zero_momentum([-1.2, 0.2], *st.mass)
    st.v[0], st.v[1] = v1, v2
    L0 = (st.inertia * st.w[:, 2]).sum() + sum(cross2(x, st.mass[k] * st.v[k]) for k, x in enumerate([x1, x2]))
    exp = impact_solution(v1, v2, w1, w2, n, *st.mass, *st.inertia, r1, r2, e_n, e_t, mu)
    stp = stepper_for(case, st)
    stp.step(st)
    np.testing.assert_allclose(st.v[0], exp[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(st.v[1], exp[1], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(st.w[:, 2], [exp[2], exp[3]], rtol=1e-10, atol=1e-13)
    # angular momentum about the origin is conserved by the impact (positions at the impact instant)
    L1 = (st.inertia * st.w[:, 2]).sum() + sum(cross2(x, st.mass[k] * st.v[k]) for k, x in enumerate([x1, x2]))
    assert L1 == pytest.approx(L0, rel=1e-12, abs=1e-14)
    if mu == 10.0:  # sticking: tangential contact-point velocity reversed by e_t exactly
        t = np.array([-n[1], n[0]])
        ut0 = (v2 - v1) @ t - (r1 * w1 + r2 * w2)
        ut1 = (st.v[1] - st.v[0]) @ t - (r1 * st.w[0, 2] + r2 * st.w[1, 2])
        assert ut1 == pytest.approx(-e_t * ut0, rel=1e-10, abs=1e-13)


def test_elastic_gas_pair_conserves_energy_with_a_gap():
    # e_n = 1 with the impact inside the step (gap > 0): velocities still exactly exchanged
    case = make_case(contact={"restitution_normal": 1.0})
    st = two_disks([3.0, 5.0], [4.0 + 0.0007, 5.0], [1.0, 0.0], [-1.0, 0.0])
    stp = stepper_for(case, st)
    for _ in range(3):
        stp.step(st)
    np.testing.assert_allclose(st.v, [[-1.0, 0.0], [1.0, 0.0]], rtol=1e-13, atol=1e-14)


def test_no_impulse_when_the_gap_does_not_close():
    # approaching, but the gap is larger than one step of travel: no force, free flight
    case = make_case(contact={"restitution_normal": 1.0})
    st = two_disks([3.0, 5.0], [4.0 + 0.003, 5.0], [1.0, 0.0], [-1.0, 0.0])
    stp = stepper_for(case, st)
    rep = stp.step(st)
    assert rep.n_active == 1 and rep.n_contacts == 0
    np.testing.assert_array_equal(st.v, [[1.0, 0.0], [-1.0, 0.0]])
