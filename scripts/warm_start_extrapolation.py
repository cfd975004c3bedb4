"""Would a warm start extrapolated in time save sweeps? At every step of a run continued from a run folder, the
step's contact problem is also solved, on copies, from P_w + alpha (P_w - P_w') (P_w the step's warm start, the
previous step's impulses, and P_w' the previous step's own warm start, matched by grain pair; projected on the
cones; contacts new in this step keep P_w), at the run's solver settings; the run itself goes on with the plain
warm start (plain Gauss-Seidel: the run's acceleration is switched off).

    python scripts/warm_start_extrapolation.py runs/yade_aa/q1e-4_s1 --steps 30

(runs/yade_aa/q1e-4_s1: the quasi-2D YADE case of docs/solver.md sheared at quad 1e-4, max_iterations 1e4.)
Prints the median and mean sweeps per step from each start.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def extrapolating_backend(n_grains: int, alphas):
    from coarse_correction import project

    from cdsim import bench_speed as bs
    from cdsim import phases
    from cdsim.core.apgd import put_on_bodies
    from cdsim.core.contact import DIM

    class Extrapolating(bs.Backend):
        def __init__(self):
            super().__init__()
            self.previous = None
            self.rows = []   # (contacts, fraction matched, sweeps from each start: plain first)

        def solve(self, n, C, v, w, inv_m, inv_I, cell, mu, tol, *args, **kwargs):
            key = C.i[:n].astype(np.int64) * n_grains + C.j[:n]
            Pw = C.P[:n].copy()
            if self.previous is not None:
                pkey, pP = self.previous
                order = np.argsort(pkey)
                pos = np.minimum(np.searchsorted(pkey[order], key), len(pkey) - 1)
                hit = pkey[order][pos] == key
                sweeps = []
                for alpha in (0.0, *alphas):
                    Cc, vc, wc, cc = bs._rows(C, n), v.copy(), w.copy(), bs._cell_copy(cell)
                    if alpha:
                        R = Pw.copy()
                        R[hit] += alpha * (Pw[hit] - pP[order][pos[hit]])
                        R = project(R, mu)
                        put_on_bodies(DIM[v.shape[1]], n, Cc, R, vc, wc, inv_m, inv_I, cc)
                    sweeps.append(phases.solve(n, Cc, vc, wc, inv_m, inv_I, cc, mu, tol, *args, **kwargs)[0])
                self.rows.append((n, float(hit.mean()), *sweeps))
            self.previous = (key, Pw)
            return self.base.solve(n, C, v, w, inv_m, inv_I, cell, mu, tol, *args, **kwargs)

    return Extrapolating()


def main(argv=None) -> int:
    from cdsim import bench_speed as bs
    from cdsim.config import load_case
    from cdsim.io.checkpoint import load_state

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run folder (case.toml, checkpoint.h5); its last stage is continued")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--alpha", type=float, nargs="+", default=[0.5, 1.0])
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        case = load_case(a.run / "case.toml", ['solver.acceleration="none"', f'output.directory="{tmp}"'])
        st, _ = load_state(a.run / "checkpoint.h5")
        be = extrapolating_backend(st.n, a.alpha)
        stp = bs.make_stepper(case, st, len(case.stages) - 1, backend=be)
        t0 = time.perf_counter()
        for _ in range(a.steps):
            stp.step(st)
    R = np.array(be.rows)
    print(f"{a.run}: {a.steps} steps ({time.perf_counter() - t0:.0f} s), {R[:, 0].mean():.0f} contacts, "
          f"{R[:, 1].mean():.1%} of them matched in the previous step")
    for k, alpha in enumerate((0.0, *a.alpha)):
        name = "plain warm start" if alpha == 0 else f"extrapolated, alpha {alpha:g}"
        print(f"  {name}: sweeps per step median {np.median(R[:, 2 + k]):.0f}, mean {R[:, 2 + k].mean():.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
