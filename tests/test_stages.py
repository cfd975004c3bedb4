"""Stage mechanics: dt overrides, every kind of end condition, safety limits and their exit code, templates."""

import json

import pandas as pd
import pytest
from helpers import case_dict
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import case_from_dict
from cdsim.run import EXIT_LIMIT, run_case
from cdsim.templates import TEMPLATES, template_text

ISO = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
STRAIN = {"xx": {"strain_rate": -0.2}, "yy": {"strain_rate": -0.2}, "xy": {"strain_rate": 0.5}}


def small(stages, **kw):
    d = case_dict(simulation={"dimension": 2, "dt": 1e-4, "seed": 3},
                  particles={"count": 40, "density": 2600.0,
                             "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
                  solver={"tolerance": 1e-4, "max_iterations": 2000}, output={"log_every": 1}, stages=stages, **kw)
    d["cell"] = {"packing_fraction": 0.3}
    return case_from_dict(d)


def test_end_conditions_and_dt_override(tmp_path):
    stages = [
        {"name": "a", "dt": 2e-4, "until": {"time": 0.01}, "control": STRAIN},
        {"name": "b", "until": {"steps": 7}, "control": STRAIN},
        {"name": "c", "until": {"strain_xy": 0.002}, "control": STRAIN},
        {"name": "d", "until": {"equilibrium": True, "max_time": 0.5}, "control": ISO},
    ]
    res = run_case(small(stages), tmp_path / "r")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "r" / "log.csv")
    a, b, c, d = (log[log.stage == s] for s in "abcd")
    assert [r["end_reason"] for r in res.summary["stages"]] == ["time", "steps", "strain", "equilibrium"]
    assert a.time.iloc[-1] == pytest.approx(0.01, abs=1e-12) and len(a) == 50  # 0.01 s at the stage's dt
    assert (a.time.diff().dropna() - 2e-4).abs().max() < 1e-12
    assert len(b) == 7 and (b.time.diff().dropna() - 1e-4).abs().max() < 1e-12
    assert c.stage_strain_xy.iloc[-1] >= 0.002 and c.stage_strain_xy.iloc[-2] < 0.002
    # per-stage strains start from zero at every stage; the run's keep accumulating
    assert b.stage_strain_xy.iloc[0] < 1e-4 < b.strain_xy.iloc[0]
    assert abs(d.stress_xx.iloc[-1] - 1e4) <= 0.005 * 1e4 and abs(d.stress_yy.iloc[-1] - 1e4) <= 0.005 * 1e4


@pytest.mark.parametrize("on_limit", ["stop", "continue"])
def test_safety_limit_is_reported_with_exit_3(tmp_path, on_limit):
    stages = [
        {"name": "never", "until": {"strain_xy": 0.5, "max_steps": 20, "on_limit": on_limit},
         "control": {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}},
        {"name": "after", "until": {"steps": 5}, "control": STRAIN},
    ]
    res = run_case(small(stages), tmp_path / "r")
    assert res.exit_code == EXIT_LIMIT and res.status == "limit_reached"
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["exit_code"] == 3 and summary["stages"][0]["end_reason"] == "limit"
    ran = [s["name"] for s in summary["stages"]]
    assert ran == (["never"] if on_limit == "stop" else ["never", "after"])
    log = pd.read_csv(tmp_path / "r" / "log.csv")
    assert log.event.fillna("").str.contains("stage_end:limit").any()


@pytest.mark.parametrize("scene", sorted(TEMPLATES))
def test_init_templates_validate(tmp_path, scene):
    r = CliRunner().invoke(app, ["init", scene, "-o", str(tmp_path / "c.toml")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "c.toml").read_text() == template_text(scene)
    r = CliRunner().invoke(app, ["validate", str(tmp_path / "c.toml")])
    assert r.exit_code == 0 and r.output.strip() == "ok", r.output
    # never overwrites without --overwrite
    r = CliRunner().invoke(app, ["init", scene, "-o", str(tmp_path / "c.toml")])
    assert r.exit_code == 2
