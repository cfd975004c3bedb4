#!/usr/bin/env python
"""cdsim NLGS against Siconos NSGS on the same FCLIB files (issues 6 and 13): the fair peer comparison.

    python scripts/siconos_compare.py [--dims 2 3] [--sizes 1000 10000] [--mu 0 0.5] [--steps 3] [--every 5]
                                      [--levels 1 0.01] [--repeats 3] [--out runs/siconos_compare]

1. Problems: a dense sheared packing per (d, N, mu) (cdsim.bench_speed.prepare: gas, compressed at 1e4 Pa,
   sheared 200 steps; reused from runs/bench_speed[_3d]/packings when cached there), then ``steps`` steps of
   strain-controlled simple shear at an xy rate of 1 /s (every other component at rate 0: constant volume,
   also in 3D), ``every`` steps apart. Each step's contact problem is written as an FCLIB file by cdsim's
   exporter (cdsim.fclib.export_next_step, the code of ``cdsim export-problem``; docs/fclib.md): W sparse,
   q, mu, the warm start as guess 1, cdsim's default-rule solution as the solution.
2. Siconos 4.4 (Debian's python3-siconos, importable only by /usr/bin/python3; installed here with apt-get
   when missing) runs in a worker process (this script with --worker, under /usr/bin/python3), reads the same
   file, stores W as a SparseBlockStructuredMatrix (SBM_from_csparse + NM_new_SBM, blocks d x d: fc2d's
   sparse-block path, and fc3d's faster storage - a CSC W (NM_SPARSE) measured 1.9x slower per iteration on a
   3D 10^4 problem) and solves it with SICONOS_FRICTION_2D_NSGS / SICONOS_FRICTION_3D_NSGS, default options
   (3D: local solver FC3D_ONECONTACT_NSN_GP_HYBRID), from the warm start (guess 1), to tolerance
   ``level x R_run``, R_run the residual of cdsim's default stopping rule on that problem (the accuracy a run
   delivers; level 1: the same, 0.01: 100 times tighter).
3. ONE residual formula judges both sides, evaluated here on u = W r + q from the file's W and q:
   cdsim.export_fc.natural_map_residual, |r - Proj_K(r - u~)| / (1 + |q|), u~ = u + mu |u_t| e_n (De Saxce),
   K the Coulomb cones. R_sic = that formula on Siconos' r (not Siconos' own report). cdsim runs its NLGS
   sweep (cdsim/core/sweep.py, the kernel a run uses) on the captured problem of the same step (same contacts,
   free velocities, warm start: cdsim.bench_speed.Problem; the file's q is checked equal to it) until that
   formula on its r is <= R_sic (1 + 1e-9) (after each sweep; the kernel's own residual, the same formula on
   the grains, only decides when to evaluate it); that many sweeps are then timed without checks. (Both are
   projected Gauss-Seidel in the file's contact order with the exact local solution: their iterates agree to
   round-off, and the counts come out equal.)
4. Times: process CPU time (time.process_time, both processes), Siconos' driver call (its own stopping test
   included) against cdsim's fixed number of sweeps, interleaved repeat by repeat (Siconos, cdsim, Siconos,
   ...), medians; a Siconos solve over ``--long`` CPU seconds is timed once. Solution difference:
   max|r_cdsim - r_siconos| / max r_n.

Writes <out>/siconos.md (the table, medians over the problems of a row), siconos.csv (one row per problem and
level) and the FCLIB files under <out>/fclib.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SYS_PY = "/usr/bin/python3"
APT = ["python3-siconos", "python3-h5py", "python3-scipy"]
REPLY = "@@cdsim@@ "   # prefix of the worker's replies (Siconos' C code may print on stdout too)
SLACK = 1e-9           # relative: cdsim stops at residual <= R_sic (1 + SLACK)


# --------------------------------------------------------------------------- the Siconos side (/usr/bin/python3)
def worker() -> int:
    """Line protocol on stdin/stdout: {"op": "load", "path", "local"} -> SBM storage of the file's W;
    {"op": "solve", "tol", "maxiter", "out"} -> NSGS from the file's guess 1, r saved to out (.npy)."""
    import siconos.numerics as sn

    from cdsim.fclib import read_fclib

    cur: dict = {}

    def load(path, local="default"):
        p = read_fclib(path)
        d = p["dim"]
        Wc = p["W"].tocsc()
        Wc.indices = Wc.indices.astype(np.int64)
        Wc.indptr = Wc.indptr.astype(np.int64)
        m = Wc.shape[0]
        t0 = time.process_time()
        info, sbm = sn.SBM_from_csparse(d, sn.NM_csc(sn.NumericsMatrix(Wc)))
        if info != 0:
            raise RuntimeError(f"SBM_from_csparse failed ({info})")
        M = sn.NM_new_SBM(m, m, sbm)
        build = time.process_time() - t0
        q = np.ascontiguousarray(p["q"])
        mu = np.ascontiguousarray(p["mu"], dtype=float)
        cur.clear()
        cur.update(d=d, M=M, q=q, mu=mu, r0=np.ascontiguousarray(p["r0"]), local=local, sbm=sbm)
        cur["problem"] = sn.FrictionContactProblem(d, M, q, mu)
        return {"contacts": m // d, "dim": d, "build_cpu_s": build}

    def solve(tol, maxiter, out):
        d = cur["d"]
        so = sn.SolverOptions(sn.SICONOS_FRICTION_2D_NSGS if d == 2 else sn.SICONOS_FRICTION_3D_NSGS)
        so.dparam[sn.SICONOS_DPARAM_TOL] = float(tol)
        so.iparam[sn.SICONOS_IPARAM_MAX_ITER] = int(maxiter)
        local = "-"
        if d == 3:
            if cur["local"] == "projection":
                pid = sn.SICONOS_FRICTION_3D_ONECONTACT_ProjectionOnConeWithLocalIteration
                sn.solver_options_update_internal(so, 0, pid)
            local = sn.solver_options_id_to_name(sn.solver_options_get_internal_solver(so, 0).solverId)
        r = cur["r0"].copy()
        u = np.zeros_like(r)
        drv = sn.fc2d_driver if d == 2 else sn.fc3d_driver
        t0, w0 = time.process_time(), time.perf_counter()
        info = drv(cur["problem"], r, u, so)
        cpu, wall = time.process_time() - t0, time.perf_counter() - w0
        np.save(out, r)
        return {"info": int(info), "iterations": int(so.iparam[sn.SICONOS_IPARAM_ITER_DONE]), "cpu_s": cpu,
                "wall_s": wall, "siconos_error": float(so.dparam[sn.SICONOS_DPARAM_RESIDU]),
                "solver": sn.solver_options_id_to_name(so.solverId), "local_solver": local}

    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd.pop("op")
        if op == "quit":
            break
        try:
            rep = load(**cmd) if op == "load" else solve(**cmd)
        except Exception as e:  # noqa: BLE001 - reported to the main process
            rep = {"error": f"{type(e).__name__}: {e}"}
        sys.stdout.write(REPLY + json.dumps(rep) + "\n")
        sys.stdout.flush()
    return 0


def ensure_siconos() -> None:
    code = "import siconos.numerics, h5py, scipy"
    if subprocess.run([SYS_PY, "-c", code], capture_output=True).returncode == 0:
        return
    if shutil.which("apt-get") is None:
        raise SystemExit(f"{' '.join(APT)} missing and apt-get is not available")
    print(f"installing {' '.join(APT)} with apt-get ...", flush=True)
    subprocess.run(["apt-get", "update"], check=True)
    subprocess.run(["apt-get", "install", "-y", *APT], check=True)


class Siconos:
    """The worker process (kept for the whole comparison, so that its solves interleave with cdsim's)."""

    def __init__(self):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.p = subprocess.Popen([SYS_PY, str(Path(__file__).resolve()), "--worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, bufsize=1, env=env, cwd=str(ROOT))

    def call(self, **cmd) -> dict:
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        while True:
            line = self.p.stdout.readline()
            if not line:
                raise RuntimeError("the Siconos worker ended")
            if line.startswith(REPLY):
                rep = json.loads(line[len(REPLY):])
                if "error" in rep:
                    raise RuntimeError(f"Siconos worker: {rep['error']}")
                return rep

    def close(self) -> None:
        try:
            self.p.stdin.write(json.dumps({"op": "quit"}) + "\n")
            self.p.stdin.flush()
            self.p.wait(30)
        except (OSError, subprocess.TimeoutExpired):
            self.p.kill()


# --------------------------------------------------------------------------- the problems (cdsim)
def strain_shear(dim: int) -> dict:
    from cdsim.bench_speed import RATE, _components

    return {"name": "shear", "until": {"steps": 1},
            "control": {c: {"strain_rate": RATE if c == "xy" else 0.0} for c in _components(dim)}}


def packing(dim: int, n: int, mu: float, out: Path, log):
    """The bench_speed packing (cached in runs/bench_speed[_3d]/packings if there, else prepared in out)."""
    from cdsim import bench_speed as bs

    cache = ROOT / "runs" / ("bench_speed" if dim == 2 else "bench_speed_3d") / "packings"
    tag = "" if dim == 2 else f"{dim}d_"
    hit = list(cache.glob(f"packing_{tag}N{n}_mu{mu:g}_s11_c300_s200*.h5"))
    folder = cache if hit else out / "packings"
    return bs.prepare(n, mu, 11, folder, 300, 200, log=log, dim=dim)


def problems(dim: int, n: int, mu: float, steps: int, every: int, out: Path, log):
    """(FCLIB path, cdsim.fclib.Export) of ``steps`` strain-controlled shear steps, ``every`` steps apart."""
    from cdsim import bench_speed as bs
    from cdsim.config import case_from_dict
    from cdsim.fclib import export_next_step

    _, st = packing(dim, n, mu, out, log)
    case = case_from_dict(bs.case_dict(n, mu, 11, [bs.iso_stage(dim), strain_shear(dim)], dim=dim))
    st = bs.clone(st)
    stp = bs.make_stepper(case, st, 1)
    folder = out / "fclib"
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(steps):
        path = folder / f"{dim}d_N{n}_mu{mu:g}_{k}.hdf5"
        ex = export_next_step(case, st, 1, path, source=f"bench_speed packing {dim}D N={n} mu={mu:g}, shear step "
                                                            f"{k * every + 1}")
        yield path, ex
        for _ in range(every):
            stp.step(st)


def cdsim_sweeps_to(pb, W, q, mu, target: float, max_it: int):
    """(sweeps, r) of cdsim's NLGS from the warm start until natural_map_residual(W, q, mu, r) <= target (checked
    with that formula whenever the kernel's residual, the same formula on the grains, is within 1 % of it);
    (None, r) if not reached in max_it."""
    from cdsim import bench_speed as bs
    from cdsim import phases
    from cdsim.core import sweep
    from cdsim.core.contact import DIM, natural_residual
    from cdsim.export_fc import natural_map_residual

    wk = bs.Work(pb)
    kernel = phases.SWEEP_KERNEL[pb.dim]
    dim = DIM[pb.dim]
    no_perm = np.zeros(0, np.int64)
    scale = 1.0 + float(np.linalg.norm(q))
    tangential = wk.mu != 0.0
    for it in range(1, max_it + 1):
        sweep.sweep(kernel, dim, 0, pb.n, 1, no_perm, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 1.0,
                    tangential)
        if np.sqrt(natural_residual(dim, pb.n, wk.C, wk.mu, wk.v, wk.w, wk.hdot)) / scale <= 1.01 * target:
            if natural_map_residual(W, q, mu, wk.r()) <= target:
                return it, wk.r()
    return None, wk.r()


# --------------------------------------------------------------------------- the comparison
def compare_one(sic: Siconos, path: Path, ex, levels, repeats: int, maxiter: int, long_s: float, out: Path,
                local: str, log) -> list[dict]:
    from cdsim import bench_speed as bs
    from cdsim.export_fc import natural_map_residual
    from cdsim.fclib import read_fclib

    p = read_fclib(path)
    W, q, mu, d = p["W"], p["q"], p["mu"], p["dim"]
    if not np.array_equal(q, ex.q) or not np.array_equal(p["r0"], ex.r0):
        raise RuntimeError(f"{path}: the file's q / guess differ from the captured problem")
    pb = ex.problem
    it_def, _, wk_def = bs.solve_variant(pb, "forward", pb.tol, 100000)
    res_run = natural_map_residual(W, q, mu, wk_def.r())
    res_warm = natural_map_residual(W, q, mu, p["r0"])
    sic.call(op="load", path=str(path), local=local)
    rows = []
    for level in levels:
        tol = level * res_run
        sol = out / "solutions" / f"{path.stem}_L{level:g}.npy"
        sol.parent.mkdir(exist_ok=True)
        s0 = sic.call(op="solve", tol=tol, maxiter=maxiter, out=str(sol))
        r_s = np.load(sol)
        target = natural_map_residual(W, q, mu, r_s)
        # the same iterate computed by the two codes differs by round-off, and so does its residual: a relative
        # slack of 1e-9 keeps cdsim from needing one more sweep for the last bits
        its, r_c = cdsim_sweeps_to(pb, W, q, mu, target * (1.0 + SLACK), 4 * s0["iterations"] + 1000)
        res_c = natural_map_residual(W, q, mu, r_c)
        t_s, t_c = [s0["cpu_s"]], []
        for rep in range(repeats):
            if rep > 0 and s0["cpu_s"] <= long_s:
                t_s.append(sic.call(op="solve", tol=tol, maxiter=maxiter, out=str(sol))["cpu_s"])
            if its:
                t_c.append(bs.time_fixed_iterations(pb, "forward", its, repeats=1))
        ts, tc = float(np.median(t_s)), float(np.median(t_c)) if t_c else float("nan")
        rn = float(np.max(r_s[0::d])) or 1.0
        row = dict(dim=d, N=int(pb.inv_m.shape[0]), mu=float(pb.mu), problem=path.stem, contacts=pb.n, level=level,
                   siconos_tol=tol, residual_warm_start=res_warm, residual_cdsim_default_rule=res_run,
                   cdsim_default_rule_iterations=it_def, target_residual=target, siconos_info=s0["info"],
                   siconos_iterations=s0["iterations"], siconos_own_error=s0["siconos_error"],
                   siconos_cpu_s=ts, siconos_timings=len(t_s), cdsim_iterations=its or -1, cdsim_residual=res_c,
                   cdsim_cpu_s=tc, ratio_time=tc / ts, ratio_iterations=(its or np.nan) / max(1, s0["iterations"]),
                   siconos_ms_per_iteration=1e3 * ts / max(1, s0["iterations"]),
                   cdsim_ms_per_iteration=1e3 * tc / its if its else float("nan"),
                   solution_difference=float(np.max(np.abs(r_c - r_s))) / rn, siconos_solver=s0["solver"],
                   siconos_local_solver=s0["local_solver"], siconos_cpu_over_wall=s0["cpu_s"] / s0["wall_s"])
        rows.append(row)
        log("    " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    return rows


SUMMARY = [("dim", "d", "{:d}"), ("N", "N", "{:d}"), ("mu", "μ", "{:g}"), ("level", "Siconos tol", "{}"),
           ("problems", "problems", "{:d}"), ("contacts", "contacts", "{:.0f}"),
           ("residual_cdsim_default_rule", "R_run", "{:.2g}"),
           ("cdsim_default_rule_iterations", "cdsim default-rule iterations", "{:.0f}"),
           ("target_residual", "residual reached", "{:.2g}"), ("siconos_iterations", "Siconos iterations", "{:.0f}"),
           ("cdsim_iterations", "cdsim iterations", "{:.0f}"), ("siconos_cpu_s", "Siconos CPU s", "{:.3g}"),
           ("cdsim_cpu_s", "cdsim CPU s", "{:.3g}"), ("ratio_time", "time cdsim / Siconos", "{:.3f}"),
           ("ratio_iterations", "iterations cdsim / Siconos", "{:.2f}"),
           ("siconos_ms_per_iteration", "Siconos ms/it", "{:.3g}"), ("cdsim_ms_per_iteration", "cdsim ms/it", "{:.3g}"),
           ("solution_difference", "max|Δr| / max r_n", "{:.2g}")]


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    keys = list(dict.fromkeys((r["dim"], r["N"], r["mu"], r["level"]) for r in rows))
    for k in keys:
        sel = [r for r in rows if (r["dim"], r["N"], r["mu"], r["level"]) == k]
        ok = [r for r in sel if r["cdsim_iterations"] > 0]
        s = dict(dim=k[0], N=k[1], mu=k[2], level="R_run" if k[3] == 1 else f"{k[3]:g} R_run", problems=len(sel),
                 failed=len(sel) - len(ok), siconos_at_limit=sum(1 for r in sel if r["siconos_info"] != 0))
        for c in ("contacts", "residual_cdsim_default_rule", "cdsim_default_rule_iterations", "target_residual",
                  "siconos_iterations", "cdsim_iterations", "siconos_cpu_s",
                  "cdsim_cpu_s", "ratio_time", "ratio_iterations", "siconos_ms_per_iteration",
                  "cdsim_ms_per_iteration", "solution_difference"):
            every = ("contacts", "siconos_iterations", "siconos_cpu_s", "residual_cdsim_default_rule",
                     "cdsim_default_rule_iterations")
            v = [r[c] for r in (sel if c in every else ok)]
            s[c] = float(np.median(v)) if v else float("nan")
        s["ratio_time_range"] = (min(r["ratio_time"] for r in ok), max(r["ratio_time"] for r in ok)) if ok else None
        out.append(s)
    return out


def table(summ: list[dict]) -> list[str]:
    lines = ["| " + " | ".join(c[1] for c in SUMMARY) + " |", "|" + "---|" * len(SUMMARY)]
    for s in summ:
        cells = []
        for key, _, fmt in SUMMARY:
            v = s[key]
            cells.append("–" if isinstance(v, float) and not np.isfinite(v) else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--mu", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--steps", type=int, default=3, help="problems (exported steps) per (d, N, mu)")
    ap.add_argument("--every", type=int, default=5, help="steps between two exported steps")
    ap.add_argument("--levels", type=float, nargs="+", default=[1.0, 0.01],
                    help="Siconos tolerances as multiples of cdsim's default-rule residual")
    ap.add_argument("--levels-10k", type=float, nargs="+", default=[1.0, 0.1],
                    help="levels from N = 10^4 on (the 3D frictional problems plateau for ~10^4 sweeps)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing repeats (median)")
    ap.add_argument("--long", type=float, default=30.0, help="a Siconos solve over this CPU time is timed once")
    ap.add_argument("--maxiter", type=int, default=20000,
                    help="Siconos' iteration limit (where it stops there, cdsim is compared at the residual it "
                         "reached all the same)")
    ap.add_argument("--siconos-local", choices=["default", "projection"], default="default",
                    help="3D local solver of NSGS: Siconos' default (NSN_GP_HYBRID) or "
                         "ProjectionOnConeWithLocalIteration")
    ap.add_argument("--out", default="runs/siconos_compare")
    a = ap.parse_args(argv)
    if a.worker:
        return worker()

    from cdsim import bench_speed as bs

    ensure_siconos()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    logf = open(out / "siconos.log", "a", encoding="utf-8")  # noqa: SIM115

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    load0 = os.getloadavg()
    t_start = time.perf_counter()
    log(f"# {time.strftime('%Y-%m-%d %H:%M')} load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; "
        f"{' '.join(sys.argv)}")
    sic = Siconos()
    rows: list[dict] = []
    loads = [load0[0]]
    try:
        for dim in a.dims:
            for n in a.sizes:
                levels = a.levels_10k if (a.levels_10k and n >= 10000) else a.levels
                for mu in a.mu:
                    log(f"  {dim}D N={n} mu={mu:g}")
                    for path, ex in problems(dim, n, mu, a.steps, a.every, out, log):
                        if ex.n == 0:
                            continue
                        bs.solve_variant(ex.problem, "forward", 1e-3, 5)   # the kernels compiled before timing
                        rows += compare_one(sic, path, ex, levels, a.repeats, a.maxiter, a.long, out,
                                            a.siconos_local, log)
                        loads.append(os.getloadavg()[0])
                    with open(out / "siconos.csv", "w", newline="") as f:
                        wr = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
                        wr.writeheader()
                        wr.writerows(rows)
    finally:
        sic.close()
    summ = summarise(rows)
    mach = bs.machine()
    wall = time.perf_counter() - t_start
    local3 = next((r["siconos_local_solver"] for r in rows if r["dim"] == 3), "-")
    solvers = ", ".join(dict.fromkeys(r["siconos_solver"] for r in rows))
    lines = [f"# cdsim NLGS vs Siconos NSGS on FCLIB files ({time.strftime('%Y-%m-%d %H:%M')})", "",
             f"Machine: {mach.get('Model name', '?')}, {mach.get('cpus')} CPUs; load average (1 min) "
             f"{min(loads):.1f}–{max(loads):.1f} during the run; {wall / 60:.0f} min wall. Siconos {solvers} "
             f"(3D local solver: {local3}) on sparse-block (SBM) W from the warm start; times are process CPU "
             f"time, medians of {a.repeats} interleaved repeats (a Siconos solve over {a.long:g} s CPU timed "
             "once). R_run: the natural-map residual of cdsim's default stopping rule (tolerance 1e-3) on the "
             "problem; Siconos' tolerance is the 'Siconos tol' column; 'residual reached' is the one formula on "
             "Siconos' r, which cdsim then reaches.", "", *table(summ), ""]
    failed = [s for s in summ if s["failed"]]
    if failed:
        lines += [f"* not reached by cdsim within 4 x Siconos' sweeps + 1000: {s['failed']} of {s['problems']} "
                  f"problems of {s['dim']}D N={s['N']} mu={s['mu']:g} {s['level']}" for s in failed] + [""]
    limit = [s for s in summ if s["siconos_at_limit"]]
    if limit:
        lines += [f"* Siconos stopped at its iteration limit ({a.maxiter}) before its tolerance on "
                  f"{s['siconos_at_limit']} of {s['problems']} problems of {s['dim']}D N={s['N']} mu={s['mu']:g} "
                  f"{s['level']} (compared at the residual it reached)" for s in limit] + [""]
    rng = [f"{s['dim']}D N={s['N']} μ={s['mu']:g} {s['level']}: {s['ratio_time_range'][0]:.3f}–"
           f"{s['ratio_time_range'][1]:.3f}" for s in summ if s["ratio_time_range"]]
    lines += ["Ranges of the per-problem time ratio: " + "; ".join(rng), ""]
    (out / "siconos.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (out / "siconos_summary.json").write_text(json.dumps(summ, indent=1, default=float), encoding="utf-8")
    log("\n".join(lines))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
