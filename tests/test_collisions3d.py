"""Binary collisions of spheres and the sphere rolling result, against the analytic rigid-body laws (seed §2.1,
eqs. 4-5), through the whole time step (Stepper) and through the solver on hand-made contacts."""

import numpy as np
import pytest
from helpers import hand_contacts, make_case3, solve_hand, stepper_for, two_spheres


def zero_momentum(du, m1, m2):
    du = np.asarray(du, float)
    return -m2 * du / (m1 + m2), m1 * du / (m1 + m2)


def angular_momentum(st, x):
    """Total angular momentum about the origin (spins + orbital), at positions x (N, 3)."""
    return (st.inertia[:, None] * st.w).sum(0) + np.cross(x, st.mass[:, None] * st.v).sum(0)


def impact_solution(v1, v2, w1, w2, n, m1, m2, I1, I2, r1, r2, e_n, e_t, mu):
    """One rigid-sphere impact: Newton restitution along n, Coulomb-limited tangential restitution (the
    tangential Delassus block is isotropic for spheres, so the impulse is along the tangential slip)."""
    du = v2 - v1
    om = r1 * w1 + r2 * w2
    u = du - np.cross(om, n)           # contact-point relative velocity, c_1 = r1 n, c_2 = -r2 n
    un = u @ n
    ut = u - un * n
    Pn = -(1 + e_n) * un / (1 / m1 + 1 / m2)
    Wtt = 1 / m1 + 1 / m2 + r1 ** 2 / I1 + r2 ** 2 / I2
    Pt = -(1 + e_t) * ut / Wtt
    if np.linalg.norm(Pt) > mu * Pn:
        Pt = -mu * Pn * ut / np.linalg.norm(ut)
    P = Pn * n + Pt
    torque_dir = np.cross(n, P)
    return (v1 - P / m1, v2 + P / m2, w1 - r1 * torque_dir / I1, w2 - r2 * torque_dir / I2)


@pytest.mark.parametrize("e_n", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("gap", [0.0, 1e-4])
def test_head_on_restitution_exact(e_n, gap):
    case = make_case3(contact={"restitution_normal": e_n})
    n = np.array([1.0, 2.0, -2.0]) / 3.0
    x1 = np.array([4.0, 4.0, 6.0])
    st = two_spheres(x1, x1 + (1.3 + gap) * n, [0, 0, 0], [0, 0, 0], r2=0.8)
    m1, m2 = st.mass
    st.v[0], st.v[1] = zero_momentum(-3.0 * n, m1, m2)
    v0 = st.v.copy()
    rep = stepper_for(case, st).step(st)
    assert (st.v[1] - st.v[0]) @ n == pytest.approx(3.0 * e_n, rel=1e-12, abs=1e-13)
    assert rep.drift < 1e-15
    np.testing.assert_allclose(st.v, -e_n * v0, rtol=1e-12, atol=1e-15)
    assert np.all(st.w == 0.0)


@pytest.mark.parametrize("e_n,e_t,mu", [(0.5, 0.0, 10.0), (1.0, 1.0, 10.0), (0.5, 0.5, 10.0), (0.5, 0.0, 0.05),
                                        (0.0, 0.0, 0.3), (1.0, 0.0, 0.0)])
def test_oblique_impact_spin(e_n, e_t, mu):
    """Touching spheres along an oblique normal, relative velocity with normal and tangential parts and spins
    about every axis: the step gives the analytic impulse; linear and angular momentum are conserved."""
    n = np.array([0.48, 0.6, 0.64])
    r1, r2 = 0.5, 0.7
    x1 = np.array([4.0, 4.0, 4.0])
    x2 = x1 + (r1 + r2) * n
    w1, w2 = np.array([0.4, -0.3, 0.9]), np.array([-1.1, 0.2, 0.5])
    case = make_case3(contact={"restitution_normal": e_n, "restitution_tangential": e_t, "friction": mu})
    st = two_spheres(x1, x2, [0, 0, 0], [0, 0, 0], r1=r1, r2=r2, w=np.array([w1, w2]))
    v1, v2 = zero_momentum([-1.2, 0.2, 0.5], *st.mass)
    st.v[0], st.v[1] = v1, v2
    x = np.array([x1, x2])
    L0 = angular_momentum(st, x)
    p0 = (st.mass[:, None] * st.v).sum(0)
    exp = impact_solution(v1, v2, w1, w2, n, *st.mass, *st.inertia, r1, r2, e_n, e_t, mu)
    stepper_for(case, st).step(st)
    np.testing.assert_allclose(st.v[0], exp[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(st.v[1], exp[1], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(st.w[0], exp[2], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(st.w[1], exp[3], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(angular_momentum(st, x), L0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose((st.mass[:, None] * st.v).sum(0), p0, atol=1e-15)


def test_elastic_pair_exchanges_velocities_with_a_gap():
    case = make_case3(contact={"restitution_normal": 1.0})
    st = two_spheres([3.0, 5.0, 5.0], [4.0 + 0.0007, 5.0, 5.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0])
    stp = stepper_for(case, st)
    for _ in range(3):
        stp.step(st)
    np.testing.assert_allclose(st.v, [[-1.0, 0, 0], [1.0, 0, 0]], rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("kernel", [None, 0])
@pytest.mark.parametrize("direction", [[1.0, 0.0, 0.0], [0.6, 0.0, -0.8]])
def test_sphere_ends_rolling_at_five_sevenths(kernel, direction):
    """A sphere launched sliding at v0 on a rough fixed sphere (n = +y), pressed by a constant load: friction
    slows it and spins it up until its contact point is at rest, then it rolls at v0 / (1 + I/(m r^2)) =
    5/7 v0 (I = 2/5 m r^2), with the kinetic energy 5/7 of the initial one."""
    m, r, mu, dt, N = 1.0, 0.5, 0.3, 1e-3, 5.0
    I = 0.4 * m * r * r
    inv_m = np.array([0.0, 1.0 / m])
    inv_I = np.array([0.0, 1.0 / I])
    e = np.asarray(direction)
    v0 = 2.0
    v = np.zeros((2, 3))
    v[1] = v0 * e
    w = np.zeros((2, 3))
    n = np.array([0.0, 1.0, 0.0])
    C = hand_contacts([0], [1], [n], [r], [r], inv_m, inv_I)
    for _ in range(5000):
        v[1] -= dt * N / m * n          # the load, in the free velocity
        solve_hand(C, v, w, inv_m, inv_I, mu, tol=1e-15, kernel=kernel)
        slip = v[1] + np.cross(w[1], -r * n)
        if np.linalg.norm(slip - (slip @ n) * n) < 1e-12:
            break
    ke = 0.5 * m * v[1] @ v[1] + 0.5 * I * w[1] @ w[1]
    assert ke == pytest.approx(5.0 / 7.0 * 0.5 * m * v0 ** 2, rel=1e-9)
    np.testing.assert_allclose(v[1], 5.0 / 7.0 * v0 * e, rtol=1e-9, atol=1e-12)
    # rolling without sliding: w r = n x v
    np.testing.assert_allclose(w[1] * r, 5.0 / 7.0 * v0 * np.cross(n, e), rtol=1e-9, atol=1e-12)
