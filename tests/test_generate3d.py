"""The initial-sample generator in 3D (spheres): no overlap through any of the 27 images of a tilted cell,
exact packing fraction, bitwise determinism, reduced coordinates in [0, 1), and the packing fraction the
case schema promises (config.MAX_GENERATED_PACKING_FRACTION[3]) reached for every radius distribution.

The oracles are plain numpy and independent of the kernels' cell lists: all pairs and the 27 shifts
n in {-1, 0, 1}^3 (exact when every perpendicular width exceeds twice the interaction distance, checked:
then |n_k| >= 2 puts the image farther than a width), or the minimum-image convention in a cubic cell.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from helpers import MODELS

from cdsim.config import MAX_GENERATED_PACKING_FRACTION
from cdsim.generate import (
    GenerationError,
    generate_positions,
    generate_sample,
    grain_volumes,
    perpendicular_widths,
    sample_radii,
)

UNIFORM = MODELS["uniform"]
#: a strongly tilted upper-triangular cell shape (columns = basis vectors), every tilt nonzero
TILT = np.array([[1.0, 0.45, -0.35], [0.0, 0.9, 0.4], [0.0, 0.0, 1.1]])


def clearance_27(radii, h, s) -> float:
    """Brute force over all pairs i < j and the 27 images n in {-1, 0, 1}^3, plus every grain and its own 26
    images: min |h (s_j + n - s_i)| - r_i - r_j."""
    r = np.asarray(radii, float)
    n = r.shape[0]
    diff = s[None, :, :] - s[:, None, :]
    rsum = r[:, None] + r[None, :]
    upper = np.triu(np.ones((n, n), bool), 1)
    own = np.eye(n, dtype=bool)
    best = np.inf
    for shift in itertools.product((-1, 0, 1), repeat=3):
        l = (diff + np.array(shift, float)) @ h.T
        clear = np.sqrt(np.einsum("ijk,ijk->ij", l, l)) - rsum
        mask = (upper | own) if any(shift) else upper
        best = min(best, float(clear[mask].min()))
    return best


def clearance_min_image(radii, L, s) -> float:
    """Cubic cell h = L I wider than twice the interaction distance: the nearest image is the only one."""
    r = np.asarray(radii, float)
    best = np.inf
    for a in range(0, len(r), 500):
        d = s[None, :, :] - s[a:a + 500, None, :]
        d -= np.round(d)
        dist = L * np.sqrt(np.einsum("ijk,ijk->ij", d, d))
        clear = dist - (r[a:a + 500, None] + r[None, :])
        idx = np.arange(a, min(a + 500, len(r)))
        clear[idx - a, idx] = np.inf
        best = min(best, float(clear.min()))
    return best


def assert_in_unit_cell(s, n):
    assert s.shape == (n, 3) and s.dtype == np.float64
    assert np.all(s >= 0.0) and np.all(s < 1.0)


# --------------------------------------------------------------------------- no overlap
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("phi", [0.3, 0.45])
def test_no_overlap_tilted_3d_all_27_images(model, phi):
    rng = np.random.default_rng(31)
    radii = sample_radii(MODELS[model], 300, rng)
    h = TILT * (grain_volumes(radii, 3).sum() / phi / np.linalg.det(TILT)) ** (1 / 3)
    assert grain_volumes(radii, 3).sum() / np.linalg.det(h) == pytest.approx(phi, rel=1e-12)
    gap = 1e-6 * radii.mean()
    assert perpendicular_widths(h).min() > 2 * (2 * radii.max() + gap)  # 27 images are then all of them
    s = generate_positions(radii, h, rng)
    assert_in_unit_cell(s, 300)
    assert clearance_27(radii, h, s) >= gap


def test_oracle_sees_an_overlap_through_a_tilted_3d_image():
    h = 10.0 * TILT
    s0 = np.array([0.5, 0.5, 0.98])
    delta = np.array([0.3, -0.4, 0.5])  # 0.71 apart, only through the image shifted by a_3
    s1 = np.mod(s0 + np.linalg.solve(h, delta), 1.0)
    assert np.linalg.norm(h @ (s1 - s0)) > 5.0
    assert clearance_27(np.ones(2), h, np.array([s0, s1])) == pytest.approx(np.linalg.norm(delta) - 2.0)


@pytest.mark.parametrize("model", ["uniform", "lognormal"])
def test_no_overlap_3000_spheres_cubic(model):
    radii, h, s = generate_sample(MODELS[model], 3000, 3, seed=5, packing_fraction=0.4)
    assert_in_unit_cell(s, 3000)
    assert np.count_nonzero(h - np.diag(np.diag(h))) == 0
    assert clearance_min_image(radii, h[0, 0], s) >= 1e-6 * radii.mean()


@pytest.mark.parametrize("model", list(MODELS))
def test_reaches_the_schema_bound_for_every_distribution(model):
    """The bound `cdsim validate` enforces in 3D is really reached (quickly) by the generator."""
    phi = MAX_GENERATED_PACKING_FRACTION[3]
    radii, h, s = generate_sample(MODELS[model], 400, 3, seed=8, packing_fraction=phi)
    assert grain_volumes(radii, 3).sum() / np.linalg.det(h) == pytest.approx(phi, rel=1e-12)
    assert clearance_27(radii, h, s) >= 1e-6 * radii.mean()


def test_random_close_packing_is_refused():
    with pytest.raises(GenerationError, match="lower the packing fraction"):
        generate_sample(MODELS["mono"], 200, 3, seed=1, packing_fraction=0.70)


# --------------------------------------------------------------------------- packing fraction, determinism
@pytest.mark.parametrize("model", list(MODELS))
def test_packing_fraction_exact_3d(model):
    radii, h, _ = generate_sample(MODELS[model], 500, 3, seed=2, packing_fraction=0.4)
    assert h.shape == (3, 3) and np.array_equal(h, h[0, 0] * np.eye(3))
    assert (4.0 / 3.0) * np.pi * np.sum(radii**3) / np.linalg.det(h) == pytest.approx(0.4, rel=1e-12)


def test_given_3d_cell_is_kept():
    h = 14.0 * TILT
    radii, h2, s = generate_sample(UNIFORM, 200, 3, seed=4, h=h)
    np.testing.assert_array_equal(h2, h)
    assert clearance_27(radii, h2, s) >= 1e-6 * radii.mean()


def test_same_seed_bitwise_identical_3d():
    a = generate_sample(UNIFORM, 2000, 3, seed=9, packing_fraction=0.4)
    b = generate_sample(UNIFORM, 2000, 3, seed=9, packing_fraction=0.4)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    c = generate_sample(UNIFORM, 2000, 3, seed=10, packing_fraction=0.4)
    assert not np.array_equal(a[2], c[2])
    h = 16.0 * TILT
    r = np.full(300, 1.0)
    s1 = generate_positions(r, h, np.random.default_rng(3))
    s2 = generate_positions(r, h, np.random.default_rng(3))
    assert s1.tobytes() == s2.tobytes()


def test_10k_spheres_in_well_under_seconds():
    """Issue 12 asks for 10^5 spheres at 0.4 in seconds (measured ~1.5 s on 2 shared cores); 10^4 here
    (~0.2 s): the overlap removal is O(N) per sweep in numba, no Python loop over grains."""
    generate_sample(UNIFORM, 100, 3, seed=0, packing_fraction=0.4)  # compile / load the kernels
    t = time.perf_counter()
    radii, h, s = generate_sample(UNIFORM, 10_000, 3, seed=1, packing_fraction=0.4)
    wall = time.perf_counter() - t
    assert_in_unit_cell(s, 10_000)
    assert wall < 5.0, f"{wall:.2f} s for 10^4 spheres at 0.4"
