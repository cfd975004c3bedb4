"""Median wall and CPU time per step of the shear continued from a state of scripts/genuine_packing.py at the
default solver (one thread, or --threads): the A/B tool for a change of the kernels (run it from two worktrees,
alternately, on the same state, with the machine otherwise idle).

    python scripts/step_time.py runs/genuine3d/genuine_3d_N100000_mu0.5_s1.h5 --steps 5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("state", type=Path)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="solver.threads (2: the strip-parallel sweep)")
    ap.add_argument("--acceleration", choices=("none", "anderson"), default="none", help="solver.acceleration")
    ap.add_argument("--json", action="store_true", help="print one JSON line (scripts/genuine_packing.py reads it)")
    a = ap.parse_args(argv)
    from genuine_packing import friction_of, genuine_case

    from cdsim import bench_speed as bs
    from cdsim.io.checkpoint import load_state

    mu = friction_of(a.state)
    numba.set_num_threads(a.threads)
    st, _ = load_state(a.state)
    case = genuine_case(st.dim, st.n, mu, 1, {"max_iterations": 5000, "threads": a.threads,
                                                             "acceleration": a.acceleration})
    stp = bs.make_stepper(case, st, 1)
    stp.step(st)   # compile / warm up
    wall, cpu, sweeps, conv = [], [], [], []
    for _ in range(a.steps):
        t, c = time.perf_counter(), time.process_time()
        rep = stp.step(st)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        sweeps.append(rep.iterations)
        conv.append(rep.converged)
    if a.json:
        print(json.dumps({"s_per_step": float(np.median(wall)), "cpu_per_step": float(np.median(cpu)),
                          "sweeps": float(np.median(sweeps)), "converged": float(np.mean(conv)),
                          "residual": float(rep.residual)}))
        return 0
    print(f"{a.state.name}: {np.median(wall):.4f} s per step (wall), {np.median(cpu):.4f} (CPU), "
          f"{np.median(sweeps):.0f} sweeps, {rep.n_active} contacts, residual {rep.residual:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
