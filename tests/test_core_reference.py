"""The d-specialised Gauss-Seidel sweeps (cdsim/core/sweep.py) against the generic reference sweep
(contact.sweep_reference, any d), on problems captured from real steps: 2D and 3D, frictional and frictionless,
with and without the cell as a body of the sweep. Both evaluate the same expressions in the same order, so they
agree bit for bit; a difference means one of them has drifted from the other."""

import copy
import types

import numpy as np
import pytest
from helpers import stepper_for

from cdsim import phases
from cdsim.config import case_from_dict


class Capture(types.SimpleNamespace):
    """A backend that forwards every phase to cdsim.phases and keeps a copy of each solve's inputs."""

    def __init__(self):
        super().__init__(**{k: getattr(phases, k) for k in dir(phases) if not k.startswith("_")})
        self.problems = []

        def solve(n, C, v, w, inv_m, inv_I, cell, mu, *args, **kw):
            self.problems.append(copy.deepcopy((n, C, v, w, inv_m, inv_I, cell, mu, args, kw)))
            return phases.solve(n, C, v, w, inv_m, inv_I, cell, mu, *args, **kw)

        self.solve = solve


def captured(packed, controls, mu, steps=2):
    base, st0, _ = packed
    d = base.model_dump(mode="json", by_alias=True)
    d["particles"] = {"from": "unused.h5"}
    d["cell"] = {}
    d["contact"]["friction"] = mu
    d["solver"] = {"tolerance": 1e-4, "max_iterations": 300}
    d["stages"] = [{"until": {"steps": steps}, "control": controls}]
    case = case_from_dict(d)
    st = copy.deepcopy(st0)
    stp = stepper_for(case, st, cell_mass=st0.cell_mass)
    cap = Capture()
    stp.backend = cap
    for _ in range(steps):
        stp.step(st)
    return cap.problems


CONTROLS = {
    2: {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4}, "xy": {"strain_rate": 1.0}},
    3: {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "zz": {"strain_rate": -0.5},
        "xy": {"strain_rate": 1.0}, "xz": {"stress": 0.0}, "yz": {"strain_rate": 0.0}},
}
STRAIN_ONLY = {
    2: {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": -0.2}, "xy": {"strain_rate": 1.0}},
    3: {c: {"strain_rate": 0.0 if c != "xy" else 1.0} for c in ("xx", "yy", "zz", "xy", "xz", "yz")},
}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("mu", [0.0, 0.5])
@pytest.mark.parametrize("cell", ["stress", "strain"])
def test_specialised_sweep_equals_reference(dim, mu, cell, packed_state, packed3d):
    packed = packed_state if dim == 2 else packed3d
    probs = captured(packed, (CONTROLS if cell == "stress" else STRAIN_ONLY)[dim], mu)
    assert probs
    for n, C, v, w, inv_m, inv_I, body, mu_, args, kw in probs:
        assert n > 50
        assert (body.comps.shape[0] > 0) == (cell == "stress")
        out = []
        for kernel in (None, 0):
            Cq, vq, wq, bq = copy.deepcopy((C, v, w, body))
            res = phases.solve(n, Cq, vq, wq, inv_m, inv_I, bq, mu_, *args, **{**kw, "kernel": kernel})
            out.append((res, Cq, vq, wq, bq))
        (ra, Ca, va, wa, ba), (rb, Cb, vb, wb, bb) = out
        assert ra[0] > 1 and ra == rb
        np.testing.assert_array_equal(Ca.P[:n], Cb.P[:n])
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba.hdot, bb.hdot)
        if mu == 0.0:
            # the normal-only sweep: no tangential impulse, rotations untouched
            assert not np.any(Ca.P[:n, 1:])
            np.testing.assert_array_equal(wa, w)
