"""Export one step's contact problem as a frictional contact problem u = W r + q (Siconos convention).

Per contact c, blocks ordered [n, t] (t = (-n_y, n_x)), r_c = (P_n, P_t) the impulse of i on j over the
step, u_c the velocity the contact law acts on, shifted by cdsim's targets so that the law is the plain
Signorini-Coulomb one:  u_n = (relative normal velocity) - c_n,  u_t = (relative tangential velocity) + c_t,
with 0 <= r_n _|_ u_n >= 0, |r_t| <= mu r_n, r_t opposing u_t when sliding (cdsim/core/cd2d.py).

    W = H M^-1 H^T,   q = H [v_free; w_free] + (affine velocity hdot ds projected) + (-c_n, +c_t)

H (2 nc, 3 N): row 2c = n . (v_j - v_i), row 2c+1 = t . (v_j - v_i) - r_i w_i - r_j w_j; M^-1 = diag(1/m,
1/m, 1/I) per grain. Only for steps without a stress-controlled cell component (the cell body would add
a dense rank-3 term to W). The oracle: after any cdsim solve of the same problem from the same start,
the contact velocities computed from the grains equal W r + q to round-off (tests/test_solver_variants.py).
"""

from __future__ import annotations

import numpy as np


def contact_operator(pb) -> tuple[np.ndarray, np.ndarray]:
    """(H dense (2 nc, 3 N), M^-1 diagonal (3 N,)) of a captured problem (cdsim.bench_speed.Problem). Dense:
    meant for the few-thousand-contact problems of the Siconos comparison (its 2D driver densifies W anyway)."""
    a = pb.arrays
    nc = pb.n
    i = a["ci"].astype(np.int64)
    j = a["cj"].astype(np.int64)
    nx, ny = a["nx"], a["ny"]
    tx, ty = -ny, nx
    rows = np.concatenate([np.repeat(2 * np.arange(nc), 4), np.repeat(2 * np.arange(nc) + 1, 6)])
    cols = np.concatenate([
        np.stack([3 * j, 3 * j + 1, 3 * i, 3 * i + 1], 1).ravel(),
        np.stack([3 * j, 3 * j + 1, 3 * i, 3 * i + 1, 3 * i + 2, 3 * j + 2], 1).ravel()])
    vals = np.concatenate([
        np.stack([nx, ny, -nx, -ny], 1).ravel(),
        np.stack([tx, ty, -tx, -ty, -a["rci"], -a["rcj"]], 1).ravel()])
    N = pb.inv_m.shape[0]
    H = np.zeros((2 * nc, 3 * N))
    np.add.at(H, (rows, cols), vals)
    minv = np.stack([pb.inv_m, pb.inv_m, pb.inv_I], 1).ravel()
    return H, minv


def export_problem(pb) -> dict:
    """W (dense), q, mu, r0 (the warm start) of a captured problem, in the [n, t] block convention."""
    a = pb.arrays
    H, minv = contact_operator(pb)
    W = (H * minv[None, :]) @ H.T
    x = np.stack([pb.v_free[:, 0], pb.v_free[:, 1], pb.w_free], 1).ravel()
    q = H @ x
    ax = pb.hdot[0, 0] * a["dsx"] + pb.hdot[0, 1] * a["dsy"]
    ay = pb.hdot[1, 1] * a["dsy"]
    q[0::2] += ax * a["nx"] + ay * a["ny"] - a["cn"]
    q[1::2] += -ax * a["ny"] + ay * a["nx"] + a["ct"]
    r0 = np.stack([pb.Pn0, pb.Pt0], 1).ravel()
    return {"dim": 2, "W": W, "q": q, "mu": np.full(pb.n, pb.mu), "r0": r0}


def contact_velocities(pb, v, w, hdot=None) -> np.ndarray:
    """u (2 nc,) of the problem's contacts at grain velocities v, w (the left side of u = W r + q)."""
    a = pb.arrays
    hd = pb.hdot if hdot is None else hdot
    i, j = a["ci"], a["cj"]
    dvx = v[j, 0] - v[i, 0] + hd[0, 0] * a["dsx"] + hd[0, 1] * a["dsy"]
    dvy = v[j, 1] - v[i, 1] + hd[1, 1] * a["dsy"]
    u = np.empty(2 * pb.n)
    u[0::2] = dvx * a["nx"] + dvy * a["ny"] - a["cn"]
    u[1::2] = -dvx * a["ny"] + dvy * a["nx"] - (a["rci"] * w[i] + a["rcj"] * w[j]) + a["ct"]
    return u


def natural_map_residual(W, q, mu, r) -> float:
    """|r - Proj_K(r - u~)| / (1 + |q|), u = W r + q, u~ = u + mu |u_t| e_n (De Saxce), K the Coulomb cones:
    the same formula as ../shared/tools/siconos_fc.py, written independently."""
    u = W @ r + q
    R = r.reshape(-1, 2)
    U = u.reshape(-1, 2)
    yn = R[:, 0] - (U[:, 0] + mu * np.abs(U[:, 1]))
    yt = R[:, 1] - U[:, 1]
    at = np.abs(yt)
    pn = np.where(at <= mu * yn, yn, np.where(mu * at <= -yn, 0.0, (yn + mu * at) / (1.0 + mu * mu)))
    pt = np.where(at <= mu * yn, yt, np.where(mu * at <= -yn, 0.0, mu * pn * np.sign(yt)))
    e = np.concatenate([R[:, 0] - pn, R[:, 1] - pt])
    return float(np.linalg.norm(e) / (1.0 + np.linalg.norm(q)))


def save_npz(path, prob: dict) -> None:
    """The .npz of ../shared/tools/siconos_fc.py: dim, q, mu, r0 and W in CSR parts (W_data, W_indices,
    W_indptr, W_shape)."""
    W = prob["W"]
    nz = W != 0.0
    indptr = np.concatenate([[0], np.cumsum(nz.sum(1))]).astype(np.int64)
    rows_, cols_ = np.nonzero(nz)
    np.savez(path, dim=2, q=prob["q"], mu=prob["mu"], r0=prob["r0"], W_data=W[rows_, cols_], W_indices=cols_,
             W_indptr=indptr, W_shape=np.array(W.shape))
