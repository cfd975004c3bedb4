"""Speed against error of the observables at N = 10^3 (issue 13: the study of README "Accuracy", N = 150, redone
on a larger sample): a steady shear continued from a run folder's checkpoint at several solver tolerances, each
observable's mean over the same strain window compared with that of the tightest setting.

    python scripts/observables_study.py runs/yade_aa/q1e-4_s1 --tols 1e-2 1e-3 3e-4 1e-4 --aa-tols 3e-4 1e-4 \\
        --ref-tol 1e-5 --out runs/observables_1e3

RUN is a run folder, or a packing of scripts/genuine_packing.py (STATE.h5: its shear at constant sigma_yy, I ~ 1e-3,
dt = 2e-4 s ~ 0.2 t_i, continued; 100 steps into the shear, not yet steady, but every setting starts from it):

    python scripts/observables_study.py runs/genuine2d/genuine_2d_N10000_mu0.5_s1.h5 --tols 1e-3 \\
        --aa-tols 1e-3 3e-4 --ref-tol 1e-4 --strain 0.05 --skip 0.005 --out runs/observables_2d_1e4

The run folder holds case.toml and checkpoint.h5 of a steady shear (runs/yade_aa/q1e-4_s1: the quasi-2D YADE case
of docs/solver.md, 1000 disks, mu = 0.5, sigma_yy = 10 kPa, I = 1e-3, dt = 0.1 t_i, after unit strain); its
last stage is continued for --strain, under each setting the same state and steps (the change rule `quad` at the
tolerance, max_iterations --max-it; --acceleration for all, --ref-acceleration for the reference only: its time
is not compared). Observables, averaged over the steps past --skip of strain: p = tr(sigma)/d over the target
normal stress, mu* = -sigma_xy / sigma_yy (bench_accuracy's sign), phi, z = 2 (contacts with P_n > 0) / N; each with
the standard error of 10 block means (the noise of one trajectory). Errors are against the reference run;
the trajectories are chaotic, so between the tight settings they level off at the noise floor that the
standard errors show. Writes OUT/observables.json and OUT/observables.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

BLOCKS = 10


def block_se(x: np.ndarray) -> float:
    b = np.array_split(np.asarray(x), BLOCKS)
    m = np.array([c.mean() for c in b if len(c)])
    return float(m.std(ddof=1) / np.sqrt(len(m))) if len(m) > 1 else float("nan")


def shear(run: Path, tol: float, max_it: int, acceleration: str, strain: float, skip: float, log=print,
          dt_scale: float = 1.0) -> dict:
    from genuine_packing import friction_of, genuine_case

    from cdsim import bench_speed as bs
    from cdsim.config import load_case
    from cdsim.io.checkpoint import load_state

    with tempfile.TemporaryDirectory() as tmp:
        if run.is_file():   # a packing of scripts/genuine_packing.py: its shear at constant sigma_yy continued
            st, _ = load_state(run)
            case = genuine_case(st.dim, st.n, friction_of(run), 1,
                                {"criterion": "quad", "tolerance": tol, "max_iterations": max_it,
                                 "acceleration": acceleration})
        else:
            case = load_case(run / "case.toml", ['solver.criterion="quad"', f"solver.tolerance={tol!r}",
                                                 f"solver.max_iterations={max_it}",
                                                 f'solver.acceleration="{acceleration}"', f'output.directory="{tmp}"'])
            st, _ = load_state(run / "checkpoint.h5")
        stage = case.stages[-1]
        dt = (stage.dt or case.simulation.dt) * dt_scale
        if dt_scale != 1.0:   # the same shear at another time step (the stage's dt, which the Stepper reads)
            case.stages[-1] = stage = stage.model_copy(update={"dt": dt})
        rate = abs(float(stage.control["xy"].strain_rate))
        target = float(stage.control["yy"].stress)
        steps = int(round(strain / (rate * dt)))
        first = int(round(skip / (rate * dt)))
        warm = bs.clone(st)   # one step on a copy first: numba's compilation or cache load stays out of the time
        bs.make_stepper(case, warm, len(case.stages) - 1).step(warm)
        stp = bs.make_stepper(case, st, len(case.stages) - 1)
        d = st.dim
        obs = {"p": [], "mu_star": [], "phi": [], "z": []}
        sweeps, capped = [], 0
        t0 = time.perf_counter()
        for k in range(steps):
            rep = stp.step(st)
            sweeps.append(rep.iterations)
            capped += rep.iterations >= max_it
            if k >= first:
                s = rep.sigma
                obs["p"].append(np.trace(s) / d / target)
                obs["mu_star"].append(-s[0, 1] / s[1, 1])
                obs["phi"].append(stp.packing_fraction(st))
                obs["z"].append(rep.coordination)
            if (k + 1) % max(1, steps // 5) == 0:
                log(f"    tol {tol:g}: step {k + 1}/{steps}, {np.mean(sweeps):.0f} sweeps per step, "
                    f"{time.perf_counter() - t0:.0f} s")
        wall = time.perf_counter() - t0
    row = {"tol": tol, "acceleration": acceleration, "dt_scale": dt_scale, "dt": dt,
           "steps": steps, "wall_per_strain_s": wall / strain,
           "sweeps": float(np.mean(sweeps)), "capped": capped / steps}
    for key, x in obs.items():
        row[key] = float(np.mean(x))
        row[key + "_se"] = block_se(x)
    return row


def row_spec(spec: str, acceleration: str) -> tuple[float, str, float]:
    """(tol, acceleration, dt scale) of a --rows entry TOL[:anderson|:none][@SCALE]."""
    head, _, scale = spec.partition("@")
    tol, _, acc = head.partition(":")
    if acc not in ("", "none", "anderson"):
        raise SystemExit(f"--rows {spec}: the acceleration must be 'none' or 'anderson'")
    return float(tol), acc or acceleration, float(scale) if scale else 1.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 3e-4, 1e-4])
    ap.add_argument("--ref-tol", type=float, default=1e-5)
    ap.add_argument("--max-it", type=int, default=20000)
    ap.add_argument("--acceleration", choices=("none", "anderson"), default="none")
    ap.add_argument("--aa-tols", type=float, nargs="*", default=[], help="more rows, with the acceleration")
    ap.add_argument("--ref-acceleration", choices=("none", "anderson"), default="anderson")
    ap.add_argument("--rows", nargs="*", default=[], metavar="TOL[:anderson][@SCALE]",
                    help="more rows: a tolerance, optionally with the acceleration and the stage's time step scaled "
                         "by SCALE (1e-3@0.5: the default rule at half the time step)")
    ap.add_argument("--strain", type=float, default=0.2)
    ap.add_argument("--skip", type=float, default=0.02)
    ap.add_argument("--out", type=Path, default=Path("runs/observables"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    settings = ([(t, a.acceleration, 1.0) for t in a.tols] + [(t, "anderson", 1.0) for t in a.aa_tols]
                + [row_spec(r, a.acceleration) for r in a.rows])
    for tol, acc, scale in settings + [(a.ref_tol, a.ref_acceleration, 1.0)]:
        print(f"tolerance {tol:g} ({acc}, dt x {scale:g}):", flush=True)
        rows.append(shear(a.run, tol, a.max_it, acc, a.strain, a.skip, log=lambda s: print(s, flush=True),
                          dt_scale=scale))
        r = rows[-1]
        print(f"  {r['wall_per_strain_s']:.0f} s per unit strain, {r['sweeps']:.0f} sweeps per step "
              f"({r['capped']:.0%} at the cap); p {r['p']:.4f}, mu* {r['mu_star']:.4f}, phi {r['phi']:.5f}, "
              f"z {r['z']:.3f}", flush=True)
        (a.out / "observables.json").write_text(json.dumps({"run": str(a.run), "rows": rows}, indent=1))
    ref = rows[-1]
    lines = [f"Observables against the reference (quad {ref['tol']:g}, {ref['acceleration']}), {a.run}, strain "
             f"{a.strain:g} (window from {a.skip:g}); +- the standard error of one run (10 blocks)", "",
             "| tol | s / unit strain | sweeps / step | at cap | err p/p0 | err mu* | err phi | err z | z |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = {k: abs(r[k] - ref[k]) for k in ("p", "mu_star", "phi", "z")}
        scale = r.get("dt_scale", 1.0)
        name = (f"{r['tol']:g}{' anderson' if r['acceleration'] == 'anderson' else ''}"
                f"{'' if scale == 1.0 else f', dt x {scale:g}'}{' (ref)' if r is ref else ''}")
        lines.append(f"| {name} | {r['wall_per_strain_s']:.0f} | {r['sweeps']:.0f} | {r['capped']:.0%} | "
                     f"{e['p']:.4f} ± {r['p_se']:.4f} | {e['mu_star']:.4f} ± {r['mu_star_se']:.4f} | "
                     f"{e['phi']:.5f} ± {r['phi_se']:.5f} | {e['z']:.3f} ± {r['z_se']:.3f} | {r['z']:.3f} |")
    (a.out / "observables.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
