"""`cdsim run CASE -o DIR --resume` on a run stopped by a safety limit with until.on_limit = "stop".

"stop" means the later stages are not run: --resume (the batch scripts' rerun) must leave such a run as it
is and exit 3 again, like any finished run; only an explicit `cdsim resume DIR` runs the remaining stages
(docs/case-reference.md, "Reaching a safety limit"; docs/batch.md, the rerun table).
"""

import json

import pandas as pd
from helpers import case_dict
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import case_from_dict, dump_resolved
from cdsim.run import EXIT_LIMIT, resume_run, run_case, run_or_resume

ISO = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
STRAIN = {"xx": {"strain_rate": -0.2}, "yy": {"strain_rate": -0.2}, "xy": {"strain_rate": 0.5}}


def limited_case(on_limit: str):
    """Stage 'never' cannot reach its strain under stress control: it hits max_steps = 20."""
    d = case_dict(simulation={"dimension": 2, "dt": 1e-4, "seed": 3},
                  particles={"count": 40, "density": 2600.0,
                             "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
                  solver={"tolerance": 1e-4, "max_iterations": 2000}, output={"log_every": 1},
                  stages=[{"name": "never", "until": {"strain_xy": 0.5, "max_steps": 20, "on_limit": on_limit},
                           "control": ISO},
                          {"name": "after", "until": {"steps": 5}, "control": STRAIN}])
    d["cell"] = {"packing_fraction": 0.3}
    return case_from_dict(d)


def _files(out):
    return {p: (out / p).read_bytes() for p in ("log.csv", "summary.json", "checkpoint.h5", "snapshots.h5")}


def test_run_resume_leaves_a_run_stopped_by_its_safety_limit_as_it_is(tmp_path):
    case = limited_case("stop")
    out = tmp_path / "r"
    res = run_case(case, out)
    assert res.exit_code == EXIT_LIMIT and [s["name"] for s in res.summary["stages"]] == ["never"]
    before = _files(out)
    again = run_or_resume(case, out)
    assert again.already_finished, again.message
    assert again.exit_code == EXIT_LIMIT and again.status == "limit_reached"
    assert "on_limit" in again.message and f"cdsim resume {out}" in again.message
    assert _files(out) == before                                  # nothing rerun, nothing rewritten
    assert set(pd.read_csv(out / "log.csv").stage) == {"never"}   # stage 'after' never ran
    # the CLI: `cdsim run CASE -o DIR --resume`, as scripts/batch_loop.sh and slurm_array.sh call it
    case_file = tmp_path / "case.toml"
    dump_resolved(case, case_file)
    r = CliRunner().invoke(app, ["run", str(case_file), "-o", str(out), "--resume", "--quiet"])
    assert r.exit_code == EXIT_LIMIT, r.output
    assert "nothing to do" in r.output
    assert _files(out) == before
    # an explicit `cdsim resume` still runs the remaining stages (and the run exits 3: the whole run's code)
    res = resume_run(out)
    assert res.exit_code == EXIT_LIMIT and [s["name"] for s in res.summary["stages"]] == ["never", "after"]
    assert [s["end_reason"] for s in res.summary["stages"]] == ["limit", "steps"]
    # after which --resume finds every stage done
    again = run_or_resume(case, out)
    assert again.already_finished and again.exit_code == EXIT_LIMIT
    assert json.loads((out / "summary.json").read_text())["stages"][-1]["name"] == "after"


def test_run_resume_of_a_continue_run_has_nothing_left(tmp_path):
    """on_limit = "continue": the run went on to its end; --resume reports it finished (exit 3)."""
    case = limited_case("continue")
    out = tmp_path / "r"
    assert run_case(case, out).exit_code == EXIT_LIMIT
    before = _files(out)
    again = run_or_resume(case, out)
    assert again.already_finished and again.exit_code == EXIT_LIMIT and _files(out) == before
