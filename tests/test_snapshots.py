"""Tests of cdsim.io.snapshots: round trip, meshio and ParaView as independent readers, crash safety, resume.

Layout under test: <run>/snapshots.h5 (master with external links), <run>/snapshots.xdmf (index),
<run>/snapshots.d/frame_<k:06d>.h5 (one file per frame); see the module docstring.
"""

from __future__ import annotations

import copy
import os
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from cdsim.io.snapshots import SnapshotWriter, read_snapshots

REPO = Path(__file__).resolve().parents[1]
ARRAY_KEYS = (
    "positions",
    "radius",
    "velocity",
    "angular_velocity",
    "ids",
    "contact_a",
    "contact_b",
    "normal_force",
    "tangential_force",
    "particle_i",
    "particle_j",
    "h",
)
INT_KEYS = ("ids", "particle_i", "particle_j")
#: SnapshotWriter.write argument -> the key read_snapshots / read_frame give it (the frame file's dataset name)
READ_KEY = {"positions": "position", "ids": "id"}


def random_frame(
    rng: np.random.Generator, dim: int, n: int, nc: int, step: int, time_: float, stage: int = 0
):
    """Keyword arguments of one ``SnapshotWriter.write`` call with random but consistent data.

    Contacts join random pairs; ``contact_b`` = centre of i + a short branch vector, so some segments
    stick out of the cell like contacts across the periodic boundary. Ids are not 0..N-1 on purpose.
    """
    h = np.triu(rng.uniform(-0.3, 0.3, (dim, dim))) + np.diag(rng.uniform(1.0, 2.0, dim))
    positions = rng.random((n, dim)) @ h.T  # x = h s, s in [0, 1)^d
    ids = rng.permutation(10 * n)[:n].astype(np.int64)
    ii = rng.integers(0, n, nc)
    jj = rng.integers(0, n, nc)
    contact_a = positions[ii]
    contact_b = contact_a + rng.normal(scale=0.05, size=(nc, dim))
    return {
        "step": step,
        "time": time_,
        "stage": stage,
        "positions": positions,
        "radius": rng.uniform(0.01, 0.02, n),
        "velocity": rng.normal(size=(n, dim)),
        "angular_velocity": rng.normal(size=(n,) if dim == 2 else (n, 3)),
        "ids": ids,
        "contact_a": contact_a,
        "contact_b": contact_b,
        "normal_force": rng.uniform(0.0, 1.0, nc),
        "tangential_force": rng.normal(size=(nc,) if dim == 2 else (nc, 3)),
        "particle_i": ids[ii],
        "particle_j": ids[jj],
        "h": h,
    }


def write_series(run_dir: Path, dim: int, ncs, seed: int = 0, n: int = 50, steps=None) -> list[dict]:
    """Write one frame per entry of ``ncs`` (its contact count) into a new series; return the inputs."""
    rng = np.random.default_rng(seed)
    steps = list(steps) if steps is not None else [10 * k for k in range(len(ncs))]
    frames = [
        random_frame(rng, dim, n, nc, step, 1e-3 * step, stage=k // 2)
        for k, (nc, step) in enumerate(zip(ncs, steps, strict=True))
    ]
    with SnapshotWriter(run_dir, dim) as w:
        for fr in frames:
            w.write(**fr)
        assert w.frames == len(frames)
    return frames


def assert_frame_equal(got: dict, want: dict) -> None:
    assert (got["step"], got["time"], got["stage"]) == (want["step"], want["time"], want["stage"])
    assert not set(READ_KEY) & set(got), "read keys are the file's names, not the writer's arguments"
    for key in ARRAY_KEYS:
        expected = np.asarray(want[key])
        value = got[READ_KEY.get(key, key)]
        assert value.shape == expected.shape, key
        assert value.dtype == (np.int64 if key in INT_KEYS else np.float64), key
        np.testing.assert_array_equal(value, expected, err_msg=key)


def pad3(a: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0], 3))
    out[:, : a.shape[1]] = a
    return out


def xdmf_frames(xdmf: Path) -> list[ET.Element]:
    """The per-frame Spatial collections of a snapshots.xdmf (parsed with xml.etree)."""
    temporal = ET.parse(xdmf).getroot().find("Domain/Grid")
    assert temporal.get("CollectionType") == "Temporal"
    return list(temporal.findall("Grid"))


def hdf_refs(element: ET.Element) -> list[tuple[str, tuple[int, ...]]]:
    """(file:/dataset, dimensions) of every HDF DataItem below ``element``."""
    return [
        (di.text.strip(), tuple(int(x) for x in di.get("Dimensions").split()))
        for di in element.iter("DataItem")
        if di.get("Format") == "HDF"
    ]


# --------------------------------------------------------------------------- 1. round trip


@pytest.mark.parametrize("dim", [2, 3])
def test_round_trip_and_master_links(tmp_path, dim):
    frames = write_series(tmp_path, dim, ncs=[7, 0, 12])
    got = read_snapshots(tmp_path)
    assert len(got) == 3
    for g, w in zip(got, frames, strict=True):
        assert_frame_equal(g, w)

    # The master resolves each frame through an HDF5 external link with a RELATIVE path; check it
    # from a copy of the run folder (the original deleted) and from another working directory.
    copied = tmp_path.parent / (tmp_path.name + "_copy")
    shutil.copytree(tmp_path, copied)
    shutil.rmtree(tmp_path / "snapshots.d")
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path.parent)
        with h5py.File(copied / "snapshots.h5", "r") as f:
            assert f.attrs["frames"] == 3 and f.attrs["dim"] == dim
            np.testing.assert_array_equal(f["step"][()], [w["step"] for w in frames])
            np.testing.assert_array_equal(f["time"][()], [w["time"] for w in frames])
            np.testing.assert_array_equal(f["stage"][()], [w["stage"] for w in frames])
            np.testing.assert_array_equal(f["n_contacts"][()], [7, 0, 12])
            for k, w in enumerate(frames):
                link = f["frames"].get(f"{k:06d}", getlink=True)
                assert isinstance(link, h5py.ExternalLink)
                assert link.filename == f"snapshots.d/frame_{k:06d}.h5" and link.path == "/"
                np.testing.assert_array_equal(
                    f[f"frames/{k:06d}/particles/position"][()], pad3(w["positions"])
                )
                np.testing.assert_array_equal(
                    f[f"frames/{k:06d}/contacts/normal_force"][()], w["normal_force"]
                )
                np.testing.assert_array_equal(f[f"frames/{k:06d}/cell/h"][()], w["h"])
                assert f[f"frames/{k:06d}"].attrs["step"] == w["step"]
    finally:
        os.chdir(cwd)


def test_cell_corners_and_edges(tmp_path):
    """The cell grid holds the corners 0, a1, a1+a2, a2 (columns of h) and the 4 edges between them."""
    h = np.array([[2.0, 0.5], [0.0, 1.5]])
    fr = random_frame(np.random.default_rng(1), 2, 5, 1, 0, 0.0)
    fr["h"] = h
    with SnapshotWriter(tmp_path, 2) as w:
        w.write(**fr)
    with h5py.File(tmp_path / "snapshots.d" / "frame_000000.h5", "r") as f:
        corners = f["cell/points"][()]
        edges = f["cell/connectivity"][()]
    a1, a2 = h[:, 0], h[:, 1]
    np.testing.assert_allclose(corners, pad3(np.array([0 * a1, a1, a1 + a2, a2])), rtol=0, atol=1e-15)
    assert {frozenset(e) for e in edges.tolist()} == {frozenset(e) for e in ([0, 1], [1, 2], [2, 3], [3, 0])}


def test_cell_corners_and_edges_3d(tmp_path):
    """3D: the 8 corners of the parallelepiped spanned by the columns of a tilted h, and its 12 edges,
    4 along each basis vector; the .xdmf cell grid has 8 points and 12 lines; h is its Grid attribute."""
    h = np.array([[2.0, 0.5, -0.3], [0.0, 1.5, 0.4], [0.0, 0.0, 1.2]])
    fr = random_frame(np.random.default_rng(1), 3, 5, 2, 0, 0.0)
    fr["h"] = h
    with SnapshotWriter(tmp_path, 3) as w:
        w.write(**fr)
    with h5py.File(tmp_path / "snapshots.d" / "frame_000000.h5", "r") as f:
        corners = f["cell/points"][()]
        edges = f["cell/connectivity"][()]
        np.testing.assert_array_equal(f["cell/h"][()], h)
    a1, a2, a3 = h[:, 0], h[:, 1], h[:, 2]
    want = np.array([0 * a1, a1, a1 + a2, a2, a2 + a3, a1 + a2 + a3, a1 + a3, a3])  # Gray code order
    np.testing.assert_allclose(corners, want, rtol=0, atol=1e-15)
    assert edges.shape == (12, 2) and len({frozenset(e) for e in edges.tolist()}) == 12
    along = [corners[b] - corners[a] for a, b in edges]
    for col in (a1, a2, a3):  # every edge is +- one basis vector, 4 edges per basis vector
        assert sum(np.allclose(v, col) or np.allclose(v, -col) for v in along) == 4
    (el,) = xdmf_frames(tmp_path / "snapshots.xdmf")
    cell = el.find("Grid[@Name='cell']")
    assert cell.find("Topology").get("NumberOfElements") == "12"
    assert cell.find("Topology").get("NodesPerElement") == "2"
    assert cell.find("Geometry/DataItem").get("Dimensions") == "8 3"
    assert cell.find("Attribute[@Name='h']/DataItem").get("Dimensions") == "3 3"


# --------------------------------------------------------------------------- 2. meshio


def meshio_read_grid(xdmf: Path, frame: ET.Element, name: str) -> meshio.Mesh:
    """Read one grid of one frame of our XDMF with meshio's XDMF reader.

    meshio 5.3 cannot read the series itself: ``meshio.xdmf.TimeSeriesReader`` wants a Uniform grid
    per time step (ours are Spatial collections of three grids; it raises "Couldn't find the mesh
    grid"), and its single-mesh reader takes one Uniform grid per file and rejects the ``<Time>``
    element and Grid-centred attributes. So each grid element of our .xdmf, unchanged apart from
    those two removals, is put into a one-grid XDMF document in the same folder (so the relative
    HDF5 paths resolve exactly as in ours) and meshio reads that: its own XML parsing, DataType /
    Precision handling, relative-path resolution and HDF5 reading check our index.
    """
    grid = copy.deepcopy(next(g for g in frame.findall("Grid") if g.get("Name") == name))
    for child in list(grid):
        if child.tag == "Time" or child.get("Center") == "Grid":
            grid.remove(child)
    doc = ET.Element("Xdmf", Version="3.0")
    ET.SubElement(doc, "Domain").append(grid)
    one = xdmf.parent / "_meshio_one_grid.xdmf"
    ET.ElementTree(doc).write(one)
    return meshio.read(one, file_format="xdmf")


@pytest.mark.parametrize("dim", [2, 3])
def test_meshio_reads_every_frame(tmp_path, dim):
    frames = write_series(tmp_path, dim, ncs=[4, 0, 9])
    xdmf = tmp_path / "snapshots.xdmf"
    spatial = xdmf_frames(xdmf)
    assert len(spatial) == 3
    for el, w in zip(spatial, frames, strict=True):
        assert [g.get("Name") for g in el.findall("Grid")] == ["particles", "contacts", "cell"]
        assert float(el.find("Grid/Time").get("Value")) == w["time"]

        m = meshio_read_grid(xdmf, el, "particles")
        np.testing.assert_array_equal(m.points, pad3(w["positions"]))
        np.testing.assert_array_equal(m.point_data["radius"], w["radius"])
        assert m.cells[0].type == "vertex" and len(m.cells[0].data) == len(w["radius"])

        m = meshio_read_grid(xdmf, el, "contacts")
        assert m.cells[0].type == "line"
        nc = len(w["normal_force"])
        if nc:
            points = np.empty((2 * nc, 3))
            points[0::2], points[1::2] = pad3(w["contact_a"]), pad3(w["contact_b"])
            np.testing.assert_array_equal(m.points, points)
            np.testing.assert_array_equal(m.points[m.cells[0].data[:, 1]], pad3(w["contact_b"]))
            np.testing.assert_array_equal(m.cell_data["normal_force"][0], w["normal_force"])
            np.testing.assert_array_equal(m.cell_data["particle_j"][0], w["particle_j"])
        else:  # the documented placeholder: one zero-length line, zero force, ids -1
            assert len(m.cells[0].data) == 1
            np.testing.assert_array_equal(m.points, np.zeros((2, 3)))
            np.testing.assert_array_equal(m.cell_data["normal_force"][0], [0.0])
            np.testing.assert_array_equal(m.cell_data["particle_i"][0], [-1])

        m = meshio_read_grid(xdmf, el, "cell")
        assert len(m.points) == 2**dim and len(m.cells[0].data) == dim * 2 ** (dim - 1)
        np.testing.assert_allclose(m.points[1, :dim], w["h"][:, 0], rtol=0, atol=1e-15)  # corner a1


@pytest.mark.parametrize("dim", [2, 3])
def test_xdmf_structure(tmp_path, dim):
    """What ParaView 5.11 needs (architecture notes), checked without ParaView."""
    write_series(tmp_path, dim, ncs=[3, 0])
    text = (tmp_path / "snapshots.xdmf").read_text()
    assert "HyperSlab" not in text
    root = ET.fromstring(text)
    assert root.get("Version") == "3.0"
    for el in xdmf_frames(tmp_path / "snapshots.xdmf"):
        for grid in el.findall("Grid"):
            assert grid.find("Time") is not None
            topo = grid.find("Topology")
            if topo.get("TopologyType") == "Polyline":
                assert topo.get("NodesPerElement") == "2"
        assert el.find("Grid[@Name='particles']/Topology").get("TopologyType") == "Polyvertex"
        assert el.find("Grid[@Name='cell']/Attribute[@Name='h']").get("Center") == "Grid"
        assert {g.find("Geometry").get("GeometryType") for g in el.findall("Grid")} == {"XYZ"}
        assert el.find("Grid[@Name='particles']/Attribute[@Name='radius']").get("Center") == "Node"
        contacts = el.find("Grid[@Name='contacts']")
        names = [a.get("Name") for a in contacts.findall("Attribute")]
        # the same cell arrays with and without contacts (the placeholder); 3D adds the unit normal
        assert names == ["normal_force", "tangential_force", "particle_i", "particle_j"] + (["normal"] if dim == 3
                                                                                           else [])
        tan = contacts.find("Attribute[@Name='tangential_force']")
        assert tan.get("AttributeType") == ("Scalar" if dim == 2 else "Vector")
        assert tan.find("DataItem").get("Dimensions").split()[1:] == ([] if dim == 2 else ["3"])
    for di in root.iter("DataItem"):
        assert di.get("DataType") in ("Float", "Int") and di.get("Precision") == "8"
        assert di.get("NumberType") is None  # meshio rejects DataType and NumberType together
    refs = hdf_refs(root)
    assert refs and all(r.startswith("snapshots.d/frame_") for r, _ in refs)  # relative to the .xdmf
    assert len({r for r, _ in refs}) == len(refs)  # every array its own dataset


# --------------------------------------------------------------------------- 3. ParaView


def _pv_check_script() -> Path | None:
    path = Path(os.environ.get("CDSIM_PV_CHECK", REPO.parent / "shared" / "tools" / "pv_check.py"))
    return path if path.is_file() else None


def _paraview_commands(script: Path) -> list[list[str]] | None:
    """Command lines checking all three readers, or None when ParaView is not installed."""
    pvpython = shutil.which("pvpython")
    if pvpython:  # pv_check's "--reader all" starts one pvpython per reader itself
        return [[pvpython, str(script), "--reader", "all"]]
    for python in ("/usr/bin/python3", shutil.which("python3")):
        if (
            python
            and subprocess.run([python, "-c", "import paraview.simple"], capture_output=True).returncode == 0
        ):
            return [
                [python, str(script), "--reader", r] for r in ("Xdmf3ReaderS", "Xdmf3ReaderT", "XDMFReader")
            ]
    return None


@pytest.mark.parametrize("dim", [2, 3])
def test_paraview_reads_series(tmp_path, dim):
    script = _pv_check_script()
    if script is None:
        pytest.skip("pv_check.py not found (set CDSIM_PV_CHECK)")
    commands = _paraview_commands(script)
    if commands is None:
        pytest.skip("ParaView (pvpython or python3 with paraview) is not installed")
    run = tmp_path / "run"
    run.mkdir()
    write_series(run, dim, ncs=[5, 0, 8])  # includes a frame without contacts
    copied = tmp_path / "copied_run"  # a copied run folder must still open (relative HDF5 paths)
    shutil.copytree(run, copied)
    shutil.rmtree(run)
    args = [
        str(copied / "snapshots.xdmf"),
        "--point-arrays",
        "radius,velocity,angular_velocity,id",
        "--cell-arrays",
        "normal_force,tangential_force,particle_i,particle_j" + (",normal" if dim == 3 else ""),
        "--expect-steps",
        "3",
        "--expect-moving",
        "--expect-points",
        "50",
    ]
    for cmd in commands:
        proc = subprocess.run(cmd + args, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        print(proc.stdout, proc.stderr)
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
        assert "RESULT: FAIL" not in proc.stdout and "ERROR" not in proc.stdout


# --------------------------------------------------------------------------- 4. crash safety

CHILD = r"""
import sys
import numpy as np
from cdsim.io.snapshots import SnapshotWriter

run_dir, resume = sys.argv[1], sys.argv[2]
w = SnapshotWriter(run_dir, 2, resume_after_step=None if resume == "new" else int(resume))
rng = np.random.default_rng(w.frames)
n = 200
for k in range(w.frames, 1_000_000):
    nc = (37 * k) % 120  # includes 0
    pos = rng.random((n, 2))
    ii, jj = rng.integers(0, n, (2, nc))
    w.write(step=10 * k, time=0.01 * k, stage=0, positions=pos, radius=np.full(n, 0.01),
            velocity=rng.normal(size=(n, 2)), angular_velocity=rng.normal(size=n), ids=np.arange(n),
            contact_a=pos[ii], contact_b=pos[jj], normal_force=rng.random(nc),
            tangential_force=rng.normal(size=nc), particle_i=ii, particle_j=jj, h=np.eye(2))
"""


def _listed_in_master(run_dir: Path) -> list[str]:
    with h5py.File(run_dir / "snapshots.h5", "r") as f:
        return [f["frames"].get(k, getlink=True).filename for k in sorted(f["frames"])]


def _check_consistent(run_dir: Path) -> list[int]:
    """Every frame listed by snapshots.xdmf and snapshots.h5 is fully readable; returns the steps."""
    xdmf = run_dir / "snapshots.xdmf"
    frames = xdmf_frames(xdmf)  # the xdmf must parse
    xdmf_files = []
    for el in frames:
        refs = hdf_refs(el)
        files = {r.split(":")[0] for r, _ in refs}
        assert len(files) == 1
        xdmf_files.append(files.pop())
        for ref, dims in refs:
            fname, dset = ref.split(":")
            with h5py.File(run_dir / fname, "r") as f:
                data = f[dset][()]
                assert data.shape == dims, ref
    master = _listed_in_master(run_dir)
    # the xdmf lists a prefix of the master's frames (one fewer after a kill between their replaces;
    # possibly more fewer after a kill while a resuming writer drops frames)
    assert master[: len(xdmf_files)] == xdmf_files
    with h5py.File(run_dir / "snapshots.h5", "r") as f:
        for k in sorted(f["frames"]):
            g = f["frames"][k]
            for name in (
                "particles/position",
                "particles/velocity",
                "contacts/points",
                "contacts/normal_force",
                "cell/points",
                "cell/h",
            ):
                g[name][()]
    steps = [fr["step"] for fr in read_snapshots(run_dir)]
    assert steps == sorted(set(steps))
    return steps


def test_crash_safety_sigkill(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    rng = np.random.default_rng(7)
    resume = "new"
    kept_total = []
    for _round in range(5):  # each kill is a new chance to catch a non-atomic write
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path), resume], env=env)
        try:
            deadline = time.monotonic() + 30
            target = 5 + len(kept_total)
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    if len(_listed_in_master(tmp_path)) >= target:
                        break
                except (OSError, KeyError):
                    pass  # no master yet
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.05))  # land anywhere inside a frame's writes
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        assert proc.returncode == -signal.SIGKILL, "the child died on its own"
        steps = _check_consistent(tmp_path)
        assert len(steps) >= 5
        # resume as a restarted run would, from a "checkpoint" a few frames back
        kept_total = [s for s in steps if s <= steps[len(steps) // 2]]
        resume = str(kept_total[-1])
    with SnapshotWriter(tmp_path, 2, resume_after_step=int(resume)) as w:
        assert w.frames == len(kept_total)
    assert _check_consistent(tmp_path) == kept_total
    on_disk = sorted(p.name for p in (tmp_path / "snapshots.d").iterdir())
    assert on_disk == [f"frame_{k:06d}.h5" for k in range(len(kept_total))]  # orphans and temp files gone
    assert not list(tmp_path.glob("*.tmp"))


# --------------------------------------------------------------------------- 5. resume


def test_resume_drops_later_frames(tmp_path):
    frames = write_series(tmp_path, 2, ncs=[3, 4, 0, 6, 2], steps=[0, 10, 20, 30, 40])
    d = tmp_path / "snapshots.d"
    assert (d / "frame_000004.h5").exists()
    with SnapshotWriter(tmp_path, 2, resume_after_step=20) as w:
        assert w.frames == 3
        with h5py.File(tmp_path / "snapshots.h5", "r") as f:
            assert f["step"][()].tolist() == [0, 10, 20] and sorted(f["frames"]) == [
                "000000",
                "000001",
                "000002",
            ]
        assert len(xdmf_frames(tmp_path / "snapshots.xdmf")) == 3
        assert sorted(p.name for p in d.iterdir()) == [
            "frame_000000.h5",
            "frame_000001.h5",
            "frame_000002.h5",
        ]
        with pytest.raises(ValueError, match="does not follow"):
            w.write(**dict(frames[1]))  # step 10 <= 20
        new30 = random_frame(np.random.default_rng(99), 2, 50, 5, 30, 0.031, stage=3)
        w.write(**new30)
        assert w.frames == 4
    got = read_snapshots(tmp_path)
    assert [g["step"] for g in got] == [0, 10, 20, 30]
    for g, want in zip(got, [*frames[:3], new30], strict=True):
        assert_frame_equal(g, want)
    times = [float(el.find("Time").get("Value")) for el in xdmf_frames(tmp_path / "snapshots.xdmf")]
    assert times == [g["time"] for g in got]
    assert hdf_refs(xdmf_frames(tmp_path / "snapshots.xdmf")[3])[0][0].startswith(
        "snapshots.d/frame_000003.h5:"
    )

    # a step between frames keeps the frames before it; -1 keeps nothing
    with SnapshotWriter(tmp_path, 2, resume_after_step=25) as w:
        assert w.frames == 3
    with SnapshotWriter(tmp_path, 2, resume_after_step=-1) as w:
        assert w.frames == 0
    assert read_snapshots(tmp_path) == [] and not list(d.iterdir())


def test_new_series_replaces_and_errors(tmp_path):
    write_series(tmp_path, 2, ncs=[1, 2, 3])
    with SnapshotWriter(tmp_path, 2) as w:  # a new series replaces the old one
        assert w.frames == 0
    assert read_snapshots(tmp_path) == [] and not list((tmp_path / "snapshots.d").iterdir())
    with pytest.raises(ValueError, match="2D series"):
        SnapshotWriter(tmp_path, 3, resume_after_step=0)
    with pytest.raises(FileNotFoundError):
        SnapshotWriter(tmp_path / "empty", 2)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        SnapshotWriter(tmp_path / "empty", 2, resume_after_step=0)
    w = SnapshotWriter(tmp_path, 2)
    w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        w.write(**random_frame(np.random.default_rng(0), 2, 5, 1, 0, 0.0))


# --------------------------------------------------------------------------- 6. 2D and 3D shapes


@pytest.mark.parametrize("dim", [2, 3])
def test_shapes_2d_3d(tmp_path, dim):
    n, nc = 50, 6
    (w_in,) = write_series(tmp_path, dim, ncs=[nc])
    (got,) = read_snapshots(tmp_path)
    rot = (n,) if dim == 2 else (n, 3)
    tan = (nc,) if dim == 2 else (nc, 3)
    assert got["position"].shape == (n, dim) and got["velocity"].shape == (n, dim)
    assert got["angular_velocity"].shape == rot and got["tangential_force"].shape == tan
    assert got["contact_a"].shape == got["contact_b"].shape == (nc, dim) and got["h"].shape == (dim, dim)
    assert_frame_equal(got, w_in)
    with h5py.File(tmp_path / "snapshots.d" / "frame_000000.h5", "r") as f:
        p, c = f["particles"], f["contacts"]
        assert p["position"].shape == p["velocity"].shape == p["angular_velocity"].shape == (n, 3)
        assert p["id"].dtype == np.int64 and c["particle_i"].dtype == np.int64
        assert c["points"].shape == (2 * nc, 3) and c["connectivity"].shape == (nc, 2)
        assert c["tangential_force"].shape == tan
        if dim == 2:  # ParaView wants 3 components: z = 0, rotation about z
            np.testing.assert_array_equal(p["position"][:, 2], 0.0)
            np.testing.assert_array_equal(
                p["angular_velocity"][()], np.c_[np.zeros((n, 2)), w_in["angular_velocity"]]
            )
        else:
            np.testing.assert_array_equal(p["angular_velocity"][()], w_in["angular_velocity"])

    # the wrong dimension's shapes are rejected, not silently reshaped
    bad = random_frame(np.random.default_rng(5), dim, n, nc, 10, 1.0)
    bad["angular_velocity"] = np.zeros((n, 2) if dim == 2 else (n,))
    with (
        SnapshotWriter(tmp_path, dim, resume_after_step=0) as w,
        pytest.raises(ValueError, match="angular_velocity"),
    ):
        w.write(**bad)
    bad = random_frame(np.random.default_rng(5), dim, n, nc, 10, 1.0)
    bad["tangential_force"] = np.zeros((nc, 3) if dim == 2 else (nc,))
    with (
        SnapshotWriter(tmp_path, dim, resume_after_step=0) as w,
        pytest.raises(ValueError, match="tangential"),
    ):
        w.write(**bad)


def test_2d_angular_velocity_as_n_by_3_writes_the_same_files(tmp_path):
    """The solver's fixed-rank (N, 3) angular velocity (only z used in 2D) gives the very files that the
    (N,) rotation about z gives: the 2D layout does not change."""
    fr = random_frame(np.random.default_rng(2), 2, 30, 4, 0, 0.0)
    fr3 = dict(fr, angular_velocity=np.c_[np.zeros((30, 2)), fr["angular_velocity"]])
    for name, frame in (("scalar", fr), ("vector", fr3)):
        (tmp_path / name).mkdir()
        with SnapshotWriter(tmp_path / name, 2) as w:
            w.write(**frame)
    for rel in ("snapshots.xdmf", "snapshots.h5", "snapshots.d/frame_000000.h5"):
        assert (tmp_path / "scalar" / rel).read_bytes() == (tmp_path / "vector" / rel).read_bytes(), rel
    (got,) = read_snapshots(tmp_path / "vector")
    np.testing.assert_array_equal(got["angular_velocity"], fr["angular_velocity"])
    assert "normal" not in got


# the datasets of a frame file: the 2D list is the format as it was before 3D (a user-facing contract)
FRAME_DATASETS_2D = {
    "particles/position", "particles/radius", "particles/velocity", "particles/angular_velocity", "particles/id",
    "particles/connectivity", "particles/mass", "contacts/points", "contacts/connectivity", "contacts/normal_force",
    "contacts/tangential_force", "contacts/particle_i", "contacts/particle_j", "cell/points", "cell/connectivity",
    "cell/h", "cell/hdot",
}


@pytest.mark.parametrize("dim", [2, 3])
def test_frame_datasets_and_3d_normals(tmp_path, dim):
    n, nc = 40, 9
    fr = random_frame(np.random.default_rng(4), dim, n, nc, 0, 0.0)
    fr["contact_b"][0] = fr["contact_a"][0]  # a zero-length segment: its normal is 0, not NaN
    fr.update(mass=np.full(n, 2.5), hdot=0.1 * np.eye(dim))
    with SnapshotWriter(tmp_path, dim) as w:
        w.write(**fr)
    names = set()
    with h5py.File(tmp_path / "snapshots.d" / "frame_000000.h5", "r") as f:
        f.visititems(lambda name, obj: names.add(name) if isinstance(obj, h5py.Dataset) else None)
        assert dict(f.attrs)["dim"] == dim
    assert names == FRAME_DATASETS_2D | ({"contacts/normal"} if dim == 3 else set())
    (got,) = read_snapshots(tmp_path)
    assert_frame_equal(got, fr)
    np.testing.assert_array_equal(got["mass"], fr["mass"])
    np.testing.assert_array_equal(got["hdot"], fr["hdot"])
    if dim == 3:
        branch = fr["contact_b"] - fr["contact_a"]
        want = branch / np.maximum(np.linalg.norm(branch, axis=1), 1e-300)[:, None]
        np.testing.assert_allclose(got["normal"], want, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(got["normal"][0], 0.0)
        np.testing.assert_allclose(np.linalg.norm(got["normal"][1:], axis=1), 1.0, rtol=1e-14)
    else:
        assert "normal" not in got


def test_3d_frame_round_trip_through_read_frame(tmp_path):
    """Spheres: positions, velocities, rotations, world-frame tangential forces and the cell come back
    exactly through read_frame, with their 3D shapes; a frame without contacts keeps nc = 0."""
    from cdsim.io.snapshots import read_frame

    frames = write_series(tmp_path, 3, ncs=[6, 0])
    for k, want in enumerate(frames):
        got = read_frame(tmp_path / "snapshots.d" / f"frame_{k:06d}.h5", 3)
        assert_frame_equal(got, want)
        nc = len(want["normal_force"])
        assert got["position"].shape == got["velocity"].shape == got["angular_velocity"].shape == (50, 3)
        assert got["tangential_force"].shape == got["normal"].shape == (nc, 3)
        assert got["contact_a"].shape == (nc, 3) and got["h"].shape == (3, 3)
