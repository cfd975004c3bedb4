"""cdsim.load(RUN): the reading API for notebooks (cdsim/io/runload.py), checked against the run folder's files
read independently (csv module, h5py, json), on tiny 2D and 3D runs, a killed run, and the README example."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import meshio
import numpy as np
import pandas as pd
import pytest

import cdsim
from cdsim.config import load_case

REPO = Path(__file__).resolve().parents[1]

CASE_2D = """\
[simulation]
dimension = 2
seed = 3
dt = 1.0e-4

[particles]
count = 40
density = 2600.0
radius = { distribution = "uniform", min = 0.8e-3, max = 1.2e-3 }
velocity_rms = 0.05

[contact]
friction = 0.3

[cell]
packing_fraction = 0.6

[output]
snapshot_every = 10
log_every = 3

[[stages]]
name = "compress"
until = { steps = 20 }
control.xx = { strain_rate = -2.0 }
control.yy = { strain_rate = -2.0 }
control.xy = { strain_rate = 0.0 }

[[stages]]
name = "shear"
until = { steps = 21 }
control.xx = { strain_rate = 0.0 }
control.yy = { strain_rate = 0.0 }
control.xy = { strain_rate = 5.0 }
"""

CASE_3D = """\
[simulation]
dimension = 3
seed = 4
dt = 1.0e-4

[particles]
count = 24
density = 2600.0
radius = { distribution = "uniform", min = 0.8e-3, max = 1.2e-3 }
velocity_rms = 0.05

[cell]
packing_fraction = 0.3

[output]
snapshot_every = 4
log_every = 2

[[stages]]
name = "shear"
until = { steps = 13 }
control.xx = { strain_rate = -1.0 }
control.yy = { strain_rate = 0.0 }
control.zz = { strain_rate = 0.0 }
control.xy = { strain_rate = 2.0 }
control.xz = { strain_rate = 1.0 }
control.yz = { strain_rate = 0.0 }
"""

# `cdsim run` in a fresh interpreter (the repository's cdsim), reporting which heavy optional modules it imported
_RUN_AND_REPORT = """
import json, sys
from cdsim.cli import main
sys.argv = ["cdsim", "run", sys.argv[1], "-o", sys.argv[2], "--quiet"]
try:
    main()
except SystemExit as e:
    code = e.code
print(json.dumps({"exit": code, "pandas": "pandas" in sys.modules, "runload": "cdsim.io.runload" in sys.modules}))
"""


def _run(tmp_path_factory, text: str, name: str):
    base = tmp_path_factory.mktemp(name)
    case = base / "case.toml"
    case.write_text(text)
    out = base / "run"
    r = subprocess.run(["nice", "-n", "10", sys.executable, "-c", _RUN_AND_REPORT, str(case), str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["exit"] == 0, r.stderr
    return out, report


@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    return _run(tmp_path_factory, CASE_2D, "load2d")


@pytest.fixture(scope="module")
def run3d(tmp_path_factory):
    return _run(tmp_path_factory, CASE_3D, "load3d")


@pytest.fixture(params=["2d", "3d"])
def any_run(request, run2d, run3d):
    return (run2d if request.param == "2d" else run3d)[0], 2 if request.param == "2d" else 3


def _csv_rows(path: Path):
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def _expect_column(values: list[str]) -> np.ndarray:
    return np.array([math.nan if v == "" else float(v) for v in values])


def test_import_cdsim_stays_cheap_and_run_does_not_import_pandas(run2d):
    code = ("import sys, cdsim\n"
            "heavy = [m for m in ('numpy', 'h5py', 'pandas', 'meshio', 'numba', 'pydantic') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "from cdsim import load\n"
            "import cdsim.io.runload as r\n"
            "assert load is r.load and cdsim.load is r.load and 'load' in dir(cdsim)\n"
            "assert 'pandas' not in sys.modules and 'cdsim.run' not in sys.modules\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
    _, report = run2d
    assert report == {"exit": 0, "pandas": False, "runload": False}
    with pytest.raises(AttributeError, match="no attribute 'lod'"):
        cdsim.lod  # noqa: B018


def test_log_matches_the_csv_module(any_run):
    out, _ = any_run
    run = cdsim.load(out)
    header, rows = _csv_rows(out / "log.csv")
    log = run.log
    assert isinstance(log, pd.DataFrame)
    assert list(log.columns) == header and len(log) == len(rows) > 5
    for k, name in enumerate(header):
        col = [r[k] for r in rows]
        if name in ("stage", "event"):
            assert log[name].tolist() == col, name
        else:
            np.testing.assert_array_equal(log[name].to_numpy(float), _expect_column(col), err_msg=name)
    # exact decimals: a non-integer column survives bit for bit
    assert log.time.tolist() == [float(r[header.index("time")]) for r in rows]
    assert set(log.stage) == set(s.name for s in run.case.stages)


def test_summary_case_state_and_cells(any_run):
    out, dim = any_run
    run = cdsim.load(out)
    summary = json.loads((out / "summary.json").read_text())
    assert run.summary == summary and run.summary["status"] == "completed"
    assert run.case == load_case(out / "case.toml") and run.case.dim == dim == run.dim
    st = run.state()
    with h5py.File(out / "checkpoint.h5", "r") as f:
        np.testing.assert_array_equal(st.s, f["particles/s"][()])
        np.testing.assert_array_equal(st.h, f["cell/h"][()])
    assert st.h.tolist() == summary["final"]["h"] and st.n == summary["n_particles"]
    with h5py.File(out / "snapshots.h5", "r") as f:
        n = len(f["step"])
        for k in (0, n - 1):
            np.testing.assert_array_equal(run.cell(k), f[f"frames/{k:06d}/cell/h"][()])
        np.testing.assert_array_equal(run.cell(-1), f[f"frames/{n - 1:06d}/cell/h"][()])
    assert run.cell(-1).tolist() == summary["final"]["h"]  # the last frame is written at the end of the run


def test_frames_match_h5py(any_run):
    out, dim = any_run
    run = cdsim.load(out)
    frames = run.frames
    with h5py.File(out / "snapshots.h5", "r") as f:
        n = len(f["step"])
        assert len(frames) == n >= 3
        np.testing.assert_array_equal(frames.steps, f["step"][()])
        np.testing.assert_array_equal(frames.times, f["time"][()])
        seen = 0
        for k, fr in enumerate(frames):
            g = f[f"frames/{k:06d}"]
            p = g["particles"]
            assert fr["step"] == int(f["step"][k]) == int(g.attrs["step"])
            np.testing.assert_array_equal(fr["position"], p["position"][()][:, :dim])
            np.testing.assert_array_equal(fr["radius"], p["radius"][()])
            np.testing.assert_array_equal(fr["velocity"], p["velocity"][()][:, :dim])
            w = p["angular_velocity"][()]
            np.testing.assert_array_equal(fr["angular_velocity"], w[:, 2] if dim == 2 else w)
            np.testing.assert_array_equal(fr["id"], p["id"][()])
            np.testing.assert_array_equal(fr["h"], g["cell/h"][()])
            np.testing.assert_array_equal(fr["normal_force"], g["contacts/normal_force"][()])
            seen += 1
        assert seen == n
    assert np.abs(frames[-1]["velocity"]).max() > 0
    np.testing.assert_array_equal(frames[-1]["position"], frames[n - 1]["position"])
    sub = frames[1:3]
    assert len(sub) == 2 and sub.steps.tolist() == frames.steps[1:3].tolist()
    np.testing.assert_array_equal(sub[0]["position"], frames[1]["position"])
    with pytest.raises(IndexError, match=f"out of range: the run has {n} frame"):
        frames[n]
    assert run.frame(1)["step"] == frames[1]["step"]


def test_frame_as_mesh(any_run, tmp_path):
    out, dim = any_run
    run = cdsim.load(out)
    mesh = run.frame(-1, as_mesh=True)
    assert isinstance(mesh, meshio.Mesh)
    n = len(run.frames)
    with h5py.File(out / "snapshots.h5", "r") as f:
        p = f[f"frames/{n - 1:06d}/particles"]
        npart = p["radius"].shape[0]
        np.testing.assert_array_equal(mesh.points, p["position"][()])
        assert mesh.points.shape == (npart, 3)
        assert [c.type for c in mesh.cells] == ["vertex"]
        np.testing.assert_array_equal(mesh.cells[0].data.ravel(), np.arange(npart))
        assert sorted(mesh.point_data) == ["angular_velocity", "id", "radius", "velocity"]
        for name in ("radius", "velocity", "angular_velocity", "id"):
            np.testing.assert_array_equal(mesh.point_data[name], p[name][()], err_msg=name)
    assert mesh.point_data["velocity"].shape == (npart, 3)
    if dim == 2:
        assert not np.any(mesh.points[:, 2]) and not np.any(mesh.point_data["angular_velocity"][:, :2])
    # a file ParaView opens: written and read back by meshio
    mesh.write(tmp_path / "f.vtu")
    back = meshio.read(tmp_path / "f.vtu")
    np.testing.assert_array_equal(back.points, mesh.points)
    np.testing.assert_array_equal(back.point_data["radius"], mesh.point_data["radius"])
    np.testing.assert_array_equal(back.point_data["id"], mesh.point_data["id"])


def test_killed_run(run2d, tmp_path):
    """A run killed by SIGKILL: no summary.json, a log with a partial last line, the master index missing."""
    src, _ = run2d
    out = tmp_path / "killed"
    shutil.copytree(src, out)
    (out / "summary.json").unlink()
    header, rows = _csv_rows(out / "log.csv")
    extra = list(rows[-1])
    extra[header.index("step")] = "999"
    extra[header.index("q_over_p")] = "nan"
    extra[header.index("residual")] = "inf"
    extra[header.index("event")] = ""
    with open(out / "log.csv", "a", encoding="utf-8") as f:
        f.write(",".join(extra) + "\n" + "1000,0.1,she")  # a row, then a row cut by the kill
    (out / "snapshots.h5").unlink()  # frames from the frame files
    run = cdsim.load(out)
    assert run.summary is None
    assert len(run.log) == len(rows) + 1 and run.log.step.iloc[-1] == 999
    assert math.isnan(run.log.q_over_p.iloc[-1]) and run.log.residual.iloc[-1] == math.inf
    assert run.log.event.iloc[-1] == "" and run.log.stage.iloc[-1] == rows[-1][header.index("stage")]
    full = cdsim.load(src)
    assert len(run.frames) == len(full.frames)
    np.testing.assert_array_equal(run.frames[-1]["position"], full.frames[-1]["position"])
    assert run.state().step == full.state().step
    assert "no summary.json" in repr(run)
    # a run still being written: reload() sees what was added
    (out / "summary.json").write_text(json.dumps({"status": "completed"}))
    assert run.summary is None and run.reload().summary == {"status": "completed"}


def test_not_a_run_and_missing_pandas(tmp_path, run2d, monkeypatch):
    from cdsim.io.runload import NotARunError

    with pytest.raises(NotARunError, match="not a cdsim run folder"):
        cdsim.load(tmp_path)
    with pytest.raises(NotARunError, match="give the run folder"):
        cdsim.load(run2d[0] / "log.csv")
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"pip install 'cdsim\[post\]'"):
        cdsim.load(run2d[0]).log  # noqa: B018


def _readme_example() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## Reading a run in Python\n", 1)[1].split("\n## ", 1)[0]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "no python block in the README section"
    return m.group(1)


def test_readme_example_runs(run2d, tmp_path, monkeypatch):
    code = _readme_example()
    assert len(code.strip().splitlines()) == 5, code
    assert '"runs/demo"' in code
    out, _ = run2d
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code.replace('"runs/demo"', repr(str(out))), "README.md", "exec"), ns)
    header, rows = _csv_rows(out / "log.csv")
    shear = [r for r in rows if r[header.index("stage")] == "shear"]
    assert len(shear) > 3
    np.testing.assert_array_equal(ns["tau"].to_numpy(), [-float(r[header.index("stress_xy")]) for r in shear])
    with h5py.File(out / "snapshots.h5", "r") as f:
        n = len(f["step"])
        np.testing.assert_array_equal(ns["x"], f[f"frames/{n - 1:06d}/particles/position"][()][:, :2])
        np.testing.assert_array_equal(ns["h"], f[f"frames/{n - 1:06d}/cell/h"][()])
        back = meshio.read(tmp_path / "last.vtu")
        np.testing.assert_array_equal(back.points, f[f"frames/{n - 1:06d}/particles/position"][()])
