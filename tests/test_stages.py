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


def test_stage_solver_overrides_the_case_solver_for_its_stage_only(tmp_path):
    # stages.k.solver sets [solver] keys for stage k alone: a case whose [solver] is the change rule and whose
    # compression sets the flow rule runs bit for bit as the case whose [solver] is the flow rule and whose
    # shear sets the change rule back (each stage solved with its own settings, whichever table names them);
    # and differs from the run with the flow rule throughout (the shear really went back)
    import os
    import signal

    from test_faults import assert_same_run, fault_case_dict, patched_stepper

    from cdsim.run import resume_run

    quad = {"criterion": "quad", "tolerance": 1e-4, "max_iterations": 300}
    flow = {"criterion": "flow", "tolerance": 1e-2, "max_iterations": 300}

    def variant(case_solver, stage_solvers):
        d = fault_case_dict(solver=case_solver)
        d["solver"] = dict(case_solver)
        for st, sv in zip(d["stages"], stage_solvers, strict=True):
            if sv is not None:
                st["solver"] = sv
        return d

    a = variant(quad, [{"criterion": "flow", "tolerance": 1e-2}, None])
    b = variant(flow, [None, {"criterion": "quad", "tolerance": 1e-4}])
    for name, d in (("a", a), ("b", b), ("flow", variant(flow, [None, None]))):
        assert run_case(case_from_dict(d), tmp_path / name).exit_code == 0
    assert_same_run(tmp_path / "a", tmp_path / "b")
    la = pd.read_csv(tmp_path / "a" / "log.csv")
    lf = pd.read_csv(tmp_path / "flow" / "log.csv")
    comp = la["stage_index"] == 0
    assert la[comp]["iterations"].tolist() == lf[lf["stage_index"] == 0]["iterations"].tolist()
    assert la[~comp]["iterations"].tolist() != lf[lf["stage_index"] == 1]["iterations"].tolist()
    # a resume mid-shear takes the shear's settings again (the resolved case.toml keeps the stage tables)
    with patched_stepper(lambda st, rep: os.kill(os.getpid(), signal.SIGINT), at_step=700):
        assert run_case(case_from_dict(a), tmp_path / "r").exit_code == 130
    assert resume_run(tmp_path / "r").exit_code == 0
    assert_same_run(tmp_path / "r", tmp_path / "a")


def test_stage_solver_bad_input_names_the_stage_key(tmp_path):
    from test_faults import assert_bad_input, cli, fault_case_dict, write_case

    d = fault_case_dict()
    d["stages"][1]["solver"] = {"method": "apgd", "criterion": "quad"}
    assert_bad_input(*cli("validate", write_case(tmp_path / "c.toml", d)), "error: stages.1.solver: ",
                     "method 'apgd' stops on 'residual' or 'flow' only")
    d["stages"][1]["solver"] = {"threads": 2}
    assert_bad_input(*cli("validate", write_case(tmp_path / "c.toml", d)), "error: stages.1.solver: ",
                     "threads is set once for the run")
    d["stages"][1]["solver"] = {"tolerance": 0.0}
    assert_bad_input(*cli("validate", write_case(tmp_path / "c.toml", d)), "error: stages.1.solver.tolerance: ",
                     "greater than 0")


@pytest.mark.parametrize("method", ["apgd", "newton"])
def test_every_method_runs_a_case_to_its_end(tmp_path, method):
    # a whole run (warmup included: it once built a frictional warmup case that newton refuses, so every newton
    # run stopped with an internal error) on a frictionless two-stage case; each logged converged step left a
    # residual (the log's column, recomputed after the solve) below the residual rule's tolerance
    from test_faults import fault_case_dict

    d = fault_case_dict(contact={"friction": 0.0, "restitution_normal": 0.2},
                        solver={"method": method, "tolerance": 1e-5, "max_iterations": 200})
    d["stages"][1]["until"] = {"strain_xy": 0.05}
    res = run_case(case_from_dict(d), tmp_path / "r")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "r" / "log.csv")
    conv = log[log["converged"] & (log["n_contacts"] > 0)]
    assert len(conv) > 0.9 * len(log[log["n_contacts"] > 0])
    assert (conv["residual"] < 1e-5).all(), conv["residual"].max()
