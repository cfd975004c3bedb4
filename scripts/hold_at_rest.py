"""Does a packing at rest stay at rest? A packing brought to rest by scripts/rest_study.py (a run folder whose
case.toml and run/checkpoint.h5 hold the end of its hold at dt = 0.5 t_i) held on, under the same controls and
time step, with other solver settings: how much of the default's creep is the solver's error and how much the
way the packing came to rest.

    python scripts/hold_at_rest.py runs/rest_1e-4/d2/d2_n1000_mu0.5_flow1e-4-velocity --steps 3000 \\
        --settings quad-velocity quad-allow2e-4 quad1e-4-velocity flow1e-4-velocity

The same continues any run folder with a case.toml and a checkpoint.h5 (in the folder or in its run/): its
case's second stage (index 1; --stage K another) from the checkpoint, e.g. the shear of ../shared/peers/yade2d
(docs/solver.md, "The reduction condition").

Per setting (the names of rest_study.SETTINGS, each a solver override of the folder's case; the hold stage
runs from the checkpoint, no output written): the packing-fraction drift from the checkpoint's, the largest and
the last translational kinetic energy per grain over the equilibrium threshold (1e-6 p <d>^d), the sweeps per
step, every tenth of the run, and the wall time.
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


def hold(folder: Path, solver: dict, steps: int, log=print, per_step: int = 0, stage: int = 1,
         extra: tuple = ()) -> dict:
    import tomli_w
    from rest_study import D_MEAN, KIN_TOL, P0

    from cdsim import bench_speed as bs
    from cdsim.config import load_case
    from cdsim.io.checkpoint import load_state

    sets = [f"solver.{k}={tomli_w.dumps({'v': v})[4:].strip()}" for k, v in solver.items()]
    with tempfile.TemporaryDirectory() as tmp:
        case = load_case(folder / "case.toml", [*sets, *extra, f'output.directory="{tmp}"'])
        ck = folder / "run" / "checkpoint.h5"
        st, _ = load_state(ck if ck.exists() else folder / "checkpoint.h5")
        stp = bs.make_stepper(case, st, stage)
        threshold = KIN_TOL * P0 * D_MEAN ** st.dim
        phi0 = stp.packing_fraction(st)
        t0 = time.perf_counter()
        its, kes = [], []
        every = max(1, steps // 10)
        for k in range(steps):
            rep = stp.step(st)
            if k == 0:
                log(f"    first step: {rep.iterations} sweeps, residual {rep.residual:.2e}")
            if k < per_step:
                log(f"    step {k}: {rep.iterations} sweeps, residual {rep.residual:.2e}, KE / threshold "
                    f"{rep.translational_energy / st.n / threshold:.3g}, phi drift "
                    f"{stp.packing_fraction(st) - phi0:+.2e}, max overlap / <d> {rep.max_overlap / D_MEAN:.2e}")
            its.append(rep.iterations)
            kes.append(rep.translational_energy / st.n / threshold)
            if (k + 1) % every == 0:
                log(f"    step {k + 1}: phi drift {stp.packing_fraction(st) - phi0:+.2e}, KE / threshold max "
                    f"{max(kes):.3g}, last {kes[-1]:.3g}, sweeps {np.mean(its[-every:]):.0f}, "
                    f"{time.perf_counter() - t0:.0f} s")
        return {"drift": stp.packing_fraction(st) - phi0, "ke_max": max(kes), "sweeps": float(np.mean(its)),
                "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    from rest_study import SETTINGS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a run folder of rest_study.py (case.toml, run/checkpoint.h5)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--settings", nargs="+", default=["quad-velocity"], choices=sorted(SETTINGS))
    ap.add_argument("--stage", type=int, default=1, help="the stage of the folder's case to continue (default 1)")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="a case override after the setting's (repeatable), e.g. --set 'solver.acceleration=\"none\"'")
    ap.add_argument("--per-step", type=int, default=0, metavar="K",
                    help="also print the sweeps, residual, kinetic energy and drift of each of the first K steps")
    a = ap.parse_args(argv)
    for name in a.settings:
        print(f"{a.folder.name}, held under {name}:", flush=True)
        r = hold(a.folder, SETTINGS[name], a.steps, log=lambda s: print(s, flush=True), per_step=a.per_step,
                 stage=a.stage, extra=tuple(a.extra))
        print(f"  {name}: phi drift {r['drift']:+.2e} over {a.steps} steps, KE / threshold at most {r['ke_max']:.3g}, "
              f"{r['sweeps']:.0f} sweeps per step, {r['seconds']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
