"""Profiles across the gap of a run with walls (cdsim/walls.py): packing fraction, velocity, stress, stress ratio
and inertial number in slabs parallel to the walls, averaged over the snapshot frames of a strain window.

Definitions (z is the bounded axis, y in 2D; distances from the bottom wall plane, in mean diameters <d>):
  packing fraction   the exact volume (2D: area) of every grain inside the slab, over the slab's volume: disks
                     and spheres are cut by the slab planes analytically, so a layer of grains at a wall shows
                     as the peaks of the profile whatever the bin width
  velocity           the mass-weighted mean velocity of the mobile grains whose centre lies in the slab (the
                     fluctuating velocity of the snapshot plus the cell's affine field hdot h^-1 r)
  stress             Love-Weber: each contact line (centre of i to the centre of j's image, or to the foot on
                     a flat wall) adds f (x) l times the fraction of the line inside the slab, over the slab
                     volume; plus the kinetic part m v' v' of the grains whose centre lies in it (v' about the
                     slab's mean velocity); compression positive, f the force of i on j
  stress ratio       mu = -sigma_x,z / sigma_z,z (2D: -sigma_xy / sigma_yy), the shear stress over the normal
                     stress across the slab, as mu* of periodic shear (docs/postprocessing.md)
  inertial number    I = |d v_x / d z| <d> sqrt(rho / sigma_zz), the gradient by central differences
The strain window is that of the wall shear strain gamma_w = (u_top - u_bottom) / gap along x, counted from the
start of the last stage (log.csv's wall_*_displacement_x and wall_gap at the frame's step).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from cdsim.io.snapshots import read_frame
from cdsim.post.runfolder import RunFolder


def slab_volume(z: np.ndarray, r: np.ndarray, edges: np.ndarray, dim: int) -> np.ndarray:
    """(N, nb) volume (2D: area) of each grain (centre coordinate z, radius r) between consecutive edges."""
    t = np.clip((edges[None, :] - z[:, None]) / r[:, None], -1.0, 1.0)
    if dim == 2:
        cum = r[:, None] ** 2 * (np.arcsin(t) + t * np.sqrt(1.0 - t * t) + 0.5 * np.pi)
    else:
        cum = np.pi * r[:, None] ** 3 * (t - t ** 3 / 3.0 + 2.0 / 3.0)
    return np.diff(cum, axis=1)


def segment_fraction(za: np.ndarray, zb: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(nc, nb) fraction of each segment [za, zb] (along the bounded axis) inside each slab; a segment
    parallel to the slabs counts wholly in the slab that holds it."""
    lo = np.minimum(za, zb)[:, None]
    hi = np.maximum(za, zb)[:, None]
    length = hi - lo
    inside = np.clip(np.minimum(hi, edges[None, 1:]) - np.maximum(lo, edges[None, :-1]), 0.0, None)
    flat = length[:, 0] <= 1e-300
    frac = np.where(length > 0, inside / np.where(length > 0, length, 1.0), 0.0)
    if np.any(flat):
        k = np.clip(np.searchsorted(edges, lo[flat, 0], side="right") - 1, 0, len(edges) - 2)
        frac[flat] = 0.0
        frac[np.nonzero(flat)[0], k] = 1.0
    return frac


def frame_profiles(fr: dict, edges_rel: np.ndarray, density: float | None) -> dict:
    """Profiles of one frame; edges_rel: slab edges as distances from the bottom wall plane [m]."""
    d = fr["h"].shape[0]
    a = d - 1
    h = fr["h"]
    z0 = float(fr["wall_position"][0])
    edges = z0 + edges_rel
    pos = fr["position"]
    r = fr["radius"]
    mobile = fr["wall"] < 0
    area = float(abs(np.prod(np.diag(h)[:a])))
    width = np.diff(edges)
    slab = area * width
    phi = slab_volume(pos[:, a], r, edges, d).sum(axis=0) / slab
    vel = fr["velocity"].copy()
    if "hdot" in fr:
        vel += pos @ (fr["hdot"] @ np.linalg.inv(h)).T
    mass = fr.get("mass")
    if mass is None:
        vol = np.pi * r ** 2 if d == 2 else 4.0 / 3.0 * np.pi * r ** 3
        mass = (density or 1.0) * vol
    k = np.clip(np.searchsorted(edges, pos[:, a], side="right") - 1, 0, len(width) - 1)
    inb = mobile & (pos[:, a] >= edges[0]) & (pos[:, a] < edges[-1])
    m_bin = np.bincount(k[inb], weights=mass[inb], minlength=len(width))
    v_bin = np.zeros((len(width), d))
    for c in range(d):
        v_bin[:, c] = np.bincount(k[inb], weights=(mass * vel[:, c])[inb], minlength=len(width))
    v_mean = np.where(m_bin[:, None] > 0, v_bin / np.where(m_bin > 0, m_bin, 1.0)[:, None], np.nan)
    # stress: contact lines split over the slabs, plus the kinetic part about the slab's mean velocity
    ca, cb = fr["contact_a"], fr["contact_b"]
    l = cb - ca
    ln = np.linalg.norm(l, axis=1)
    n = np.where(ln[:, None] > 0, l / np.where(ln > 0, ln, 1.0)[:, None], 0.0)
    if d == 2:
        t = np.stack([-n[:, 1], n[:, 0]], axis=1)
        f = fr["normal_force"][:, None] * n + fr["tangential_force"][:, None] * t
    else:
        f = fr["normal_force"][:, None] * n + fr["tangential_force"]
    frac = segment_fraction(ca[:, a], cb[:, a], edges)
    sigma = np.einsum("cb,ci,cj->bij", frac, f, l) / slab[:, None, None]
    vp = vel - np.nan_to_num(v_mean)[k]
    kin = np.zeros((len(width), d, d))
    for i in range(d):
        for j in range(d):
            kin[:, i, j] = np.bincount(k[inb], weights=(mass * vp[:, i] * vp[:, j])[inb], minlength=len(width))
    sigma += kin / slab[:, None, None]
    return {"phi": phi, "velocity": v_mean, "sigma": sigma, "mass": m_bin}


def wall_strain(log, step: int, stage_start: int) -> float:
    """gamma_w at a logged step: (u_top - u_bottom)_x / gap, from the start of its stage."""
    steps = np.asarray(log["step"])
    row = int(np.searchsorted(steps, step))
    row = min(row, len(steps) - 1)
    row0 = min(int(np.searchsorted(steps, stage_start)), len(steps) - 1)

    def du(r):
        return float(log["wall_top_displacement_x"][r]) - float(log["wall_bottom_displacement_x"][r])

    return (du(row) - du(row0)) / float(log["wall_gap"][row])


def gap_profiles(run: str | Path | RunFolder, window: tuple[float, float] | None = None, bins_per_d: int = 4) -> dict:
    """Profiles of the last stage's snapshot frames with gamma_w in window (default: its second half), slabs of
    <d> / bins_per_d from the bottom wall to the smallest gap of those frames. Returns the slab centres z/<d>
    and the mean profiles (module docstring), the frames used and the window."""
    rf = run if isinstance(run, RunFolder) else RunFolder(run)
    log = rf.log()
    if "wall_gap" not in log:
        raise ValueError(f"{rf.path}: not a run with walls (log.csv has no wall columns)")
    table = rf.frame_table()
    if not table:
        raise FileNotFoundError(f"{rf.path}: no snapshots (set output.snapshot_every)")
    last = max(fr["stage"] for fr in table)
    frames = [fr for fr in table if fr["stage"] == last]
    stage_idx = np.asarray(log["stage_index"])
    start = int(np.asarray(log["step"])[np.nonzero(stage_idx == last)[0][0]]) if np.any(stage_idx == last) else 0
    start = max(start - 1, 0)
    gam = np.array([wall_strain(log, fr["step"], start) for fr in frames])
    if window is None:
        g1 = float(gam.max()) if gam.size else 0.0
        window = (0.5 * g1, g1)
    use = [fr for fr, g in zip(frames, gam, strict=True) if window[0] <= g <= window[1] + 1e-12]
    if not use:
        raise ValueError(f"no snapshot of the last stage has a wall strain in [{window[0]}, {window[1]}] "
                         f"(frames at {np.round(gam, 3).tolist()})")
    dim = rf.dim
    density = rf.case.get("particles", {}).get("density")
    data = [read_frame(fr["path"], dim) for fr in use]
    dmean = 2.0 * float(np.mean(data[0]["radius"]))
    gap = min(float(fr["wall_position"][1] - fr["wall_position"][0]) for fr in data)
    nb = max(1, int(math.floor(gap / dmean * bins_per_d)))
    edges_rel = np.linspace(0.0, gap, nb + 1)
    prof = [frame_profiles(fr, edges_rel, density) for fr in data]
    phi = np.mean([p["phi"] for p in prof], axis=0)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # a slab without a mobile grain centre: NaN
        vel = np.nanmean([p["velocity"] for p in prof], axis=0)
    sigma = np.mean([p["sigma"] for p in prof], axis=0)
    a = dim - 1
    szz = sigma[:, a, a]
    sxz = 0.5 * (sigma[:, 0, a] + sigma[:, a, 0])
    mu = np.where(szz > 0, -sxz / np.where(szz > 0, szz, 1.0), np.nan)
    z = 0.5 * (edges_rel[1:] + edges_rel[:-1])
    grad = np.gradient(vel[:, 0], z) if nb > 2 else np.full(nb, np.nan)
    rho = float(density) if density else float("nan")
    inertial = np.abs(grad) * dmean * np.sqrt(rho / np.where(szz > 0, szz, np.nan))
    return {"z_over_d": z / dmean, "phi": phi, "velocity_x": vel[:, 0], "sigma_zz": szz, "sigma_xz": sxz, "mu": mu,
            "inertial_number": inertial, "frames": [fr["index"] for fr in use], "window": list(window),
            "d_mean": dmean, "gap": gap}


def profiles_figure(prof: dict, path: Path, title: str = "") -> Path:
    """One PNG with the four profiles against z/<d>."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 4, figsize=(13, 4.2), sharey=True)
    z = prof["z_over_d"]
    for ax, key, label in ((axs[0], "phi", "packing fraction"), (axs[1], "velocity_x", "v_x [m/s]"),
                           (axs[2], "mu", "stress ratio -sigma_xz / sigma_zz"),
                           (axs[3], "inertial_number", "inertial number I")):
        ax.plot(prof[key], z, lw=1.2)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axs[3].set_xscale("log")
    axs[0].set_ylabel("distance from the bottom wall / <d>")
    g0, g1 = prof["window"]
    fig.suptitle(f"{title}  gamma_w in [{g0:.3g}, {g1:.3g}], {len(prof['frames'])} frames")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_profiles(run: str | Path | RunFolder, out_dir: str | Path | None = None,
                   window: tuple[float, float] | None = None, bins_per_d: int = 4) -> dict:
    """profiles.csv and profiles.png in out_dir (default RUN/plots); returns gap_profiles' dict with the files."""
    import csv

    rf = run if isinstance(run, RunFolder) else RunFolder(run)
    prof = gap_profiles(rf, window, bins_per_d)
    out = Path(out_dir) if out_dir is not None else rf.path / "plots"
    out.mkdir(parents=True, exist_ok=True)
    keys = ("z_over_d", "phi", "velocity_x", "sigma_zz", "sigma_xz", "mu", "inertial_number")
    with open(out / "profiles.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(keys)
        for r in range(len(prof["z_over_d"])):
            w.writerow([repr(float(prof[k][r])) for k in keys])
    profiles_figure(prof, out / "profiles.png", rf.path.name)
    prof["files"] = [str(out / "profiles.csv"), str(out / "profiles.png")]
    return prof
