"""A two-level (coarse-space) correction on top of Gauss-Seidel, tried on captured contact problems (issue 13's
fourth family of methods): sweeps to a residual with and without a coarse correction every K sweeps.

    S=runs/genuine2d_f0/genuine_2d_N10000_mu0_s1.h5
    python scripts/coarse_correction.py --state $S --basis stress --nb 0 2 4 --cell-off
    python scripts/coarse_correction.py --state $S --basis network --nb 0 1 4
    python scripts/coarse_correction.py --state $S --basis network --nb 0 1 4 --cell-off
    python scripts/coarse_correction.py --state runs/genuine2d/genuine_2d_N1000_mu0.5_s1.h5 --basis network --cell-off
    python scripts/coarse_correction.py --state runs/genuine2d_f0/genuine_2d_N1000_mu0_s1.h5 --error-structure 100 400

The coarse space is nb^d patches of the periodic cell (bilinear / trilinear hat functions of the contact's
reduced position, that of its grain i) times a pattern per patch:
  stress   the impulse a uniform stress component puts on a contact, (frame_r . E_kl n) (r_i + r_j): what a
           smooth stress field is on the contact network (d(d+1)/2 patterns per patch);
  network  the current impulses themselves, P_c: the force network scaled by a smooth field lambda(x) (one
           pattern per patch; lambda > -1 keeps every impulse in its cone).
One correction: the columns' W p computed exactly by applying each as an impulse change to the bodies (the cell
body included, so W is the solve's own operator) and measuring the change of the contact velocities, the
Galerkin problem (P^T W P) c = -P^T u solved, the change projected on the cones (stress basis: contacts whose
impulse would leave the cone are removed from the columns and the problem solved again, up to 6 times) and
applied; frictionless, a change is kept only if it lowers the energy 1/2 r^T W r + q^T r (the problem is then
that quadratic program); --strict keeps it only if it lowers the residual too. Measures: Gauss-Seidel sweeps
(the corrections not counted) to the scaled natural-map residual --target (the log's residual). --cell-off
takes the stress-controlled cell component out of the solve (its rate frozen: a strain-controlled problem).
A study script, in Python: its times are not those of a kernel; what it measures is the sweep count. pn_growth
is the mean normal impulse at the end over the warm start's: the residual is relative to it, so a solve that
inflates the impulses lowers its residual without approaching a solution (what the network basis does on the
--cell-off problems: a jammed packing compressed at a frozen rate, docs/solver.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

TRUNCATIONS = 6


def residual(wk) -> float:
    from cdsim.core.contact import DIM, scaled_residual

    pb = wk.pb
    return scaled_residual(DIM[pb.dim], pb.n, wk.C, wk.mu, wk.v, wk.w, wk.cell.hdot)


def sweeps(wk, k: int) -> None:
    """Exactly k Gauss-Seidel sweeps (the rule switched off)."""
    from cdsim import phases
    from cdsim.core import sweep

    pb = wk.pb
    phases.solve(pb.n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, 0.0, k, k, sweep.RULE_QUAD, 1.0,
                 wk.mu != 0.0)


def hat_weights(pb, nb: int) -> np.ndarray:
    """(nc, nb^d) the periodic bilinear/trilinear hat functions of nb^d nodes at each contact (grain i's reduced
    position); the rows sum to 1."""
    C, nc, d = pb.C, pb.n, pb.dim
    x = np.mod(pb.s[C.i[:nc]], 1.0) * nb
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    wts = np.zeros((nc, nb ** d))
    for corner in range(2 ** d):
        wgt = np.ones(nc)
        node = np.zeros(nc, np.int64)
        for a in range(d):
            b = (corner >> a) & 1
            wgt *= f[:, a] if b else 1.0 - f[:, a]
            node = node * nb + np.mod(i0[:, a] + b, nb)
        np.add.at(wts, (np.arange(nc), node), wgt)
    return wts


def stress_patterns(pb) -> np.ndarray:
    """(nc, d, d(d+1)/2) the impulse of a unit uniform stress component kl on each contact, in its frame."""
    C, nc, d = pb.C, pb.n, pb.dim
    F = C.frame[:nc]
    n = F[:, 0, :]
    length = C.ri[:nc] + C.rj[:nc]
    comps = [(a, b) for a in range(d) for b in range(a, d)]
    pat = np.zeros((nc, d, len(comps)))
    for s, (a, b) in enumerate(comps):
        E = np.zeros((d, d))
        E[a, b] = E[b, a] = 1.0
        En = n @ E.T
        for r in range(d):
            pat[:, r, s] = np.einsum("ka,ka->k", F[:, r, :], En) * length
    return pat / length.mean()


def contact_u(wk) -> np.ndarray:
    from cdsim.export_fc import contact_velocities

    pb = wk.pb
    return contact_velocities(pb, wk.v, wk.w, wk.cell.hdot).reshape(pb.n, pb.dim)


def snapshot(wk):
    return wk.C.P.copy(), wk.v.copy(), wk.w.copy(), wk.cell.hdot.copy(), wk.cell.hdot_raw.copy()


def restore(wk, s) -> None:
    wk.C.P[:], wk.v[:], wk.w[:], wk.cell.hdot[:], wk.cell.hdot_raw[:] = s


def put(wk, R) -> None:
    """C.P <- R with the change applied to the grains and the cell (the solve's own operator)."""
    from cdsim.core.apgd import put_on_bodies
    from cdsim.core.contact import DIM

    pb = wk.pb
    put_on_bodies(DIM[pb.dim], pb.n, wk.C, R, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell)


def project(R, mu):
    """R (nc, d) projected on the Coulomb cones, radially (|R_t| scaled to mu R_n; mu = 0: R_t = 0); a copy."""
    R = R.copy()
    R[:, 0] = np.maximum(R[:, 0], 0.0)
    if mu == 0.0:
        R[:, 1:] = 0.0
    else:
        t = np.linalg.norm(R[:, 1:], axis=1)
        cap = mu * R[:, 0]
        R[:, 1:] *= np.where(t > cap, cap / np.maximum(t, 1e-300), 1.0)[:, None]
    return R


def coarse_correction(wk, columns, strict: bool, stats: dict) -> None:
    """One Galerkin correction in the span of columns (list of (nc, d) impulse patterns); mutates wk."""
    r = wk.C.P[:wk.pb.n].copy()
    u0 = contact_u(wk)
    s0 = snapshot(wk)
    keep = np.ones(r.shape)
    if wk.mu == 0.0:
        keep[:, 1:] = 0.0
    for _ in range(TRUNCATIONS):
        cols = [p * keep for p in columns]
        Wp = []
        for p in cols:   # W p, exactly: the change of the contact velocities when p is applied
            put(wk, r + p)
            Wp.append(contact_u(wk) - u0)
            restore(wk, s0)
        A = np.array([[np.sum(a * b) for b in Wp] for a in cols])
        g = np.array([np.sum(a * u0) for a in cols])
        c = -np.linalg.lstsq(A + 1e-14 * np.trace(A) * np.eye(len(cols)), g, rcond=None)[0]
        dr = sum(ci * p for ci, p in zip(c, cols, strict=True))
        R = r + dr
        out = np.any(np.abs(project(R, wk.mu) - R) > 1e-12 * np.abs(r).max(), axis=1)
        if not out.any():
            break
        stats["truncated"] += int(out.sum())
        keep[out] = 0.0
    R = project(R, wk.mu)
    stats["tried"] += 1
    res0 = residual(wk)
    put(wk, R)
    dP = (R - r).ravel()
    energy = float(u0.ravel() @ dP + 0.5 * dP @ (contact_u(wk) - u0).ravel())   # exact: the problem is quadratic
    if (wk.mu == 0.0 and energy >= 0.0) or (strict and residual(wk) >= res0):
        restore(wk, s0)
        return
    stats["taken"] += 1


def run(pb, basis: str, nb: int, k: int, target: float, max_sweeps: int, cell_off: bool, strict: bool):
    from cdsim import bench_speed as bs

    wk = bs.Work(pb, cell_off=cell_off)
    wts = hat_weights(pb, nb) if nb else None
    pats = stress_patterns(pb) if basis == "stress" else None
    stats = {"tried": 0, "taken": 0, "truncated": 0}
    total, t0, res = 0, time.perf_counter(), np.inf
    while total < max_sweeps:
        sweeps(wk, k)
        total += k
        res = residual(wk)
        if res < target or not nb:
            if res < target:
                break
            continue
        if basis == "stress":
            cols = [pats[:, :, s] * wts[:, a:a + 1] for a in range(wts.shape[1]) for s in range(pats.shape[2])]
        else:
            cols = [wk.C.P[:pb.n] * wts[:, a:a + 1] for a in range(wts.shape[1])]
        coarse_correction(wk, cols, strict, stats)
        res = residual(wk)
        if res < target:
            break
    stats["pn_growth"] = round(float(wk.C.P[:pb.n, 0].mean() / pb.C.P[:pb.n, 0].mean()), 3)
    return total, res, time.perf_counter() - t0, stats


def error_structure(pb, ks, ref_sweeps: int) -> None:
    """Where the error of Gauss-Seidel's iterate lives, against a reference solve of ref_sweeps sweeps: its share
    in the 1 / 10 / 30 % of contacts that carry most of it, the part of it that lambda(x) P* (the network basis
    at nb patches per axis) and the lowest spatial Fourier modes (|k| <= 3) of the normal component explain."""
    from cdsim import bench_speed as bs

    ref = bs.Work(pb)
    sweeps(ref, ref_sweeps)
    rs = ref.C.P[:pb.n].copy()
    print(f"  reference: {ref_sweeps} sweeps, residual {residual(ref):.1e}; stress-controlled cell rate "
          f"{ref.cell.hdot[tuple(pb.cell.comps[0])] if pb.cell.comps.shape[0] else 0.0:.3e}")
    s = np.mod(pb.s[pb.C.i[:pb.n]], 1.0)
    fourier = [np.ones(pb.n)]
    for kx in range(4):
        for ky in range(-3, 4):
            if kx > 0 or ky > 0:
                ph = 2 * np.pi * (kx * s[:, 0] + ky * s[:, 1])
                fourier += [np.cos(ph), np.sin(ph)]
    fourier = np.stack(fourier, 1)
    for k in ks:
        wk = bs.Work(pb)
        sweeps(wk, k)
        e = wk.C.P[:pb.n] - rs
        e2 = np.sort(np.sum(e ** 2, 1))[::-1]
        share = np.cumsum(e2) / e2.sum()
        cell = (f", cell rate error {(wk.cell.hdot - ref.cell.hdot)[tuple(pb.cell.comps[0])]:.3e}"
                if pb.cell.comps.shape[0] else "")
        print(f"  after {k} sweeps: residual {residual(wk):.2e}, |e|/|P*| {np.linalg.norm(e) / np.linalg.norm(rs):.3f}"
              f"{cell}; share of |e|^2 in the top 1/10/30 % of contacts "
              f"{', '.join(f'{share[int(f * len(share))]:.2f}' for f in (0.01, 0.1, 0.3))}")
        for nb in (1, 4, 16):
            wts = hat_weights(pb, nb)
            X = np.stack([(rs * wts[:, a:a + 1]).ravel() for a in range(wts.shape[1])], 1)
            fit = X @ np.linalg.lstsq(X, e.ravel(), rcond=None)[0]
            explained = 1 - np.sum((e.ravel() - fit) ** 2) / np.sum(e ** 2)
            print(f"    explained by lambda(x) P* on {nb}^d patches: {explained:.3f}")
        fit = fourier @ np.linalg.lstsq(fourier, e[:, 0], rcond=None)[0]
        print(f"    normal part explained by the Fourier modes |k| <= 3 of position (first two axes): "
              f"{1 - np.sum((e[:, 0] - fit) ** 2) / np.sum(e[:, 0] ** 2):.3f}", flush=True)


def main(argv=None) -> int:
    from stopping_study import genuine_problems

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="a packing of scripts/genuine_packing.py")
    ap.add_argument("--basis", choices=("stress", "network"), default="network")
    ap.add_argument("--nb", type=int, nargs="+", default=[0, 1, 2], help="patches per axis (0: plain Gauss-Seidel)")
    ap.add_argument("--k", type=int, default=10, help="sweeps between corrections")
    ap.add_argument("--target", type=float, default=1e-4, help="scaled natural-map residual to reach")
    ap.add_argument("--max-sweeps", type=int, default=30000)
    ap.add_argument("--problems", type=int, default=1)
    ap.add_argument("--cell-off", action="store_true", help="the stress-controlled component out of the solve")
    ap.add_argument("--strict", action="store_true", help="keep a correction only if it lowers the residual")
    ap.add_argument("--error-structure", type=int, nargs="*", default=None, metavar="K",
                    help="instead: where the error of the iterate after K sweeps lives (against --ref-sweeps)")
    ap.add_argument("--ref-sweeps", type=int, default=60000)
    a = ap.parse_args(argv)
    dim, n, mu, pbs, _ = genuine_problems(a.state, a.problems)
    if a.error_structure is not None:
        for pb in pbs:
            error_structure(pb, a.error_structure or [100, 400], a.ref_sweeps)
        return 0
    for q, pb in enumerate(pbs):
        cell = "off" if a.cell_off else "in the solve"
        print(f"{a.state.name} problem {q}: {pb.n} contacts, mu {mu:g}, cell {cell}, basis {a.basis}, "
              f"a correction every {a.k} sweeps, to residual {a.target:g}", flush=True)
        for nb in a.nb:
            total, res, t, st = run(pb, a.basis, nb, a.k, a.target, a.max_sweeps, a.cell_off, a.strict)
            what = "plain Gauss-Seidel" if nb == 0 else f"nb {nb} ({nb ** dim} patches)"
            print(f"  {what}: {total} sweeps (residual {res:.2e}), {t:.2f} s; corrections {st}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
