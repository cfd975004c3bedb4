"""PNG figures of a run (log.csv) and of a snapshot analysis, with matplotlib's Agg canvas.

No pyplot: figures are ``matplotlib.figure.Figure`` objects saved directly (no global state, no display).

``plot_run`` draws, against strain and against time, one figure per quantity: the stress components
(every ``stress_*`` column of the header), p and q, q/p, packing fraction, coordination, solver iterations;
plus ``overview.png``; and, when a stage shears, ``mu_star.png``: the stress ratio mu* = tau / sigma_n of every
shear stage against the stage's shear strain and against time (``shear_stages``, ``stress_ratio_figure``).
Stage boundaries are dashed vertical lines with the stage names on top. The strain
axis is, by default, the accumulated strain ``sum over rows of sqrt(sum_kl (d strain_kl)^2)`` over the
``strain_<kl>`` columns (monotone over every stage; it is |gamma| in simple shear and sqrt(2) |eps| in a 2D
isotropic compression); ``strain="strain_xy"`` (any log column) plots against that column instead. Beside
the PNGs: ``plot_data.csv`` (the x axes and every plotted column, one row per log row; ``shear_strain`` and
``mu_star`` are NaN outside the shear stages) and ``plots.json``
(the files and, per figure and panel, the axis labels and the number of points of every line as drawn).

Every axis and colour bar names its unit, SI as in the case (``cdsim.post.runfolder.column_unit``): stresses
in Pa, time in s, velocities in m/s, lengths in m; ``[–]`` marks a dimensionless quantity or a count. 2D
quantities are per unit thickness (a 2D energy is in J/m).

3D runs get the same figures: the six stress components, and p and q with their 3D definitions in the
titles (p = tr sigma / 3, q = sqrt(3 J2) = sqrt(3/2 s:s), as in log.csv). The grain pictures of ``cdsim
analyze`` are 2D drawings; in 3D the velocity map is a SLICE, the mid-plane z = h_zz / 2 parallel to xy,
with the cross-sections of the spheres it cuts (``velocity_map_figure``), and the contact orientations are
densities of |n . e| for e = x, y, z and the principal fabric direction (``orientation_figure_3d``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from cdsim.post.runfolder import RunFolder, RunLog, column_unit

__all__ = ["plot_run", "strain_axis", "shear_stages", "stress_ratio_figure", "QUANTITIES"]

# name, title, y label (with its unit), columns (a trailing * is a prefix)
# 3D titles where the definition differs from 2D (q = (s1 - s2) / 2 in 2D)
TITLES_3D = {
    "p_q": "Mean stress p = tr(sigma)/3 and deviator q = sqrt(3 J2) = sqrt(3/2 s:s)",
    "q_over_p": "Stress ratio q/p, q = sqrt(3 J2)",
}

QUANTITIES = [
    ("stress", "Stress components (compression positive)", "σ [Pa]", ["stress_*"]),
    ("p_q", "Mean stress p and deviator q", "p, q [Pa]", ["p", "q"]),
    ("q_over_p", "Stress ratio q/p", "q/p [–]", ["q_over_p"]),
    ("packing_fraction", "Packing fraction", "packing fraction φ [–]", ["packing_fraction"]),
    ("coordination", "Coordination number z = 2 Nc / N", "z [–]", ["coordination"]),
    ("iterations", "Solver iterations per step", "Gauss–Seidel sweeps per step [–]", ["iterations"]),
]
#: x label of the time panels
TIME_LABEL = "t [s]"
#: y label of the stress-ratio figure (mu_star.png)
MU_LABEL = "μ* = τ / σ_n [–]"
#: x label of its strain panel: each shear stage's own shear strain, counted from the stage start
SHEAR_STRAIN_LABEL = "shear strain of the stage γ [–]"
#: a stage is a shear when its largest |stage_strain_kl| (k != l) at its last log row reaches this: the rule
#: of the run summary's shear plateau (cdsim.run.SHEAR_MIN_STRAIN, PLATEAU_FROM; a test keeps them equal)
SHEAR_MIN_STRAIN = 0.05
PLATEAU_FROM = 0.5


def _new_figure(w: float, h: float):
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("the figures need matplotlib: pip install matplotlib") from None

    return Figure(figsize=(w, h), dpi=110, layout="constrained")


def strain_axis(log: RunLog, strain: str = "auto", dim: int = 2) -> tuple[np.ndarray, str]:
    """The x values for "against strain" and their label (with its unit)."""
    if strain != "auto":
        if strain not in log:
            raise KeyError(f"log.csv has no column {strain!r} (columns: {', '.join(log.columns)})")
        return np.asarray(log[strain], dtype=float), f"{strain} [{column_unit(strain, dim)}]"
    comps = [c for c in log.columns if c.startswith("strain_") and not c.startswith("strain_rate")]
    if not comps:
        return np.arange(len(log), dtype=float), "log row [–]"
    E = np.stack([np.nan_to_num(np.asarray(log[c], dtype=float)) for c in comps], axis=1)
    dE = np.diff(np.vstack([np.zeros((1, E.shape[1])), E]), axis=0)
    return np.cumsum(np.sqrt((dE**2).sum(axis=1))), "accumulated strain Σ|Δε| [–]"


def _columns(log: RunLog, spec: list[str]) -> list[str]:
    out = []
    for s in spec:
        if s.endswith("*"):
            out += [c for c in log.columns if c.startswith(s[:-1])]
        elif s in log:
            out.append(s)
    return out


def _mark_stages(ax, x: np.ndarray, spans: list[dict], names_on_top: bool = True) -> None:
    from matplotlib.transforms import blended_transform_factory

    tr = blended_transform_factory(ax.transData, ax.transAxes)
    for k, sp in enumerate(spans):
        x0 = x[sp["row_first"]] if k == 0 else x[spans[k - 1]["row_last"]]
        x1 = x[sp["row_last"]]
        if k > 0:
            ax.axvline(x0, color="0.35", ls="--", lw=0.9, zorder=0)
        if names_on_top and math.isfinite(x0) and math.isfinite(x1):
            ax.text(0.5 * (x0 + x1), 1.01, sp["name"] or f"stage {sp['index']}", transform=tr, ha="center",
                    va="bottom", fontsize=8, color="0.25")


def _draw(ax, x, log: RunLog, cols: list[str], spans, xlabel: str, ylabel: str, max_iter=None) -> list[dict]:
    lines = []
    for c in cols:
        y = np.asarray(log[c], dtype=float)
        (ln,) = ax.plot(x, y, lw=1.2, label=c)
        lines.append({"label": c, "n_points": int(len(ln.get_xdata()))})
    if cols == ["iterations"] and "unconverged_steps" in log:
        bad = np.asarray(log["unconverged_steps"], dtype=float) > 0
        if bad.any():
            ax.plot(x[bad], np.asarray(log["iterations"])[bad], "x", color="C3", ms=4,
                    label="rows with unconverged steps")
        if max_iter:
            ax.axhline(max_iter, color="C3", lw=0.8, ls=":", label=f"max_iterations = {max_iter}")
    _mark_stages(ax, x, spans)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if len(cols) > 1 or cols == ["iterations"]:
        ax.legend(fontsize=8, loc="best")
    return lines


def shear_stages(log: RunLog) -> list[dict]:
    """The stages of the log that shear, each with its stress ratio per log row.

    For every stage (a run of equal ``stage_index``): the shear component kl is the off-diagonal component
    (xy in 2D; xy, xz or yz in 3D) with the largest |stage_strain_kl| at the stage's last log row; the stage
    is a shear when that strain reaches SHEAR_MIN_STRAIN. With s = sign(gamma_end): the shear strain is
    gamma = s stage_strain_kl (positive along the shear), tau = -s sigma_kl (compression-positive stresses:
    a packing resisting a positive shear has sigma_kl < 0), sigma_n = sigma_ll, the normal stress on the
    shear plane (sigma_yy for xy, sigma_zz for xz and yz), and mu* = tau / sigma_n (NaN where sigma_n <= 0).
    The plateau is the mean of mu* over the rows with gamma >= PLATEAU_FROM gamma_end, the value that the
    run summary prints for the last stage. The curve starts from the state the shear starts from: the last
    log row before the stage (the previous stage's end), at gamma = 0. Returns one dict per shear stage:
    index, name, component, normal, sign, rows (log row indices, that row first), gamma, tau, sigma_n, mu,
    time, plateau, plateau_from, gamma_end."""
    offdiag = [c for c in ("xy", "xz", "yz") if f"stage_strain_{c}" in log and f"stress_{c}" in log
               and f"stress_{c[1] * 2}" in log]
    out = []
    if not offdiag:
        return out
    for sp in log.stage_spans():
        rows = np.arange(sp["row_first"], sp["row_last"] + 1)
        end = {c: float(log[f"stage_strain_{c}"][sp["row_last"]]) for c in offdiag}
        comp = max(offdiag, key=lambda c: abs(end[c]) if math.isfinite(end[c]) else -1.0)
        g_end = end[comp]
        if not (math.isfinite(g_end) and abs(g_end) >= SHEAR_MIN_STRAIN):
            continue
        sign = 1.0 if g_end > 0 else -1.0
        normal = comp[1] * 2
        gamma = sign * np.asarray(log[f"stage_strain_{comp}"], dtype=float)[rows]
        if sp["row_first"] > 0:   # the state the shear starts from: the previous stage's last row, at gamma = 0
            rows = np.concatenate([[sp["row_first"] - 1], rows])
            gamma = np.concatenate([[0.0], gamma])
        tau = -sign * np.asarray(log[f"stress_{comp}"], dtype=float)[rows]
        sig_n = np.asarray(log[f"stress_{normal}"], dtype=float)[rows]
        with np.errstate(divide="ignore", invalid="ignore"):
            mu = np.where(sig_n > 0, tau / sig_n, np.nan)
        win = (gamma >= PLATEAU_FROM * abs(g_end)) & np.isfinite(mu)
        out.append({"index": sp["index"], "name": sp["name"], "component": comp, "normal": normal, "sign": sign,
                    "rows": rows, "gamma": gamma, "tau": tau, "sigma_n": sig_n, "mu": mu,
                    "time": np.asarray(log["time"], dtype=float)[rows],
                    "plateau": float(np.mean(mu[win])) if win.any() else math.nan,
                    "plateau_from": PLATEAU_FROM * abs(g_end), "gamma_end": abs(g_end)})
    return out


def stress_ratio_figure(log: RunLog, title: str = "", stages: list[dict] | None = None):
    """The stress ratio mu* = tau / sigma_n of every shear stage (``shear_stages``) against the stage's shear
    strain (left) and against time (right), with each stage's plateau (mean over the last half of its shear
    strain, dashed) and the Lees-Edwards remaps (dotted). Returns ``(figure, panels)`` where ``panels`` is the
    plots.json description; None when the log has no shear stage. The mu* curves are the figure's lines with
    gid ``mu:<stage index>``, the plateaus ``plateau:<stage index>``, the remaps ``remap``."""
    stages = shear_stages(log) if stages is None else stages
    if not stages:
        return None
    fig = _new_figure(11, 4)
    a_g, a_t = fig.subplots(1, 2)
    remap = np.array(["remap" in (e or "") for e in log["event"]]) if "event" in log else np.zeros(len(log), bool)
    panels = [{"x": SHEAR_STRAIN_LABEL, "y": MU_LABEL, "lines": []}, {"x": TIME_LABEL, "y": MU_LABEL, "lines": []}]
    for k, s in enumerate(stages):
        col = f"C{k % 10}"
        sgn = "-" if s["sign"] > 0 else "+"
        label = (f"stage '{s['name']}': τ = {sgn}σ_{s['component']}, σ_n = σ_{s['normal']}, "
                 f"γ = {'' if s['sign'] > 0 else '−'}stage_strain_{s['component']}")
        plat = f"plateau μ* = {s['plateau']:.3f} (mean over γ ≥ {s['plateau_from']:.3g})"
        for ax, x, panel in ((a_g, s["gamma"], panels[0]), (a_t, s["time"], panels[1])):
            (ln,) = ax.plot(x, s["mu"], color=col, lw=1.2, label=label, gid=f"mu:{s['index']}")
            line = {"label": label, "stage": s["name"], "stage_index": s["index"], "component": s["component"],
                    "normal": s["normal"], "n_points": int(len(ln.get_xdata())), "plateau": s["plateau"]}
            if math.isfinite(s["plateau"]):
                x0 = s["plateau_from"] if ax is a_g else float(s["time"][s["gamma"] >= s["plateau_from"]][0])
                ax.plot([x0, x[-1]], [s["plateau"]] * 2, color=col, ls="--", lw=1.0, label=plat,
                        gid=f"plateau:{s['index']}")
            panel["lines"].append(line)
        for xr in s["gamma"][remap[s["rows"]]]:
            a_g.axvline(xr, color="0.5", ls=":", lw=0.9, gid="remap")
    for xr in np.asarray(log["time"], dtype=float)[remap]:
        a_t.axvline(xr, color="0.5", ls=":", lw=0.9, gid="remap")
    _mark_stages(a_t, np.asarray(log["time"], dtype=float), log.stage_spans())
    for ax, xl in ((a_g, SHEAR_STRAIN_LABEL), (a_t, TIME_LABEL)):
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlabel(xl)
        ax.set_ylabel(MU_LABEL)
        ax.grid(alpha=0.3)
    if remap.any():
        a_g.plot([], [], color="0.5", ls=":", lw=0.9, label="Lees-Edwards remap")
    a_g.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Stress ratio μ* = τ / σ_n of the shear (compression-positive stresses)  {title}".rstrip())
    return fig, panels


def plot_run(run: str | Path | RunFolder, out_dir: str | Path | None = None, strain: str = "auto") -> dict:
    """Write the run's PNG figures into ``out_dir`` (default RUN/plots); returns the plots.json content."""
    rf = run if isinstance(run, RunFolder) else RunFolder(run)
    log = rf.log()
    if len(log) == 0:
        raise ValueError(f"{rf.path / 'log.csv'} has no complete data row yet")
    out = Path(out_dir) if out_dir is not None else rf.path / "plots"
    out.mkdir(parents=True, exist_ok=True)
    dim = rf.dim
    x_strain, strain_label = strain_axis(log, strain, dim)
    x_time = np.asarray(log["time"], dtype=float)
    spans = log.stage_spans()
    max_iter = rf.case.get("solver", {}).get("max_iterations")
    manifest = {"run": str(rf.path), "rows": len(log), "skipped_rows": log.skipped,
                "strain_axis": strain_label, "stages": spans, "figures": {}, "files": []}
    plotted = {}
    manifest["dimension"] = dim
    quantities = [(n, TITLES_3D.get(n, t) if dim == 3 else t, y, s) for n, t, y, s in QUANTITIES]
    for name, title, ylabel, spec in quantities:
        cols = _columns(log, spec)
        if not cols:
            continue
        fig = _new_figure(11, 4)
        axs = fig.subplots(1, 2)
        panels = []
        for ax, x, xl in ((axs[0], x_strain, strain_label), (axs[1], x_time, TIME_LABEL)):
            panels.append({"x": xl, "y": ylabel, "lines": _draw(ax, x, log, cols, spans, xl, ylabel, max_iter)})
        fig.suptitle(f"{title}  ({rf.path.name})")
        path = out / f"{name}.png"
        fig.savefig(path)
        manifest["figures"][name] = {"file": path.name, "title": title, "panels": panels}
        manifest["files"].append(str(path))
        for c in cols:
            plotted[c] = log[c]
    # the stress ratio of the shear stages against their shear strain
    shears = shear_stages(log)
    made = stress_ratio_figure(log, f"({rf.path.name})", shears)
    if made is not None:
        fig, panels = made
        path = out / "mu_star.png"
        fig.savefig(path)
        manifest["figures"]["mu_star"] = {"file": path.name, "title": "Stress ratio mu* = tau / sigma_n",
                                          "panels": panels}
        manifest["files"].append(str(path))
        shear_gamma = np.full(len(log), np.nan)
        mu_star = np.full(len(log), np.nan)
        stage_index = np.asarray(log["stage_index"])
        for s in shears:   # the stage's own rows (not the start row borrowed from the previous stage)
            own = stage_index[s["rows"]] == s["index"]
            shear_gamma[s["rows"][own]] = s["gamma"][own]
            mu_star[s["rows"][own]] = s["mu"][own]
        plotted["shear_strain"] = shear_gamma
        plotted["mu_star"] = mu_star
    # overview: all quantities against strain
    present = [(n, t, y, _columns(log, s)) for n, t, y, s in quantities if _columns(log, s)]
    fig = _new_figure(12, 3.0 * math.ceil(len(present) / 2))
    axs = np.atleast_1d(fig.subplots(math.ceil(len(present) / 2), 2)).ravel()
    panels = []
    for ax, (_n, t, y, cols) in zip(axs, present, strict=False):
        panels.append({"x": strain_label, "y": y,
                       "lines": _draw(ax, x_strain, log, cols, spans, strain_label, y, max_iter)})
        ax.set_title(t, fontsize=9, pad=14)
    for ax in axs[len(present):]:
        ax.set_visible(False)
    fig.suptitle(f"{rf.path.name}: {len(log)} log rows, {len(spans)} stage(s)")
    path = out / "overview.png"
    fig.savefig(path)
    manifest["figures"]["overview"] = {"file": path.name, "panels": panels}
    manifest["files"].append(str(path))
    # the data as plotted
    path = out / "plot_data.csv"
    cols = {"step": log["step"], "time": x_time, "stage_index": log["stage_index"], "strain_axis": x_strain,
            **plotted}
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(list(cols))
        for r in range(len(log)):
            w.writerow([repr(float(v[r])) for v in cols.values()])
    manifest["files"].append(str(path))
    path = out / "plots.json"
    manifest["files"].append(str(path))
    path.write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return manifest


# ----------------------------------------------------------------------------- analysis figures
def analysis_figures(frame, res, c, coord, pdf, fitline, oh, model, prefix) -> list[Path]:
    """The PNGs of ``cdsim analyze``: force distribution, contact orientations, velocity map."""
    files = []
    tag = f"snapshot {res['snapshot']} (step {res['step']}, t = {res['time']:.4g} s, {res.get('stage', '')})"
    # forces
    fo = res["forces"]
    fig = _new_figure(10, 4)
    a1, a2 = fig.subplots(1, 2)
    w = np.diff(pdf["edges"])
    for ax in (a1, a2):
        ax.bar(pdf["center"], pdf["density"], width=w, color="C0", alpha=0.6, edgecolor="C0", label="P(f/<f>)")
        if np.isfinite(fitline).any():
            ax.plot(pdf["center"], fitline, "C3-", lw=1.5,
                    label=f"exp(beta(1 - x)), beta = {fo['beta']:.2f} +- {fo['beta_err']:.2f}")
        ax.axvline(1.0, color="0.4", ls=":", lw=0.8)
        ax.set_xlabel("f_n / ⟨f_n⟩ [–]")
        ax.set_ylabel("probability density of f_n / ⟨f_n⟩ [–]")
        ax.grid(alpha=0.3)
    if np.any(pdf["density"] > 0):   # (a frame without contacts has an empty histogram)
        a2.set_yscale("log")
    a1.legend(fontsize=8)
    fig.suptitle(f"Normal-force distribution, {res['n_contacts']} contacts; {tag}", fontsize=10)
    p = Path(f"{prefix}_forces.png")
    fig.savefig(p)
    files.append(p)
    if frame["dim"] == 3:
        p = Path(f"{prefix}_orientation.png")
        orientation_figure_3d(res, oh, p, tag)
        files.append(p)
        files.append(velocity_map_figure(frame, res, coord, Path(f"{prefix}_velocity_map.png"), tag))
        return files
    # orientations (polar)
    fig = _new_figure(10, 4.6)
    ax1 = fig.add_subplot(1, 2, 1, projection="polar")
    ax2 = fig.add_subplot(1, 2, 2, projection="polar")
    width = np.diff(oh["edges"])
    ax1.bar(oh["center"], oh["density"], width=width, color="C0", alpha=0.6, edgecolor="C0",
            label="P(θ) [1/rad]")
    th = np.append(oh["center"], oh["center"][0])
    ax1.plot(th, np.append(model, model[0]), "C3-", lw=1.5, label="(1 + a cos 2(θ − θ_a)) / 2π [1/rad]")
    fab = res["fabric"]
    ax1.set_title(f"contact orientations θ [°], radius: density P(θ) [1/rad]\n"
                  f"a = {fab['anisotropy']:.3f} [–], θ_a = {fab['direction_deg']:.1f}°", fontsize=9)
    ax1.legend(fontsize=7, loc="upper left", bbox_to_anchor=(-0.1, -0.06))
    mf = np.nan_to_num(oh["mean_force_ratio"])
    ax2.bar(oh["center"], mf, width=width, color="C2", alpha=0.6, edgecolor="C2")
    fw = res["force_weighted_fabric"]
    ax2.set_title(f"direction θ [°], radius: mean f_n by direction / ⟨f_n⟩ [–]\n"
                  f"a_cn = {fw['anisotropy']:.3f} [–]", fontsize=9)
    fig.suptitle(tag, fontsize=10)
    p = Path(f"{prefix}_orientation.png")
    fig.savefig(p)
    files.append(p)
    if frame["dim"] == 2:
        files.append(velocity_map_figure(frame, res, coord, Path(f"{prefix}_velocity_map.png"), tag))
    return files


def orientation_figure_3d(res, oh, path: Path, tag: str = "") -> Path:
    """3D contact orientations: density of |n . e| for e = x, y, z and the principal fabric direction, with the
    second-order fabric model, and the mean normal force by |n . e|."""
    fab = res["fabric"]
    fig = _new_figure(10, 4.2)
    a1, a2 = fig.subplots(1, 2)
    c = oh["center"]
    for k, (name, ax) in enumerate(oh["axes"].items()):
        col = f"C{k}"
        label = name if name != "principal" else "principal direction of F"
        a1.step(oh["edges"], np.append(ax["density"], ax["density"][-1]), where="post", color=col, lw=1.3,
                label=f"{label} (a_ee = {ax['a_ee']:.3f})")
        a1.plot(c, ax["model"], color=col, ls="--", lw=1.0)
        a2.plot(c, ax["mean_force_ratio"], "o-", color=col, ms=3, lw=1.0, label=label)
    a1.axhline(1.0, color="0.5", lw=0.8, ls=":")
    a1.set_xlabel("u = |n · e|, the cosine of the angle to the axis e [–]")
    a1.set_ylabel("density of u (1 = isotropic) [–]")
    a1.set_title(f"contact directions; dashed: 1 + a_ee (3u^2 - 1)/2; a = (5/2)(F1 - F3) = {fab['anisotropy']:.3f}",
                 fontsize=8)
    a1.legend(fontsize=7)
    a1.grid(alpha=0.3)
    a1.set_xlim(0, 1)
    a2.axhline(1.0, color="0.5", lw=0.8, ls=":")
    a2.set_xlabel("u = |n · e| [–]")
    a2.set_ylabel("mean f_n / ⟨f_n⟩ [–]")
    fw = res["force_weighted_fabric"]
    a2.set_title(f"mean normal force by direction (a_cn = {fw['anisotropy']:.3f})", fontsize=9)
    a2.grid(alpha=0.3)
    a2.set_xlim(0, 1)
    fig.suptitle(tag, fontsize=10)
    fig.savefig(path)
    return path


def velocity_map_figure(frame, res, coord, path: Path, tag: str = "") -> Path:
    """Fluctuating velocities as arrows in the cell and its 8 periodic images (seed Fig. 6). 3D: in the slice
    z = h_zz / 2 (parallel to xy): the spheres it cuts drawn at their cross-sections, the in-plane velocity
    (v_x, v_y), the cell's section (the parallelogram a_1, a_2 through a_3 / 2) and its 8 in-plane images."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, Polygon

    from cdsim.post.analyze import ids_to_index, velocity_map

    vm = velocity_map(frame)
    h = np.asarray(frame["h"], dtype=float)
    d = h.shape[0]
    a1, a2 = h[:2, 0], h[:2, 1]
    origin = 0.5 * h[:2, 2] if d == 3 else np.zeros(2)   # the slice cuts the cell through a_3 / 2
    fig = _new_figure(9, 9)
    ax = fig.subplots()
    if d == 2:
        rat = np.tile(coord["rattler_mask"], 9)
        drawn_radius = vm["radius"]
    else:
        rat = coord["rattler_mask"][ids_to_index(frame["id"], vm["id"])] if len(vm["id"]) else np.zeros(0, bool)
        drawn_radius = vm["section_radius"]
    circles = [Circle((x, y), r) for x, y, r in zip(vm["x"], vm["y"], drawn_radius, strict=True)]
    ax.add_collection(PatchCollection(circles, facecolor=np.where(rat, "#f7ebe3", "#e6e6e6"),
                                      edgecolor="none", zorder=1))
    for m in (-1, 0, 1):
        for k in (-1, 0, 1):
            o = origin + m * a1 + k * a2
            quad = np.array([o, o + a1, o + a1 + a2, o + a2])
            central = m == 0 and k == 0
            ax.add_patch(Polygon(quad, closed=True, fill=False, edgecolor="k" if central else "0.45",
                                 lw=1.6 if central else 0.8, ls="-" if central else "--", zorder=3))
    speed = vm["speed"]
    dmean = 2.0 * float(np.mean(frame["radius"]))
    vref = float(np.percentile(speed, 95)) if len(speed) and np.percentile(speed, 95) > 0 else 1.0
    # arrow of the 95th-percentile speed = 1.5 mean diameters long
    if len(speed):   # (a 3D slice may cut no grain)
        q = ax.quiver(vm["x"], vm["y"], vm["vx"], vm["vy"], speed, cmap="viridis", angles="xy", scale_units="xy",
                      scale=vref / (1.5 * dmean), width=0.0022, zorder=4)
        ax.quiverkey(q, 0.70, -0.075, vref, f"{vref:.3g} m/s (95th percentile speed)", labelpos="E",
                     coordinates="axes", fontproperties={"size": 8})
        cb = fig.colorbar(q, ax=ax, shrink=0.7, pad=0.01)
        cb.set_label("fluctuating speed |v − v_affine| [m/s]" if d == 2
                     else "fluctuating speed |v − v_affine| (all 3 components) [m/s]")
    corners = np.array([origin + m * a1 + k * a2 for m in (-1, 2) for k in (-1, 2)])
    pad = dmean
    ax.set_xlim(corners[:, 0].min() - pad, corners[:, 0].max() + pad)
    ax.set_ylim(corners[:, 1].min() - pad, corners[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if d == 2:
        ax.set_title(f"Fluctuating velocity in the cell (solid) and its 8 periodic images\n{tag}; "
                     "rattlers shaded", fontsize=9)
    else:
        ax.set_title(f"3D slice z = h_zz/2 = {0.5 * h[2, 2]:.4g} m (parallel to xy): spheres cut by it at their "
                     f"cross-sections, in-plane velocity (v_x, v_y),\ncell section (solid) and 8 in-plane images; "
                     f"{tag}; rattlers shaded", fontsize=9)
    fig.savefig(path, dpi=90)
    return path
