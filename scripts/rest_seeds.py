"""How often does a small packing stay at rest? The suite's rest test (tests/test_flow_rule.py,
test_packing_at_rest_stays_at_rest) over seeds and solver settings.

    python scripts/rest_seeds.py --seeds 1 2 3 4 5 6 7 --settings quad-velocity flow1e-1-velocity flow1e-2-velocity

The scene is the test's, unchanged but for the seed and the solver: 100 disks (radii uniform in [0.8, 1.2] mm,
rho 2600, mu = 0.3) from a gas at phi = 0.5, compressed with every component stress-controlled to p = 1e4 Pa at
dt = 0.2 t_i (t_i = <d> sqrt(rho / p)) until the equilibrium rule holds (at most 3000 steps), then 10^4 steps at
dt = 0.5 t_i; max_iterations 5000. A seed passes where the test's assertions hold: the compression ends at
equilibrium, every logged kinetic energy of the hold is below the equilibrium threshold (1e-6 p <d>^2 per grain)
and phi stays within 1e-4 of its value at the end of the compression. Settings are the names of
scripts/rest_study.py (solver overrides). Writes one JSON line per run to --out/rows.jsonl and a table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_study import SETTINGS  # noqa: E402

P0, RHO, D_MEAN, N = 1.0e4, 2600.0, 2.0e-3, 100
T_I = D_MEAN * math.sqrt(RHO / P0)


def rest_test_case(seed: int, solver: dict, friction: float = 0.3) -> dict:
    """The case of tests/test_flow_rule.py's rest test with another seed, solver table (and friction)."""
    ctl = {"xx": {"stress": P0}, "yy": {"stress": P0}, "xy": {"stress": 0.0}}
    return {
        "simulation": {"dimension": 2, "seed": seed, "dt": 0.2 * T_I},
        "particles": {"count": N, "density": RHO,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "contact": {"friction": friction},
        "cell": {"packing_fraction": 0.5},
        "solver": dict({"max_iterations": 5000}, **solver),
        "output": {"log_every": 10, "snapshot_every": 0, "checkpoint_every": 0},
        "stages": [{"name": "compress", "until": {"equilibrium": True, "max_steps": 3000}, "control": ctl},
                   {"name": "hold", "dt": 0.5 * T_I, "until": {"steps": 10000}, "control": ctl}],
    }


def run_one(seed: int, name: str, out: Path) -> dict:
    import pandas as pd

    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    folder = out / f"{name}_s{seed}"
    res = run_case(case_from_dict(rest_test_case(seed, SETTINGS[name])), folder, overwrite=True)
    log = pd.read_csv(folder / "log.csv")
    comp = log[log["stage_index"] == 0]
    hold = log[log["stage_index"] == 1]
    ke = hold["translational_energy"].to_numpy() / N / (1e-6 * P0 * D_MEAN ** 2)
    drift = np.abs(hold["packing_fraction"].to_numpy() - comp["packing_fraction"].iloc[-1])
    at_rest = "stage_end:equilibrium" in str(comp["event"].iloc[-1])
    held = len(hold) > 0   # a compression that runs into its safety limit leaves no hold (exit 3)
    row = {"seed": seed, "setting": name, "exit": res.exit_code, "equilibrium": at_rest,
           "compress_steps": int(comp["step"].iloc[-1]), "ke_max": float(ke.max()) if held else math.nan,
           "drift_max": float(drift.max()) if held else math.nan,
           "sweeps_compress": float(comp["iterations"].mean()),
           "sweeps_hold": float(hold["iterations"].mean()) if held else math.nan}
    row["passes"] = bool(at_rest and row["ke_max"] < 1.0 and row["drift_max"] < 1e-4)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7])
    ap.add_argument("--settings", nargs="+", choices=sorted(SETTINGS),
                    default=["quad-velocity", "flow1e-1-velocity", "flow1e-2-velocity", "flow1e-3-velocity"])
    ap.add_argument("--out", type=Path, default=Path("runs/rest_seeds"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(a.out / "rows.jsonl", "a") as f:
        for name in a.settings:
            for seed in a.seeds:
                r = run_one(seed, name, a.out)
                rows.append(r)
                f.write(json.dumps(r) + "\n")
                f.flush()
                print(json.dumps(r), flush=True)
    lines = ["| setting | passes | seeds failing (KE max / threshold, max phi drift) | sweeps per step: compression, "
             "hold |", "|---|---|---|---|"]
    for name in a.settings:
        rs = [r for r in rows if r["setting"] == name]
        fails = ", ".join(f"{r['seed']} ({r['ke_max']:.3g}, {r['drift_max']:.1e})" for r in rs if not r["passes"])
        lines.append(f"| {name} | {sum(r['passes'] for r in rs)} of {len(rs)} | {fails or '-'} | "
                     f"{np.median([r['sweeps_compress'] for r in rs]):.0f}, "
                     f"{np.median([r['sweeps_hold'] for r in rs]):.0f} |")
    (a.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
