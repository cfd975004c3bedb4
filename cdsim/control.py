"""Mixed stress / strain-rate control of the cell, per upper-triangular component of h (seed §3.2, §4).

Cell equation (physics-notes.md; the seed's eqs. 51-52 print the transpose h^-1 sigma):

    m_h d(hdot_kl)/dt = [ V (sigma_int - Sigma) h^-T ]_kl      for every stress-controlled kl,
    hdot_kl = strain_rate_kl * h_ll                             for every strain-controlled kl,

with compression-positive stresses (the cell expands while the packing pushes harder than the target),
V sigma_int = M = sum_c f (x) l + sum_i m v (x) v (seed eq. 55, the full, not symmetrised, moment: its
power M : L is exactly the power of the contact forces through the affine field), and Sigma the
external stress: the target on stress-controlled components and, on strain-controlled components, the
reaction that keeps their rate imposed, which we take equal to sigma_int there. So only the
stress-controlled entries of E = M - V Sigma_target enter:  G = (S o E) h^-T,  S the 0/1 mask of the
stress-controlled components. At equilibrium G = 0 on every stress-controlled component, and because
h^-T is lower triangular with a nonzero diagonal this gives sigma_int,kl = target_kl on each of them,
whatever the mix of controls and the tilt (back-substitution from the last column).

Implicit coupling (seed §4, eqs. 60-66): hdot(t+dt) of the stress-controlled components is solved with
the contact impulses P. Since (P (x) l) h^-T, restricted by S, is P_k J_kl with
J_kl = sum_{m>=l, (k,m) in S} l_m (h^-1)_lm  (J = h^-1 l, the reduced branch vector, for the usual
controls), the Gauss-Seidel sweep treats the cell as one more body: a contact's impulse change dP adds
dP_k J_kl / m_h to hdot_kl. The kinetic part of M is explicit (seed, after eq. 66).

Cell mass 'auto': m_h = C * (sum of grain masses) * <d> / L, L = V^(1/dim), C = AUTO_MASS_FACTOR = 0.1.
Why this form: for a diagonal component the cell equation reads  m_h L^(dim-2) d^2(eps)/dt^2 ~ dsigma,
so the time for the cell to move one grain diameter <d> under a stress mismatch of order p is
tau_h = sqrt(m_h <d> / (L^(dim-1) p)), while a grain of density rho relaxes in the inertial time
t_i = <d> sqrt(rho/p). With this m_h,  tau_h / t_i = sqrt(C * phi)  (phi the packing fraction), the same
for every N and dim, and far shorter than any quasi-static loading time (1/strain_rate >> t_i when I << 1).
Why C = 0.1 (tau_h ~ 0.3 t_i), lighter than the seed's advice (end of §3.2: a cell slower than the
grains): measured on sheared and biaxial packings (docs/cell-mass.md), the deviation of a
stress-controlled component from its target is proportional to m_h (3 % rms / 27 % peak at C = 4, 0.04 %
/ 0.3 % at C = 0.04, I = 1e-3), while the strain-rate fluctuations (the packing's dilatancy) and the
iteration counts do not depend on m_h. With the implicit coupling the cell cannot destabilise the
rigid contacts, and the rate bound below keeps a dilute gas from collapsing through its grains, so a
light cell only buys a stress that is really the imposed one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdsim.config import COMPONENTS, Stage, StressControl, component_index
from cdsim.state import CellBody

#: C in m_h = C * M_grains * <d> / L  (tau_h / t_i = sqrt(C phi) ~ 0.3 for dense packings), see module doc
AUTO_MASS_FACTOR = 0.1
#: default safety bound on |hdot_kl / h_ll| of stress-controlled components: the affine relative
#: displacement of two touching grains within one step stays below this fraction of the smallest radius.
AUTO_RATE_FRACTION = 0.1


def auto_cell_mass(mass: np.ndarray, radius: np.ndarray, h: np.ndarray) -> float:
    d = h.shape[0]
    L = abs(np.linalg.det(h)) ** (1.0 / d)
    return float(AUTO_MASS_FACTOR * mass.sum() * 2.0 * radius.mean() / L)


def auto_max_strain_rate(radius: np.ndarray, dt: float) -> float:
    """|rate| * (largest diameter) * dt <= AUTO_RATE_FRACTION * (smallest radius)."""
    return float(AUTO_RATE_FRACTION * radius.min() / (2.0 * radius.max() * dt))


@dataclass
class CellControl:
    """Per-stage controls as arrays. mask/target/rate are (d, d) float, upper triangle used."""

    dim: int
    mask: np.ndarray
    target: np.ndarray
    rate: np.ndarray
    stress_comps: list
    strain_comps: list
    mass: float
    max_rate: float

    @classmethod
    def from_stage(cls, stage: Stage, dim: int, mass: float, max_rate: float) -> CellControl:
        mask = np.zeros((dim, dim))
        target = np.zeros((dim, dim))
        rate = np.zeros((dim, dim))
        sc, ec = [], []
        for comp in COMPONENTS[dim]:
            k, l = component_index(comp)
            ctrl = stage.control.get(comp)   # absent: a component the walls replace (held, rate 0)
            if ctrl is None:
                continue
            if isinstance(ctrl, StressControl):
                mask[k, l] = 1.0
                target[k, l] = ctrl.stress
                sc.append((k, l))
            else:
                rate[k, l] = ctrl.strain_rate
                ec.append((k, l))
        return cls(dim, mask, target, rate, sc, ec, float(mass), float(max_rate))

    @property
    def any_stress(self) -> bool:
        return bool(self.stress_comps)

    @property
    def imposes_motion(self) -> bool:
        """A strain-controlled component at a nonzero rate (the stage deforms the cell whatever the grains do)."""
        return bool(np.any(self.rate != 0.0))

    def imposed_hdot(self, h: np.ndarray) -> np.ndarray:
        """hdot_kl = rate_kl h_ll on strain-controlled components (zeros elsewhere)."""
        return self.rate * np.diag(h)[None, :]

    def bounds(self, h: np.ndarray) -> np.ndarray:
        """Rate bound per component: max_rate * h_ll on stress-controlled components, inf elsewhere."""
        b = np.full((self.dim, self.dim), np.inf)
        for k, l in self.stress_comps:
            b[k, l] = self.max_rate * h[l, l]
        return b

    def generalized_force(self, M: np.ndarray, V: float, hinv: np.ndarray) -> np.ndarray:
        """G = (S o (M - V Sigma_target)) h^-T  (d, d); its stress-controlled entries drive the cell."""
        return (self.mask * (M - V * self.target)) @ hinv.T

    def free_hdot(self, hdot_prev: np.ndarray, K: np.ndarray, V: float, h: np.ndarray, hinv: np.ndarray,
                  dt: float) -> np.ndarray:
        """hdot at t+dt before any contact impulse: stress-controlled components advance with the kinetic
        moment K and the target (implicit part added by the sweep), strain-controlled ones are imposed."""
        out = self.imposed_hdot(h)
        if self.any_stress:
            G = self.generalized_force(K, V, hinv)
            for k, l in self.stress_comps:
                out[k, l] = hdot_prev[k, l] + dt / self.mass * G[k, l]
        return out

    def stress_work(self, hdot: np.ndarray, V: float, hinv: np.ndarray, dt: float) -> float:
        """-dt sum_S hdot_kl [(S o V Sigma_target) h^-T]_kl: work done on the packing by the imposed stresses
        over one step (positive when the cell is compressed against a positive target)."""
        if not self.any_stress:
            return 0.0
        G = (self.mask * (V * self.target)) @ hinv.T
        return float(-dt * sum(hdot[k, l] * G[k, l] for k, l in self.stress_comps))

    def strain_work(self, hdot: np.ndarray, M: np.ndarray, hinv: np.ndarray, dt: float) -> float:
        """-dt sum_strain hdot_kl [M h^-T]_kl: work of the imposed strain rates over one step."""
        if not self.strain_comps:
            return 0.0
        G = M @ hinv.T
        return float(-dt * sum(hdot[k, l] * G[k, l] for k, l in self.strain_comps))

    def body(self, hdot_raw: np.ndarray, hbound: np.ndarray) -> CellBody:
        """The cell as a body of this step's sweep (cdsim/core/cellbody.py): no stress-controlled component
        gives an empty body that the kernels skip (a fully strain-controlled scene pays nothing for it)."""
        d = self.dim
        comps = np.array(self.stress_comps, np.int64).reshape(-1, 2)
        inv_mh = 1.0 / self.mass if self.any_stress else 0.0
        return CellBody(np.zeros((d, d)), hdot_raw, hbound, comps, self.mask, inv_mh)

    def dissipation(self, hdot: np.ndarray, hdot0: np.ndarray, hdot_raw: np.ndarray) -> float:
        """Energy removed by the cell over one step: the implicit Euler loss 1/2 m_h |hdot - hdot0|^2, plus the
        work of the rate bound: the clip removes the impulse m_h (hdot_raw - hdot) from the cell, a constraint
        force whose work over the step is -m_h (hdot_raw - hdot) : hdot (>= 0 removed, since the clip only
        shrinks |hdot|)."""
        if not self.any_stress:
            return 0.0
        return self.mass * sum(0.5 * (hdot[k, l] - hdot0[k, l]) ** 2 + (hdot_raw[k, l] - hdot[k, l]) * hdot[k, l]
                               for k, l in self.stress_comps)

    def cell_kinetic_energy(self, hdot: np.ndarray) -> float:
        return float(0.5 * self.mass * sum(hdot[k, l] ** 2 for k, l in self.stress_comps))


def stage_control(case, k: int, radius: np.ndarray, cell_mass: float) -> tuple[CellControl, float]:
    """(cell control, dt) of stage ``k`` of ``case`` as a run uses them: the stage's dt or the case's, the
    rate bound of cell.max_strain_rate ("auto": :func:`auto_max_strain_rate` at that dt)."""
    stage = case.stages[k]
    dt = stage.dt or case.simulation.dt
    bound = case.cell.max_strain_rate
    max_rate = auto_max_strain_rate(radius, dt) if bound == "auto" else float(bound)
    return CellControl.from_stage(stage, case.dim, cell_mass, max_rate), dt
