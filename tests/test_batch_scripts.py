"""scripts/batch_loop.sh and scripts/slurm_array.sh end to end, on a tiny version of the demo.

What they promise (docs/batch.md): a rerun skips a finished run of the same case without recomputing it,
resumes an interrupted one, and never keeps a stale result: a folder that holds another case (CASE or an
override changed) is run afresh; bad input stops the script with exit 2 and touches nothing. The Slurm script
passes the SIGTERM that Slurm sends to the job's shell on to cdsim (exit 143, resumable).

The scripts run `python -m cdsim` of this working tree (CDSIM, PYTHONPATH), in a temporary folder.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
LOOP = ROOT / "scripts" / "batch_loop.sh"
SLURM = ROOT / "scripts" / "slurm_array.sh"
#: the demo made tiny: 40 disks, a short shear
TINY = ["--set", "particles.count=40", "--set", "stages.1.until.strain_xy=0.05"]

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="bash scripts")


def _env(tmp_path: Path, **extra: str) -> dict:
    env = dict(os.environ)
    env.update(CDSIM=f"{sys.executable} -m cdsim", CASE=str(ROOT / "configs" / "demo.toml"),
               ROOT=str(tmp_path / "runs"),
               PYTHONPATH=os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])))
    env.update(extra)
    return env


def _run(script: Path, args: list[str], env: dict, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(script), *args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def _case(run: Path) -> dict:
    return tomllib.loads((run / "case.toml").read_text())


def _last_row(run: Path) -> dict:
    with open(run / "log.csv", newline="") as f:
        return list(csv.DictReader(f))[-1]


def _stamp(run: Path) -> tuple:
    """What a rerun must not touch: the log's and the summary's modification times and bytes."""
    return tuple((f, (run / f).stat().st_mtime_ns, (run / f).read_bytes()) for f in ("log.csv", "summary.json"))


def test_batch_loop_skips_an_unchanged_case_and_reruns_a_changed_one(tmp_path):
    env = _env(tmp_path, FRICTIONS="0.3")
    run = tmp_path / "runs" / "friction=0.3"
    r = _run(LOOP, TINY, env, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    case = _case(run)
    assert case["contact"]["friction"] == 0.3 and case["particles"]["count"] == 40
    assert float(_last_row(run)["stage_strain_xy"]) >= 0.05
    before = _stamp(run)

    # the same case again: skipped, nothing recomputed or rewritten
    r = _run(LOOP, TINY, env, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "finished before, nothing to do" in r.stderr and "all runs succeeded" in r.stdout
    assert _stamp(run) == before

    # bad input: exit 2 at once, and the finished run is left as it is (not overwritten)
    r = _run(LOOP, TINY + ["--set", "contact.frictoin=1"], env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "contact.frictoin" in r.stderr and "running it afresh" not in r.stderr
    assert _stamp(run) == before

    # a changed --set value: the folder held another case, so it is run afresh and reflects the new value
    changed = ["--set", "particles.count=40", "--set", "stages.1.until.strain_xy=0.08"]
    r = _run(LOOP, changed, env, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "running it afresh" in r.stderr
    assert _case(run)["stages"][1]["until"]["strain_xy"] == 0.08
    assert float(_last_row(run)["stage_strain_xy"]) >= 0.08
    summary = json.loads((run / "summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["resumes"] == 0
    assert "stages.1.until.strain_xy=0.08" in summary["overrides"]

    # a changed case file (CASE) is a changed case too
    other = tmp_path / "other.toml"
    other.write_text((ROOT / "configs" / "demo.toml").read_text().replace("seed = 2", "seed = 3"))
    r = _run(LOOP, changed, _env(tmp_path, FRICTIONS="0.3", CASE=str(other)), tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _case(run)["simulation"]["seed"] == 3


def _wait_rows(log: Path, rows: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if log.exists() and log.read_text().count("\n") > rows:
            return
        assert proc.poll() is None, "the run ended before it could be signalled"
        time.sleep(0.05)
    raise AssertionError(f"{log} did not reach {rows} rows")


def test_slurm_array_forwards_sigterm_resumes_and_reruns_a_changed_case(tmp_path):
    # an index without a friction value
    r = _run(SLURM, TINY, _env(tmp_path, SLURM_ARRAY_TASK_ID="7"), tmp_path)
    assert r.returncode == 2 and "no friction value" in r.stderr

    env = _env(tmp_path, SLURM_ARRAY_TASK_ID="3")            # FRICTIONS[3] = 0.3
    run = tmp_path / "runs" / "friction=0.3"
    longer = ["--set", "particles.count=40", "--set", "stages.1.until.strain_xy=4.0"]
    # Slurm's --signal=B:TERM signals the job's shell only: the script must pass it on to cdsim
    proc = subprocess.Popen(["bash", str(SLURM), *longer], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait_rows(run / "log.csv", 40, proc)
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, out + err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["exit_code"] == 143
    stopped_at = summary["steps"]

    # resubmitted: resumed from the checkpoint to the end
    r = _run(SLURM, longer, env, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["resumes"] == 1 and summary["steps"] > stopped_at
    assert float(_last_row(run)["stage_strain_xy"]) >= 4.0
    before = _stamp(run)

    # again: finished, exits at once without touching the folder
    r = _run(SLURM, longer, env, tmp_path)
    assert r.returncode == 0 and "finished before" in r.stderr, r.stdout + r.stderr
    assert _stamp(run) == before

    # the case changed: run afresh
    r = _run(SLURM, TINY, env, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _case(run)["stages"][1]["until"]["strain_xy"] == 0.05
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumes"] == 0 and float(_last_row(run)["stage_strain_xy"]) < 0.5
