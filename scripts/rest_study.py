"""At rest means at rest: dense packings compressed by stress control at dt = 0.2 t_i, then held at 0.5 t_i.

    python scripts/rest_study.py --dim 2 3 --n 1000 --friction 0 0.5 --out runs/rest_study
    python scripts/rest_study.py --quick            # N = 200, a short hold (smoke test)

For every dimension, friction and solver setting: a gas (packing fraction 0.5 in 2D, 0.3 in 3D; radii
uniform in [0.8, 1.2] mm, rho 2600) is compressed with every component stress-controlled to p = 1e4 Pa at
dt = 0.2 t_i (t_i = <d> sqrt(rho / p)) until the equilibrium rule holds (case-reference.md: every stress
within 0.5 % of its target and the translational kinetic energy per grain below 1e-6 p <d>^d, for 50 steps)
or --compress-steps; then the same controls are held for --hold-steps at dt = 0.5 t_i. The table gives the
steps to equilibrium, the hold's kinetic energy per grain over the equilibrium threshold (largest, and mean
over the last half), its packing-fraction drift, the sweeps per step and the CPU time. The settings
(--settings, names of SETTINGS below) are solver overrides of the same case; every run is a plain
`cdsim run` of a case written to --out, so each row can be rerun and inspected by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import tomli_w

ROOT = Path(__file__).resolve().parents[1]
P0 = 1.0e4
RHO = 2600.0
D_MEAN = 2.0e-3
T_I = D_MEAN * math.sqrt(RHO / P0)
KIN_TOL = 1.0e-6

#: solver overrides per setting name
SETTINGS = {
    "quad-velocity": {"criterion": "quad", "tolerance": 1e-3, "overlap_correction": "velocity"},
    # the default rule with the reduction condition (solver.reduction)
    "quad-red1e-1": {"criterion": "quad", "tolerance": 1e-3, "reduction": 0.1},
    "quad-red5e-2": {"criterion": "quad", "tolerance": 1e-3, "reduction": 0.05},
    "quad-red3e-2": {"criterion": "quad", "tolerance": 1e-3, "reduction": 0.03},
    # the default rule with 20 sweeps at least (min_iterations): more sweeps per step do not stop the growth
    "quad-min20": {"criterion": "quad", "tolerance": 1e-3, "min_iterations": 20},
    "quad-position": {"criterion": "quad", "tolerance": 1e-3, "overlap_correction": "position"},
    # the default rule with the flow rule's auto allowance (2e-4 <d>), and the default rule ten times tighter
    "quad-allow2e-4": {"criterion": "quad", "tolerance": 1e-3, "overlap_tolerance": 2e-4,
                       "overlap_correction": "velocity"},
    "quad1e-4-velocity": {"criterion": "quad", "tolerance": 1e-4, "overlap_correction": "velocity"},
    "residual3e-4-position": {"criterion": "residual", "tolerance": 3e-4, "overlap_correction": "position"},
    "residual1e-4-position": {"criterion": "residual", "tolerance": 1e-4, "overlap_correction": "position"},
    "residual1e-4-velocity": {"criterion": "residual", "tolerance": 1e-4, "overlap_correction": "velocity"},
    "residual1e-5-position": {"criterion": "residual", "tolerance": 1e-5, "overlap_correction": "position"},
    "residual1e-5-velocity": {"criterion": "residual", "tolerance": 1e-5, "overlap_correction": "velocity"},
    "flow1e-2-velocity": {"criterion": "flow", "tolerance": 1e-2, "overlap_correction": "velocity"},
    "flow1e-1-velocity": {"criterion": "flow", "tolerance": 1e-1, "overlap_correction": "velocity"},
    "flow1e-3-velocity": {"criterion": "flow", "tolerance": 1e-3, "overlap_correction": "velocity"},
    "flow1e-4-velocity": {"criterion": "flow", "tolerance": 1e-4, "overlap_correction": "velocity"},
    # the flow rule with the change rule's auto allowance (2e-3): its overlap bound is what costs in a shear
    "flow1e-1-allow2e-3": {"criterion": "flow", "tolerance": 1e-1, "overlap_tolerance": 2e-3,
                           "overlap_correction": "velocity"},
    # the flow rule on the accelerated projected gradient (cdsim/core/apgd.py; it takes no overlap bound)
    "apgd-flow1e-1": {"method": "apgd", "criterion": "flow", "tolerance": 1e-1},
    "apgd-flow1e-2": {"method": "apgd", "criterion": "flow", "tolerance": 1e-2},
    "apgd-flow1e-4": {"method": "apgd", "criterion": "flow", "tolerance": 1e-4},
    # Gauss-Seidel with Anderson acceleration (cdsim/core/anderson.py; the overlap bound as without it)
    "aa-quad-velocity": {"criterion": "quad", "tolerance": 1e-3, "acceleration": "anderson"},
    "aa-flow1e-1-velocity": {"criterion": "flow", "tolerance": 1e-1, "acceleration": "anderson"},
    "aa-flow1e-4-velocity": {"criterion": "flow", "tolerance": 1e-4, "acceleration": "anderson"},
}
# every setting above names its reduction condition (0 unless it says): the tables of docs/solver.md were measured
# before the default became "auto" (0.1 in stages that impose no motion, as every stage here); "default" is the
# present default, the change rule at 1e-3 with reduction "auto"
SETTINGS = {name: {"reduction": 0.0, **s} for name, s in SETTINGS.items()}
SETTINGS["default"] = {}
# the present default with the opt-in non-growth clause (docs/solver.md, "The non-growth clause")
SETTINGS["non-growth"] = {"non_growth": True}


def components(dim: int) -> list[str]:
    return ["xx", "yy", "xy"] if dim == 2 else ["xx", "yy", "zz", "xy", "xz", "yz"]


def case(dim: int, n: int, mu: float, seed: int, solver: dict, compress_steps: int, hold_steps: int,
         out: Path) -> dict:
    ctl = {c: {"stress": P0 if c[0] == c[1] else 0.0} for c in components(dim)}
    return {
        "simulation": {"dimension": dim, "seed": seed, "dt": 0.2 * T_I},
        "particles": {"count": n, "density": RHO,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "contact": {"friction": mu},
        "cell": {"packing_fraction": 0.5 if dim == 2 else 0.3, "mass": "auto"},
        "solver": dict(solver, max_iterations=1000),
        "output": {"directory": str(out), "log_every": 10, "snapshot_every": 0, "checkpoint_every": 0},
        "stages": [
            {"name": "compress", "until": {"equilibrium": True, "max_steps": compress_steps, "on_limit": "continue"},
             "control": ctl},
            {"name": "hold", "dt": 0.5 * T_I, "until": {"steps": hold_steps}, "control": ctl},
        ],
    }


def read_log(path: Path) -> dict:
    import csv

    with open(path) as f:
        rows = list(csv.DictReader(f))
    cols = {k: np.array([float(r[k]) if r[k] not in ("", "True", "False") else float(r[k] == "True")
                         for r in rows]) for k in ("step", "stage_index", "translational_energy",
                                                   "packing_fraction", "iterations", "max_overlap",
                                                   "dissipation_inelastic", "work_correction")}
    return cols


def run_one(dim, n, mu, seed, name, a, out: Path) -> dict:
    folder = out / f"d{dim}_n{n}_mu{mu:g}_{name}"
    folder.mkdir(parents=True, exist_ok=True)
    c = case(dim, n, mu, seed, SETTINGS[name], a.compress_steps, a.hold_steps, folder)
    path = folder / "case.toml"
    path.write_text(tomli_w.dumps(c))
    cmd = [sys.executable, "-m", "cdsim", "run", str(path), "-o", str(folder / "run"), "--overwrite", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    summ = json.loads((folder / "run" / "summary.json").read_text())
    log = read_log(folder / "run" / "log.csv")
    st = summ["stages"]
    lim = KIN_TOL * P0 * D_MEAN ** dim
    hold = log["stage_index"] == 1
    comp = log["stage_index"] == 0
    ke = log["translational_energy"][hold] / n / lim
    phi = log["packing_fraction"][hold]
    half = len(ke) // 2
    return {"dim": dim, "n": n, "mu": mu, "setting": name, "exit": r.returncode,
            "compress_end": st[0]["end_reason"], "compress_steps": st[0]["steps"],
            "phi_rest": float(phi[0]) if len(phi) else math.nan,
            "ke_hold_max": float(ke.max()) if len(ke) else math.nan,
            "ke_hold_last_half": float(ke[half:].mean()) if len(ke) else math.nan,
            "phi_drift": float(phi[-1] - phi[0]) if len(phi) else math.nan,
            "sweeps_compress": float(log["iterations"][comp].mean()) if comp.any() else math.nan,
            "sweeps_hold": float(log["iterations"][hold].mean()) if hold.any() else math.nan,
            "max_overlap_hold_d": float(log["max_overlap"][hold].max() / D_MEAN) if hold.any() else math.nan,
            "work_correction": float(log["work_correction"][-1]),
            "cpu_s": summ["timings"]["simulation_cpu_s"], "folder": str(folder)}


def table(rows: list[dict]) -> str:
    lines = ["| d | μ | setting | compression (dt = 0.2 t_i) | φ at rest | hold KE / threshold: max, last half | "
             "φ drift over the hold | sweeps per step: compression, hold | max overlap / ⟨d⟩ (hold) | CPU s |",
             "|" + "---|" * 10]
    for r in rows:
        comp = (f"equilibrium in {r['compress_steps']} steps" if r["compress_end"] == "equilibrium"
                else f"**no equilibrium** in {r['compress_steps']} steps")
        lines.append(f"| {r['dim']} | {r['mu']:g} | {r['setting']} | {comp} | {r['phi_rest']:.4f} | "
                     f"{r['ke_hold_max']:.3g}, {r['ke_hold_last_half']:.3g} | {r['phi_drift']:+.1e} | "
                     f"{r['sweeps_compress']:.0f}, {r['sweeps_hold']:.0f} | {r['max_overlap_hold_d']:.1e} | "
                     f"{r['cpu_s']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--n", type=int, nargs="+", default=[1000])
    ap.add_argument("--friction", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--compress-steps", type=int, default=10000)
    ap.add_argument("--hold-steps", type=int, default=10000)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "rest_study")
    ap.add_argument("--quick", action="store_true", help="N = 200, 2000 compression and 1000 hold steps")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.compress_steps, a.hold_steps = [200], 2000, 1000
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for dim in a.dim:
        for n in a.n:
            for mu in a.friction:
                for name in a.settings:
                    r = run_one(dim, n, mu, a.seed, name, a, out)
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    md = table(rows)
    print(md)
    (out / "table.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
