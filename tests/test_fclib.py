"""FCLIB export (`cdsim export-problem`, cdsim/fclib.py, docs/fclib.md): the file is read back with h5py alone
and checked against cdsim's own solve of the same step, the contact laws, the warm start, an independent QP
solution of the frictionless problem, and (when Debian's python3-siconos is there) Siconos on the same file."""

import re
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sps
import tomli_w
from scipy.optimize import nnls
from typer.testing import CliRunner

from cdsim import bench_speed as bs
from cdsim.cli import app
from cdsim.config import COMPONENTS, load_case
from cdsim.control import stage_control
from cdsim.export_fc import contact_velocities
from cdsim.io.checkpoint import load_state
from cdsim.step import Stepper

runner = CliRunner()
SYS_PY = "/usr/bin/python3"
TOOL = Path(__file__).resolve().parents[2] / "shared" / "tools" / "fclib_reference.py"
#: solver tolerance of the exported steps
TOL = {2: 1e-6, 3: 1e-5}


def _shear_case(path: Path, packed, dim: int, friction: float, tol: float, alert=None) -> Path:
    """A one-stage strain-controlled simple-shear case starting from a session packing's checkpoint."""
    _, st, run_dir = packed
    control = {c: {"strain_rate": 1.0 if c == "xy" else 0.0} for c in COMPONENTS[dim]}
    d = {"simulation": {"dimension": dim, "dt": 1e-4, "seed": 7},
         "particles": {"from": str(run_dir / "checkpoint.h5")},
         "contact": {"friction": friction},
         "solver": {"tolerance": tol, "max_iterations": 200000},
         "stages": [{"name": "shear", "until": {"steps": 10}, "control": control}]}
    if alert is not None:
        d["detection"] = {"alert": alert}
    path.write_text(tomli_w.dumps(d), encoding="utf-8")
    return path


def _export(packed, case: Path, out: Path, *extra) -> Path:
    _, _, run_dir = packed
    r = runner.invoke(app, ["export-problem", str(run_dir / "checkpoint.h5"), "--case", str(case), "-o", str(out),
                            *extra])
    assert r.exit_code == 0, r.output
    assert f"wrote {out}" in r.output
    return out


@pytest.fixture(scope="module")
def files(packed_state, packed3d, tmp_path_factory):
    """{dim: (packing, case file, FCLIB file)} of the frictional (mu = 0.3) sheared packings."""
    tmp = tmp_path_factory.mktemp("fclib")
    out = {}
    for dim, packed in ((2, packed_state), (3, packed3d)):
        case = _shear_case(tmp / f"shear{dim}d.toml", packed, dim, 0.3, TOL[dim])
        out[dim] = (packed, case, _export(packed, case, tmp / f"problem{dim}d.hdf5"))
    return out


def _read(path):
    """The problem read with h5py alone, W rebuilt from the FCLIB arrays p, i, x."""
    with h5py.File(path, "r") as f:
        g = f["fclib_local"]
        d = int(g["spacedim"][0])
        gw = g["W"]
        m, n, nz, nzmax = (int(gw[k][0]) for k in ("m", "n", "nz", "nzmax"))
        assert nz == -1 and n == m
        p, i, x = gw["p"][:], gw["i"][:], gw["x"][:]
        assert p.shape == (n + 1,) and i.shape == x.shape == (nzmax,) and p[-1] == nzmax
        W = sps.csc_matrix((x, i, p), shape=(m, n))
        out = dict(d=d, W=W, q=g["vectors"]["q"][:], mu=g["vectors"]["mu"][:],
                   r0=f["guesses"]["1"]["r"][:], u0=f["guesses"]["1"]["u"][:],
                   r=f["solution"]["r"][:], u=f["solution"]["u"][:],
                   **{k: f["cdsim"][k][:] for k in ("i", "j", "shift")},
                   attrs=dict(f["cdsim"].attrs))
    return out


def _natural_residual(W, q, mu, r, d):
    """Per-contact |r_c - Proj_K(r_c - rho_c u~_c)|, u = W r + q, u~ = u + mu |u_t| e_n (De Saxce),
    rho_c = 1 / W_nn,c (impulse units), K the cone |r_t| <= mu r_n."""
    u = W @ r + q
    R, U = r.reshape(-1, d), u.reshape(-1, d)
    rho = 1.0 / W.diagonal()[0::d]
    ut = np.linalg.norm(U[:, 1:], axis=1)
    Y = R - rho[:, None] * np.column_stack([U[:, 0] + mu * ut, U[:, 1:]])
    yn, yt = Y[:, 0], Y[:, 1:]
    nt = np.linalg.norm(yt, axis=1)
    P = Y.copy()
    inside = nt <= mu * yn
    polar = (mu * nt <= -yn) & ~inside
    mid = ~(inside | polar)
    P[polar] = 0.0
    s = (yn[mid] + mu[mid] * nt[mid]) / (1.0 + mu[mid] ** 2)
    P[mid, 0] = s
    P[mid, 1:] = (mu[mid] * s / nt[mid])[:, None] * yt[mid]
    return np.linalg.norm(R - P, axis=1)


@pytest.mark.parametrize("dim", [2, 3])
def test_layout_is_fclib_local(files, dim):
    """Every dataset the fclib C library reads for a local problem, with its type and shape; the strings as
    H5LTmake_dataset_string writes them (scalar, NUL-terminated, strlen + 1)."""
    with h5py.File(files[dim][2], "r") as f:
        g = f["fclib_local"]
        for k in ("spacedim", "W/nzmax", "W/m", "W/n", "W/nz", "W/p", "W/i", "guesses/number_of_guesses"):
            ds = g[k] if not k.startswith("guesses") else f[k]
            assert ds.dtype == np.int32, k
        for k in ("spacedim", "W/nzmax", "W/m", "W/n", "W/nz"):
            assert g[k].shape == (1,), k
        assert int(g["spacedim"][0]) == dim
        assert int(f["guesses/number_of_guesses"][0]) == 1
        m = int(g["W/m"][0])
        assert m % dim == 0 and m > 0
        assert g["vectors/q"].shape == (m,) and g["vectors/q"].dtype == np.float64
        assert g["vectors/mu"].shape == (m // dim,)
        np.testing.assert_array_equal(g["vectors/mu"][:], 0.3)
        for k in ("guesses/1/r", "guesses/1/u", "solution/r", "solution/u"):
            assert f[k].shape == (m,) and f[k].dtype == np.float64, k
        for k in ("title", "description", "math_info"):
            ds = g["info"][k]
            assert ds.shape == ()
            t = ds.id.get_type()
            assert t.get_strpad() == h5py.h5t.STR_NULLTERM
            text = ds[()]
            assert t.get_size() == len(text) + 1 and len(text) > 10


@pytest.mark.parametrize("dim", [2, 3])
def test_solution_reproduces_cdsim_contact_velocities(files, dim):
    """u = W r + q, W rebuilt from p, i, x: equals the contact velocities of cdsim's own solve of the same step
    (captured here independently, solved with the case's tolerance), and the stored r is that solve's."""
    packed, case_path, path = files[dim]
    p = _read(path)
    case = load_case(case_path)
    st = bs.clone(packed[1])
    cap = bs.CapturePhases(1)
    stp = Stepper(case, st, backend=cap)
    stp.set_stage(*stage_control(case, 0, st.radius, st.cell_mass))
    stp.step(st)
    pb = cap.problems[0]
    assert pb.n * dim == p["q"].shape[0]
    _, _, wk = bs.solve_variant(pb, "forward", case.solver.tolerance, case.solver.max_iterations)
    u_cdsim = contact_velocities(pb, wk.v, wk.w)
    scale = float(np.abs(p["q"]).max())
    np.testing.assert_allclose(p["W"] @ p["r"] + p["q"], u_cdsim, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(p["r"], wk.r(), rtol=0, atol=1e-12 * float(np.abs(p["r"]).max()))
    np.testing.assert_allclose(p["u"], u_cdsim, rtol=0, atol=1e-12 * scale)
    # the problem moves something: the solve changed the velocities well above round-off
    assert np.abs(p["u"] - p["q"]).max() > 1e-3 * scale
    # W symmetric positive semi-definite, the block diagonal the local Delassus blocks diag(W_nn, W_tt[, W_tt])
    W = p["W"]
    assert abs(W - W.T).max() == 0.0
    diag = W.diagonal().reshape(-1, dim)
    assert np.all(diag > 0) and np.all(diag[:, 1:] >= diag[:, :1])


@pytest.mark.parametrize("dim", [2, 3])
def test_solution_satisfies_contact_laws(files, dim):
    """The stored solution meets Signorini-Coulomb on W r + q to the case's tolerance (rms natural-map residual
    in impulse units / mean normal impulse), the warm start does not."""
    p = _read(files[dim][2])
    e = _natural_residual(p["W"], p["q"], p["mu"], p["r"], dim)
    rn = p["r"][0::dim]
    mean_rn = rn[rn > 0].mean()
    assert np.sqrt(np.mean(e ** 2)) / mean_rn < 2 * TOL[dim]
    e0 = _natural_residual(p["W"], p["q"], p["mu"], p["r0"], dim)
    assert np.sqrt(np.mean(e0 ** 2)) / mean_rn > 100 * TOL[dim]
    assert p["attrs"]["solver_converged"] and p["attrs"]["solver_tolerance"] == TOL[dim]


@pytest.mark.parametrize("dim", [2, 3])
def test_guess_is_the_warm_start(files, dim):
    """/guesses/1/r: the impulses the state carries for the same pairs (i, j, shift) (same dt: not rescaled), zero
    for a pair new to the list; /guesses/1/u = W r0 + q."""
    packed, _, path = files[dim]
    p = _read(path)
    st, _ = load_state(packed[2] / "checkpoint.h5")
    pl = st.pairs
    key = {(int(a), int(b), tuple(int(x) for x in s)): k
           for k, (a, b, s) in enumerate(zip(pl.pi[:pl.n], pl.pj[:pl.n], pl.shift[:pl.n], strict=True))}
    R0 = p["r0"].reshape(-1, dim)
    found = 0
    for c in range(R0.shape[0]):
        k = key.get((int(p["i"][c]), int(p["j"][c]), tuple(int(x) for x in p["shift"][c])))
        if k is None:
            np.testing.assert_array_equal(R0[c], 0.0)
        else:
            found += 1
            np.testing.assert_allclose(R0[c], pl.P[k, :dim], rtol=1e-14, atol=0)
    assert found > 0.8 * R0.shape[0] and np.count_nonzero(R0[:, 0]) > 0.5 * R0.shape[0]
    scale = float(np.abs(p["q"]).max())
    np.testing.assert_allclose(p["W"] @ p["r0"] + p["q"], p["u0"], rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_frictionless_solution_is_the_qp_solution(packed_state, packed3d, tmp_path, dim):
    """mu = 0: the problem is the QP min 1/2 r'Wr + q'r, r >= 0 on the normal rows (W_nn positive definite here:
    a frictional packing's contacts, alert distance 1e-5 m). Solved independently by NNLS on the Cholesky factor
    (W_nn = L L': 1/2 |L' r + L^-1 q|^2 + const), cdsim's stored solution (tolerance 1e-11) equals it to 1e-8
    of the largest impulse; the tangential impulses are exactly 0."""
    packed = packed_state if dim == 2 else packed3d
    case = _shear_case(tmp_path / "f.toml", packed, dim, 0.0, 1e-11, alert=1e-5)
    p = _read(_export(packed, case, tmp_path / "f.hdf5"))
    np.testing.assert_array_equal(p["mu"], 0.0)
    W = p["W"].toarray()
    Wn, qn = W[0::dim, 0::dim], p["q"][0::dim]
    L = np.linalg.cholesky(Wn)
    x, _ = nnls(L.T, -sla.solve_triangular(L, qn, lower=True), maxiter=50 * qn.shape[0])
    assert np.count_nonzero(x) > 0.5 * x.shape[0]
    assert np.abs(p["r"][0::dim] - x).max() < 1e-8 * x.max()
    for a in range(1, dim):
        np.testing.assert_array_equal(p["r"][a::dim], 0.0)


def test_packing_file_with_a_case(packed_state, tmp_path):
    """A packing file (extended XYZ) with --case: taken as a run starting from it takes it (masses from
    particles.density, no warm start: a fresh neighbour list), the stored solution still meets u = W r + q."""
    pf = pytest.importorskip("cdsim.io.packing_formats")
    if not hasattr(pf, "write_extxyz"):
        pytest.skip("no extended XYZ writer")
    _, st, _ = packed_state
    xyz = tmp_path / "packing.xyz"
    pf.write_extxyz(st.s @ st.h.T, st.radius, st.h, path=xyz)
    case = _shear_case(tmp_path / "c.toml", packed_state, 2, 0.3, 1e-5)
    text = case.read_text().replace(f'from = "{packed_state[2] / "checkpoint.h5"}"',
                                    f'from = "{xyz}"\ndensity = 2600.0')
    assert "density" in text
    case.write_text(text)
    r = runner.invoke(app, ["export-problem", str(xyz), "--case", str(case), "-o", str(tmp_path / "x.hdf5")])
    assert r.exit_code == 0, r.output
    p = _read(tmp_path / "x.hdf5")
    np.testing.assert_array_equal(p["r0"], 0.0)
    assert p["q"].shape[0] > 2 * st.n // 2
    np.testing.assert_allclose(p["W"] @ p["r"] + p["q"], p["u"], rtol=0, atol=1e-10 * float(np.abs(p["q"]).max()))


def test_bad_input_exits_2(packed_state, files, tmp_path):
    """No traceback, exit 2, a message naming the problem: a missing state, a folder without a checkpoint, a bare
    state without a case, a stage out of range, a stress-controlled stage (the components named), an existing
    output, a case of the other dimension."""
    _, _, run_dir = packed_state
    case2 = files[2][1]
    case3 = files[3][1]
    out = tmp_path / "p.hdf5"
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "state.h5").write_bytes((run_dir / "checkpoint.h5").read_bytes())
    cases = [
        (["export-problem", str(tmp_path / "nothing.h5"), "--case", str(case2), "-o", str(out)], "no such file"),
        (["export-problem", str(bare), "-o", str(out)], "without checkpoint.h5"),
        (["export-problem", str(bare / "state.h5"), "-o", str(out)], "--case"),
        (["export-problem", str(run_dir), "--case", str(case2), "--stage", "3", "-o", str(out)], "--stage 3"),
        (["export-problem", str(run_dir), "-o", str(out)], "stress-controlled cell components (xx, yy, xy)"),
        (["export-problem", str(run_dir), "--case", str(case2), "-o", str(files[2][2])], "--overwrite"),
        (["export-problem", str(run_dir), "--case", str(case3), "-o", str(out)], "2D state"),
        (["export-problem", str(case2), "--case", str(case2), "-o", str(out)], "not an HDF5 file"),
    ]
    for args, msg in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert msg in r.output and "Traceback" not in r.output, (args, r.output)
    assert not out.exists()


def _siconos() -> bool:
    try:
        return subprocess.run([SYS_PY, "-c", "import siconos.numerics, h5py, scipy"], capture_output=True,
                              timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not TOOL.exists() or not _siconos(), reason="needs ../shared/tools/fclib_reference.py and "
                    "Debian's python3-siconos (apt-get install python3-siconos python3-h5py python3-scipy)")
@pytest.mark.parametrize("dim", [2, 3])
def test_fclib_reference_reads_the_file(files, dim):
    """The reference tool (h5py + Siconos NSGS, independent of cdsim) reads the file, solves it tightly from the
    stored solution and finds cdsim's solution at the residual the case's tolerance gives."""
    r = subprocess.run([SYS_PY, str(TOOL), str(files[dim][2])], capture_output=True, text=True, timeout=600)
    line = r.stdout.strip().splitlines()[-1]
    print(line)
    assert r.returncode == 0, r.stdout + r.stderr
    v = dict(re.findall(r"(\w+)=(\S+)", line))
    p = _read(files[dim][2])
    assert int(v["contacts"]) == p["q"].shape[0] // dim and int(v["dim"]) == dim
    assert float(v["res_ref"]) < 1e-9 < float(v["res_warm_start"])
    assert float(v["res_cdsim"]) < 1e-2 * float(v["res_warm_start"])
    assert float(v["rel_err_max"]) < 0.05
