"""How the fictive cell mass m_h shapes stress control: relaxation of a compressed gas and stress tracking
under shear, for cell.mass = "auto" and 10x either side (issue 3, docs/cell-mass.md).

    python scripts/cell_mass_study.py [--out docs/figures] [--n 400] [--quick]

Writes cell_mass_relaxation.png (stress components against time during a stress-controlled compression
of a gas, and h), cell_mass_shear.png (sigma_yy / target under simple shear at constant normal stress)
and cell_mass.csv (one row per mass scale and test), and prints the table.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from pathlib import Path

import numpy as np

P0 = 1.0e4


def case_dict(n, scale, stages, seed=21, tol=1e-4, dt=1e-4, phi=0.5, friction=0.5):
    return {
        "simulation": {"dimension": 2, "seed": seed, "dt": dt},
        "particles": {"count": n, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "contact": {"friction": friction},
        "cell": {"packing_fraction": phi, "mass_scale": scale},
        "solver": {"tolerance": tol, "max_iterations": 5000},
        "output": {"log_every": 1, "snapshot_every": 0},
        "stages": stages,
    }


def main(argv=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--quick", action="store_true", help="fewer grains and a shorter shear")
    ap.add_argument("--work", default="", help="folder for the runs (reused when they exist)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    n = 150 if a.quick else a.n
    shear_strain = 0.1 if a.quick else 0.4
    scales = [0.1, 1.0, 10.0]
    rows = []
    logs = {}
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="cdsim_cellmass_"))
    compress = {"name": "compress", "until": {"equilibrium": True, "max_time": 0.5},
                "control": {"xx": {"stress": P0}, "yy": {"stress": P0}, "xy": {"stress": 0.0}}}
    shear = {"name": "shear", "until": {"strain_xy": shear_strain},
             "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": P0}, "xy": {"strain_rate": 2.0}}}
    for scale in scales:
        case = case_from_dict(case_dict(n, scale, [copy.deepcopy(compress), copy.deepcopy(shear)]))
        run_dir = work / f"s{scale}"
        if (run_dir / "summary.json").exists():
            import json

            summary = json.loads((run_dir / "summary.json").read_text())
        else:
            summary = run_case(case, run_dir, overwrite=True).summary
        log = pd.read_csv(run_dir / "log.csv")
        logs[scale] = log
        c = log[log.stage == "compress"]
        s = log[log.stage == "shear"]
        # relaxation: time after which every stress-controlled component stays within 1 % of its target
        dev = np.maximum.reduce([(c.stress_xx - P0).abs().to_numpy(), (c.stress_yy - P0).abs().to_numpy(),
                                 c.stress_xy.abs().to_numpy()]) / P0
        bad = np.nonzero(dev > 0.01)[0]
        t_relax = float(c.time.iloc[bad[-1] + 1]) if len(bad) and bad[-1] + 1 < len(c) else float("nan")
        devs = (s.stress_yy - P0) / P0
        rows.append({
            "mass_scale": scale, "cell_mass_kg_per_m": summary["cell_mass"],
            "compress_steps": int(len(c)), "t_within_1pct_s": t_relax,
            "peak_rate_1_per_s": float(c[["strain_rate_xx", "strain_rate_yy"]].abs().max().max()),
            "final_phi": float(c.packing_fraction.iloc[-1]),
            "shear_sigma_yy_dev_rms": float(devs.std()), "shear_sigma_yy_dev_max": float(devs.abs().max()),
            "shear_rate_yy_rms": float(s.strain_rate_yy.std()), "shear_iterations_mean": float(s.iterations.mean()),
            "shear_mu_star": float((-s.stress_xy / s.stress_yy).iloc[len(s) // 4:].mean()),
        })
    df = pd.DataFrame(rows)
    df.to_csv(out / "cell_mass.csv", index=False)
    print(df.to_string(index=False, float_format=lambda x: f"{x:.4g}"))

    fig, axs = plt.subplots(2, 3, figsize=(13, 6.5), sharex="col")
    for k, scale in enumerate(scales):
        c = logs[scale][logs[scale].stage == "compress"]
        ax = axs[0, k]
        for comp, col in (("xx", "C0"), ("yy", "C1"), ("xy", "C2")):
            ax.plot(c.time * 1e3, c[f"stress_{comp}"] / P0, col, lw=1, label=f"$\\sigma_{{{comp}}}/p_0$")
        ax.axhline(1.0, color="k", lw=0.5)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylim(-0.5, 2.5)
        label = "auto" if scale == 1.0 else f"{scale:g} x auto"
        ax.set_title(f"m_h = {label}")
        ax.legend(fontsize=8)
        ax = axs[1, k]
        for comp, col in (("xx", "C0"), ("yy", "C1"), ("xy", "C2")):
            ax.plot(c.time * 1e3, c[f"h_{comp}"] * 1e3, col, lw=1, label=f"$h_{{{comp}}}$")
        ax.set_xlabel("time [ms]")
        ax.legend(fontsize=8)
    axs[0, 0].set_ylabel("stress / target")
    axs[1, 0].set_ylabel("h components [mm]")
    fig.suptitle(f"Stress-controlled compression of a gas ({n} disks, phi 0.5 -> jammed, p0 = 10 kPa)")
    fig.tight_layout()
    fig.savefig(out / "cell_mass_relaxation.png", dpi=110)

    fig, ax = plt.subplots(figsize=(8, 4))
    for scale in scales:
        s = logs[scale][logs[scale].stage == "shear"]
        label = "auto" if scale == 1.0 else f"{scale:g} x auto"
        ax.plot(s.stage_strain_xy, s.stress_yy / P0, lw=0.8, label=f"m_h = {label}")
    ax.set_xlabel("shear strain")
    ax.set_ylabel(r"$\sigma_{yy}$ / target")
    ax.set_title("Simple shear at constant normal stress (rate 2/s, I ~ 2e-3)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "cell_mass_shear.png", dpi=110)
    return df


if __name__ == "__main__":
    main()
