"""Micromechanical analysis of one snapshot: fabric, rattlers and coordination, force distribution,
contact orientations, contact stress, and the fluctuating-velocity map over the cell and its images.

Definitions (also in docs/postprocessing.md):

- Contacts: the snapshot's contact list restricted to force-bearing ones, ``normal_force > 0`` and
  ``particle_i >= 0`` (the writer stores only contacts with a positive normal impulse; ids < 0 mark the
  placeholder line of a frame without contacts in the .xdmf and never occur in HDF5, but are dropped
  anyway). The unit normal ``n`` is the branch vector ``l = contact_b - contact_a`` (centre of i to the
  centre of j's periodic image) over its length; for disks it is the contact normal.
- Fabric tensor ``F = (1/Nc) sum_c n (x) n`` (trace 1). 2D: eigenvalues l1 >= l2, anisotropy
  ``a = 2 (l1 - l2) / (l1 + l2)``, principal direction = angle of l1's eigenvector in [0, 180) degrees
  from x; then ``P(theta) = (1 + a cos 2(theta - theta_a)) / (2 pi)`` is the contact-orientation density
  to second order. The force-weighted tensor ``sum f_n n (x) n / sum f_n`` gives ``a_cn`` the same way
  (to first order the sum a + a_n of the fabric and normal-force anisotropies).
  3D: eigenvalues F1 >= F2 >= F3, anisotropy ``a = (5/2) (F1 - F3)`` (over tr F = 1), principal direction
  = F1's unit eigenvector. This is the second-order expansion of the orientation density on the unit
  sphere, ``P(n) = (1 + a_ij n_i n_j) / (4 pi)`` with the deviatoric fabric ``a_ij = (15/2) (F_ij -
  delta_ij / 3)`` (``deviator`` in the results); for an axisymmetric fabric about the axis e,
  ``P(n) = (1 + a (3 (n.e)^2 - 1)) / (4 pi)`` with ``a = (5/2)(F1 - F3)``: 0 when isotropic, 5/2 for
  contacts all along one axis. Sources: Ouadfel & Rothenburg, Mech. Mater. 33 (2001) 201;
  Azema, Radjai & Dubois, Phys. Rev. E 87 (2013) 062203 (eq. 7); Radjai et al., Granular Matter 14
  (2012) 259. The force-weighted a_cn uses the same formula.
- Rattlers (rule): a grain is a rattler when it has fewer than ``min_contacts`` force-bearing contacts
  with non-rattler grains; rattlers are removed iteratively (a grain that loses its support when its
  neighbour is removed becomes a rattler too) until nothing changes. ``min_contacts`` defaults to
  :func:`default_min_contacts`: d + 1 (3 in 2D, 4 in 3D) when the case is frictionless (contact.friction
  = 0), as a frictionless grain needs d + 1 contacts to be held (the rule of frictionless jamming, e.g.
  O'Hern et al., Phys. Rev. E 68 (2003) 011306); 2 otherwise (a frictional grain can be held by 2
  opposite contacts; with 1 it carries no force), and 2 when the friction is unknown. The d + 1 rule
  is not used on frictional packings because it is degenerate there: removed iteratively, it strips a
  frictional 3D packing at z ~ 4 of every grain (300-sphere triaxial run, mu = 0.5, z = 4.1: 100 %
  rattlers with < 4, 10 % and z_nr = 4.55 with < 2). ``cdsim analyze --min-contacts`` chooses another.
  A contact of a grain with its own periodic image counts for that grain twice. ``z = 2 Nc / N`` (all
  grains, all contacts, as in log.csv); ``z_nr = 2 Nc' / (N - N_r)`` with Nc' the contacts between
  non-rattlers.
- Forces: ``x = f_n / <f_n>`` over the force-bearing contacts. Tail above the mean:
  ``P(x) = A exp(beta (1 - x))`` for x > 1, fitted by maximum likelihood: ``x - 1`` of the n_tail
  contacts with x > 1 is exponential with rate beta, so ``beta = 1 / mean(x - 1)``, standard error
  ``beta / sqrt(n_tail)`` (Fisher information; the estimator's bias ``beta / n_tail`` is removed:
  ``beta = (n_tail - 1) / sum(x - 1)``), ``A = beta n_tail / Nc`` so that A exp(beta(1 - x)) overlays the
  density histogram of all contacts. A least-squares fit of ln P over the histogram bins above the mean
  is reported too (``beta_lsq``), for comparison with papers that fit that way.
- Contact stress ``sigma_c = (1/V) sum_c f (x) l`` with ``f = f_n n + f_t t``, ``t = (-n_y, n_x)`` (the
  solver's tangent; f is the force of i on j) in 2D and ``f = f_n n + f_t`` (f_t the tangential force
  vector of the snapshot, world frame) in 3D, compression positive; plus the kinetic part
  ``(1/V) sum m v (x) v`` with m from particles.density (2D: disks of unit thickness, rho pi r^2; 3D:
  spheres, rho 4/3 pi r^3). ``p = tr sigma / d``; 2D: ``q = (sigma_1 - sigma_2) / 2``; 3D: ``q = sqrt(3 J2)
  = sqrt(3/2 s:s)``, s = sigma - p I (the von Mises / triaxial deviator: sigma_1 - sigma_3 under axisymmetric
  stress). Packing fraction: sum pi r^2 / V in 2D, sum 4/3 pi r^3 / V in 3D.
- Contact orientations, 3D: the density of u = |n . e| on [0, 1] for e = x, y, z and the principal fabric
  direction; the second-order model for it is ``1 + a_ee (3 u^2 - 1) / 2`` with ``a_ee = (15/2)(e.F.e -
  1/3)`` (the azimuthal average of P(n) above), so an isotropic fabric gives a flat density 1.
- Velocity map (2D): every grain's fluctuating velocity ``v`` (stored in the snapshot; it is periodic) at
  its centre wrapped into the cell, ``r = h s`` with s in [0, 1)^2, and at the 8 periodic images
  ``r + m a_1 + n a_2`` (m, n in {-1, 0, 1}; a_1, a_2 the COLUMNS of h), with the same velocity.
  3D: a SLICE, the mid-plane of the cell z = h_zz / 2 (s_3 = 1/2, parallel to the xy plane: a_1 and a_2
  of the upper-triangular h lie in it), with the grains that it cuts (|z - h_zz/2| < r after wrapping)
  at their cross-section radius sqrt(r^2 - (z - h_zz/2)^2) and their in-plane velocity (v_x, v_y), in
  the cell's section and its 8 in-plane images ``r + m a_1 + n a_2``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from cdsim.post.runfolder import RunFolder, json_clean

__all__ = ["fabric_tensor", "find_rattlers", "coordination", "force_tail_fit", "force_pdf",
           "orientation_histogram", "velocity_map", "contact_stress", "analyze_frame", "analyze_run",
           "orientation_histogram_3d", "RATTLER_RULE", "RATTLER_MIN_CONTACTS", "Q_DEFINITION"]

RATTLER_RULE = ("rattler: fewer than {m} force-bearing contacts (f_n > 0) with non-rattler grains, "
                "removed iteratively until no grain changes")
# default rattler thresholds (module docstring): frictional (or unknown friction), frictionless = d + 1
RATTLER_MIN_CONTACTS = {"frictional": 2, "frictionless": {2: 3, 3: 4}}
Q_DEFINITION = {2: "q = (sigma_1 - sigma_2) / 2", 3: "q = sqrt(3 J2) = sqrt(3/2 s:s), s = sigma - p I"}
FABRIC_ANISOTROPY_DEFINITION = {
    2: "a = 2 (l1 - l2) / (l1 + l2), l1 >= l2 the eigenvalues of F = <n (x) n>",
    3: "a = (5/2) (F1 - F3) / tr F, F1 >= F2 >= F3 the eigenvalues of F = <n (x) n>; "
       "P(n) = (1 + a_ij n_i n_j) / (4 pi), a_ij = (15/2)(F_ij - delta_ij/3) (Azema, Radjai & Dubois 2013)",
}


# ----------------------------------------------------------------------------- contacts of a frame
def ids_to_index(ids: np.ndarray, pid: np.ndarray) -> np.ndarray:
    """Row indices of the particles whose ids are ``pid`` (raises KeyError for an unknown id)."""
    ids = np.asarray(ids)
    pid = np.asarray(pid)
    order = np.argsort(ids, kind="stable")
    pos = np.searchsorted(ids[order], pid)
    pos = np.clip(pos, 0, len(ids) - 1)
    idx = order[pos]
    if pid.size and not np.array_equal(ids[idx], pid):
        bad = pid[ids[idx] != pid][:5]
        raise KeyError(f"contact ids not among the particle ids: {bad.tolist()}")
    return idx


def frame_contacts(frame: dict) -> dict:
    """Force-bearing contacts of a frame: indices i, j, branch l, normal n, f_n, f_t (nc,...)."""
    fn = np.asarray(frame["normal_force"], dtype=float)
    pi = np.asarray(frame["particle_i"])
    # (runs with walls: a contact with a flat wall has particle_j -1 or -2; it is no grain-grain contact and is
    # left out here: fabric, coordination and rattlers are those of the grains; contact_stress adds the walls')
    keep = (fn > 0) & (pi >= 0) & (np.asarray(frame["particle_j"]) >= 0)
    ca = np.asarray(frame["contact_a"], dtype=float)[keep]
    cb = np.asarray(frame["contact_b"], dtype=float)[keep]
    ft = np.asarray(frame["tangential_force"], dtype=float)[keep]
    l = cb - ca
    ln = np.linalg.norm(l, axis=1)
    n = l / np.where(ln > 0, ln, 1.0)[:, None]
    i = ids_to_index(frame["id"], pi[keep])
    j = ids_to_index(frame["id"], np.asarray(frame["particle_j"])[keep])
    return {"i": i, "j": j, "branch": l, "length": ln, "normal": n, "fn": fn[keep], "ft": ft}


# ----------------------------------------------------------------------------- fabric
def fabric_tensor(normals: np.ndarray, weights: np.ndarray | None = None) -> dict:
    """``F = sum w n (x) n / sum w`` (w = 1: the fabric tensor), its eigenvalues (descending) and anisotropy:
    2D ``a = 2 (l1 - l2) / (l1 + l2)`` with ``direction_deg``; 3D ``a = (5/2)(F1 - F3)`` with ``direction``
    (F1's unit eigenvector) and ``deviator`` ``(15/2)(F - I/3)`` (definitions and sources: module docstring)."""
    n = np.asarray(normals, dtype=float)
    d = n.shape[1] if n.ndim == 2 else 2
    if n.shape[0] == 0:
        nan = float("nan")
        out = {"tensor": np.full((d, d), nan).tolist(), "eigenvalues": [nan] * d, "anisotropy": nan,
               "direction_deg": nan, "n": 0}
        if d == 3:
            out.update(deviator=np.full((d, d), nan).tolist(), direction=[nan] * d,
                       definition=FABRIC_ANISOTROPY_DEFINITION[3])
        return out
    w = np.ones(len(n)) if weights is None else np.asarray(weights, dtype=float)
    F = np.einsum("c,ci,cj->ij", w, n, n) / w.sum()
    vals, vecs = np.linalg.eigh(F)
    order = np.argsort(vals)[::-1]
    vals, vecs = vals[order], vecs[:, order]
    out = {"tensor": F.tolist(), "eigenvalues": vals.tolist(), "n": int(len(n))}
    if d == 2:
        out["anisotropy"] = float(2.0 * (vals[0] - vals[1]) / (vals[0] + vals[1]))
        out["direction_deg"] = float(np.degrees(np.arctan2(vecs[1, 0], vecs[0, 0])) % 180.0)
    else:
        # (5/2)(F1 - F3): the amplitude a of P(n) = (1 + a (3 (n.e)^2 - 1)) / (4 pi) (module docstring)
        tr = float(np.trace(F))
        out["anisotropy"] = float(2.5 * (vals[0] - vals[-1]) / tr)
        out["deviator"] = (7.5 * (F / tr - np.eye(d) / d)).tolist()
        v = vecs[:, 0]
        v = v if v[np.argmax(np.abs(v))] > 0 else -v      # a direction, not an orientation: fix the sign
        out["direction"] = v.tolist()
        out["direction_deg"] = float("nan")                # 2D only (an angle in the plane)
        out["definition"] = FABRIC_ANISOTROPY_DEFINITION[3]
    return out


# ----------------------------------------------------------------------------- rattlers, coordination
def find_rattlers(n_particles: int, i: np.ndarray, j: np.ndarray, min_contacts: int = 2) -> np.ndarray:
    """Boolean mask of rattlers (rule in the module docstring): iterative removal of grains with fewer
    than ``min_contacts`` contacts among the remaining grains. ``i``, ``j``: particle rows of each contact."""
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    rattler = np.zeros(n_particles, dtype=bool)
    while True:
        alive = ~rattler[i] & ~rattler[j]
        z = np.bincount(i[alive], minlength=n_particles) + np.bincount(j[alive], minlength=n_particles)
        new = (~rattler) & (z < min_contacts)
        if not new.any():
            return rattler
        rattler |= new


def coordination(n_particles: int, i: np.ndarray, j: np.ndarray, min_contacts: int = 2) -> dict:
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    r = find_rattlers(n_particles, i, j, min_contacts)
    nr = int(r.sum())
    nc = len(i)
    nc_nr = int(np.count_nonzero(~r[i] & ~r[j]))
    per = np.bincount(i, minlength=n_particles) + np.bincount(j, minlength=n_particles)
    return {
        "n_particles": int(n_particles), "n_contacts": int(nc),
        "z": 2.0 * nc / n_particles if n_particles else math.nan,
        "n_rattlers": nr, "rattler_fraction": nr / n_particles if n_particles else math.nan,
        "n_contacts_no_rattlers": nc_nr,
        "z_no_rattlers": 2.0 * nc_nr / (n_particles - nr) if n_particles > nr else math.nan,
        "rattler_rule": RATTLER_RULE.format(m=min_contacts), "min_contacts": int(min_contacts),
        "rattler_mask": r, "contacts_per_particle": per,
    }


# ----------------------------------------------------------------------------- forces
def force_tail_fit(fn: np.ndarray, nbins: int | None = None) -> dict:
    """Exponential tail above the mean, ``P(x) = A exp(beta (1 - x))`` for x = f/<f> > 1 (MLE + LSQ)."""
    f = np.asarray(fn, dtype=float)
    f = f[f > 0]
    out = {"n": int(len(f)), "mean_force": float(f.mean()) if len(f) else math.nan,
           "beta": math.nan, "beta_err": math.nan, "amplitude": math.nan, "n_tail": 0,
           "beta_lsq": math.nan, "beta_lsq_err": math.nan, "method": "maximum likelihood on x - 1 for x > 1"}
    if len(f) == 0:
        return out
    x = f / f.mean()
    tail = x[x > 1.0] - 1.0
    nt = len(tail)
    out["n_tail"] = int(nt)
    out["max_x"] = float(x.max())
    if nt >= 3 and tail.sum() > 0:
        beta = (nt - 1) / tail.sum()          # unbiased for an exponential sample
        out["beta"] = float(beta)
        out["beta_err"] = float(beta / math.sqrt(nt))
        out["amplitude"] = float(beta * nt / len(x))
    # least squares on ln(density) of the histogram bins above the mean (comparison only)
    pdf = force_pdf(f, nbins)
    c, dens, cnt = pdf["center"], pdf["density"], pdf["count"]
    sel = (c > 1.0) & (cnt > 0)
    if sel.sum() >= 3:
        X = 1.0 - c[sel]
        Y = np.log(dens[sel])
        wts = np.sqrt(cnt[sel])               # Poisson: sigma(ln P) ~ 1/sqrt(count)
        A = np.vstack([X, np.ones_like(X)]).T * wts[:, None]
        coef, res, *_ = np.linalg.lstsq(A, Y * wts, rcond=None)
        dof = max(int(sel.sum()) - 2, 1)
        s2 = float(res[0]) / dof if len(res) else 0.0
        cov = np.linalg.pinv(A.T @ A) * max(s2, 1e-300)
        out["beta_lsq"] = float(coef[0])
        out["beta_lsq_err"] = float(math.sqrt(cov[0, 0]))
    return out


def force_pdf(fn: np.ndarray, nbins: int | None = None) -> dict:
    """Density histogram of x = f/<f> on [0, max x] (nbins default: sqrt(n), within 8..60)."""
    f = np.asarray(fn, dtype=float)
    f = f[f > 0]
    if len(f) == 0:
        e = np.linspace(0, 1, 2)
        return {"edges": e, "center": 0.5 * (e[1:] + e[:-1]), "count": np.zeros(1), "density": np.zeros(1)}
    x = f / f.mean()
    nb = nbins or int(np.clip(round(math.sqrt(len(x))), 8, 60))
    edges = np.linspace(0.0, x.max() * (1 + 1e-12), nb + 1)
    cnt, _ = np.histogram(x, edges)
    dens = cnt / (len(x) * np.diff(edges))
    return {"edges": edges, "center": 0.5 * (edges[1:] + edges[:-1]), "count": cnt.astype(float), "density": dens}


# ----------------------------------------------------------------------------- orientations
def orientation_histogram(normals: np.ndarray, fn: np.ndarray | None = None, nbins: int = 36) -> dict:
    """Density P(theta) on [0, 2 pi) of the contact directions, each contact counted as n and -n
    (so P is pi-periodic and integrates to 1), and the mean normal force per bin over <f_n>."""
    n = np.asarray(normals, dtype=float)
    th = np.arctan2(n[:, 1], n[:, 0]) % (2 * np.pi) if len(n) else np.zeros(0)
    th2 = np.concatenate([th, (th + np.pi) % (2 * np.pi)])
    edges = np.linspace(0.0, 2 * np.pi, nbins + 1)
    cnt, _ = np.histogram(th2, edges)
    dens = cnt / max(len(th2), 1) / np.diff(edges)
    mean_f = np.full(nbins, np.nan)
    if fn is not None and len(th):
        f2 = np.concatenate([fn, fn]) / np.mean(fn)
        s, _ = np.histogram(th2, edges, weights=f2)
        mean_f = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
    return {"edges": edges, "center": 0.5 * (edges[1:] + edges[:-1]), "count": cnt, "density": dens,
            "mean_force_ratio": mean_f}


def orientation_histogram_3d(normals: np.ndarray, fn: np.ndarray | None = None, nbins: int = 20,
                             fabric: dict | None = None) -> dict:
    """3D contact directions: for each axis e among x, y, z and the principal fabric direction, the
    density of u = |n . e| on [0, 1] (integrates to 1; flat = 1 when isotropic), the second-order fabric
    model ``1 + a_ee (3 u^2 - 1) / 2`` (a_ee = (15/2)(e.F.e - 1/3)) and the mean normal force per bin over
    <f_n>. Returns ``edges``, ``center`` and per axis name ``{"axis", "count", "density", "model",
    "mean_force_ratio"}`` under ``axes``."""
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    fab = fabric if fabric is not None else fabric_tensor(n)
    F = np.asarray(fab["tensor"], dtype=float)
    principal = np.asarray(fab.get("direction", [np.nan] * 3), dtype=float)
    edges = np.linspace(0.0, 1.0, nbins + 1)
    center = 0.5 * (edges[1:] + edges[:-1])
    axes = {}
    for name, e in (("x", np.eye(3)[0]), ("y", np.eye(3)[1]), ("z", np.eye(3)[2]), ("principal", principal)):
        u = np.abs(n @ e) if len(n) and np.all(np.isfinite(e)) else np.zeros(0)
        cnt, _ = np.histogram(np.minimum(u, 1.0), edges)
        dens = cnt / max(len(u), 1) / np.diff(edges)
        a_ee = 7.5 * (float(e @ F @ e) - 1.0 / 3.0) if np.all(np.isfinite(e)) and np.all(np.isfinite(F)) else np.nan
        mean_f = np.full(nbins, np.nan)
        if fn is not None and len(u):
            s, _ = np.histogram(np.minimum(u, 1.0), edges, weights=np.asarray(fn, float) / np.mean(fn))
            mean_f = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
        axes[name] = {"axis": e.tolist(), "count": cnt, "density": dens,
                      "model": 1.0 + a_ee * (3.0 * center**2 - 1.0) / 2.0, "a_ee": a_ee, "mean_force_ratio": mean_f}
    return {"edges": edges, "center": center, "axes": axes}


# ----------------------------------------------------------------------------- velocity map
def wrap_positions(positions: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Centres mapped into the cell: r = h s with s in [0, 1)^d."""
    s = np.linalg.solve(h, np.asarray(positions, dtype=float).T).T
    s -= np.floor(s)
    return s @ h.T


def velocity_map(frame: dict) -> dict:
    """Centres and fluctuating velocities in the cell and its 8 neighbouring images (2D); in 3D those of
    the grains cut by the mid-plane z = h_zz / 2, in its section of the cell and 8 in-plane images
    (:func:`velocity_slice_3d`)."""
    h = np.asarray(frame["h"], dtype=float)
    if h.shape == (3, 3):
        return velocity_slice_3d(frame)
    if h.shape != (2, 2):
        raise ValueError("the velocity map needs a 2D or 3D cell")
    r0 = wrap_positions(frame["position"], h)
    v = np.asarray(frame["velocity"], dtype=float)
    n = len(r0)
    rows = {k: [] for k in ("image_1", "image_2", "id", "x", "y", "vx", "vy", "speed", "radius")}
    for m in (-1, 0, 1):
        for k in (-1, 0, 1):
            r = r0 + m * h[:, 0] + k * h[:, 1]          # shift by the cell's COLUMN vectors
            rows["image_1"].append(np.full(n, m))
            rows["image_2"].append(np.full(n, k))
            rows["id"].append(np.asarray(frame["id"]))
            rows["x"].append(r[:, 0])
            rows["y"].append(r[:, 1])
            rows["vx"].append(v[:, 0])
            rows["vy"].append(v[:, 1])
            rows["speed"].append(np.linalg.norm(v, axis=1))
            rows["radius"].append(np.asarray(frame["radius"], dtype=float))
    return {key: np.concatenate(val) for key, val in rows.items()}


def velocity_slice_3d(frame: dict) -> dict:
    """3D: the grains cut by the cell's mid-plane z = z0 = h_zz / 2 (a slice parallel to xy), wrapped
    into the cell and repeated over the 8 in-plane images ``r + m a_1 + n a_2``. Columns: image_1,
    image_2, id, x, y, z, vx, vy, vz, speed (|v|, 3 components), radius, section_radius
    (sqrt(r^2 - (z - z0)^2), the circle the plane cuts). Needs the upper-triangular h of cdsim (a_1, a_2
    in the xy plane)."""
    h = np.asarray(frame["h"], dtype=float)
    if h.shape != (3, 3) or h[2, 0] != 0.0 or h[2, 1] != 0.0 or h[1, 0] != 0.0:
        raise ValueError("the 3D velocity slice needs an upper-triangular 3x3 cell matrix")
    z0 = 0.5 * h[2, 2]
    r0 = wrap_positions(frame["position"], h)
    rad = np.asarray(frame["radius"], dtype=float)
    dz = r0[:, 2] - z0
    cut = np.abs(dz) < rad
    r0, rad, dz = r0[cut], rad[cut], dz[cut]
    v = np.asarray(frame["velocity"], dtype=float)[cut]
    ids = np.asarray(frame["id"])[cut]
    n = len(r0)
    keys = ("image_1", "image_2", "id", "x", "y", "z", "vx", "vy", "vz", "speed", "radius", "section_radius")
    rows = {k: [] for k in keys}
    for m in (-1, 0, 1):
        for k in (-1, 0, 1):
            r = r0 + m * h[:, 0] + k * h[:, 1]
            rows["image_1"].append(np.full(n, m))
            rows["image_2"].append(np.full(n, k))
            rows["id"].append(ids)
            for c, name in enumerate("xyz"):
                rows[name].append(r[:, c])
                rows["v" + name].append(v[:, c])
            rows["speed"].append(np.linalg.norm(v, axis=1))
            rows["radius"].append(rad)
            rows["section_radius"].append(np.sqrt(np.maximum(rad**2 - dz**2, 0.0)))
    out = {key: np.concatenate(val) if n else np.zeros(0) for key, val in rows.items()}
    for key in ("image_1", "image_2", "id"):
        out[key] = out[key].astype(np.int64)
    return out


# ----------------------------------------------------------------------------- stress
def contact_stress(frame: dict, contacts: dict, density: float | None = None) -> dict:
    """Contact (and kinetic, when ``density`` is given) stress of the snapshot, compression positive:
    ``contact``, ``kinetic``, ``total`` (symmetrised) tensors, its ``principal`` values (descending),
    ``p = tr / d`` and ``q`` (2D (s1 - s2)/2, 3D sqrt(3 J2); ``q_definition``), ``packing_fraction``
    (with ``density``) and ``asymmetry`` max |sigma_ij - sigma_ji| / p."""
    h = np.asarray(frame["h"], dtype=float)
    d = h.shape[0]
    V = abs(float(np.linalg.det(h)))
    n = contacts["normal"]
    if d == 2:
        t = np.stack([-n[:, 1], n[:, 0]], axis=1)
        f = contacts["fn"][:, None] * n + contacts["ft"][:, None] * t
    else:
        f = contacts["fn"][:, None] * n + np.asarray(contacts["ft"]).reshape(len(n), d)
    moment = np.einsum("ci,cj->ij", f, contacts["branch"])
    if "wall_position" in frame:
        # a run with walls: the layer between the planes is the volume, and the flat-wall contacts (lines from
        # the grain centre to the plane, particle_j < 0) add their moment, as the run's own stress does
        # (docs/walls.md); a rough wall's glue term is not in the snapshot: its contacts count as they are
        pos = np.asarray(frame["wall_position"], dtype=float)
        V = float(abs(np.prod(np.diag(h)[: d - 1]))) * float(pos[1] - pos[0])
        wsel = (np.asarray(frame["normal_force"]) > 0) & (np.asarray(frame["particle_j"]) < 0)
        if np.any(wsel):
            wl = (np.asarray(frame["contact_b"], dtype=float) - np.asarray(frame["contact_a"], dtype=float))[wsel]
            wn = wl / np.linalg.norm(wl, axis=1)[:, None]
            ft = np.asarray(frame["tangential_force"], dtype=float)[wsel]
            if d == 2:
                wf = frame["normal_force"][wsel][:, None] * wn + ft[:, None] * np.stack([-wn[:, 1], wn[:, 0]], 1)
            else:
                wf = frame["normal_force"][wsel][:, None] * wn + ft.reshape(len(wn), d)
            moment = moment + np.einsum("ci,cj->ij", wf, wl)
    sig_c = moment / V
    out = {"volume": V, "contact": sig_c.tolist()}
    sig = sig_c.copy()
    if density is not None:
        r = np.asarray(frame["radius"], dtype=float)
        m = density * (np.pi * r**2 if d == 2 else 4.0 / 3.0 * np.pi * r**3)
        v = np.asarray(frame["velocity"], dtype=float)
        sig_k = np.einsum("p,pi,pj->ij", m, v, v) / V
        out["kinetic"] = sig_k.tolist()
        sig = sig + sig_k
        out["packing_fraction"] = float((np.pi * r**2).sum() / V) if d == 2 else float(
            (4.0 / 3.0 * np.pi * r**3).sum() / V)
    sym = 0.5 * (sig + sig.T)
    ev = np.linalg.eigvalsh(sym)[::-1]
    p = float(np.trace(sym) / d)
    if d == 2:
        q = float((ev[0] - ev[-1]) / 2.0)
    else:
        dev = sym - p * np.eye(d)
        q = float(math.sqrt(1.5 * float(np.sum(dev * dev))))   # sqrt(3 J2)
    out.update(total=sym.tolist(), principal=ev.tolist(), p=p, q=q, q_over_p=q / p if p else math.nan,
               q_definition=Q_DEFINITION[d],
               asymmetry=float(np.max(np.abs(sig - sig.T)) / max(abs(p), 1e-300)))
    return out


# ----------------------------------------------------------------------------- one frame, one run
def default_min_contacts(dim: int, friction: float | None = None) -> int:
    """The rattler threshold of the module docstring: d + 1 for a frictionless case (``friction`` == 0),
    else 2 (also when ``friction`` is None, unknown)."""
    if friction is not None and float(friction) == 0.0:
        return RATTLER_MIN_CONTACTS["frictionless"][int(dim)]
    return RATTLER_MIN_CONTACTS["frictional"]


def analyze_frame(frame: dict, density: float | None = None, min_contacts: int | None = None,
                  friction: float | None = None) -> dict:
    """Every scalar result for one snapshot (JSON-ready) plus the arrays behind the tables ("_arrays").
    ``min_contacts`` None: :func:`default_min_contacts` of the frame's dimension and ``friction``."""
    c = frame_contacts(frame)
    N = len(frame["radius"])
    d = np.asarray(frame["h"]).shape[0]
    if min_contacts is None:
        min_contacts = default_min_contacts(d, friction)
    coord = coordination(N, c["i"], c["j"], min_contacts)
    nr_mask = ~coord["rattler_mask"][c["i"]] & ~coord["rattler_mask"][c["j"]]
    res = {
        "snapshot": frame.get("index"), "step": frame["step"], "time": frame["time"], "stage_index": frame["stage"],
        "dimension": int(d), "n_particles": N, "n_contacts": int(len(c["fn"])),
        "fabric": fabric_tensor(c["normal"]),
        "fabric_no_rattlers": fabric_tensor(c["normal"][nr_mask]),
        "force_weighted_fabric": fabric_tensor(c["normal"], c["fn"]) if len(c["fn"]) else fabric_tensor(c["normal"]),
        "coordination": {k: v for k, v in coord.items() if k not in ("rattler_mask", "contacts_per_particle")},
        "forces": force_tail_fit(c["fn"]),
        "stress": contact_stress(frame, c, density),
        "h": np.asarray(frame["h"]).tolist(),
    }
    ft = np.abs(c["ft"]) if c["ft"].ndim == 1 else np.linalg.norm(c["ft"], axis=1)   # 3D: |f_t| of the vector
    res["forces"]["tangential_over_normal_max"] = float(np.max(ft / c["fn"])) if len(c["fn"]) else math.nan
    res["_arrays"] = {"contacts": c, "coord": coord}
    return res


def _write_csv(path: Path, columns: dict, header_note: str = "") -> None:
    keys = list(columns)
    n = len(columns[keys[0]]) if keys else 0
    with open(path, "w", newline="", encoding="utf-8") as f:
        if header_note:
            for line in header_note.splitlines():
                f.write(f"# {line}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(keys)
        for r in range(n):
            w.writerow([_fmt(columns[k][r]) for k in keys])


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def analyze_run(run: str | Path | RunFolder, snapshot: int = -1, out_dir: str | Path | None = None,
                min_contacts: int | None = None, figures: bool = True) -> dict:
    """Analyse snapshot ``snapshot`` of a run folder; write CSV, JSON and (``figures``) PNG files into
    ``out_dir`` (default RUN/analysis) named ``snapshot_<k:06d>_<what>``. Returns the results with a
    ``files`` list. ``min_contacts`` (rattler rule) None: d + 1 when the case is frictionless, else 2."""
    rf = run if isinstance(run, RunFolder) else RunFolder(run)
    frame = rf.frame(snapshot)
    k = frame["index"]
    out = Path(out_dir) if out_dir is not None else rf.path / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    case = rf.case
    density = case.get("particles", {}).get("density")
    friction = case.get("contact", {}).get("friction")
    res = analyze_frame(frame, density=float(density) if density else None, min_contacts=min_contacts,
                        friction=friction)
    arr = res.pop("_arrays")
    c, coord = arr["contacts"], arr["coord"]
    names = rf.stage_names()
    res["stage"] = names[frame["stage"]] if 0 <= frame["stage"] < len(names) else str(frame["stage"])
    res["run"] = str(rf.path)
    # the log row of the same step, for comparison
    try:
        log = rf.log()
        steps = np.asarray(log["step"]) if len(log) else np.zeros(0)
        hit = np.nonzero(steps == frame["step"])[0]
        if hit.size:
            r = int(hit[-1])
            res["log_row"] = {key: float(log[key][r]) for key in ("p", "q", "q_over_p", "coordination",
                                                                     "packing_fraction", "n_contacts") if key in log}
            res["log_row"].update({key: float(log[key][r]) for key in log.columns if key.startswith("stress_")})
    except (FileNotFoundError, OSError):
        pass
    prefix = out / f"snapshot_{k:06d}"
    files = []
    # --- tables
    pdf = force_pdf(c["fn"])
    fit = res["forces"]
    fitline = (fit["amplitude"] * np.exp(fit["beta"] * (1.0 - pdf["center"])) if math.isfinite(fit["beta"])
               else np.full(len(pdf["center"]), np.nan))
    fitline = np.where(pdf["center"] > 1.0, fitline, np.nan)
    p = Path(f"{prefix}_forces.csv")
    _write_csv(p, {"x_low": pdf["edges"][:-1], "x_high": pdf["edges"][1:], "x": pdf["center"],
                   "count": pdf["count"], "density": pdf["density"], "fit": fitline},
               f"P(f/<f>) of the force-bearing contacts, <f> = {fit['mean_force']!r}; fit = A exp(beta (1 - x)) "
               f"for x > 1, beta = {fit['beta']!r} +- {fit['beta_err']!r} (MLE), A = {fit['amplitude']!r}")
    files.append(p)
    fab = res["fabric"]
    p = Path(f"{prefix}_orientation.csv")
    if frame["dim"] == 2:
        oh = orientation_histogram(c["normal"], c["fn"])
        a = fab["anisotropy"]
        th_a = math.radians(fab["direction_deg"]) if math.isfinite(fab["direction_deg"]) else 0.0
        model = (1.0 + a * np.cos(2.0 * (oh["center"] - th_a))) / (2 * np.pi)
        _write_csv(p, {"theta_low": oh["edges"][:-1], "theta_high": oh["edges"][1:], "theta": oh["center"],
                       "count": oh["count"], "density": oh["density"], "fabric_model": model,
                       "mean_force_ratio": oh["mean_force_ratio"]},
                   "contact directions (radians from x; each contact as n and -n); density integrates to 1; "
                   f"fabric_model = (1 + a cos 2(theta - theta_a)) / (2 pi), a = {a!r}, theta_a = {th_a!r}")
    else:
        oh = orientation_histogram_3d(c["normal"], c["fn"], fabric=fab)
        model = None
        cols = {"u_low": oh["edges"][:-1], "u_high": oh["edges"][1:], "u": oh["center"]}
        for name, ax in oh["axes"].items():
            cols.update({f"count_{name}": ax["count"], f"density_{name}": ax["density"],
                         f"fabric_model_{name}": ax["model"], f"mean_force_ratio_{name}": ax["mean_force_ratio"]})
        _write_csv(p, cols, "3D contact directions: density of u = |n . e| on [0, 1] (integrates to 1; 1 = isotropic) "
                            "for e = x, y, z and the principal fabric direction "
                            f"{fab.get('direction')!r}; fabric_model = 1 + a_ee (3 u^2 - 1) / 2, "
                            "a_ee = (15/2)(e.F.e - 1/3); "
                            f"a = (5/2)(F1 - F3) = {fab['anisotropy']!r}")
    files.append(p)
    N = len(frame["radius"])
    wr = wrap_positions(frame["position"], np.asarray(frame["h"]))
    p = Path(f"{prefix}_particles.csv")
    xyz = "xyz"[: frame["dim"]]
    _write_csv(p, {"id": frame["id"], **{a: wr[:, k] for k, a in enumerate(xyz)}, "radius": frame["radius"],
                   **{f"v{a}": frame["velocity"][:, k] for k, a in enumerate(xyz)},
                   "contacts": coord["contacts_per_particle"], "rattler": coord["rattler_mask"]},
               f"centres wrapped into the cell; contacts = force-bearing contacts; {coord['rattler_rule']}")
    files.append(p)
    vm = velocity_map(frame)
    p = Path(f"{prefix}_velocity_map.csv")
    if frame["dim"] == 2:
        _write_csv(p, vm, "fluctuating velocity at the centres in the cell (image_1 = image_2 = 0) and its 8 "
                          "images: r + image_1 a_1 + image_2 a_2 (a_k = column k of h)")
    else:
        h = np.asarray(frame["h"])
        _write_csv(p, vm, f"3D slice: the grains cut by the mid-plane z = h_zz / 2 = {0.5 * h[2, 2]!r} (parallel "
                          "to xy), at their centres wrapped into the cell (image_1 = image_2 = 0) and at the 8 "
                          "in-plane images r + image_1 a_1 + image_2 a_2; section_radius = sqrt(r^2 - (z - z0)^2)")
        res["velocity_slice"] = {"plane": "z = h_zz / 2 (parallel to xy)", "z0": float(0.5 * h[2, 2]),
                                 "grains_cut": int(np.count_nonzero((vm["image_1"] == 0) & (vm["image_2"] == 0)))}
    files.append(p)
    res["velocity"] = {"mean_speed": float(np.mean(np.linalg.norm(frame["velocity"], axis=1))) if N else math.nan,
                       "rms": float(np.sqrt(np.mean(np.sum(frame["velocity"] ** 2, axis=1)))) if N else math.nan}
    if figures:
        from cdsim.post import plots

        files += plots.analysis_figures(frame, res, c, coord, pdf, fitline, oh, model, prefix)
    p = Path(f"{prefix}_analysis.json")
    res["files"] = [str(f) for f in [*files, p]]
    p.write_text(json.dumps(json_clean(res), indent=2), encoding="utf-8")
    return res


def _num(v, fmt: str = ".4g") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def format_analysis(res: dict) -> str:
    fab, co, fo, st = res["fabric"], res["coordination"], res["forces"], res["stress"]
    if res.get("dimension", 2) == 3:
        direction = ("(" + ", ".join(f"{v:.3f}" for v in fab["direction"]) + ")"
                     if all(math.isfinite(v) for v in fab["direction"]) else "n/a")
        fabric_line = (f", anisotropy a = (5/2)(F1 - F3) = {_num(fab['anisotropy'])}, principal direction "
                       f"{direction}")
    else:
        fabric_line = f", anisotropy a = {_num(fab['anisotropy'])}, direction {_num(fab['direction_deg'], '.1f')} deg"
    lines = [
        f"snapshot {res['snapshot']}  step {res['step']}  t = {res['time']:.6g}  stage {res.get('stage', '')}",
        f"  grains {res['n_particles']}, force-bearing contacts {res['n_contacts']}",
        f"  coordination z = {co['z']:.4g}; without rattlers z = {_num(co['z_no_rattlers'])} "
        f"({co['n_rattlers']} rattlers, {100 * co['rattler_fraction']:.1f} %; {co['rattler_rule']})",
        "  fabric F = [" + "; ".join(" ".join(f"{v:.4f}" for v in row) for row in fab["tensor"]) + "]" + fabric_line,
        f"  forces: <f_n> = {_num(fo['mean_force'])}, tail P ~ exp(beta (1 - f/<f>)): beta = "
        f"{_num(fo['beta'], '.3f')} +- {_num(fo['beta_err'], '.3f')} (MLE, {fo['n_tail']} contacts above the mean; "
        f"LSQ {_num(fo['beta_lsq'], '.3f')} +- {_num(fo['beta_lsq_err'], '.3f')})",
        f"  contact stress: p = {st['p']:.5g}, q = {st['q']:.5g}, q/p = {st['q_over_p']:.4g}"
        + (f"  ({st['q_definition']})" if res.get("dimension", 2) == 3 else ""),
    ]
    if "log_row" in res:
        lr = res["log_row"]
        lines.append(f"  log.csv at this step: p = {lr.get('p', math.nan):.5g}, "
                     f"q/p = {lr.get('q_over_p', math.nan):.4g}, z = {lr.get('coordination', math.nan):.4g}")
    lines.append("  files: " + ", ".join(Path(f).name for f in res.get("files", [])))
    return "\n".join(lines)
