"""The periodic cell: one convention, stated once.

- ``h`` (d x d): its COLUMNS are the basis vectors a_1..a_d, ``h_kl = (a_l)_k`` (seed eq. 34).
  Positions are ``r = h s`` with reduced coordinates ``s`` in [0, 1)^d for the original particles.
- ``h`` is kept upper triangular (h_21 = 0 in 2D; h_21 = h_31 = h_32 = 0 in 3D): this removes the
  rigid rotation of the cell, which is immaterial in a periodic system (seed §3.1). The controllable
  components are therefore xx, yy, xy (2D) and xx, yy, zz, xy, xz, yz (3D).
- Velocity gradient ``L = hdot h^-1`` (seed eq. 42), upper triangular as well. The strain rate of
  component kl, as users give it, is ``hdot_kl / h_ll``: xy = 0.1 is simple shear at rate 0.1 while
  h_11 stays fixed; xx = -0.01 shortens a_1 by 1 % per unit time (true strain rate).
- Tilt of column l over row k (k < l): ``h_kl / h_kk``. The modular (Lees-Edwards) remap keeps every tilt
  in [-1/2, 1/2]: a_l <- a_l - round(h_kl/h_kk) a_k, i.e. h <- h T with T unimodular (seed eq. 46, Fig. 5).
  Positions and fluctuating velocities are unchanged; s <- T^-1 s (wrapped); hdot <- hdot T.
- Deformation: the remaps are tracked in ``T_acc`` (product of all T), so the un-remapped cell is
  ``h T_acc^-1`` and the deformation gradient from a reference h0 is ``F = h T_acc^-1 h0^-1``.
  Strain reported in the log: ``eps = F - I`` (engineering, extension positive; eps_xy is the shear
  strain gamma of simple shear), volumetric strain ``det F - 1`` (= dV/V0, extension positive).
- Perpendicular width along reduced axis k: ``w_k = 1/|row k of h^-1|`` (distance between the two cell
  faces that bound s_k); bins and the minimum-width rule use it, never edge lengths.
"""

from __future__ import annotations

import numpy as np

from cdsim.config import COMPONENTS, component_index


def volume(h: np.ndarray) -> float:
    return float(np.prod(np.diag(h)))  # upper triangular


def inverse(h: np.ndarray) -> np.ndarray:
    """Inverse of an upper-triangular h (exactly upper triangular again)."""
    hi = np.linalg.inv(h)
    return np.triu(hi)


def perpendicular_widths(h: np.ndarray) -> np.ndarray:
    hi = np.linalg.inv(h)
    return 1.0 / np.linalg.norm(hi, axis=1)


def remap_matrix(h: np.ndarray) -> np.ndarray | None:
    """The unimodular integer T that brings every tilt of h into [-1/2, 1/2], or None if none is needed.

    Columns are reduced from the last row upwards (LAMMPS 'flip' order): for column l and k = l-1 .. 0,
    a_l <- a_l - round(h'_kl / h_kk) a_k, where h' is the partially reduced matrix.
    """
    d = h.shape[0]
    T = np.eye(d, dtype=np.int64)
    hh = h.astype(float).copy()
    changed = False
    for col in range(1, d):
        for row in range(col - 1, -1, -1):
            ratio = hh[row, col] / hh[row, row]
            if abs(ratio) > 0.5:
                k = int(np.round(ratio))
                hh[:, col] -= k * hh[:, row]
                E = np.eye(d, dtype=np.int64)
                E[row, col] = -k
                T = T @ E
                changed = True
    return T if changed else None


def integer_inverse(T: np.ndarray) -> np.ndarray:
    Ti = np.linalg.inv(T.astype(float))
    Tr = np.rint(Ti).astype(np.int64)
    assert np.allclose(Ti, Tr), "remap matrix must be unimodular"
    return Tr


def deformation_gradient(h: np.ndarray, T_acc: np.ndarray, h0_unremapped: np.ndarray) -> np.ndarray:
    """F = (h T_acc^-1) h0^-1 where h0 is an un-remapped reference cell."""
    return unremapped(h, T_acc) @ np.linalg.inv(h0_unremapped)


def unremapped(h: np.ndarray, T_acc: np.ndarray) -> np.ndarray:
    return h @ np.linalg.inv(T_acc.astype(float))


def strain_components(F: np.ndarray) -> dict[str, float]:
    d = F.shape[0]
    E = F - np.eye(d)
    out = {c: float(E[component_index(c)]) for c in COMPONENTS[d]}
    out["vol"] = float(np.linalg.det(F) - 1.0)
    return out


def stress_invariants(sigma: np.ndarray) -> tuple[float, float]:
    """p = tr(sigma)/d and q: in 2D q = (sigma_1 - sigma_2)/2 (so q/p = sin phi); in 3D
    q = sqrt(3/2 s:s) (von Mises equivalent, = sigma_1 - sigma_3 in a triaxial state)."""
    sym = 0.5 * (sigma + sigma.T)
    d = sym.shape[0]
    p = float(np.trace(sym) / d)
    if d == 2:
        q = float(np.sqrt(0.25 * (sym[0, 0] - sym[1, 1]) ** 2 + sym[0, 1] ** 2))
    else:
        s = sym - p * np.eye(d)
        q = float(np.sqrt(1.5 * np.sum(s * s)))
    return p, q


def edges_points(h: np.ndarray) -> np.ndarray:
    """Corner points of the cell (2^d, d), in binary order of the basis vectors."""
    d = h.shape[0]
    pts = []
    for code in range(2 ** d):
        s = np.array([(code >> k) & 1 for k in range(d)], float)
        pts.append(h @ s)
    return np.array(pts)
