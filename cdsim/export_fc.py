"""Export one step's contact problem as a frictional contact problem u = W r + q (Siconos convention).

Per contact c, blocks ordered as cdsim's contact frame: [n, t] in 2D (t = z x n = (-n_y, n_x)), [n, t1, t2]
in 3D (t2 = n x t1); r_c = (P_n, P_t[1], [P_t2]) the impulse of i on j over the step (the rows of
``Contacts.P``), u_c the velocity the contact law acts on, shifted by cdsim's targets so that the law is the
plain Signorini-Coulomb one:  u_n = (relative normal velocity) - c_n,  u_t = (relative tangential velocity)
+ c_t, with 0 <= r_n _|_ u_n >= 0, |r_t| <= mu r_n, r_t opposing u_t when sliding (cdsim/core/contact.py).

    W = H M^-1 H^T,   q = H [v_free; w_free] + (affine velocity hdot ds projected) + (-c_n, +c_t)

H (d nc, k N), k = 3 grain velocities in 2D (v_x, v_y, w_z), 6 in 3D (v, w): row block c holds
frame_r . (v_j - v_i) and the rotational part of cdsim/core/contact.relative_velocity (2D: u_t gets
-r_i w_i - r_j w_j; 3D, with Omega = r_i w_i + r_j w_j: u_t1 gets -Omega . t2, u_t2 gets +Omega . t1);
M^-1 = diag(1/m per translation, 1/I per rotation). H and W are scipy.sparse (one builder,
:func:`contact_operator`; 10^5 contacts in seconds); ``export_problem(pb)`` densifies W (small problems),
``export_problem(pb, sparse=True)`` keeps it sparse. Only for steps without a stress-controlled cell component
(the cell body would add a dense rank-(number of components) term to W). The oracle: after any cdsim solve of
the same problem from the same start, the contact velocities computed from the grains equal W r + q to
round-off (tests/test_solver_variants.py, tests/test_fclib.py). The FCLIB file of a step: cdsim/fclib.py,
docs/fclib.md.

A problem ``pb`` is a :class:`cdsim.bench_speed.Problem` (or anything with n, C (Contacts), v_free, w_free,
inv_m, inv_I, cell, mu).
"""

from __future__ import annotations

import numpy as np


def _dofs(d: int) -> tuple[int, list[int]]:
    """(velocities per grain, the state's angular components they hold): 2D (v_x, v_y, w_z), 3D (v, w)."""
    return (3, [2]) if d == 2 else (6, [0, 1, 2])


def contact_operator(pb):
    """(H, M^-1) of a captured problem: H (d nc, k N) sparse CSR, M^-1 (k N,) the diagonal. The one builder of
    the operator: every entry of contact.relative_velocity's formula, as (row, column, value) triplets, summed by
    scipy (a grain touching two images of one grain adds up). Memory and time O(contacts)."""
    import scipy.sparse as sps

    C = pb.C
    nc = pb.n
    d = C.frame.shape[1]
    k, _ = _dofs(d)
    N = pb.inv_m.shape[0]
    i = C.i[:nc].astype(np.int64)
    j = C.j[:nc].astype(np.int64)
    F = C.frame[:nc]                      # (nc, d, d) rows n, t1[, t2]
    rows = d * np.arange(nc, dtype=np.int64)
    R, Cc, V = [], [], []
    for r in range(d):                    # translations: frame_r . (v_j - v_i)
        for a in range(d):
            R += [rows + r, rows + r]
            Cc += [k * j + a, k * i + a]
            V += [F[:, r, a], -F[:, r, a]]
    ri, rj = C.ri[:nc], C.rj[:nc]
    if d == 2:                            # u_t -= r_i w_i + r_j w_j
        R += [rows + 1, rows + 1]
        Cc += [k * i + 2, k * j + 2]
        V += [-ri, -rj]
    else:                                 # Omega = r_i w_i + r_j w_j: u_t1 -= Omega . t2, u_t2 += Omega . t1
        for a in range(3):
            R += [rows + 1, rows + 1, rows + 2, rows + 2]
            Cc += [k * i + 3 + a, k * j + 3 + a, k * i + 3 + a, k * j + 3 + a]
            V += [-ri * F[:, 2, a], -rj * F[:, 2, a], ri * F[:, 1, a], rj * F[:, 1, a]]
    H = sps.coo_matrix((np.concatenate(V), (np.concatenate(R), np.concatenate(Cc))), shape=(d * nc, k * N)).tocsr()
    minv = np.concatenate([np.repeat(pb.inv_m[:, None], d, 1), np.repeat(pb.inv_I[:, None], k - d, 1)], 1).ravel()
    return H, minv


def delassus(H, minv):
    """W = H M^-1 H^T (sparse CSR, sorted indices, exactly symmetric: the product symmetrised, (W + W^T) / 2,
    which moves entries by round-off only). nnz ~ d^2 nc (1 + 2 (contacts per grain - 1))."""
    import scipy.sparse as sps

    W = (H @ sps.diags(minv) @ H.T).tocsr()
    W = ((W + W.T) * 0.5).tocsr()
    W.sum_duplicates()
    W.sort_indices()
    return W


def _grain_vector(v, w) -> np.ndarray:
    """[v; w] of the grains in the layout of contact_operator's columns (w (N, 3): 2D takes w_z)."""
    d = v.shape[1]
    _, rot = _dofs(d)
    return np.concatenate([v, np.asarray(w)[:, rot]], 1).ravel()


def _affine_and_targets(pb) -> np.ndarray:
    """(d nc,) the affine velocity hdot ds in the contact frames, shifted by the targets (-c_n, +c_t)."""
    C = pb.C
    nc = pb.n
    hd = np.triu(pb.cell.hdot)
    a = C.ds[:nc] @ hd.T                        # (hdot ds)_a = sum_{b >= a} hdot_ab ds_b
    u = np.einsum("kra,ka->kr", C.frame[:nc], a)
    u[:, 0] -= C.target[:nc, 0]
    u[:, 1:] += C.target[:nc, 1:]
    return u.ravel()


def stress_controlled(pb) -> bool:
    """Whether the problem's cell has stress-controlled components (a body of the sweep: not in W)."""
    return pb.cell.comps.shape[0] > 0


def export_problem(pb, sparse: bool = False) -> dict:
    """dim, W, q, mu (per contact), r0 (the warm start) of a captured problem, in the contact-frame block
    convention (module doc). W: the sparse CSR of :func:`delassus` with sparse=True (any size: the FCLIB export,
    the Siconos comparison), else densified from it (small problems: the solver tests)."""
    if stress_controlled(pb):
        raise ValueError("export_problem: a step with stress-controlled cell components (the cell body is not "
                         "in W)")
    d = pb.C.frame.shape[1]
    H, minv = contact_operator(pb)
    W = delassus(H, minv)
    q = H @ _grain_vector(pb.v_free, pb.w_free) + _affine_and_targets(pb)
    r0 = pb.C.P[:pb.n].ravel().copy()
    return {"dim": d, "W": W if sparse else W.toarray(), "q": q, "mu": np.full(pb.n, pb.mu), "r0": r0}


def contact_velocities(pb, v, w, hdot=None) -> np.ndarray:
    """u (d nc,) of the problem's contacts at grain velocities v (N, d), w (N, 3) (the left side of
    u = W r + q), computed directly from the grains (contact.relative_velocity's formula, target-shifted)."""
    C = pb.C
    nc = pb.n
    d = v.shape[1]
    hd = np.triu(pb.cell.hdot if hdot is None else hdot)
    i = C.i[:nc]
    j = C.j[:nc]
    F = C.frame[:nc]
    U = v[j] - v[i] + C.ds[:nc] @ hd.T
    u = np.einsum("kra,ka->kr", F, U)
    ri = C.ri[:nc]
    rj = C.rj[:nc]
    w = np.asarray(w)
    if d == 2:
        u[:, 1] -= ri * w[i, 2] + rj * w[j, 2]
    else:
        om = ri[:, None] * w[i] + rj[:, None] * w[j]
        u[:, 1] -= np.einsum("ka,ka->k", om, F[:, 2])
        u[:, 2] += np.einsum("ka,ka->k", om, F[:, 1])
    u[:, 0] -= C.target[:nc, 0]
    u[:, 1:] += C.target[:nc, 1:]
    return u.ravel()


def natural_map_residual(W, q, mu, r, dim: int | None = None) -> float:
    """|r - Proj_K(r - u~)| / (1 + |q|), u = W r + q, u~ = u + mu |u_t| e_n (De Saxce), K the Coulomb cones:
    the same formula as ../shared/tools/siconos_fc.py, written independently. dim: the block size (default:
    len(r) / len(mu))."""
    mu = np.asarray(mu, float)
    d = int(dim) if dim is not None else r.shape[0] // mu.shape[0]
    u = W @ r + q
    R = r.reshape(-1, d)
    U = u.reshape(-1, d)
    yn = R[:, 0] - (U[:, 0] + mu * np.linalg.norm(U[:, 1:], axis=1))
    yt = R[:, 1:] - U[:, 1:]
    at = np.linalg.norm(yt, axis=1)
    inside = at <= mu * yn
    polar = ~inside & (mu * at <= -yn)
    pn = np.where(inside, yn, np.where(polar, 0.0, (yn + mu * at) / (1.0 + mu * mu)))
    # on the cone's surface: P_t = mu P_n yt / |yt| (|yt| > 0 there)
    f = np.where(inside, 1.0, np.where(polar, 0.0, mu * pn / np.where(at > 0.0, at, 1.0)))
    e = np.concatenate([R[:, 0] - pn, (R[:, 1:] - f[:, None] * yt).ravel()])
    return float(np.linalg.norm(e) / (1.0 + np.linalg.norm(q)))


def save_npz(path, prob: dict) -> None:
    """The .npz of ../shared/tools/siconos_fc.py: dim, q, mu, r0 and W in CSR parts (W_data, W_indices,
    W_indptr, W_shape)."""
    import scipy.sparse as sps

    W = sps.csr_matrix(prob["W"])
    np.savez(path, dim=int(prob["dim"]), q=prob["q"], mu=prob["mu"], r0=prob["r0"], W_data=W.data,
             W_indices=W.indices, W_indptr=W.indptr, W_shape=np.array(W.shape))
