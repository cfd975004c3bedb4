"""The cell as one body of the Gauss-Seidel sweep (seed §4, eqs. 60-66): its Jacobian rows, its compliance
seen by a contact, the absorption of a contact impulse, and the rate bound. Any dimension.

Notation (see cdsim/control.py for the derivation):
  cell     a ``CellBody`` NamedTuple (cdsim/state.py): hdot (d, d) the clipped cell velocity that contacts see,
           hdot_raw (d, d) the unclipped implicit-Euler value, bound (d, d) the rate bound, comps (ns, 2) int64
           the (k, l) of the stress-controlled components, mask (d, d) 1.0 on them, inv_mh = 1/m_h
  J        (d, d) per contact, upper triangle: a world impulse change dP of the contact adds
           dP_k J_kl / m_h to hdot_kl for every stress-controlled kl, with
           J_kl = sum_{m >= l, (k, m) stress-controlled} l_m (h^-1)_lm   (J = h^-1 l for the usual controls)
"""

from typing import NamedTuple

import numpy as np

from cdsim.core import jit


class CellBody(NamedTuple):
    """The cell as a body of the sweep for one step (this module's kernels): hdot (d, d) the clipped cell
    velocity [m/s], hdot_raw (d, d) the unclipped implicit value, bound (d, d) the rate bound, comps (ns, 2)
    int64 the stress-controlled components (k, l), mask (d, d) 1.0 on them, inv_mh 1/m_h [1/kg] (0 when
    ns = 0)."""

    hdot: np.ndarray
    hdot_raw: np.ndarray
    bound: np.ndarray
    comps: np.ndarray
    mask: np.ndarray
    inv_mh: float


@jit
def jacobian_row(dim, J, k, l, hinv, mask):
    """J[k] <- the cell Jacobian of a contact with branch vector l (d,) (zero on strain-controlled rows).
    dim: a tuple of length d (a compile-time constant, see contact.narrow_phase)."""
    d = len(dim)
    for a in range(d):
        for b in range(d):
            J[k, a, b] = 0.0
        for b in range(a, d):
            if mask[a, b] == 0.0:
                continue
            acc = 0.0
            for m in range(b, d):
                if mask[a, m] != 0.0:
                    acc += l[m] * hinv[b, m]
            J[k, a, b] = acc


@jit
def compliance(dim, J, k, F, r, ds, inv_mh):
    """Diagonal cell compliance du_e/dP_e of contact k along its frame direction e = F[k, r] (d,):
    inv_mh * sum_a e_a^2 sum_{b >= a} J_ab ds_b (the affine change hdot ds projected back on e)."""
    d = len(dim)
    tot = 0.0
    for a in range(d - 1):
        acc = 0.0
        for b in range(a, d):
            acc += J[k, a, b] * ds[k, b]
        tot += F[k, r, a] * F[k, r, a] * acc
    # the last row has the single term J_dd ds_d, multiplied left to right (the 2D kernels' order, so that
    # the reorganised core reproduces the 2D results bit for bit)
    a = d - 1
    tot += F[k, r, a] * F[k, r, a] * J[k, a, a] * ds[k, a]
    return inv_mh * tot


@jit
def absorb(cell, J, k, p0, p1, p2):
    """Add the world impulse change p = (p0, p1, p2[3D]) of contact k to the stress-controlled components:
    hdot_raw_kl += p_k J_kl / m_h, hdot_kl = clip(hdot_raw_kl, -bound_kl, bound_kl). Mutates cell.hdot(_raw)."""
    comps = cell.comps
    raw = cell.hdot_raw
    for c in range(comps.shape[0]):
        a = comps[c, 0]
        b = comps[c, 1]
        pa = p0 if a == 0 else (p1 if a == 1 else p2)
        r = raw[a, b] + pa * J[k, a, b] * cell.inv_mh
        raw[a, b] = r
        lim = cell.bound[a, b]
        cell.hdot[a, b] = min(max(r, -lim), lim)


#: spacing of the strips' copies of the cell in strip_copies, in d x d matrices: >= 128 bytes (two cache lines, so
#: that no two strips' copies share a line, and the adjacent-line prefetcher does not couple them either)
COPY_STRIDE = 5


@jit
def strip_copies(cell, nblocks):
    """Work space of a block-parallel pass that moves the cell (sweep.sweep_blocks, anderson.extrapolate_blocks):
    (raw0, hd_b, raw_b), raw0 the start-of-pass hdot_raw and, only when the cell has stress-controlled
    components, one copy of (hdot, hdot_raw) per strip b at index b * COPY_STRIDE (strip_copy). Each strip moves
    its own copy (every contact of a strip writes it: absorb), merge_strip_copies sums them."""
    cell_on = cell.comps.shape[0] > 0
    d = cell.hdot.shape[0]
    nc = nblocks if cell_on else 0
    raw0 = cell.hdot_raw.copy() if cell_on else cell.hdot_raw
    hd_b = np.empty((nc * COPY_STRIDE, d, d))
    raw_b = np.empty((nc * COPY_STRIDE, d, d))
    for b in range(nc):
        hd_b[b * COPY_STRIDE] = cell.hdot
        raw_b[b * COPY_STRIDE] = raw0
    return raw0, hd_b, raw_b


@jit
def strip_copy(cell, hd_b, raw_b, b):
    """Strip b's copy of the cell (strip_copies): a CellBody on its rows of hd_b, raw_b."""
    return CellBody(hd_b[b * COPY_STRIDE], raw_b[b * COPY_STRIDE], cell.bound, cell.comps, cell.mask, cell.inv_mh)


@jit
def merge_strip_copies(cell, raw0, raw_b, nblocks):
    """hdot_raw += the strips' changes of their copies (strip_copies), summed in strip order (deterministic for a
    given number of strips), then clip_stress_controlled. Mutates cell.hdot(_raw)."""
    for b in range(nblocks):
        for c in range(cell.comps.shape[0]):
            a = cell.comps[c, 0]
            e = cell.comps[c, 1]
            cell.hdot_raw[a, e] += raw_b[b * COPY_STRIDE, a, e] - raw0[a, e]
    clip_stress_controlled(cell)


@jit
def clip_stress_controlled(cell):
    """hdot <- clip(hdot_raw) on the stress-controlled components only, what absorb clips (clip_cell_rate clips
    every component). Mutates cell.hdot."""
    for c in range(cell.comps.shape[0]):
        a = cell.comps[c, 0]
        e = cell.comps[c, 1]
        lim = cell.bound[a, e]
        cell.hdot[a, e] = min(max(cell.hdot_raw[a, e], -lim), lim)


@jit
def clip_cell_rate(hdot, hdot_raw, hbound):
    """hdot <- clip(hdot_raw, -hbound, hbound) componentwise (upper triangle). Returns True if any bound binds."""
    bound = False
    d = hdot.shape[0]
    for a in range(d):
        for b in range(a, d):
            x = hdot_raw[a, b]
            lim = hbound[a, b]
            if x > lim:
                x = lim
                bound = True
            elif x < -lim:
                x = -lim
                bound = True
            hdot[a, b] = x
    return bound
