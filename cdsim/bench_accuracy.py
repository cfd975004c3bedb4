"""``cdsim bench accuracy``: reproduce published granular physics and analytic results (docs/accuracy.md).

    cdsim bench accuracy [--quick] [--out DIR] [--only CASE ...]

Cases, 2D (bidisperse disks):
  jam_frictionless  packing fraction and isostatic coordination of frictionless bidisperse disks
                    (size ratio 1.4, 50:50) after a stress-controlled isotropic compression
  jam_frictional    the same protocol with mu = 0.5
  force_tail        exponential tail of P(f/<f>) above the mean in the frictional jammed packing
  shear_*           steady simple shear at constant normal stress, I ~ 1e-3: mu* = tau/sigma_n, (q/p)*,
                    packing fraction and coordination, error bars from block averages of the steady part
  mu_of_I           mu* and the packing fraction at four or more inertial numbers in 1e-3 .. 1e-1,
                    fitted to mu* = mu_min + b I and phi = phi_max - a I (da Cruz et al. 2005)
  analytic          binary collisions, stick/slip threshold, rolling 2/3 v0, Newton's cradle under CD,
                    force transmission through a chain against the iteration count
Cases, 3D (spheres, P0 = 10 kPa, dt = 1e-4 s ~ 0.1 t_i):
  analytic3d        sphere collisions through the whole step: head-on (e_n = 0, 0.5, 1) and oblique with spins
                    (the analytic impulse, momentum and angular momentum), stick/slip at mu N in an arbitrary
                    tangential direction, rolling at 5/7 v0
  jam3d_frictionless  monodisperse frictionless spheres compressed from a gas by stress control of all six
                    components: packing fraction (0.639, Agnolin & Roux 2007), z = 6 without rattlers (< 4
                    contacts, iteratively), p0 -> 10 p0, crystalline fraction (q6 bonds: an ordered packing is
                    no random close packing)
  shear3d_*         simple shear in the xy plane at constant sigma_yy, I = 1e-3, xx and zz at fixed length:
                    mu = 0 monodisperse (mu* ~ 0.10, phi ~ phi_J: Peyneau & Roux 2008), mu = 0.5 radii uniform in
                    [0.8, 1.2] mm (mu* 0.35-0.40, phi_c 0.58-0.60), (q/p)*, z with and without rattlers
  jam3d_study, shear3d_study  opt-in (--only), not judged: phi_J against N and the compression rate, and the
                    frictionless mu*, phi against I (why the 3D frictionless rows differ from their I -> 0,
                    N -> inf references; docs/accuracy.md)
Writes accuracy.md, accuracy.csv and figures into --out (default runs/bench_accuracy).

The p -> 0 extrapolation of the jamming values: soft-grain codes reach the jamming point only as p -> 0
(their packing fraction grows with the overlaps). CD grains are rigid: overlaps stay near the solver's
overlap pull-back level (1e-4 diameters, half the allowance at tolerance 1e-4) at any pressure, so packing
fraction and coordination are independent of p up to z * 1e-4 ~ 4e-4 in packing fraction. The harness checks
this instead of extrapolating: the packing is compressed to p0, then to 10 p0, and the change is reported.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

P0 = 1.0e4
RHO = 2600.0


@dataclass
class Check:
    case: str
    quantity: str
    value: float
    error: float
    reference: str
    low: float
    high: float
    confidence: str
    source: str
    passed: bool | None
    note: str = ""


# --------------------------------------------------------------------------- sizes
SIZES = {
    "quick": dict(n_jam=256, n_shear=256, shear_strain=1.2, shear_skip=0.4, n_mui=200, mui_strain=0.8,
                  mui_skip=0.3, mui_I=(2e-3, 1e-2, 3e-2, 1e-1), shear_tol=1e-3, judge_statistics=False,
                  n_pareto=100, pareto_strain=0.05, pareto_skip=0.01, pareto_tols=(1e-2, 1e-3, 1e-4),
                  pareto_dts=(1e-4, 2e-4), n_jam3d=200, n_shear3d=200, shear3d_strain=0.8, shear3d_skip=0.3,
                  jam3d_study=((200, (1,), ("auto", 1.0)),),
                  shear3d_study=dict(n=200, strain=0.5, skip=0.2, points=((0.0, (1e-2, 1e-3)),))),
    "full": dict(n_jam=1024, n_shear=500, shear_strain=4.0, shear_skip=1.0, n_mui=400, mui_strain=3.0,
                 mui_skip=1.0, mui_I=(1e-3, 3e-3, 1e-2, 3e-2, 1e-1), shear_tol=1e-3, judge_statistics=True,
                 n_pareto=150, pareto_strain=0.2, pareto_skip=0.02, pareto_tols=(1e-2, 1e-3, 1e-4, 1e-5, 1e-6),
                 pareto_dts=(5e-5, 1e-4, 2e-4), n_jam3d=1000, n_shear3d=1000, shear3d_strain=3.0, shear3d_skip=1.0,
                 jam3d_study=((200, (1, 2, 3), ("auto", 10.0, 1.0, 0.3)), (500, (1, 2, 3), ("auto",)),
                              (500, (1,), (1.0,)), (1000, (1, 2, 3), ("auto",)), (1000, (1,), (1.0,)),
                              (2000, (1,), ("auto",))),
                 shear3d_study=dict(n=500, strain=1.5, skip=0.5, snapshot_every_strain=0.5,
                                    points=((0.0, (1e-2, 3e-3, 1e-3, 3e-4)),))),
}


def _case(n, radius, friction, stages, seed, dt=1e-4, tol=1e-4, phi0=0.6, log_every=10, snapshot_every=0,
          max_iterations=5000):
    return {
        "simulation": {"dimension": 2, "seed": seed, "dt": dt},
        "particles": {"count": n, "density": RHO, "radius": radius},
        "contact": {"friction": friction},
        "cell": {"packing_fraction": phi0},
        # reduction 0: the figures of docs/accuracy.md were measured without the reduction condition, which the
        # default ("auto") now takes in the compression stages; the shears are driven and take none either way
        "solver": {"tolerance": tol, "max_iterations": max_iterations, "reduction": 0.0},
        "output": {"log_every": log_every, "snapshot_every": snapshot_every},
        "stages": stages,
    }


BIDISPERSE = {"distribution": "bidisperse", "small": 1.0e-3, "large": 1.4e-3, "large_fraction": 0.5}
COMPRESS = {"name": "compress", "until": {"equilibrium": True, "max_time": 2.0},
            "control": {"xx": {"stress": P0}, "yy": {"stress": P0}, "xy": {"stress": 0.0}}}


def _iso(p, name, max_time=1.0):
    return {"name": name, "until": {"equilibrium": True, "max_time": max_time},
            "control": {"xx": {"stress": p}, "yy": {"stress": p}, "xy": {"stress": 0.0}}}


def _run(d: dict, out: Path, from_state: Path | None = None, reuse: bool = False):
    """Run the case dict d into out (replaced). reuse: keep a finished run of the very same case found there (the
    opt-in studies, so that a report can be redrawn without rerunning them)."""
    from cdsim.config import case_from_dict
    from cdsim.run import RunInputError, run_case, run_or_resume

    if from_state is not None:
        d = copy.deepcopy(d)
        d["particles"] = {"from": str(from_state)}
        d["cell"] = {k: v for k, v in d["cell"].items() if k not in ("packing_fraction", "h")}
    res = None
    if reuse:
        try:
            res = run_or_resume(case_from_dict(d), out)
        except RunInputError:
            res = None
    if res is None:
        res = run_case(case_from_dict(d), out, overwrite=True)
    import pandas as pd

    log = pd.read_csv(out / "log.csv")
    return res, log


def _last_frame(run_dir: Path) -> dict:
    from cdsim.io.snapshots import read_snapshots

    return read_snapshots(run_dir)[-1]


def _frame_coordination(frame: dict, min_contacts: int) -> dict:
    from cdsim.post.analyze import coordination, ids_to_index

    n = len(frame["id"])
    i = ids_to_index(frame["id"], frame["particle_i"])
    j = ids_to_index(frame["id"], frame["particle_j"])
    return coordination(n, i, j, min_contacts=min_contacts)


def _packing_fraction(frame: dict) -> float:
    """Solid volume over the cell volume: disks of unit thickness (pi r^2) in 2D, spheres (4/3 pi r^3) in 3D."""
    r = np.asarray(frame["radius"], float)
    solid = np.pi * np.sum(r ** 2) if np.asarray(frame["h"]).shape[0] == 2 else 4.0 / 3.0 * np.pi * np.sum(r ** 3)
    return float(solid / abs(np.linalg.det(frame["h"])))


def _block_mean(x: np.ndarray, nblocks: int = 8) -> tuple[float, float]:
    """Mean and its standard error from nblocks block averages (correlated time series)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < nblocks * 2:
        return float(np.mean(x)) if len(x) else math.nan, math.nan
    b = np.array([blk.mean() for blk in np.array_split(x, nblocks)])
    return float(x.mean()), float(b.std(ddof=1) / math.sqrt(nblocks))


def _judge(value, err, low, high) -> bool:
    """Pass when the value (with 2 standard errors) overlaps the published band."""
    e = 0.0 if not np.isfinite(err) else 2.0 * err
    return bool(value + e >= low and value - e <= high)


# --------------------------------------------------------------------------- jamming
def case_jamming(work: Path, size: dict, friction: float, seed: int = 101) -> tuple[list[Check], dict]:
    """Isotropic compression of a bidisperse gas to p0, then to 10 p0 (rigid grains: packing fraction and
    coordination must not depend on p). An unloading to p0/10 was tried and dropped: the unloaded packing
    creeps at the solver's noise level for thousands of steps before the equilibrium rule is met."""
    n = size["n_jam"]
    name = "jam_frictionless" if friction == 0 else "jam_frictional"
    # the 10 p0 stage has a fixed length: a frictionless packing at 10 p0 keeps a noise-level kinetic
    # energy at tolerance 1e-4 and does not meet the equilibrium rule's kinetic criterion (docs/accuracy.md)
    stages = [_iso(P0, "p0", 2.0),
              {"name": "10p0", "until": {"time": 0.03}, "control": copy.deepcopy(_iso(10 * P0, "x")["control"])}]
    d = _case(n, BIDISPERSE, friction, stages, seed, dt=1e-4, tol=1e-4, snapshot_every=0, max_iterations=20000)
    t0 = time.perf_counter()
    res, log = _run(d, work / name)
    wall = time.perf_counter() - t0
    from cdsim.io.snapshots import read_snapshots

    frames = read_snapshots(work / name)
    # snapshots: start, and the end of each stage
    ends = frames[1:]
    min_c = 3 if friction == 0 else 2  # a frictionless disk needs d+1 = 3 contacts to be stable
    phis = [_packing_fraction(f) for f in ends]
    coords = [_frame_coordination(f, min_c) for f in ends]
    phi = phis[0]
    spread = float(np.max(phis) - np.min(phis))
    zc = coords[0]
    checks = []
    if friction == 0:
        checks.append(Check(name, "packing fraction at jamming", phi, spread, "0.842 (N -> inf)", 0.830, 0.850,
                            "H/M", "O'Hern et al. PRE 68 011306 (2003)", abs(phi - 0.842) <= 0.012 + spread,
                            f"N = {n}; finite-N spread ~0.005; error column = spread over p0 and 10 p0"))
        checks.append(Check(name, "coordination, rattlers removed", zc["z_no_rattlers"], float(
            np.ptp([c["z_no_rattlers"] for c in coords])), "4 (isostatic, 2d)", 3.85, 4.10, "H",
            "O'Hern 2003; Agnolin & Roux 2007", 3.85 <= zc["z_no_rattlers"] <= 4.10,
            f"rattlers (< 3 contacts, iterative): {zc['rattler_fraction']:.1%}; isostatic periodic count "
            f"gives 4 - 2/N' = {4 - 2 / max(n - zc['n_rattlers'], 1):.4f}"))
    else:
        checks.append(Check(name, "packing fraction, mu = 0.5", phi, spread, "0.77-0.80 (high mu, soft DEM)",
                            0.77, 0.81, "L", "Papanikolaou et al. PRL 110 198002 (2013)",
                            0.77 <= phi <= 0.81, f"N = {n}; plausibility band"))
        checks.append(Check(name, "coordination, rattlers removed", zc["z_no_rattlers"], float(
            np.ptp([c["z_no_rattlers"] for c in coords])), "d+1 = 3 (mu -> inf) .. 4 (mu = 0)", 3.0, 3.6, "H/L",
            "Silbert, Soft Matter 6 2918 (2010); Henkes et al. EPL 90 14003 (2010)",
            3.0 <= zc["z_no_rattlers"] <= 3.6,
            f"rattlers (< 2 contacts): {zc['rattler_fraction']:.1%}; z with rattlers {zc['z']:.3f}"))
    checks.append(Check(name, "packing-fraction change from p0 to 10 p0", spread, math.nan,
                        "0 (rigid grains)", 0.0, 2e-3, "exact", "rigid-grain CD", spread <= 2e-3,
                        f"phi at p0 / 10p0: {', '.join(f'{x:.4f}' for x in phis)}"))
    info = {"name": name, "wall_s": wall, "phis": phis, "frame": ends[0], "run": str(work / name),
            "coordination": {k: v for k, v in zc.items() if not isinstance(v, np.ndarray)}}
    return checks, info


def case_force_tail(info: dict) -> list[Check]:
    from cdsim.post.analyze import force_tail_fit

    fit = force_tail_fit(info["frame"]["normal_force"])
    return [Check("force_tail", "beta in P(f) ~ exp(beta (1 - f/<f>)), f > <f>", fit["beta"], fit["beta_err"],
                  "1.2-1.8 (~1.4 in 2D CD)", 1.2, 1.8, "form H, beta M", "Radjai et al. PRL 77 274 (1996)",
                  _judge(fit["beta"], fit["beta_err"], 1.2, 1.8),
                  f"{fit['n_tail']} forces above the mean of {fit['n']} (mu = 0.5 packing at p0); "
                  f"histogram fit beta = {fit['beta_lsq']:.2f} +- {fit['beta_lsq_err']:.2f}")]


# --------------------------------------------------------------------------- shear
def inertial_rate(I: float, d_mean: float, p: float = P0) -> float:
    """Shear rate giving inertial number I = rate <d> sqrt(rho/p)."""
    return I / (d_mean * math.sqrt(RHO / p))


def prepared_packing(work: Path, n: int, friction: float, seed: int, radius=None) -> Path:
    """A jammed packing at p0 (stress-controlled compression of a gas at tol 1e-4), made once per
    (n, friction, seed) and reused: prepare once, shear many times."""
    radius = radius or BIDISPERSE
    name = f"prep_n{n}_mu{friction:g}_s{seed}"
    state = work / name / "checkpoint.h5"
    if not state.exists():
        d = _case(n, radius, friction, [copy.deepcopy(COMPRESS)], seed, dt=1e-4, tol=1e-4, max_iterations=20000)
        res, _ = _run(d, work / name)
        if res.exit_code != 0:
            raise RuntimeError(f"preparation {name} failed: {res.message}")
    return state


def shear_run(work: Path, name: str, n: int, friction: float, I: float, strain: float, tol: float, seed: int,
              radius=None, dt: float | None = None):
    radius = radius or BIDISPERSE
    d_mean = 2.0 * (radius["small"] + radius["large"]) / 2.0
    rate = inertial_rate(I, d_mean)
    if dt is None:
        # about 2000 steps per unit strain at I = 1e-3, fewer at larger I, never above 2e-4 s
        dt = min(2e-4, 1.0 / (rate * 1000.0))
    state = prepared_packing(work, n, friction, seed, radius)
    stages = [{"name": "shear", "until": {"strain_xy": strain},
               "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "xy": {"strain_rate": rate}}}]
    d = _case(n, radius, friction, stages, seed, dt=dt, tol=tol, log_every=5)
    t0 = time.perf_counter()
    res, log = _run(d, work / name, from_state=state)
    if res.exit_code != 0:
        raise RuntimeError(f"{name} failed: {res.message}")
    return res, log, time.perf_counter() - t0, rate


def steady(log, skip: float):
    s = log[log.stage == "shear"]
    return s[s.stage_strain_xy >= skip]


def shear_observables(s) -> dict:
    mu = -s.stress_xy / s.stress_yy
    out = {}
    for key, series in (("mu_star", mu), ("q_over_p", s.q_over_p), ("phi", s.packing_fraction),
                        ("z", s.coordination), ("sigma_yy", s.stress_yy), ("p", s.p)):
        out[key], out[key + "_err"] = _block_mean(series.to_numpy())
    out["max_overlap"] = float(s.max_overlap.max())
    out["residual"] = float(s.residual.mean())
    out["iterations"] = float(s.iterations.mean())
    return out


def case_shear(work: Path, size: dict, friction: float, seed: int = 201) -> tuple[list[Check], dict]:
    name = "shear_frictionless" if friction == 0 else "shear_frictional"
    res, log, wall, rate = shear_run(work, name, size["n_shear"], friction, 1e-3, size["shear_strain"],
                                     size["shear_tol"], seed)
    s = steady(log, size["shear_skip"])
    o = shear_observables(s)
    judge = size["judge_statistics"]
    note = f"N = {size['n_shear']}, I = 1e-3, steady part gamma >= {size['shear_skip']}; error = block-average SE"
    checks = []
    if friction == 0:
        checks.append(Check(name, "mu* = tau/sigma_n", o["mu_star"], o["mu_star_err"], "~0.1", 0.07, 0.13, "L",
                            "Azema, Radjai & Roux PRE 91 010202 (2015); Peyneau & Roux 2008 (3D)",
                            _judge(o["mu_star"], o["mu_star_err"], 0.07, 0.13) if judge else None, note))
        checks.append(Check(name, "packing fraction (no dilatancy: ~ phi_J)", o["phi"], o["phi_err"],
                            "~0.84 (= jamming)", 0.825, 0.85, "H (statement)", "Peyneau & Roux PRE 78 011307 (2008)",
                            _judge(o["phi"], o["phi_err"], 0.825, 0.85) if judge else None, note))
    else:
        checks.append(Check(name, "(q/p)* = sin phi*", o["q_over_p"], o["q_over_p_err"], "0.25-0.30", 0.25, 0.30,
                            "M/L", "Estrada, Taboada & Radjai PRE 78 021301 (2008)",
                            _judge(o["q_over_p"], o["q_over_p_err"], 0.25, 0.30) if judge else None,
                            note + f"; mu* = tau/sigma_n = {o['mu_star']:.3f} +- {o['mu_star_err']:.3f}"))
        checks.append(Check(name, "critical packing fraction", o["phi"], o["phi_err"], "0.80-0.82", 0.78, 0.82,
                            "M/L", "Estrada et al. 2008; Taboada et al. JGR 110 (2005)",
                            _judge(o["phi"], o["phi_err"], 0.78, 0.82) if judge else None, note))
        checks.append(Check(name, "coordination (rattlers included)", o["z"], o["z_err"], "3.0-3.4", 3.0, 3.4,
                            "M/L", "Estrada et al. 2008", _judge(o["z"], o["z_err"], 3.0, 3.4) if judge else None,
                            note + "; force-bearing contacts (f_n > 0) per grain, rattlers counted in N"))
        # the same network without its rattlers (< 2 force-bearing contacts, iteratively), from the final
        # snapshot: which of the two counts the published 3.0-3.4 is is not certain (docs/accuracy.md)
        zc = _frame_coordination(_last_frame(work / name), min_contacts=2)
        checks.append(Check(name, "coordination, rattlers removed (final state)", zc["z_no_rattlers"], math.nan,
                            "3.0-3.4", 3.0, 3.4, "M/L", "Estrada et al. 2008",
                            _judge(zc["z_no_rattlers"], 0.0, 3.0, 3.4) if judge else None,
                            f"rattlers (< 2 contacts, iterative): {100 * zc['rattler_fraction']:.1f}%; "
                            f"z with rattlers in this state {zc['z']:.3f}"))
    checks.append(Check(name, "imposed sigma_yy / target (steady mean)", o["sigma_yy"] / P0, o["sigma_yy_err"] / P0,
                        "1 (stress control)", 0.99, 1.01, "exact", "cell equation", _judge(
                            o["sigma_yy"] / P0, o["sigma_yy_err"] / P0, 0.99, 1.01), note))
    return checks, {"name": name, "log": log, "obs": o, "wall_s": wall, "rate": rate}


def case_mu_of_inertial(work: Path, size: dict, seed: int = 301) -> tuple[list[Check], dict]:
    mu_grain = 0.4  # da Cruz et al. 2005
    pts = []
    for k, I in enumerate(size["mui_I"]):
        res, log, wall, rate = shear_run(work, f"muI_{k}", size["n_mui"], mu_grain, I, size["mui_strain"],
                                         size["shear_tol"], seed)
        s = steady(log, size["mui_skip"])
        o = shear_observables(s)
        d_mean = 2.0 * 1.2e-3
        I_meas = rate * d_mean * np.sqrt(RHO / s.p.to_numpy()).mean()
        pts.append({"I_target": I, "I": float(I_meas), **o, "wall_s": wall})
    I = np.array([p["I"] for p in pts])
    mu = np.array([p["mu_star"] for p in pts])
    mue = np.array([max(p["mu_star_err"], 1e-4) for p in pts])
    phi = np.array([p["phi"] for p in pts])
    phe = np.array([max(p["phi_err"], 1e-5) for p in pts])
    sel = I <= 0.2

    def linfit(x, y, e):
        A = np.vstack([np.ones_like(x), x]).T / e[:, None]
        coef, *_ = np.linalg.lstsq(A, y / e, rcond=None)
        cov = np.linalg.inv(A.T @ A)
        return coef, np.sqrt(np.diag(cov))

    (mu_min, b), (mu_min_e, b_e) = linfit(I[sel], mu[sel], mue[sel])
    (phi_max, ma), (phi_max_e, a_e) = linfit(I[sel], phi[sel], phe[sel])
    a = -ma
    judge = size["judge_statistics"]
    note = f"mu = 0.4, N = {size['n_mui']}, {len(pts)} inertial numbers, weighted linear fits for I <= 0.2"
    checks = [
        Check("mu_of_I", "mu_min (mu* = mu_min + b I)", float(mu_min), float(mu_min_e), "~0.25", 0.21, 0.29, "M",
              "da Cruz et al. PRE 72 021309 (2005)", _judge(mu_min, mu_min_e, 0.21, 0.29) if judge else None, note),
        Check("mu_of_I", "b", float(b), float(b_e), "~1.1", 0.6, 1.6, "M", "da Cruz et al. 2005",
              _judge(b, b_e, 0.6, 1.6) if judge else None, note),
        Check("mu_of_I", "phi_max (phi = phi_max - a I)", float(phi_max), float(phi_max_e), "~0.81", 0.79, 0.83,
              "M", "da Cruz et al. 2005", _judge(phi_max, phi_max_e, 0.79, 0.83) if judge else None,
              note + "; bidisperse here, polydisperse there"),
        Check("mu_of_I", "a", float(a), float(a_e), "~0.3", 0.1, 0.6, "M", "da Cruz et al. 2005",
              _judge(a, a_e, 0.1, 0.6) if judge else None, note),
    ]
    return checks, {"points": pts, "fit": {"mu_min": mu_min, "b": b, "phi_max": phi_max, "a": a}}


# --------------------------------------------------------------------------- analytic
def analytic_checks() -> list[Check]:
    """Exact CD results computed with the real kernels (not re-implemented): each compared to its formula."""
    from cdsim import phases
    from cdsim.config import case_from_dict
    from cdsim.control import CellControl
    from cdsim.initial import state_from_arrays
    from cdsim.state import CellBody, Contacts
    from cdsim.step import Stepper

    checks = []

    def stepper(st, e_n=0.0, e_t=0.0, mu=0.0, dt=1e-3, rates=(0.0, 0.0, 0.0)):
        d = {"simulation": {"dimension": 2, "dt": dt},
             "particles": {"count": 2, "density": 1.0, "radius": {"distribution": "mono", "value": 0.5}},
             "contact": {"friction": mu, "restitution_normal": e_n, "restitution_tangential": e_t},
             "cell": {"h": st.h.tolist()}, "solver": {"tolerance": 1e-12, "max_iterations": 100000},
             "stages": [{"until": {"steps": 1}, "control": {"xx": {"strain_rate": rates[0]},
                                                             "yy": {"strain_rate": rates[1]},
                                                             "xy": {"strain_rate": rates[2]}}}]}
        case = case_from_dict(d)
        s = Stepper(case, st)
        s.set_stage(CellControl.from_stage(case.stages[0], 2, 1.0, 1e12), dt)
        return s

    # 1. binary head-on collisions, unequal masses, e_n in {0, 0.5, 1}
    for e in (0.0, 0.5, 1.0):
        st = state_from_arrays([[3.0, 5.0], [4.30001, 5.0]], [0.5, 0.8], np.diag([10.0, 10.0]))
        m1, m2 = st.mass
        st.v[0] = [3.0 * m2 / (m1 + m2), 0.0]
        st.v[1] = [-3.0 * m1 / (m1 + m2), 0.0]
        stepper(st, e_n=e).step(st)
        u = st.v[1, 0] - st.v[0, 0]
        err = abs(u - 3.0 * e)
        checks.append(Check("analytic", f"restitution e_n = {e}: separation / approach speed", u / 3.0, err,
                            f"{e}", e - 1e-12, e + 1e-12, "exact", "Newton's law (seed eq. 4)", err < 1e-12,
                            "gap 1e-5 at the start: impact inside the step"))
    # 2. stick / slip threshold: free disk pressed on a fixed one with normal load N and tangential T:
    #    a disk (I = m r^2/2) sticks iff T <= 3 mu N (it can roll), slides above. One contact built by hand
    #    (grain 0 fixed: inv_m = inv_I = 0; n = +y, t = z x n = -x; no cell), solved by the run's solve phase
    m, r, dt, N, mu = 2.0, 0.5, 1e-3, 10.0, 0.4
    I_ = 0.5 * m * r * r
    inv_m, inv_I = np.array([0.0, 1 / m]), np.array([0.0, 1 / I_])

    def one_contact():
        C = Contacts.allocate(2, 1, False)
        C.i[0], C.j[0] = 0, 1
        C.frame[0] = [[0.0, 1.0], [-1.0, 0.0]]
        C.ri[0] = C.rj[0] = r
        C.wn[0] = m
        C.wt[0] = 1.0 / (1 / m + r * r / I_)
        z = np.zeros((2, 2))
        return C, CellBody(z.copy(), z.copy(), np.full((2, 2), np.inf), np.zeros((0, 2), np.int64), z.copy(), 0.0)

    for ratio, expect in ((0.99, "stick"), (1.01, "slide")):
        T = ratio * 3 * mu * N
        v = np.array([[0.0, 0.0], [-dt * T / m, -dt * N / m]])
        w = np.zeros((2, 3))
        C, cell = one_contact()
        phases.solve(1, C, v, w, inv_m, inv_I, cell, mu, 1e-14, 1, 100, False)
        Pn, Pt = C.P[0]
        slid = abs(Pt) >= mu * Pn * (1 - 1e-12)
        checks.append(Check("analytic", f"T = {ratio} x 3 mu N: {expect}s", abs(Pt) / (mu * Pn), math.nan,
                            "|Pt| / mu Pn < 1 (stick) or = 1 (slide)", 0, 1, "exact",
                            "Coulomb (seed eq. 3) with rolling (W_tt = 3/m)", slid == (expect == "slide")))
    # 3. rolling: a disk launched sliding at v0 on a rough fixed disk, pressed by a constant load, ends
    #    rolling at v0 / (1 + I/(m r^2)) = 2/3 v0 (the phases stepped as the Stepper does: the load in the free
    #    velocity, the previous step's impulse applied as the warm start, then the solve)
    v0, g = 1.0, 50.0
    v = np.array([[0.0, 0.0], [-v0, 0.0]])  # tangent t = (-n_y, n_x) = -x for n = +y: u_t = +v0
    w = np.zeros((2, 3))
    C, cell = one_contact()
    for _ in range(2000):
        v[1, 1] -= dt * g  # load towards the support
        phases.warm_start(1, C, v, w, inv_m, inv_I, cell)
        phases.solve(1, C, v, w, inv_m, inv_I, cell, 0.3, 1e-14, 1, 100, False)
    vend = abs(v[1, 0])
    checks.append(Check("analytic", "rolling speed after sliding / v0", vend / v0, abs(vend / v0 - 2 / 3),
                        "2/3 (disk)", 2 / 3 - 1e-9, 2 / 3 + 1e-9, "exact", "rigid body + Coulomb",
                        abs(vend / v0 - 2 / 3) < 1e-9, "contact point at rest at the end: rolling without sliding"))
    # 4. Newton's cradle, e_n = 1: CD solves the chain's contacts simultaneously. With all contacts of the
    #    step coupled, the unique complementarity solution is v1 = (2/N - 1) v0, v2..vN = 2 v0 / N (momentum
    #    and energy conserved), not the sequential answer (only the last ball leaves at v0).
    for Nb in (3, 5):
        pos = [[2.0 + k * 1.0, 5.0] for k in range(Nb)]
        st = state_from_arrays(pos, [0.5] * Nb, np.diag([20.0, 10.0]))
        st.v[:, 0] = -1.0 / Nb
        st.v[0, 0] += 1.0  # zero total momentum: ball 1 at v0 = 1 relative to the others
        stepper(st, e_n=1.0).step(st)
        rel = st.v[:, 0] - st.v[:, 0].mean() + 1.0 / Nb  # back to the frame where the chain was at rest
        want = np.r_[2.0 / Nb - 1.0, np.full(Nb - 1, 2.0 / Nb)]
        err = float(np.abs(rel - want).max())
        ke = 0.5 * np.sum(rel ** 2)
        checks.append(Check("analytic", f"Newton's cradle N = {Nb}, e_n = 1: max |v - CD solution|", err, math.nan,
                            "v1 = (2/N - 1) v0, others 2 v0/N", 0, 1e-9, "exact",
                            "simultaneous impact (data/validation.md)", err < 1e-9,
                            f"energy ratio {ke / 0.5:.12f}; the sequential result (0, ..., 0, v0) is not CD's"))
    # 5. iterative rigidity: a straight chain of 20 touching disks at rest hit by one at v0 (e_n = 0): the
    #    converged CD solution moves the whole chain at v0/21; with too few Gauss-Seidel iterations the
    #    impulse does not reach the far end and the chain looks elastic (Unger et al. PRE 65 061305 (2002))
    for iters in (10, 100, 1000, 100000):
        Nb = 21
        st = state_from_arrays([[0.5 + k, 5.0] for k in range(Nb)], [0.5] * Nb, np.diag([30.0, 10.0]))
        st.v[:, 0] = -1.0 / Nb
        st.v[0, 0] += 1.0
        s = stepper(st)
        s.max_it = iters
        s.min_it = 1
        s.step(st)
        vx = st.v[:, 0] + 1.0 / Nb
        spread = float((vx.max() - vx.min()) * Nb)
        checks.append(Check("analytic", f"impact on a chain of 20, {iters} iterations: velocity spread / (v0/21)",
                            spread, math.nan, "0 when converged", 0, 1e-6 if iters >= 100000 else math.inf,
                            "exact", "Unger et al. PRE 65 061305 (2002)", spread < 1e-6 if iters >= 100000 else None,
                            "(max - min) of the chain velocities; not judged below convergence"))
    return checks


# --------------------------------------------------------------------------- 3D: spheres
# Spheres of density RHO under P0 = 10 kPa, dt = 1e-4 s ~ 0.1 t_i (t_i = <d> sqrt(rho/p) = 1.0 ms for <d> = 2 mm).
# Frictionless cases: monodisperse spheres (the size distribution of their references, Agnolin & Roux 2007 and
# Peyneau & Roux 2008), checked for crystallisation; frictional: radii uniform in [0.8, 1.2] mm (the grains of
# configs/simple_shear_3d.toml and of scripts/yade_compare.py).
MONO_3D = {"distribution": "mono", "value": 1.0e-3}
UNIFORM_3D = {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}
D_MEAN_3D = 2.0e-3  # mean diameter of both distributions
COMPONENTS_3D = ("xx", "yy", "zz", "xy", "xz", "yz")


def _case3(n, radius, friction, stages, seed, dt=1e-4, tol=1e-4, phi0=0.4, log_every=10, snapshot_every=0,
           max_iterations=5000, snapshot_every_strain=None):
    d = _case(n, radius, friction, stages, seed, dt=dt, tol=tol, phi0=phi0, log_every=log_every,
              snapshot_every=snapshot_every, max_iterations=max_iterations)
    d["simulation"]["dimension"] = 3
    if snapshot_every_strain is not None:
        d["output"] = {"log_every": log_every, "snapshot_every_strain": snapshot_every_strain}
    return d


def _iso3(p, name, max_time=1.0, until=None):
    """Every component stress-controlled: sigma_kk = p, no shear stress."""
    control = {c: {"stress": p if c[0] == c[1] else 0.0} for c in COMPONENTS_3D}
    return {"name": name, "until": until or {"equilibrium": True, "max_time": max_time}, "control": control}


def crystal_order(frame: dict, cutoff: float = 1.4, threshold: float = 0.7, min_bonds: int = 7) -> dict:
    """Bond-orientational order of a 3D frame (Steinhardt, Nelson & Ronchetti, PRB 28 784 (1983)): neighbours
    are the grains within cutoff x (r_i + r_j) of a centre, over the 27 images (exact in a tilted cell);
    q_6m(i) = <Y_6m(bond)> over i's neighbours, q6(i) = sqrt(4 pi / 13 sum_m |q_6m|^2), Q6 the same of the
    average over all bonds (0 for an isotropic amorphous packing as N -> inf, 0.575 fcc, 0.485 hcp). A grain
    is crystal-like when at least min_bonds of its neighbours j have d6 = Re q6(i).q6(j)* / |q6(i)||q6(j)| >
    threshold (ten Wolde, Ruiz-Montero & Frenkel, J. Chem. Phys. 104 9932 (1996)): about 1 in any crystal,
    a few % in a random close packing."""
    from scipy.special import sph_harm_y

    h = np.asarray(frame["h"], float)
    r = np.asarray(frame["radius"], float)
    s = np.linalg.solve(h, np.asarray(frame["position"], float).T).T
    s -= np.floor(s)
    n = len(r)
    ds = s[None, :, :] - s[:, None, :]
    ds -= np.round(ds)
    reach = cutoff * (r[:, None] + r[None, :])
    I, J, L = [], [], []
    for sh in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T:
        ll = (ds + sh) @ h.T
        dist = np.sqrt(np.einsum("ijk,ijk->ij", ll, ll))
        near = dist < reach
        if not sh.any():
            np.fill_diagonal(near, False)
        a, b = np.nonzero(near)
        I.append(a)
        J.append(b)
        L.append(ll[a, b] / dist[a, b][:, None])
    I, J, L = np.concatenate(I), np.concatenate(J), np.concatenate(L)
    theta = np.arccos(np.clip(L[:, 2], -1.0, 1.0))
    phi = np.arctan2(L[:, 1], L[:, 0])
    Y = np.stack([sph_harm_y(6, m, theta, phi) for m in range(-6, 7)], axis=1)  # (bonds, 13)
    nb = np.bincount(I, minlength=n)
    q = np.zeros((n, 13), complex)
    np.add.at(q, I, Y)
    q /= np.maximum(nb, 1)[:, None]
    norm = np.sqrt(np.sum(np.abs(q) ** 2, axis=1))
    q6 = np.sqrt(4.0 * np.pi / 13.0) * norm
    Qm = Y.mean(axis=0)
    Q6 = float(np.sqrt(4.0 * np.pi / 13.0 * np.sum(np.abs(Qm) ** 2)))
    d6 = np.real(np.sum(q[I] * np.conj(q[J]), axis=1)) / np.maximum(norm[I] * norm[J], 1e-300)
    solid_bonds = np.bincount(I[d6 > threshold], minlength=n)
    crystal = solid_bonds >= min_bonds
    return {"Q6": Q6, "q6_mean": float(q6[nb > 0].mean()) if (nb > 0).any() else math.nan,
            "crystal_fraction": float(crystal.mean()), "neighbours_mean": float(nb.mean()), "cutoff": cutoff,
            "rule": f"neighbours within {cutoff} (r_i + r_j); crystal-like: >= {min_bonds} neighbours with "
                    f"d6 > {threshold}"}


def _isostatic_count(n_backbone: int, d: int = 3) -> int:
    """Contacts of an isostatic periodic frictionless packing of n_backbone rigid grains with EVERY cell
    component stress-controlled: as many normal forces as equilibrium equations, d (N' - 1) for the grains (their
    sum holds by itself) and d (d + 1) / 2 for the cell (sigma_int = the imposed stress tensor). With only the
    volume free it would be d (N' - 1) + 1 (Goodrich, Liu & Nagel, PRL 109 095704 (2012)); the shear
    components add d(d+1)/2 - 1 (shear-stabilised packings: Dagois-Bohy et al., PRL 109 095703 (2012))."""
    return d * (n_backbone - 1) + d * (d + 1) // 2


def case_jamming_3d(work: Path, size: dict, seed: int = 111) -> tuple[list[Check], dict]:
    """Frictionless monodisperse spheres: a gas at phi = 0.4 compressed by stress control of all six cell
    components to p0, then to 10 p0 (as the 2D case_jamming). Packing fraction, coordination without rattlers
    (fewer than d + 1 = 4 contacts, iteratively: a frictionless sphere needs 4 to be held), the p dependence,
    and the crystalline fraction (a monodisperse packing could order, and an ordered one is no reference for
    random close packing)."""
    from cdsim.io.snapshots import read_snapshots
    from cdsim.post.analyze import default_min_contacts

    n = size["n_jam3d"]
    name = "jam3d_frictionless"
    stages = [_iso3(P0, "p0", 2.0), _iso3(10 * P0, "10p0", until={"time": 0.03})]
    d = _case3(n, MONO_3D, 0.0, stages, seed, dt=1e-4, tol=1e-4, max_iterations=20000)
    t0 = time.perf_counter()
    res, log = _run(d, work / name)
    wall = time.perf_counter() - t0
    if res.exit_code != 0:
        raise RuntimeError(f"{name} failed: {res.message}")
    ends = read_snapshots(work / name)[1:]  # the end of each stage
    min_c = default_min_contacts(3, 0.0)
    phis = [_packing_fraction(f) for f in ends]
    coords = [_frame_coordination(f, min_c) for f in ends]
    order = crystal_order(ends[0])
    phi, zc = phis[0], coords[0]
    spread = float(np.max(phis) - np.min(phis))
    n_bb = n - zc["n_rattlers"]
    z_iso = 2.0 * _isostatic_count(n_bb) / n_bb
    excess = zc["n_contacts_no_rattlers"] - _isostatic_count(n_bb)
    note = f"N = {n} monodisperse; error column = spread over p0 and 10 p0"
    checks = [
        Check(name, "packing fraction at jamming (monodisperse)", phi, spread, "0.639 (fast compression)", 0.627,
              0.651, "H", "Agnolin & Roux PRE 76 061302 (2007)", 0.627 <= phi <= 0.651,
              note + "; band = 0.639 +- 0.012, the finite-N spread of 2D (O'Hern et al. 2003)"),
        Check(name, "coordination, rattlers removed", zc["z_no_rattlers"],
              float(np.ptp([c["z_no_rattlers"] for c in coords])), "6 (isostatic, 2d)", 5.8, 6.15, "H",
              "Agnolin & Roux 2007; O'Hern et al. 2003", 5.8 <= zc["z_no_rattlers"] <= 6.15,
              f"rattlers (< {min_c} contacts, iterative): {zc['rattler_fraction']:.1%}; z with rattlers "
              f"{zc['z']:.3f}; isostatic count d(N'-1) + d(d+1)/2 gives {z_iso:.4f}: {excess:+d} contacts"),
        Check(name, "packing-fraction change from p0 to 10 p0", spread, math.nan, "0 (rigid grains)", 0.0, 2e-3,
              "exact", "rigid-grain CD", spread <= 2e-3, f"phi at p0 / 10p0: {', '.join(f'{x:.4f}' for x in phis)}"),
        Check(name, "crystal-like fraction (q6 bonds)", order["crystal_fraction"], math.nan,
              "~0 (amorphous; 1 in a crystal)", 0.0, 0.10, "criterion",
              "ten Wolde, Ruiz-Montero & Frenkel JCP 104 9932 (1996)", order["crystal_fraction"] <= 0.10,
              f"Q6 = {order['Q6']:.3f} (fcc 0.575), <q6> = {order['q6_mean']:.3f}, "
              f"{order['neighbours_mean']:.1f} neighbours; {order['rule']}"),
    ]
    info = {"name": name, "wall_s": wall, "phis": phis, "frame": ends[0], "run": str(work / name),
            "order": order, "z_isostatic": z_iso, "excess_contacts": excess,
            "coordination": {k: v for k, v in zc.items() if not isinstance(v, np.ndarray)}}
    return checks, info


def jam3d_study(work: Path, size: dict) -> tuple[list[Check], dict]:
    """Why the jamming packing fraction of jam3d_frictionless sits below 0.639: the same stress-controlled
    compression of monodisperse frictionless spheres from a gas at phi = 0.4, for several N (finite size) and
    with the compression rate bounded by cell.max_strain_rate (protocol: "auto" lets the gas collapse at the
    safety bound, ~50 /s on each axis in the first steps, i.e. an inertial number of order 0.05; 1 /s is I ~ 1e-3).
    Not judged: it explains a difference. Opt-in (`--only jam3d_study`); finished runs are reused."""
    from cdsim.io.snapshots import read_snapshots

    rows = []
    for n, seeds, rates in size["jam3d_study"]:
        for rate in rates:
            for seed in seeds:
                name = f"n{n}_s{seed}_r{rate}_t0.0001"
                run = work / "jam3d_study" / name
                d = _case3(n, MONO_3D, 0.0, [_iso3(P0, "p0", 3.0)], seed, dt=1e-4, tol=1e-4, max_iterations=20000)
                d["cell"]["max_strain_rate"] = rate
                res, _ = _run(d, run, reuse=True)
                if res.exit_code != 0:
                    raise RuntimeError(f"jam3d_study {name} failed: {res.message}")
                f = read_snapshots(run)[-1]
                zc = _frame_coordination(f, 4)
                rows.append({"n": n, "seed": seed, "rate": rate, "phi": _packing_fraction(f),
                             "z_nr": zc["z_no_rattlers"], "rattlers": zc["rattler_fraction"],
                             "crystal": crystal_order(f)["crystal_fraction"]})
    checks, groups = [], {}
    for r in rows:
        groups.setdefault((r["n"], r["rate"]), []).append(r)
    for (n, rate), g in sorted(groups.items(), key=lambda kv: (str(kv[0][1]), kv[0][0])):
        phi = np.array([r["phi"] for r in g])
        err = float(phi.std(ddof=1) / math.sqrt(len(phi))) if len(phi) > 1 else math.nan
        checks.append(Check("jam3d_study", f"packing fraction at jamming, N = {n}, max strain rate {rate}",
                            float(phi.mean()), err, "0.639 (N = 4000, Agnolin & Roux 2007)", math.nan, math.nan, "H",
                            "Agnolin & Roux 2007", None,
                            f"{len(g)} seeds: {', '.join(f'{x:.4f}' for x in phi)}; z without rattlers "
                            f"{np.mean([r['z_nr'] for r in g]):.3f}; crystal-like "
                            f"{max(r['crystal'] for r in g):.1%} at most"))
    return checks, {"rows": rows}


def plot_jam3d_study(out: Path, info: dict, points: list[tuple] | None = None) -> None:
    """phi_J of monodisperse frictionless spheres against N (auto protocol, and rate-bounded) and against the
    bound on the compression rate (N = 200). points: more (N, phi, label, marker) on the left panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    rows = info["rows"]
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.6), gridspec_kw={"width_ratios": [1, 1, 0.55]})
    rates = sorted({r["rate"] for r in rows}, key=lambda x: (x != "auto", -float(x) if x != "auto" else 0.0))
    for k, rate in enumerate(rates):
        rr = [r for r in rows if r["rate"] == rate]
        ns = sorted({r["n"] for r in rr})
        m = [np.mean([r["phi"] for r in rr if r["n"] == n]) for n in ns]
        axs[0].plot([r["n"] for r in rr], [r["phi"] for r in rr], "o", color=f"C{k}", ms=3, alpha=0.5)
        axs[0].plot(ns, m, "-s", color=f"C{k}", label=f"max strain rate {rate}" + (" /s" if rate != "auto" else ""))
    for n, phi, lab, marker in points or []:
        axs[0].plot([n], [phi], marker, color="k", ms=6, label=lab)
    axs[0].axhline(0.639, color="k", ls="--", lw=0.8, label="0.639 (Agnolin & Roux 2007, N = 4000)")
    axs[0].set_xscale("log")
    ns = sorted({r["n"] for r in rows} | {p[0] for p in points or []})
    axs[0].set_xticks(ns, [str(n) for n in ns])
    axs[0].xaxis.set_minor_formatter(NullFormatter())
    axs[0].set_xlabel("N")
    axs[0].set_ylabel(r"$\phi_J$")
    axs[2].axis("off")
    axs[2].legend(*axs[0].get_legend_handles_labels(), loc="center", fontsize=7)
    n0 = min(r["n"] for r in rows)
    rr = [r for r in rows if r["n"] == n0]
    inertial = {r["rate"]: (r["rate"] if r["rate"] != "auto" else 50.0) * D_MEAN_3D * math.sqrt(RHO / P0) for r in rr}
    axs[1].plot([inertial[r["rate"]] for r in rr], [r["phi"] for r in rr], "o", ms=3, alpha=0.5, color="C0")
    xs = sorted(set(inertial.values()))
    axs[1].plot(xs, [np.mean([r["phi"] for r in rr if inertial[r["rate"]] == x]) for x in xs], "-s", color="C0",
                label=f"N = {n0}")
    axs[1].axhline(0.639, color="k", ls="--", lw=0.8)
    axs[1].set_xscale("log")
    axs[1].set_xlabel("max strain rate x <d> sqrt(rho/p)  (auto: ~50 /s)")
    axs[1].set_ylabel(r"$\phi_J$")
    axs[1].legend(fontsize=7)
    for ax in axs[:2]:
        ax.set_ylim(min(0.628, ax.get_ylim()[0]), 0.641)
    fig.suptitle("3D frictionless monodisperse jamming: finite size and compression rate (small dots: one seed)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "jam3d_study.png", dpi=90)


def prepared_packing_3d(work: Path, n: int, friction: float, seed: int, radius: dict) -> Path:
    """A packing at p0 from a gas (stress control of every component), made once per (n, friction, seed,
    distribution). Tolerance 1e-4 for mu = 0 (a frictionless packing at 1e-3 keeps a noise-level kinetic
    energy and never meets the equilibrium rule); 1e-3 for mu > 0: the critical state forgets the start, and
    3D frictional sweeps at 1e-4 cost 10^3-10^4 iterations a step."""
    name = f"prep3d_n{n}_mu{friction:g}_{radius['distribution']}_s{seed}"
    state = work / name / "checkpoint.h5"
    if not state.exists():
        d = _case3(n, radius, friction, [_iso3(P0, "compress", 2.0)], seed, dt=1e-4,
                   tol=1e-4 if friction == 0 else 1e-3, max_iterations=20000)
        res, _ = _run(d, work / name)
        if res.exit_code != 0:
            raise RuntimeError(f"preparation {name} failed: {res.message}")
    return state


def shear3d_run(work: Path, name: str, n: int, friction: float, I: float, strain: float, tol: float, seed: int,
                snapshot_every_strain: float = 0.1, reuse: bool = False):
    """Simple shear of the prepared 3D packing (monodisperse for mu = 0, uniform radii otherwise): sigma_yy = p0,
    h_xy at the rate of inertial number I, xx and zz at fixed length, xz and yz at rest; dt = 1e-4 s."""
    radius = MONO_3D if friction == 0 else UNIFORM_3D
    rate = inertial_rate(I, D_MEAN_3D)
    state = prepared_packing_3d(work, n, friction, seed, radius)
    control = {c: {"strain_rate": 0.0} for c in COMPONENTS_3D}
    control["yy"] = {"stress": P0}
    control["xy"] = {"strain_rate": rate}
    stages = [{"name": "shear", "until": {"strain_xy": strain}, "control": control}]
    d = _case3(n, radius, friction, stages, seed, dt=1e-4, tol=tol, log_every=max(5, round(5e-3 / I)),
               snapshot_every_strain=snapshot_every_strain)
    t0 = time.perf_counter()
    res, log = _run(d, work / name, from_state=state, reuse=reuse)
    wall = res.summary.get("timings", {}).get("total_s", time.perf_counter() - t0) if reuse else \
        time.perf_counter() - t0
    if res.exit_code != 0:
        raise RuntimeError(f"{name} failed: {res.message}")
    return res, log, wall, rate


def case_shear_3d(work: Path, size: dict, friction: float, seed: int = 211) -> tuple[list[Check], dict]:
    """Simple shear in the xy plane (flow x, gradient y, vorticity z) at constant sigma_yy = p0 and I = 1e-3
    (rate = I / (<d> sqrt(rho/p0))); xx and zz at FIXED LENGTH (strain rate 0, as configs/simple_shear_3d.toml
    and periodic plane-shear studies), xz and yz at zero strain rate. mu* = tau/sigma_n = -sigma_xy/sigma_yy,
    (q/p)* with q = sqrt(3 J2); block averages over gamma >= skip; coordination without rattlers from the
    snapshots (every 0.1 of strain) of the steady part."""
    from cdsim.io.snapshots import read_snapshots
    from cdsim.post.analyze import default_min_contacts

    name = "shear3d_frictionless" if friction == 0 else "shear3d_frictional"
    n, strain, skip, I = size["n_shear3d"], size["shear3d_strain"], size["shear3d_skip"], 1e-3
    res, log, wall, rate = shear3d_run(work, name, n, friction, I, strain, size["shear_tol"], seed)
    s = steady(log, skip)
    o = shear_observables(s)
    o["phi_start"] = float(log.packing_fraction.iloc[0])  # the prepared packing (jammed at p0 for mu = 0)
    o["I_measured"] = float(rate * D_MEAN_3D * np.sqrt(RHO / s.p.to_numpy()).mean())
    for k in ("xx", "zz"):
        o[f"sigma_{k}_over_yy"] = float((s[f"stress_{k}"] / s.stress_yy).mean())
    # rattlers from the snapshots of the steady part (the log's coordination counts every grain)
    frames = read_snapshots(work / name)
    sh = log[log.stage == "shear"]
    fstrain = np.interp([f["step"] for f in frames], sh.step.to_numpy(), sh.stage_strain_xy.to_numpy())
    steady_frames = [(float(g), f) for f, g in zip(frames, fstrain, strict=True) if g >= skip] or \
        [(float(fstrain[-1]), frames[-1])]
    min_c = default_min_contacts(3, friction)
    zs = [_frame_coordination(f, min_c) for _, f in steady_frames]
    z_nr = np.array([z["z_no_rattlers"] for z in zs])
    o["z_no_rattlers"] = float(z_nr.mean())
    o["z_no_rattlers_err"] = float(z_nr.std(ddof=1) / math.sqrt(len(z_nr))) if len(z_nr) > 1 else math.nan
    o["rattler_fraction"] = float(np.mean([z["rattler_fraction"] for z in zs]))
    o["n_frames"] = len(zs)
    order = crystal_order(frames[-1])
    o["crystal_fraction_end"] = order["crystal_fraction"]
    o["Q6_end"] = order["Q6"]
    judge = size["judge_statistics"]
    note = (f"N = {n}, I = 1e-3 (measured with the mean p: {o['I_measured']:.2g}), xx and zz at fixed length, "
            f"steady part gamma in [{skip:g}, {strain:g}]; error = block-average SE")
    zrow = (f"{len(zs)} snapshots of the steady part; rattlers (< {min_c} contacts, iterative): "
            f"{o['rattler_fraction']:.1%}; error = SE over the snapshots")
    checks = []
    if friction == 0:
        checks.append(Check(name, "mu* = tau/sigma_n", o["mu_star"], o["mu_star_err"], "~0.10", 0.07, 0.13, "M",
                            "Peyneau & Roux PRE 78 011307 (2008)",
                            _judge(o["mu_star"], o["mu_star_err"], 0.07, 0.13) if judge else None, note))
        checks.append(Check(name, "packing fraction (no dilatancy: ~ phi_J = 0.639)", o["phi"], o["phi_err"],
                            "~0.639 (= jamming, monodisperse)", 0.627, 0.651, "H (statement)",
                            "Peyneau & Roux 2008; Agnolin & Roux 2007",
                            _judge(o["phi"], o["phi_err"], 0.627, 0.651) if judge else None,
                            note + f"; the jammed packing it started from: {o['phi_start']:.4f}; crystal-like "
                                   f"fraction at the end {order['crystal_fraction']:.1%} (Q6 = {order['Q6']:.3f})"))
        checks.append(Check(name, "crystal-like fraction at the end (q6 bonds)", order["crystal_fraction"], math.nan,
                            "~0 (amorphous; 1 in a crystal)", 0.0, 0.10, "criterion", "ten Wolde et al. 1996",
                            order["crystal_fraction"] <= 0.10 if judge else None,
                            f"Q6 = {order['Q6']:.3f}; sheared monodisperse spheres can order (N = 200 at I = 1e-3 "
                            "did past gamma ~ 1.7, docs/accuracy.md): then the rows above describe a crystal"))
        checks.append(Check(name, "coordination, rattlers removed", o["z_no_rattlers"], o["z_no_rattlers_err"],
                            "-> 6 as I -> 0", math.nan, math.nan, "H (statement)", "Peyneau & Roux 2008", None,
                            zrow + f"; z with rattlers (log) {o['z']:.3f} +- {o['z_err']:.3f}; a flowing "
                                   "packing is hypostatic at I > 0 (not judged)"))
    else:
        checks.append(Check(name, "mu* = tau/sigma_n, mu = 0.5", o["mu_star"], o["mu_star_err"], "0.35-0.40", 0.35,
                            0.40, "L", "DEM literature, e.g. Chialvo, Sun & Sundaresan PRE 85 021305 (2012)",
                            _judge(o["mu_star"], o["mu_star_err"], 0.35, 0.40) if judge else None, note))
        checks.append(Check(name, "critical packing fraction", o["phi"], o["phi_err"], "0.58-0.60", 0.58, 0.60,
                            "L", "DEM literature, e.g. Chialvo et al. 2012",
                            _judge(o["phi"], o["phi_err"], 0.58, 0.60) if judge else None,
                            note + "; radii uniform in [0.8, 1.2] mm"))
        checks.append(Check(name, "(q/p)*, q = sqrt(3 J2)", o["q_over_p"], o["q_over_p_err"],
                            "(no published 3D value; ~ sqrt(3) mu* for equal normal stresses)", math.nan, math.nan,
                            "-", "-", None,
                            note + f"; sigma_xx / sigma_yy = {o['sigma_xx_over_yy']:.3f}, sigma_zz / sigma_yy = "
                                   f"{o['sigma_zz_over_yy']:.3f}; sqrt(3) mu* = {math.sqrt(3) * o['mu_star']:.3f}"))
        checks.append(Check(name, "coordination, rattlers included", o["z"], o["z_err"], "(no published value)",
                            math.nan, math.nan, "-", "-", None,
                            note + "; force-bearing contacts (f_n > 0) per grain, every grain in N"))
        checks.append(Check(name, "coordination, rattlers removed", o["z_no_rattlers"], o["z_no_rattlers_err"],
                            "(no published value; > d + 1 = 4 of mu -> inf)", math.nan, math.nan, "-", "-", None,
                            zrow))
    checks.append(Check(name, "imposed sigma_yy / target (steady mean)", o["sigma_yy"] / P0, o["sigma_yy_err"] / P0,
                        "1 (stress control)", 0.99, 1.01, "exact", "cell equation",
                        _judge(o["sigma_yy"] / P0, o["sigma_yy_err"] / P0, 0.99, 1.01), note))
    return checks, {"name": name, "log": log, "obs": o, "wall_s": wall, "rate": rate, "order": order, "skip": skip,
                    "z_frames": [(g, z["z_no_rattlers"], z["z"]) for (g, _), z in zip(steady_frames, zs, strict=True)]}


def shear3d_study(work: Path, size: dict) -> tuple[list[Check], dict]:
    """mu* and phi of the 3D steady shear against the inertial number (the references are I -> 0 limits and the
    judged rows are at I = 1e-3): the same protocol as case_shear_3d on a smaller sample, at several I. Not judged:
    it explains a difference. Opt-in (`--only shear3d_study`)."""
    from cdsim.io.snapshots import read_snapshots

    cfg = size["shear3d_study"]
    rows = []
    for friction, inertials in cfg["points"]:
        for I in inertials:
            name = f"shear3d_study_n{cfg['n']}_mu{friction:g}_I{I:g}"
            res, log, wall, rate = shear3d_run(work, name, cfg["n"], friction, I, cfg["strain"], size["shear_tol"],
                                               211, snapshot_every_strain=cfg.get("snapshot_every_strain", 0.5),
                                               reuse=True)
            o = shear_observables(steady(log, cfg["skip"]))
            xtal = [crystal_order(f)["crystal_fraction"] for f in read_snapshots(work / name)]
            rows.append({"friction": friction, "I": I, "n": cfg["n"], "wall_s": wall, "crystal_max": float(max(xtal)),
                         "crystal_end": float(xtal[-1]), **o})
    checks = [Check("shear3d_study", f"mu* at I = {r['I']:g}, mu = {r['friction']:g}", r["mu_star"], r["mu_star_err"],
                    "~0.10 as I -> 0 (Peyneau & Roux 2008)" if r["friction"] == 0 else "0.35-0.40 as I -> 0",
                    math.nan, math.nan, "M" if r["friction"] == 0 else "L", "Peyneau & Roux 2008", None,
                    f"N = {cfg['n']}, gamma in [{cfg['skip']:g}, {cfg['strain']:g}]; phi = {r['phi']:.4f} +- "
                    f"{r['phi_err']:.4f}; z (all grains) = {r['z']:.3f}; crystal-like fraction of the snapshots "
                    f"<= {r['crystal_max']:.1%}" + (" (CRYSTALLISED: not a random packing)"
                                                    if r["crystal_max"] > 0.1 else "")) for r in rows]
    return checks, {"rows": rows, "n": cfg["n"]}


def plot_shear3d_study(out: Path, info: dict, points: list[tuple] | None = None) -> None:
    """mu*(I) and phi(I) of the study, with the judged I = 1e-3 values of the main cases (points: (friction, I,
    mu*, err, phi, err, label)) and the I -> 0 references."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    for k, (mu, n) in enumerate(sorted({(r["friction"], r.get("n", info["n"])) for r in info["rows"]})):
        rr = sorted([r for r in info["rows"] if r["friction"] == mu and r.get("n", info["n"]) == n],
                    key=lambda r: r["I"])
        lab = f"mu = {mu:g}, N = {n}"
        for crystallised in (False, True):
            sel = [r for r in rr if (r["crystal_max"] > 0.1) == crystallised]
            if not sel:
                continue
            kw = dict(fmt="o", mfc="none", label=lab + ", crystallised") if crystallised else dict(fmt="-o", label=lab)
            axs[0].errorbar([r["I"] for r in sel], [r["mu_star"] for r in sel],
                            yerr=[2 * r["mu_star_err"] for r in sel], ms=4, color=f"C{k}", **kw)
            axs[1].errorbar([r["I"] for r in sel], [r["phi"] for r in sel], yerr=[2 * r["phi_err"] for r in sel],
                            ms=4, color=f"C{k}", **kw)
    for _mu, I, m, me, ph, phe, lab in points or []:
        axs[0].errorbar([I], [m], yerr=[2 * me], fmt="s", color="k", ms=5, label=lab)
        axs[1].errorbar([I], [ph], yerr=[2 * phe], fmt="s", color="k", ms=5, label=lab)
    axs[0].axhspan(0.07, 0.13, color="C0", alpha=0.1)
    axs[0].axhline(0.10, color="C0", ls="--", lw=0.8, label="~0.10, I -> 0 (Peyneau & Roux 2008)")
    axs[1].axhline(0.639, color="C0", ls="--", lw=0.8, label="0.639 (jamming, Agnolin & Roux 2007)")
    for ax, lab in ((axs[0], r"$\mu^* = -\sigma_{xy}/\sigma_{yy}$"), (axs[1], "packing fraction")):
        ax.set_xscale("log")
        ax.set_xlabel("inertial number I")
        ax.set_ylabel(lab)
        ax.legend(fontsize=7)
    fig.suptitle("3D frictionless steady shear against the inertial number (error bars: 2 SE)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "shear3d_study.png", dpi=90)


def analytic_checks_3d() -> list[Check]:
    """Exact CD results for spheres with the real kernels: binary collisions through the whole step (Stepper),
    head-on (e_n in {0, 0.5, 1}) and oblique with spins (momentum and angular momentum), the stick/slip
    threshold mu N in an arbitrary tangential direction and the rolling result 5/7 v0 through the solve phase
    on a contact built by hand."""
    from cdsim import phases
    from cdsim.config import case_from_dict
    from cdsim.control import CellControl
    from cdsim.initial import state_from_arrays
    from cdsim.state import CellBody, Contacts
    from cdsim.step import Stepper

    checks = []

    def stepper(st, e_n=0.0, e_t=0.0, mu=0.0, dt=1e-3):
        d = {"simulation": {"dimension": 3, "dt": dt},
             "particles": {"count": 2, "density": 1.0, "radius": {"distribution": "mono", "value": 0.5}},
             "contact": {"friction": mu, "restitution_normal": e_n, "restitution_tangential": e_t},
             "cell": {"h": st.h.tolist()}, "solver": {"tolerance": 1e-12, "max_iterations": 100000},
             "stages": [{"until": {"steps": 1}, "control": {c: {"strain_rate": 0.0} for c in COMPONENTS_3D}}]}
        case = case_from_dict(d)
        s = Stepper(case, st)
        s.set_stage(CellControl.from_stage(case.stages[0], 3, 1.0, 1e12), dt)
        return s

    def pair(x1, x2, r1, r2, w=None):
        return state_from_arrays(np.array([x1, x2]), [r1, r2], np.diag([10.0, 10.0, 10.0]),
                                 angular_velocities=w)

    def angular_momentum(st, x):
        return (st.inertia[:, None] * st.w).sum(0) + np.cross(x, st.mass[:, None] * st.v).sum(0)

    # 1. head-on collisions along an oblique axis, unequal sizes, gap 1e-5 (impact inside the step), zero total
    #    momentum: separation speed = e_n x approach speed, momentum conserved, no spin
    n = np.array([1.0, 2.0, -2.0]) / 3.0
    for e in (0.0, 0.5, 1.0):
        x1 = np.array([4.0, 4.0, 6.0])
        st = pair(x1, x1 + (1.3 + 1e-5) * n, 0.5, 0.8)
        m1, m2 = st.mass
        st.v[0], st.v[1] = 3.0 * n * m2 / (m1 + m2), -3.0 * n * m1 / (m1 + m2)
        stepper(st, e_n=e).step(st)
        u = (st.v[1] - st.v[0]) @ n
        dp = float(np.abs((st.mass[:, None] * st.v).sum(0)).max() / (3.0 * m1 * m2 / (m1 + m2)))
        err = abs(u - 3.0 * e) / 3.0
        ok = err < 1e-12 and dp < 1e-12 and not st.w.any()
        checks.append(Check("analytic3d", f"sphere head-on, e_n = {e}: separation / approach speed", u / 3.0, err,
                            f"{e}", e - 1e-12, e + 1e-12, "exact", "Newton's law (seed eq. 4)", ok,
                            f"n = (1, 2, -2)/3, radii 0.5 / 0.8; |momentum| / |p_rel| after = {dp:.1g}, no spin"))
    # 2. oblique impacts with spins about every axis: the analytic rigid-sphere impulse (Newton along n,
    #    tangential restitution limited by the Coulomb disk: the sphere's W_tt is isotropic, so the impulse is
    #    along the slip), momentum and angular momentum (spins + orbital, about the origin) conserved
    nb = np.array([0.48, 0.6, 0.64])
    r1, r2 = 0.5, 0.7
    for e_n, e_t, mu, what in ((0.5, 0.0, 10.0, "sticks"), (0.5, 0.0, 0.05, "slides"), (1.0, 1.0, 10.0, "elastic")):
        x1 = np.array([4.0, 4.0, 4.0])
        x2 = x1 + (r1 + r2) * nb
        w0 = np.array([[0.4, -0.3, 0.9], [-1.1, 0.2, 0.5]])
        st = pair(x1, x2, r1, r2, w=w0.copy())
        m1, m2 = st.mass
        I1, I2 = st.inertia
        du = np.array([-1.2, 0.2, 0.5])
        st.v[0], st.v[1] = -m2 * du / (m1 + m2), m1 * du / (m1 + m2)
        v0 = st.v.copy()
        x = np.array([x1, x2])
        L0, p0 = angular_momentum(st, x), (st.mass[:, None] * st.v).sum(0)
        u = du - np.cross(r1 * w0[0] + r2 * w0[1], nb)  # contact-point velocity of 2 relative to 1
        un = u @ nb
        ut = u - un * nb
        Pn = -(1 + e_n) * un / (1 / m1 + 1 / m2)
        Pt = -(1 + e_t) * ut / (1 / m1 + 1 / m2 + r1 ** 2 / I1 + r2 ** 2 / I2)
        if np.linalg.norm(Pt) > mu * Pn:
            Pt = -mu * Pn * ut / np.linalg.norm(ut)
        P = Pn * nb + Pt
        tq = np.cross(nb, P)
        want_v = np.array([v0[0] - P / m1, v0[1] + P / m2])
        want_w = np.array([w0[0] - r1 * tq / I1, w0[1] - r2 * tq / I2])
        stepper(st, e_n=e_n, e_t=e_t, mu=mu).step(st)
        err = float(max(np.abs(st.v - want_v).max(), np.abs(st.w - want_w).max() * r1))
        dL = float(np.abs(angular_momentum(st, x) - L0).max() / np.abs(L0).max())
        dp = float(np.abs((st.mass[:, None] * st.v).sum(0) - p0).max() / (np.abs(P).max()))
        checks.append(Check("analytic3d", f"oblique impact with spins ({what}: e_n = {e_n}, e_t = {e_t}, mu = {mu}): "
                            "max |v - analytic|, |w - analytic| r", err, math.nan, "0", 0.0, 1e-10, "exact",
                            "rigid spheres, Newton + Coulomb (seed eqs. 3-5)", err < 1e-10,
                            f"|P_t| / mu P_n = {np.linalg.norm(Pt) / (mu * Pn):.3f}"))
        checks.append(Check("analytic3d", f"oblique impact ({what}): |dL| / |L|, |dp| / |P|", max(dL, dp), math.nan,
                            "0 (conserved)", 0.0, 1e-12, "exact", "impulses act at the contact point",
                            max(dL, dp) < 1e-12, f"angular momentum {dL:.1g}, momentum {dp:.1g}"))
    # 3. stick / slip in an arbitrary tangential direction: a free sphere pressed by N on a fixed one (n = +y),
    #    pulled by T along e = (cos a, 0, sin a) in the tangent plane; the frame's own t1 is not along e. A sphere
    #    (I = 2/5 m r^2) can roll: the contact carries T / (1 + m r^2 / I) = T / 3.5 and sticks iff T <= 3.5 mu N;
    #    the tangential impulse is anti-parallel to e either way (projection on the Coulomb disk)
    m, r, dt, N, mu = 2.0, 0.5, 1e-3, 10.0, 0.4
    I_ = 0.4 * m * r * r
    inv_m, inv_I = np.array([0.0, 1 / m]), np.array([0.0, 1 / I_])
    ny = np.array([0.0, 1.0, 0.0])

    def one_contact(b=0.4):
        C = Contacts.allocate(3, 1, False)
        C.i[0], C.j[0] = 0, 1
        t1 = np.array([math.cos(b), 0.0, -math.sin(b)])
        C.frame[0] = [ny, t1, np.cross(ny, t1)]
        C.ri[0] = C.rj[0] = r
        C.wn[0] = m
        C.wt[0] = 1.0 / (1 / m + r * r / I_)
        z = np.zeros((3, 3))
        return C, CellBody(z.copy(), z.copy(), np.full((3, 3), np.inf), np.zeros((0, 2), np.int64), z.copy(), 0.0)

    e = np.array([math.cos(2.3), 0.0, math.sin(2.3)])
    for ratio, expect in ((0.99, "stick"), (1.01, "slide")):
        T = ratio * 3.5 * mu * N
        v = np.array([[0.0, 0.0, 0.0], dt * (T * e - N * ny) / m])
        w = np.zeros((2, 3))
        C, cell = one_contact()
        phases.solve(1, C, v, w, inv_m, inv_I, cell, mu, 1e-14, 1, 100, False)
        Pn = C.P[0, 0]
        Pt = C.P[0, 1] * C.frame[0, 1] + C.P[0, 2] * C.frame[0, 2]
        slip = v[1] + np.cross(w[1], -r * ny)
        slip -= (slip @ ny) * ny
        slid = np.linalg.norm(Pt) >= mu * Pn * (1 - 1e-12)
        antiparallel = float(np.linalg.norm(np.cross(Pt, e))) < 1e-15 and Pt @ e < 0
        consistent = np.linalg.norm(slip) < 1e-13 if expect == "stick" else slip @ e > 0
        checks.append(Check("analytic3d", f"sphere, T = {ratio} x 3.5 mu N along (cos 2.3, 0, sin 2.3): {expect}s",
                            float(np.linalg.norm(Pt) / (mu * Pn)), math.nan, "|Pt| / mu Pn < 1 (stick) or = 1 (slide)",
                            0, 1, "exact", "Coulomb disk (seed eq. 3) with rolling (W_tt = 3.5/m)",
                            slid == (expect == "slide") and antiparallel and bool(consistent),
                            f"P_t anti-parallel to the load: {antiparallel}; |slip| = {np.linalg.norm(slip):.1g}"))
    # 4. rolling: a sphere launched sliding at v0 along e on a rough fixed sphere, pressed by a constant load,
    #    ends rolling at v0 / (1 + I/(m r^2)) = 5/7 v0 with w r = n x v (phases stepped as the Stepper does)
    v0, g = 1.0, 50.0
    e = np.array([0.6, 0.0, -0.8])
    v = np.array([[0.0, 0.0, 0.0], v0 * e])
    w = np.zeros((2, 3))
    C, cell = one_contact()
    for _ in range(2000):
        v[1] -= dt * g * ny
        phases.warm_start(1, C, v, w, inv_m, inv_I, cell)
        phases.solve(1, C, v, w, inv_m, inv_I, cell, 0.3, 1e-14, 1, 100, False)
    vt = v[1] - (v[1] @ ny) * ny
    vend = float(np.linalg.norm(vt))
    dev = float(max(np.linalg.norm(vt / v0 - 5 / 7 * e), np.linalg.norm(w[1] * r - np.cross(ny, vt))))
    checks.append(Check("analytic3d", "sphere rolling speed after sliding / v0", vend / v0, abs(vend / v0 - 5 / 7),
                        "5/7 (sphere)", 5 / 7 - 1e-9, 5 / 7 + 1e-9, "exact", "rigid body + Coulomb",
                        abs(vend / v0 - 5 / 7) < 1e-9 and dev < 1e-9,
                        f"along the launch direction (0.6, 0, -0.8), w r = n x v: max deviation {dev:.1g}"))
    return checks


# --------------------------------------------------------------------------- report
def write_report(out: Path, checks: list[Check], extra: dict, size_name: str) -> None:
    import csv

    rows = [asdict(c) for c in checks]
    with open(out / "accuracy.csv", "w", newline="") as f:
        # (a run of --only speed_vs_error judges nothing: the header alone)
        w = csv.DictWriter(f, fieldnames=[fl.name for fl in fields(Check)])
        w.writeheader()
        w.writerows(rows)
    lines = [f"# cdsim accuracy ({size_name} size)", "",
             f"Machine: {extra.get('machine', '')}. Wall time {extra.get('wall_s', 0):.0f} s.", "",
             "| case | quantity | cdsim | +- | published | band | conf. | source | pass | note |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in checks:
        ok = {True: "PASS", False: "FAIL", None: "(not judged)"}[c.passed]
        band = f"[{c.low:g}, {c.high:g}]" if np.isfinite(c.high) else "-"
        err = f"{c.error:.2g}" if np.isfinite(c.error) else ""
        lines.append(f"| {c.case} | {c.quantity} | {c.value:.4g} | {err} | {c.reference} | {band} | {c.confidence} "
                     f"| {c.source} | {ok} | {c.note} |")
    (out / "accuracy.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (out / "accuracy.json").write_text(json.dumps(extra, indent=1, default=str), encoding="utf-8")


def plot_mu_of_inertial(out: Path, info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = info["points"]
    I = np.array([p["I"] for p in pts])
    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    axs[0].errorbar(I, [p["mu_star"] for p in pts], yerr=[2 * p["mu_star_err"] for p in pts], fmt="o", label="cdsim")
    x = np.linspace(0, I.max() * 1.1, 50)
    f = info["fit"]
    axs[0].plot(x, f["mu_min"] + f["b"] * x, "-", label=f"fit {f['mu_min']:.3f} + {f['b']:.2f} I")
    axs[0].plot(x, 0.25 + 1.1 * x, "k--", label="da Cruz 2005: 0.25 + 1.1 I")
    axs[0].set_xlabel("I")
    axs[0].set_ylabel(r"$\mu^* = \tau/\sigma_n$")
    axs[0].legend()
    axs[1].errorbar(I, [p["phi"] for p in pts], yerr=[2 * p["phi_err"] for p in pts], fmt="o")
    axs[1].plot(x, f["phi_max"] - f["a"] * x, "-", label=f"fit {f['phi_max']:.3f} - {f['a']:.2f} I")
    axs[1].plot(x, 0.81 - 0.3 * x, "k--", label="da Cruz 2005: 0.81 - 0.3 I")
    axs[1].set_xlabel("I")
    axs[1].set_ylabel("packing fraction")
    axs[1].legend()
    fig.tight_layout()
    fig.savefig(out / "mu_of_I.png", dpi=110)


def plot_shear(out: Path, infos: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(14, 3.8))
    for info in infos:
        s = info["log"][info["log"].stage == "shear"]
        lab = info["name"].replace("shear_", "")
        axs[0].plot(s.stage_strain_xy, -s.stress_xy / s.stress_yy, lw=0.7, label=lab)
        axs[1].plot(s.stage_strain_xy, s.packing_fraction, lw=0.7, label=lab)
        axs[2].plot(s.stage_strain_xy, s.coordination, lw=0.7, label=lab)
    axs[0].set_ylabel(r"$\tau/\sigma_n$")
    axs[1].set_ylabel("packing fraction")
    axs[2].set_ylabel("coordination")
    for ax in axs:
        ax.set_xlabel("shear strain")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "shear_steady.png", dpi=110)


def plot_shear_3d(out: Path, infos: list[dict]) -> None:
    """mu*, packing fraction and coordination (rattlers included: the log; removed: the snapshots) against the
    shear strain for the 3D shears, with the published bands and the start of the averaging window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = {"shear3d_frictionless": ((0.07, 0.13), (0.627, 0.651)), "shear3d_frictional": ((0.35, 0.40), (0.58, 0.60))}
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
    for k, info in enumerate(infos):
        s = info["log"][info["log"].stage == "shear"]
        lab = "mu = 0" if info["name"].endswith("frictionless") else "mu = 0.5"
        col = f"C{k}"
        axs[0].plot(s.stage_strain_xy, -s.stress_xy / s.stress_yy, lw=0.4, color=col, alpha=0.8, label=lab)
        axs[1].plot(s.stage_strain_xy, s.packing_fraction, lw=0.6, color=col, label=lab)
        axs[2].plot(s.stage_strain_xy, s.coordination, lw=0.4, color=col, alpha=0.6, label=f"{lab}, all grains")
        zf = np.array(info["z_frames"])
        axs[2].plot(zf[:, 0], zf[:, 1], "o", ms=3, color=col, label=f"{lab}, rattlers removed")
        for ax, (lo, hi) in zip(axs[:2], bands[info["name"]], strict=True):
            ax.axhspan(lo, hi, color=col, alpha=0.12)
        for ax in axs:
            ax.axvline(info["skip"], color="k", lw=0.5, ls=":")
    axs[0].set_ylabel(r"$\mu^* = -\sigma_{xy}/\sigma_{yy}$")
    axs[1].set_ylabel("packing fraction")
    axs[2].set_ylabel("coordination")
    for ax in axs:
        ax.set_xlabel("shear strain")
        ax.legend(fontsize=7)
    fig.suptitle("3D simple shear, I = 1e-3, constant sigma_yy (shaded: published bands)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "shear3d_steady.png", dpi=90)


def plot_force_pdf(out: Path, frame: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cdsim.post.analyze import force_pdf, force_tail_fit

    pdf = force_pdf(frame["normal_force"])
    fit = force_tail_fit(frame["normal_force"])
    fig, ax = plt.subplots(figsize=(5, 4))
    sel = pdf["count"] > 0
    ax.semilogy(pdf["center"][sel], pdf["density"][sel], "o", label="cdsim (mu = 0.5, jammed)")
    x = np.linspace(1, pdf["center"].max(), 30)
    ax.semilogy(x, fit["amplitude"] * np.exp(fit["beta"] * (1 - x)), "-",
                label=f"exp tail, beta = {fit['beta']:.2f} +- {fit['beta_err']:.2f}")
    ax.semilogy(x, fit["amplitude"] * np.exp(1.4 * (1 - x)), "k--", label="beta = 1.4 (Radjai 1996)")
    ax.set_xlabel("f / <f>")
    ax.set_ylabel("P(f / <f>)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "force_pdf.png", dpi=110)


def speed_vs_error(work: Path, size: dict, seed: int = 401) -> dict:
    """Solver tolerance x time step for the quasi-static shear (I = 1e-3, mu = 0.5): wall time per unit strain
    against the error of each observable relative to the tightest run (smallest dt, smallest tolerance).
    All runs shear the same jammed packing; observables are averages over the same strain window, so the
    errors mix the systematic effect of (tol, dt) with the divergence of chaotic trajectories; the latter
    is the floor visible between the tightest settings."""
    n = size["n_pareto"]
    prep = _case(n, BIDISPERSE, 0.5, [copy.deepcopy(COMPRESS)], seed, dt=1e-4, tol=1e-5, max_iterations=20000)
    _run(prep, work / "pareto_prep")
    state = work / "pareto_prep" / "checkpoint.h5"
    rate = inertial_rate(1e-3, 2.4e-3)
    rows = []
    for dt in size["pareto_dts"]:
        for tol in size["pareto_tols"]:
            stage = {"name": "shear", "until": {"strain_xy": size["pareto_strain"]},
                     "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "xy": {"strain_rate": rate}}}
            d = _case(n, BIDISPERSE, 0.5, [stage], seed, dt=dt, tol=tol, log_every=1, max_iterations=100000)
            name = f"pareto_dt{dt:g}_tol{tol:g}"
            res, log = _run(d, work / name, from_state=state)
            s = log[log.stage_strain_xy >= size["pareto_skip"]]
            sim_s = res.summary["timings"]["simulation_s"]
            rows.append({"dt": dt, "tol": tol, "wall_per_strain_s": sim_s / size["pareto_strain"],
                         "iterations": float(log.iterations.mean()),
                         "p": float(s.p.mean()), "mu_star": float((-s.stress_xy / s.stress_yy).mean()),
                         "phi": float(s.packing_fraction.mean()), "z": float(s.coordination.mean()),
                         "max_overlap_d": float(log.max_overlap.max() / 2.4e-3),
                         "residual": float(log.residual.mean()),
                         "sigma_yy_dev": float((s.stress_yy / P0 - 1).abs().mean())})
    ref = min(rows, key=lambda r: (r["dt"], r["tol"]))
    for r in rows:
        r["err_p"] = abs(r["p"] - ref["p"]) / P0
        r["err_mu_star"] = abs(r["mu_star"] - ref["mu_star"])
        r["err_phi"] = abs(r["phi"] - ref["phi"])
        r["err_z"] = abs(r["z"] - ref["z"])
    return {"rows": rows, "reference": {"dt": ref["dt"], "tol": ref["tol"]}, "n": n,
            "strain": size["pareto_strain"]}


def plot_pareto(out: Path, info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = info["reference"]
    rows = [r for r in info["rows"] if not (r["dt"] == ref["dt"] and r["tol"] == ref["tol"])]
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, lab in ((axs[0], "err_mu_star", r"|$\Delta\mu^*$|"), (axs[1], "err_phi", "|Δ packing fraction|"),
                         (axs[2], "max_overlap_d", "max overlap / <d>")):
        dts = sorted({r["dt"] for r in rows})
        for k, dt in enumerate(dts):
            rr = sorted([r for r in rows if r["dt"] == dt], key=lambda r: r["tol"])
            ax.loglog([r["wall_per_strain_s"] for r in rr], [max(r[key], 1e-8) for r in rr], "o-", color=f"C{k}",
                      label=f"dt = {dt:g} s")
            for r in rr:
                ax.annotate(f"{r['tol']:g}", (r["wall_per_strain_s"], max(r[key], 1e-8)), fontsize=7)
        # Pareto front: points not dominated in (time, error)
        pts = sorted(rows, key=lambda r: r["wall_per_strain_s"])
        front, best = [], np.inf
        for r in pts:
            if r[key] < best:
                front.append(r)
                best = r[key]
        ax.loglog([r["wall_per_strain_s"] for r in front], [max(r[key], 1e-8) for r in front], "k--", lw=0.8,
                  label="Pareto front")
        ax.set_xlabel("wall time per unit strain [s]")
        ax.set_ylabel(lab)
        ax.legend(fontsize=8)
    fig.suptitle(f"Speed against error: quasi-static shear, N = {info['n']}, labels = solver tolerance, "
                 f"reference dt = {info['reference']['dt']:g}, tol = {info['reference']['tol']:g}")
    fig.tight_layout()
    fig.savefig(out / "speed_vs_error.png", dpi=110)


def write_pareto(out: Path, info: dict) -> None:
    import csv

    rows = info["rows"]
    with open(out / "speed_vs_error.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = ["| dt [s] | tol | wall/strain [s] | iterations | err p / p0 | err mu* | err phi | err z | "
             "max overlap / d | residual | mean dev sigma_yy |", "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['dt']:g} | {r['tol']:g} | {r['wall_per_strain_s']:.3g} | {r['iterations']:.0f} | "
                     f"{r['err_p']:.2g} | {r['err_mu_star']:.2g} | {r['err_phi']:.2g} | {r['err_z']:.2g} | "
                     f"{r['max_overlap_d']:.2g} | {r['residual']:.2g} | {r['sigma_yy_dev']:.2g} |")
    (out / "speed_vs_error.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


CASES = ("analytic", "jam_frictionless", "jam_frictional", "force_tail", "shear_frictionless", "shear_frictional",
         "mu_of_I", "speed_vs_error", "analytic3d", "jam3d_frictionless", "shear3d_frictionless", "shear3d_frictional",
         "jam3d_study", "shear3d_study", "walls_column", "wall_effect", "walls_mu_of_I")
OPT_IN = ("jam3d_study", "shear3d_study")  # explanations of a difference, run only when named with --only
#: run at the full size, and at the quick size only when named (the plane shears take minutes; the two other wall
#: cases are checked at a smaller size by tests/test_walls.py, so the CI size of the harness leaves them out)
FULL_ONLY = ("walls_column", "wall_effect", "walls_mu_of_I")


def main(quick: bool = False, out: str | Path = "runs/bench_accuracy", only: list[str] | None = None) -> list[Check]:
    import os
    import platform

    size_name = "quick" if quick else "full"
    size = SIZES[size_name]
    out = Path(out)
    work = out / "runs"
    work.mkdir(parents=True, exist_ok=True)
    todo = set(only or [c for c in CASES if c not in OPT_IN and not (quick and c in FULL_ONLY)])
    if "force_tail" in todo:
        todo.add("jam_frictional")
    t0 = time.perf_counter()
    checks: list[Check] = []
    extra: dict = {"size": size_name, "sizes": size,
                   "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                              f"{platform.platform()}"}
    if "analytic" in todo:
        checks += analytic_checks()
    if "jam_frictionless" in todo:
        c, info = case_jamming(work, size, 0.0)
        checks += c
        extra["jam_frictionless"] = {k: v for k, v in info.items() if k != "frame"}
    if "jam_frictional" in todo:
        c, info = case_jamming(work, size, 0.5)
        checks += c
        extra["jam_frictional"] = {k: v for k, v in info.items() if k != "frame"}
        if "force_tail" in todo:
            checks += case_force_tail(info)
            plot_force_pdf(out, info["frame"])
    shear_infos = []
    for name, mu in (("shear_frictionless", 0.0), ("shear_frictional", 0.5)):
        if name in todo:
            c, info = case_shear(work, size, mu)
            checks += c
            shear_infos.append(info)
            extra[name] = {"obs": info["obs"], "wall_s": info["wall_s"], "rate": info["rate"]}
    if shear_infos:
        plot_shear(out, shear_infos)
    if "mu_of_I" in todo:
        c, info = case_mu_of_inertial(work, size)
        checks += c
        extra["mu_of_I"] = info
        plot_mu_of_inertial(out, info)
    if "speed_vs_error" in todo:
        info = speed_vs_error(work, size)
        extra["speed_vs_error"] = info
        write_pareto(out, info)
        plot_pareto(out, info)
    if "analytic3d" in todo:
        checks += analytic_checks_3d()
    if "jam3d_frictionless" in todo:
        c, info = case_jamming_3d(work, size)
        checks += c
        extra["jam3d_frictionless"] = {k: v for k, v in info.items() if k != "frame"}
    shear3d_infos = []
    for name, mu in (("shear3d_frictionless", 0.0), ("shear3d_frictional", 0.5)):
        if name in todo:
            c, info = case_shear_3d(work, size, mu)
            checks += c
            shear3d_infos.append(info)
            extra[name] = {k: v for k, v in info.items() if k != "log"}
    if shear3d_infos:
        plot_shear_3d(out, shear3d_infos)
    if "shear3d_study" in todo:
        c, info = shear3d_study(work, size)
        checks += c
        extra["shear3d_study"] = info
        main_pts = [(0.0, 1e-3, o["mu_star"], o["mu_star_err"], o["phi"], o["phi_err"], f"N = {size['n_shear3d']}")
                    for o in [extra.get("shear3d_frictionless", {}).get("obs")] if o]
        plot_shear3d_study(out, info, main_pts)
    if "jam3d_study" in todo:
        c, info = jam3d_study(work, size)
        checks += c
        extra["jam3d_study"] = info
        pts = [(size["n_jam3d"], extra["jam3d_frictionless"]["phis"][0], "jam3d_frictionless (judged row)", "D")] \
            if "jam3d_frictionless" in extra else []
        plot_jam3d_study(out, info, pts)
    if todo & {"walls_column", "wall_effect", "walls_mu_of_I"}:
        from cdsim import bench_walls

        wsize = bench_walls.WALL_SIZES[size_name]
        extra["wall_sizes"] = wsize
        if "walls_column" in todo:
            c, info = bench_walls.case_column(work, wsize)
            checks += c
            extra["walls_column"] = info
        if "wall_effect" in todo:
            c, info = bench_walls.case_wall_effect(work, wsize)
            checks += c
            extra["wall_effect"] = info
            bench_walls.plot_wall_effect(out, info)
        if "walls_mu_of_I" in todo:
            c, info = bench_walls.case_walls_mu_of_inertial(work, wsize, extra.get("mu_of_I", {}).get("points"),
                                                            judge=size["judge_statistics"])
            checks += c
            extra["walls_mu_of_I"] = info
            bench_walls.plot_walls_mu_of_inertial(out, info, extra.get("mu_of_I"))
    extra["wall_s"] = time.perf_counter() - t0
    write_report(out, checks, extra, size_name)
    return checks
