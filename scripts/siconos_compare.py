#!/usr/bin/env python
"""cdsim NLGS against Siconos' 2D NSGS on the same per-step frictional contact problems (issue 6).

    python scripts/siconos_compare.py [--n 500] [--steps 4] [--tol 1e-4 1e-6] [--out runs/siconos_compare]

1. A dense sheared packing (cdsim.bench_speed.prepare: gas at phi 0.8, compressed at 1e4 Pa, sheared),
   then a few steps of strain-controlled shear (mu = 0.5); the contact problem of each step is captured
   as cdsim's solve phase received it (cdsim.bench_speed.CapturePhases) and exported as u = W r + q
   ([n, t] blocks, impulses; cdsim/export_fc.py), with the warm start as r0.
2. Siconos (Debian python3-siconos, only importable from /usr/bin/python3: installed with apt-get when
   missing) solves each problem with SICONOS_FRICTION_2D_NSGS to tolerance tol through
   ../shared/tools/siconos_fc.py (its 2D driver densifies W), from r0.
3. cdsim solves exactly that problem (same contacts, same free velocities, same warm start) with its
   NLGS sweep (cdsim/core/sweep.py, the kernel a run uses) until its natural-map residual
   (contact.natural_residual) (the same formula, |r - Proj_K(r - u~)| / (1 + |q|), De Saxce
   u~) is <= the one Siconos reached; that number of sweeps is then timed without residual checks.
Reported per problem: contacts, iterations and time of both, the ratio cdsim/Siconos, and the solution
difference max|r_cdsim - r_siconos| / max r_n. Written to <out>/siconos.md and siconos.csv.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOOL = ROOT.parent / "shared" / "tools" / "siconos_fc.py"
SYS_PY = "/usr/bin/python3"


def ensure_siconos() -> None:
    ok = subprocess.run([SYS_PY, "-c", "import siconos.numerics"], capture_output=True).returncode == 0
    if ok:
        return
    if shutil.which("apt-get") is None:
        raise SystemExit("python3-siconos is missing and apt-get is not available")
    print("installing python3-siconos with apt-get ...")
    subprocess.run(["apt-get", "update"], check=True)
    subprocess.run(["apt-get", "install", "-y", "python3-siconos"], check=True)


def siconos_solve(prob_path: Path, sol_path: Path, tol: float, maxiter: int) -> dict:
    r = subprocess.run([SYS_PY, str(TOOL), "solve", str(prob_path), "--out", str(sol_path), "--tol", str(tol),
                        "--maxiter", str(maxiter)], capture_output=True, text=True)
    if not sol_path.exists():
        raise RuntimeError(f"siconos failed:\n{r.stdout}\n{r.stderr}")
    z = np.load(sol_path)
    return {k: z[k] for k in z.files}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=250, help="grains (250 .. 1000: Siconos' 2D driver wants a dense W)")
    ap.add_argument("--steps", type=int, default=4, help="captured steps (problems)")
    ap.add_argument("--every", type=int, default=5, help="capture every k-th step")
    ap.add_argument("--tol", type=float, nargs="+", default=[1e-5, 1e-6], help="Siconos tolerances")
    ap.add_argument("--maxiter", type=int, default=100000)
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats of the cdsim solve (median)")
    ap.add_argument("--out", default="runs/siconos_compare")
    a = ap.parse_args(argv)

    from cdsim import bench_speed as bs
    from cdsim import phases
    from cdsim.core import sweep
    from cdsim.core.contact import DIM, natural_residual
    from cdsim.export_fc import export_problem, natural_map_residual, save_npz

    ensure_siconos()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    case, st = bs.prepare(a.n, 0.5, 11, out / "packings", 300, 200)
    pbs = bs.capture_problems(case, st, a.steps * a.every, every=a.every)
    # warm the kernels
    bs.solve_variant(pbs[0], "forward", 1e-3, 10)
    rows = []
    for k, pb in enumerate(pbs):
        prob = export_problem(pb)
        path = out / f"problem_{k}.npz"
        save_npz(path, prob)
        # cdsim with its own default stopping rule, for reference
        it_def, _, wk_def = bs.solve_variant(pb, "forward", pb.tol, 100000)
        r_def = wk_def.r()
        res_def = natural_map_residual(prob["W"], prob["q"], prob["mu"], r_def)
        for tol in a.tol:
            sol = siconos_solve(path, out / f"solution_{k}_{tol:g}.npz", tol, a.maxiter)
            target = float(sol["residual_natural"])
            # sweeps to reach Siconos' residual (checked after each sweep), then timed without the checks
            wk = bs.Work(pb)
            its = None
            scale = 1.0 + float(np.linalg.norm(prob["q"]))
            kernel = phases.SWEEP_KERNEL[pb.dim]
            no_perm = np.zeros(0, np.int64)
            for it in range(1, 200001):
                sweep.sweep(kernel, DIM[wk.v.shape[1]], 0, pb.n, 1, no_perm, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I,
                            wk.cell, wk.mu, 1.0, wk.mu != 0.0)
                res = math_sqrt(natural_residual(DIM[wk.v.shape[1]], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.hdot)) / scale
                if res <= target:
                    its = it
                    break
            r_c = wk.r()
            res_c = natural_map_residual(prob["W"], prob["q"], prob["mu"], r_c)
            t_c = bs.time_fixed_iterations(pb, "forward", its, repeats=a.repeats) if its else float("nan")
            pn_max = float(np.max(sol["r"][0::prob["dim"]])) or 1.0
            diff = float(np.max(np.abs(r_c - sol["r"]))) / pn_max
            row = dict(problem=k, contacts=pb.n, siconos_tol=tol, siconos_info=int(sol["info"]),
                       siconos_iterations=int(sol["iterations"]), siconos_time_s=float(sol["time_s"]),
                       siconos_residual=target, cdsim_iterations=its or -1, cdsim_time_s=t_c, cdsim_residual=res_c,
                       ratio_time=t_c / float(sol["time_s"]), ratio_iterations=(its or np.nan) / int(sol["iterations"]),
                       siconos_ms_per_iteration=1e3 * float(sol["time_s"]) / max(1, int(sol["iterations"])),
                       cdsim_ms_per_iteration=1e3 * t_c / its if its else float("nan"),
                       solution_difference=diff, cdsim_default_rule_iterations=it_def,
                       cdsim_default_rule_residual=res_def)
            rows.append(row)
            print("  " + ", ".join(f"{kk}={vv:.4g}" if isinstance(vv, float) else f"{kk}={vv}"
                                   for kk, vv in row.items()), flush=True)
    with open(out / "siconos.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        wr.writeheader()
        wr.writerows(rows)
    cols = ["problem", "contacts", "siconos_tol", "siconos_iterations", "siconos_time_s", "siconos_residual",
            "cdsim_iterations", "cdsim_time_s", "cdsim_residual", "ratio_time", "ratio_iterations",
            "siconos_ms_per_iteration", "cdsim_ms_per_iteration", "solution_difference"]
    lines = [f"# cdsim NLGS vs Siconos 2D NSGS (N = {a.n}, mu = 0.5, {time.strftime('%Y-%m-%d %H:%M')})", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    for tol in a.tol:
        sel = [r for r in rows if r["siconos_tol"] == tol and r["cdsim_iterations"] > 0]
        if sel:
            lines += ["", f"tol {tol:g}: median time ratio cdsim/Siconos = "
                          f"{np.median([r['ratio_time'] for r in sel]):.4g}, iterations ratio = "
                          f"{np.median([r['ratio_iterations'] for r in sel]):.3g}"]
    (out / "siconos.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


def math_sqrt(x: float) -> float:
    return float(np.sqrt(x))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
