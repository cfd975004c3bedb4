"""Compile (or load from the numba cache) every kernel a run uses, on a tiny problem, and time it.

``cdsim warmup`` calls this once before a parallel batch, so that the workers load the cache instead of
all compiling at once (and racing on the cache files). A run calls it before its first step so that the
reported simulation time does not include compilation.

It compiles what a run of that dimension uses, and nothing more (a scene pays only for what it uses): the
solver's variants are chosen by argument types (cdsim/core/sweep.py, solve), so a 2D warmup compiles no 3D
sweep, no reference sweep and, with threads = 1, no parallel kernel (tests/test_jit_scope.py).
"""

from __future__ import annotations

import time

import numpy as np


def warmup(dim: int = 2, threads: int = 1, method: str = "nlgs", acceleration: str = "none") -> float:
    """Run a few steps of a 3-grain case (disks or spheres) with stress and with strain control. Returns
    seconds spent. threads: the run's solver.threads; > 1 also compiles the parallel paths the Stepper then
    takes (strip ordering and the block-parallel sweep under strain control, the parallel 2D detection), 1
    (the default) only the serial ones. method: the run's solver.method (apgd compiles cdsim/core/apgd.py,
    and no Gauss-Seidel solve). acceleration: the run's solver.acceleration (anderson compiles the Gauss-Seidel
    solve's signature with cdsim/core/anderson.py)."""
    t0 = time.perf_counter()
    from cdsim.config import COMPONENTS, case_from_dict
    from cdsim.control import CellControl
    from cdsim.initial import initial_state
    from cdsim.step import Stepper

    comps = COMPONENTS[dim]
    stress = {c: {"stress": 1.0 if c[0] == c[1] else 0.0} for c in comps}
    strain = {c: {"strain_rate": {"yy": -0.1, "xy": 0.1}.get(c, 0.0)} for c in comps}
    base = {
        "simulation": {"dimension": dim, "dt": 1e-3, "seed": 0},
        "particles": {"count": 3, "density": 1.0, "radius": {"distribution": "mono", "value": 0.1},
                      "velocity_rms": 0.5},
        # newton solves frictionless scenes only (config: a case with friction is refused)
        "contact": {"friction": 0.0 if method == "newton" else 0.3, "restitution_normal": 0.5},
        "cell": {"h": np.eye(dim).tolist()},
        "solver": {"threads": int(threads), "method": method, "acceleration": acceleration},
        "stages": [{"until": {"steps": 3}, "control": stress}, {"until": {"steps": 3}, "control": strain}],
    }
    case = case_from_dict(base)
    st = initial_state(case)
    stp = Stepper(case, st)
    for stage in case.stages:
        stp.set_stage(CellControl.from_stage(stage, dim, st.cell_mass, 1e3), 1e-3)
        for _ in range(3):
            stp.step(st)
    # the remap kernels, and the pair-shift update of a wrapped particle (the 3 grains do not cross the cell)
    from cdsim.core.integrate import remap_pair_shifts, remap_reduced, update_pair_shifts

    Ti = np.eye(dim, dtype=np.int64)
    wr = np.zeros((st.n, dim), np.int64)
    s = st.s.copy()
    remap_reduced(s, Ti, wr)
    sh = st.pairs.shift.copy()
    remap_pair_shifts(st.pairs.n, st.pairs.pi, st.pairs.pj, sh, Ti, wr)
    update_pair_shifts(st.pairs.n, st.pairs.pi, st.pairs.pj, sh, wr)
    return time.perf_counter() - t0
