"""The wall cases of ``cdsim bench accuracy`` (docs/walls.md; cdsim/walls.py):

  walls_column     a 2D column of disks settled under gravity on a flat frictional wall (periodic along x):
                   the bottom wall's normal stress times the period equals the weight, exactly (to the
                   solver's tolerance); the horizontal/vertical stress ratio K = sigma_xx / sigma_yy of the
                   column is reported (no reference: it depends on the deposition history)
  wall_effect      a dense 2D layer between two flat frictional walls compressed by the top wall to p0: the
                   packing fraction against the distance from a wall (slabs of <d>/8, averaged over both walls
                   and several seeds), its first peak, and the distance over which the layering decays
                   (an exponential envelope fitted to |phi - phi_core|), in <d>
  walls_mu_of_I    plane shear between rough walls at constant normal stress p0 against the periodic simple
                   shear of the same grains (the mu_of_I case: bidisperse disks, mu = 0.4): the stress ratio
                   of the core (more than CORE_D diameters from either wall; standard error over the frames) at
                   its inertial number, against the periodic mu*(I) interpolated at that I, at three wall speeds
                   (I ~ 1e-3, 1e-2, 1e-1); judged at the full size (2 combined standard errors)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cdsim.bench_accuracy import BIDISPERSE, P0, RHO, Check, _run

G = 9.81
#: the core of the plane-shear layer: slabs further than this from either wall (in mean diameters)
CORE_D = 5.0
#: the plane shears' time step keeps the top wall's displacement per step below this many mean diameters
WALL_STEP_D = 0.1

WALL_SIZES = {
    "quick": dict(n_column=120, n_effect=300, effect_seeds=(1,), n_ps=300, ps_I=(1e-3, 1e-2, 1e-1),
                  ps_strain=(2.0, 2.0, 4.0)),
    "full": dict(n_column=600, n_effect=1500, effect_seeds=(1, 2, 3), n_ps=1200, ps_I=(1e-3, 1e-2, 1e-1),
                 ps_strain=(6.0, 20.0, 12.0)),
}
# (full size, I = 1e-2: over the second half of gamma_w = 6 the core's mu was 2.4 standard errors below the
# periodic cell's, over the second half of 20 it agrees: docs/walls.md)
#: the top wall is brought to its shear speed in stages of at most this speed increment [m/s], each for a wall
#: travel of half a gap. Rigid rough walls set in motion at once dilate the layer impulsively: at I = 0.1 (a
#: wall speed of 14 m/s over the 1200-disk layer) the first shear step threw the stress-controlled top wall up
#: at 3.9 m/s, the layer became a gas (phi 0.34) and the wall left the box within gamma_w = 6. The I = 1e-2 speed
#: (1.4 m/s) starts from rest without a ramp.
WALL_RAMP_DV = 2.0


def _walls_case(n, h, stages, seed, friction=0.5, kind="flat", gravity=None, dt=2e-4, snapshot_every=0,
                radius=None, tol=1e-2, log_every=20):
    sim = {"dimension": 2, "seed": seed, "dt": dt}
    if gravity is not None:
        sim["gravity"] = gravity
    return {
        "simulation": sim,
        "particles": {"count": n, "density": RHO, "radius": radius or {"distribution": "uniform", "min": 0.8e-3,
                                                                         "max": 1.2e-3}},
        "contact": {"friction": friction},
        "cell": {"h": h},
        "walls": {"kind": kind},
        # reduction 0: docs/walls.md's figures were measured without it (the default "auto" takes it at rest)
        "solver": {"criterion": "flow", "tolerance": tol, "overlap_tolerance": 3e-3, "max_iterations": 5000,
                   "reduction": 0.0},
        "output": {"log_every": log_every, "snapshot_every": snapshot_every, "checkpoint_every": 0},
        "stages": stages,
    }


def case_column(work: Path, size: dict, seed: int = 401) -> tuple[list[Check], dict]:
    """Deposition under gravity, then the weight on the bottom wall."""
    n = size["n_column"]
    width = 0.02
    height = 2.2 * n * math.pi * 1.03e-6 / (0.5 * width)   # a gas at ~0.45 of the layer
    stage = {"name": "settle", "until": {"equilibrium": True, "max_time": 3.0},
             "control": {"xx": {"strain_rate": 0.0}}}
    d = _walls_case(n, [[width, 0.0], [0.0, height]], [stage], seed, gravity=[0.0, -G], tol=1e-3)
    res, log = _run(d, work / "walls_column")
    last = log.iloc[-1]
    import h5py

    with h5py.File(work / "walls_column" / "checkpoint.h5") as f:
        m = float(f["particles/mass"][:].sum())
    weight = m * G / width
    rel = float(last.wall_bottom_normal_stress / weight - 1.0)
    K = float(last.stress_xx / last.stress_yy)
    checks = [
        Check("walls_column", "bottom wall stress / (weight per unit length)", 1.0 + rel, 0.0, "1 (exact)",
              1.0 - 1e-3, 1.0 + 1e-3, "exact", "static equilibrium", bool(abs(rel) < 1e-3 and res.exit_code == 0),
              f"N = {n}, mu = 0.5 (walls too), flow rule 1e-3, {int(last.step)} steps"),
        Check("walls_column", "K = sigma_xx / sigma_yy of the column", K, 0.0, "reported", -math.inf, math.inf,
              "-", "(deposition history)", None, "the mean over the column (layer stress)"),
    ]
    return checks, {"weight": weight, "wall_stress": float(last.wall_bottom_normal_stress), "K": K,
                    "steps": int(last.step), "exit_code": res.exit_code}


def layering_decay(z: np.ndarray, phi: np.ndarray, core_from: float = 4.0) -> tuple[float, float, list]:
    """(decay length, noise floor, window amplitudes) of the layering: the amplitude A_k = max - min of phi over
    each window [k, k + 1) <d> from the wall, the floor A_noise the median A_k of the core (z > core_from), and
    A_k - A_noise = A_0 exp(-z_k / xi) fitted (least squares on the log) over the windows from the wall on
    while A_k > 1.5 A_noise. inf when fewer than two windows stand out of the floor."""
    k = np.floor(z).astype(int)
    amps = np.array([np.ptp(phi[k == w]) if np.any(k == w) else np.nan for w in range(k.max() + 1)])
    zc = np.arange(len(amps)) + 0.5
    floor = float(np.nanmedian(amps[zc > core_from])) if np.any(zc > core_from) else 0.0
    use = []
    for w, a in enumerate(amps):
        if not a > 1.5 * floor:
            break
        use.append(w)
    if len(use) < 2:
        return math.inf, floor, amps.tolist()
    slope = np.polyfit(zc[use], np.log(amps[use] - floor), 1)[0]
    return (float(-1.0 / slope) if slope < 0 else math.inf), floor, amps.tolist()


def case_wall_effect(work: Path, size: dict) -> tuple[list[Check], dict]:
    from cdsim.post.profiles import frame_profiles
    from cdsim.post.runfolder import RunFolder

    n = size["n_effect"]
    width = 0.04
    height = n * math.pi * 1.03e-6 / (0.55 * width)
    stage = {"name": "compress", "until": {"equilibrium": True, "max_time": 3.0},
             "control": {"xx": {"strain_rate": 0.0}}, "walls": {"top": {"normal": {"stress": P0}}}}
    dmean = 2.0e-3
    frames = []
    for seed in size["effect_seeds"]:
        d = _walls_case(n, [[width, 0.0], [0.0, height]], [stage], 500 + seed, snapshot_every=100000, tol=1e-2)
        out = work / f"wall_effect_{seed}"
        _run(d, out, reuse=True)   # (reuse: a finished run of the very same case is kept)
        frames.append(RunFolder(out).frame(-1))
    # the same slabs for every seed: up to the smallest half gap
    half = min(0.5 * float(fr["wall_position"][1] - fr["wall_position"][0]) for fr in frames)
    edges = np.arange(0.0, half + 1e-12, dmean / 8.0)
    profs = []
    for fr in frames:
        # the bottom half from the bottom wall, the top half mirrored from the top wall
        bottom = frame_profiles(fr, edges, RHO)["phi"]
        mirrored = dict(fr)
        mirrored["position"] = fr["position"].copy()
        mirrored["position"][:, 1] = fr["wall_position"][0] + fr["wall_position"][1] - fr["position"][:, 1]
        top = frame_profiles(mirrored, edges, RHO)["phi"]
        profs += [bottom, top]
    phi = np.mean(profs, axis=0)
    z = (0.5 * (edges[1:] + edges[:-1])) / dmean
    core = phi[z > 4.0].mean() if np.any(z > 4.0) else float("nan")
    k1 = int(np.argmax(phi[z < 1.0]))
    xi, floor, amps = layering_decay(z, phi)
    checks = [
        Check("wall_effect", "first peak of phi(z): position / <d>", float(z[k1]), 0.0, "reported (~ r/<d> = 0.5)",
              -math.inf, math.inf, "-", "layering at a flat wall", None, f"N = {n}, peak phi {phi[k1]:.3f}"),
        Check("wall_effect", "decay length of the layering / <d>", xi, 0.0, "reported (a few <d>)", -math.inf,
              math.inf, "-", "layering at a flat wall", None,
              f"core phi (z > 4 <d>) {core:.4f}; window amplitudes {np.round(amps[:6], 3).tolist()}, floor "
              f"{floor:.3f} ({len(profs)} wall profiles)"),
    ]
    return checks, {"z_over_d": z.tolist(), "phi": phi.tolist(), "core_phi": float(core), "decay_d": xi,
                    "first_peak_d": float(z[k1]), "window_amplitudes": amps, "noise_floor": floor}


def plot_wall_effect(out: Path, info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.plot(info["z_over_d"], info["phi"], lw=1.2)
    ax.axhline(info["core_phi"], color="k", lw=0.8, ls="--", label=f"core {info['core_phi']:.3f}")
    ax.set_xlabel("distance from the wall / <d>")
    ax.set_ylabel("packing fraction (slabs of <d>/8)")
    ax.set_title(f"wall effect: layering decays over {info['decay_d']:.2g} <d>")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "wall_effect.png", dpi=110)
    plt.close(fig)


def plane_shear_stages(V: float, t_shear: float, gap: float) -> list[dict]:
    """The stages of a plane shear at P0: compression by the top wall to equilibrium, the top wall brought to the
    speed V in steps of at most WALL_RAMP_DV (each for a wall travel of half the gap), the shear at V for
    t_shear; the x period held at zero rate throughout."""
    ctl = {"xx": {"strain_rate": 0.0}}
    n_ramp = max(1, math.ceil(V / WALL_RAMP_DV))
    ramp = [V * (j + 1) / n_ramp for j in range(n_ramp - 1)]
    return [{"name": "compress", "until": {"equilibrium": True, "max_time": 2.0}, "control": ctl,
             "walls": {"top": {"normal": {"stress": P0}}}},
            *[{"name": f"ramp{j}", "until": {"time": 0.5 * gap / vj}, "control": ctl,
               "walls": {"top": {"normal": {"stress": P0}, "x": {"velocity": vj}}}} for j, vj in enumerate(ramp)],
            {"name": "shear", "until": {"time": t_shear}, "control": ctl,
             "walls": {"top": {"normal": {"stress": P0}, "x": {"velocity": V}}}}]


def case_walls_mu_of_inertial(work: Path, size: dict, periodic_points: list | None,
                              judge: bool = False) -> tuple[list[Check], dict]:
    """Plane shear between rough walls at p0, bidisperse disks with mu = 0.4 (the grains of the periodic
    mu_of_I case); top wall speeds V = I_target * gap / (<d> sqrt(rho / p0))."""
    from cdsim.post.profiles import frame_profiles, gap_profiles
    from cdsim.post.runfolder import RunFolder

    n = size["n_ps"]
    width = 0.04
    height = n * math.pi * (0.5 * (1e-3 ** 2 + 1.4e-3 ** 2)) / (0.5 * width)
    dmean = 2.4e-3
    rows = []
    slabs = []
    for k, I in enumerate(size["ps_I"]):
        gap_est = height * 0.5 / 0.82
        rate = I / (dmean * math.sqrt(RHO / P0))
        V = rate * gap_est
        strain = size["ps_strain"][k]
        t_shear = strain / rate
        stages = plane_shear_stages(V, t_shear, gap_est)
        # the top wall may move at most WALL_STEP_D mean diameters per step (at I = 0.1 and a gap of ~40 <d> it
        # runs at 7 m/s: at dt = 2e-4 s that is 0.6 <d> per step, and the run stopped on a runaway grain)
        dt = min(2e-4, WALL_STEP_D * dmean / V)
        snap = max(1, int(t_shear / dt / 40))
        d = _walls_case(n, [[width, 0.0], [0.0, height]], stages, 601, friction=0.4, kind="rough",
                        radius=BIDISPERSE, snapshot_every=snap, tol=1e-2, log_every=50, dt=dt)
        out = work / f"walls_muI_{k}"
        res, log = _run(d, out)
        # the second half of the wall strain the shear reached (a layer that dilates reaches less than planned)
        prof = gap_profiles(out, window=None, bins_per_d=1)
        z = prof["z_over_d"]
        core = (z > CORE_D) & (z < prof["gap"] / prof["d_mean"] - CORE_D)
        # the core's mu per frame (its shear over its normal stress), for a standard error over the frames
        edges = np.array([CORE_D, prof["gap"] / prof["d_mean"] - CORE_D]) * prof["d_mean"]
        rf = RunFolder(out)
        per = []
        for fk in prof["frames"]:
            sg = frame_profiles(rf.frame(fk), edges, RHO)["sigma"][0]
            per.append(-0.5 * (sg[0, 1] + sg[1, 0]) / sg[1, 1])
        per = np.array(per)
        mu_core = float(per.mean())
        mu_err = float(per.std(ddof=1) / math.sqrt(per.size)) if per.size > 1 else math.inf
        I_core = float(np.nanmean(prof["inertial_number"][core])) if np.any(core) else float("nan")
        phi_core = float(np.nanmean(prof["phi"][core])) if np.any(core) else float("nan")
        rows.append({"I_target": I, "V": V, "mu_core": mu_core, "mu_core_err": mu_err, "I_core": I_core,
                     "phi_core": phi_core, "gamma_w": prof["window"][1], "gamma_planned": strain,
                     "exit_code": res.exit_code, "frames": len(prof["frames"]), "gap_d": prof["gap"] / prof["d_mean"]})
        slabs.append({"I": prof["inertial_number"][core].tolist(), "mu": prof["mu"][core].tolist()})
    checks = []
    pts = sorted(periodic_points or [], key=lambda p: p["I"])
    for r in rows:
        ref = ref_err = None
        if len(pts) >= 2 and math.isfinite(r["I_core"]):
            # the periodic mu*(I) at the core's I: linear in log I between the measured points (and their errors)
            lx = np.log([p["I"] for p in pts])
            ref = float(np.interp(math.log(r["I_core"]), lx, [p["mu_star"] for p in pts]))
            ref_err = float(np.interp(math.log(r["I_core"]), lx, [p["mu_star_err"] for p in pts]))
        err = math.hypot(r["mu_core_err"], ref_err or 0.0)
        low, high = (ref - 2 * err, ref + 2 * err) if ref is not None else (-math.inf, math.inf)
        checks.append(Check("walls_mu_of_I", f"core mu at I = {r['I_core']:.3g} (wall speed for {r['I_target']:g})",
                            r["mu_core"], r["mu_core_err"],
                            f"periodic {ref:.3f} +- {ref_err:.3f}" if ref is not None else "periodic (run mu_of_I)",
                            low, high, "M", "periodic simple shear of the same grains (mu_of_I), at the same I",
                            (bool(low <= r["mu_core"] <= high) if judge else None) if ref is not None else None,
                            f"N = {n}, rough walls, core > {CORE_D:g} <d> from the walls, {r['frames']} frames over "
                            f"gamma_w {0.5 * r['gamma_w']:.3g}-{r['gamma_w']:.3g} (planned {r['gamma_planned']:g}), "
                            f"core phi {r['phi_core']:.3f}; band: 2 combined standard errors"))
    return checks, {"rows": rows, "slabs": slabs}


def plot_walls_mu_of_inertial(out: Path, info: dict, periodic: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for r, s in zip(info["rows"], info["slabs"], strict=True):
        sc = ax.scatter(s["I"], s["mu"], s=8, alpha=0.35,
                        label=f"plane shear, core slabs of <d> (wall speed for I={r['I_target']:g})")
        ax.errorbar([r["I_core"]], [r["mu_core"]], yerr=[2 * r["mu_core_err"]], fmt="o", ms=8,
                    color=sc.get_facecolor()[0], mec="k", label="plane shear, the core (2 s.e.)")
    if periodic is not None:
        pts = periodic["points"]
        ax.errorbar([p["I"] for p in pts], [p["mu_star"] for p in pts], yerr=[2 * p["mu_star_err"] for p in pts],
                    fmt="ks", label="periodic simple shear (mu_of_I)")
        x = np.logspace(-3.2, -0.8, 50)
        ax.plot(x, periodic["fit"]["mu_min"] + periodic["fit"]["b"] * x, "k--", lw=0.8, label="periodic fit")
    ax.set_xscale("log")
    ax.set_xlabel("inertial number I")
    ax.set_ylabel("stress ratio mu")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "walls_mu_of_I.png", dpi=110)
    plt.close(fig)
