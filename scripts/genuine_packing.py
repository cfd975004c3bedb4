"""Genuine large packings (issue 13): a gas of N grains brought to a dense sheared state without tiling, then the
solver measured on it at the default settings.

    python scripts/genuine_packing.py --dim 2 --n 1000 10000 100000 [--out runs/genuine] [--threads 1 2]
    python scripts/genuine_packing.py --dim 2 --n 100000 --reuse --threads 1 2   # measure prepared packings again

Protocol (the scene of cdsim/bench_speed.py: radii uniform in [0.8, 1.2] mm, rho = 2600, mu = 0.5, dt = DT):
  1. the generator's gas (2D at phi 0.8, 3D at 0.4: seconds at 10^5);
  2. compression by stress control of every component to P0 = 10 kPa, COMPRESS steps, with the flow rule at
     PREP_TOLERANCE (a preparation needs a dense packing, not an accurate path: the loose tolerance costs tens
     of sweeps per step instead of the hundreds of the default at the end of a compression);
  3. SHEAR steps of the benchmark's simple shear at constant sigma_yy = P0 (shear_at_constant_pressure), at
     the same loose tolerance;
  4. MEASURE steps more of that shear at the default solver settings (change rule, 1e-3): iterations per step,
     seconds per step (one core; with --threads 1 2 also on two threads, from the same state), and their fitted
     exponents against N.
Writes a table (Markdown) and a JSON next to it; the prepared states are kept (checkpoint files). The
preparation's solves run on one thread unless --prep-threads (the strip-parallel sweep); at 10^6 disks it takes
hours on the 2-core machine of docs/ (docs/solver.md, "10^6 disks").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

COMPRESS = 300
SHEAR = 100
MEASURE = 10
PREP_TOLERANCE = 0.1


def shear_at_constant_pressure(dim: int) -> dict:
    """The benchmark's simple shear (xy rate bench_speed.RATE, I ~ 1e-3) with sigma_yy held at P0: at fixed
    volume a packing of rigid grains just compressed to P0 unloads (nothing holds its contacts closed) and
    flows at almost no pressure, so the dense sheared state needs the normal stress imposed (as
    bench_speed.sheared_problems does)."""
    from cdsim import bench_speed as bs

    stage = bs.shear_stage(dim)
    stage["control"]["yy"] = {"stress": bs.P0}
    return stage


def state_name(dim: int, n: int, friction: float, seed: int) -> str:
    """The file name of a prepared packing (in --out)."""
    return f"genuine_{dim}d_N{n}_mu{friction:g}_s{seed}.h5"


def friction_of(path) -> float:
    """mu of a packing from its file name (state_name's; any prefix, e.g. a tiled copy): the friction is the
    case's, not the state's, so the name carries it. SystemExit for a name without it."""
    import re

    m = re.search(r"_mu([0-9.eE+-]+?)_s\d+\.h5$", Path(path).name)
    if m is None:
        raise SystemExit(f"{path}: not a state file name of scripts/genuine_packing.py (genuine_<d>d_N<n>_mu<mu>_s"
                         "<seed>.h5), so its friction is unknown")
    return float(m.group(1))


def genuine_case(dim: int, n: int, friction: float, seed: int, solver: dict):
    """The case of the protocol: stage 0 the isotropic compression, stage 1 the shear at constant sigma_yy, with
    the given solver table."""
    from cdsim import bench_speed as bs
    from cdsim.config import case_from_dict

    d = bs.case_dict(n, friction, seed, [bs.iso_stage(dim), shear_at_constant_pressure(dim)], dim=dim)
    d["solver"] = solver
    return case_from_dict(d)


def prepare_genuine(dim: int, n: int, friction: float, seed: int, out: Path, log=print, prep_max_it: int = 5000,
                    prep_rule: str = "flow", prep_tol: float = PREP_TOLERANCE, prep_threads: int = 1):
    import numba

    from cdsim import bench_speed as bs
    from cdsim.initial import initial_state
    from cdsim.io.checkpoint import save_state
    from cdsim.renumber import spatially_ordered

    case = genuine_case(dim, n, friction, seed, {"criterion": prep_rule, "tolerance": prep_tol,
                                                 "max_iterations": prep_max_it, "threads": prep_threads})
    numba.set_num_threads(prep_threads)
    t0 = time.perf_counter()
    st = spatially_ordered(initial_state(case))
    t_gas = time.perf_counter() - t0
    stp = bs.make_stepper(case, st, 0)
    t1 = time.perf_counter()
    its = []
    for k in range(COMPRESS):
        its.append(stp.step(st).iterations)
        if (k + 1) % 50 == 0:   # a 10^6 preparation runs for hours here: say how far it is
            log(f"    N={n}: compression step {k + 1}/{COMPRESS}, {time.perf_counter() - t1:.0f} s, "
                f"{np.mean(its[-50:]):.0f} sweeps per step")
    t_comp = time.perf_counter() - t1
    phi_c = stp.packing_fraction(st)
    st.hdot[:] = 0.0
    stp = bs.make_stepper(case, st, 1)
    t2 = time.perf_counter()
    for _ in range(SHEAR):
        rep = stp.step(st)
        its.append(rep.iterations)
    t_shear = time.perf_counter() - t2
    numba.set_num_threads(1)
    save_state(st, out / state_name(dim, n, friction, seed))
    info = {"gas_s": t_gas, "compress_s": t_comp, "shear_s": t_shear, "phi_compressed": phi_c,
            "phi": stp.packing_fraction(st), "Z": rep.coordination, "prep_sweeps_mean": float(np.mean(its)),
            "prep_capped": float(np.mean(np.asarray(its) >= prep_max_it))}
    log(f"  N={n}: gas {t_gas:.1f} s, {COMPRESS} compression steps {t_comp:.1f} s (phi {phi_c:.4f}), {SHEAR} shear "
        f"steps {t_shear:.1f} s (phi {info['phi']:.4f}, Z {rep.coordination:.2f}), {info['prep_sweeps_mean']:.0f} "
        f"sweeps per step ({info['prep_capped']:.0%} at the cap of {prep_max_it})")
    return case, st, info


def measure_in_fresh_process(path: Path, threads: int):
    """MEASURE steps of the shear at the default solver settings from the state file, on `threads` threads
    (solver.threads: the strip-parallel sweep when 2), in a process of their own (scripts/step_time.py): (median
    s per step (wall), median sweeps, fraction converged, last residual). Why a fresh process: measured in this
    one after preparing or loading, the steps came out slower, and the two-thread ones after the one-thread run
    1.8-3.6x slower (2D mu = 0.5, 10^5 disks: 37.2 against 10.4 s per step; 3D mu = 0.5 10^5: 2.84 against 1.62;
    one thread at 10^4 spheres: 0.184 against 0.146-0.150); cause not found."""
    import subprocess

    out = subprocess.run([sys.executable, str(Path(__file__).with_name("step_time.py")), str(path), "--steps",
                          str(MEASURE), "--threads", str(threads), "--json"], capture_output=True, text=True,
                         check=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    return r["s_per_step"], r["sweeps"], r["converged"], r["residual"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--friction", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/genuine")
    ap.add_argument("--threads", type=int, nargs="+", default=[1],
                    help="measure the default solver on these thread counts too (e.g. 2; one is always measured)")
    ap.add_argument("--prep-max-it", type=int, default=5000,
                    help="sweep cap of the preparation's solves (3D frictional Gauss-Seidel stagnates near a "
                         "residual of 1.5e-4 under stress control, docs/solver.md: at rest the flow bound is not "
                         "reached and every step would run to the cap)")
    ap.add_argument("--prep-rule", default="flow", help="stopping rule of the preparation (default flow)")
    ap.add_argument("--prep-tol", type=float, default=PREP_TOLERANCE, help="its tolerance (default 0.1)")
    ap.add_argument("--prep-threads", type=int, default=1,
                    help="threads of the preparation's solves (solver.threads: the strip-parallel sweep; default 1)")
    ap.add_argument("--reuse", action="store_true",
                    help="measure the packings already prepared in --out (their state files and JSON) again")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import numba

    numba.set_num_threads(1)
    rows = []
    old = {}
    if a.reuse and (out / f"genuine_{a.dim}d.json").exists():
        old = {r["n"]: r for r in json.loads((out / f"genuine_{a.dim}d.json").read_text())["rows"]}
    for n in a.n:
        path = out / state_name(a.dim, n, a.friction, a.seed)
        if a.reuse:   # measured from the state file (measure_in_fresh_process): nothing to load here
            info = {k: old.get(n, {}).get(k, math.nan) for k in ("gas_s", "compress_s", "shear_s", "phi_compressed",
                                                                  "phi", "Z", "prep_sweeps_mean")}
        else:
            _, _, info = prepare_genuine(a.dim, n, a.friction, a.seed, out, prep_max_it=a.prep_max_it,
                                          prep_rule=a.prep_rule, prep_tol=a.prep_tol, prep_threads=a.prep_threads)
        row = {"n": n, **info}
        for threads in sorted({1, *a.threads}):   # one thread always: the table's and the fit's column
            t, it, conv, res = measure_in_fresh_process(path, threads)
            key = "" if threads == 1 else f"_{threads}threads"
            row.update({"s_per_step" + key: t, "sweeps" + key: it, "converged" + key: conv, "residual" + key: res})
            print(f"  N={n}: default solver on {threads} thread(s) {t:.3f} s per step, {it:.0f} sweeps (converged "
                  f"{conv:.0%})", flush=True)
        rows.append(row)
    fit = {}
    if len(rows) >= 2:
        x = np.log([r["n"] for r in rows])
        fit["sweeps_exponent"] = float(np.polyfit(x, np.log([r["sweeps"] for r in rows]), 1)[0])
        fit["time_exponent"] = float(np.polyfit(x, np.log([r["s_per_step"] for r in rows]), 1)[0])
    prep = ("packings prepared earlier in this folder (--reuse)" if a.reuse else
            f"preparation at the {a.prep_rule} rule {a.prep_tol:g} (at most {a.prep_max_it} sweeps)")
    lines = [f"Genuine packings, {a.dim}D, mu = {a.friction:g} (scripts/genuine_packing.py): {prep}, then {MEASURE} "
             "shear steps at the default solver (wall time)", "",
             "| N | gas s | compression s (steps) | shear s (steps) | prep sweeps/step | phi | Z | default: s/step | "
             "sweeps/step | converged | residual | s/step on 2 threads (sweeps) |", "|" + "---|" * 12]
    for r in rows:
        two = (f"{r['s_per_step_2threads']:.3f} ({r['sweeps_2threads']:.0f})" if "s_per_step_2threads" in r
               else "–")
        lines.append(f"| {r['n']} | {r['gas_s']:.1f} | {r['compress_s']:.1f} ({COMPRESS}) | "
                     f"{r['shear_s']:.1f} ({SHEAR}) | "
                     f"{r['prep_sweeps_mean']:.0f} | {r['phi']:.4f} | {r['Z']:.2f} | {r['s_per_step']:.3f} | "
                     f"{r['sweeps']:.0f} | {r['converged']:.0%} | {r['residual']:.1e} | {two} |")
    if fit:
        lines += ["", f"fitted exponents against N: sweeps {fit['sweeps_exponent']:.2f}, time per step "
                      f"{fit['time_exponent']:.2f}"]
    text = "\n".join(lines) + "\n"
    (out / f"genuine_{a.dim}d.md").write_text(text)
    (out / f"genuine_{a.dim}d.json").write_text(json.dumps({"rows": rows, "fit": fit}, indent=2))
    print(text)
    return 0 if all(math.isfinite(r["s_per_step"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
