"""Tests of cdsim.post (cdsim plot / info / analyze) and scripts/pv_render.py.

Synthetic run folders with analytically known answers are written with the project's own writers
(SnapshotWriter, CsvLog with run.log_columns), plus one small real run for the end-to-end checks.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cdsim.io.csvlog import CsvLog
from cdsim.io.snapshots import SnapshotWriter, read_snapshots
from cdsim.post.analyze import (
    analyze_run,
    coordination,
    fabric_tensor,
    find_rattlers,
    force_tail_fit,
    orientation_histogram,
)
from cdsim.post.runfolder import RunFolder, read_log, run_info
from cdsim.run import log_columns

REPO = Path(__file__).resolve().parents[1]

CASE_TOML = """\
[simulation]
dimension = 2
seed = 1
dt = 0.001

[particles]
count = {n}
density = 1000.0

[solver]
max_iterations = 100

[[stages]]
name = "compress"
[stages.until]
strain_xx = -0.1

[[stages]]
name = "shear"
[stages.until]
strain_xy = 0.5
"""


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))]
    return rows[0], rows[1:]


def write_frame(writer: SnapshotWriter, *, step, pos, radius, h, pairs=(), force=None, vel=None, stage=0,
                shifts=None):
    """One frame; ``pairs`` are (i, j) rows, ``shifts[c]`` the integer image of j for contact c."""
    pos = np.asarray(pos, float)
    n = len(pos)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    nc = len(pairs)
    sh = np.zeros((nc, 2)) if shifts is None else np.asarray(shifts, float)
    a = pos[pairs[:, 0]] if nc else np.zeros((0, 2))
    b = pos[pairs[:, 1]] + sh @ np.asarray(h).T if nc else np.zeros((0, 2))
    ids = np.arange(100, 100 + n, dtype=np.int64)   # ids are not row numbers on purpose
    writer.write(step=step, time=step * 0.001, stage=stage, positions=pos, radius=radius,
                 velocity=np.zeros((n, 2)) if vel is None else vel, angular_velocity=np.zeros(n), ids=ids,
                 contact_a=a, contact_b=b, normal_force=np.ones(nc) if force is None else force,
                 tangential_force=np.zeros(nc), particle_i=ids[pairs[:, 0]], particle_j=ids[pairs[:, 1]], h=h)


def square_lattice(m: int = 6, R: float = 1.0):
    """m x m disks of radius R touching their 4 neighbours (through the boundary too), plus one small
    grain (radius 0.3 R) alone in a hole. Returns positions, radii, h, contact pairs and image shifts."""
    L = 2 * R * m
    pos, pairs, shifts = [], [], []
    for a in range(m):
        for b in range(m):
            pos.append(((a + 0.5) * 2 * R, (b + 0.5) * 2 * R))
    idx = lambda a, b: (a % m) * m + (b % m)  # noqa: E731
    for a in range(m):
        for b in range(m):
            pairs.append((idx(a, b), idx(a + 1, b)))
            shifts.append((1 if a + 1 == m else 0, 0))
            pairs.append((idx(a, b), idx(a, b + 1)))
            shifts.append((0, 1 if b + 1 == m else 0))
    pos.append((2 * R, 2 * R))  # the centre of the hole between 4 lattice disks: a rattler
    radius = np.array([R] * (m * m) + [0.3 * R])
    return np.array(pos), radius, np.diag([L, L]), pairs, shifts


def make_run(path: Path, frames, n: int, log_rows: int = 10, summary: bool = True) -> Path:
    """A run folder: case.toml, log.csv (2 stages, stage_end events), snapshots; summary.json optional."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "case.toml").write_text(CASE_TOML.format(n=n))
    cols = log_columns(2)
    log = CsvLog(path / "log.csv", cols)
    for r in range(log_rows):
        stage = 0 if r < log_rows // 2 else 1
        row = {c: 0.0 for c in cols}
        row.update(step=(r + 1) * 10, time=(r + 1) * 0.01, stage=["compress", "shear"][stage], stage_index=stage,
                   p=1.0 + r, q=0.5, q_over_p=0.5 / (1.0 + r), coordination=3.0, iterations=20 + r,
                   packing_fraction=0.8, converged=True, event="")
        row["strain_xx"] = -0.01 * min(r + 1, log_rows // 2)
        row["strain_xy"] = 0.1 * max(0, r + 1 - log_rows // 2)
        if r == log_rows // 2 - 1:
            row["event"] = "stage_end:strain"
        log.write(row)
    log.close()
    with SnapshotWriter(path, 2) as w:
        for k, fr in enumerate(frames):
            write_frame(w, step=(k + 1) * 10, **fr)
    if summary:
        (path / "summary.json").write_text(json.dumps({
            "status": "completed", "exit_code": 0, "message": "", "events": [], "dimension": 2, "n_particles": n,
            "steps": log_rows * 10, "time": log_rows * 0.01,
            "stages": [{"index": 0, "name": "compress", "steps": 50, "time": 0.05, "end_reason": "strain",
                        "strain": {"xx": -0.05}},
                       {"index": 1, "name": "shear", "steps": 50, "time": 0.05, "end_reason": "strain",
                        "strain": {"xy": 0.5}}],
            "final": {"p": 10.0, "q": 0.5, "q_over_p": 0.05, "packing_fraction": 0.8, "coordination": 3.0},
            "timings": {"jit_s": 0.1, "simulation_s": 1.0, "total_s": 1.2, "steps_per_s": 100.0}}))
    return path


# ----------------------------------------------------------------------------- analytic cases
def test_square_lattice_fabric_coordination_and_rattler(tmp_path):
    pos, radius, h, pairs, shifts = square_lattice(6, 1.0)
    run = make_run(tmp_path / "lattice", [dict(pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts,
                                               force=np.full(len(pairs), 5.0))], n=len(pos))
    res = analyze_run(run, figures=False)
    fab = res["fabric"]
    np.testing.assert_allclose(fab["tensor"], 0.5 * np.eye(2), atol=1e-12)
    assert abs(fab["anisotropy"]) < 1e-12
    co = res["coordination"]
    assert co["n_contacts"] == 72
    assert co["n_rattlers"] == 1
    assert co["z"] == pytest.approx(2 * 72 / 37)
    assert co["z_no_rattlers"] == pytest.approx(4.0)
    # every branch vector is 2R long, also through the boundary: the images were found
    # contact stress: 36 grains x (2 contacts x f 2R) / V on each diagonal = 36 * 10 / 144 = 2.5
    assert res["stress"]["p"] == pytest.approx(2.5)
    assert res["stress"]["q"] == pytest.approx(0.0, abs=1e-12)
    # the tables on disk: the rattler flag belongs to the lone small grain (id 136)
    header, rows = read_csv(run / "analysis" / "snapshot_000000_particles.csv")
    rat = {int(r[header.index("id")]): r[header.index("rattler")] == "1" for r in rows}
    assert [k for k, v in rat.items() if v] == [136]
    on_disk = json.loads((run / "analysis" / "snapshot_000000_analysis.json").read_text())
    assert on_disk["coordination"]["z_no_rattlers"] == pytest.approx(4.0)


def test_rattlers_are_removed_iteratively():
    # a closed loop 0-1-2-3-0 (2 contacts each: kept) with a dangling chain 0-4-5-6 (6 has 1 contact,
    # then 5, then 4 lose their support): 3 rattlers, not the single one a one-pass rule finds
    i = np.array([0, 1, 2, 3, 0, 4, 5])
    j = np.array([1, 2, 3, 0, 4, 5, 6])
    r = find_rattlers(8, i, j)                   # grain 7 has no contact at all
    assert r.tolist() == [False, False, False, False, True, True, True, True]
    co = coordination(8, i, j)
    assert co["n_rattlers"] == 4 and co["n_contacts_no_rattlers"] == 4
    assert co["z_no_rattlers"] == pytest.approx(2.0)
    assert co["z"] == pytest.approx(14 / 8)


def test_anisotropic_fabric_direction_and_orientation_density():
    th1, th2 = math.radians(35.0), math.radians(125.0)
    n = np.array([[math.cos(th1), math.sin(th1)]] * 3 + [[math.cos(th2), math.sin(th2)]])
    # flipping a normal (n -> -n, the same contact seen from j) changes nothing
    n[1] *= -1
    fab = fabric_tensor(n)
    assert fab["eigenvalues"] == pytest.approx([0.75, 0.25])
    assert fab["anisotropy"] == pytest.approx(1.0)
    assert fab["direction_deg"] == pytest.approx(35.0)
    oh = orientation_histogram(n, np.ones(len(n)), nbins=36)
    assert np.sum(oh["density"] * np.diff(oh["edges"])) == pytest.approx(1.0)
    # 3 of 4 contacts at 35 deg and at the opposite 215 deg, 1 at 125 and 305 deg
    assert oh["count"][3] == 3 and oh["count"][21] == 3 and oh["count"][12] == 1 and oh["count"][30] == 1


def sample_tail(rng, beta: float, n: int) -> np.ndarray:
    """Forces whose mean is 1 in expectation and P(x) ~ exp(-beta x) above 1: a fraction w uniform on
    [0, 1) and 1 + Exp(beta) for the rest, with w = 2 / (2 + beta) so that the mean is 1."""
    w = 2.0 / (2.0 + beta)
    k = rng.random(n) < w
    return np.where(k, rng.random(n), 1.0 + rng.exponential(1.0 / beta, n))


def test_exponential_tail_recovers_beta_within_its_error():
    rng = np.random.default_rng(7)
    beta = 1.6
    fit = force_tail_fit(37.0 * sample_tail(rng, beta, 20000))   # the unit of force must not matter
    assert fit["n_tail"] > 5000
    assert fit["beta_err"] == pytest.approx(beta / math.sqrt(fit["n_tail"]), rel=0.05)
    assert abs(fit["beta"] - beta) < 2 * fit["beta_err"]
    assert abs(fit["beta_lsq"] - beta) < 3 * fit["beta_lsq_err"]
    # beta is recovered within its standard error as often as a standard error promises: in 60 independent
    # samples, 68 % for an exact error; ~75 % is measured, as the normalisation by the sample mean makes
    # the Fisher error a little conservative (a wrong error by a factor 2 gives 38 % or 95 %)
    hits = []
    for seed in range(60):
        f = force_tail_fit(sample_tail(np.random.default_rng(100 + seed), beta, 3000))
        hits.append(abs(f["beta"] - beta) < f["beta_err"])
    assert 0.55 < np.mean(hits) < 0.92


def test_velocity_map_repeats_the_periodic_field_over_the_images(tmp_path):
    rng = np.random.default_rng(3)
    h = np.array([[10.0, 3.0], [0.0, 8.0]])            # tilted cell: images shift by COLUMNS of h
    n = 40
    s = rng.random((n, 2))
    s[:5] += rng.integers(-2, 3, (5, 2))               # a few centres outside the cell: wrapped on reading

    def field(sv):                                      # periodic in reduced coordinates
        return np.stack([np.sin(2 * np.pi * sv[:, 1]), np.cos(2 * np.pi * sv[:, 0]) + 0.5], axis=1)

    pos = s @ h.T
    run = make_run(tmp_path / "vmap", [dict(pos=pos, radius=np.full(n, 0.4), h=h, vel=field(s))], n=n)
    analyze_run(run, figures=False)
    header, rows = read_csv(run / "analysis" / "snapshot_000000_velocity_map.csv")
    a = np.array(rows, dtype=float)
    col = {c: a[:, header.index(c)] for c in header}
    assert len(a) == 9 * n
    assert set(zip(col["image_1"], col["image_2"], strict=True)) == {(m, k) for m in (-1, 0, 1) for k in (-1, 0, 1)}
    r = np.stack([col["x"], col["y"]], axis=1)
    sr = np.linalg.solve(h, r.T).T
    # the image of a grain is in the image cell: floor(s) = (image_1, image_2)
    np.testing.assert_array_equal(np.floor(sr + 1e-12), np.stack([col["image_1"], col["image_2"]], axis=1))
    # and its velocity is the periodic field at that place
    np.testing.assert_allclose(np.stack([col["vx"], col["vy"]], axis=1), field(sr), atol=1e-9)
    central = (col["image_1"] == 0) & (col["image_2"] == 0)
    for m in (-1, 0, 1):
        for k in (-1, 0, 1):
            sel = (col["image_1"] == m) & (col["image_2"] == k)
            np.testing.assert_allclose(r[sel] - r[central], np.tile(m * h[:, 0] + k * h[:, 1], (n, 1)), atol=1e-9)


# ----------------------------------------------------------------------------- run folder reading
def test_log_with_partial_last_line_and_frames_being_added(tmp_path):
    pos, radius, h, pairs, shifts = square_lattice(4, 1.0)
    run = make_run(tmp_path / "live", [], n=len(pos), log_rows=6, summary=False)
    last = (run / "log.csv").read_text().splitlines()[-1].split(",")
    with open(run / "log.csv", "a") as f:               # a row being written: all its fields, but the last
        f.write(",".join(["70", *last[1:]])[:-1])        # one cut short and no end of line yet
    log = read_log(run / "log.csv")
    assert len(log) == 6 and log.skipped == 1
    assert log["step"].tolist() == [10, 20, 30, 40, 50, 60]
    assert [s["name"] for s in log.stage_spans()] == ["compress", "shear"]
    rf = RunFolder(run)
    w = SnapshotWriter(run, 2, resume_after_step=10 ** 9)
    assert rf.n_frames() == 0
    write_frame(w, step=10, pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts)
    assert rf.n_frames() == 1
    write_frame(w, step=20, pos=pos, radius=radius, h=h)  # no contacts in this one
    assert rf.n_frames() == 2 and rf.frame(-1)["step"] == 20 and len(rf.frame(-1)["normal_force"]) == 0
    w.close()
    info = run_info(run)
    assert info["status"].startswith(("running?", "incomplete"))
    assert info["exit_code"] is None
    assert [(s["name"], s["end_reason"]) for s in info["stages"]] == [("compress", "strain"), ("shear", "(not ended)")]
    assert info["n_particles"] == len(pos) and info["steps"] == 60
    # a copy of the folder reads the same (all paths relative)
    copy = tmp_path / "copied"
    shutil.copytree(run, copy)
    shutil.rmtree(run)
    assert RunFolder(copy).n_frames() == 2 and RunFolder(copy).frame(0)["step"] == 10
    res = analyze_run(copy, 1, figures=False)                 # a frame without contacts still analyses
    assert res["n_contacts"] == 0 and res["coordination"]["n_rattlers"] == len(pos)


# ----------------------------------------------------------------------------- end to end (real run)
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    from cdsim.config import load_case
    from cdsim.run import run_case

    case = load_case(REPO / "configs" / "demo.toml",
                     ["particles.count=100", "stages.1.until.strain_xy=0.1"])
    out = tmp_path_factory.mktemp("post") / "small"
    res = run_case(case, out, case_source="configs/demo.toml")
    assert res.exit_code == 0
    return out


def test_cli_plot_info_analyze_end_to_end(small_run):
    from typer.testing import CliRunner

    from cdsim.cli import app

    runner = CliRunner()
    with open(small_run / "log.csv") as f:
        log_rows = list(csv.DictReader(f))
    # --- plot
    r = runner.invoke(app, ["plot", str(small_run)])
    assert r.exit_code == 0, r.output
    manifest = json.loads((small_run / "plots" / "plots.json").read_text())
    assert manifest["rows"] == len(log_rows)
    for name in ("stress", "p_q", "q_over_p", "packing_fraction", "coordination", "iterations", "overview"):
        png = small_run / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        for panel in manifest["figures"][name]["panels"]:
            assert all(line["n_points"] == len(log_rows) for line in panel["lines"])
    assert [ln["label"] for ln in manifest["figures"]["stress"]["panels"][0]["lines"]] == \
        ["stress_xx", "stress_yy", "stress_xy"]
    assert [s["name"] for s in manifest["stages"]] == ["compress", "shear"]
    header, rows = read_csv(small_run / "plots" / "plot_data.csv")
    assert len(rows) == len(log_rows)
    np.testing.assert_allclose([float(x[header.index("p")]) for x in rows], [float(x["p"]) for x in log_rows])
    # --- info (text and json), on the folder and on the checkpoint
    r = runner.invoke(app, ["info", str(small_run), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["n_particles"] == 100 and info["status"] == "completed" and info["exit_code"] == 0
    # the demo's compression is stress-controlled to equilibrium, its shear ends at the strain
    assert [s["end_reason"] for s in info["stages"]] == ["equilibrium", "strain"]
    r = runner.invoke(app, ["info", str(small_run)])
    assert r.exit_code == 0 and "100 grains" in r.output and "completed" in r.output
    r = runner.invoke(app, ["info", str(small_run / "checkpoint.h5"), "--json"])
    assert r.exit_code == 0, r.output
    ck = json.loads(r.output)
    assert ck["n_particles"] == 100 and ck["checkpoint"]["step"] == int(log_rows[-1]["step"])
    assert ck["final"]["packing_fraction"] == pytest.approx(float(log_rows[-1]["packing_fraction"]), rel=1e-9)
    r = runner.invoke(app, ["info", str(small_run / "case.toml")])
    assert r.exit_code == 2 and "not a cdsim checkpoint" in r.output
    # --- analyze: the default (last) snapshot, and the end of the compression (most contacts)
    frames = read_snapshots(small_run)
    r = runner.invoke(app, ["analyze", str(small_run)])
    assert r.exit_code == 0, r.output
    k = max(range(len(frames)), key=lambda i: len(frames[i]["normal_force"]))
    out = small_run / "ana"
    r = runner.invoke(app, ["analyze", str(small_run), "--snapshot", str(k), "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / f"snapshot_{k:06d}_analysis.json").read_text())
    fr = frames[k]
    nc = len(fr["normal_force"])
    assert res["n_particles"] == 100 and res["n_contacts"] == nc > 10
    row = next(x for x in log_rows if int(x["step"]) == fr["step"])
    assert res["coordination"]["z"] == pytest.approx(float(row["coordination"]))
    assert res["coordination"]["z_no_rattlers"] >= res["coordination"]["z"]
    assert np.trace(res["fabric"]["tensor"]) == pytest.approx(1.0)
    assert 0 <= res["fabric"]["anisotropy"] <= 2
    # the stress rebuilt from the snapshot's forces and branch vectors is the log's (convention check)
    assert res["stress"]["p"] == pytest.approx(float(row["p"]), rel=2e-3)
    assert res["stress"]["total"][0][1] == pytest.approx(float(row["stress_xy"]), abs=2e-3 * float(row["p"]))
    assert res["stress"]["packing_fraction"] == pytest.approx(float(row["packing_fraction"]), rel=1e-9)
    assert math.isfinite(res["forces"]["beta"]) and res["forces"]["beta"] > 0
    _, vm = read_csv(out / f"snapshot_{k:06d}_velocity_map.csv")
    assert len(vm) == 9 * 100
    h_, orient = read_csv(out / f"snapshot_{k:06d}_orientation.csv")
    o = np.array(orient, float)
    assert np.sum(o[:, h_.index("density")] * (o[:, 1] - o[:, 0])) == pytest.approx(1.0)
    assert int(o[:, h_.index("count")].sum()) == 2 * nc
    for what in ("forces", "orientation", "velocity_map"):
        assert (out / f"snapshot_{k:06d}_{what}.png").stat().st_size > 10_000
    r = runner.invoke(app, ["analyze", str(small_run), "--snapshot", "999"])
    assert r.exit_code == 2 and "out of range" in r.output


def _pv_available() -> bool:
    return shutil.which("pvpython") is not None and shutil.which("xvfb-run") is not None


@pytest.mark.skipif(not _pv_available(), reason="pvpython or xvfb-run not installed")
def test_pv_render(small_run, tmp_path):
    frames = read_snapshots(small_run)
    k = max(range(len(frames)), key=lambda i: len(frames[i]["normal_force"]))
    png = tmp_path / "render.png"
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24 -noreset", "pvpython",
           str(REPO / "scripts" / "pv_render.py"),
           str(small_run), "--step", str(k), "--out", str(png), "--json", "--size", "640x560"]
    rep = _pv_render(cmd)
    fr = frames[k]
    assert rep["particles"] == 100 and rep["contacts_shown"] == len(fr["normal_force"])
    # glyph radius = grain radius: the glyphs' extent is that of the disks
    np.testing.assert_allclose(rep["glyph_bounds"][:4], rep["expected_glyph_bounds"], atol=1e-6 * fr["h"][0, 0])
    # contacts are short segments to the neighbour's image, never across the cell
    assert 0 < rep["max_contact_length"] <= 2 * fr["radius"].max() * (1 + 1e-6)
    # units: the colour bar, and a force legend saying which tube radius is which force (N/m in 2D)
    assert rep["colour_bar"].endswith("[m/s]")
    legend = "\n".join(rep["force_legend"])
    assert "[N/m]" in legend and "per unit thickness" in legend and " m\n" in legend
    fmax = rep["normal_force_range"][1]
    assert f"largest {format(fmax, '.3g')} N/m" in legend
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[:2] == (560, 640)
    rgb = img[..., :3]
    assert rgb.std() > 0.05                               # not blank
    assert (rgb.max(axis=2) < 0.1).mean() > 0.002          # black force chains and cell edges are drawn
    # the first snapshot has no contact: its placeholder line (particle_i = -1) is hidden, in another reader too
    assert len(frames[0]["normal_force"]) == 0
    rep = _pv_render(cmd[:-7] + ["--step", "0", "--out", str(tmp_path / "r0.png"), "--json", "--reader", "XDMFReader",
                                 "--size", "200x200"])
    assert rep["contacts_in_block"] == 1 and rep["contacts_shown"] == 0 and rep["particles"] == 100
    assert rep["force_legend"] == []                       # no chains drawn, no legend


def _pv_render(cmd: list[str]) -> dict:
    for _attempt in range(3):   # xvfb-run -a can race with another X server starting at the same time
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "DISPLAY": ""})
        if p.returncode == 0 or "bad X server connection" not in p.stdout + p.stderr:
            break
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    line = next(x for x in p.stdout.splitlines() if x.startswith("PV_RENDER "))
    return json.loads(line[len("PV_RENDER "):])


# ----------------------------------------------------------------------------- stress ratio of the shear
def test_stress_ratio_figure_draws_the_logs_mu_star(small_run, tmp_path):
    """mu_star.png: mu* = tau / sigma_n (tau = -sigma_xy, sigma_n = sigma_yy) of the shear stage against its
    shear strain and against time, drawn from log.csv; its plateau is the run summary's; every time axis of
    every figure of cdsim plot says [s]."""
    import pandas as pd

    from cdsim import run as runmod
    from cdsim.post.plots import PLATEAU_FROM, SHEAR_MIN_STRAIN, TIME_LABEL, plot_run, stress_ratio_figure

    assert (SHEAR_MIN_STRAIN, PLATEAU_FROM) == (runmod.SHEAR_MIN_STRAIN, runmod.PLATEAU_FROM)
    log = pd.read_csv(small_run / "log.csv")
    shear = log[log.stage == "shear"]
    start = log[log.step < shear.step.iloc[0]].iloc[-1]       # the compression's end: where the shear starts
    assert start.stage == "compress"
    gamma = np.r_[0.0, shear.stage_strain_xy]
    mu = np.r_[-start.stress_xy / start.stress_yy, -shear.stress_xy / shear.stress_yy]
    time = np.r_[start.time, shear.time]
    fig, panels = stress_ratio_figure(read_log(small_run / "log.csv"))
    a_g, a_t = fig.axes
    for ax, x in ((a_g, gamma), (a_t, time)):
        curves = [ln for ln in ax.lines if (ln.get_gid() or "").startswith("mu:")]
        assert [ln.get_gid() for ln in curves] == ["mu:1"]          # the compression is no shear: one curve
        np.testing.assert_allclose(curves[0].get_xdata(), x, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(curves[0].get_ydata(), mu, rtol=1e-12)
        (plat,) = [ln for ln in ax.lines if ln.get_gid() == "plateau:1"]
        assert np.ptp(plat.get_ydata()) == 0
        assert plat.get_ydata()[0] == pytest.approx(runmod.shear_plateau(small_run)["mu"], rel=1e-12)
        assert ax.get_ylabel().endswith("[–]")
    assert a_g.get_xlabel().endswith("[–]") and a_t.get_xlabel() == TIME_LABEL == "t [s]"
    assert panels[0]["lines"][0]["n_points"] == len(shear) + 1
    assert mu[-1] > 0.05 and mu[0] < mu[-1]                     # it rises from the compressed state
    # cdsim plot writes it, with the other figures; plot_data.csv has mu* on the shear rows only
    m = plot_run(small_run, tmp_path / "plots")
    assert (tmp_path / "plots" / "mu_star.png").stat().st_size > 10_000
    assert m["figures"]["mu_star"]["panels"][1]["x"] == "t [s]"
    for name, f in m["figures"].items():
        if name != "overview":                                     # two panels: strain, then time
            assert len(f["panels"]) == 2 and f["panels"][1]["x"] == "t [s]", name
    data = pd.read_csv(tmp_path / "plots" / "plot_data.csv")
    on = (data.stage_index == 1).to_numpy()
    np.testing.assert_allclose(data.mu_star[on], mu[1:], rtol=1e-12)
    np.testing.assert_allclose(data.shear_strain[on], gamma[1:], rtol=1e-12)
    assert data.mu_star[~on].isna().all()


def test_shear_stages_pick_the_sheared_component_and_its_normal_stress(tmp_path):
    """3D, a negative shear in xz: gamma = -stage_strain_xz, tau = +sigma_xz, sigma_n = sigma_zz (not yy)."""
    from cdsim.post.plots import shear_stages, stress_ratio_figure

    cols = log_columns(3)
    log = CsvLog(tmp_path / "log.csv", cols)
    for r in range(12):
        stage = 0 if r < 4 else 1
        row = {c: 0.0 for c in cols}
        row.update(step=r + 1, time=0.1 * (r + 1), stage=["press", "shear"][stage], stage_index=stage, event="")
        row.update(stress_xx=5.0, stress_yy=5.0, stress_zz=10.0)
        row["stage_strain_xy"] = 0.001 * (r + 1)                  # small: not the shear component
        if stage == 1:
            row["stage_strain_xz"] = -0.02 * (r - 3)
            row["stress_xz"] = 3.0 if r > 5 else 1.0 * (r - 3)     # rises to its plateau tau = 3
        log.write(row)
    log.close()
    rl = read_log(tmp_path / "log.csv")
    (s,) = shear_stages(rl)
    assert (s["name"], s["component"], s["normal"], s["sign"]) == ("shear", "xz", "zz", -1.0)
    np.testing.assert_allclose(s["gamma"], np.r_[0.0, 0.02 * np.arange(1, 9)])
    np.testing.assert_allclose(s["mu"], np.r_[0.0, 0.1, 0.2, [0.3] * 6])
    assert s["plateau"] == pytest.approx(0.3) and s["gamma_end"] == pytest.approx(0.16)
    fig, panels = stress_ratio_figure(rl)
    assert panels[0]["lines"][0]["label"].startswith("stage 'shear': τ = +σ_xz, σ_n = σ_zz")
