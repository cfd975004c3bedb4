"""The hard-case suite at reduced size (GitHub issue 5; the full sizes: ``python scripts/run_hard_cases.py``).

Each case of scripts/run_hard_cases.py runs its configs/hard/<case>.toml with the ``--quick`` overrides and
evaluates its checks (invariants and bounds, listed with the measured figures in docs/hard-cases.md); the
test fails with the table of the failed checks.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import load_script

from cdsim.config import load_case
from cdsim.initial import feasibility_problems

ROOT = Path(__file__).resolve().parents[1]
H = load_script("run_hard_cases")

#: cases that cannot run to their checks at all (none: limitations are marked check by check, ``known``)
XFAIL: dict[str, str] = {}


def test_every_hard_case_file_is_valid(tmp_path):
    files = sorted((ROOT / "configs" / "hard").glob("*.toml"))
    assert {f.stem for f in files} == set(H.CASES)
    for f in files:
        overrides = []
        if f.stem == "mass_ratio_1000":  # its state file is written by --prepare
            state = H.prepare_mass_ratio_state(tmp_path / "mr.h5", count=40)
            overrides = [f'particles.from="{state}"']
        assert feasibility_problems(load_case(f, overrides), f.parent) == [], f


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=XFAIL[n]))
                                  if n in XFAIL else n for n in H.CASES])
def test_hard_case_quick(name, tmp_path):
    checks = H.run_cases("quick", [name], tmp_path, echo=lambda m: None)
    # every ordinary check passes; every check that documents a known solver limitation still fails (like
    # xfail(strict=True), check by check: when the limitation is fixed, update docs/hard-cases.md)
    unexpected = [c for c in checks if not c.as_expected]
    assert checks and not unexpected, "\n" + H.table(unexpected)


def test_mass_ratio_1000_comes_to_rest(tmp_path):
    """A random half of the grains 1000x lighter, compressed by stress control (docs/hard-cases.md, 'mass ratio'):
    the packing meets until.equilibrium at solver.tolerance = 1e-4. It did not before the overlap allowance became
    a bound of the solve (an xfail until then): the stopping rule bounds impulse changes, which leaves light grains
    velocity errors ~ tol <P> / m_light, a noise speed ~1 % of sqrt(p/rho) that kept the kinetic energy ~100x
    above the equilibrium tolerance; the bound makes the solve sweep on until those errors no longer carry an
    overlap past the allowance within the step."""
    from cdsim.config import load_case as load
    from cdsim.run import run_case

    state = H.prepare_mass_ratio_state(tmp_path / "mr.h5", count=40)
    case = load(ROOT / "configs" / "hard" / "mass_ratio_1000.toml",
                [f'particles.from="{state}"', "stages.0.until.max_time=0.15", "stages.0.until.on_limit=\"stop\""])
    res = run_case(case, tmp_path / "r")
    assert res.summary["stages"][0]["end_reason"] == "equilibrium"
