"""The local Signorini-Coulomb problem and the Gauss-Seidel kernel, on hand-made contacts."""

import numpy as np
import pytest

from cdsim.core import cd2d


def one_contact(v_free_j, m=2.0, r=0.5, rotation=True, mu=0.4, cn=0.0):
    """Grain j pressed onto a fixed grain i (inv_m = inv_I = 0) along -n; n = +y."""
    n = 1
    ci = np.array([0], np.int32)
    cj = np.array([1], np.int32)
    nx, ny = np.array([0.0]), np.array([1.0])
    I = 0.5 * m * r * r
    inv_m = np.array([0.0, 1.0 / m])
    inv_I = np.array([0.0, 1.0 / I if rotation else 0.0])
    wnn = 1.0 / m
    wtt = 1.0 / m + (r * r / I if rotation else 0.0)
    arrays = dict(
        n=n, ci=ci, cj=cj, nx=nx, ny=ny, dsx=np.zeros(1), dsy=np.zeros(1), rci=np.array([r]), rcj=np.array([r]),
        wn=np.array([1.0 / wnn]), wt=np.array([1.0 / wtt]), cn=np.array([cn]), ct=np.zeros(1), Pn=np.zeros(1),
        Pt=np.zeros(1), mu=mu, v=np.array([[0.0, 0.0], v_free_j], float), w=np.zeros(2), inv_m=inv_m, inv_I=inv_I)
    return arrays


def solve(a, tol=1e-14):
    z2 = np.zeros((2, 2))
    it, conv, crit = cd2d.nlgs_solve_2d(
        a["n"], a["ci"], a["cj"], a["nx"], a["ny"], a["dsx"], a["dsy"], a["rci"], a["rcj"], a["wn"], a["wt"], a["cn"],
        a["ct"], a["Pn"], a["Pt"], a["mu"], a["v"], a["w"], a["inv_m"], a["inv_I"], z2.copy(), z2.copy(),
        np.full((2, 2), np.inf), False, np.zeros(1), np.zeros(1), np.zeros(1), 0.0, 1.0, tol, 1, 100, False)
    return it, conv


@pytest.mark.parametrize("rotation,factor", [(False, 1.0), (True, 3.0)])
@pytest.mark.parametrize("ratio", [0.98, 1.02])
def test_stick_slip_threshold(rotation, factor, ratio):
    """A grain loaded by N (normal, towards the support) and T (tangential) over one step dt:
    v_free = dt (T t - N n)/m with the contact frame n = +y, t = (-n_y, n_x) = -x. Without rotation it
    sticks iff T <= mu N; a free disk (I = m r^2/2) can roll, so the contact only needs the tangential force
    T/3 and sticks iff T <= 3 mu N."""
    m, dt, N, mu = 2.0, 1e-3, 10.0, 0.4
    T = ratio * factor * mu * N
    a = one_contact([-dt * T / m, -dt * N / m], m=m, rotation=rotation, mu=mu)
    solve(a)
    Pn, Pt = a["Pn"][0], a["Pt"][0]
    assert Pn == pytest.approx(N * dt, rel=1e-12)
    r = 0.5
    u_t = -a["v"][1, 0] - r * a["w"][1]  # contact point of j (c_j = -r n) relative to the support, along t
    if ratio < 1:
        assert abs(Pt) < mu * Pn
        assert abs(u_t) < 1e-14
        assert -Pt == pytest.approx(T * dt / factor, rel=1e-10)
    else:
        assert Pt == pytest.approx(-mu * Pn, rel=1e-12)
        assert u_t > 0  # slides in the direction of the load
        assert a["v"][1, 1] == pytest.approx(0.0, abs=1e-15)  # no penetration


def test_separating_contact_has_no_force():
    a = one_contact([0.3, 0.01])
    solve(a)
    assert a["Pn"][0] == 0.0 and a["Pt"][0] == 0.0
    np.testing.assert_array_equal(a["v"][1], [0.3, 0.01])


def test_predicted_gap_target():
    # a potential contact with gap g may close by at most g within the step: u_n^+ = -g/dt when pushed harder
    dt, g = 1e-3, 2e-4
    a = one_contact([0.0, -1.0], cn=-g / dt)
    solve(a)
    assert a["v"][1, 1] == pytest.approx(-g / dt, rel=1e-12)


def test_chain_converges_independently_of_order():
    """Simultaneous impact on a resting chain (Newton's cradle, e_n = 0 targets): CD solves all contacts of a
    step at once. For equal masses and u_n^+ = 0 targets the unique solution moves the whole chain at
    v0/N; Gauss-Seidel reaches it to the tolerance whatever the contact order."""
    N = 5
    m = 1.0
    for order in (np.arange(N - 1), np.arange(N - 1)[::-1], np.array([2, 0, 3, 1])):
        ci = order.astype(np.int32)
        cj = (order + 1).astype(np.int32)
        k = len(order)
        v = np.zeros((N, 2))
        v[0, 0] = 1.0
        z = np.zeros(k)
        args = (k, ci, cj, np.ones(k), np.zeros(k), z.copy(), z.copy(), np.full(k, 0.5), np.full(k, 0.5),
                np.full(k, 0.5), np.full(k, 1 / 6), z.copy(), z.copy(), z.copy(), z.copy(), 0.0, v, np.zeros(N),
                np.full(N, 1 / m), np.full(N, 8.0), np.zeros((2, 2)), np.zeros((2, 2)), np.full((2, 2), np.inf),
                False, z, z, z, 0.0, 1.0, 1e-12, 1, 100000, True)
        it, conv, crit = cd2d.nlgs_solve_2d(*args)
        assert conv
        np.testing.assert_allclose(v[:, 0], np.full(N, 1.0 / N), atol=1e-10)
