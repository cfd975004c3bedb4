"""The accuracy harness at its CI size (``cdsim bench accuracy --quick``; the full size is
``python scripts/validate.py`` or ``cdsim bench accuracy``, docs/accuracy.md).

At the quick size every exact result (restitution, stick/slip threshold, rolling, Newton's cradle, a
converged impact chain, the imposed stress; in 3D the sphere collisions head-on and oblique with spins, stick/slip
in an arbitrary tangential direction, rolling at 5/7 v0) and the jamming / force-tail values (2D and 3D) are
judged against their bands; the steady-shear statistics (2D and 3D) are too short to judge at this size and are
only required to be finite.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdsim.bench_accuracy import crystal_order, main


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    return main(quick=True, out=tmp_path_factory.mktemp("accuracy"))


def test_every_judged_check_passes(checks):
    failed = [f"{c.case}: {c.quantity} = {c.value:.4g} not in [{c.low}, {c.high}]" for c in checks
              if c.passed is False]
    assert not failed, "\n".join(failed)


def test_exact_results_and_jamming_are_judged(checks):
    judged = {(c.case, c.quantity) for c in checks if c.passed is not None}
    cases = {c for c, _ in judged}
    # the exact CD results and the jamming / force statistics must never silently drop out of the judgement
    assert {"analytic", "jam_frictionless", "jam_frictional", "force_tail"} <= cases
    assert sum(1 for c, _ in judged if c == "analytic") >= 9
    # frictionless jamming of rigid disks is isostatic: z = 4 once the rattlers are removed
    z = next(c for c in checks if c.case == "jam_frictionless" and c.quantity.startswith("coordination"))
    assert abs(z.value - 4.0) < 0.1


def test_unjudged_statistics_are_finite(checks):
    for c in checks:
        if c.passed is None and isinstance(c.value, float):
            assert math.isfinite(c.value), (c.case, c.quantity)


def test_3d_rows_are_judged(checks):
    judged = {(c.case, c.quantity) for c in checks if c.passed is not None}
    cases = {c for c, _ in judged}
    assert {"analytic3d", "jam3d_frictionless", "shear3d_frictionless", "shear3d_frictional"} <= cases
    # 3 head-on restitutions, 3 oblique impacts x (velocities, conservation), 2 stick/slip, rolling
    assert sum(1 for c, _ in judged if c == "analytic3d") >= 12
    # frictionless jamming of rigid spheres is isostatic: z = 6 once the rattlers are removed, and amorphous
    jam = {c.quantity: c for c in checks if c.case == "jam3d_frictionless"}
    assert abs(jam["coordination, rattlers removed"].value - 6.0) < 0.2
    assert jam["crystal-like fraction (q6 bonds)"].passed
    # the imposed sigma_yy of both 3D shears is an exact result of the cell equation, judged at every size
    for case in ("shear3d_frictionless", "shear3d_frictional"):
        s = next(c for c in checks if c.case == case and c.quantity.startswith("imposed sigma_yy"))
        assert s.passed


def test_crystal_order_tells_a_crystal_from_a_gas():
    """The crystallisation check of the 3D monodisperse rows: fcc has Q6 = 0.575 and every grain crystal-like
    (also in a cell tilted by a lattice vector), an ideal gas none."""
    a = math.sqrt(2.0)  # fcc with nearest neighbours at 1 = 2 r
    k = 4
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    x = np.array([(np.array([i, j, m]) + b) * a for i in range(k) for j in range(k) for m in range(k) for b in base])
    r = np.full(len(x), 0.5)
    for tilt in (0.0, 0.5):
        h = np.eye(3) * k * a
        h[0, 1] = tilt * k * a  # k a / 2 = 2 a: a lattice vector, the same crystal in a sheared cell
        o = crystal_order({"h": h, "position": x, "radius": r})
        assert o["Q6"] == pytest.approx(0.5745, abs=1e-3)
        assert o["crystal_fraction"] == 1.0
        assert o["neighbours_mean"] == 12.0
    gas = np.random.default_rng(0).random((500, 3)) * 8.0
    o = crystal_order({"h": np.eye(3) * 8.0, "position": gas, "radius": np.full(500, 0.5)})
    assert o["Q6"] < 0.05 and o["crystal_fraction"] < 0.01


def test_report_of_a_run_that_judges_nothing(tmp_path):
    """`cdsim bench accuracy --only speed_vs_error` judges no value: its report is the table header alone (it
    used to stop on an IndexError after the study had run)."""
    import csv

    from cdsim.bench_accuracy import Check, write_report

    write_report(tmp_path, [], {"machine": "m", "wall_s": 1.0}, "quick")
    with open(tmp_path / "accuracy.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows == [list(Check.__dataclass_fields__)]
