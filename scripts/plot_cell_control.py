"""Figures of the cell control for the shipped cases (docs/figures/, GitHub issue 3).

    cdsim run configs/simple_shear.toml -o runs/simple_shear
    cdsim run configs/iso_compression.toml -o runs/iso_compression
    python scripts/plot_cell_control.py [--shear RUN] [--compress RUN] [--out docs/figures]

simple_shear_p_qp.png: p / p_target and q/p against the shear strain of the shear stage, remaps marked.
iso_compression_h.png: the cell matrix components h_xx, h_yy, h_xy and the stresses during the compression.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def _target(case_toml: Path, stage: str, comp: str) -> float | None:
    import tomllib

    case = tomllib.loads(case_toml.read_text(encoding="utf-8"))
    for s in case["stages"]:
        if s.get("name") == stage:
            return s["control"][comp].get("stress")
    return None


def plot_shear(run: Path, out: Path) -> Path:
    log = pd.read_csv(run / "log.csv")
    shear = log[log.stage == log.stage.iloc[-1]]
    name = shear.stage.iloc[0]
    p_target = _target(run / "case.toml", name, "yy") or float(shear.p.mean())
    g = shear.stage_strain_xy.to_numpy()
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axs[0].plot(g, shear.p / p_target, lw=0.8, label="p / σ_yy target")
    axs[0].plot(g, shear.stress_yy / p_target, lw=0.8, alpha=0.7, label="σ_yy / target (imposed)")
    axs[0].set_ylabel("stress / σ_yy target")
    axs[1].plot(g, shear.q_over_p, lw=0.8, color="C2", label="q/p")
    axs[1].plot(g, -shear.stress_xy / shear.stress_yy, lw=0.8, color="C3", alpha=0.7, label="τ/σ_n = −σ_xy/σ_yy")
    axs[1].set_ylabel("stress ratio")
    axs[1].set_xlabel(f"shear strain γ of stage '{name}'")
    remap_at = g[np.flatnonzero(np.diff(shear.remaps.to_numpy()) > 0) + 1]
    for ax in axs:
        for x in remap_at:
            ax.axvline(x, color="0.8", lw=0.6, zorder=0)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axs[0].set_title(f"{run.name}: simple shear at constant σ_yy ({len(remap_at)} remaps, grey lines)")
    fig.tight_layout()
    path = out / "simple_shear_p_qp.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_compression(run: Path, out: Path) -> Path:
    log = pd.read_csv(run / "log.csv")
    comp = log[log.stage == log.stage.iloc[0]]
    name = comp.stage.iloc[0]
    p_target = _target(run / "case.toml", name, "xx") or float(comp.p.iloc[-1])
    t = comp.time.to_numpy()
    fig, axs = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    axs[0].plot(t, comp.h_xx * 1e3, label="h_xx")
    axs[0].plot(t, comp.h_yy * 1e3, "--", label="h_yy")
    axs[0].set_ylabel("h [mm]")
    axs[1].plot(t, comp.h_xy * 1e3, color="C2", label="h_xy")
    axs[1].set_ylabel("h_xy [mm]")
    axs[2].plot(t, comp.stress_xx / p_target, lw=0.8, label="σ_xx / target")
    axs[2].plot(t, comp.stress_yy / p_target, lw=0.8, label="σ_yy / target")
    axs[2].plot(t, comp.stress_xy / p_target, lw=0.8, label="σ_xy / target")
    axs[2].set_ylim(-0.5, 2.0)
    axs[2].set_ylabel("stress / p target")
    axs[2].set_xlabel("time [s]")
    lim = comp.rate_limited.to_numpy() > 0
    if lim.any():
        axs[0].fill_between(t, 0, 1, where=lim, transform=axs[0].get_xaxis_transform(), color="0.9",
                            label="rate bound binds")
    for ax in axs:
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axs[2].set_xscale("log")  # the gas collapses within ~10 ms, then the packing settles for ~0.2 s
    axs[0].set_title(f"{run.name}, stage '{name}': every component stress-controlled, "
                     f"φ {comp.packing_fraction.iloc[0]:.3f} → {comp.packing_fraction.iloc[-1]:.4f}", fontsize=10)
    fig.tight_layout()
    path = out / "iso_compression_h.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shear", type=Path, default=Path("runs/simple_shear"))
    ap.add_argument("--compress", type=Path, default=Path("runs/iso_compression"))
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    print(plot_shear(a.shear, a.out))
    print(plot_compression(a.compress, a.out))
