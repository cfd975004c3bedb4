"""Initial sample generation (cdsim.generate, cdsim.core.generate).

Every no-overlap claim is checked by an independent brute-force numpy oracle: all pairs (i < j) and
every grain with its own images, through the image shifts n in {-R..R}^d, distances computed as
|h (s_j + n - s_i)|. R = 2 for the tiny cells, a superset of what can interact. R = 1 for the larger ones,
which is exact there: with s in [0, 1), a shift |n_k| >= 2 makes |s_j,k + n_k - s_i,k| > 1, hence a
centre distance above the perpendicular width w_k, itself above the interaction distance (checked).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from helpers import MODELS

from cdsim.config import Bidisperse, Lognormal, Mono, Uniform
from cdsim.generate import (
    GenerationError,
    cell_for_packing_fraction,
    generate_positions,
    generate_sample,
    grain_volumes,
    min_perpendicular_width,
    sample_radii,
)


def smallest_clearance(radii, h, s, reach=2):
    """Brute force: min over all pairs (i<j) and all shifts n in {-reach..reach}^d, and over every grain and
    its own images (n != 0), of |h (s_j + n - s_i)| - r_i - r_j. O(N^2 (2 reach + 1)^d), numpy only."""
    r = np.asarray(radii, float)
    s = np.asarray(s, float)
    h = np.asarray(h, float)
    n, d = s.shape
    diff = s[None, :, :] - s[:, None, :]  # (i, j, d): s_j - s_i
    rsum = r[:, None] + r[None, :]
    upper = np.triu(np.ones((n, n), bool), 1)
    diag = np.eye(n, dtype=bool)
    best = np.inf
    for shift in itertools.product(range(-reach, reach + 1), repeat=d):
        sh = np.array(shift, float)
        l = (diff + sh) @ h.T  # rows: h (s_j + n - s_i)
        dist = np.sqrt(np.einsum("ijk,ijk->ij", l, l))
        clear = dist - rsum
        mask = upper | diag if any(shift) else upper
        if mask.any():
            best = min(best, float(clear[mask].min()))
    return best


def check_sample(radii, h, s, gap, reach=None):
    if reach is None:  # R = 1 is exact when every width exceeds the largest interaction distance
        widths = 1.0 / np.linalg.norm(np.linalg.inv(h), axis=1)
        reach = 1 if widths.min() > 2 * (2 * radii.max() + gap) else 2
    assert s.shape == (radii.shape[0], h.shape[0])
    assert s.dtype == np.float64
    assert np.all(s >= 0.0) and np.all(s < 1.0), "reduced coordinates must lie in [0, 1)"
    clear = smallest_clearance(radii, h, s, reach)
    assert clear >= gap, f"overlap: smallest clearance {clear} < gap {gap}"
    return clear


# --------------------------------------------------------------------------- 1. no overlap
@pytest.mark.parametrize("phi", [0.3, 0.5, 0.75])
@pytest.mark.parametrize("model", list(MODELS))
def test_no_overlap_2d(model, phi):
    radii, h, s = generate_sample(MODELS[model], 500, 2, seed=7, packing_fraction=phi)
    check_sample(radii, h, s, 1e-6 * radii.mean())


def test_no_overlap_tilted_2d():
    rng = np.random.default_rng(3)
    radii = sample_radii(MODELS["uniform"], 400, rng)
    side = math.sqrt(grain_volumes(radii, 2).sum() / 0.6)
    h = np.array([[side, 0.3 * side], [0.0, side]])
    s = generate_positions(radii, h, rng)
    check_sample(radii, h, s, 1e-6 * radii.mean())
    # the same through generate_sample(h=...): the cell comes back unchanged
    r2, h2, s2 = generate_sample(MODELS["uniform"], 400, 2, seed=3, h=h)
    np.testing.assert_array_equal(h2, h)
    check_sample(r2, h2, s2, 1e-6 * r2.mean())


@pytest.mark.parametrize("model", ["mono", "lognormal"])
def test_no_overlap_3d(model):
    radii, h, s = generate_sample(MODELS[model], 300, 3, seed=11, packing_fraction=0.4)
    check_sample(radii, h, s, 1e-6 * radii.mean())


@pytest.mark.parametrize("model", ["mono", "lognormal"])
def test_no_overlap_strongly_tilted_dense_2d(model):
    """Perpendicular width 0.77 x the edge along axis 0: bins sized by edge lengths would miss pairs."""
    rng = np.random.default_rng(12)
    radii = sample_radii(MODELS[model], 700, rng)
    side = math.sqrt(grain_volumes(radii, 2).sum() / 0.75 / 0.6)
    h = np.array([[side, 0.5 * side], [0.0, 0.6 * side]])
    s = generate_positions(radii, h, rng)
    check_sample(radii, h, s, 1e-6 * radii.mean())


def test_oracle_sees_overlaps_through_images():
    """The oracle itself: overlaps that exist only through a periodic image (plain and tilted)."""
    h = np.array([[10.0, 0.0], [0.0, 10.0]])
    s = np.array([[0.01, 0.5], [0.99, 0.5]])  # 0.2 apart through the x image, 9.8 apart directly
    assert smallest_clearance(np.ones(2), h, s) == pytest.approx(0.2 - 2.0)
    ht = np.array([[10.0, 5.0], [0.0, 10.0]])
    s0 = np.array([0.5, 0.98])
    delta = np.array([0.3, 0.3])  # real separation 0.42, reached only through the tilted image a_2
    s1 = np.mod(s0 + np.linalg.solve(ht, delta), 1.0)
    assert np.linalg.norm(ht @ (s1 - s0)) > 5.0
    clear = smallest_clearance(np.ones(2), ht, np.array([s0, s1]))
    assert clear == pytest.approx(np.linalg.norm(delta) - 2.0)
    # a grain with its own image in a cell narrower than a diameter
    assert smallest_clearance(np.ones(1), np.diag([1.5, 10.0]), np.array([[0.3, 0.3]])) == pytest.approx(-0.5)


def test_no_overlap_tilted_3d():
    rng = np.random.default_rng(5)
    radii = sample_radii(MODELS["bidisperse"], 250, rng)
    side = (grain_volumes(radii, 3).sum() / 0.45) ** (1 / 3)
    h = side * np.array([[1.0, 0.4, -0.3], [0.0, 0.9, 0.45], [0.0, 0.0, 1.1]])
    s = generate_positions(radii, h, rng)
    check_sample(radii, h, s, 1e-6 * radii.mean())


@pytest.mark.parametrize(
    "count, h",
    [
        (3, np.array([[4.2, 0.0], [0.0, 4.2]])),  # 2.1 diameters wide, phi = 0.53
        (2, np.array([[4.1, 1.5], [0.0, 4.3]])),  # tilted, about 2 diameters across
        (4, np.array([[4.5, 0.0], [0.0, 4.5]])),
        (4, np.array([[4.6, 0.0, 0.0], [0.0, 4.6, 0.0], [0.0, 0.0, 4.6]])),  # 3D, 2.3 diameters
    ],
)
def test_no_overlap_tiny_cells(count, h):
    """A cell only ~2 diameters wide: a pair can be close through several images at once."""
    radii = np.ones(count)
    for seed in range(20):
        s = generate_positions(radii, h, np.random.default_rng(seed), gap=1e-3)
        check_sample(radii, h, s, 1e-3, reach=2)


def test_tiny_cell_with_larger_gap_sees_every_image():
    """3 grains, each pushed >= 0.05 from every image of the others (the oracle looks at 5^2 shifts)."""
    radii, h, s = generate_sample(Mono(distribution="mono", value=1.0), 3, 2, seed=2,
                                  h=[[4.3, 0.0], [0.0, 4.3]])
    s = generate_positions(radii, h, np.random.default_rng(0), gap=0.05)
    clear = check_sample(radii, h, s, 0.05, reach=2)
    assert clear < 4.3  # sanity: the oracle really measured something


def test_cell_narrower_than_a_grain_is_refused():
    with pytest.raises(GenerationError, match="own periodic image"):
        generate_positions(np.ones(2), np.array([[1.9, 0.0], [0.0, 10.0]]), np.random.default_rng(0))
    # tilted: both edges are long, but the perpendicular width is below one diameter
    h = np.array([[10.0, 9.9], [0.0, 1.95]])
    assert min_perpendicular_width(h) < 2.0
    with pytest.raises(GenerationError):
        generate_positions(np.ones(2), h, np.random.default_rng(0))


def test_bad_cell_matrices_are_refused():
    with pytest.raises(GenerationError, match="upper triangular"):
        generate_positions(np.ones(3), np.array([[10.0, 0.0], [1.0, 10.0]]), np.random.default_rng(0))
    with pytest.raises(GenerationError, match="diagonal"):
        generate_positions(np.ones(3), np.array([[10.0, 0.0], [0.0, -10.0]]), np.random.default_rng(0))
    with pytest.raises(GenerationError, match="exactly one"):
        generate_sample(MODELS["mono"], 10, 2, seed=0)


def test_min_perpendicular_width():
    side = 7.0
    h = np.array([[side, 0.3 * side], [0.0, side]])
    assert min_perpendicular_width(h) == pytest.approx(side / math.sqrt(1.09), rel=1e-14)
    assert min_perpendicular_width(np.diag([3.0, 5.0, 4.0])) == pytest.approx(3.0, rel=1e-15)


# --------------------------------------------------------------------------- 2. packing fraction
@pytest.mark.parametrize("dim, phi", [(2, 0.3), (2, 0.8), (3, 0.42), (3, 0.55)])
@pytest.mark.parametrize("model", list(MODELS))
def test_packing_fraction_exact(model, dim, phi):
    radii = sample_radii(MODELS[model], 1000, np.random.default_rng(1))
    h = cell_for_packing_fraction(radii, dim, phi)
    assert h.shape == (dim, dim)
    assert np.array_equal(h, h[0, 0] * np.eye(dim))
    vol = np.pi * radii**2 if dim == 2 else 4.0 / 3.0 * np.pi * radii**3
    assert vol.sum() / np.linalg.det(h) == pytest.approx(phi, rel=1e-12)


def test_generated_sample_has_requested_packing_fraction():
    radii, h, _ = generate_sample(MODELS["lognormal"], 800, 2, seed=4, packing_fraction=0.61)
    assert np.pi * np.sum(radii**2) / np.linalg.det(h) == pytest.approx(0.61, rel=1e-12)


# --------------------------------------------------------------------------- 3. reproducibility
@pytest.mark.parametrize("dim", [2, 3])
def test_same_seed_bitwise_identical(dim):
    a = generate_sample(MODELS["uniform"], 600, dim, seed=42, packing_fraction=0.5 if dim == 2 else 0.4)
    b = generate_sample(MODELS["uniform"], 600, dim, seed=42, packing_fraction=0.5 if dim == 2 else 0.4)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()
    c = generate_sample(MODELS["uniform"], 600, dim, seed=43, packing_fraction=0.5 if dim == 2 else 0.4)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[2], c[2])


def test_different_seed_changes_positions_of_mono_sample():
    a = generate_sample(MODELS["mono"], 200, 2, seed=1, packing_fraction=0.5)
    b = generate_sample(MODELS["mono"], 200, 2, seed=2, packing_fraction=0.5)
    np.testing.assert_array_equal(a[0], b[0])  # mono radii consume no randomness
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[2], b[2])


# --------------------------------------------------------------------------- 4. distributions
def test_mono_radii():
    r = sample_radii(Mono(distribution="mono", value=0.7), 50, np.random.default_rng(0))
    assert r.shape == (50,) and np.all(r == 0.7)


@pytest.mark.parametrize("count, fraction", [(1000, 0.5), (1001, 0.3), (7, 0.5), (10, 0.0), (10, 1.0),
                                             (999, 0.123)])
def test_bidisperse_count_exact_and_shuffled(count, fraction):
    m = Bidisperse(distribution="bidisperse", small=1.0, large=2.0, large_fraction=fraction)
    r = sample_radii(m, count, np.random.default_rng(9))
    assert r.shape == (count,)
    assert np.count_nonzero(r == 2.0) == round(count * fraction)
    assert np.count_nonzero(r == 1.0) == count - round(count * fraction)
    if count == 1000:  # random order: the large grains are not all at the front
        assert np.count_nonzero(r[:500] == 2.0) not in (0, 500)


def test_uniform_radii():
    lo, hi, n = 0.8, 1.2, 10_000
    r = sample_radii(Uniform(distribution="uniform", min=lo, max=hi), n, np.random.default_rng(5))
    assert r.shape == (n,)
    assert r.min() >= lo and r.max() <= hi
    # standard error of the mean of U(lo, hi): (hi - lo) / sqrt(12 n) = 1.15e-3; allow 4 standard errors
    se = (hi - lo) / math.sqrt(12 * n)
    assert abs(r.mean() - 0.5 * (lo + hi)) < 4 * se
    # uniform in radius (not in volume): each quarter of [lo, hi] holds ~n/4 (binomial sd 43); allow 5 sd
    counts = np.histogram(r, bins=4, range=(lo, hi))[0]
    assert np.all(np.abs(counts - n / 4) < 5 * math.sqrt(n * 0.25 * 0.75))


def test_lognormal_radii_truncated_by_resampling():
    median, sigma, n = 1.0, 0.5, 10_000
    lo, hi = median / 1.5, median * 1.5  # symmetric in ln r: the truncated median of ln r is still ln median
    m = Lognormal(distribution="lognormal", median=median, sigma=sigma, min=lo, max=hi)
    r = sample_radii(m, n, np.random.default_rng(8))
    assert r.shape == (n,)
    assert r.min() >= lo and r.max() <= hi
    # resampling, not clipping: clipping would put ~42% of the draws exactly on the bounds
    assert np.count_nonzero((r == lo) | (r == hi)) == 0
    # standard error of the sample median of the truncated normal: 1 / (2 f(0) sqrt(n)),
    # f(0) = phi(0) / (sigma (2 Phi(a) - 1)), a = ln 1.5 / sigma; allow 4 standard errors (~0.02)
    a = math.log(1.5) / sigma
    mass = math.erf(a / math.sqrt(2.0))
    f0 = 1.0 / math.sqrt(2 * math.pi) / (sigma * mass)
    se = 1.0 / (2 * f0 * math.sqrt(n))
    assert abs(np.median(np.log(r)) - math.log(median)) < 4 * se
    # the truncated distribution is flatter than the untruncated one: std of ln r below sigma
    assert np.std(np.log(r)) < sigma


def test_lognormal_one_sided_and_unbounded():
    r = sample_radii(Lognormal(distribution="lognormal", median=2.0, sigma=0.3, min=1.5), 5000,
                     np.random.default_rng(1))
    assert r.min() >= 1.5
    r = sample_radii(Lognormal(distribution="lognormal", median=2.0, sigma=0.3), 20_000, np.random.default_rng(1))
    # no truncation: std of ln r ~ sigma (standard error sigma / sqrt(2 n) = 1.5e-3; allow 4)
    assert abs(np.std(np.log(r)) - 0.3) < 4 * 0.3 / math.sqrt(2 * 20_000)


# --------------------------------------------------------------------------- 5. failure path
def test_too_dense_raises_generation_error():
    with pytest.raises(GenerationError, match="packing fraction") as err:
        generate_sample(MODELS["uniform"], 300, 2, seed=1, packing_fraction=0.95)
    assert issubclass(GenerationError, ValueError)
    assert "lower the packing fraction" in str(err.value)


def test_sweep_budget_is_bounded():
    rng = np.random.default_rng(0)
    radii = sample_radii(MODELS["mono"], 400, rng)
    h = cell_for_packing_fraction(radii, 2, 0.8)
    with pytest.raises(GenerationError, match="within 3 sweeps"):
        generate_positions(radii, h, rng, max_sweeps=3)
