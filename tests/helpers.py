"""Small builders shared by the physics tests: cases as dicts, states from arrays, a stepping loop."""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

import numpy as np

from cdsim.config import Bidisperse, Lognormal, Mono, Uniform, case_from_dict
from cdsim.control import CellControl
from cdsim.initial import state_from_arrays
from cdsim.state import CellBody, Contacts
from cdsim.step import Stepper

#: the radius distributions of the case format, as the generator tests use them (2D and 3D)
MODELS = {
    "mono": Mono(distribution="mono", value=1.0),
    "uniform": Uniform(distribution="uniform", min=0.8, max=1.2),
    "bidisperse": Bidisperse(distribution="bidisperse", small=1.0, large=1.4, large_fraction=0.4),
    "lognormal": Lognormal(distribution="lognormal", median=1.0, sigma=0.25, min=0.6, max=1.8),
}

STRAIN0 = {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": 0.0}}


def case_dict(**sections) -> dict:
    """A valid 2D case (two mono disks, strain-controlled at rest) with sections replaced/merged."""
    base = {
        "simulation": {"dimension": 2, "dt": 1e-3, "seed": 1},
        "particles": {"count": 2, "density": 1.0, "radius": {"distribution": "mono", "value": 0.5}},
        "contact": {"friction": 0.0, "restitution_normal": 0.0, "restitution_tangential": 0.0},
        "cell": {"h": [[10.0, 0.0], [0.0, 10.0]]},
        "solver": {"tolerance": 1e-10, "max_iterations": 10000},
        "stages": [{"until": {"steps": 1}, "control": copy.deepcopy(STRAIN0)}],
    }
    for k, v in sections.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v
    return base


def from_packed(packed, stages, dim=2, seed=7, **sections):
    """A case that starts from a session's jammed packing (its checkpoint, conftest.py), with new stages."""
    _, _, run_dir = packed
    sections = {"output": {"log_every": 1}, **sections}
    d = case_dict(simulation={"dimension": dim, "dt": 1e-4, "seed": seed}, contact={"friction": 0.3},
                  solver={"tolerance": 1e-4, "max_iterations": 5000}, **sections)
    d["particles"] = {"from": str(run_dir / "checkpoint.h5")}
    d["cell"] = {}
    d["stages"] = stages
    return case_from_dict(d)


def make_case(**sections):
    return case_from_dict(case_dict(**sections))


STRAIN0_3D = {c: {"strain_rate": 0.0} for c in ("xx", "yy", "zz", "xy", "xz", "yz")}


def make_case3(**sections):
    """A valid 3D case (two mono spheres in a 10^3 cube, strain-controlled at rest) with sections merged."""
    base = case_dict(simulation={"dimension": 3}, cell={"h": (10.0 * np.eye(3)).tolist()},
                     stages=[{"until": {"steps": 1}, "control": copy.deepcopy(STRAIN0_3D)}])
    for k, v in sections.items():
        base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return case_from_dict(base)


def two_spheres(x1, x2, v1, v2, r1=0.5, r2=0.5, L=10.0, density=1.0, w=None):
    return state_from_arrays(np.array([x1, x2], float), [r1, r2], np.diag([L, L, L]), density,
                             velocities=np.array([v1, v2], float), angular_velocities=w)


def stepper_for(case, st, stage: int = 0, cell_mass: float | None = None, max_rate: float = 1e12):
    stp = Stepper(case, st)
    mass = cell_mass if cell_mass is not None else (st.cell_mass or 1.0)
    dt = case.stages[stage].dt or case.simulation.dt
    stp.set_stage(CellControl.from_stage(case.stages[stage], case.dim, mass, max_rate), dt)
    return stp


def two_disks(x1, x2, v1, v2, r1=0.5, r2=0.5, L=10.0, density=1.0, w=None):
    return state_from_arrays(np.array([x1, x2], float), [r1, r2], np.diag([L, L]), density,
                             velocities=np.array([v1, v2], float), angular_velocities=w)


def momentum(st):
    return (st.mass[:, None] * st.v).sum(0)


def energy_total(st):
    return float(0.5 * (st.mass * (st.v ** 2).sum(1)).sum() + 0.5 * (st.inertia * (st.w ** 2).sum(1)).sum())


def empty_cell(dim: int) -> CellBody:
    """A cell that is no body of the sweep (every component strain-controlled, at rest)."""
    z = np.zeros((dim, dim))
    return CellBody(z.copy(), z.copy(), np.full((dim, dim), np.inf), np.zeros((0, 2), np.int64), z.copy(), 0.0)


def hand_contacts(ci, cj, normals, ri, rj, inv_m, inv_I, targets=None, tangents=None) -> Contacts:
    """Contacts built by hand (no cell coupling, ds = 0): frames from the normals (tangent z x n in 2D; in 3D
    the given t1 or the deterministic one of the narrow phase), exact local W from the masses."""
    from cdsim.core.contact import DIM, set_frame

    normals = np.atleast_2d(np.asarray(normals, float))
    k, d = normals.shape
    C = Contacts.allocate(d, k, False)
    C.i[:] = ci
    C.j[:] = cj
    C.ri[:] = ri
    C.rj[:] = rj
    for c in range(k):
        prev = np.zeros(d) if tangents is None else np.asarray(tangents[c], float)
        set_frame(DIM[d], C.frame, c, normals[c], 1.0, prev)
        i, j = C.i[c], C.j[c]
        wnn = inv_m[i] + inv_m[j]
        C.wn[c] = 1.0 / wnn
        C.wt[c] = 1.0 / (wnn + C.ri[c] ** 2 * inv_I[i] + C.rj[c] ** 2 * inv_I[j])
    if targets is not None:
        C.target[:] = targets
    return C


def solve_hand(C: Contacts, v, w, inv_m, inv_I, mu, tol=1e-14, max_it=100, use_max=False, kernel=None):
    from cdsim import phases

    n = C.i.shape[0]
    return phases.solve(n, C, v, w, np.asarray(inv_m, float), np.asarray(inv_I, float), empty_cell(v.shape[1]), mu,
                        tol, 1, max_it, use_max, kernel=kernel)


def assert_energy_closes(log, case, s0, rel=2e-3):
    """Over every stage of a run's log: work of the imposed stresses and strain rates = change of kinetic
    energy (grains and cell) + frictional + inelastic dissipation + the numerical damping of the implicit cell
    update, within rel of the energy turnover (O(dt^2) terms of the explicit kinetic moment and of the SLLOD
    frame term remain: cdsim/control.py). s0: the starting state (its kinetic energies and cell rates)."""
    from cdsim.config import COMPONENTS, component_index

    comps = COMPONENTS[case.dim]
    m_h = s0.cell_mass
    for stage, g in log.groupby("stage_index"):
        end = g.iloc[-1]
        work = end["work_stress"] + end["work_strain"]
        if case.solver.overlap_correction == "velocity":
            # the pull-back's work is energy given to the grains (its correction is a velocity); the
            # position correction's work_correction is outside the balance (it moves no velocity)
            work += end["work_correction"]
        diss = end["dissipation_friction"] + end["dissipation_inelastic"] + end["dissipation_cell"]
        stress_comps = [c for c, v in case.stages[stage].control.items() if hasattr(v, "stress")]
        # kinetic energies at the stage start: grains (translation + rotation) and the cell's
        # stress-controlled components, from the starting state or the last row of the previous stage
        if stage == 0:
            ke0 = 0.5 * float((s0.mass * (s0.v ** 2).sum(1)).sum() + (s0.inertia * (s0.w ** 2).sum(1)).sum())
            hd = {c: s0.hdot[component_index(c)] for c in comps}
        else:
            prev = log[log["stage_index"] == stage - 1].iloc[-1]
            ke0 = prev["kinetic_energy"]
            hd = {c: prev[f"strain_rate_{c}"] * prev[f"h_{c[1]}{c[1]}"] for c in comps}
        kc0 = 0.5 * m_h * sum(hd[c] ** 2 for c in stress_comps)
        dke = end["kinetic_energy"] + end["cell_kinetic_energy"] - ke0 - kc0
        assert abs(work) > 0
        assert diss >= 0
        err = abs(work - (dke + diss))
        assert err <= rel * (abs(work) + diss), (stage, work, dke, diss, err)


SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str):
    """The module of scripts/<name>.py (the scripts are not a package), loaded once and registered in sys.modules
    (so that its dataclasses and pickles resolve)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
