"""Plain against Anderson-accelerated Gauss-Seidel (solver.acceleration, cdsim/core/anderson.py) on the same
captured contact problems, from the same warm start, at one stopping rule: sweeps and wall time per solve,
the two solved alternately (medians of --repeats rounds after one untimed round), so that a machine whose
speed drifts affects both alike.

    python scripts/anderson_ab.py --state runs/genuine2d/genuine_2d_N10000_mu0.5_s1.h5 --tol 1e-3
    python scripts/anderson_ab.py --state runs/genuine2d/genuine_2d_N100000_mu0.5_s1.h5 --tol 1e-3 --threads 2
    python scripts/anderson_ab.py --run runs/yade_aa/q1e-4_s1 --case ../shared/peers/yade2d/shear2d.toml \\
        --set simulation.seed=1 --tol 1e-4 --max-it 10000
    python scripts/anderson_ab.py --state runs/genuine3d/genuine_3d_N1000_mu0.5_s1.h5 --rule residual --tol 1e-4 \
        --max-it 30000 --problems 2 --perturb 1e-8

--state: a packing of scripts/genuine_packing.py (the problems of its shear continued); --run: a run folder
(its checkpoint.h5) with the case that made it (--case, --set): the problems of that case's stage 1 continued
from the checkpoint.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def problems(a):
    from cdsim import bench_speed as bs

    if a.state is not None:
        from stopping_study import genuine_problems

        return genuine_problems(a.state, a.problems)[3]
    from cdsim.config import load_case
    from cdsim.io.checkpoint import load_state

    case = load_case(a.case, a.set)
    st, _ = load_state(a.run / "checkpoint.h5")
    return bs.capture_problems(case, st, 2 * a.problems - 1, every=2)


def solve(pb, accelerate, rule, tol, max_it, period=None, threads=1, perturb=0.0, draw=0):
    """(sweeps, wall seconds, residual, extrapolations) of one solve of a copy of pb; threads > 1: the
    strip-parallel solve (as the Stepper's solver.threads, the strip ordering included in the time); perturb > 0
    and draw > 0: the warm start's impulses multiplied by 1 + perturb * N(0, 1) (seed draw), applied to the bodies."""
    import numba

    from cdsim import bench_speed as bs
    from cdsim import phases
    from cdsim.core.sweep import strip_blocks

    wk = bs.Work(pb)
    tangential = wk.mu != 0.0
    aw = wk.anderson_work(period) if accelerate else None
    if perturb > 0.0 and draw > 0:
        from cdsim.core.apgd import put_on_bodies
        from cdsim.core.contact import DIM

        P = wk.C.P[:pb.n]
        R = P * (1.0 + perturb * np.random.default_rng(draw).standard_normal(P.shape))
        put_on_bodies(DIM[pb.dim], pb.n, wk.C, R, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell)
    numba.set_num_threads(threads)
    t0 = time.perf_counter()
    kw = {}
    if threads > 1:
        perm = np.zeros(pb.n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        strip_blocks(pb.n, wk.C.i, wk.C.j, pb.s, threads, perm, bstart)
        kw = {"order": perm, "blocks": (bstart, threads, np.zeros((threads, 4)))}
    it, conv, _ = phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, 2, max_it, rule,
                               1.0, tangential, anderson_work=aw, **kw)
    return it, time.perf_counter() - t0, wk.residual(), 0 if aw is None else int(aw.state[4])


def main(argv=None) -> int:
    from cdsim.core.sweep import RULES

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--state", type=Path)
    src.add_argument("--run", type=Path)
    ap.add_argument("--case", type=Path, help="with --run: the case file of the run")
    ap.add_argument("--set", action="append", default=[], help="with --run: the run's overrides (repeatable)")
    ap.add_argument("--rule", choices=sorted(set(RULES) - {"error"}), default="quad")
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--max-it", type=int, default=100000)
    ap.add_argument("--problems", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--period", type=int, default=None, help="sweeps per extrapolation (default anderson.PERIOD)")
    ap.add_argument("--threads", type=int, default=1, help="2: the strip-parallel solve (solver.threads)")
    ap.add_argument("--perturb", type=float, default=None,
                    help="sweeps to the rule from --draws warm starts perturbed by this relative amount (no timing)")
    ap.add_argument("--draws", type=int, default=6, help="with --perturb: the unperturbed start and draws - 1 others")
    ap.add_argument("--sweeps", type=int, default=None,
                    help="exactly this many sweeps (the rule switched off): the cost of one extrapolation, in sweeps")
    a = ap.parse_args(argv)
    if a.run is not None and a.case is None:
        ap.error("--run needs --case")
    pbs = problems(a)
    rule = RULES[a.rule]
    if a.perturb is not None:
        # how stable a sweep count is: the same problem from warm starts that differ by round-off-sized amounts
        for k, pb in enumerate(pbs):
            for accelerate in (False, True):
                its = []
                for draw in range(a.draws):
                    it = solve(pb, accelerate, rule, a.tol, a.max_it, a.period, a.threads, a.perturb, draw)[0]
                    its.append(int(it) if it < a.max_it else -int(it))
                print(f"problem {k}, {pb.n} contacts, {a.rule} {a.tol:g}, perturbed {a.perturb:g}: "
                      f"{'anderson' if accelerate else 'plain'} sweeps {its} (negative: at --max-it), "
                      f"median {np.median(np.abs(its)):.0f}", flush=True)
        return 0
    tol, max_it = (0.0, a.sweeps) if a.sweeps else (a.tol, a.max_it)
    out = {False: ([], [], [], []), True: ([], [], [], [])}
    for rnd in range(a.repeats + 1):
        for pb in pbs:
            for accelerate in (False, True):
                got = solve(pb, accelerate, rule, tol, max_it, a.period, a.threads)
                if rnd > 0:   # round 0 loads the compiled solves (numba's cache)
                    for lst, x in zip(out[accelerate], got, strict=True):
                        lst.append(x)
    (ig, tg, rg, _), (ia, ta, ra, na) = out[False], out[True]
    if a.sweeps:
        # per problem: (accelerated - plain time) / extrapolations, against the plain time per sweep
        tp, tq = np.median(tg), np.median(ta)
        ne = np.median(na)
        print(f"{len(pbs)} problem(s), {pbs[0].n} contacts, {a.sweeps} sweeps, {a.threads} thread(s): plain "
              f"{tp / a.sweeps * 1e3:.2f} ms per sweep; {ne:.0f} extrapolations of {(tq - tp) / ne * 1e3:.2f} ms = "
              f"{(tq - tp) / ne / (tp / a.sweeps):.2f} sweeps each")
        return 0
    print(f"{len(pbs)} problem(s), {pbs[0].n} contacts, {a.rule} {a.tol:g}, {a.threads} thread(s): plain "
          f"{np.median(ig):.0f} sweeps "
          f"{np.median(tg) * 1e3:.1f} ms (residual {np.median(rg):.2e}); anderson {np.median(ia):.0f} sweeps "
          f"{np.median(ta) * 1e3:.1f} ms ({np.median(ra):.2e}); speed-up {np.sum(tg) / np.sum(ta):.2f}, sweeps "
          f"{np.sum(ig) / np.sum(ia):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
