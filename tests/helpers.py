"""Small builders shared by the physics tests: cases as dicts, states from arrays, a stepping loop."""

from __future__ import annotations

import copy

import numpy as np

from cdsim.config import case_from_dict
from cdsim.control import CellControl
from cdsim.initial import state_from_arrays
from cdsim.step import Stepper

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


def make_case(**sections):
    return case_from_dict(case_dict(**sections))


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
    return float(0.5 * (st.mass * (st.v ** 2).sum(1)).sum() + 0.5 * (st.inertia * st.w ** 2).sum())
