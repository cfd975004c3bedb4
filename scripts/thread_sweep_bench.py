"""Per-sweep wall time of the serial Gauss-Seidel sweep against the strip-parallel sweep on two threads, with the
stress-controlled cell body in the sweep and taken out of it, on the first captured problem of the shear
continued from genuine packings of scripts/genuine_packing.py (a fixed number of sweeps, no stopping rule;
medians of three).

    python scripts/thread_sweep_bench.py runs/genuine2d/genuine_2d_N100000_mu0.5_s1.h5 [more states]

Why both: with the cell in the sweep every contact writes its strip's copy of the cell (sweep.sweep_blocks), so
the cell-on column is where the strips can disturb each other; the cell-off one is the same sweep without it
(another problem, for the cost only). Wall time: run it with both cores free (docs/solver.md, "Two threads
under stress control").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from cdsim import bench_speed as bs  # noqa: E402
from cdsim import phases  # noqa: E402
from cdsim.core.sweep import strip_blocks  # noqa: E402


def seconds_per_sweep(pb, cell_off: bool, threads: int, sweeps: int) -> float:
    """Wall time per sweep of `sweeps` sweeps of pb from its warm start (serial when threads == 1)."""
    wk = bs.Work(pb, cell_off=cell_off)
    n = pb.n
    tangential = wk.mu != 0.0
    numba.set_num_threads(threads)
    t0 = time.perf_counter()
    if threads > 1:
        perm = np.zeros(n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        strip_blocks(n, wk.C.i, wk.C.j, pb.s, threads, perm, bstart)
        phases.solve(n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 0.0, sweeps, sweeps, False, 1.0,
                     tangential, order=perm, blocks=(bstart, threads, np.zeros((threads, 4))))
    else:
        phases.solve(n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 0.0, sweeps, sweeps, False, 1.0,
                     tangential)
    t = (time.perf_counter() - t0) / sweeps
    numba.set_num_threads(1)
    return t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("states", nargs="+", type=Path, help="state files of scripts/genuine_packing.py")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    from genuine_packing import friction_of, genuine_case

    from cdsim.io.checkpoint import load_state

    for path in a.states:
        mu = friction_of(path)
        st, _ = load_state(path)
        case = genuine_case(st.dim, st.n, mu, 1, {"max_iterations": 5000})
        pb = bs.capture_problems(case, st, 1)[0]
        sweeps = max(20, int(2e6 / pb.n))
        for cell_off in (False, True):
            for th in (1, a.threads):   # compile and warm up both
                seconds_per_sweep(pb, cell_off, th, 3)
            t1 = float(np.median([seconds_per_sweep(pb, cell_off, 1, sweeps) for _ in range(3)]))
            t2 = float(np.median([seconds_per_sweep(pb, cell_off, a.threads, sweeps) for _ in range(3)]))
            print(f"{path.name}: {pb.n} contacts, cell {'off' if cell_off else 'on'}: serial {t1 * 1e3:.2f} ms per "
                  f"sweep, {a.threads} threads {t2 * 1e3:.2f} ms, speed-up {t1 / t2:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
