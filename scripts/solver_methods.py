"""The contact solvers at equal residual: Gauss-Seidel (nlgs) against Anderson-accelerated Gauss-Seidel
(nlgs-aa, cdsim/core/anderson.py), APGD (cdsim/core/apgd.py) and, on frictionless problems, semismooth Newton
(cdsim/newton.py), on the same captured problems, from the same warm start.

Problems as in scripts/stopping_study.py (a dense packing compressed to P0 = 1e4 Pa, sheared 50 steps at
constant sigma_yy, the next steps' problems captured with the Stepper's warm start: the cell is a body of
both solves). For each target residual (the log's residual: rms scaled natural-map residual / mean normal
impulse) each method runs to it (nlgs and nlgs-aa with the residual rule, checked every max(8, k/10) sweeps; APGD and
Newton check every iteration) and reports its iterations and CPU time; with mu = 0 also the relative impulse
error against the converged solution (APGD at 1e-12), and for every method the stress difference from
nlgs's (the frictional impulses are not unique: docs/solver.md).

    python scripts/solver_methods.py --dim 2 3 --n 1000 10000 --friction 0 0.5 --out runs/solver_methods
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdsim import bench_speed as bs  # noqa: E402
from cdsim import newton, phases  # noqa: E402
from cdsim.core.sweep import RULE_RESIDUAL  # noqa: E402

sys.path.insert(0, str(ROOT / "scripts"))
from stopping_study import grouped, medians, save_table, scene_problems  # noqa: E402


def run(pb, method, tol, max_it, ws, threads=2):
    wk = bs.Work(pb)
    t0 = time.process_time()
    w0 = time.perf_counter()
    if method == "nlgs2":
        import numba

        from cdsim.core.sweep import strip_blocks

        numba.set_num_threads(threads)
        perm = np.zeros(pb.n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        strip_blocks(pb.n, wk.C.i, wk.C.j, pb.s, threads, perm, bstart)
        it, conv, res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                     RULE_RESIDUAL, 1.0, wk.mu != 0.0, order=perm,
                                     blocks=(bstart, threads, np.zeros((threads, 4))))
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    elif method == "nlgs-aa":
        aw = wk.anderson_work()
        it, conv, res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                     RULE_RESIDUAL, 1.0, wk.mu != 0.0, anderson_work=aw)
    elif method == "newton":
        it, conv, res = newton.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, 200)
    elif method == "apgd":
        it, conv, res = phases.solve_apgd(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                          ws)
    else:
        it, conv, res = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                     RULE_RESIDUAL, 1.0, wk.mu != 0.0)
    t = time.process_time() - t0
    wall = time.perf_counter() - w0
    M = np.zeros((pb.dim, pb.dim))
    phases.contact_report(pb.n, wk.C, wk.mu, wk.v, wk.w, wk.cell.hdot, bs.DT, M)
    return dict(iterations=int(it), converged=bool(conv), residual=float(res), cpu_s=t, wall_s=wall), wk.C.P.copy(), M


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, nargs="+", default=[2])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--friction", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--problems", type=int, default=2)
    ap.add_argument("--targets", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5, 1e-6])
    ap.add_argument("--targets-frictional", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5],
                    help="targets with mu > 0 (Gauss-Seidel stagnates near 1e-5 there: docs/solver.md)")
    ap.add_argument("--max-it", type=int, default=50000)
    ap.add_argument("--threads", action="store_true", help="compare the serial sweep with the block-parallel "
                    "sweep on 2 threads instead (nlgs2; wall time, on a quiet machine)")
    ap.add_argument("--tile", type=int, nargs="+", default=None, help="build N from the N / prod packing tiled "
                    "this many times per axis (e.g. --n 100000 --tile 2 5 1), sheared 10 steps")
    ap.add_argument("--newton-max", type=int, default=5000, help="largest contact count given to Newton (its "
                    "sparse factorisations grow faster than N)")
    ap.add_argument("--state", type=Path, nargs="+", default=[],
                    help="genuine packings of scripts/genuine_packing.py (instead of --dim/--n/--friction's "
                         "prepared ones): the problems of the shear continued from each")
    ap.add_argument("--methods", nargs="+", default=None, help="the methods to run besides nlgs (nlgs-aa: "
                    "Anderson-accelerated Gauss-Seidel, apgd, newton; default all)")
    ap.add_argument("--ref-tol", type=float, default=1e-12, help="residual of the frictionless APGD reference")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "bench_cache")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "solver_methods")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for _, dim, n, mu, pbs, _info in scene_problems(a, (lambda d: tuple(a.tile[:d])) if a.tile else None):
        for ip, pb in enumerate(pbs):
            ws = phases.APGDWork(dim, pb.n, pb.v0.shape[0])
            ref = None
            newton_ok = mu == 0.0 and pb.n <= a.newton_max
            methods = ("nlgs", "nlgs-aa", "apgd", "newton") if newton_ok else ("nlgs", "nlgs-aa", "apgd")
            if a.methods:
                methods = tuple(m for m in methods if m in a.methods or m == "nlgs")
            if a.threads:
                methods = ("nlgs", "nlgs2")   # serial against the block-parallel sweep, wall time
            for method in methods:   # load each compiled solve once (numba's cache), outside the timings
                run(pb, method, 1e-1, 20, ws)
                ws.lip[0] = 0.0
            if mu == 0.0:
                r, ref, _ = run(pb, "apgd", a.ref_tol, 200000, ws)
                print(f"  problem {ip}: {pb.n} contacts, reference (APGD) {r['iterations']} iterations, "
                      f"residual {r['residual']:.1e}", flush=True)
            for tol in (a.targets if mu == 0.0 else a.targets_frictional):
                out = {}
                for method in methods:
                    ws.lip[0] = 0.0
                    r, P, M = run(pb, method, tol, a.max_it, ws)
                    r.update(dim=dim, N=n, mu=mu, problem=ip, contacts=pb.n, method=method, target=tol)
                    if ref is not None:
                        r["err_l2"] = float(np.linalg.norm(P - ref) / np.linalg.norm(ref))
                    out[method] = (r, P, M)
                    rows.append(r)
                Mg = out["nlgs"][2]
                p = np.trace(Mg) / dim
                line = f"    residual {tol:.0e}:"
                for method in methods:
                    r = out[method][0]
                    r["stress_diff"] = float(np.abs(out[method][2] - Mg).max() / p)
                    tk = "wall_s" if a.threads else "cpu_s"
                    r["speedup"] = out["nlgs"][0][tk] / max(r[tk], 1e-9)
                    line += (f" | {method} {r['iterations']} it {r['cpu_s']:.2f} s CPU {r['wall_s']:.2f} s wall"
                             f"{'' if r['converged'] else ' (capped)'} x{r['speedup']:.2f}"
                             + (f" err {r['err_l2']:.1e}" if ref is not None else "")
                             + f" dsigma {r['stress_diff']:.1e}")
                print(line, flush=True)
        (a.out / "rows.json").write_text(json.dumps(rows, indent=1))
    write_table(a.out, rows)
    return 0


def write_table(out, rows):
    """Medians over the problems of each (d, mu, residual, N, method)."""
    lines = ["| d | mu | residual | N | method | iterations | CPU s | wall s | speed-up vs nlgs | impulse error | "
             "stress vs nlgs / p |", "|" + "---|" * 11]
    order = ("nlgs", "nlgs-aa", "nlgs2", "apgd", "newton")
    for k, g in grouped(rows, ("dim", "mu", "target", "N", "method"),
                        lambda k: (k[0], k[1], -k[2], k[3], order.index(k[4]))):
        med = medians(g, ("iterations", "cpu_s", "wall_s", "speedup", "stress_diff"))
        capped = sum(not r["converged"] for r in g)
        err = f"{np.median([r['err_l2'] for r in g]):.1e}" if "err_l2" in g[0] else "–"
        lines.append(f"| {k[0]} | {k[1]:g} | {k[2]:.0e} | {k[3]} | {k[4]} | {med['iterations']:.0f}"
                     f"{f' ({capped} capped)' if capped else ''} | {med['cpu_s']:.3f} | {med['wall_s']:.3f} | "
                     f"{med['speedup']:.2f} | {err} | "
                     f"{med['stress_diff']:.1e} |")
    save_table(out, lines)


if __name__ == "__main__":
    sys.exit(main())
