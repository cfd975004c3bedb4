"""The command line end to end: validate, run the demo, read the run folder back with pandas, h5py and meshio."""

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from cdsim.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("cdsim ")


def test_validate_ok_and_problems(tmp_path):
    r = runner.invoke(app, ["validate", str(ROOT / "configs" / "demo.toml")])
    assert r.exit_code == 0 and r.output.strip() == "ok"
    bad = (ROOT / "configs" / "demo.toml").read_text().replace("friction = 0.5", "friction = -0.5\nfrction = 1")
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2
    assert "contact.friction" in r.output and "contact.frction" in r.output
    assert "Traceback" not in r.output


def test_validate_rejects_a_cell_too_narrow(tmp_path):
    case = (ROOT / "configs" / "demo.toml").read_text().replace("count = 256", "count = 3")
    p = tmp_path / "tiny.toml"
    p.write_text(case)
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and "cell.packing_fraction" in r.output and "wide" in r.output


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "demo.toml"), "-o", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    return out


def test_demo_run_folder(demo_run):
    """The demo (configs/demo.toml, 256 disks): stress-controlled compression to 10 kPa, then simple shear at
    constant sigma_yy to gamma = 1 past one remap. Checks the controls and the granular physics it is there to
    show: a stress ratio on its plateau and a dense packing that dilates."""
    from cdsim.run import shear_plateau

    out = demo_run
    for f in ("case.toml", "log.csv", "snapshots.h5", "snapshots.xdmf", "checkpoint.h5", "summary.json"):
        assert (out / f).exists(), f
    log = pd.read_csv(out / "log.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["n_particles"] == 256
    # the compression ended at equilibrium (not at its safety limit), the shear at its strain
    assert [s["end_reason"] for s in summary["stages"]] == ["equilibrium", "strain"]
    comp = log[log["stage_index"] == 0]
    assert comp["stress_xx"].iloc[-1] == pytest.approx(1e4, rel=5e-3)
    assert comp["stress_yy"].iloc[-1] == pytest.approx(1e4, rel=5e-3)
    phi0 = comp["packing_fraction"].iloc[-1]
    assert phi0 > 0.805                                    # a dense packing (generated at 0.79)
    shear = log[log["stage_index"] == 1]
    assert shear["stage_strain_xy"].iloc[-1] >= 1.0
    # constant normal stress, fixed length, one Lees-Edwards remap when the tilt passes 1/2 (gamma ~ 0.5)
    assert shear["stress_yy"].mean() == pytest.approx(1e4, rel=0.01)
    assert shear["h_xx"].std() < 1e-12 * shear["h_xx"].mean()
    remaps = shear[shear["event"].fillna("").str.contains("remap")]
    assert summary["remaps"] == 1 and len(remaps) == 1
    assert 0.4 < remaps["stage_strain_xy"].iloc[0] < 0.6
    # the plateau: sheared grains resist (compression positive => sigma_xy < 0, tau = -sigma_xy), the stress
    # ratio of a 2D frictional packing (mu = 0.5) near 0.27 (docs/accuracy.md: 0.25-0.30), and dilation
    sp = shear_plateau(out)
    assert sp["component"] == "xy" and sp["normal"] == "yy" and sp["gamma_from"] == pytest.approx(0.5, abs=0.01)
    late = shear[shear["stage_strain_xy"] >= 0.5]
    assert sp["mu"] == pytest.approx((-late["stress_xy"] / late["stress_yy"]).mean(), rel=1e-12)
    assert 0.2 < sp["mu"] < 0.36
    # it does not compact. (It was "dilates by more than 5e-3": true of the old default's compressed packing on
    # this seed, 0.812 -> 0.797, and not of the scene: on seeds 3 and 4 the old default's packings dilated by
    # 9e-3 and 1.9e-3, and under the present default, whose compression comes to rest, by 1.1e-3, 2.6e-3 and
    # 1.5e-3 on seeds 2-4: the compressed packing is already near the shear's steady phi at mu = 0.5.)
    assert sp["packing_fraction_start"] == phi0 and sp["packing_fraction"] < phi0
    # rigid grains: overlaps stay tiny (the allowance is 1e-3 <d> at the default tolerance)
    assert log["max_overlap"].max() < 2.5e-3 * 2e-3
    # time and steps consistent with dt
    assert np.allclose(np.diff(log["time"]) / np.diff(log["step"]), 2e-4)
    # the resolved case records every default
    case_text = (out / "case.toml").read_text()
    assert "overlap_tolerance" in case_text and "max_iterations = 1000" in case_text


def test_demo_snapshots_are_consistent_with_the_log(demo_run):
    out = demo_run
    log = pd.read_csv(out / "log.csv")
    root = ET.parse(out / "snapshots.xdmf").getroot()
    times = [float(t.get("Value")) for t in root.iter("Time")]
    with h5py.File(out / "snapshots.h5", "r") as f:
        steps = f["step"][()]
        last = f["frames"][sorted(f["frames"].keys())[-1]]
        pos = last["particles/position"][()]
        radius = last["particles/radius"][()]
        nf = last["contacts/normal_force"][()]
        pa, pb = last["contacts/points"][()][0::2], last["contacts/points"][()][1::2]
        h = last["cell/h"][()]
    assert steps[0] == 0 and steps[-1] == log["step"].iloc[-1]
    assert len(set(times)) == len(steps)
    assert pos.shape == (256, 3) and np.all(pos[:, 2] == 0)
    # packing fraction from the snapshot equals the logged one
    phi = np.pi * np.sum(radius ** 2) / abs(np.linalg.det(h))
    assert phi == pytest.approx(log["packing_fraction"].iloc[-1], rel=1e-12)
    # contact lines are short (through the image), never across the cell; forces are compressive
    lengths = np.linalg.norm(pb - pa, axis=1)
    assert len(nf) == log["n_contacts"].iloc[-1]
    assert np.all(nf > 0) and lengths.max() < 2.5 * radius.max()
    # every grain inside the cell
    s = np.linalg.solve(h, pos[:, :2].T).T
    assert np.all((s >= -1e-12) & (s < 1 + 1e-12))


def test_demo_snapshots_read_by_meshio(demo_run):
    """meshio as an independent reader of each particle grid of the XDMF index (meshio cannot read our
    Temporal/Spatial collection directly; we hand it one grid at a time)."""
    import meshio

    out = demo_run
    root = ET.parse(out / "snapshots.xdmf").getroot()
    grids = [g for g in root.iter("Grid") if g.get("Name", "").startswith("particles")]
    assert len(grids) >= 3
    g = grids[-1]
    for t in list(g.findall("Time")):
        g.remove(t)
    doc = f'<?xml version="1.0"?><Xdmf Version="3.0"><Domain>{ET.tostring(g, encoding="unicode")}</Domain></Xdmf>'
    p = out / "_one_grid.xdmf"
    p.write_text(doc)
    m = meshio.read(p)
    assert m.points.shape == (256, 3)
    assert "radius" in m.point_data and np.all(m.point_data["radius"] >= 0.8e-3)
    p.unlink()


def test_existing_run_folder_is_not_overwritten(demo_run):
    before = (demo_run / "log.csv").read_bytes()
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "demo.toml"), "-o", str(demo_run), "--quiet"])
    assert r.exit_code == 2 and "--overwrite" in r.output
    assert (demo_run / "log.csv").read_bytes() == before


def test_run_path_does_not_import_the_benchmarks():
    """The benchmark modules (and the Siconos export) stay out of the import path of `cdsim run`: the CLI imports
    them inside the bench commands only (a fresh interpreter, so that other tests' imports do not count)."""
    import subprocess
    import sys

    code = ("import sys, cdsim.cli, cdsim.run, cdsim.step, cdsim.phases; "
            "print(','.join(m for m in sys.modules if m.startswith(('cdsim.bench', 'cdsim.export_fc'))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""
    r = runner.invoke(app, ["run", "--help"])
    assert r.exit_code == 0
