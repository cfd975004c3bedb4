"""The simulation state: plain numpy arrays in dataclasses (kernels receive the arrays, never these).

Every field needed to continue a run bit for bit is here, so that a checkpoint is a dump of this
object (cdsim/io/checkpoint.py) and a resumed run equals the uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cdsim.core.cellbody import CellBody  # noqa: F401  (defined with its kernels; re-exported here)


@dataclass
class PairList:
    """Verlet list of candidate pairs (gap < margin at the last rebuild) with their warm-start impulses.

    pi, pj   (cap,) int32   particle indices, pi < pj
    shift    (cap, d) int32 image shift n of j: l = h (s_j + n - s_i)
    P        (cap, d) float64 impulse [N s] in the contact frame [P_n, P_t1, (P_t2)] of the last step in which
             the pair was active (else 0)
    tangent  (cap, d) float64 the contact's t1 at that step (3D: transported to keep (P_t1, P_t2) meaningful;
             2D: z x n, kept for a uniform layout)
    n        number of valid rows
    margin   the skin used at the last rebuild [m]
    """

    pi: np.ndarray
    pj: np.ndarray
    shift: np.ndarray
    P: np.ndarray
    tangent: np.ndarray
    n: int = 0
    margin: float = 0.0

    @classmethod
    def empty(cls, dim: int, capacity: int) -> PairList:
        cap = max(int(capacity), 16)
        return cls(np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, dim), np.int32),
                   np.zeros((cap, dim)), np.zeros((cap, dim)))


class Contacts(NamedTuple):
    """The active contacts of a step (gap < alert), one row each; kernels read and write them in place
    (cdsim/core/contact.py has the notation). cap rows, the first n_active valid.

    pair (cap,) int64 Verlet-pair row; i, j (cap,) int32 grains; frame (cap, d, d) rows n, t1[, t2];
    ds (cap, d) reduced branch vector; branch (cap, d) l = h ds [m]; gap, ri, rj (cap,) [m];
    wn, wt (cap,) inverse local Delassus entries [kg]; target (cap, d) formal-velocity targets [m/s];
    pull (cap,) the part of the normal target that pulls an overlap deeper than the allowance back [m/s] (0 where
    none; the velocity pull-back's correction velocity, whose work is booked as work_correction);
    P (cap, d) impulse in the frame [N s] (per unit length in 2D); J (cap, d, d) or (1, d, d) cell Jacobian
    rows [1/m^0: reduced], allocated full size only while a component is stress-controlled.
    """

    pair: np.ndarray
    i: np.ndarray
    j: np.ndarray
    frame: np.ndarray
    ds: np.ndarray
    branch: np.ndarray
    gap: np.ndarray
    ri: np.ndarray
    rj: np.ndarray
    wn: np.ndarray
    wt: np.ndarray
    target: np.ndarray
    P: np.ndarray
    J: np.ndarray
    pull: np.ndarray

    @classmethod
    def allocate(cls, dim: int, cap: int, with_cell: bool) -> Contacts:
        f = lambda *shape: np.zeros((cap, *shape))  # noqa: E731
        return cls(np.zeros(cap, np.int64), np.zeros(cap, np.int32), np.zeros(cap, np.int32), f(dim, dim), f(dim),
                   f(dim), f(), f(), f(), f(), f(), f(dim), f(dim),
                   np.zeros((cap if with_cell else 1, dim, dim)), f())

    @property
    def capacity(self) -> int:
        return self.i.shape[0]


@dataclass
class Energy:
    """Energy bookkeeping, cumulative [J] (per unit thickness in 2D)."""

    work_stress: float = 0.0   # work of the imposed stresses on the packing
    work_strain: float = 0.0   # work of the imposed strain rates
    dissipation_friction: float = 0.0
    dissipation_inelastic: float = 0.0   # collisions / velocity jumps (normal and rolling parts)
    dissipation_cell: float = 0.0        # numerical damping of the implicit cell update: m_h |d hdot|^2 / 2
    # work of the contact impulses along the overlap correction: the velocity pull-back's (the kinetic energy
    # it gives the grains: an input of the balance), or the split-impulse position correction's (outside the
    # balance: it moves positions, no velocity; core/correction.py)
    work_correction: float = 0.0
    # work of the walls' contact impulses on the grains (-sum_w impulse on wall w . its end velocity) and of
    # gravity along the motion (dt sum m g . v(t+dt)): inputs of the energy balance
    work_walls: float = 0.0
    work_gravity: float = 0.0

    def add(self, other: Energy) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class SimState:
    """Particles, cell, neighbour list and clocks.

    s (N, d) reduced coordinates in [0,1); v (N, d) fluctuating velocity [m/s]; w (N, 3) angular
    velocity [rad/s] in both dimensions (2D: only w[:, 2], about z, is used); radius, mass, inertia (N,)
    [m, kg, kg m^2] (2D: per unit thickness);
    ids (N,) int64 stable particle ids; image (N, d) int64 periodic image counters (unwrapped
    s = s + image); disp (N, d) real-space fluctuating displacement since the last rebuild [m].
    h, hdot (d, d) cell matrix and its velocity; T_acc (d, d) int64 product of all modular remaps;
    h0_run, h0_stage: un-remapped cells at the start of the run and of the stage (strain references);
    h_ref: h at the last neighbour rebuild (remapped along).
    """

    dim: int
    s: np.ndarray
    v: np.ndarray
    w: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    ids: np.ndarray
    image: np.ndarray
    disp: np.ndarray
    h: np.ndarray
    hdot: np.ndarray
    T_acc: np.ndarray
    h0_run: np.ndarray
    h0_stage: np.ndarray
    h_ref: np.ndarray
    pairs: PairList
    cell_mass: float = 0.0
    step: int = 0
    time: float = 0.0
    stage: int = 0
    stage_step: int = 0
    stage_time: float = 0.0
    dt_prev: float = 0.0
    # the residual velocity [m/s] the last solve ended with under solver.non_growth (the clause of the next one,
    # sweep.solve res_prev); inf after a solve without it
    res_prev: float = math.inf
    n_remaps: int = 0
    n_rebuilds: int = 0
    eq_hold: int = 0
    energy_run: Energy = field(default_factory=Energy)
    energy_stage: Energy = field(default_factory=Energy)
    ke_stage0: float = 0.0     # particle + cell kinetic energy at the start of the stage
    ke_run0: float = 0.0
    # the two walls of a case with [walls] (cdsim/walls.py: WallState), else None
    walls: object = None

    @property
    def n(self) -> int:
        return self.s.shape[0]

    @property
    def inv_mass(self) -> np.ndarray:
        return 1.0 / self.mass

    @property
    def inv_inertia(self) -> np.ndarray:
        return 1.0 / self.inertia


def grain_mass_inertia(radius: np.ndarray, density: float, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Disks (2D, per unit thickness): m = rho pi r^2, I = m r^2 / 2. Spheres: m = rho 4/3 pi r^3, I = 2/5 m r^2."""
    if dim == 2:
        m = density * np.pi * radius ** 2
        return m, 0.5 * m * radius ** 2
    m = density * 4.0 / 3.0 * np.pi * radius ** 3
    return m, 0.4 * m * radius ** 2


def grain_volume(radius: np.ndarray, dim: int) -> np.ndarray:
    return np.pi * radius ** 2 if dim == 2 else 4.0 / 3.0 * np.pi * radius ** 3


def angular_array(w, n: int) -> np.ndarray:
    """Angular velocities as the state holds them, (N, 3) in both dimensions: a 2D (N,) array is w_z."""
    w = np.asarray(w, float)
    if w.ndim == 1:
        out = np.zeros((n, 3))
        out[:, 2] = w
        return out
    return np.array(w, float).reshape(n, 3)
