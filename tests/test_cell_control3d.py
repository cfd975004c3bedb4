"""3D control of the cell: all six components stress-controlled, the true triaxial test, and the energy
balance of stress- and strain-controlled stages (seed §3.2, §4)."""

import pandas as pd
import pytest
from helpers import assert_energy_closes, case_dict, from_packed

from cdsim.config import COMPONENTS, case_from_dict
from cdsim.run import run_case

P0 = 1.0e4
DIAG = ("xx", "yy", "zz")
OFF = ("xy", "xz", "yz")


def test_isotropic_compression_all_six_stress_controlled(tmp_path):
    """A 3D gas compressed with every component of h stress-controlled (off-diagonal targets 0): at the
    equilibrium every diagonal stress is within 1 % of p0 and every shear stress within 1 % of p0 of 0."""
    d = case_dict(
        simulation={"dimension": 3, "dt": 1e-4, "seed": 11},
        particles={"count": 150, "density": 2600.0,
                   "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        contact={"friction": 0.3},
        solver={"tolerance": 1e-4, "max_iterations": 5000},
        output={"log_every": 10},
        stages=[{"name": "compress", "until": {"equilibrium": True, "max_time": 1.0},
                 "control": {c: {"stress": P0 if c in DIAG else 0.0} for c in COMPONENTS[3]}}],
    )
    d["cell"] = {"packing_fraction": 0.35}
    res = run_case(case_from_dict(d), tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    end = log.iloc[-1]
    assert "equilibrium" in end["event"]
    for c in DIAG:
        assert abs(end[f"stress_{c}"] - P0) <= 0.01 * P0, c
    for c in OFF:
        assert abs(end[f"stress_{c}"]) <= 0.01 * P0, c
    # the cell really tilted on its way (the off-diagonal components were free) and the gas jammed
    assert max(abs(end[f"h_{c}"]) for c in OFF) > 0
    assert log["packing_fraction"].iloc[0] < 0.45 and end["packing_fraction"] > 0.55
    assert end["coordination"] > 3.5


def test_true_triaxial_holds_the_lateral_stresses(packed3d):
    stages = [{"name": "triaxial", "until": {"strain_zz": -0.03},
               "control": {"xx": {"stress": P0}, "yy": {"stress": P0}, "zz": {"strain_rate": -0.5},
                           "xy": {"strain_rate": 0.0}, "xz": {"strain_rate": 0.0}, "yz": {"strain_rate": 0.0}}}]
    case = from_packed(packed3d, stages, dim=3, seed=5)
    out = packed3d[2].parent / "triaxial"
    res = run_case(case, out)
    assert res.exit_code == 0, res.message
    log = pd.read_csv(out / "log.csv")
    assert log["stage_strain_zz"].iloc[-1] <= -0.03
    for c in ("xx", "yy"):
        dev = (log[f"stress_{c}"] - P0).abs() / P0
        assert dev.max() <= 0.02, (c, dev.max())
    # the axial direction carries the deviatoric load
    assert log["stress_zz"].iloc[-20:].mean() > 1.2 * P0


@pytest.mark.parametrize("which", ["shear", "iso"])
def test_energy_bookkeeping_3d(packed3d, which):
    """Over a stage: work of the imposed stresses and strain rates = change of kinetic energy (grains and
    cell) + frictional + inelastic dissipation + the numerical damping of the implicit cell update."""
    if which == "shear":
        ctrl = {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "zz": {"stress": P0},
                "xy": {"strain_rate": 5.0}, "xz": {"stress": 0.0}, "yz": {"strain_rate": 0.0}}
        stages = [{"name": "shear", "until": {"strain_xy": 0.2}, "control": ctrl}]
    else:
        stages = [{"name": "unload", "until": {"steps": 300},
                   "control": {c: {"stress": 0.2 * P0 if c in DIAG else 0.0} for c in COMPONENTS[3]}},
                  {"name": "reload", "until": {"steps": 500},
                   "control": {"xx": {"stress": P0}, "yy": {"stress": 2 * P0}, "zz": {"stress": 1.5 * P0},
                               "xy": {"stress": 0.1 * P0}, "xz": {"strain_rate": 0.0}, "yz": {"stress": 0.0}}}]
    case = from_packed(packed3d, stages, dim=3, seed=5)
    out = packed3d[2].parent / f"energy_{which}"
    res = run_case(case, out)
    assert res.exit_code == 0, res.message
    log = pd.read_csv(out / "log.csv")
    assert_energy_closes(log, case, packed3d[1])
