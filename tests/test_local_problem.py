"""The local Signorini-Coulomb problem and the Gauss-Seidel solve, on hand-made contacts, in 2D and 3D, with
the d-specialised sweeps and the generic reference sweep (kernel 0)."""

import numpy as np
import pytest
from helpers import hand_contacts, solve_hand

KERNELS = [None, 0]  # the scene's specialised sweep, the reference sweep


def one_contact(v_free_j, m=2.0, r=0.5, rotation=True, mu=0.4, cn=0.0, dim=2, inertia_factor=None):
    """Grain j pressed onto a fixed grain i (inv_m = inv_I = 0) along -n; n = +y."""
    k = inertia_factor if inertia_factor is not None else (0.5 if dim == 2 else 0.4)
    I = k * m * r * r
    inv_m = np.array([0.0, 1.0 / m])
    inv_I = np.array([0.0, 1.0 / I if rotation else 0.0])
    n = np.zeros(dim)
    n[1] = 1.0
    target = np.zeros((1, dim))
    target[0, 0] = cn
    C = hand_contacts([0], [1], [n], [r], [r], inv_m, inv_I, targets=target)
    v = np.zeros((2, dim))
    v[1] = v_free_j
    return dict(C=C, v=v, w=np.zeros((2, 3)), inv_m=inv_m, inv_I=inv_I, mu=mu, I=I, r=r)


def solve(a, tol=1e-14, kernel=None):
    return solve_hand(a["C"], a["v"], a["w"], a["inv_m"], a["inv_I"], a["mu"], tol=tol, kernel=kernel)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("rotation,factor", [(False, 1.0), (True, 3.0)])
@pytest.mark.parametrize("ratio", [0.98, 1.02])
def test_stick_slip_threshold(rotation, factor, ratio, kernel):
    """A disk loaded by N (normal, towards the support) and T (tangential) over one step dt:
    v_free = dt (T t - N n)/m with the contact frame n = +y, t = z x n = -x. Without rotation it
    sticks iff T <= mu N; a free disk (I = m r^2/2) can roll, so the contact only needs the tangential force
    T/3 and sticks iff T <= 3 mu N."""
    m, dt, N, mu = 2.0, 1e-3, 10.0, 0.4
    T = ratio * factor * mu * N
    a = one_contact([-dt * T / m, -dt * N / m], m=m, rotation=rotation, mu=mu)
    solve(a, kernel=kernel)
    Pn, Pt = a["C"].P[0]
    assert Pn == pytest.approx(N * dt, rel=1e-12)
    r = 0.5
    u_t = -a["v"][1, 0] - r * a["w"][1, 2]  # contact point of j (c_j = -r n) relative to the support, along t
    if ratio < 1:
        assert abs(Pt) < mu * Pn
        assert abs(u_t) < 1e-14
        assert -Pt == pytest.approx(T * dt / factor, rel=1e-10)
    else:
        assert Pt == pytest.approx(-mu * Pn, rel=1e-12)
        assert u_t > 0  # slides in the direction of the load
        assert a["v"][1, 1] == pytest.approx(0.0, abs=1e-15)  # no penetration


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("rotation,factor", [(False, 1.0), (True, 3.5)])
@pytest.mark.parametrize("ratio", [0.98, 1.02])
@pytest.mark.parametrize("angle", [0.0, 0.7, 2.3, 4.0])
def test_stick_slip_threshold_sphere_any_direction(rotation, factor, ratio, angle, kernel):
    """A sphere pressed by N onto a fixed sphere (n = +y) and pulled by T in the tangent plane along
    (cos a, 0, sin a): without rotation it sticks iff T <= mu N; a free sphere (I = 2/5 m r^2) rolls, the
    contact needs only T/(1 + m r^2/I) = T/3.5 and sticks iff T <= 3.5 mu N. The tangential impulse is
    anti-parallel to the load whatever the direction, and the frame's own t1 (not aligned with it) does
    not matter: the projection is on the Coulomb DISK."""
    m, dt, N, mu, r = 2.0, 1e-3, 10.0, 0.4, 0.5
    T = ratio * factor * mu * N
    e = np.array([np.cos(angle), 0.0, np.sin(angle)])
    a = one_contact(dt * (T * e - N * np.array([0, 1.0, 0])) / m, m=m, rotation=rotation, mu=mu, dim=3)
    solve(a, kernel=kernel)
    C = a["C"]
    Pn = C.P[0, 0]
    Pt_world = C.P[0, 1] * C.frame[0, 1] + C.P[0, 2] * C.frame[0, 2]
    assert Pn == pytest.approx(N * dt, rel=1e-12)
    # slip velocity of j's contact point (c_j = -r n) relative to the fixed support
    n = np.array([0, 1.0, 0])
    u = a["v"][1] + np.cross(a["w"][1], -r * n)
    u_t = u - (u @ n) * n
    np.testing.assert_allclose(np.cross(Pt_world, e), 0.0, atol=1e-15)
    assert Pt_world @ e < 0
    if ratio < 1:
        assert np.linalg.norm(Pt_world) < mu * Pn
        assert np.linalg.norm(u_t) < 1e-13
        assert np.linalg.norm(Pt_world) == pytest.approx(T * dt / factor, rel=1e-10)
    else:
        assert np.linalg.norm(Pt_world) == pytest.approx(mu * Pn, rel=1e-12)
        assert u_t @ e > 0 and np.linalg.norm(np.cross(u_t, e)) < 1e-12  # slides along the load
        assert a["v"][1, 1] == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("dim", [2, 3])
def test_separating_contact_has_no_force(dim):
    vj = [0.3, 0.01] if dim == 2 else [0.3, 0.01, -0.2]
    a = one_contact(vj, dim=dim)
    solve(a)
    assert np.all(a["C"].P[0] == 0.0)
    np.testing.assert_array_equal(a["v"][1], vj)


@pytest.mark.parametrize("dim", [2, 3])
def test_predicted_gap_target(dim):
    # a potential contact with gap g may close by at most g within the step: u_n^+ = -g/dt when pushed harder
    dt, g = 1e-3, 2e-4
    vj = np.zeros(dim)
    vj[1] = -1.0
    a = one_contact(vj, cn=-g / dt, dim=dim)
    solve(a)
    assert a["v"][1, 1] == pytest.approx(-g / dt, rel=1e-12)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("dim", [2, 3])
def test_chain_converges_independently_of_order(dim, kernel):
    """Simultaneous impact on a resting chain (Newton's cradle, e_n = 0 targets): CD solves all contacts of a
    step at once. For equal masses and u_n^+ = 0 targets the unique solution moves the whole chain at
    v0/N; Gauss-Seidel reaches it to the tolerance whatever the contact order."""
    N = 5
    m = 1.0
    for order in (np.arange(N - 1), np.arange(N - 1)[::-1], np.array([2, 0, 3, 1])):
        k = len(order)
        normals = np.zeros((k, dim))
        normals[:, 0] = 1.0
        C = hand_contacts(order, order + 1, normals, np.full(k, 0.5), np.full(k, 0.5), np.full(N, 1 / m),
                          np.full(N, 8.0))
        v = np.zeros((N, dim))
        v[0, 0] = 1.0
        it, conv, crit = solve_hand(C, v, np.zeros((N, 3)), np.full(N, 1 / m), np.full(N, 8.0), 0.0, tol=1e-12,
                                    max_it=100000, use_max=True, kernel=kernel)
        assert conv
        np.testing.assert_allclose(v[:, 0], np.full(N, 1.0 / N), atol=1e-10)
        np.testing.assert_array_equal(v[:, 1:], 0.0)
