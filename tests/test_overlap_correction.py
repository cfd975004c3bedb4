"""The split-impulse position correction (solver.overlap_correction = "position", cdsim/core/correction.py):
an overlap deeper than the pull-back level (half the allowance) is removed by moving positions, and no velocity
changes; against the velocity pull-back, which leaves the separation velocity in the grains."""

import numpy as np
import pytest
from helpers import make_case, make_case3, stepper_for, two_disks, two_spheres

from cdsim.core.contact import PULL_BACK_FRACTION

DELTA = 1e-3   # overlap allowance as a fraction of the mean diameter (mean diameter 1 here: radii 0.4, 0.6)
PULL = PULL_BACK_FRACTION * DELTA   # where the pull-back (either correction) starts and what it aims at


def pair(dim, overlap, mode, mu=0.5):
    """Two grains of unequal size (radii 0.4 and 0.6, density 1) at rest, overlapping by `overlap`, along a
    direction that is no coordinate axis; the cell strain-controlled at rest."""
    sections = dict(contact={"friction": mu}, solver={"tolerance": 1e-12, "max_iterations": 1000,
                                                      "overlap_tolerance": DELTA, "overlap_correction": mode})
    n = np.array([3.0, 4.0, 12.0][:dim])
    n /= np.linalg.norm(n)
    x1 = np.full(dim, 4.0)
    x2 = x1 + (1.0 - overlap) * n
    if dim == 2:
        case, st = make_case(**sections), two_disks(x1, x2, [0, 0], [0, 0], r1=0.4, r2=0.6)
    else:
        case, st = make_case3(**sections), two_spheres(x1, x2, [0, 0, 0], [0, 0, 0], r1=0.4, r2=0.6)
    return case, st, n


def centres(st):
    return (st.h @ (st.s + st.image).T).T


@pytest.mark.parametrize("dim", [2, 3])
def test_position_correction_moves_positions_not_velocities(dim):
    overlap = 10 * DELTA
    case, st, n = pair(dim, overlap, "position")
    x0 = centres(st)
    rep = stepper_for(case, st).step(st)
    # no velocity at all: the correction left the grains at rest (the velocity pull-back does not: below)
    assert np.all(st.v == 0.0) and np.all(st.w == 0.0)
    assert rep.kinetic_energy == 0.0
    dx = centres(st) - x0
    gap = np.linalg.norm(centres(st)[1] - centres(st)[0]) - 1.0
    # the end gap is the pull-back level (first order in the correction; here to its square, 1e-5 of delta)
    assert gap == pytest.approx(-PULL, rel=1e-4)
    # along the normal, split by the inverse masses: the centre of mass does not move
    m = st.mass
    np.testing.assert_allclose(m[0] * dx[0] + m[1] * dx[1], 0.0, atol=1e-15)
    assert np.linalg.norm(np.cross(dx[1] - dx[0], n) if dim == 3 else
                          (dx[1] - dx[0])[0] * n[1] - (dx[1] - dx[0])[1] * n[0]) < 1e-14
    assert (dx[1] - dx[0]) @ n == pytest.approx(overlap - PULL, rel=1e-4)
    # the grains were at rest and pressed by nothing: the velocity problem's impulse is zero, so is the work
    # of the contact forces along the correction
    assert rep.energy.work_correction == 0.0


@pytest.mark.parametrize("dim", [2, 3])
def test_velocity_pull_back_leaves_kinetic_energy(dim):
    # the contrast the correction exists for: the same overlap removed by the contact law's velocity target
    overlap = 10 * DELTA
    case, st, n = pair(dim, overlap, "velocity")
    dt = case.simulation.dt
    rep = stepper_for(case, st).step(st)
    u_n = (st.v[1] - st.v[0]) @ n
    assert u_n == pytest.approx((overlap - PULL) / dt, rel=1e-9)
    m1, m2 = st.mass
    assert rep.kinetic_energy == pytest.approx(0.5 * m1 * m2 / (m1 + m2) * u_n ** 2, rel=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_overlap_within_allowance_untouched(dim):
    case, st, _ = pair(dim, 0.9 * PULL, "position")
    x0 = centres(st)
    stepper_for(case, st).step(st)
    np.testing.assert_array_equal(centres(st), x0)


def test_correction_work_is_booked_under_load():
    # two disks pressed together by an approach velocity (a perfectly inelastic impact within the step) while
    # overlapping beyond the allowance: the impact impulse P_n > 0 acts along the correction displacement,
    # and work_correction = P_n u'_n with u'_n = (overlap - pull-back level) / dt
    overlap = 10 * DELTA
    case, st, n = pair(2, overlap, "position", mu=0.0)
    dt = case.simulation.dt
    m1, m2 = st.mass
    u0 = -0.2
    st.v[0] = -m2 * u0 / (m1 + m2) * n
    st.v[1] = m1 * u0 / (m1 + m2) * n
    rep = stepper_for(case, st).step(st)
    pn = -u0 * m1 * m2 / (m1 + m2)           # the impulse that stops the approach (e_n = 0)
    np.testing.assert_allclose(st.v, 0.0, atol=1e-14)
    assert rep.energy.work_correction == pytest.approx(pn * (overlap - PULL) / dt, rel=1e-6)


def test_chain_of_overlaps_converges():
    # a row of five disks, each pair overlapping by 20 delta, at rest: after one step every gap is at the
    # pull-back level (to the correction's tolerance), the velocities are zero and the row's centre of mass is fixed
    from cdsim.initial import state_from_arrays

    r = 0.5
    x = np.array([[2.0 + k * (2 * r - 20 * DELTA), 5.0] for k in range(5)])
    st = state_from_arrays(x, [r] * 5, np.diag([20.0, 10.0]), 1.0)
    case = make_case(particles={"count": 5, "density": 1.0, "radius": {"distribution": "mono", "value": r}},
                     cell={"h": [[20.0, 0.0], [0.0, 10.0]]},
                     solver={"tolerance": 1e-12, "max_iterations": 5000, "overlap_tolerance": DELTA,
                             "overlap_correction": "position"})
    c0 = centres(st).mean(0)
    stepper_for(case, st).step(st)
    c = centres(st)
    gaps = np.linalg.norm(np.diff(c, axis=0), axis=1) - 2 * r
    # Gauss-Seidel on a chain converges slowest: the correction's residual of 1e-4 leaves each gap within
    # 1 % of the pull-back level of it (0.03 % of the 19.5 delta removed)
    np.testing.assert_allclose(gaps, -PULL, rtol=1e-2)
    assert np.all(st.v == 0.0)
    np.testing.assert_allclose(c.mean(0), c0, atol=1e-13)


def test_pull_back_energy_is_booked_not_negative_dissipation(packed_state, tmp_path):
    # a jammed packing held at its pressure with the old default (change rule at 1e-3 without the reduction
    # condition, pull-back at 1e-3 <d>): the pull-back fires at many steps (docs/solver.md, "At rest"). Its work
    # is booked as work_correction,
    # so the inelastic dissipation never decreases (it did before: the pull-back's energy appeared as
    # negative increments) and the energy balance closes with the correction's work on the input side.
    import pandas as pd
    from helpers import assert_energy_closes, case_dict

    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    p0 = 1.0e4

    def hold(reduction, folder):
        d = case_dict(simulation={"dimension": 2, "dt": 2e-4, "seed": 7}, contact={"friction": 0.3},
                      solver={"tolerance": 1e-3, "criterion": "quad", "max_iterations": 1000,
                              "reduction": reduction},
                      output={"log_every": 1})
        d["particles"] = {"from": str(packed_state[2] / "checkpoint.h5")}
        d["cell"] = {}
        d["stages"] = [{"name": "hold", "until": {"steps": 400},
                        "control": {"xx": {"stress": p0}, "yy": {"stress": p0}, "xy": {"stress": 0.0}}}]
        case = case_from_dict(d)
        res = run_case(case, folder)
        assert res.exit_code == 0, res.message
        return case, pd.read_csv(folder / "log.csv")

    # the present default (reduction "auto": 0.1 in this stage, which imposes no motion) keeps the packing at
    # rest: the pull-back never fires (measured: work_correction 0 over the 400 steps), so it creates no energy
    _, log_auto = hold("auto", tmp_path / "auto")
    assert log_auto["work_correction"].iloc[-1] == 0.0
    assert abs(log_auto["packing_fraction"].iloc[-1] - log_auto["packing_fraction"].iloc[0]) < 1e-4
    # the old default (the change rule alone, reduction 0) creeps, and its pull-back fires at many steps
    case, log = hold(0.0, tmp_path / "run")
    assert log["work_correction"].iloc[-1] > 0.0           # the pull-back did fire
    inc = np.diff(np.r_[0.0, log["dissipation_inelastic"].to_numpy()])
    turnover = abs(log["work_stress"].iloc[-1]) + log["dissipation_inelastic"].iloc[-1]
    # what is left is the solver's tolerance (P_n u_n = P_n c_n only to it): the negative increments sum to
    # 1.1e-3 of the turnover here (3.5 % of the steps); booked as before, as dissipation, the pull-back's
    # work made them 5.2e-2 (47 % of the steps), and work_correction is 45 % of the turnover
    assert inc[inc < 0].sum() >= -5e-3 * turnover, (inc[inc < 0].sum(), turnover)
    assert np.all(np.diff(log["work_correction"].to_numpy()) >= 0.0)
    assert_energy_closes(log, case, packed_state[1])


def test_converged_solve_keeps_overlaps_within_the_allowance():
    """The allowance is a bound of a converged solve: a row of touching disks hit at one end (e_n = 0) with a
    loose stopping rule (change rule at 0.3) stops after a few sweeps, while the impact has not yet reached the
    far end, leaving the last contacts closing by far more than the allowance within the step (the reduction
    condition off: in this fixed cell its "auto" would take 0.1 and sweep on by itself). With the bound
    the solve sweeps on until no end-of-step overlap passes it; without it (the bound off) the same step ends
    deeper than the allowance, so the check below can fail."""
    from cdsim.initial import state_from_arrays

    r = 0.5
    n = 12
    dt = 1e-2

    def run(bound_on):
        x = np.array([[1.0 + 2 * r * k, 5.0] for k in range(n)])
        v = np.zeros((n, 2))
        v[0, 0] = 5.0   # 5 m/s x 1e-2 s = 5e-2 d closing within the step: 50 x the allowance
        st = state_from_arrays(x, [r] * n, np.diag([40.0, 10.0]), 1.0, velocities=v)
        case = make_case(particles={"count": n, "density": 1.0, "radius": {"distribution": "mono", "value": r}},
                         cell={"h": [[40.0, 0.0], [0.0, 10.0]]}, contact={"friction": 0.0},
                         simulation={"dimension": 2, "dt": dt, "seed": 1},
                         solver={"tolerance": 0.3, "criterion": "quad", "max_iterations": 5000,
                                 "overlap_tolerance": DELTA, "reduction": 0.0})
        stp = stepper_for(case, st)
        if not bound_on:
            stp.overlap_bound = np.inf
        rep = stp.step(st)
        return rep

    rep = run(True)
    assert rep.converged
    assert rep.max_overlap <= DELTA * 2 * r
    loose = run(False)
    assert loose.max_overlap > DELTA * 2 * r
    assert rep.iterations > loose.iterations
