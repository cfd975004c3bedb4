"""Stress, strain-rate and mixed control of the cell (seed §3.2, §4): the tests of issue 3."""


import numpy as np
import pandas as pd
import pytest
from helpers import assert_energy_closes, case_dict, from_packed

from cdsim.config import CaseError, case_from_dict
from cdsim.io.checkpoint import load_state
from cdsim.run import run_case

P0 = 1.0e4


def test_isotropic_compression_of_a_gas_reaches_p0(packed_state):
    case, st, run_dir = packed_state
    log = pd.read_csv(run_dir / "log.csv")
    end = log.iloc[-1]
    assert end["stage_index"] == 0 and "equilibrium" in end["event"]
    assert abs(end["p"] - P0) <= 0.01 * P0
    assert abs(end["stress_xx"] - P0) <= 0.01 * P0
    assert abs(end["stress_yy"] - P0) <= 0.01 * P0
    assert abs(end["stress_xy"]) <= 0.01 * P0
    # kinetic energy of translation negligible against the work scale p <d>^2 per grain
    d = 2 * st.radius.mean()
    ke_t = 0.5 * float((st.mass * (st.v ** 2).sum(1)).sum())
    assert ke_t / st.n < 1e-7 * P0 * d ** 2
    # the cell velocity decays to ~0: end rate vs the peak rate of the collapse
    rates = log[["strain_rate_xx", "strain_rate_yy", "strain_rate_xy"]].abs()
    assert rates.iloc[-1].max() < 1e-3 * rates.max().max()
    # the gas really was compressed to a jammed packing
    phi0 = np.pi * np.sum(st.radius ** 2) / np.linalg.det(st.h0_run)
    assert phi0 < 0.62 and end["packing_fraction"] > 0.78
    assert end["coordination"] > 2.8


def test_biaxial_holds_sigma_xx(packed_state, tmp_path):
    stages = [{"name": "biaxial", "until": {"strain_yy": -0.03},
               "control": {"xx": {"stress": P0}, "yy": {"strain_rate": -0.5}, "xy": {"strain_rate": 0.0}}}]
    case = from_packed(packed_state, stages)
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    assert log["stage_strain_yy"].iloc[-1] <= -0.03
    dev = (log["stress_xx"] - P0).abs() / P0
    assert dev.max() <= 0.02, dev.max()
    # the strained direction carries the deviatoric load: sigma_yy > sigma_xx once the test is loaded
    assert log["stress_yy"].iloc[-20:].mean() > 1.2 * P0


def test_simple_shear_through_remaps(packed_state, tmp_path):
    # to gamma = 2.6 (three remaps; five until 2026-12-24, cut for the CI budget: what this checks, the remap
    # kept within [-1/2, 1/2] and no jump at a remap, is the same at every remap; gamma = 20 and 50 runs are the
    # hard cases shear_to_20_3d and shear_to_50)
    stages = [{"name": "shear", "until": {"strain_xy": 2.6},
               "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "xy": {"strain_rate": 10.0}}}]
    case = from_packed(packed_state, stages, output={"log_every": 1, "snapshot_every": 2000})
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    st, _ = load_state(tmp_path / "run" / "checkpoint.h5")
    n0 = packed_state[1].n
    # no particle lost or duplicated; all in the cell
    assert st.n == n0 and sorted(st.ids.tolist()) == list(range(n0))
    assert np.all((st.s >= 0) & (st.s < 1))
    remaps = log.index[log["event"].fillna("").str.contains("remap")]
    assert len(remaps) >= 3  # tilts kept in [-1/2, 1/2]: a remap at strains 0.5, 1.5, 2.5
    assert log["strain_xy"].iloc[-1] >= 2.6
    assert (log["h_xy"].abs() / log["h_xx"] <= 0.5 + 1e-9).all()
    # the stress curve has no jump at a remap beyond its ordinary step-to-step fluctuation
    # (the exact invariance of a remapped step is tested in test_kinematics.py; here over a long run: the
    # change across a remap step is within the range of the changes across the other steps)
    for c in ("stress_xx", "stress_yy", "stress_xy", "coordination"):
        jumps = log[c].diff().abs()
        ordinary = jumps.iloc[100:].drop(index=remaps, errors="ignore").max()
        at_remap = jumps.loc[remaps].max()
        assert at_remap <= ordinary, (c, at_remap, ordinary)
    # the imposed normal stress holds on average (after the start-up transient)
    steady = log.iloc[len(log) // 10:]
    assert abs(steady["stress_yy"].mean() - P0) <= 0.02 * P0
    # and the material resists shear: mobilised friction in the usual range for mu = 0.3
    assert 0.1 < -steady["stress_xy"].mean() / steady["stress_yy"].mean() < 0.5


@pytest.mark.parametrize("which", ["shear", "iso"])
def test_energy_bookkeeping(packed_state, tmp_path, which):
    """Over a stage: work of the imposed stresses and strain rates = change of kinetic energy (grains and
    cell) + frictional + inelastic dissipation + the numerical damping of the implicit cell update."""
    if which == "shear":
        stages = [{"name": "shear", "until": {"strain_xy": 0.3},
                   "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "xy": {"strain_rate": 5.0}}}]
        case = from_packed(packed_state, stages)
    else:
        # decompression-recompression: the cell first expands against a lower target, then recompresses
        stages = [{"name": "unload", "until": {"steps": 300},
                   "control": {"xx": {"stress": 0.2 * P0}, "yy": {"stress": 0.2 * P0}, "xy": {"stress": 0.0}}},
                  {"name": "reload", "until": {"steps": 600},
                   "control": {"xx": {"stress": P0}, "yy": {"stress": 2 * P0}, "xy": {"stress": 0.1 * P0}}}]
        case = from_packed(packed_state, stages)
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    assert_energy_closes(log, case, packed_state[1])


@pytest.mark.parametrize("control,where,words", [
    ({"xx": {"stress": 1.0, "strain_rate": 0.1}, "yy": {"stress": 1.0}, "xy": {"stress": 0.0}},
     "stages.0.control.xx", "both"),
    ({"xx": {"stress": 1.0}, "yy": {"stress": 1.0}, "xy": {"stress": 0.0}, "yx": {"stress": 0.0}},
     "stages.0.control.yx", "lower-triangular"),
    ({"xx": {"stress": 1.0}, "yy": {"stress": 1.0}}, "stages.0.control.xy", "missing"),
])
def test_wrong_controls_are_refused_with_their_key(control, where, words):
    d = case_dict(stages=[{"until": {"steps": 1}, "control": control}])
    with pytest.raises(CaseError) as e:
        case_from_dict(d)
    assert any(p == where and words in m for p, m in e.value.problems), e.value.problems
