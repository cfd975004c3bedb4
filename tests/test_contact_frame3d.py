"""The 3D contact frame: orthonormal and right-handed, and continuous along a persisting contact whose normal
turns, also where the coordinate axis least aligned with n switches (there the deterministic fresh tangent
jumps, the transported one must not), so that the warm-start components (P_t1, P_t2) keep their meaning."""

import numpy as np

from cdsim.core.contact import DIM, fresh_tangent, set_frame


def frame_of(n, prev):
    F = np.zeros((1, 3, 3))
    set_frame(DIM[3], F, 0, np.asarray(n, float), float(np.linalg.norm(n)), np.asarray(prev, float))
    return F[0]


def test_frame_is_orthonormal_and_right_handed():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = rng.standard_normal(3)
        prev = rng.standard_normal(3) if rng.random() < 0.5 else np.zeros(3)
        F = frame_of(n, prev)
        np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(np.cross(F[0], F[1]), F[2], atol=1e-14)
        np.testing.assert_allclose(F[0], n / np.linalg.norm(n), atol=1e-15)


def test_transported_tangent_is_continuous_where_the_fresh_one_jumps():
    # n turns in a plane through the direction where |n_x| = |n_y| are both smallest: the fresh tangent's
    # reference axis switches from x to y half way
    steps = np.linspace(-0.2, 0.2, 401)
    dtheta = steps[1] - steps[0]
    t1 = np.zeros(3)
    jumps_fresh = []
    for k, a in enumerate(steps):
        n = np.array([0.3 + a, 0.3 - a, 1.0])
        F = frame_of(n, t1)
        if k:
            # the transported t1 turns no faster than the normal does
            assert np.linalg.norm(F[1] - t1) <= 2.0 * dtheta
        t1 = F[1]
        fresh = np.zeros(3)
        fresh_tangent(DIM[3], n / np.linalg.norm(n), fresh)
        jumps_fresh.append(fresh)
    jumps = np.linalg.norm(np.diff(np.array(jumps_fresh), axis=0), axis=1)
    assert jumps.max() > 0.5  # the deterministic basis does jump here: the test would catch a non-transported t1


def test_warm_start_impulse_keeps_its_world_direction():
    """The tangential impulse written in the transported frame of the next step points (almost) where it
    pointed: the change is of the order of the rotation of the normal."""
    n0 = np.array([0.2, -0.5, 0.8])
    F0 = frame_of(n0, np.zeros(3))
    P_t = np.array([0.7, -0.4])           # (P_t1, P_t2) of the last step
    world0 = P_t[0] * F0[1] + P_t[1] * F0[2]
    rot = 1e-3
    n1 = n0 + rot * np.array([1.0, 0.3, -0.2])
    F1 = frame_of(n1, F0[1])
    world1 = P_t[0] * F1[1] + P_t[1] * F1[2]
    assert np.linalg.norm(world1 - world0) <= 3 * rot * np.linalg.norm(world0)
