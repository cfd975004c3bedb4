"""The accuracy harness at its CI size (``cdsim bench accuracy --quick``; the full size is
``python scripts/validate.py`` or ``cdsim bench accuracy``, docs/accuracy.md).

At the quick size every exact result (restitution, stick/slip threshold, rolling, Newton's cradle, a
converged impact chain, the imposed stress) and the jamming / force-tail values are judged against their
bands; the steady-shear statistics are too short to judge at this size and are only required to be finite.
"""

from __future__ import annotations

import math

import pytest

from cdsim.bench_accuracy import main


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
