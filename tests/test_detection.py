"""Contact detection against brute force, neighbour-list validity, warm-start transfer."""

import numpy as np
import pytest

from cdsim.config import Uniform
from cdsim.core.broadphase import brute_force_pairs
from cdsim.detect import Detector, pair_keys, transfer_warm_start, unlisted_gap_bound
from cdsim.generate import generate_positions, sample_radii
from cdsim.initial import state_from_arrays
from cdsim.state import PairList


def random_state(n, tilt, phi, seed, rmin=0.6, rmax=1.4, aspect=1.0):
    rng = np.random.default_rng(seed)
    r = sample_radii(Uniform(distribution="uniform", min=rmin, max=rmax), n, rng)
    area = np.pi * np.sum(r ** 2) / phi
    Ly = np.sqrt(area / aspect)
    Lx = area / Ly
    h = np.array([[Lx, tilt * Lx], [0.0, Ly]])
    s = generate_positions(r, h, rng)
    st = state_from_arrays(s @ h.T, r, h)
    return st


def pair_set(pi, pj, shift, n):
    return set(zip(pi[:n].tolist(), pj[:n].tolist(), map(tuple, shift[:n].tolist()), strict=True))


@pytest.mark.parametrize("n,tilt,phi,margin,aspect", [
    (300, 0.0, 0.6, 0.5, 1.0), (300, 0.37, 0.7, 0.3, 1.0), (250, -0.49, 0.5, 1.0, 2.5),
    (200, 0.5, 0.75, 0.05, 0.4), (4, 0.2, 0.3, 0.2, 1.0), (3, -0.3, 0.2, 0.5, 1.0),
])
def test_cell_list_equals_brute_force(n, tilt, phi, margin, aspect):
    st = random_state(n, tilt, phi, seed=n + abs(int(100 * tilt)))
    det = Detector(2, n)
    det.rebuild(st, margin)
    cap = 40 * n + 100
    bi = np.zeros(cap, np.int32)
    bj = np.zeros(cap, np.int32)
    bs = np.zeros((cap, 2), np.int32)
    nb = brute_force_pairs(st.s, st.radius, st.h, margin, bi, bj, bs)
    got = pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n)
    want = pair_set(bi, bj, bs, nb)
    assert st.pairs.n == len(got), "duplicate pairs in the cell list"
    assert got == want
    assert nb > 0 or n < 10  # tiny cells may hold no close pair (covered by the next test)


def test_tiny_cell_finds_pairs_through_every_image():
    # 2 grains in a cell 4.2 radii wide: grain 1 touches grain 0 directly and through an image along x
    h = np.diag([4.2, 10.0])
    st = state_from_arrays([[1.0, 5.0], [3.1, 5.0]], [1.0, 1.0], h)
    det = Detector(2, 2)
    det.rebuild(st, 0.2)
    got = pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n)
    assert got == {(0, 1, (0, 0)), (0, 1, (-1, 0))}


def test_capacity_regrow():
    st = random_state(400, 0.1, 0.75, seed=5)
    det = Detector(2, 400)
    det.capacity = 16  # far too small: must regrow and retry, never lose pairs
    det.rebuild(st, 0.5)
    cap = 40 * 400
    bi, bj, bs = np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, 2), np.int32)
    nb = brute_force_pairs(st.s, st.radius, st.h, 0.5, bi, bj, bs)
    assert pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n) == pair_set(bi, bj, bs, nb)


def test_unlisted_pairs_respect_the_gap_bound():
    # deform the cell and move the grains; every pair outside the list must have a gap >= the bound
    st = random_state(300, 0.2, 0.6, seed=9)
    det = Detector(2, 300)
    margin = 0.6
    det.rebuild(st, margin)
    rng = np.random.default_rng(3)
    F = np.array([[1.03, 0.04], [0.0, 0.97]])
    st.h = F @ st.h
    disp = rng.normal(scale=0.05, size=st.s.shape)
    st.disp += disp
    st.s = (st.s + disp @ np.linalg.inv(st.h).T) % 1.0
    bound = unlisted_gap_bound(st)
    listed = pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n)
    cap = 40 * 300
    bi, bj, bs = np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, 2), np.int32)
    nb = brute_force_pairs(st.s, st.radius, st.h, max(bound, 0.0) + 1e-9, bi, bj, bs)
    close = pair_set(bi, bj, bs, nb)
    # pairs closer than the bound must all be in the list (shifts change only with wrapping, which we
    # undo here by comparing without the shift for the few pairs whose grains wrapped)
    missing = {(i, j) for (i, j, _) in close} - {(i, j) for (i, j, _) in listed}
    assert bound > 0.0
    assert not missing


def test_warm_start_transfer_by_key():
    old = PairList.empty(2, 8)
    old.pi[:3] = [0, 1, 2]
    old.pj[:3] = [5, 6, 7]
    old.shift[:3] = [[0, 0], [1, -1], [0, 1]]
    old.P[:3, 0] = [1.0, 2.0, 3.0]
    old.P[:3, 1] = [0.1, 0.2, 0.3]
    old.tangent[:3] = [[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]]
    old.n = 3
    new = PairList.empty(2, 8)
    new.pi[:4] = [2, 1, 1, 0]
    new.pj[:4] = [7, 6, 6, 5]
    new.shift[:4] = [[0, 1], [1, 0], [1, -1], [0, 0]]
    new.n = 4
    assert transfer_warm_start(old, new, 10) == 3
    np.testing.assert_array_equal(new.P[:4, 0], [3.0, 0.0, 2.0, 1.0])
    np.testing.assert_array_equal(new.P[:4, 1], [0.3, 0.0, 0.2, 0.1])
    np.testing.assert_array_equal(new.tangent[:4], [[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    k = pair_keys(new.pi[:4], new.pj[:4], new.shift[:4], 10)
    assert len(set(k.tolist())) == 4
