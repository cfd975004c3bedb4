"""particles.from with packings made elsewhere: extended XYZ and LAMMPS data files (cdsim/io/packing_formats.py).

Round trips (state -> writer -> particles.from -> initial_state, 2D and 3D, tilted cells), a rotated lattice,
runs that start from imported files, the overlap finder against brute force, and every bad file: exit 2 with
the file, line and column (cdsim validate / cdsim run through typer's CliRunner)."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import STRAIN0, STRAIN0_3D, case_dict
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import case_from_dict
from cdsim.initial import initial_state, state_from_arrays
from cdsim.io.packing_formats import deep_overlaps, packing_format, write_extxyz, write_lammps_data
from cdsim.state import grain_mass_inertia

runner = CliRunner()
WRITERS = {"extxyz": ("pack.xyz", write_extxyz), "lammps-data": ("pack.data", write_lammps_data)}


def _cell(dim: int, tilted: bool) -> np.ndarray:
    if dim == 2:
        h = np.array([[12.5, 0.0], [0.0, 11.0]])
        if tilted:
            h[0, 1] = 4.375
        return h
    h = np.diag([11.0, 12.0, 10.5])
    if tilted:
        h[0, 1], h[0, 2], h[1, 2] = -3.25, 2.5, 4.125
    return h


def _packing(dim: int, tilted: bool, seed: int = 0):
    """A non-overlapping packing on a jittered lattice of the cell, with velocities and spins."""
    rng = np.random.default_rng(seed)
    h = _cell(dim, tilted)
    m = 4
    grid = np.array(list(itertools.product(range(m), repeat=dim)), float)
    s = (grid + 0.5 + rng.uniform(-0.1, 0.1, grid.shape)) / m
    n = len(s)
    radius = rng.uniform(0.4, 0.6, n)
    pos = s @ h.T + h @ rng.integers(-2, 3, dim)  # the same periodic packing, some centres out of the cell
    pos[::3] += h[:, 0]
    v = rng.standard_normal((n, dim))
    w = rng.standard_normal((n, 3)) if dim == 3 else rng.standard_normal(n)
    return pos, radius, h, v, w, 3 * np.arange(n) + 7


def _case(dim: int, path, **particles):
    d = case_dict(simulation={"dimension": dim, "dt": 1e-4, "seed": 1})
    d["particles"] = {"from": str(path), **particles}
    d["cell"] = {}
    d["stages"] = [{"until": {"steps": 1}, "control": dict(STRAIN0 if dim == 2 else STRAIN0_3D)}]
    return case_from_dict(d)


def _assert_same(st, pos, radius, h, v, w, ids, dim):
    L = float(np.abs(h).max())
    np.testing.assert_allclose(st.h, h, rtol=1e-12, atol=0)
    assert np.all(np.tril(st.h, -1) == 0)
    ds = st.s - np.linalg.solve(h, pos.T).T
    ds -= np.round(ds)  # the same position modulo the cell
    assert np.abs(ds @ h.T).max() <= 1e-12 * L
    assert np.all((st.s >= 0) & (st.s <= 1))
    np.testing.assert_allclose(st.radius, radius, rtol=1e-12, atol=0)
    np.testing.assert_allclose(st.v, v, rtol=1e-12, atol=1e-12 * np.abs(v).max())
    w3 = np.zeros((len(radius), 3))
    if dim == 2:
        w3[:, 2] = w
    else:
        w3[:] = w
    np.testing.assert_allclose(st.w, w3, rtol=1e-12, atol=1e-12 * np.abs(w).max())
    np.testing.assert_array_equal(st.ids, ids)


@pytest.mark.parametrize("fmt", ["extxyz", "lammps-data"])
@pytest.mark.parametrize("tilted", [False, True])
@pytest.mark.parametrize("dim", [2, 3])
def test_round_trip(tmp_path, dim, tilted, fmt):
    pos, radius, h, v, w, ids = _packing(dim, tilted)
    name, write = WRITERS[fmt]
    path = tmp_path / name
    rho = np.linspace(2000.0, 3000.0, len(radius))
    if fmt == "lammps-data":
        mass, _ = grain_mass_inertia(radius, rho, dim)
        write(pos, radius, h, v, w, ids, path=path, mass=mass)
        st = initial_state(_case(dim, path))
        np.testing.assert_allclose(st.mass, mass, rtol=1e-12, atol=0)
        # particles.density replaces the file's densities
        st2 = initial_state(_case(dim, path, density=1000.0))
        np.testing.assert_allclose(st2.mass, grain_mass_inertia(radius, 1000.0, dim)[0], rtol=1e-12, atol=0)
    else:
        write(pos, radius, h, v, w, ids, path=path)
        st = initial_state(_case(dim, path, density=2600.0))
        m, inertia = grain_mass_inertia(radius, 2600.0, dim)
        np.testing.assert_allclose(st.mass, m, rtol=1e-12, atol=0)
        np.testing.assert_allclose(st.inertia, inertia, rtol=1e-12, atol=0)
    _assert_same(st, pos, radius, h, v, w, ids, dim)
    assert st.step == 0 and st.pairs.n == 0 and not np.any(st.hdot) and st.cell_mass > 0
    np.testing.assert_array_equal(st.h0_run, st.h)


def test_round_trip_without_velocities_and_from_a_saved_state(tmp_path):
    """A state's own arrays (as `cdsim export` will pass them) and files without velocities (zeros)."""
    pos, radius, h, v, w, ids = _packing(2, True, seed=3)
    st0 = state_from_arrays(pos, radius, h, density=2600.0, velocities=v, angular_velocities=w)
    real = st0.s @ st0.h.T
    write_lammps_data(real, st0.radius, st0.h, st0.v, st0.w, st0.ids, path=tmp_path / "data.state", mass=st0.mass)
    st = initial_state(_case(2, tmp_path / "data.state"))  # detected by the name data.*
    _assert_same(st, real, st0.radius, st0.h, st0.v, st0.w[:, 2], st0.ids, 2)
    np.testing.assert_allclose(st.mass, st0.mass, rtol=1e-12, atol=0)
    write_extxyz(real, st0.radius, st0.h, path=tmp_path / "bare.extxyz")
    st = initial_state(_case(2, tmp_path / "bare.extxyz", density=2600.0))
    assert not np.any(st.v) and not np.any(st.w)
    np.testing.assert_array_equal(st.ids, np.arange(len(radius)))
    with pytest.raises(ValueError, match="exactly one of density= and mass="):
        write_lammps_data(real, st0.radius, st0.h, path=tmp_path / "x.data")


def test_format_key_and_detection(tmp_path):
    assert [packing_format(p) for p in ("a.xyz", "b.EXTXYZ", "c.data", "d.lmp", "data.e", "f.lammps",
                                        "run/checkpoint.h5", "g.txt")] == \
        ["extxyz", "extxyz", "lammps-data", "lammps-data", "lammps-data", "lammps-data", "cdsim", "cdsim"]
    pos, radius, h, v, w, ids = _packing(3, True)
    write_lammps_data(pos, radius, h, v, w, ids, path=tmp_path / "packing.txt", density=2500.0)
    st = initial_state(_case(3, tmp_path / "packing.txt", format="lammps-data"))
    _assert_same(st, pos, radius, h, v, w, ids, 3)
    case = tmp_path / "c.toml"
    _write_case(case, 3, "packing.txt")
    r = runner.invoke(app, ["validate", str(case)])
    assert r.exit_code == 2 and "not an HDF5 file" in r.output  # a name cdsim does not know: its own state
    r = runner.invoke(app, ["validate", str(case), "--set", "particles.format=lammps-data"])
    assert r.exit_code == 0 and r.output.strip() == "ok", r.output
    r = runner.invoke(app, ["validate", str(case), "--set", "particles.format=xyz"])
    assert r.exit_code == 2 and "particles.format" in r.output and "Traceback" not in r.output
    # a cdsim state is still read as before, bit for bit (its own masses and velocities)
    from cdsim.io.checkpoint import save_state

    st0 = state_from_arrays(pos, radius, h, density=1234.0, velocities=v, angular_velocities=w)
    save_state(st0, tmp_path / "state.h5")
    st = initial_state(_case(3, tmp_path / "state.h5"))
    for name in ("s", "v", "w", "radius", "mass", "inertia", "ids", "image", "h"):
        np.testing.assert_array_equal(getattr(st, name), getattr(st0, name), err_msg=name)
    gen = tmp_path / "gen.toml"
    gen.write_text(_toml(2, None).replace("[particles]\n", "[particles]\nformat = \"extxyz\"\ncount = 30\n"
                                          "radius = { distribution = \"mono\", value = 0.5 }\n")
                   .replace("[cell]\n", "[cell]\npacking_fraction = 0.3\n"))
    r = runner.invoke(app, ["validate", str(gen)])
    assert r.exit_code == 2 and "particles.format" in r.output and "give particles.from too" in r.output


def test_rotated_lattice_is_turned_to_upper_triangular(tmp_path):
    """An extended XYZ cell in another orientation (as ASE writes a rotated cell) is rotated rigidly."""
    pos, radius, h, v, w, ids = _packing(3, True, seed=5)
    a, b = 0.7, -0.4
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    q = rx @ rz
    path = tmp_path / "rot.xyz"
    write_extxyz(pos @ q.T, radius, q @ h, v @ q.T, w @ q.T, ids, path=path)
    text = path.read_text()
    assert "Lattice=" in text
    st = initial_state(_case(3, path, density=2600.0))
    assert np.all(np.tril(st.h, -1) == 0)
    L = float(np.abs(h).max())
    assert np.abs(st.h - h).max() <= 1e-12 * L
    ds = st.s - np.linalg.solve(h, pos.T).T
    ds -= np.round(ds)
    assert np.abs(ds @ h.T).max() <= 1e-12 * L
    np.testing.assert_allclose(st.v, v, atol=1e-12 * np.abs(v).max(), rtol=0)
    np.testing.assert_allclose(st.w, w, atol=1e-12 * np.abs(w).max(), rtol=0)
    # a left-handed cell is refused
    write_extxyz(pos, radius, h @ np.diag([1.0, 1.0, -1.0]), path=tmp_path / "left.xyz")
    case = tmp_path / "left.toml"
    _write_case(case, 3, "left.xyz", density=True)
    r = runner.invoke(app, ["validate", str(case)])
    assert r.exit_code == 2 and re.search(r"left\.xyz:2:\d+: the cell vectors span a left-handed cell", r.output)


def _toml(dim: int, src: str | None, density: bool = False, steps: int = 1) -> str:
    comps = ("xx", "yy", "xy") if dim == 2 else ("xx", "yy", "zz", "xy", "xz", "yz")
    ctl = "\n".join(f"control.{c} = {{ strain_rate = {'0.5' if c == 'xy' else '0.0'} }}" for c in comps)
    frm = f'from = "{src}"\n' if src is not None else ""
    dens = "density = 2600.0\n" if density or src is None else ""
    return (f"[simulation]\ndimension = {dim}\ndt = 1.0e-4\n\n[particles]\n{frm}{dens}\n[cell]\n\n"
            f"[output]\nsnapshot_every = 5\nlog_every = 2\n\n"
            f"[[stages]]\nname = \"shear\"\nuntil = {{ steps = {steps} }}\n{ctl}\n")


def _write_case(path: Path, dim: int, src: str, density: bool = False, steps: int = 1) -> Path:
    path.write_text(_toml(dim, src, density, steps))
    return path


@pytest.mark.parametrize("dim,fmt", [(2, "extxyz"), (3, "lammps-data")])
def test_a_run_starts_from_an_imported_file(tmp_path, dim, fmt):
    pos, radius, h, v, w, ids = _packing(dim, True, seed=11)
    radius = radius * 1e-3
    h = h * 1e-3
    pos = pos * 1e-3
    v = v * 0.01
    w = w * 0.01
    name, write = WRITERS[fmt]
    (tmp_path / "in").mkdir()
    kw = {"density": 2600.0} if fmt == "lammps-data" else {}
    write(pos, radius, h, v, w, ids, path=tmp_path / "in" / name, **kw)
    case = _write_case(tmp_path / "in" / "case.toml", dim, name, density=fmt == "extxyz", steps=12)
    out = tmp_path / "run"
    # relative to the case file's folder, as a checkpoint path is
    r = runner.invoke(app, ["run", str(case), "-o", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["n_particles"] == len(radius) and summary["steps"] == 12
    with h5py.File(out / "snapshots.d" / "frame_000000.h5", "r") as f:
        p = f["particles"]
        np.testing.assert_array_equal(p["id"][()], ids)
        got = p["position"][()][:, :dim]
        ds = np.linalg.solve(h, (got - pos).T).T
        ds -= np.round(ds)
        assert np.abs(ds @ h.T).max() <= 1e-12 * float(np.abs(h).max())
        np.testing.assert_allclose(p["radius"][()], radius, rtol=1e-12, atol=0)
        np.testing.assert_allclose(f["cell/h"][()], h, rtol=1e-12, atol=0)
        vel = p["velocity"][()][:, :dim]
        np.testing.assert_allclose(vel, v, atol=1e-12 * np.abs(v).max(), rtol=0)
    resolved = (out / "case.toml").read_text()
    assert str((tmp_path / "in" / name).resolve()) in resolved


def _brute_overlaps(s, radius, h, depth):
    n, d = s.shape
    count, best = 0, None
    for i in range(n):
        for j in range(i + 1, n):
            for sh in itertools.product((-1, 0, 1), repeat=d):
                l = h @ (s[j] + np.array(sh) - s[i])
                ov = radius[i] + radius[j] - np.linalg.norm(l)
                if ov > depth:
                    count += 1
                    if best is None or ov > best[2]:
                        best = (i, j, ov)
    return count, best


@pytest.mark.parametrize("dim", [2, 3])
def test_overlap_finder_against_brute_force(dim):
    rng = np.random.default_rng(dim)
    for trial, tilted in itertools.product(range(3), (False, True)):
        h = _cell(dim, tilted) * (1.0 + 0.5 * trial)
        n = 60 if dim == 2 else 90
        s = rng.random((n, dim))
        radius = rng.uniform(0.4, 1.0, n)
        for depth in (0.0, 0.3):
            got = deep_overlaps(s, radius, h, depth, chunk=17)
            want = _brute_overlaps(s, radius, h, depth)
            assert got[0] == want[0] > 0, (trial, tilted, depth)
            assert got[1][:2] == want[1][:2] and abs(got[1][2] - want[1][2]) < 1e-12


# --------------------------------------------------------------------------- bad files
XYZ_HEAD = 'Lattice="10.0 0.0 0.0 0.0 10.0 0.0 0.0 0.0 1.0" Properties=species:S:1:pos:R:3:radius:R:1 pbc="T T F"'
XYZ_ROWS = ["X 1.0 1.0 0.0 0.5", "X 3.0 1.0 0.0 0.5", "X 5.0 5.0 0.0 0.5", "X 8.0 2.0 0.0 0.5"]


def _xyz(rows=XYZ_ROWS, head=XYZ_HEAD, n=None) -> str:
    return "\n".join([str(len(rows) if n is None else n), head, *rows]) + "\n"


LMP_HEAD = ["LAMMPS data file", "", "4 atoms", "1 atom types", "", "0.0 10.0 xlo xhi", "0.0 10.0 ylo yhi",
            "-1.0 1.0 zlo zhi", "", "Atoms # sphere", ""]
LMP_ROWS = ["1 1 1.0 2600.0 1.0 1.0 0.0", "2 1 1.0 2600.0 3.0 1.0 0.0", "3 1 1.0 2600.0 5.0 5.0 0.0",
            "4 1 1.0 2600.0 8.0 2.0 0.0"]


def _lmp(head=LMP_HEAD, rows=LMP_ROWS, tail=()) -> str:
    return "\n".join([*head, *rows, *tail]) + "\n"


def _col(line: str, token: str) -> int:
    return line.index(token) + 1


def _bad_cases():
    r = list(XYZ_ROWS)
    yield "xyz fields", "p.xyz", _xyz([r[0], "X 3.0 1.0 0.0", *r[2:]]), 4, 14, "expected 5 fields"
    yield "xyz number", "p.xyz", _xyz([r[0], r[1], "X 5.0 5.0 0.0 abc", r[3]]), 5, 15, \
        "expected a number (radius), got 'abc'"
    yield "xyz nan", "p.xyz", _xyz([r[0], r[1], "X 5.0 nan 0.0 0.5", r[3]]), 5, 7, "pos component 2 is nan"
    yield "xyz fewer", "p.xyz", _xyz(n=5), 7, 1, "line 1 announces 5 particles but the file ends after 4"
    yield "xyz more", "p.xyz", _xyz(n=3), 6, 1, "line 1 announces 3 particles but more lines follow"
    yield "xyz frames", "p.xyz", _xyz() + _xyz(), 7, 1, "a second frame starts here"
    yield "xyz count", "p.xyz", "four\n" + _xyz()[2:], 1, 1, "expected an integer (the number of particles)"
    yield "xyz lattice", "p.xyz", _xyz(head="Properties=species:S:1:pos:R:3:radius:R:1"), 2, 1, \
        'no Lattice="ax ay az bx by bz cx cy cz" key'
    yield "xyz lattice 8", "p.xyz", _xyz(head=XYZ_HEAD.replace(" 1.0\"", "\"")), 2, 10, \
        "Lattice needs 9 numbers, found 8"
    yield "xyz no radius", "p.xyz", _xyz(rows=[x[:-4] for x in r], head=XYZ_HEAD.replace(":radius:R:1", "")), 2, \
        XYZ_HEAD.index("Properties=") + 12, "Properties has no radius:R:1 column"
    yield "xyz radius", "p.xyz", _xyz([r[0], "X 3.0 1.0 0.0 -0.5", *r[2:]]), 4, 15, "radius must be > 0"
    yield "xyz dimension", "p.xyz", _xyz(head=XYZ_HEAD + " dimension=3"), 2, len(XYZ_HEAD) + 12, \
        "the file holds a 3D packing (dimension=3) but simulation.dimension = 2"
    yield "xyz pbc", "p.xyz", _xyz(head=XYZ_HEAD.replace('pbc="T T F"', 'pbc="T F F"')), 2, \
        XYZ_HEAD.index("pbc=") + 6, "not periodic along y"
    ids_head = XYZ_HEAD.replace(":radius:R:1", ":radius:R:1:id:I:1")
    yield "xyz ids", "p.xyz", _xyz([x + f" {k % 3}" for k, x in enumerate(r)], head=ids_head), 6, 19, \
        "id 0 is used twice (also on line 3)"
    yield "xyz overlap", "p.xyz", _xyz([r[0], "X 1.2 1.3 0.0 0.5", *r[2:]]), 4, 1, \
        "the grains of lines 3 and 4 (ids 0, 1) overlap by 0.6394, deeper than a run accepts (0.5 x the smallest " \
        "radius = 0.25"
    yield "xyz overlap periodic", "p.xyz", _xyz(["X 0.3 1.0 0.0 0.5", r[1], r[2], "X 9.9 1.0 0.0 0.5"]), 6, 1, \
        "the grains of lines 3 and 6 (ids 0, 3) overlap by 0.6"
    lr = list(LMP_ROWS)
    yield "lmp fields", "p.data", _lmp(rows=[lr[0], "2 1 1.0 2600.0 3.0 1.0", *lr[2:]]), 13, 23, \
        "expected 7 fields (atom-ID atom-type diameter density x y z) or 10"
    yield "lmp number", "p.data", _lmp(rows=[*lr[:3], "4 1 1.0 2600.0 8.0 two 0.0"]), 15, 20, \
        "expected a number (y), got 'two'"
    yield "lmp count", "p.data", _lmp(rows=lr[:3]), 15, 1, \
        "the header announces 4 atoms (line 3) but the Atoms section (line 10) has 3 line(s)"
    yield "lmp style", "p.data", _lmp(head=[*LMP_HEAD[:9], "Atoms # atomic", ""]), 10, 7, \
        "the Atoms section is of atom_style 'atomic'"
    yield "lmp box", "p.data", _lmp(head=[*LMP_HEAD[:5], *LMP_HEAD[6:]]), 9, 1, "no 'xlo xhi' line in the header"
    yield "lmp header", "p.data", _lmp(head=[*LMP_HEAD[:4], "2 widgets", *LMP_HEAD[4:]]), 5, 1, \
        "unknown header line '2 widgets': expected a LAMMPS header line"
    yield "lmp lo hi", "p.data", _lmp(head=[*LMP_HEAD[:6], "5.0 2.0 ylo yhi", *LMP_HEAD[7:]]), 7, 5, \
        "yhi = 2.0 must be greater than ylo = 5.0"
    yield "lmp diameter", "p.data", _lmp(rows=[lr[0], "2 1 0.0 2600.0 3.0 1.0 0.0", *lr[2:]]), 13, 5, \
        "diameter must be > 0"
    yield "lmp ids", "p.data", _lmp(rows=[*lr[:3], "2 1 1.0 2600.0 8.0 2.0 0.0"]), 15, 1, \
        "atom-ID 2 is used twice (also on line 13): atom-IDs must be unique"
    vel = ["", "Velocities", "", "1 0 0 0 0 0 0", "2 0 0 0 0 0 0", "3 0 0 0 0 0 0", "9 0 0 0 0 0 0"]
    yield "lmp velocity id", "p.data", _lmp(tail=vel), 22, 1, "atom-ID 9 is not in the Atoms section"
    yield "lmp velocity fields", "p.data", _lmp(tail=[*vel[:6], "4 0 0 0 0 0"]), 22, 12, \
        "expected 7 fields (atom-ID vx vy vz wx wy wz), found 6"
    yield "lmp overlap", "p.data", _lmp(rows=[*lr[:3], "4 1 1.0 2600.0 5.5 5.0 0.0"]), 15, 1, \
        "the grains of lines 14 and 15 (atom-IDs 3, 4) overlap by 0.5, deeper"


BAD = list(_bad_cases())


@pytest.mark.parametrize("label,name,text,line,col,message", BAD, ids=[b[0] for b in BAD])
def test_bad_file_exits_2_with_line_and_column(tmp_path, label, name, text, line, col, message):
    (tmp_path / name).write_text(text)
    case = _write_case(tmp_path / "case.toml", 2, name, density=True)
    r = runner.invoke(app, ["validate", str(case)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.output
    prefix = f"error: particles.from: {tmp_path / name}:{line}:{col}: "
    assert lines[0].startswith(prefix), (lines[0], prefix)
    assert message in lines[0], lines[0]


def test_foreign_extxyz_columns_origin_and_2d_spin(tmp_path):
    """Properties cdsim does not use are skipped, Origin is subtracted, omega:R:1 is the 2D spin; z ignored."""
    head = ('Lattice="10.0 0.0 0.0 3.0 9.0 0.0 0.0 0.0 5.0" Origin="-1.0 2.0 0.5" '
            'Properties=species:S:1:pos:R:3:Color:R:3:radius:R:1:omega:R:1:Transparency:R:1 pbc="T T T" Time=3.5')
    rows = ["Si 0.0 3.0 0.3 1 0 0 0.5 2.0 0.1", "Si 4.0 7.0 0.0 0 1 0 0.25 -1.5 0.2"]
    (tmp_path / "ovito.xyz").write_text(_xyz(rows, head))
    st = initial_state(_case(2, tmp_path / "ovito.xyz", density=1.0))
    h = np.array([[10.0, 3.0], [0.0, 9.0]])
    np.testing.assert_array_equal(st.h, h)
    np.testing.assert_allclose(st.s @ h.T, [[1.0, 1.0], [5.0, 5.0]], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(st.radius, [0.5, 0.25])
    np.testing.assert_array_equal(st.w, [[0, 0, 2.0], [0, 0, -1.5]])
    np.testing.assert_array_equal(st.ids, [0, 1])
    np.testing.assert_allclose(st.mass, np.pi * np.array([0.25, 0.0625]), rtol=1e-15)


def test_bad_file_in_cdsim_run_writes_nothing(tmp_path):
    (tmp_path / "p.data").write_text(_lmp(rows=LMP_ROWS[:3]))
    case = _write_case(tmp_path / "case.toml", 2, "p.data")
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", str(case), "-o", str(out), "--quiet"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert f"particles.from: {tmp_path / 'p.data'}:15:1: the header announces 4 atoms" in r.output
    assert not (out / "log.csv").exists() and not (out / "case.toml").exists()
    case = _write_case(tmp_path / "case.toml", 2, "missing.xyz", density=True)
    r = runner.invoke(app, ["run", str(case), "-o", str(out), "--quiet"])
    assert r.exit_code == 2 and "error: particles.from: missing.xyz: no such file" in r.output, r.output


def test_density_is_required_without_one_in_the_file(tmp_path):
    (tmp_path / "p.xyz").write_text(_xyz())
    case = _write_case(tmp_path / "case.toml", 2, "p.xyz")
    r = runner.invoke(app, ["validate", str(case)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert f"error: particles.density: required with particles.from = '{tmp_path / 'p.xyz'}': an extended XYZ " \
        "file holds no density" in r.output
    r = runner.invoke(app, ["validate", str(case), "--set", "particles.density=2600.0"])
    assert r.exit_code == 0 and r.output.strip() == "ok", r.output
    # a shallow overlap (0.2 < 0.5 x the smallest radius) is the solver's to pull back, not an error
    (tmp_path / "p.xyz").write_text(_xyz([XYZ_ROWS[0], "X 1.8 1.0 0.0 0.5", *XYZ_ROWS[2:]]))
    r = runner.invoke(app, ["validate", str(case), "--set", "particles.density=2600.0"])
    assert r.exit_code == 0, r.output
    # the cell-width rule holds for imported packings too
    (tmp_path / "p.xyz").write_text(_xyz(head=XYZ_HEAD.replace("10.0 0.0 0.0 0.0 10.0", "10.0 0.0 0.0 0.0 2.0"),
                                         rows=["X 1.0 1.0 0.0 0.5", "X 5.0 1.0 0.0 0.5"]))
    r = runner.invoke(app, ["validate", str(case), "--set", "particles.density=2600.0"])
    assert r.exit_code == 2 and "particles.from: the cell is 2 wide but must be at least 2.25" in r.output, r.output
