#!/usr/bin/env python
"""cdsim against YADE on the same 3D simple-shear problem, single core, one table (issue 12).

    python scripts/yade_compare.py [--n 1000 8000] [--inertial 1e-3 1e-2] [--gamma 1.0] [--out DIR]
                                   [--quick] [--skip-cdsim] [--skip-yade] [--nice 10] ...
    python scripts/yade_compare.py --quick --skip-cdsim          # smoke test of the YADE side (~10 min)

The problem, the same in both codes:
  spheres, radii uniform in [0.8, 1.2] mm, density 2600, Coulomb mu = 0.5 (both stages), e_n = 0.1;
  THE SAME initial gas: cdsim's generator (cdsim.generate.generate_sample, seed --seed, packing fraction
  --phi0 = 0.3) writes it as text for YADE, and the cdsim case generates it from the same
  (seed, count, radius, packing_fraction); the script checks cdsim's step-0 snapshot against the text file;
  1. isotropic compression: sigma_xx = sigma_yy = sigma_zz = P0 = 1e4 Pa (stress control), the off-diagonal
     rates 0, to cdsim's equilibrium rule (stresses within 0.5 %, kinetic energy negligible);
  2. simple shear in the xy plane from that compressed state: h_xy strain rate gdot = I / (<d> sqrt(rho/P0))
     for each inertial number I of --inertial, sigma_yy held at P0 and, with --lateral stress (the default),
     sigma_xx and sigma_zz held at P0 too (--lateral fixed: h_xx, h_zz fixed); xz, yz rates 0; to
     gamma = F_xy = --gamma (F = h h0^-1 from the shear start: cdsim's stage_strain_xy).
Measured over gamma in [--avg-from * gamma, gamma] (0.5 to 1 by default), samples every 0.001 strain:
  mu* = tau / sigma_yy per sample, tau = -sigma_xy (stress compression positive, so tau > 0 for a packing
      that resists the positive shear: the sign is checked), mean and standard deviation;
  phi (packing fraction); Z = 2 Nc / N over the force-bearing contacts (rattlers included: log.csv's
      `coordination`); Z_nr without rattlers (cdsim.post.analyze's rule: fewer than 2 force-bearing
      contacts with non-rattlers, removed iteratively; cdsim: from the snapshots every 0.01 strain);
  each with a block-averaged standard error of the mean (largest estimate over blocks of 1, 2, 4, ...
  samples with at least 8 blocks);
  wall time per unit strain of the shear stage, one core: YADE `yade -n -x -j1` with OMP_NUM_THREADS=1,
  O.run time minus the Python sampling callbacks (diagnostics; the Python stress controller is counted);
  cdsim NUMBA_NUM_THREADS=1, OMP_NUM_THREADS=1, solver.threads = 1, summary.json timings.simulation_s (the
  stepping; no JIT, no setup). The time ratio is YADE / cdsim.
YADE side (scripts/yade_shear3d.py, run inside yade): FrictViscoMat + Law2_ScGeom_FrictViscoPhys_CundallStrackVisco
  (linear spring kn / (P0 <d>) = --kappa = 1e4 for the mean pair, ks = kn/2, normal dashpot for e_n, Coulomb),
  dt = 0.4 PWaveTimeStep, a Python stress controller on O.cell.velGrad. Before the runs a two-sphere probe
  across the periodic boundary checks the image velocity under velGrad shear and the sign of the shear stress
  (ViscElMat fails it in YADE 2023.02a: not used). YADE's step shrinks as 1/sqrt(kappa), cdsim's does not:
  quote the stiffness level with any time ratio.
cdsim side: writes the cases (3D TOML) and runs `cdsim run CASE -o DIR`; while cdsim refuses dimension = 3
  (or its run fails) that side is skipped with the message.

YADE is installed with `apt-get update && apt-get install -y yade` (Debian) when `yade` is missing; if that is
impossible the script says so and exits 3 (--skip-yade to do without). Output in --out: results.md (the
table), results.csv (one row per code, N, I), results.json (everything, with the probe and the checks), the
gas files, yade_*.json and yade_*.log, the cdsim cases and run folders. Exit 0 when every run that was
attempted finished and passed its checks, 1 otherwise, 3 when YADE is needed but cannot be installed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

YADE_SCRIPT = ROOT / "scripts" / "yade_shear3d.py"
R_MIN, R_MAX, RHO, MU, P0 = 0.8e-3, 1.2e-3, 2600.0, 0.5, 1.0e4
DG = 0.001            # strain between samples (both codes)
SNAP_DG = 0.01        # cdsim snapshots (Z without rattlers) every this much strain
ONE_CORE = {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


class NoYade(RuntimeError):
    pass


# ------------------------------------------------------------------------------------------- YADE install
def ensure_yade(allow_install: bool) -> tuple[str, float | None]:
    """Path of `yade`, installing the Debian package when missing; (path, install seconds or None)."""
    exe = shutil.which("yade")
    if exe:
        return exe, None
    if not allow_install:
        raise NoYade("yade is not installed and --no-install was given: apt-get install -y yade")
    if shutil.which("apt-get") is None:
        raise NoYade("yade is not installed and there is no apt-get here: install YADE (Debian/Ubuntu package "
                     "`yade`, 2023.02a tested) by hand, or run with --skip-yade")
    prefix = []
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        if shutil.which("sudo") is None:
            raise NoYade("yade is not installed and this user is not root (no sudo): "
                         "run `apt-get update && apt-get install -y yade` as root, or use --skip-yade")
        prefix = ["sudo", "-n"]
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    lock = ["-o", "DPkg::Lock::Timeout=900"]          # wait for another apt-get instead of failing
    t0 = time.time()
    print("yade is missing: apt-get update && apt-get install -y yade ...", flush=True)
    for cmd in (prefix + ["apt-get"] + lock + ["update"], prefix + ["apt-get"] + lock + ["install", "-y", "yade"]):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode != 0:
            tail = "\n".join((r.stdout + r.stderr).strip().splitlines()[-6:])
            raise NoYade(f"`{' '.join(cmd)}` failed (exit {r.returncode}):\n{tail}\n"
                         "install YADE by hand or run with --skip-yade")
    dt = time.time() - t0
    exe = shutil.which("yade")
    if not exe:
        raise NoYade("apt-get install -y yade succeeded but no `yade` is on PATH")
    print(f"yade installed in {dt:.0f} s", flush=True)
    return exe, dt


def yade_version(exe: str) -> str:
    try:
        r = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=120)
        lines = [ln for ln in (r.stdout + r.stderr).splitlines() if "version" in ln.lower()]
        return lines[-1].strip() if lines else "?"
    except (OSError, subprocess.TimeoutExpired):
        return "?"


def cdsim_version() -> dict:
    out = {}
    try:
        import cdsim

        out["version"] = cdsim.__version__
    except Exception as e:  # noqa: BLE001 - informative only
        out["version"] = f"? ({e})"
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                                       timeout=30).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=ROOT, timeout=30).stdout
        out["uncommitted_files"] = len(dirty.splitlines())
    except (OSError, subprocess.TimeoutExpired):
        pass
    return out


# ------------------------------------------------------------------------------------------- the gas
def make_gas(n: int, seed: int, phi0: float, path: Path) -> dict:
    """cdsim's own generator, the call `cdsim run` makes for the case written below; saved as text for YADE."""
    from cdsim.config import Uniform
    from cdsim.generate import generate_sample

    radius, h, s = generate_sample(Uniform(distribution="uniform", min=R_MIN, max=R_MAX), n, 3, seed,
                                   packing_fraction=phi0)
    x = s @ h.T
    with open(path, "w") as f:
        f.write(f"# cdsim.generate.generate_sample(uniform [{R_MIN}, {R_MAX}], count={n}, dim=3, seed={seed}, "
                f"packing_fraction={phi0}); rows of h (columns = cell vectors), then x y z r\n")
        f.write("h " + " ".join(repr(float(v)) for v in h.ravel()) + "\n")
        for p, r in zip(x, radius, strict=True):
            f.write(" ".join(repr(float(v)) for v in (p[0], p[1], p[2], r)) + "\n")
    return {"path": str(path), "n": n, "seed": seed, "phi0": phi0, "d_mean": 2.0 * float(radius.mean()),
            "h": h.tolist(), "x": x, "radius": radius}


# ------------------------------------------------------------------------------------------- statistics
def block_sem(x) -> float:
    """Standard error of the mean of a correlated series: the largest over block sizes 1, 2, 4, ... (>= 8 blocks)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 2:
        return math.nan
    best = float(x.std(ddof=1) / math.sqrt(n))
    b = 2
    while n // b >= 8:
        m = n // b
        xb = x[: m * b].reshape(m, b).mean(1)
        best = max(best, float(xb.std(ddof=1) / math.sqrt(m)))
        b *= 2
    return best


def describe(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": math.nan, "std": math.nan, "sem": math.nan, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "sem": block_sem(x), "n": int(len(x))}


def window_stats(g, tau, syy, sxx, szz, phi, z, z_nr, g0: float, g1: float) -> dict:
    g = np.asarray(g, float)
    m = (g >= g0 - 1e-12) & (g <= g1 + 1e-9)
    syy_m = np.asarray(syy, float)[m]
    out = {"window": [g0, g1], "samples": int(m.sum())}
    out["mu_star"] = describe(np.asarray(tau, float)[m] / syy_m)
    out["tau_over_P0"] = describe(np.asarray(tau, float)[m] / P0)
    for name, v in (("syy_over_P0", syy), ("sxx_over_P0", sxx), ("szz_over_P0", szz)):
        out[name] = describe(np.asarray(v, float)[m] / P0)
    out["phi"] = describe(np.asarray(phi, float)[m])
    out["Z"] = describe(np.asarray(z, float)[m])
    out["Z_nr"] = describe(np.asarray(z_nr, float)[m])
    return out


# ------------------------------------------------------------------------------------------- YADE side
def yade_probe(exe: str, out: Path, nice: int) -> dict:
    path = out / "yade_probe.json"
    cmd = nice_prefix(nice) + [exe, "-n", "-x", "-j1", str(YADE_SCRIPT), "MODE=probe", f"OUT={path}"]
    r = subprocess.run(cmd, env=dict(os.environ, **ONE_CORE), capture_output=True, text=True, cwd=out, timeout=600)
    (out / "yade_probe.log").write_text(r.stdout + r.stderr)
    if not path.exists():
        return {"fv_ok": False, "error": f"probe failed (exit {r.returncode}), see {out / 'yade_probe.log'}"}
    return json.loads(path.read_text())


def nice_prefix(nice: int) -> list[str]:
    return ["nice", "-n", str(nice)] if nice and shutil.which("nice") else []


def run_yade(exe: str, gas: dict, a, out: Path) -> dict:
    """One yade process: compression, then one shear per I from the compressed state. {I: result}."""
    prefix = out / f"yade_N{gas['n']}"
    args = [f"GAS={gas['path']}", f"OUT={prefix}", "INERTIAL=" + ",".join(repr(i) for i in a.inertial),
            f"GAMMA={a.gamma}", f"KAPPA={a.kappa}", f"EN={a.en}", f"MU={MU}", f"RHO={RHO}", f"P0={P0}",
            f"LATERAL={a.lateral}", f"DG={DG}", f"DT_FACTOR={a.dt_factor}", "SAVE=1"]
    cmd = nice_prefix(a.nice) + [exe, "-n", "-x", "-j1", str(YADE_SCRIPT)] + args
    log = out / f"yade_N{gas['n']}.log"
    if not a.resume_yade:   # resumed: yade_shear3d.py keeps finished shears and goes on from the checkpoints
        for old in [*out.glob(f"{prefix.name}_*.json"), *out.glob(f"{prefix.name}_*.yade.gz")]:
            old.unlink()        # never read a previous run's results or checkpoints
    print(f"[yade N={gas['n']}] {' '.join(cmd)}\n            log: {log}", flush=True)
    t0 = time.time()
    with open(log, "a" if a.resume_yade else "w") as f:
        try:
            r = subprocess.run(cmd, env=dict(os.environ, **ONE_CORE), stdout=f, stderr=subprocess.STDOUT, cwd=out,
                               timeout=a.timeout or None)
            rc = r.returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    print(f"[yade N={gas['n']}] done in {time.time() - t0:.0f} s (exit {rc})", flush=True)
    return read_yade(prefix, a, rc, log)


def yade_from(folder: Path, gas: dict, a) -> dict:
    """YADE results written by an earlier run of this script in folder, for the same gas (byte-identical file)."""
    n = gas["n"]
    old = folder / Path(gas["path"]).name
    if not old.exists() or old.read_bytes() != Path(gas["path"]).read_bytes():
        msg = f"--yade-from {folder}: no gas file {old.name} identical to this run's"
        return {i: {"status": "failed", "message": msg} for i in a.inertial}
    print(f"[yade N={n}] results read from {folder} (not run)", flush=True)
    return read_yade(folder / f"yade_N{n}", a, "not run", folder / f"yade_N{n}.log")


def read_yade(prefix: Path, a, rc, log: Path) -> dict:
    """The results of one yade process (prefix_compression.json, prefix_I<I>.json): {I: result}."""
    res = {}
    comp_path = Path(f"{prefix}_compression.json")
    comp = json.loads(comp_path.read_text())["compression"] if comp_path.exists() else None
    for inertial in a.inertial:
        p = Path(f"{prefix}_I{inertial:g}.json")
        if not p.exists():
            tail = "\n".join(log.read_text().splitlines()[-8:]) if log.exists() else f"(no {log})"
            res[inertial] = {"status": "failed", "message": f"yade exit {rc}, no {p.name}; log tail:\n{tail}"}
            continue
        d = json.loads(p.read_text())
        s = d["summary"]
        ser = d["series"]
        col = {k: np.array([row.get(k, math.nan) for row in ser], float)
               for k in ("gamma", "sxx", "syy", "szz", "sxy", "phi", "Z", "Z_nr")}
        g1 = s["gamma_end"]
        st = window_stats(col["gamma"], -col["sxy"], col["syy"], col["sxx"], col["szz"], col["phi"], col["Z"],
                          col["Z_nr"], a.avg_from * a.gamma, g1)
        res[inertial] = {"status": "completed", "stats": st, "gamma_end": g1, "steps": s["steps"], "dt": s["dt"],
                         "wall_per_unit_strain_s": s["wall_per_unit_strain_no_sampling_s"],
                         "wall_per_unit_strain_with_sampling_s": s["wall_per_unit_strain_s"],
                         "cpu_per_unit_strain_s": s.get("cpu_per_unit_strain_no_sampling_s")
                         or monitored_cpu_per_unit_strain(prefix.parent, inertial, s),
                         "python_control_s": s["python_control_s"], "python_sampling_s": s["python_sampling_s"],
                         "us_per_step_particle": s["us_per_step_particle"], "kn_over_p_d": s["kn_over_p_d"],
                         "gdot": s["gdot"], "compression": comp, "file": str(p)}
    return res


def monitored_cpu_per_unit_strain(folder: Path, inertial: float, s: dict) -> float | None:
    """CPU s per unit strain of a YADE shear stage from folder/cpu_monitor.tsv, for results written before
    yade_shear3d.py recorded its own CPU time: a monitor that read the yade process's utime + stime from
    /proc every 30 s beside the last line of its log (docs/yade-3d.md). The stage runs from the first sample
    whose log line shows the shear at gamma = 0.000 (or later) to the last sample before the stage's summary
    line; its CPU time is extrapolated over the unsampled ends at the stage's mean CPU rate (an error of
    about 30 s of CPU over hours), minus the Python sampling time."""
    path = folder / "cpu_monitor.tsv"
    if not path.exists():
        return None
    tag = f"I={inertial:g} shear gamma="
    rows = []
    for line in path.read_text().splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) == 3 and tag in parts[2]:
            g = float(parts[2].split(tag)[1].split()[0])
            rows.append((float(parts[0]), float(parts[1]), g))
    if len(rows) < 2 or rows[-1][2] <= rows[0][2]:
        return None
    (_, c0, g0), (_, c1, g1) = rows[0], rows[-1]
    per_strain = (c1 - c0) / (g1 - g0)       # CPU s per unit strain inside the sampled part of the stage
    return per_strain - s["python_sampling_s"] / s["gamma_end"]


# ------------------------------------------------------------------------------------------- cdsim side
def controls(kind: str, a, gdot: float = 0.0) -> dict:
    stress = {"stress": P0}
    fixed = {"strain_rate": 0.0}
    if kind == "compress":
        return {"xx": stress, "yy": stress, "zz": stress, "xy": fixed, "xz": fixed, "yz": fixed}
    lat = stress if a.lateral == "stress" else fixed
    return {"xx": lat, "yy": stress, "zz": lat, "xy": {"strain_rate": gdot}, "xz": fixed, "yz": fixed}


def common_case(a, seed: int) -> dict:
    return {
        "simulation": {"dimension": 3, "seed": seed, "dt": a.cdsim_dt},
        "contact": {"friction": MU, "restitution_normal": a.en},
        "solver": {"criterion": a.cdsim_criterion, "tolerance": a.cdsim_tol, "max_iterations": a.cdsim_max_iter,
                   "acceleration": a.cdsim_acceleration, "threads": 1},
    }


def write_cases(gas: dict, a, out: Path) -> tuple[Path, dict]:
    import tomli_w

    n = gas["n"]
    comp = common_case(a, gas["seed"])
    comp["particles"] = {"count": n, "density": RHO,
                         "radius": {"distribution": "uniform", "min": R_MIN, "max": R_MAX}}
    comp["cell"] = {"packing_fraction": gas["phi0"]}
    comp["output"] = {"log_every": 10, "checkpoint_every": 0}
    comp["stages"] = [{"name": "compress", "until": {"equilibrium": True, "max_time": 2.0},
                       "control": controls("compress", a)}]
    cpath = out / f"cdsim_N{n}_compress.toml"
    cpath.write_bytes(b"# written by scripts/yade_compare.py: isotropic compression of cdsim's 3D gas\n"
                      + tomli_w.dumps(comp).encode())
    shear = {}
    for inertial in a.inertial:
        gdot = inertial / (gas["d_mean"] * math.sqrt(RHO / P0))
        c = common_case(a, gas["seed"])
        c["particles"] = {"from": str((out / f"cdsim_N{n}_compress" / "checkpoint.h5").resolve()), "density": RHO}
        log_every = max(1, int(round(DG / (gdot * a.cdsim_dt))))
        c["output"] = {"log_every": log_every, "checkpoint_every": 0, "snapshot_every_strain": SNAP_DG}
        c["stages"] = [{"name": "shear", "until": {"strain_xy": a.gamma}, "control": controls("shear", a, gdot)}]
        p = out / f"cdsim_N{n}_I{inertial:g}.toml"
        p.write_bytes(f"# written by scripts/yade_compare.py: simple shear at I = {inertial:g} "
                      f"(gdot = {gdot:.6g} 1/s), lateral = {a.lateral}\n".encode() + tomli_w.dumps(c).encode())
        shear[inertial] = (p, gdot)
    return cpath, shear


def cdsim_run(case: Path, run_dir: Path, nice: int, timeout: float | None,
              reuse: bool = False) -> tuple[int | str, str]:
    """`cdsim run CASE -o DIR`: --overwrite, or with reuse --resume (a finished run of the same case is kept as
    it is, an unfinished one continued, a different case refused)."""
    cmd = nice_prefix(nice) + [sys.executable, "-m", "cdsim", "run", str(case), "-o", str(run_dir),
                               "--resume" if reuse else "--overwrite", "--quiet"]
    print(f"[cdsim] {' '.join(cmd)}", flush=True)
    try:
        r = subprocess.run(cmd, env=dict(os.environ, **ONE_CORE), capture_output=True, text=True, cwd=ROOT,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", f"cdsim run {case} ran past {timeout} s"
    return r.returncode, (r.stdout + r.stderr).strip()


def same_gas(run_dir: Path, gas: dict) -> dict:
    """cdsim's step-0 snapshot against the gas file given to YADE."""
    from cdsim.io.snapshots import read_snapshots

    f0 = read_snapshots(run_dir)[0]
    order = np.argsort(f0["id"])
    x, r = f0["position"][order], f0["radius"][order]
    h = np.array(gas["h"])
    dx = x - gas["x"]
    ds = dx @ np.linalg.inv(h).T
    dx = (ds - np.round(ds)) @ h.T              # modulo the cell (both are wrapped, but to be safe)
    out = {"max_dx_over_d": float(np.abs(dx).max() / gas["d_mean"]), "max_dr": float(np.abs(r - gas["radius"]).max()),
           "max_dh": float(np.abs(np.array(f0["h"]) - h).max())}
    out["same"] = out["max_dx_over_d"] < 1e-9 and out["max_dr"] < 1e-15 and out["max_dh"] < 1e-15
    return out


def z_no_rattlers(run_dir: Path, log) -> tuple[np.ndarray, np.ndarray]:
    """(gamma, Z_nr) of every snapshot of a shear run (gamma from the log's stage_strain_xy by step)."""
    from cdsim.io.snapshots import read_snapshots
    from cdsim.post.analyze import coordination, ids_to_index

    g, z = [], []
    steps, gam = log["step"].to_numpy(float), log["stage_strain_xy"].to_numpy(float)
    for fr in read_snapshots(run_dir):
        fn = np.asarray(fr["normal_force"], float)
        pi, pj = np.asarray(fr["particle_i"]), np.asarray(fr["particle_j"])
        keep = (fn > 0) & (pi >= 0)
        n = len(fr["id"])
        c = coordination(n, ids_to_index(fr["id"], pi[keep]), ids_to_index(fr["id"], pj[keep]))
        g.append(float(np.interp(fr["step"], np.r_[0.0, steps], np.r_[0.0, gam])))
        z.append(c["z_no_rattlers"])
    return np.array(g), np.array(z)


def run_cdsim(gas: dict, a, out: Path) -> dict:
    import pandas as pd

    n = gas["n"]
    cpath, shear = write_cases(gas, a, out)
    cdir = out / f"cdsim_N{n}_compress"
    t0 = time.time()
    rc, msg = cdsim_run(cpath, cdir, a.nice, a.timeout or None, a.reuse_cdsim)
    if rc not in (0, 3):
        why = ("cdsim does not run dimension = 3 yet" if rc == 2 and "dimension" in msg
               else f"cdsim run failed (exit {rc})")
        text = f"{why}: " + " / ".join(msg.splitlines()[-4:])
        print(f"[cdsim N={n}] SKIPPED: {text}\n            cases written: {cpath.name}, "
              + ", ".join(p.name for p, _ in shear.values()), flush=True)
        return {inertial: {"status": "skipped", "message": text} for inertial in a.inertial}
    print(f"[cdsim N={n}] compression done in {time.time() - t0:.0f} s (exit {rc})", flush=True)
    comp_summary = json.loads((cdir / "summary.json").read_text())
    try:
        gas_check = same_gas(cdir, gas)
    except Exception as e:  # noqa: BLE001 - a diagnostic only
        gas_check = {"same": False, "error": f"{type(e).__name__}: {e}"}
    if not gas_check.get("same"):
        print(f"[cdsim N={n}] WARNING: cdsim's initial gas differs from the YADE gas file: {gas_check}", flush=True)
    clog = pd.read_csv(cdir / "log.csv")
    comp = {"equilibrium": comp_summary["stages"][0]["end_reason"] == "equilibrium",
            "steps": comp_summary["stages"][0]["steps"], "phi": float(clog.packing_fraction.iloc[-1]),
            "Z": float(clog.coordination.iloc[-1]), "simulation_s": comp_summary["timings"]["simulation_s"],
            "same_gas": gas_check}
    res = {}
    for inertial, (case, gdot) in shear.items():
        rdir = out / f"cdsim_N{n}_I{inertial:g}"
        rc, msg = cdsim_run(case, rdir, a.nice, a.timeout or None, a.reuse_cdsim)
        if rc != 0 or not (rdir / "log.csv").exists():
            last = msg.splitlines()[-1] if msg else ""
            res[inertial] = {"status": "failed", "message": f"cdsim run exit {rc}: {last}"}
            print(f"[cdsim N={n} I={inertial:g}] FAILED: {res[inertial]['message']}", flush=True)
            continue
        summ = json.loads((rdir / "summary.json").read_text())
        log = pd.read_csv(rdir / "log.csv")
        log = log[log.stage_index == 0]
        g1 = float(log.stage_strain_xy.iloc[-1])
        g0 = a.avg_from * a.gamma
        # resample on the DG grid: the first row at or after each grid point
        w = log[(log.stage_strain_xy >= g0 - 1e-12) & (log.stage_strain_xy <= g1 + 1e-9)]
        grid = np.arange(g0, g1 + 1e-9, DG)
        idx = np.unique(np.searchsorted(w.stage_strain_xy.to_numpy(), grid))
        w = w.iloc[idx[idx < len(w)]]
        zg, znr = z_no_rattlers(rdir, log)
        znr_on_w = np.full(len(w), math.nan)
        # Z without rattlers only exists at snapshots: statistics over the snapshots inside the window
        st = window_stats(w.stage_strain_xy, -w.stress_xy, w.stress_yy, w.stress_xx, w.stress_zz,
                          w.packing_fraction, w.coordination, znr_on_w, g0, g1)
        st["Z_nr"] = describe(znr[(zg >= g0 - 1e-12) & (zg <= g1 + 1e-9)])
        sim_s = float(summ["timings"]["simulation_s"])
        cpu_s = summ["timings"].get("simulation_cpu_s")
        res[inertial] = {"status": "completed", "stats": st, "gamma_end": g1, "steps": int(summ["stages"][0]["steps"]),
                         "dt": a.cdsim_dt, "wall_per_unit_strain_s": sim_s / g1, "jit_s": summ["timings"]["jit_s"],
                         "cpu_per_unit_strain_s": None if cpu_s is None else float(cpu_s) / g1,
                         "iterations_mean": float(log.iterations.mean()),
                         "unconverged_steps": int(log.unconverged_steps.sum()) if "unconverged_steps" in log else None,
                         "gdot": gdot, "compression": comp, "run_dir": str(rdir)}
        print(f"[cdsim N={n} I={inertial:g}] mu*={st['mu_star']['mean']:.4f} phi={st['phi']['mean']:.4f} "
              f"Z={st['Z']['mean']:.3f} {sim_s / g1:.1f} s per unit strain", flush=True)
    return res


# ------------------------------------------------------------------------------------------- table
def fmt(s: dict, digits: int) -> str:
    if not s or not s.get("n"):
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f} ({s['sem']:.{digits}f})"


def checks_for(r: dict, gamma: float) -> dict:
    """The controller holds sigma_yy (window mean within 1 % of P0, or 3 standard errors when those are larger),
    the shear stress resists the shear (tau = -sigma_xy > 0), the strain was reached, the compression ended
    at equilibrium."""
    st = r["stats"]
    syy = st["syy_over_P0"]
    comp = r.get("compression") or {}
    return {"sigma_yy_held": abs(syy["mean"] - 1.0) <= max(0.01, 3 * syy["sem"]),
            "shear_stress_positive": st["mu_star"]["mean"] > 0,
            "reached_gamma": r["gamma_end"] >= 0.999 * gamma,
            "compression_equilibrium": bool(comp.get("equilibrium"))}


def table(rows: list[dict], a) -> str:
    head = ("| N | I | code | mu* | phi | Z | Z no rattlers | sigma_yy/P0 | wall s per unit strain | CPU s per unit "
            "strain | steps per unit strain | time ratio YADE/cdsim, wall | CPU |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        for code in ("cdsim", "yade"):
            r = row[code]
            if r.get("status") != "completed":
                first = r["message"].splitlines()[0] if r.get("message") else ""
                lines.append(f"| {row['N']} | {row['I']:g} | {code} | {r.get('status', '–')}: {first} "
                             "|  |  |  |  |  |  |  |  |  |")
                continue
            st = r["stats"]
            ratio, cpu_ratio, cpu = row.get("time_ratio"), row.get("cpu_ratio"), r.get("cpu_per_unit_strain_s")
            lines.append(
                f"| {row['N']} | {row['I']:g} | {code} | {fmt(st['mu_star'], 4)} | {fmt(st['phi'], 4)} | "
                f"{fmt(st['Z'], 3)} | {fmt(st['Z_nr'], 3)} | {fmt(st['syy_over_P0'], 4)} | "
                f"{r['wall_per_unit_strain_s']:.1f} | {'–' if cpu is None else f'{cpu:.1f}'} | "
                f"{r['steps'] / r['gamma_end']:.0f} | "
                f"{'' if ratio is None or code == 'cdsim' else f'{ratio:.2f}'} | "
                f"{'' if cpu_ratio is None or code == 'cdsim' else f'{cpu_ratio:.2f}'} |")
    foot = (f"\nmean ± std (block-averaged standard error of the mean) over gamma in [{a.avg_from * a.gamma:g}, "
            f"{a.gamma:g}], samples every {DG} strain (cdsim Z without rattlers: snapshots every {SNAP_DG}). "
            "mu* = tau/sigma_yy per sample, tau = -sigma_xy with compression-positive stress. Z = 2 Nc/N over the "
            "force-bearing contacts, all grains. Lateral stresses: "
            + ("sigma_xx = sigma_zz = P0 held by stress control" if a.lateral == "stress" else "h_xx, h_zz fixed")
            + f". One core each. YADE: FrictViscoMat, kn/(P0 <d>) = {a.kappa:g}, e_n = {a.en}, "
            f"dt = {a.dt_factor} PWaveTimeStep; time without the Python sampling. cdsim: dt = {a.cdsim_dt:g} s, "
            f"criterion {a.cdsim_criterion}, tolerance {a.cdsim_tol:g}, acceleration {a.cdsim_acceleration}; "
            "time = timings.simulation_s (CPU: "
            "timings.simulation_cpu_s). CPU time is "
            "the process's own (YADE: time.process_time() of the shear stage, or the /proc monitor of "
            "cpu_monitor.tsv for earlier results); on a shared machine wall time also counts what other jobs take.")
    return "\n".join(lines) + "\n" + foot + "\n"


def csv_rows(rows: list[dict]) -> list[dict]:
    out = []
    for row in rows:
        for code in ("cdsim", "yade"):
            r = row[code]
            d = {"N": row["N"], "I": row["I"], "code": code, "status": r.get("status"), "message": r.get("message", "")}
            if r.get("status") == "completed":
                for k in ("mu_star", "phi", "Z", "Z_nr", "syy_over_P0", "sxx_over_P0", "szz_over_P0", "tau_over_P0"):
                    for q in ("mean", "std", "sem", "n"):
                        d[f"{k}_{q}"] = r["stats"][k][q]
                d.update(gamma_end=r["gamma_end"], steps=r["steps"], dt=r["dt"], gdot=r["gdot"],
                         wall_per_unit_strain_s=r["wall_per_unit_strain_s"],
                         wall_per_unit_strain_with_sampling_s=r.get("wall_per_unit_strain_with_sampling_s"),
                         cpu_per_unit_strain_s=r.get("cpu_per_unit_strain_s"),
                         time_ratio_yade_over_cdsim=row.get("time_ratio"),
                         cpu_ratio_yade_over_cdsim=row.get("cpu_ratio"))
            out.append(d)
    return out


def json_clean(o):
    if isinstance(o, dict):
        return {str(k): json_clean(v) for k, v in o.items() if k not in ("x", "radius")}
    if isinstance(o, (list, tuple)):
        return [json_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return json_clean(o.tolist())
    return o


# ------------------------------------------------------------------------------------------- main
def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="see the module docstring (python -c 'help()' or the file) for the details")
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 8000], help="grain counts (default 1000 8000)")
    ap.add_argument("--inertial", type=float, nargs="+", default=[1e-3, 1e-2], help="inertial numbers of the shear")
    ap.add_argument("--gamma", type=float, default=1.0, help="shear strain of the shear stage (default 1)")
    ap.add_argument("--avg-from", type=float, default=0.5, help="average over gamma in [avg_from*gamma, gamma]")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "yade_compare", help="output folder")
    ap.add_argument("--quick", action="store_true", help="smoke test: N = 200, gamma = 0.3")
    ap.add_argument("--skip-cdsim", action="store_true")
    ap.add_argument("--skip-yade", action="store_true")
    ap.add_argument("--reuse-cdsim", action="store_true",
                    help="keep cdsim runs already finished in --out for the same case (cdsim run --resume)")
    ap.add_argument("--yade-from", type=Path, default=None,
                    help="read the YADE results of an earlier run of this script from this folder instead of running "
                         "YADE (its gas file must be byte-identical to this run's)")
    ap.add_argument("--resume-yade", action="store_true",
                    help="go on from the checkpoints of a killed YADE run in --out (the compressed scene and the "
                         "shear's last checkpoint, written every 10 minutes) instead of starting afresh")
    ap.add_argument("--no-install", action="store_true", help="do not apt-get install yade when it is missing")
    ap.add_argument("--no-probe", action="store_true", help="skip the two-sphere image-velocity probe")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--phi0", type=float, default=0.3, help="packing fraction of the initial gas")
    ap.add_argument("--lateral", choices=("stress", "fixed"), default="stress",
                    help="sigma_xx, sigma_zz held at P0 (stress, default) or h_xx, h_zz fixed, in both codes")
    ap.add_argument("--kappa", type=float, default=1e4, help="YADE stiffness level kn/(P0 <d>)")
    ap.add_argument("--en", type=float, default=0.1, help="normal restitution (cdsim e_n; YADE dashpot)")
    ap.add_argument("--dt-factor", type=float, default=0.4, help="YADE dt / PWaveTimeStep")
    ap.add_argument("--cdsim-dt", type=float, default=1e-4, help="cdsim time step [s] (about 0.1 <d> sqrt(rho/P0))")
    ap.add_argument("--cdsim-tol", type=float, default=1e-3, help="cdsim solver.tolerance")
    ap.add_argument("--cdsim-criterion", default="quad", help="cdsim solver.criterion (default quad)")
    ap.add_argument("--cdsim-max-iter", type=int, default=1000, help="cdsim solver.max_iterations")
    ap.add_argument("--cdsim-acceleration", choices=("none", "anderson"), default="none",
                    help="cdsim solver.acceleration (both stages)")
    ap.add_argument("--nice", type=int, default=0, help="run both codes under nice -n NICE")
    ap.add_argument("--timeout", type=float, default=0, help="seconds per yade / cdsim process (0: none)")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.gamma = [200], 0.3
    return a


def main(argv=None) -> int:
    a = parse(argv)
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    meta = {"command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": {"platform": platform.platform(),
                                                                         "cpus": os.cpu_count()},
            "problem": {"r_min": R_MIN, "r_max": R_MAX, "rho": RHO, "mu": MU, "P0": P0, "e_n": a.en,
                        "lateral": a.lateral, "gamma": a.gamma, "avg_from": a.avg_from, "phi0": a.phi0,
                        "seed": a.seed, "kappa_yade": a.kappa}}
    meta["cdsim"] = cdsim_version()
    exe = None
    if not a.skip_yade and a.yade_from is None:
        try:
            exe, t_inst = ensure_yade(not a.no_install)
        except NoYade as e:
            print(f"error: YADE is needed for the comparison: {e}", file=sys.stderr)
            return 3
        meta["yade"] = {"path": exe, "version": yade_version(exe), "install_s": t_inst}
        print(f"YADE: {meta['yade']['version']} ({exe})" + (f", installed in {t_inst:.0f} s" if t_inst else ""))
        if not a.no_probe:
            pr = yade_probe(exe, out, a.nice)
            meta["probe"] = pr
            fv = pr.get("fv", {})
            print("probe (two spheres, velGrad shear): FrictVisco v_t ratio across the boundary "
                  f"{fv.get('across_boundary', {}).get('ratio', math.nan):.4f}, inside "
                  f"{fv.get('inside', {}).get('ratio', math.nan):.4f}, tau > 0: {fv.get('tau_sign_ok')}; ViscEl across "
                  f"{pr.get('viscel', {}).get('across_boundary', {}).get('ratio', math.nan):.2f} "
                  f"({'bug seen' if pr.get('viscel_boundary_bug_seen') else 'no bug'}) -> "
                  f"{'OK' if pr.get('fv_ok') else 'FAILED'}", flush=True)
            if not pr.get("fv_ok"):
                print("error: the YADE image-velocity probe failed: YADE results would be wrong; not running YADE",
                      file=sys.stderr)
                exe = None
    rows = []
    ok = True
    for n in a.n:
        gas = make_gas(n, a.seed, a.phi0, out / f"gas_N{n}_seed{a.seed}.txt")
        print(f"gas N={n}: {gas['path']} (<d> = {gas['d_mean'] * 1e3:.4f} mm, phi0 = {a.phi0})", flush=True)
        skipped = {"status": "skipped", "message": "not run"}
        if a.yade_from is not None:
            ys = yade_from(a.yade_from.resolve(), gas, a)
        else:
            why = "--skip-yade" if a.skip_yade else "YADE unavailable or probe failed"
            ys = run_yade(exe, gas, a, out) if exe else {i: dict(skipped, message=why) for i in a.inertial}
        cs = run_cdsim(gas, a, out) if not a.skip_cdsim else {i: dict(skipped, message="--skip-cdsim")
                                                              for i in a.inertial}
        for inertial in a.inertial:
            row = {"N": n, "I": inertial, "yade": ys[inertial], "cdsim": cs[inertial]}
            for code in ("yade", "cdsim"):
                r = row[code]
                if r.get("status") == "completed":
                    r["checks"] = checks_for(r, a.gamma)
                    ok = ok and all(r["checks"].values())
                elif r.get("status") == "failed":
                    ok = False
            if ys[inertial].get("status") == "completed" and cs[inertial].get("status") == "completed":
                row["time_ratio"] = ys[inertial]["wall_per_unit_strain_s"] / cs[inertial]["wall_per_unit_strain_s"]
                cy, cc = ys[inertial].get("cpu_per_unit_strain_s"), cs[inertial].get("cpu_per_unit_strain_s")
                row["cpu_ratio"] = cy / cc if cy and cc else None
            rows.append(row)
    md = table(rows, a)
    print("\n" + md)
    for row in rows:
        for code in ("yade", "cdsim"):
            if "checks" in row[code]:
                bad = [k for k, v in row[code]["checks"].items() if not v]
                print(f"checks {code} N={row['N']} I={row['I']:g}: " + ("all passed" if not bad else
                                                                          "FAILED " + ", ".join(bad)))
    (out / "results.md").write_text(md)
    import csv

    crow = csv_rows(rows)
    keys = list(dict.fromkeys(k for r in crow for k in r))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(crow)
    (out / "results.json").write_text(json.dumps(json_clean({"meta": meta, "rows": rows}), indent=1))
    print(f"wrote {out / 'results.md'}, results.csv, results.json")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
