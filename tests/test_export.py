"""Tests of ``cdsim export`` (cdsim/io/export.py): VTU / legacy VTK through meshio, GSD for OVITO.

Every exported number is read back with an INDEPENDENT reader (meshio.read, gsd.hoomd, OVITO's
import_file when it is installed, ParaView's pvpython when it is installed) and compared with the run's own
frame files read with h5py directly (not through cdsim.io.snapshots). The two runs are tiny (80 disks,
60 spheres, ~100 steps) and their cells are tilted and sheared, so the GSD tilt factors xy (and xz, yz in
3D) are nonzero and change from frame to frame; several frames have contacts across the periodic boundary,
the first frame has none (the placeholder line).

OVITO is not in the test extra (a ~200 MB download with its Qt dependency): its test skips unless
``pip install ovito`` was run (docs/export.md).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.io.export import ExportError, gsd_box, parse_frames

sys.path.insert(0, str(Path(__file__).parent))
from helpers import case_dict  # noqa: E402

runner = CliRunner()


# --------------------------------------------------------------------------- tiny runs


def _run(d: dict, out: Path) -> Path:
    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    res = run_case(case_from_dict(d), out, quiet=True)
    assert res.exit_code == 0, res.message
    return out


def make_run2d(out: Path) -> Path:
    """80 disks in a rectangular cell tilted by h_xy = 0.31 L: strain-controlled compression, then simple shear
    (7 frames)."""
    n = 80
    d = case_dict(
        simulation={"dimension": 2, "dt": 1e-4, "seed": 3},
        particles={"count": n, "density": 2600.0,
                   "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        contact={"friction": 0.3}, solver={"tolerance": 1e-4, "max_iterations": 200},
        output={"log_every": 10, "snapshot_every": 25},
        stages=[{"name": "compress", "until": {"steps": 60},
                 "control": {"xx": {"strain_rate": -3.0}, "yy": {"strain_rate": -3.0}, "xy": {"strain_rate": 0.0}}},
                {"name": "shear", "until": {"steps": 50},
                 "control": {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": 5.0}}}],
    )
    side = math.sqrt(n * math.pi * 1.01e-6 / 0.72)
    d["cell"] = {"h": [[1.2 * side, 0.31 * side], [0.0, side / 1.2]]}   # not square: xy = h_xy / h_yy, not / h_xx
    return _run(d, out)


def make_run3d(out: Path) -> Path:
    """60 spheres in a triclinic cell (unequal sides; xy, xz, yz all nonzero): compression, then shear in xy, xz
    and yz (5 frames)."""
    n = 60
    axes = ("xx", "yy", "zz")
    compress = {**{a: {"strain_rate": -3.0} for a in axes}, "xy": {"strain_rate": 0.0},
                "xz": {"strain_rate": 0.0}, "yz": {"strain_rate": 0.0}}
    shear = {**{a: {"strain_rate": 0.0} for a in axes}, "xy": {"strain_rate": 4.0},
             "xz": {"strain_rate": -3.0}, "yz": {"strain_rate": 2.0}}
    d = case_dict(
        simulation={"dimension": 3, "dt": 1e-4, "seed": 4},
        particles={"count": n, "density": 2600.0,
                   "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        contact={"friction": 0.3}, solver={"tolerance": 1e-4, "max_iterations": 200},
        output={"log_every": 10, "snapshot_every": 25},
        stages=[{"name": "compress", "until": {"steps": 50}, "control": compress},
                {"name": "shear", "until": {"steps": 40}, "control": shear}],
    )
    side = (n * 4.0 / 3.0 * math.pi * 1.03e-9 / 0.45) ** (1.0 / 3.0)
    d["cell"] = {"h": [[1.15 * side, 0.2 * side, -0.15 * side], [0.0, side, 0.1 * side], [0.0, 0.0, 0.87 * side]]}
    return _run(d, out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("export_runs")
    return {2: make_run2d(root / "r2d"), 3: make_run3d(root / "r3d")}


# --------------------------------------------------------------------------- the reference: h5py on the run


def h5_frames(run: Path) -> list[dict]:
    """Every frame of the run read with h5py from the frame files named by snapshots.h5's external links."""
    out = []
    with h5py.File(run / "snapshots.h5", "r") as m:
        dim = int(m.attrs["dim"])
        names = sorted(m["frames"].keys(), key=int)
        times = m["time"][()]
        for k, name in enumerate(names):
            link = m["frames"].get(name, getlink=True)
            with h5py.File(run / link.filename, "r") as f:
                fr = {"index": k, "dim": dim, "step": int(f.attrs["step"]), "time": float(f.attrs["time"]),
                      "stage": int(f.attrs["stage"])}
                assert fr["time"] == times[k]
                for group in ("particles", "contacts", "cell"):
                    for key, ds in f[group].items():
                        fr[f"{group}/{key}"] = ds[()]
            out.append(fr)
    return out


def _wrap_diff(a: np.ndarray, b: np.ndarray, h: np.ndarray) -> np.ndarray:
    """|a - b| as the shortest periodic image: positions compared modulo the cell h."""
    d = h.shape[0]
    ds = np.linalg.solve(h, (a[:, :d] - b[:, :d]).T).T
    ds -= np.round(ds)
    return np.linalg.norm(ds @ h.T, axis=1)


def export(run: Path, out: Path, fmt: str, *extra: str):
    r = runner.invoke(app, ["export", str(run), "--format", fmt, "-o", str(out), *extra])
    assert r.exit_code == 0, r.output
    return r


def _h_from_cell_edges(points: np.ndarray, lines: np.ndarray, axis: np.ndarray, dim: int) -> np.ndarray:
    """The cell matrix rebuilt from the exported edges: column b = the edge vector of every edge along b."""
    h = np.zeros((dim, dim))
    for b in range(dim):
        vec = points[lines[axis == b, 1]] - points[lines[axis == b, 0]]
        assert len(vec) == 2 ** (dim - 1)
        np.testing.assert_allclose(vec, np.broadcast_to(vec[0], vec.shape), rtol=0, atol=1e-15)
        h[:, b] = vec[0][:dim]
    return h


# --------------------------------------------------------------------------- vtu / vtk through meshio


@pytest.mark.parametrize("fmt", ["vtu", "vtk"])
@pytest.mark.parametrize("dim", [2, 3])
def test_vtk_export_read_by_meshio(runs, tmp_path, dim, fmt):
    run = runs[dim]
    ref = h5_frames(run)
    out = tmp_path / fmt
    export(run, out, fmt.upper())          # formats are case-insensitive
    assert any(len(fr["contacts/normal_force"]) == 0 for fr in ref)      # the placeholder is exercised
    assert any(len(fr["contacts/normal_force"]) > 5 for fr in ref)
    for fr in ref:
        k, n, nc = fr["index"], len(fr["particles/radius"]), len(fr["contacts/normal_force"])
        # particles: vertex cells, every point array bit for bit (float64 / int64 in both formats)
        m = meshio.read(out / f"particles_{k:06d}.{fmt}")
        assert [(c.type, len(c.data)) for c in m.cells] == [("vertex", n)]
        np.testing.assert_array_equal(m.cells[0].data.ravel(), np.arange(n))
        np.testing.assert_array_equal(m.points, fr["particles/position"])
        for key in ("radius", "velocity", "angular_velocity", "id", "mass"):
            np.testing.assert_array_equal(m.point_data[key], fr[f"particles/{key}"], err_msg=key)
        assert np.issubdtype(m.point_data["id"].dtype, np.integer)
        # contacts: a line per contact (centre of i -> image of j) with its cell data
        m = meshio.read(out / f"contacts_{k:06d}.{fmt}")
        assert [c.type for c in m.cells] == ["line"]
        names = {"normal_force", "tangential_force", "particle_i", "particle_j"} | ({"normal"} if dim == 3 else set())
        assert set(m.cell_data) == names
        if nc:
            seg = m.points[m.cells[0].data]                              # (nc, 2, 3)
            np.testing.assert_array_equal(seg[:, 0], fr["contacts/points"][0::2])
            np.testing.assert_array_equal(seg[:, 1], fr["contacts/points"][1::2])
            for key in names:
                np.testing.assert_array_equal(m.cell_data[key][0], fr[f"contacts/{key}"], err_msg=key)
            # the particle ids of a contact are the particles at its two ends (independent of the writer)
            rows = {int(i): r for r, i in enumerate(fr["particles/id"])}
            ri = [rows[int(i)] for i in m.cell_data["particle_i"][0]]
            np.testing.assert_array_equal(seg[:, 0], fr["particles/position"][ri])
        else:
            assert len(m.cells[0].data) == 1 and np.all(m.points == 0)
            assert m.cell_data["particle_i"][0].tolist() == m.cell_data["particle_j"][0].tolist() == [-1]
            assert np.all(m.cell_data["normal_force"][0] == 0)
        # cell: 2^d corners, 4 / 12 edges; h rebuilt from the edge vectors
        m = meshio.read(out / f"cell_{k:06d}.{fmt}")
        assert len(m.points) == 2 ** dim and len(m.cells[0].data) == (4 if dim == 2 else 12)
        np.testing.assert_array_equal(m.points, fr["cell/points"])
        h = _h_from_cell_edges(m.points, m.cells[0].data, m.cell_data["axis"][0], dim)
        np.testing.assert_allclose(h, fr["cell/h"], rtol=0, atol=1e-15 * np.abs(fr["cell/h"]).max())
    # the time index lists every frame with the run's time
    times = [fr["time"] for fr in ref]
    for kind in ("particles", "contacts", "cell"):
        if fmt == "vtu":
            root = ET.parse(out / f"{kind}.pvd").getroot()
            assert root.get("type") == "Collection"
            sets = root.findall("Collection/DataSet")
            assert [float(s.get("timestep")) for s in sets] == times
            assert [s.get("file") for s in sets] == [f"{kind}_{k:06d}.vtu" for k in range(len(ref))]
        else:
            series = json.loads((out / f"{kind}.vtk.series").read_text())
            assert [f["time"] for f in series["files"]] == times
            assert [f["name"] for f in series["files"]] == [f"{kind}_{k:06d}.vtk" for k in range(len(ref))]
    with open(out / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["frame"]), int(r["step"]), float(r["time"]), int(r["n_contacts"])) for r in rows] == \
        [(fr["index"], fr["step"], fr["time"], len(fr["contacts/normal_force"])) for fr in ref]


def test_frames_subset_and_pvd_times(runs, tmp_path):
    run = runs[2]
    ref = h5_frames(run)
    n = len(ref)
    export(run, tmp_path / "e", "vtu", "--frames", "1:5:2, -1")
    want = [1, 3, n - 1]
    sets = ET.parse(tmp_path / "e" / "particles.pvd").getroot().findall("Collection/DataSet")
    assert [s.get("file") for s in sets] == [f"particles_{k:06d}.vtu" for k in want]
    assert [float(s.get("timestep")) for s in sets] == [ref[k]["time"] for k in want]
    assert sorted(p.name for p in (tmp_path / "e").glob("*_*.vtu")) == sorted(
        f"{kind}_{k:06d}.vtu" for kind in ("particles", "contacts", "cell") for k in want)
    for k in want:
        m = meshio.read(tmp_path / "e" / f"particles_{k:06d}.vtu")
        np.testing.assert_array_equal(m.points, ref[k]["particles/position"])
    export(run, tmp_path / "last", "vtk", "--frames", "last")
    assert [p.name for p in sorted((tmp_path / "last").glob("particles_*"))] == [f"particles_{n - 1:06d}.vtk"]


# --------------------------------------------------------------------------- GSD through gsd.hoomd


def _hoomd_h(box) -> np.ndarray:
    """HOOMD's basis vectors as columns: a1 = (Lx, 0, 0), a2 = (xy Ly, Ly, 0), a3 = (xz Lz, yz Lz, Lz)."""
    lx, ly, lz, xy, xz, yz = (float(v) for v in box)
    return np.array([[lx, xy * ly, xz * lz], [0.0, ly, yz * lz], [0.0, 0.0, lz]])


@pytest.mark.parametrize("dim", [2, 3])
def test_gsd_export_read_by_gsd_hoomd(runs, tmp_path, dim):
    gsd_hoomd = pytest.importorskip("gsd.hoomd")
    run = runs[dim]
    ref = h5_frames(run)
    export(run, tmp_path, "gsd")
    with h5py.File(run / "checkpoint.h5", "r") as f:           # moments of inertia, by id, from the solver state
        inertia_of = dict(zip(f["particles/ids"][()].tolist(), f["particles/inertia"][()].tolist(), strict=True))
    worst = {}
    crossing = 0                                               # contacts whose partner image is outside the cell
    with gsd_hoomd.open(tmp_path / "trajectory.gsd", "r") as traj:
        assert len(traj) == len(ref)
        tilts = []
        for g, fr in zip(traj, ref, strict=True):
            h = fr["cell/h"]
            scale = np.abs(h).max()
            assert g.configuration.step == fr["step"] and g.configuration.dimensions == dim
            box = g.configuration.box
            hg = _hoomd_h(box)
            if dim == 2:
                assert box[2] == 1.0 and box[4] == box[5] == 0.0
                hg = hg[:2, :2]
            np.testing.assert_allclose(hg, h, rtol=0, atol=2e-7 * scale)        # box is float32 in the schema
            tilts.append(box[3:])
            np.testing.assert_array_equal(g.log["cdsim/h"], h)
            assert g.log["cdsim/time"][0] == fr["time"] and g.log["cdsim/stage"][0] == fr["stage"]
            # particles: GSD position + cell centre = the run's position, modulo the cell
            centre = h @ np.full(dim, 0.5)
            assert g.particles.N == len(fr["particles/radius"])
            pos = np.asarray(g.particles.position, np.float64)
            if dim == 2:
                assert np.all(pos[:, 2] == 0)
            s = np.linalg.solve(hg, pos[:, :dim].T).T                           # inside HOOMD's centred box
            assert np.all(np.abs(s) <= 0.5 + 1e-6)
            err = _wrap_diff(pos[:, :dim] + centre, fr["particles/position"], h)
            worst["position"] = max(worst.get("position", 0), err.max() / scale)
            assert err.max() <= 1e-6 * scale
            np.testing.assert_allclose(g.log["cdsim/origin"][:dim], centre, rtol=1e-15)
            ids = g.log["particles/id"]
            np.testing.assert_array_equal(ids, fr["particles/id"])
            r = fr["particles/radius"]
            np.testing.assert_allclose(g.particles.diameter, 2 * r, rtol=1e-7)
            v = fr["particles/velocity"]
            np.testing.assert_allclose(g.particles.velocity, v, rtol=0, atol=1e-6 * np.abs(v).max() + 1e-30)
            np.testing.assert_allclose(g.particles.mass, fr["particles/mass"], rtol=1e-7)
            assert g.particles.types == ["disk" if dim == 2 else "sphere"] and np.all(g.particles.typeid == 0)
            # rotation: HOOMD angmom = 2 q x (0, I w) with q = 1; moment_inertia from the checkpoint's inertia
            inertia = np.array([inertia_of[int(i)] for i in ids])
            mi = np.asarray(g.particles.moment_inertia, np.float64)
            np.testing.assert_allclose(mi[:, 2], inertia, rtol=1e-6)
            np.testing.assert_allclose(mi[:, :2], 0 if dim == 2 else np.column_stack([inertia, inertia]), rtol=1e-6)
            w = fr["particles/angular_velocity"]
            am = np.asarray(g.particles.angmom, np.float64)
            assert np.all(am[:, 0] == 0)
            with np.errstate(invalid="ignore", divide="ignore"):
                w_back = np.where(mi > 0, am[:, 1:] / (2 * mi), 0.0)
            np.testing.assert_allclose(w_back, w, rtol=2e-6, atol=1e-6 * np.abs(w).max() + 1e-30)
            np.testing.assert_array_equal(g.log["particles/angular_velocity"], w)
            np.testing.assert_array_equal(g.particles.orientation, np.tile([1.0, 0, 0, 0], (len(r), 1)))
            # contacts are bonds between the rows of particle_i and particle_j
            nc = len(fr["contacts/normal_force"])
            assert g.bonds.N == nc and g.bonds.types == ["contact"]
            if nc:
                grp = np.asarray(g.bonds.group)
                np.testing.assert_array_equal(ids[grp[:, 0]], fr["contacts/particle_i"])
                np.testing.assert_array_equal(ids[grp[:, 1]], fr["contacts/particle_j"])
                # the bond vector, as the shortest image in the GSD box, is the contact's branch vector
                bond = pos[grp[:, 1], :dim] - pos[grp[:, 0], :dim]
                branch = (fr["contacts/points"][1::2] - fr["contacts/points"][0::2])[:, :dim]
                assert _wrap_diff(bond, branch, h).max() <= 1e-6 * scale
                sb = np.linalg.solve(h, fr["contacts/points"][1::2, :dim].T).T
                crossing += int(np.sum(np.any((sb < 0) | (sb >= 1), axis=1)))
                for key in ("normal_force", "tangential_force", "particle_i", "particle_j") + (
                        ("normal",) if dim == 3 else ()):
                    np.testing.assert_array_equal(g.log[f"bonds/{key}"], fr[f"contacts/{key}"], err_msg=key)
        assert crossing > 0                                                # bonds through the boundary exist
        tilts = np.array(tilts)
        assert np.all(np.abs(tilts[:, 0]) > 0.15)                          # a tilted cell ...
        assert np.ptp(tilts[:, 0]) > 0.005                                 # ... whose tilt changes (shear)
        if dim == 3:
            assert np.all(np.abs(tilts[:, 1]) > 0.1) and np.all(np.abs(tilts[:, 2]) > 0.05)
    print(f"gsd {dim}D: largest position error / cell size = {worst['position']:.2e}")


def test_gsd_box_convention():
    h = np.array([[2.0, 0.9, -0.8], [0.0, 3.0, 0.4], [0.0, 0.0, 4.0]])
    box = gsd_box(h)
    np.testing.assert_allclose(box, [2.0, 3.0, 4.0, 0.3, -0.2, 0.1])
    np.testing.assert_allclose(_hoomd_h(box), h)
    np.testing.assert_allclose(gsd_box(h[:2, :2]), [2.0, 3.0, 1.0, 0.3, 0.0, 0.0])
    with pytest.raises(ValueError, match="upper triangular"):
        gsd_box(h.T)


# --------------------------------------------------------------------------- GSD through OVITO


@pytest.mark.parametrize("dim", [2, 3])
def test_gsd_export_read_by_ovito(runs, tmp_path, dim):
    """OVITO reads the trajectory with its cell: the cell matrix, the particles, the ids and the contacts
    (bonds, which OVITO draws through the periodic boundary by the minimum image) are the run's."""
    pytest.importorskip("gsd.hoomd")
    ovito_io = pytest.importorskip("ovito.io", reason="OVITO not installed: pip install ovito (docs/export.md)")
    run = runs[dim]
    ref = h5_frames(run)
    export(run, tmp_path, "gsd")
    pipeline = ovito_io.import_file(str(tmp_path / "trajectory.gsd"))
    assert pipeline.num_frames == len(ref)
    for k, fr in enumerate(ref):
        data = pipeline.compute(k)
        h = fr["cell/h"]
        scale = np.abs(h).max()
        cell = np.asarray(data.cell[...])                       # 3 x 4: the basis vectors, then the origin
        np.testing.assert_allclose(cell[:dim, :dim], h, rtol=0, atol=2e-7 * scale)
        np.testing.assert_allclose(cell[:dim, 3], -h @ np.full(dim, 0.5), rtol=0, atol=2e-7 * scale)
        assert data.cell.is2D == (dim == 2) and all(data.cell.pbc)
        assert data.attributes["Timestep"] == fr["step"]
        assert data.attributes["cdsim/time"] == pytest.approx(fr["time"], rel=1e-15)
        p = data.particles
        assert p.count == len(fr["particles/radius"])
        np.testing.assert_array_equal(p["id"][...], fr["particles/id"])
        np.testing.assert_allclose(p["Radius"][...], fr["particles/radius"], rtol=1e-7)
        # OVITO's positions relative to its cell origin are the run's positions (modulo the cell)
        pos = np.asarray(p.positions[...], np.float64)
        assert _wrap_diff(pos[:, :dim] - cell[:dim, 3], fr["particles/position"], h).max() <= 1e-6 * scale
        v = fr["particles/velocity"]
        np.testing.assert_allclose(p.velocities[...], v, rtol=0, atol=1e-6 * np.abs(v).max() + 1e-30)
        nc = len(fr["contacts/normal_force"])
        bonds = p.bonds
        assert (0 if bonds is None else bonds.count) == nc
        if nc:
            top = np.asarray(bonds.topology[...])
            vec = pos[top[:, 1]] - pos[top[:, 0]] + np.asarray(bonds["Periodic Image"][...]) @ cell[:, :3].T
            branch = fr["contacts/points"][1::2] - fr["contacts/points"][0::2]
            np.testing.assert_allclose(vec, branch, rtol=0, atol=1e-6 * scale)
            np.testing.assert_array_equal(bonds["normal_force"][...], fr["contacts/normal_force"])


# --------------------------------------------------------------------------- ParaView reads the indexes


_PV_SCRIPT = r"""
import json, sys
from paraview import servermanager as sm
from paraview.simple import OpenDataFile
out = {}
for path in sys.argv[1:]:
    r = OpenDataFile(path)
    steps = []
    for t in r.TimestepValues:
        r.UpdatePipeline(t)
        d = sm.Fetch(r)
        pd = d.GetPointData()
        steps.append([d.GetNumberOfPoints(), d.GetNumberOfCells(),
                      sorted(pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays()))])
    out[path] = {"reader": r.GetXMLName(), "times": [float(t) for t in r.TimestepValues], "steps": steps}
print("PV_JSON " + json.dumps(out))
"""


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="ParaView's pvpython not installed")
def test_paraview_opens_pvd_and_vtk_series(runs, tmp_path):
    run = runs[3]
    ref = h5_frames(run)
    export(run, tmp_path / "vtu", "vtu")
    export(run, tmp_path / "vtk", "vtk")
    script = tmp_path / "pv.py"
    script.write_text(_PV_SCRIPT)
    files = [tmp_path / "vtu" / "particles.pvd", tmp_path / "vtu" / "contacts.pvd",
             tmp_path / "vtk" / "cell.vtk.series", tmp_path / "vtk" / "particles.vtk.series"]
    r = subprocess.run(["pvpython", str(script), *map(str, files)], capture_output=True, text=True, timeout=300)
    line = next((x for x in r.stdout.splitlines() if x.startswith("PV_JSON ")), None)
    assert line is not None, r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.loads(line[len("PV_JSON "):])
    times = [fr["time"] for fr in ref]
    n = len(ref[0]["particles/radius"])
    for path in files:
        got = rep[str(path)]
        assert got["times"] == pytest.approx(times, rel=1e-12, abs=1e-15), path
    for key in (files[0], files[3]):
        steps = rep[str(key)]["steps"]
        assert all(s[0] == s[1] == n for s in steps)
        assert all(set(s[2]) == {"radius", "velocity", "angular_velocity", "id", "mass"} for s in steps)
    assert [s[1] for s in rep[str(files[1])]["steps"]] == [max(1, len(fr["contacts/normal_force"])) for fr in ref]
    assert all(s[0] == 8 and s[1] == 12 for s in rep[str(files[2])]["steps"])


# --------------------------------------------------------------------------- --frames and CLI errors


def test_parse_frames():
    assert parse_frames("all", 5) == [0, 1, 2, 3, 4]
    assert parse_frames("last", 5) == [4]
    assert parse_frames("-2", 5) == [3]
    assert parse_frames("0", 5) == [0]
    assert parse_frames("1:4", 5) == [1, 2, 3]
    assert parse_frames("::2", 5) == [0, 2, 4]
    assert parse_frames("::-2", 5) == [0, 2, 4]
    assert parse_frames("3:", 5) == [3, 4]
    assert parse_frames(":100", 3) == [0, 1, 2]              # slice bounds clip, as in Python
    assert parse_frames("4, 0:2 ,last,1", 5) == [0, 1, 4]      # union, in frame order, each once
    assert parse_frames(" ALL ", 2) == [0, 1]
    for bad, match in [("5", "out of range"), ("-6", "out of range"), ("x", "not a frame index"),
                       ("1:2:0", "step cannot be zero"), ("1:2:3:4", "a:b or a:b:c"), ("a:b", "integers"),
                       ("3:1", "selects no frame"), ("", "empty"), ("1,,2", "empty item"), ("1.5", "not a frame")]:
        with pytest.raises(ExportError, match=match) as e:
            parse_frames(bad, 5)
        assert e.value.option == "--frames"


def test_cli_errors_exit_2(runs, tmp_path, monkeypatch):
    run = runs[2]
    cases = [
        (["--format", "pdb", "-o", str(tmp_path / "a")], "--format: unknown format 'pdb'"),
        (["--format", "vtu", "-o", str(tmp_path / "a"), "--frames", "99"], "--frames: '99': frame 99 is out of range"),
        (["--format", "vtu", "-o", str(tmp_path / "a"), "--frames", "1:x"], "--frames"),
        (["--format", "vtu", "-o", str(tmp_path / "a"), "--frames", "4:2"], "--frames: '4:2' selects no frame"),
    ]
    for args, message in cases:
        r = runner.invoke(app, ["export", str(run), *args])
        assert r.exit_code == 2 and message in r.output, r.output
        assert "Traceback" not in r.output
    assert not (tmp_path / "a").exists()                       # nothing written on bad input
    # missing, empty and snapshot-less run folders
    r = runner.invoke(app, ["export", str(tmp_path / "nope"), "--format", "vtu", "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "no such run folder" in r.output
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["export", str(tmp_path / "empty"), "--format", "vtu", "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "no snapshots.h5" in r.output
    from cdsim.io.snapshots import SnapshotWriter

    (tmp_path / "noframes").mkdir()
    SnapshotWriter(tmp_path / "noframes", 2).close()
    r = runner.invoke(app, ["export", str(tmp_path / "noframes"), "--format", "gsd", "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "no snapshot frames" in r.output, r.output
    # missing --format / -o: typer's usage error, exit 2
    assert runner.invoke(app, ["export", str(run), "-o", str(tmp_path / "a")]).exit_code == 2
    assert runner.invoke(app, ["export", str(run), "--format", "vtu"]).exit_code == 2
    # an existing export is not overwritten without --overwrite
    export(run, tmp_path / "b", "vtu", "--frames", "0")
    r = runner.invoke(app, ["export", str(run), "--format", "vtu", "-o", str(tmp_path / "b"), "--frames", "0"])
    assert r.exit_code == 2 and "--overwrite" in r.output
    export(run, tmp_path / "b", "vtu", "--frames", "0", "--overwrite")
    # gsd not installed: exit 2 with the pip command
    monkeypatch.setitem(sys.modules, "gsd", None)
    monkeypatch.setitem(sys.modules, "gsd.hoomd", None)
    r = runner.invoke(app, ["export", str(run), "--format", "gsd", "-o", str(tmp_path / "g")])
    assert r.exit_code == 2 and "pip install gsd" in r.output, r.output
    assert not (tmp_path / "g").exists()


# --------------------------------------------------------------------------- packings: export -> particles.from


@pytest.mark.parametrize("fmt,ext", [("xyz", "xyz"), ("lammps-data", "data")])
@pytest.mark.parametrize("dim", [2, 3])
def test_packing_export_round_trip(runs, tmp_path, dim, fmt, ext):
    """Export the last frame as a packing, start a case from it (particles.from), and get the frame back: the
    positions modulo the cell, radii, fluctuating velocities, spins, ids and h to round-off (the reference:
    the run's frame file read with h5py), LAMMPS data also the masses."""
    from helpers import STRAIN0, STRAIN0_3D

    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state

    export(runs[dim], tmp_path / "p", fmt, "--frames", "last")
    ref = h5_frames(runs[dim])[-1]
    path = tmp_path / "p" / f"particles_{ref['index']:06d}.{ext}"
    assert path.is_file() and not (tmp_path / "p" / "contacts.pvd").exists()
    d = case_dict(simulation={"dimension": dim, "dt": 1e-4, "seed": 1},
                  stages=[{"until": {"steps": 1}, "control": dict(STRAIN0_3D if dim == 3 else STRAIN0)}])
    d["particles"] = {"from": str(path), **({"density": 2600.0} if fmt == "xyz" else {})}
    d["cell"] = {}
    st = initial_state(case_from_dict(d))
    h = ref["cell/h"]
    np.testing.assert_allclose(st.h, h, rtol=1e-12, atol=1e-15 * np.abs(h).max())
    order = np.argsort(st.ids)
    ref_order = np.argsort(ref["particles/id"])
    assert np.array_equal(st.ids[order], ref["particles/id"][ref_order])
    x = (st.s @ st.h.T)[order]
    assert _wrap_diff(x, ref["particles/position"][ref_order], h).max() < 1e-12 * np.abs(h).max()
    np.testing.assert_allclose(st.radius[order], ref["particles/radius"][ref_order], rtol=1e-12)
    v_ref = ref["particles/velocity"][ref_order][:, :dim]
    np.testing.assert_allclose(st.v[order], v_ref, rtol=1e-12, atol=1e-12 * np.abs(v_ref).max())
    w_ref = ref["particles/angular_velocity"][ref_order]
    w_got = st.w[order]
    if dim == 2:
        w_ref, w_got = w_ref[:, 2], w_got[:, 2]
    np.testing.assert_allclose(w_got, w_ref, rtol=1e-12, atol=1e-12 * np.abs(w_ref).max())
    np.testing.assert_allclose(st.mass[order], ref["particles/mass"][ref_order], rtol=1e-12)
