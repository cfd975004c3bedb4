"""3D contact detection (cell lists in reduced coordinates of a tilted upper-triangular 3x3 h) against brute
force over all 27 images."""

import numpy as np
import pytest

from cdsim.config import Uniform
from cdsim.core.broadphase import brute_force_pairs
from cdsim.detect import Detector
from cdsim.generate import generate_positions, sample_radii
from cdsim.initial import state_from_arrays


def random_state3(n, tilts, phi, seed, rmin=0.6, rmax=1.4, aspect=(1.0, 1.0)):
    rng = np.random.default_rng(seed)
    r = sample_radii(Uniform(distribution="uniform", min=rmin, max=rmax), n, rng)
    vol = 4.0 / 3.0 * np.pi * np.sum(r ** 3) / phi
    Lz = (vol / (aspect[0] * aspect[1])) ** (1 / 3)
    Lx, Ly = aspect[0] * Lz, aspect[1] * Lz
    txy, txz, tyz = tilts
    h = np.array([[Lx, txy * Lx, txz * Lx], [0.0, Ly, tyz * Ly], [0.0, 0.0, Lz]])
    s = generate_positions(r, h, rng)
    return state_from_arrays(s @ h.T, r, h)


def pair_set(pi, pj, shift, n):
    return set(zip(pi[:n].tolist(), pj[:n].tolist(), map(tuple, shift[:n].tolist()), strict=True))


@pytest.mark.parametrize("n,tilts,phi,margin,aspect", [
    (400, (0.0, 0.0, 0.0), 0.3, 0.5, (1.0, 1.0)),
    (400, (0.37, -0.21, 0.45), 0.4, 0.3, (1.0, 1.0)),
    (300, (-0.49, 0.5, -0.3), 0.35, 1.0, (2.0, 0.7)),
    (250, (0.5, 0.44, 0.5), 0.45, 0.05, (0.6, 1.5)),
    (60, (0.2, -0.4, 0.1), 0.3, 0.4, (1.0, 1.0)),
])
def test_cell_list_equals_brute_force_3d(n, tilts, phi, margin, aspect):
    st = random_state3(n, tilts, phi, seed=n + int(100 * abs(tilts[0])))
    det = Detector(3, n)
    det.rebuild(st, margin)
    cap = 80 * n + 100
    bi = np.zeros(cap, np.int32)
    bj = np.zeros(cap, np.int32)
    bs = np.zeros((cap, 3), np.int32)
    nb = brute_force_pairs(st.s, st.radius, st.h, margin, bi, bj, bs)
    assert nb <= cap
    got = pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n)
    want = pair_set(bi, bj, bs, nb)
    assert st.pairs.n == len(got), "duplicate pairs in the cell list"
    assert got == want
    assert nb > n / 4
    # pairs through a periodic image exist in every case, along each axis
    shifts = np.array([k[2] for k in got])
    assert all(np.any(shifts[:, a] != 0) for a in range(3))


def test_tiny_cell_finds_pairs_through_every_image_3d():
    # 2 spheres in a cell 4.4 radii long along x: sphere 1 touches sphere 0 directly and through an image
    h = np.diag([4.4, 10.0, 10.0])
    h[0, 2] = 1.0  # a_3 tilted along x: the image shift is still found
    st = state_from_arrays([[1.0, 5.0, 5.0], [3.2, 5.0, 5.0]], [1.0, 1.0], h)
    det = Detector(3, 2)
    det.rebuild(st, 0.3)
    got = pair_set(st.pairs.pi, st.pairs.pj, st.pairs.shift, st.pairs.n)
    assert got == {(0, 1, (0, 0, 0)), (0, 1, (-1, 0, 0))}


def test_collapsing_small_gas_caps_the_margin_instead_of_failing(tmp_path):
    """60 spheres collapsing under stress control: the speed-driven search margin would need a cell wider
    than this one for a few steps (docs/hard-cases.md, finding 9). The Stepper caps the margin by the room the
    cell leaves (rebuilding more often) as long as it covers the alert distance: the run goes on, and no
    contact is missed (overlaps stay within the allowance)."""
    from cdsim.config import load_case
    from cdsim.run import run_case

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    case = load_case(root / "configs" / "hard" / "shear_friction_3d.toml",
                     ["particles.count=60", "cell.packing_fraction=0.3", "contact.friction=0.0",
                      "stages=[{until={time=0.01}, control={xx={stress=1e4}, "
                      "yy={stress=1e4}, zz={stress=1e4}, xy={stress=0.0}, xz={stress=0.0}, yz={stress=0.0}}}]"])
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    import pandas as pd

    log = pd.read_csv(tmp_path / "run" / "log.csv")
    assert log["max_overlap"].max() < 2e-3 * 2e-3  # < 1e-3 <d> (allowance max(1e-4, tol) <d>, tol 1e-4)
    assert log["packing_fraction"].iloc[-1] > 0.5
