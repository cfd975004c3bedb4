"""3D post-processing (cdsim plot / info / analyze, scripts/pv_render.py) on synthetic sphere packings with
known answers, written through the project's own writers (SnapshotWriter, CsvLog): no solver run.

- a simple cubic lattice of touching spheres (through the periodic boundary too) plus a small sphere alone
  in a hole: Z = 6 without rattlers, fabric exactly I/3 (a = 0), p = f / (4 R^2), q = 0;
- a chain along z: fabric n = e_z (a = 5/2, uniaxial), stress sigma_zz only: q = sqrt(3 J2) = sigma_zz = 3 p;
- normals drawn from the axisymmetric P(n) = (1 + a (3 (n.e)^2 - 1)) / (4 pi): (5/2)(F1 - F3) recovers a.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from cdsim.io.csvlog import CsvLog
from cdsim.io.snapshots import SnapshotWriter
from cdsim.post.analyze import (
    RATTLER_MIN_CONTACTS,
    analyze_frame,
    analyze_run,
    fabric_tensor,
    orientation_histogram_3d,
    velocity_map,
)
from cdsim.post.runfolder import RunFolder, format_info, run_info
from cdsim.run import log_columns

REPO = Path(__file__).resolve().parents[1]

CASE_TOML_3D = """\
[simulation]
dimension = 3
seed = 1
dt = 0.001

[particles]
count = {n}
density = 1000.0

[contact]
friction = {friction}

[solver]
max_iterations = 100

[[stages]]
name = "compress"
[stages.until]
strain_zz = -0.1

[[stages]]
name = "shear"
[stages.until]
strain_xy = 0.5
"""


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))]
    return rows[0], np.array(rows[1:], dtype=float)


def frame_kwargs(*, step, pos, radius, h, pairs=(), shifts=None, force=None, tangential=None, vel=None, stage=0):
    """Keyword arguments of SnapshotWriter.write for a 3D frame; ``shifts[c]`` the image of j for contact c."""
    pos = np.asarray(pos, float)
    h = np.asarray(h, float)
    n = len(pos)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    nc = len(pairs)
    sh = np.zeros((nc, 3)) if shifts is None else np.asarray(shifts, float).reshape(nc, 3)
    a = pos[pairs[:, 0]]
    b = pos[pairs[:, 1]] + sh @ h.T
    ids = np.arange(100, 100 + n, dtype=np.int64)   # ids are not row numbers on purpose
    return dict(step=step, time=step * 0.001, stage=stage, positions=pos, radius=np.asarray(radius, float),
                velocity=np.zeros((n, 3)) if vel is None else vel, angular_velocity=np.zeros((n, 3)), ids=ids,
                contact_a=a, contact_b=b, normal_force=np.ones(nc) if force is None else np.asarray(force, float),
                tangential_force=np.zeros((nc, 3)) if tangential is None else tangential,
                particle_i=ids[pairs[:, 0]], particle_j=ids[pairs[:, 1]], h=h,
                mass=1000.0 * 4.0 / 3.0 * np.pi * np.asarray(radius, float) ** 3, hdot=np.zeros((3, 3)))



def as_read_frame(kw: dict) -> dict:
    """frame_kwargs as read_frame gives it: the file's names position / id for the writer's positions / ids."""
    return {{"positions": "position", "ids": "id"}.get(k, k): v for k, v in kw.items()}

def simple_cubic(m: int = 4, R: float = 1.0):
    """m^3 spheres of radius R on a simple cubic lattice of spacing 2R (each touches its 6 neighbours, through
    the boundary too) plus one sphere of radius 0.3 R in the hole at (2R, 2R, 2R), touching nothing."""
    L = 2 * R * m
    idx = lambda a, b, c: ((a % m) * m + (b % m)) * m + (c % m)  # noqa: E731
    pos = [((a + 0.5) * 2 * R, (b + 0.5) * 2 * R, (c + 0.5) * 2 * R)
           for a in range(m) for b in range(m) for c in range(m)]
    pairs, shifts = [], []
    for a in range(m):
        for b in range(m):
            for c in range(m):
                for e in np.eye(3, dtype=int):
                    a2, b2, c2 = a + e[0], b + e[1], c + e[2]
                    pairs.append((idx(a, b, c), idx(a2, b2, c2)))
                    shifts.append((a2 // m, b2 // m, c2 // m))
    pos.append((2 * R, 2 * R, 2 * R))
    radius = np.array([R] * m**3 + [0.3 * R])
    return np.array(pos), radius, np.diag([L, L, L]), pairs, shifts


def z_chain(k: int = 6, R: float = 1.0):
    """k spheres stacked along z, each touching the next (the last one the first's image above)."""
    L = 10 * R
    pos = np.array([(0.5 * L, 0.5 * L, (2 * c + 1) * R) for c in range(k)])
    pairs = [(c, (c + 1) % k) for c in range(k)]
    shifts = [(0, 0, 1 if c == k - 1 else 0) for c in range(k)]
    return pos, np.full(k, R), np.diag([L, L, 2 * R * k]), pairs, shifts


def make_run3d(path: Path, frames: list[dict], n: int, log_rows: int = 10, friction: float = 0.5) -> Path:
    """A 3D run folder: case.toml, log.csv (2 stages, the 3D columns), snapshots, summary.json."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "case.toml").write_text(CASE_TOML_3D.format(n=n, friction=friction))
    cols = log_columns(3)
    log = CsvLog(path / "log.csv", cols)
    for r in range(log_rows):
        stage = 0 if r < log_rows // 2 else 1
        row = {c: 0.0 for c in cols}
        row.update(step=(r + 1) * 10, time=(r + 1) * 0.01, stage=["compress", "shear"][stage], stage_index=stage,
                   p=1.0 + r, q=0.5, q_over_p=0.5 / (1.0 + r), coordination=6.0, iterations=20 + r,
                   packing_fraction=0.6, converged=True, event="stage_end:strain" if r == log_rows // 2 - 1 else "")
        row.update(stress_xx=1.0 + r, stress_yy=1.0 + r, stress_zz=1.0 + r, stress_xz=0.01 * r)
        row["strain_zz"] = -0.01 * min(r + 1, log_rows // 2)
        row["strain_xy"] = 0.1 * max(0, r + 1 - log_rows // 2)
        log.write(row)
    log.close()
    with SnapshotWriter(path, 3) as w:
        for k, fr in enumerate(frames):
            w.write(**frame_kwargs(step=(k + 1) * 10, **fr))
    (path / "summary.json").write_text(json.dumps({
        "status": "completed", "exit_code": 0, "message": "", "events": [], "dimension": 3, "n_particles": n,
        "steps": log_rows * 10, "time": log_rows * 0.01,
        "stages": [{"index": 0, "name": "compress", "steps": 50, "time": 0.05, "end_reason": "strain",
                    "strain": {"zz": -0.05}},
                   {"index": 1, "name": "shear", "steps": 50, "time": 0.05, "end_reason": "strain",
                    "strain": {"xy": 0.5}}],
        "final": {"p": 10.0, "q": 0.5, "q_over_p": 0.05, "packing_fraction": 0.6, "coordination": 6.0,
                  "stress": {c: 1.0 for c in ("xx", "yy", "zz", "xy", "xz", "yz")}},
        "timings": {"jit_s": 0.1, "simulation_s": 1.0, "total_s": 1.2, "steps_per_s": 100.0}}))
    return path


def random_spheres(rng, n: int, h: np.ndarray, rmin=0.4, rmax=0.6, gap=0.15):
    """Non-overlapping spheres by random sequential addition in the periodic cell h, and as contacts every
    pair closer than ``gap`` (surface to surface; nearest image): positions, radii, pairs, shifts."""
    hinv = np.linalg.inv(h)
    s_all, r_all = [], []
    while len(s_all) < n:
        s, r = rng.random(3), rng.uniform(rmin, rmax)
        if s_all:
            ds = np.array(s_all) - s
            ds -= np.round(ds)
            if np.any(np.linalg.norm(ds @ h.T, axis=1) < np.array(r_all) + r):
                continue
        s_all.append(s)
        r_all.append(r)
    s, r = np.array(s_all), np.array(r_all)
    pairs, shifts = [], []
    for i in range(n):
        ds = s[i + 1:] - s[i]
        im = -np.round(ds)
        dist = np.linalg.norm((ds + im) @ h.T, axis=1)
        for j in np.nonzero(dist < r[i] + r[i + 1:] + gap)[0]:
            pairs.append((i, i + 1 + j))
            shifts.append(im[j])
    assert np.allclose(hinv @ h, np.eye(3))
    return s @ h.T, r, pairs, shifts


# ----------------------------------------------------------------------------- analytic 3D cases
def test_simple_cubic_lattice_z6_isotropic_fabric_and_stress(tmp_path):
    m, R, f = 4, 1.0, 5.0
    pos, radius, h, pairs, shifts = simple_cubic(m, R)
    run = make_run3d(tmp_path / "sc", [dict(pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts,
                                            force=np.full(len(pairs), f))], n=len(pos), friction=0.0)
    res = analyze_run(run, figures=False)
    fab = res["fabric"]
    np.testing.assert_allclose(fab["tensor"], np.eye(3) / 3, atol=1e-14)
    assert abs(fab["anisotropy"]) < 1e-13
    np.testing.assert_allclose(fab["deviator"], 0.0, atol=1e-13)
    co = res["coordination"]
    assert co["min_contacts"] == RATTLER_MIN_CONTACTS["frictionless"][3] == 4    # a frictionless case: d + 1
    assert co["n_contacts"] == 3 * m**3 and co["n_rattlers"] == 1
    assert co["z"] == pytest.approx(6 * m**3 / (m**3 + 1))
    assert co["z_no_rattlers"] == pytest.approx(6.0)
    # every branch vector is 2R long, through the boundary too (the images were found), so that
    # sigma_aa = (m^3 contacts along a) f 2R / (2 R m)^3 = f / (4 R^2); no deviator
    st = res["stress"]
    np.testing.assert_allclose(st["total"], f / (4 * R**2) * np.eye(3), atol=1e-12)
    assert st["p"] == pytest.approx(f / (4 * R**2)) and st["q"] == pytest.approx(0.0, abs=1e-12)
    assert "sqrt(3 J2)" in st["q_definition"]
    phi = (m**3 + 0.3**3) * 4 / 3 * math.pi * R**3 / (2 * R * m) ** 3
    assert st["packing_fraction"] == pytest.approx(phi, rel=1e-12)
    # the tables: rattler = the small sphere (id 100 + m^3); the particles table has z and vz
    header, a = read_csv(run / "analysis" / "snapshot_000000_particles.csv")
    assert header == ["id", "x", "y", "z", "radius", "vx", "vy", "vz", "contacts", "rattler"]
    assert a[a[:, header.index("rattler")] == 1, 0].tolist() == [100 + m**3]
    assert set(a[:, header.index("contacts")].astype(int).tolist()) == {0, 6}
    # 3D orientation table: a third of the contacts along each axis (u = 1), two thirds across it (u = 0)
    header, o = read_csv(run / "analysis" / "snapshot_000000_orientation.csv")
    for ax in "xyz":
        cnt = o[:, header.index(f"count_{ax}")]
        assert cnt[-1] == m**3 and cnt[0] == 2 * m**3 and cnt.sum() == 3 * m**3
        np.testing.assert_allclose(o[:, header.index(f"fabric_model_{ax}")], 1.0, atol=1e-12)  # isotropic model
        assert np.sum(o[:, header.index(f"density_{ax}")] * (o[:, 1] - o[:, 0])) == pytest.approx(1.0)


def test_chain_along_z_uniaxial_fabric_and_q_is_sqrt_3_j2(tmp_path):
    k, R, f = 6, 1.0, 2.0
    pos, radius, h, pairs, shifts = z_chain(k, R)
    frame = as_read_frame(frame_kwargs(step=0, pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts,
                                       force=np.full(k, f)))
    frame.update(index=0, dim=3)
    res = analyze_frame(frame)
    fab = res["fabric"]
    np.testing.assert_allclose(fab["tensor"], np.diag([0.0, 0.0, 1.0]), atol=1e-14)
    assert fab["anisotropy"] == pytest.approx(2.5)            # (5/2)(F1 - F3), the largest value
    np.testing.assert_allclose(fab["direction"], [0.0, 0.0, 1.0], atol=1e-14)
    np.testing.assert_allclose(fab["deviator"], 7.5 * (np.diag([0, 0, 1.0]) - np.eye(3) / 3), atol=1e-13)
    szz = k * f * 2 * R / np.linalg.det(h)
    st = res["stress"]
    np.testing.assert_allclose(st["total"], np.diag([0, 0, szz]), atol=1e-14)
    assert st["p"] == pytest.approx(szz / 3)
    assert st["q"] == pytest.approx(szz)                       # sqrt(3/2 s:s) = sigma_1 - sigma_3 here
    assert st["q_over_p"] == pytest.approx(3.0)
    # 2 contacts each: none is a rattler by the frictional rule (< 2; the default when the friction is not
    # known), all are by the frictionless 3D rule (< d + 1 = 4), and removing them leaves nothing
    assert res["coordination"]["min_contacts"] == 2
    assert res["coordination"]["n_rattlers"] == 0 and res["coordination"]["z_no_rattlers"] == pytest.approx(2.0)
    co4 = analyze_frame(frame, friction=0.0)["coordination"]
    assert co4["min_contacts"] == 4 and co4["n_rattlers"] == k and math.isnan(co4["z_no_rattlers"])
    assert analyze_frame(frame, friction=0.3, min_contacts=4)["coordination"]["n_rattlers"] == k
    # a world-frame tangential force enters the stress as f = f_n n + f_t
    frame["tangential_force"] = np.tile([0.5, 0.0, 0.0], (k, 1))
    st = analyze_frame(frame)["stress"]
    assert st["contact"][0][2] == pytest.approx(k * 0.5 * 2 * R / np.linalg.det(h))
    assert analyze_frame(frame)["forces"]["tangential_over_normal_max"] == pytest.approx(0.25)


def test_axisymmetric_orientations_recover_the_fabric_anisotropy():
    """Normals sampled from P(n) = (1 + a (3 (n.e)^2 - 1)) / (4 pi): (5/2)(F1 - F3) estimates a, F1's
    eigenvector is e, and the density of |n . e| follows the fabric model 1 + a_ee (3 u^2 - 1) / 2."""
    rng = np.random.default_rng(11)
    a, e = 0.4, np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)
    v = rng.normal(size=(400_000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    u = v @ e
    keep = rng.random(len(v)) < (1 + a * (3 * u**2 - 1)) / (1 + 2 * a)
    n = v[keep]
    fab = fabric_tensor(n)
    assert fab["anisotropy"] == pytest.approx(a, abs=0.01)
    assert abs(abs(np.dot(fab["direction"], e)) - 1) < 1e-3
    assert fab["eigenvalues"][1] == pytest.approx(fab["eigenvalues"][2], abs=3e-3)   # axisymmetric
    np.testing.assert_allclose(fab["deviator"], a * (3 * np.outer(e, e) - np.eye(3)), atol=0.02)
    oh = orientation_histogram_3d(n, fabric=fab, nbins=10)
    pr = oh["axes"]["principal"]
    assert pr["a_ee"] == pytest.approx(2 * a, abs=0.02)
    np.testing.assert_allclose(pr["density"], 1 + a * (3 * oh["center"] ** 2 - 1), atol=0.03)
    np.testing.assert_allclose(pr["model"], pr["density"], atol=0.03)


def test_velocity_slice_of_a_tilted_3d_cell(tmp_path):
    rng = np.random.default_rng(5)
    h = np.array([[8.0, 2.0, 1.0], [0.0, 7.0, -1.5], [0.0, 0.0, 6.0]])
    n = 60
    pos, radius, pairs, shifts = random_spheres(rng, n, h)
    pos[:5] += np.array([1, -1, 2])[None, :] @ h.T * 1.0        # a few centres outside the cell: wrapped
    vel = rng.normal(size=(n, 3))
    frame = as_read_frame(frame_kwargs(step=0, pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts, vel=vel))
    vm = velocity_map(frame)
    z0 = 3.0
    s = np.linalg.solve(h, pos.T).T
    zw = (s - np.floor(s))[:, 2] * h[2, 2]
    cut = np.nonzero(np.abs(zw - z0) < radius)[0]
    assert 0 < len(cut) < n and len(vm["id"]) == 9 * len(cut)
    central = (vm["image_1"] == 0) & (vm["image_2"] == 0)
    assert sorted(vm["id"][central].tolist()) == sorted((100 + cut).tolist())
    rows = vm["id"] - 100
    np.testing.assert_allclose(vm["section_radius"] ** 2 + (vm["z"] - z0) ** 2, radius[rows] ** 2, atol=1e-12)
    np.testing.assert_allclose(np.stack([vm["vx"], vm["vy"], vm["vz"]], axis=1), vel[rows])
    # central centres inside the cell; images displaced by m a_1 + k a_2, in the plane
    sc = np.linalg.solve(h, np.stack([vm["x"], vm["y"], vm["z"]])[:, central]).T
    assert np.all((sc >= -1e-12) & (sc < 1 + 1e-12))
    for m in (-1, 0, 1):
        for k in (-1, 0, 1):
            sel = (vm["image_1"] == m) & (vm["image_2"] == k)
            d = np.stack([vm["x"][sel] - vm["x"][central], vm["y"][sel] - vm["y"][central],
                          vm["z"][sel] - vm["z"][central]], axis=1)
            np.testing.assert_allclose(d, np.tile(m * h[:, 0] + k * h[:, 1], (len(cut), 1)), atol=1e-9)


# ----------------------------------------------------------------------------- commands on a 3D run folder
@pytest.fixture(scope="module")
def run3d(tmp_path_factory):
    rng = np.random.default_rng(2)
    h = np.array([[9.0, 1.5, 0.0], [0.0, 9.0, 0.5], [0.0, 0.0, 9.0]])
    pos, radius, pairs, shifts = random_spheres(rng, 250, h)
    nc = len(pairs)
    force = rng.exponential(1.0, nc)
    frames = [dict(pos=pos, radius=radius, h=h, vel=0.01 * rng.normal(size=(250, 3))),   # no contacts
              dict(pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts, force=force,
                   tangential=0.1 * rng.normal(size=(nc, 3)), vel=0.01 * rng.normal(size=(250, 3)))]
    return make_run3d(tmp_path_factory.mktemp("post3d") / "run3d", frames, n=250)


def test_cli_plot_info_analyze_on_a_3d_run(run3d):
    from typer.testing import CliRunner

    from cdsim.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["plot", str(run3d)])
    assert r.exit_code == 0, r.output
    man = json.loads((run3d / "plots" / "plots.json").read_text())
    assert man["dimension"] == 3
    assert [ln["label"] for ln in man["figures"]["stress"]["panels"][0]["lines"]] == \
        ["stress_xx", "stress_yy", "stress_zz", "stress_xy", "stress_xz", "stress_yz"]
    assert "sqrt(3 J2)" in man["figures"]["p_q"]["title"] and "tr(sigma)/3" in man["figures"]["p_q"]["title"]
    assert (run3d / "plots" / "overview.png").stat().st_size > 10_000
    r = runner.invoke(app, ["info", str(run3d)])
    assert r.exit_code == 0 and "3D, 250 grains" in r.output and "zz" in r.output, r.output
    out = run3d / "ana"
    r = runner.invoke(app, ["analyze", str(run3d), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "(5/2)(F1 - F3)" in r.output and "sqrt(3 J2)" in r.output
    res = json.loads((out / "snapshot_000001_analysis.json").read_text())
    assert res["dimension"] == 3 and res["coordination"]["min_contacts"] == 2    # frictional case
    assert np.trace(res["fabric"]["tensor"]) == pytest.approx(1.0)
    assert 0 <= res["fabric"]["anisotropy"] <= 2.5 and len(res["fabric"]["direction"]) == 3
    assert res["velocity_slice"]["grains_cut"] > 10
    for what in ("forces", "orientation", "velocity_map"):
        assert (out / f"snapshot_000001_{what}.png").stat().st_size > 10_000
    r = runner.invoke(app, ["analyze", str(run3d), "--out", str(out), "--min-contacts", "4", "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["coordination"]["min_contacts"] == 4
    # the frame without contacts analyses too
    r = runner.invoke(app, ["analyze", str(run3d), "--snapshot", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output


def test_info_on_a_3d_checkpoint_rebuilds_the_stress(tmp_path):
    """checkpoint.h5 (format 2: pairs P = [P_n, P_t1, P_t2], tangent t1): cdsim info's p, q and stress equal
    those of the same contacts given to analyze as a snapshot (world-frame tangential forces)."""
    rng = np.random.default_rng(8)
    h = np.array([[7.0, 1.0, -0.5], [0.0, 6.5, 0.7], [0.0, 0.0, 7.5]])
    pos, radius, pairs, shifts = random_spheres(rng, 80, h, gap=0.3)
    pairs, shifts = np.array(pairs), np.array(shifts)
    nc, dt = len(pairs), 2e-3
    P = np.c_[rng.exponential(1.0, nc), 0.3 * rng.normal(size=(nc, 2))] * dt
    P[0, 0] = 0.0                                   # not force-bearing: left out by both
    s = np.linalg.solve(h, pos.T).T
    l = (s[pairs[:, 1]] + shifts - s[pairs[:, 0]]) @ h.T
    nrm = l / np.linalg.norm(l, axis=1)[:, None]
    t1 = np.cross(nrm, rng.normal(size=(nc, 3)))
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    path = tmp_path / "checkpoint.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update(format="cdsim-state", format_version=2, dim=3, step=7, time=0.014, stage=0, dt_prev=dt)
        f["particles/s"], f["particles/radius"], f["particles/ids"] = s, radius, np.arange(80)
        f["cell/h"] = h
        g = f.create_group("pairs")
        g.attrs["n"] = nc
        g["pi"], g["pj"], g["shift"], g["P"], g["tangent"] = pairs[:, 0], pairs[:, 1], shifts, P, t1
        f["case_toml"] = CASE_TOML_3D.format(n=80, friction=0.5)
    info = run_info(path)
    fin = info["final"]
    assert info["dimension"] == 3 and info["checkpoint"]["n_force_bearing"] == nc - 1
    tang = (P[:, 1:2] * t1 + P[:, 2:3] * np.cross(nrm, t1)) / dt
    frame = frame_kwargs(step=7, pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts, force=P[:, 0] / dt,
                         tangential=tang)
    st = analyze_frame({**as_read_frame(frame), "index": 0, "dim": 3})["stress"]
    assert fin["p"] == pytest.approx(st["p"], rel=1e-12) and fin["q"] == pytest.approx(st["q"], rel=1e-12)
    total = np.array(st["total"])
    for key, (a, b) in {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}.items():
        assert fin["stress"][key] == pytest.approx(total[a, b], rel=1e-10, abs=1e-12 * st["p"])
    phi = np.sum(4 / 3 * np.pi * radius**3) / np.linalg.det(h)
    assert fin["packing_fraction"] == pytest.approx(phi, rel=1e-12)
    assert "3D" in format_info(info) and RunFolder(path).is_checkpoint_only


# ----------------------------------------------------------------------------- ParaView render (3D)
def _pv_available() -> bool:
    return shutil.which("pvpython") is not None and shutil.which("xvfb-run") is not None


@pytest.mark.skipif(not _pv_available(), reason="pvpython or xvfb-run not installed")
def test_pv_render_3d(run3d, tmp_path):
    png = tmp_path / "render3d.png"
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24 -noreset", "pvpython",
           str(REPO / "scripts" / "pv_render.py"),
           str(run3d), "--out", str(png), "--json", "--size", "640x560"]
    for _attempt in range(3):   # xvfb-run -a can race with another X server starting at the same time
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env={**os.environ, "DISPLAY": ""})
        if p.returncode == 0 or "bad X server connection" not in p.stdout + p.stderr:
            break
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    rep = json.loads(next(x for x in p.stdout.splitlines() if x.startswith("PV_RENDER "))[len("PV_RENDER "):])
    fr = RunFolder(run3d).frame(-1)
    assert rep["dimension"] == 3 and rep["cell_edges"] == 12
    assert rep["particles"] == 250 and rep["contacts_shown"] == len(fr["normal_force"]) > 50
    # glyph radius = sphere radius in all three directions
    np.testing.assert_allclose(rep["glyph_bounds"], rep["expected_glyph_bounds"], atol=1e-6 * fr["h"][0, 0])
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[:2] == (560, 640)
    rgb = img[..., :3]
    assert rgb.std() > 0.05                                   # not blank
    assert (rgb.max(axis=2) < 0.25).mean() > 0.002            # dark force chains and cell edges are drawn
