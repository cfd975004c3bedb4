"""What a solver tolerance buys: relative impulse error, stress error, sweeps and time per stopping rule.

For each (dimension, N, friction) a dense packing is made by bench_speed.prepare (isotropic compression to
P0 = 1e4 Pa under stress control, 300 steps, cached in --cache), sheared 50 steps at constant sigma_yy (xy
strain rate 1/s, the other components fixed) and the contact problems of the next --problems steps are
captured (the Stepper's own warm start). Each problem is solved

  * to a reference: the error rule at --ref-tol (or --ref-max sweeps, whichever first; the reference's own
    estimated error is reported: a frictional reference that does not get there is marked);
  * from the same warm start with each rule (quad: the rms impulse change over the mean normal impulse, the
    old default; error: the estimated relative impulse error, docs/solver.md; quad-aa: quad with Anderson
    acceleration, solver.acceleration) at each tolerance.

Reported per solve: sweeps, CPU time, the relative impulse error ||P - P*|| / ||P*|| (L2 over all
components) and its max-norm form, the stress error max_kl |sigma_kl - sigma*_kl| / p* (sigma = sum P (x) l /
(V dt), p* = tr sigma* / d) and the scaled natural-map residual (the log's residual column).

    python scripts/stopping_study.py --dim 2 --n 1000 10000 --friction 0 0.5 --out runs/stopping_study
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))   # genuine_packing (--state)

from cdsim import bench_speed as bs  # noqa: E402
from cdsim import phases  # noqa: E402
from cdsim.core.sweep import RULES  # noqa: E402


def problems(dim, n, mu, count, cache, tile_reps=None, n_shear=50):
    return bs.sheared_problems(dim, n, mu, count, cache, tile_reps=tile_reps, n_shear=n_shear)


def genuine_problems(path, count):
    """The problems of ``count`` steps (every other one) of the shear at constant sigma_yy continued from a state
    of scripts/genuine_packing.py (a genuine, untiled packing): (dim, N, mu, problems, info)."""
    from genuine_packing import friction_of, genuine_case

    from cdsim.io.checkpoint import NotAStateError, load_state

    mu = friction_of(path)
    try:
        st, _ = load_state(path)
    except NotAStateError as e:
        raise SystemExit(f"--state: {e}") from None
    dim, n = st.dim, st.n
    case = genuine_case(dim, n, mu, 1, {"max_iterations": 5000})
    stp = bs.make_stepper(case, st, 1)
    info = {"Z": math.nan, "phi": stp.packing_fraction(st)}
    pbs = bs.capture_problems(case, st, 2 * count - 1, every=2)
    return dim, n, mu, pbs, info


def scene_problems(a, tile_reps=None):
    """(state path or None, dim, N, mu, problems, info) for every scene of a command line: its --state files
    (genuine packings) if any, else every --dim x --n x --friction of bench_speed's preparation (tile_reps(dim):
    tiling of a smaller packing, as sheared_problems). Prints one line per scene."""
    if a.state:
        todo = [(path, None, None, None) for path in a.state]
    else:
        todo = [(None, dim, n, mu) for dim in a.dim for n in a.n for mu in a.friction]
    for path, dim, n, mu in todo:
        if path is not None:
            dim, n, mu, pbs, info = genuine_problems(path, a.problems)
        else:
            reps = tile_reps(dim) if tile_reps else None
            pbs, info = problems(dim, n, mu, a.problems, a.cache, tile_reps=reps, n_shear=10 if reps else 50)
        print(f"d={dim} N={n} mu={mu:g}: Z={info['Z']:.2f} phi={info['phi']:.4f}"
              + (f" (genuine packing {path})" if path is not None else ""), flush=True)
        yield path, dim, n, mu, pbs, info


def grouped(rows, fields, order):
    """(key, rows) for every distinct tuple of the fields, keys sorted by order(key)."""
    keys = sorted({tuple(r[f] for f in fields) for r in rows}, key=order)
    for k in keys:
        yield k, [r for r in rows if tuple(r[f] for f in fields) == k]


def medians(group, cols):
    """The median of each column over a group of rows (nan where a row lacks it)."""
    return {c: float(np.median([r.get(c, np.nan) for r in group])) for c in cols}


def save_table(out, lines):
    """Write the markdown table lines to out/table.md and print them."""
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def solve(pb, rule, tol, max_it):
    """One solve of pb from its warm start: rule a Gauss-Seidel stopping rule (sweep.RULES), or "apgd" (APGD to
    the residual tol: the reference of --ref-method apgd, frictionless problems)."""
    wk = bs.Work(pb)
    t0 = time.process_time()
    if rule == "apgd":
        ws = phases.APGDWork(pb.dim, pb.n, pb.v0.shape[0])
        it, conv, _ = phases.solve_apgd(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1,
                                        max_it, ws)
        est = math.nan
    else:
        aw = None
        if rule.endswith("-aa"):   # Anderson-accelerated Gauss-Seidel (cdsim/core/anderson.py) on the same rule
            aw = wk.anderson_work()
            rule = rule[:-3]
        it, conv, est = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 1, max_it,
                                     RULES[rule], 1.0, wk.mu != 0.0, anderson_work=aw)
    t = time.process_time() - t0
    M = np.zeros((pb.dim, pb.dim))
    r = phases.contact_report(pb.n, wk.C, wk.mu, wk.v, wk.w, wk.cell.hdot, bs.DT, M)
    mean_pn = r[2] / max(1, r[3])
    res = math.sqrt(r[0] / max(1, r[3])) / mean_pn if mean_pn > 0 else 0.0
    return dict(sweeps=int(it), converged=bool(conv), estimate=float(est), cpu_s=t, residual=res), wk, M


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, nargs="+", default=[2])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--friction", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--problems", type=int, default=2)
    ap.add_argument("--tol-quad", type=float, nargs="*", default=[1e-3, 1e-4, 1e-5])
    ap.add_argument("--tol-error", type=float, nargs="*", default=[1e-1, 3e-2, 1e-2, 1e-3])
    ap.add_argument("--tol-quad-aa", type=float, nargs="*", default=[],
                    help="tolerances of the quad rule with Anderson acceleration (rule quad-aa; solver.acceleration)")
    ap.add_argument("--ref-tol", type=float, default=1e-7)
    ap.add_argument("--ref-max", type=int, default=400000)
    ap.add_argument("--ref-method", choices=("error", "apgd"), default="error",
                    help="the reference solve: the error rule at --ref-tol (default), or APGD to the residual "
                         "--ref-tol (frictionless problems; far fewer iterations at 10^5)")
    ap.add_argument("--state", type=Path, nargs="+", default=[],
                    help="genuine packings of scripts/genuine_packing.py (instead of --dim/--n/--friction's "
                         "prepared ones): the problems of the shear continued from each")
    ap.add_argument("--max-it", type=int, default=400000, help="sweep cap of the measured solves")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "bench_cache")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "stopping_study")
    ap.add_argument("--table-only", action="store_true", help="rewrite table.md from the out folder's rows.json")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.table_only:
        write_table(a.out, json.loads((a.out / "rows.json").read_text()))
        return 0
    rows = []
    for st_path, dim, n, mu, pbs, info in scene_problems(a):
        for ip, pb in enumerate(pbs):
            ref, wref, Mref = solve(pb, a.ref_method, a.ref_tol, a.ref_max)
            Pref = wref.C.P
            if st_path is not None:   # the coordination of the reference solution (rattlers included in N)
                info["Z"] = 2.0 * int(np.count_nonzero(Pref[:, 0] > 0.0)) / n
                print(f"  problem {ip}: Z of the reference {info['Z']:.2f}", flush=True)
            nrm, mx = np.linalg.norm(Pref), np.abs(Pref).max()
            p_ref = np.trace(Mref) / dim
            print(f"  problem {ip}: {pb.n} contacts, reference ({a.ref_method}) {ref['sweeps']} iterations, "
                  f"estimate {ref['estimate']:.1e}, residual {ref['residual']:.1e} ({ref['cpu_s']:.1f} s)",
                  flush=True)
            for rule, tols in (("quad", a.tol_quad), ("error", a.tol_error), ("quad-aa", a.tol_quad_aa)):
                for tol in tols:
                    r, wk, M = solve(pb, rule, tol, a.max_it)
                    dP = wk.C.P - Pref
                    r.update(dim=dim, N=n, mu=mu, problem=ip, contacts=pb.n, rule=rule, tol=tol,
                             err_l2=float(np.linalg.norm(dP) / nrm), err_max=float(np.abs(dP).max() / mx),
                             err_stress=float(np.abs(M - Mref).max() / p_ref),
                             ref_sweeps=ref["sweeps"] if a.ref_method == "error" else math.inf,
                             ref_estimate=ref["estimate"], ref_residual=ref["residual"], Z=info["Z"],
                             phi=info["phi"], ref_method=a.ref_method, genuine=st_path is not None)
                    rows.append(r)
                    print(f"    {rule} {tol:.0e}: {r['sweeps']} sweeps {r['cpu_s']:.2f} s, impulse error "
                          f"{r['err_l2']:.1e} (max {r['err_max']:.1e}), stress {r['err_stress']:.1e}, "
                          f"estimate {r['estimate']:.1e}", flush=True)
        (a.out / "rows.json").write_text(json.dumps(rows, indent=1))
    write_table(a.out, rows)
    return 0


def write_table(out, rows):
    """Median over the problems of each (d, N, mu, rule, tol). A solve that ran as many sweeps as the reference
    (both capped) has no error to report: its row says so."""
    lines = ["| d | mu | rule | tolerance | N | impulse error L2 | max | stress error / p | sweeps | CPU s | "
             "residual | reference |", "|" + "---|" * 12]
    for k, g in grouped(rows, ("dim", "N", "mu", "rule", "tol"), lambda k: (k[0], k[2], k[3], -k[4], k[1])):
        med = medians(g, ("err_l2", "err_max", "err_stress", "sweeps", "cpu_s", "residual", "ref_estimate",
                          "ref_residual"))
        unconv = sum(not r["converged"] for r in g)
        reference = (f"APGD, residual {med['ref_residual']:.0e}" if g[0].get("ref_method") == "apgd"
                     else f"est. {med['ref_estimate']:.0e}")
        if all(r["sweeps"] >= r["ref_sweeps"] for r in g):
            # the solve ran as long as the reference: no independent error to report
            lines.append(f"| {k[0]} | {k[2]:g} | {k[3]} | {k[4]:.0e} | {k[1]} | – | – | – | {med['sweeps']:.0f} "
                         f"({unconv} capped, = reference) | {med['cpu_s']:.2f} | {med['residual']:.1e} | "
                         f"{reference} |")
            continue
        lines.append(f"| {k[0]} | {k[2]:g} | {k[3]} | {k[4]:.0e} | {k[1]} | {med['err_l2']:.2e} | "
                     f"{med['err_max']:.2e} | {med['err_stress']:.2e} | {med['sweeps']:.0f}"
                     f"{' (' + str(unconv) + ' capped)' if unconv else ''} | {med['cpu_s']:.2f} | "
                     f"{med['residual']:.1e} | {reference} |")
    save_table(out, lines)


if __name__ == "__main__":
    sys.exit(main())
