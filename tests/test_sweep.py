"""Batch use: --set overrides on the command line, and parameter sweeps (cdsim.sweep, ``cdsim sweep``).

All runs use a tiny case (60 disks, a short compression then 0.02 of shear: about a second each).
"""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cdsim.sweep import (
    JobQueue,
    SweepInputError,
    load_sweep,
    run_sweep,
    short_value,
    toml_value,
    validate_sweep,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

TINY = """\
[simulation]
dimension = 2
seed = 1
dt = 2.0e-4

[particles]
count = 60
density = 2600.0
radius = { distribution = "uniform", min = 0.8e-3, max = 1.2e-3 }

[contact]
friction = 0.3

[cell]
packing_fraction = 0.55

[solver]
tolerance = 1.0e-4
max_iterations = 500

[output]
directory = "runs/tiny"
snapshot_every = 0
log_every = 50

[[stages]]
name = "compress"
until = { strain_xx = -0.138 }
control.xx = { strain_rate = -0.5 }
control.yy = { strain_rate = -0.5 }
control.xy = { strain_rate = 0.0 }

[[stages]]
name = "shear"
until = { strain_xy = 0.02 }
control.xx = { strain_rate = 0.0 }
control.yy = { strain_rate = 0.0 }
control.xy = { strain_rate = 1.0 }
"""

GRID = """\
base = "tiny.toml"
output = "{output}"

[grid]
"contact.friction" = [0.1, 0.3, 0.5]
"stages.1.control.xy.strain_rate" = [1.0, 2.0]
"""

FRICTIONS = ["0.1", "0.3", "0.5"]
RATES = ["1.0", "2.0"]


def cdsim(*args, cwd, timeout=120):
    return subprocess.run([sys.executable, "-m", "cdsim", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def read_index(root: Path) -> list[dict]:
    with open(root / "index.csv", newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture()
def tiny(tmp_path) -> Path:
    write(tmp_path / "tiny.toml", TINY)
    return tmp_path


@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory):
    """A 3 x 2 grid run once on the local process pool: (folder, sweep file, result, seconds)."""
    d = tmp_path_factory.mktemp("grid")
    write(d / "tiny.toml", TINY)
    sw = write(d / "sweep.toml", GRID.format(output=(d / "out").as_posix()))
    t0 = time.perf_counter()
    res = run_sweep(sw, workers=2)
    return d, sw, res, time.perf_counter() - t0


# ------------------------------------------------------------------ --set on the command line
def test_run_with_set_overrides_records_them_in_case_toml(tiny):
    r = cdsim("run", "tiny.toml", "--set", "contact.friction=0.3", "--set", "stages.1.control.xy.strain_rate=0.05",
              "--set", "stages.1.until.strain_xy=0.005", "-o", "runs/mu0.3", "--quiet", cwd=tiny)
    assert r.returncode == 0, r.stderr
    case = tomllib.loads((tiny / "runs/mu0.3/case.toml").read_text())
    assert case["contact"]["friction"] == 0.3
    assert case["stages"][1]["control"]["xy"]["strain_rate"] == 0.05
    assert case["stages"][1]["until"]["strain_xy"] == 0.005
    summary = json.loads((tiny / "runs/mu0.3/summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["stages"][1]["end_reason"] == "strain"


@pytest.mark.parametrize("command", ["run", "validate"])
@pytest.mark.parametrize("override, key", [
    ("contact.frictoin=0.3", "contact.frictoin"),                     # typo: unknown key
    ("stages.5.control.xy.strain_rate=0.05", "stages.5.control.xy.strain_rate"),  # no such stage
    ("contact.friction=-0.3", "contact.friction"),                    # out of range
    ("contact.friction=abc", "contact.friction"),                     # not a number
    ("contact.friction", "contact.friction"),                         # no '='
])
def test_bad_override_names_its_key_path_exit_2_no_traceback(tiny, command, override, key):
    args = [command, "tiny.toml", "--set", override] + (["-o", "runs/bad", "--quiet"] if command == "run" else [])
    r = cdsim(*args, cwd=tiny)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert key in r.stderr and "error:" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert not (tiny / "runs/bad").exists()


# ------------------------------------------------------------------ sweeps
def test_grid_3x2_local(grid_sweep):
    d, sw, res, secs = grid_sweep
    assert res.exit_code == 0
    assert res.counts["ran"] == 6 and res.counts["skipped"] == 0
    rows = read_index(d / "out")
    assert len(rows) == 6
    got = [(r["contact.friction"], r["stages.1.control.xy.strain_rate"]) for r in rows]
    assert got == [(f, v) for f in FRICTIONS for v in RATES]          # product, in grid order
    for r in rows:
        assert r["exit_code"] == "0" and r["status"] == "completed" and r["action"] == "ran"
        assert r["run_dir"] == f"friction={short_value(float(r['contact.friction']))}__strain_rate=" \
                               f"{short_value(float(r['stages.1.control.xy.strain_rate']))}"
        for k in ("p", "q", "q_over_p", "packing_fraction", "coordination", "wall_time_s"):
            assert r[k] != "", k
        assert 0.5 < float(r["packing_fraction"]) < 0.9
        run = d / "out" / r["run_dir"]
        case = tomllib.loads((run / "case.toml").read_text())
        assert case["contact"]["friction"] == float(r["contact.friction"])
        assert case["stages"][1]["control"]["xy"]["strain_rate"] == float(r["stages.1.control.xy.strain_rate"])
        assert case["output"]["directory"] == (d / "out" / r["run_dir"]).as_posix()
        header = (run / "case.toml").read_text().splitlines()[0]
        assert f"--set contact.friction={r['contact.friction']}" in header    # how it was made
        summary = json.loads((run / "summary.json").read_text())
        assert summary["exit_code"] == 0
        assert float(r["p"]) == summary["final"]["p"]
    assert {r["run_dir"] for r in rows} == {p.name for p in (d / "out").iterdir() if p.is_dir()}


def test_rerun_skips_every_finished_point(grid_sweep):
    d, sw, _, _ = grid_sweep
    root = d / "out"
    before = {p.name: ((p / "summary.json").stat().st_mtime_ns, (p / "log.csv").stat().st_mtime_ns)
              for p in root.iterdir() if p.is_dir()}
    res = run_sweep(sw, workers=2)
    assert res.exit_code == 0
    assert res.counts["ran"] == 0 and res.counts["skipped"] == 6 and res.counts["to_run"] == 0
    after = {p.name: ((p / "summary.json").stat().st_mtime_ns, (p / "log.csv").stat().st_mtime_ns)
             for p in root.iterdir() if p.is_dir()}
    assert after == before                               # nothing was run again
    rows = read_index(root)
    assert len(rows) == 6 and all(r["action"] == "skipped" and r["exit_code"] == "0" for r in rows)
    assert all(r["p"] != "" for r in rows)              # observables read back from summary.json


def test_changed_case_is_planned_again(grid_sweep):
    d, sw, _, _ = grid_sweep
    same = run_sweep(sw, dry_run=True)
    assert [r["action"] for r in same.rows] == ["skip"] * 6
    changed = run_sweep(sw, overrides=["solver.tolerance=2e-4"], dry_run=True)
    assert [r["action"] for r in changed.rows] == ["run"] * 6
    assert all("changed" in r["reason"] for r in changed.rows)


def test_rerun_skips_points_that_start_from_a_relative_state_file(tiny):
    """A base case with particles.from relative to its own folder: the run writes the absolute path into its
    case.toml, and the rerun must still recognise the same case and skip the finished points."""
    from cdsim.config import load_case
    from cdsim.run import run_case

    prep = run_case(load_case(tiny / "tiny.toml", ["stages=[{name='compress', until={strain_xx=-0.138}, "
                                                   "control={xx={strain_rate=-0.5}, yy={strain_rate=-0.5}, "
                                                   "xy={strain_rate=0.0}}}]"]), tiny / "prep")
    assert prep.exit_code == 0
    text = TINY.replace("[particles]\ncount = 60\n", '[particles]\nfrom = "prep/checkpoint.h5"\n')
    text = text.replace('radius = { distribution = "uniform", min = 0.8e-3, max = 1.2e-3 }\n', "")
    text = text.replace("[cell]\npacking_fraction = 0.55\n", "")
    text = text[:text.index("[[stages]]")] + text[text.index('[[stages]]\nname = "shear"'):]
    write(tiny / "from_state.toml", text)
    out = (tiny / "out").as_posix()
    sw = write(tiny / "sweep.toml",
               f'base = "from_state.toml"\noutput = "{out}"\n[grid]\n"contact.friction" = [0.1, 0.3]\n')
    first = run_sweep(sw, workers=1)
    assert first.exit_code == 0 and first.counts["ran"] == 2
    again = run_sweep(sw, dry_run=True)
    assert [r["action"] for r in again.rows] == ["skip", "skip"], [r["reason"] for r in again.rows]


def test_failing_point_is_recorded_and_the_others_complete(tiny, monkeypatch):
    write(tiny / "sweep.toml", """\
base = "tiny.toml"
output = "out"
[grid]
"contact.friction" = [0.2, 0.4]
[[points]]            # reaches its safety limit: exit 3
"stages.0.until.max_steps" = 5
""")
    monkeypatch.chdir(tiny)                            # output "out" is relative to the working directory
    res = run_sweep(tiny / "sweep.toml", workers=2)
    assert res.exit_code == 1
    rows = {r["run_dir"]: r for r in read_index(tiny / "out")}
    assert len(rows) == 3
    assert rows["friction=0.2"]["exit_code"] == "0" and rows["friction=0.4"]["exit_code"] == "0"
    bad = rows["max_steps=5"]
    assert bad["exit_code"] == "3" and bad["status"] == "limit_reached"
    assert "safety limit" in bad["message"] and bad["stages.0.until.max_steps"] == "5"
    assert bad["contact.friction"] == ""
    # a rerun runs the failed point again and skips the finished ones
    again = run_sweep(tiny / "sweep.toml", workers=2)
    assert again.exit_code == 1 and again.counts["skipped"] == 2 and again.counts["ran"] == 1


def test_invalid_point_refuses_the_whole_sweep(tiny):
    sw = write(tiny / "sweep.toml", """\
base = "tiny.toml"
output = "out"
[grid]
"contact.friction" = [0.3, -1.0]
"stages.1.control.xy.strain_rate" = [1.0, 2.0]
[[points]]
"contact.frictoin" = 0.2
""")
    with pytest.raises(SweepInputError) as e:
        run_sweep(sw)
    text = str(e.value)
    assert "contact.friction" in text and "friction=-1__strain_rate=1" in text and "friction=-1__strain_rate=2" \
        in text
    assert "contact.frictoin" in text and "unknown key" in text
    assert "3 of 5 points" in text
    assert not (tiny / "out").exists()                 # nothing was started
    r = cdsim("sweep", "sweep.toml", cwd=tiny)
    assert r.returncode == 2
    assert "contact.friction" in r.stderr and "contact.frictoin" in r.stderr and "friction=-1" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert not (tiny / "out").exists()


def test_bad_sweep_files_give_located_errors(tiny):
    cases = {
        'base = "tiny.toml"\ngrdi = {}\n': "grdi",
        'base = "tiny.toml"\n[grid]\n"contact.friction" = 0.3\n': 'grid."contact.friction"',
        'base = "tiny.toml"\n[grid]\n"contact.friction" = []\n': 'grid."contact.friction"',
        'base = "tiny.toml"\n[grid]\n"contact.friction" = [0.3, 0.3]\n': 'grid."contact.friction"',
        'base = "tiny.toml"\n': "grid",
        'base = "tiny.toml"\nexecutor = "slurm"\n[grid]\n"contact.friction" = [0.3]\n': "executor",
        'base = "tiny.toml"\n[set]\n"contact.friction" = 0.1\n[grid]\n"contact.friction" = [0.3]\n':
            'grid."contact.friction"',
        'base = "tiny.toml"\n[labels]\n"contact.mu" = "mu"\n[grid]\n"contact.friction" = [0.3]\n':
            'labels."contact.mu"',
        'base = "tiny.toml"\n[dask]\nscheduler = "tcp://x:1"\njobqueue = {kind = "slurm"}\n'
        '[grid]\n"contact.friction" = [0.3]\n': "dask",
        'base = "tiny.toml"\n[dask.jobqueue]\nkind = "slurmm"\n[grid]\n"contact.friction" = [0.3]\n':
            "dask.jobqueue.kind",
        'output = "x"\n[grid]\n"contact.friction" = [0.3]\n': "base",
        'base = "nope.toml"\n[grid]\n"contact.friction" = [0.3]\n': "base",
        'base = "tiny.toml"\n[grid\n': "TOML syntax error",
    }
    for text, where in cases.items():
        sw = write(tiny / "bad.toml", text)
        with pytest.raises(SweepInputError) as e:
            validate_sweep(load_sweep(sw))
        assert any(p == where or where in m for p, m in e.value.problems), (text, e.value.problems)


def test_unknown_jobqueue_key_is_refused_before_running(tiny):
    pytest.importorskip("dask_jobqueue")
    sw = write(tiny / "sweep.toml", 'base = "tiny.toml"\nexecutor = "dask"\n'
               '[dask.jobqueue]\nkind = "slurm"\ncores = 2\nmemory = "4GB"\nqueu = "short"\n'
               '[grid]\n"contact.friction" = [0.3]\n')
    with pytest.raises(SweepInputError) as e:
        run_sweep(sw)
    assert ("dask.jobqueue.queu", e.value.problems[-1][1]) in e.value.problems
    assert not (tiny / "runs").exists()


def test_jobqueue_keys_are_passed_through():
    pytest.importorskip("dask_jobqueue")
    from cdsim.sweep import make_jobqueue_cluster

    cluster = make_jobqueue_cluster(JobQueue(kind="slurm", cores=2, memory="4GB", queue="short",
                                             walltime="00:10:00", jobs=3))
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "#SBATCH -p short" in script and "#SBATCH --cpus-per-task=2" in script
    assert "#SBATCH -t 00:10:00" in script
    assert "--nworkers 2" in script and "--nthreads 1" in script   # processes default to cores


def test_missing_dask_gives_a_clear_message(tiny, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed -> ImportError
    sw = write(tiny / "sweep.toml", 'base = "tiny.toml"\nexecutor = "dask"\n[grid]\n"contact.friction" = [0.3]\n')
    with pytest.raises(SweepInputError) as e:
        run_sweep(sw)
    assert "pip install 'cdsim[dask]'" in str(e.value)


def test_dask_local_cluster(grid_sweep, tmp_path):
    pytest.importorskip("distributed")
    d, sw, local, _ = grid_sweep
    res = run_sweep(sw, executor="dask", workers=2, output=tmp_path / "dask")
    assert res.exit_code == 0 and res.counts["ran"] == 6
    rows = read_index(tmp_path / "dask")
    ref = read_index(d / "out")
    assert len(rows) == 6
    for r, s in zip(rows, ref, strict=True):
        assert r["run_dir"] == s["run_dir"] and r["exit_code"] == "0"
        assert (r["p"], r["q"], r["packing_fraction"]) == (s["p"], s["q"], s["packing_fraction"])  # same numbers
        case = tomllib.loads((tmp_path / "dask" / r["run_dir"] / "case.toml").read_text())
        assert case["contact"]["friction"] == float(r["contact.friction"])
    again = run_sweep(sw, executor="dask", workers=2, output=tmp_path / "dask")
    assert again.counts["skipped"] == 6 and again.counts["ran"] == 0


def test_cli_sweep_dry_run_json_and_interrupt_then_resume(tiny):
    write(tiny / "sweep.toml", 'base = "tiny.toml"\noutput = "out"\n[set]\n"stages.1.until.strain_xy" = 0.4\n'
                               '[grid]\n"contact.friction" = [0.3]\n')
    r = cdsim("sweep", "sweep.toml", "--dry-run", "--json", cwd=tiny)
    assert r.returncode == 0, r.stderr
    plan = json.loads(r.stdout)
    assert [p["action"] for p in plan["runs"]] == ["run"] and not (tiny / "out").exists()
    # SIGINT to the sweep process alone: it passes the stop on to its workers, which stop cleanly
    proc = subprocess.Popen([sys.executable, "-m", "cdsim", "sweep", "sweep.toml", "--workers", "1"], cwd=tiny,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tiny / "out" / "friction=0.3" / "log.csv"
    t0 = time.time()
    while time.time() - t0 < 60 and not (log.exists() and log.read_text().count("\n") > 5):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    row = read_index(tiny / "out")[0]
    assert row["status"] == "interrupted" and row["exit_code"] == "130"
    r = cdsim("sweep", "sweep.toml", "--json", cwd=tiny)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["runs"][0]["action"] == "resumed" and res["runs"][0]["exit_code"] == 0


def test_values_and_names():
    assert [short_value(v) for v in (0.3, 1e4, 2.0, 1e-5, 0.05, 1500.0, 7, True, "mono")] == \
        ["0.3", "1e4", "2", "1e-5", "0.05", "1500", "7", "true", "mono"]
    for v in (0.1, 1e-300, 2.5e10, -3.0, [1, 2.5], {"distribution": "mono", "value": 1e-3}, "a b", True):
        assert tomllib.loads(f"v = {toml_value(v)}")["v"] == v


def test_folder_names_are_readable_and_unique(tiny):
    sw = write(tiny / "sweep.toml", """\
base = "tiny.toml"
[labels]
"stages.1.control.xy.strain_rate" = "rate"
[grid]
"stages.0.control.xx.strain_rate" = [-0.5]
"stages.0.control.yy.strain_rate" = [-0.5]
"stages.1.control.xy.strain_rate" = [1.0, 2.0]
[[points]]
"particles.radius" = { distribution = "mono", value = 1e-3 }
""")
    sweep = load_sweep(sw)
    names = [p.name for p in sweep.points]
    assert names[:2] == ["xx.strain_rate=-0.5__yy.strain_rate=-0.5__rate=1",
                         "xx.strain_rate=-0.5__yy.strain_rate=-0.5__rate=2"]
    assert names[2].startswith("radius=") and "mono" in names[2] and "0.001" in names[2]
    assert re.fullmatch(r"[A-Za-z0-9._+=-]+", names[2])
    assert sweep.points[2].overrides == ['particles.radius={distribution = "mono", value = 0.001}']
    assert sweep.root == Path("runs/sweep")
    validate_sweep(sweep)          # a quoted dotted key replaces the whole table: valid
