"""The flow stopping rule (solver.criterion = "flow", cdsim/step.py flow_bound): the residual velocity a solve
leaves is a fraction `tolerance` of the flow's speed, and at rest of the equilibrium threshold's speed."""

import math

import numpy as np
import pytest

from cdsim.state import Contacts
from cdsim.step import FLOW_REST_KINETIC, flow_bound


def contacts_2d(pn, gap, r, wn):
    C = Contacts.allocate(2, len(pn), False)
    C.P[:, 0] = pn
    C.gap[:] = gap
    C.ri[:] = r
    C.rj[:] = r
    C.wn[:] = wn
    return C


@pytest.mark.parametrize("regime", ["fluctuation", "strain", "rest"])
def test_flow_bound_takes_the_fastest_speed(regime):
    # two contacts of equal disks (r = 1 mm), touching, each carrying P_n = 2e-6 N s over dt = 1e-4 s:
    # the warm-start pressure is sum P_n (2r) / (d V dt)
    r, dt, V, d_mean = 1e-3, 1e-4, 1e-4, 2e-3
    pn = np.array([2e-6, 2e-6])
    wn = np.array([3e-3, 5e-3])
    C = contacts_2d(pn, 0.0, r, wn)
    mass = np.full(10, 8e-3)
    p_warm = pn.sum() * 2 * r / (2 * V * dt)
    v_rest = math.sqrt(2 * FLOW_REST_KINETIC * p_warm * d_mean ** 2 / 8e-3)
    ke = {"fluctuation": 0.5 * mass.sum() * (10 * v_rest) ** 2, "strain": 0.0, "rest": 0.0}[regime]
    L = np.zeros((2, 2))
    if regime == "strain":
        L[0, 1] = 7.0 * v_rest / d_mean        # |L| <d> = 7 v_rest
    expect = {"fluctuation": 10 * v_rest, "strain": 7 * v_rest, "rest": v_rest}[regime]
    got = flow_bound(0.01, 2, C, ke, mass, L, d_mean, V, dt)
    assert got == pytest.approx(0.01 * expect, rel=1e-12)


def test_flow_bound_without_contacts_is_zero():
    C = contacts_2d(np.zeros(3), 0.0, 1e-3, np.ones(3))
    assert flow_bound(0.01, 0, C, 1.0, np.ones(4), np.eye(2), 2e-3, 1.0, 1e-4) == 0.0


@pytest.mark.parametrize("acceleration", ["none", "anderson"])
def test_each_step_stops_on_its_bound(packed_state, acceleration):
    # a jammed packing sheared at constant sigma_yy with the flow rule: every converged solve has an rms
    # residual velocity (recomputed from the bodies) at or below the step's bound, and the bound follows
    # the imposed shear rate: 10x the rate, 10x the bound once the strain speed dominates. With Anderson
    # acceleration too (the rule is checked on the swept iterate, before any extrapolation)
    from helpers import case_dict

    from cdsim.config import case_from_dict
    from cdsim.control import stage_control
    from cdsim.core.contact import DIM, velocity_residual_rms
    from cdsim.io.checkpoint import load_state
    from cdsim.step import Stepper

    bounds = {}
    for rate in (1.0, 10.0):
        d = case_dict(simulation={"dimension": 2, "dt": 1e-4, "seed": 7}, contact={"friction": 0.3},
                      solver={"tolerance": 1e-2, "criterion": "flow", "max_iterations": 20000,
                              "acceleration": acceleration})
        d["particles"] = {"from": str(packed_state[2] / "checkpoint.h5")}
        d["cell"] = {}
        d["stages"] = [{"until": {"steps": 20}, "control": {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4},
                                                             "xy": {"strain_rate": rate}}}]
        case = case_from_dict(d)
        st, _ = load_state(packed_state[2] / "checkpoint.h5")
        stp = Stepper(case, st)
        stp.set_stage(*stage_control(case, 0, st.radius, st.cell_mass))
        b = []
        for _ in range(20):
            rep = stp.step(st)
            assert rep.converged
            C, n = stp.contacts, rep.n_active
            rms = velocity_residual_rms(DIM[2], n, C, stp.mu, st.v, st.w, st.hdot)
            assert rms <= stp.step_tolerance * (1 + 1e-9)
            b.append(stp.step_tolerance)
        bounds[rate] = np.median(b[10:])
    assert bounds[10.0] / bounds[1.0] == pytest.approx(10.0, rel=0.2)


def test_flow_rule_resume_is_bitwise(tmp_path):
    # the bound comes from the state alone (warm start, velocities, cell rate): an interrupted and resumed run
    # equals the uninterrupted one bit for bit
    from test_faults import assert_interrupted_run_resumes_bitwise, fault_case_dict

    d = fault_case_dict(solver={"tolerance": 1e-2, "criterion": "flow", "max_iterations": 200})
    assert_interrupted_run_resumes_bitwise(d, tmp_path, 517)


@pytest.mark.parametrize("solver, friction", [({"criterion": "flow", "tolerance": 1e-4}, 0.3), ({}, 0.3), ({}, 0.0)],
                         ids=["flow1e-4", "default", "default-frictionless"])
def test_packing_at_rest_stays_at_rest(tmp_path, solver, friction):
    # the rest test: a packing (100 disks, mu = 0.3) compressed by stress control at dt = 0.2 t_i comes
    # to rest (the equilibrium rule), then 10^4 steps at dt = 0.5 t_i (t_i = <d> sqrt(rho / p)) keep every
    # logged kinetic energy below the equilibrium threshold and the packing fraction within 1e-4. The flow rule
    # at 1e-4: this scene passes on seven seeds of seven (scripts/rest_seeds.py, docs/solver.md "At rest": max
    # drift 4-8e-5, kinetic energy at most 0.85 of the threshold); at 1e-3 on four (three drift by 1.4e-4 to
    # 2.3e-3), at 1e-2 on five, at 0.1 on one, under the default change rule on none (kinetic energy 7-40x the
    # threshold, drift 8e-3 to 2.3e-2). It was 1e-3 here until that seed study (the earlier claim of seven of
    # seven at 1e-3 came from another protocol and older code). The default, the change rule with the reduction
    # condition "auto" (0.1 in these two stages, which impose no motion: solver.reduction, tests/test_reduction.py),
    # passes on seven of seven too (largest drift 7.1e-5, kinetic energy at most 0.17 of the threshold) at 72 sweeps
    # per step in the compression against the flow rule's 968. Frictionless, the default takes the condition at
    # 0.03 (AUTO_REDUCTION_FRICTIONLESS: at 0.1 frictionless holds crept): seed 5 at rest after 132 compression
    # steps, kinetic energy at most 0.12 of the threshold, drift 6.6e-5, at 710 and 352 sweeps per step; the
    # change rule alone never met the equilibrium rule (3000 steps), at 0.1 the hold failed (KE 17x, 3.8e-4).
    import pandas as pd
    from helpers import load_script

    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    # the scene is the one scripts/rest_seeds.py runs over seeds: one builder for both
    rs = load_script("rest_seeds")
    p0, d_mean = rs.P0, rs.D_MEAN
    case = case_from_dict(rs.rest_test_case(5, solver, friction))
    res = run_case(case, tmp_path / "run")
    assert res.exit_code == 0, res.message
    log = pd.read_csv(tmp_path / "run" / "log.csv")
    comp = log[log["stage_index"] == 0]
    assert "stage_end:equilibrium" in comp["event"].iloc[-1]
    hold = log[log["stage_index"] == 1]
    assert hold["step"].iloc[-1] - comp["step"].iloc[-1] == 10000
    threshold = 1e-6 * p0 * d_mean ** 2
    ke = hold["translational_energy"] / 100
    assert ke.max() < threshold, ke.max() / threshold
    phi = hold["packing_fraction"]
    assert abs(phi - comp["packing_fraction"].iloc[-1]).max() < 1e-4
