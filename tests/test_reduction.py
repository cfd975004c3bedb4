"""The reduction condition (solver.reduction, cdsim/core/sweep.py solve): a Gauss-Seidel solve that meets its
stopping rule stops only once its residual velocity is at most `reduction` x the warm start's, or within the flow
rule's bound at REDUCTION_FLOOR_FLOW; and why it exists: without it, the error of a warm-started solve of a
packing at rest grows from step to step (docs/solver.md, "The reduction condition")."""

import types

import numpy as np
import pytest

from cdsim import phases as cpu_phases
from cdsim.core.contact import DIM, velocity_residual_rms


class RecordingBackend(types.ModuleType):
    """cdsim.phases with its solve wrapped: the residual velocity of the warm-started iterate (before the first
    sweep), the floor and the reduction each solve received, and the iterations it took."""

    def __init__(self):
        super().__init__("recording_phases")
        self.__dict__.update({k: getattr(cpu_phases, k) for k in dir(cpu_phases)
                              if not k.startswith("__") and k != "solve"})
        self.records = []
        self.res_prev = []

    def solve(self, n, C, v, w, inv_m, inv_I, cell, mu, tol, min_it, max_it, *args, **kwargs):
        r0 = velocity_residual_rms(DIM[v.shape[1]], n, C, mu, v, w, cell.hdot) if n else 0.0
        out = cpu_phases.solve(n, C, v, w, inv_m, inv_I, cell, mu, tol, min_it, max_it, *args, **kwargs)
        self.records.append((r0, kwargs.get("reduction", 0.0), kwargs.get("res_floor", 0.0), out[0], max_it))
        self.res_prev.append(kwargs.get("res_prev", np.inf))
        return out


def stepper_on(packed, solver, control, dt, dim=2, backend=None):
    """A Stepper on the packing of a conftest fixture (packed_state, packed3d), one stage under control at dt:
    (Stepper, state)."""
    from helpers import case_dict

    from cdsim.config import case_from_dict
    from cdsim.control import stage_control
    from cdsim.io.checkpoint import load_state
    from cdsim.step import Stepper

    d = case_dict(simulation={"dimension": dim, "dt": dt, "seed": 7}, contact={"friction": 0.3}, solver=solver)
    d["particles"] = {"from": str(packed[2] / "checkpoint.h5")}
    d["cell"] = {}
    d["stages"] = [{"until": {"steps": 20}, "control": control}]
    case = case_from_dict(d)
    st, _ = load_state(packed[2] / "checkpoint.h5")
    stp = Stepper(case, st) if backend is None else Stepper(case, st, backend=backend)
    stp.set_stage(*stage_control(case, 0, st.radius, st.cell_mass))
    return stp, st


def sheared_stepper(packed, solver, backend=None, dim=2):
    """The packed_state (2D) or packed3d (3D) packing sheared in xy at constant sigma_yy, the other components
    held at zero rate: (Stepper, state)."""
    comps = ["xx", "yy", "xy"] if dim == 2 else ["xx", "yy", "zz", "xy", "xz", "yz"]
    control = {c: {"strain_rate": 0.0} for c in comps}
    control["yy"] = {"stress": 1e4}
    control["xy"] = {"strain_rate": 1.0}
    return stepper_on(packed, solver, control, 1e-4, dim, backend)


@pytest.mark.parametrize("dim, reduction, threads", [(2, 0.1, 1), (2, 0.02, 1), (2, 0.1, 2), (3, 0.1, 1)])
def test_each_solve_reduces_its_warm_start_residual(request, dim, reduction, threads):
    # a jammed packing sheared at constant sigma_yy under the change rule with the reduction condition: every
    # solve that stops before max_iterations leaves a residual velocity (recomputed from the bodies) of at most
    # max(reduction x the warm start's, the floor), and the floor is the flow rule's bound at 1e-4. In 2D and 3D,
    # serial and strip-parallel (two threads, the cell in the solve: each strip sweeps its own copy of the cell)
    from cdsim.step import REDUCTION_FLOOR_FLOW

    packed = request.getfixturevalue("packed_state" if dim == 2 else "packed3d")
    backend = RecordingBackend()
    stp, st = sheared_stepper(packed, {"tolerance": 1e-3, "reduction": reduction, "max_iterations": 20000,
                                       "threads": threads}, backend, dim)
    assert REDUCTION_FLOOR_FLOW == 1e-4
    n_reduced = 0
    for _ in range(20):
        rep = stp.step(st)
        r0, red, floor, iters, max_it = backend.records[-1]
        assert red == reduction
        assert floor > 0.0
        assert iters < max_it
        rms = velocity_residual_rms(DIM[dim], rep.n_active, stp.contacts, stp.mu, st.v, st.w, st.hdot)
        assert rms <= max(reduction * r0, floor) * (1 + 1e-9), (rms, r0, floor)
        n_reduced += rms > floor
    assert n_reduced > 0   # the reduction, not the floor, stopped some of these solves


def test_reduction_off_is_the_plain_rule(packed_state):
    # reduction = 0 (the default) changes nothing: the same steps bit for bit as a solve without the condition
    # (res_floor is then not even computed), and a tighter reduction costs sweeps
    stp0, st0 = sheared_stepper(packed_state, {"tolerance": 1e-3})
    stp1, st1 = sheared_stepper(packed_state, {"tolerance": 1e-3, "reduction": 0.0})
    stp2, st2 = sheared_stepper(packed_state, {"tolerance": 1e-3, "reduction": 0.02})
    it0 = it2 = 0
    for _ in range(10):
        a, b, c = stp0.step(st0), stp1.step(st1), stp2.step(st2)
        assert a.iterations == b.iterations
        it0 += a.iterations
        it2 += c.iterations
    assert np.array_equal(st0.v, st1.v) and np.array_equal(st0.s, st1.s)
    assert it2 > it0


def test_apgd_ignores_the_reduction():
    from cdsim.config import Solver
    from cdsim.step import Stepper

    sv = Solver(method="apgd", reduction=0.5)
    stp = Stepper.__new__(Stepper)
    stp.d_mean, stp.v_shape = 2e-3, (1, 2)
    stp.configure_solver(sv)
    assert stp.reduction == 0.0
    stp.configure_solver(Solver(reduction=0.5))
    assert stp.reduction == 0.5


def test_auto_reduction_follows_the_stage_drive():
    # solver.reduction = "auto" (the default): AUTO_REDUCTION (frictionless grains: AUTO_REDUCTION_FRICTIONLESS) in a
    # stage that imposes no motion (stress control,
    # strain rates 0: compressions, holds), 0 in a driven one (a nonzero strain rate, a wall at a nonzero imposed
    # velocity), whatever the stage before it; a number, the case's or the stage's, is taken as given
    from helpers import case_dict

    from cdsim.config import case_from_dict
    from cdsim.control import stage_control
    from cdsim.initial import initial_state
    from cdsim.step import AUTO_REDUCTION, AUTO_REDUCTION_FRICTIONLESS, Stepper
    from cdsim.walls import WallControl

    assert 0.0 < AUTO_REDUCTION_FRICTIONLESS < AUTO_REDUCTION < 1.0
    press = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
    shear = {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4}, "xy": {"strain_rate": 1.0}}
    held = {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": 0.0}}
    stages = [{"until": {"steps": 1}, "control": c} for c in (press, shear, held, shear)]
    stages[3]["solver"] = {"reduction": 0.05}

    def per_stage(solver, friction=0.3):
        case = case_from_dict(case_dict(solver=solver, stages=stages, contact={"friction": friction}))
        st = initial_state(case)
        stp = Stepper(case, st)
        if "reduction" not in solver:
            assert stp.reduction == 0.0   # "auto" before any stage: no stage to judge
        out = []
        for k in range(len(stages)):
            stp.set_stage(*stage_control(case, k, st.radius, st.cell_mass), solver=case.stage_solver(k))
            out.append(stp.reduction)
        return out

    assert per_stage({}) == [AUTO_REDUCTION, 0.0, AUTO_REDUCTION, 0.05]
    # frictionless grains: the smaller reduction (their residual grows 16-33x from one step's end to the next
    # warm start at rest, against ~2x with friction)
    assert per_stage({}, friction=0.0) == [AUTO_REDUCTION_FRICTIONLESS, 0.0, AUTO_REDUCTION_FRICTIONLESS, 0.05]
    assert per_stage({"reduction": 0.0}) == [0.0, 0.0, 0.0, 0.05]
    assert per_stage({"reduction": 0.2}) == [0.2, 0.2, 0.2, 0.05]
    assert per_stage({"method": "apgd"}) == [0.0, 0.0, 0.0, 0.0]    # apgd takes none (the stage's 0.05 too)
    # walls: a degree of freedom at a nonzero imposed velocity drives; stress-controlled ones and walls held at
    # velocity 0 do not
    stress = np.array([[False, False], [True, False]])
    assert not WallControl(stress, np.array([[0.0, 0.0], [1e4, 0.0]])).imposes_motion
    assert WallControl(stress, np.array([[0.0, 0.0], [1e4, 0.01]])).imposes_motion
    assert WallControl(stress, np.array([[0.0, -0.01], [1e4, 0.0]])).imposes_motion
    assert not WallControl(~stress, np.array([[5.0, 3.0], [0.0, 2.0]])).imposes_motion


def held_at_rest(packed_state, solver, steps):
    """The jammed packing of the packed_state fixture (compressed to a kinetic energy of 1e-8 p <d>^2 per grain)
    held under the same stress control at dt = 0.5 t_i: the step reports and the packing-fraction drift."""
    t_i = 2e-3 * np.sqrt(2600.0 / 1e4)
    control = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
    stp, st = stepper_on(packed_state, dict(solver, max_iterations=5000), control, 0.5 * t_i)
    phi0 = stp.packing_fraction(st)
    reps = [stp.step(st) for _ in range(steps)]
    return reps, stp.packing_fraction(st) - phi0


def test_the_error_at_rest_grows_from_step_to_step_without_the_condition(packed_state):
    # The mechanism the condition removes (docs/solver.md, "The reduction condition"). From a packing at rest
    # the change rule at 1e-3 stops after its two minimum sweeps (the warm start is that good), but the
    # velocity error a step leaves stays in the grains and the next warm start re-applies the impulse error that
    # made it: the residual doubles every step (measured: 1.5e-7, 2.7e-7, 4.9e-7, ... 1.8e-4 after 12 steps)
    # until it reaches the rule's own level, and the packing creeps (+4.8e-3 in 60 steps). With the condition at
    # 0.05 the residual stays at the floor's level (5-6e-8, one step at 7.7e-7 over 60 steps), phi within 1e-6.
    plain, drift_plain = held_at_rest(packed_state, {"tolerance": 1e-3, "reduction": 0.0}, 60)
    res = np.array([r.residual for r in plain])
    assert all(r.iterations == 2 for r in plain[:8])
    assert np.all(res[1:9] / res[:8] > 1.5)          # geometric growth, step after step
    assert res[10] > 100 * res[0]
    assert drift_plain > 1e-3
    held, drift_held = held_at_rest(packed_state, {"tolerance": 1e-3, "reduction": 0.05}, 60)
    res_held = np.array([r.residual for r in held])
    assert res_held.max() < 1e-5 < res[-30:].min()     # one spike of 13x the first step's, no growth:
    assert np.median(res_held[-30:]) < 2 * res_held[0]
    assert abs(drift_held) < 1e-5


def test_the_non_growth_clause(packed_state):
    # solver.non_growth = true adds the non-growth clause (sweep.solve res_prev) near rest: with "auto" a solve
    # stops only once its residual velocity is at most max(min(0.1 x the warm start's, the previous solve's end
    # residual), 0.03 x the warm start's, the floor); the Stepper keeps that end residual (SimState.res_prev, in
    # the checkpoint) and passes it on while the grains' kinetic energy is within NON_GROWTH_KINETIC x the rest
    # threshold. Off by default (res_prev inf), and a driven stage (no reduction) takes none.
    from cdsim.core.sweep import REDUCTION_MIN
    from cdsim.step import AUTO_REDUCTION, NON_GROWTH_KINETIC

    t_i = 2e-3 * np.sqrt(2600.0 / 1e4)
    control = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
    backend = RecordingBackend()
    stp, st = stepper_on(packed_state, {"tolerance": 1e-3, "max_iterations": 20000, "non_growth": True}, control,
                         0.5 * t_i, backend=backend)
    assert stp.reduction_adaptive and stp.reduction == AUTO_REDUCTION and REDUCTION_MIN == 0.03
    assert NON_GROWTH_KINETIC == 10.0
    prev = np.inf
    n_clause = 0
    for _ in range(30):
        assert st.res_prev == prev
        rep = stp.step(st)
        r0, red, floor, iters, max_it = backend.records[-1]
        passed = backend.res_prev[-1]
        # this packing is at rest (kinetic energy 1e-8 p <d>^2 per grain, the threshold's 1e-2): the clause holds
        # at every step, with the previous step's end residual
        assert passed == prev
        assert iters < max_it
        rms = velocity_residual_rms(DIM[2], rep.n_active, stp.contacts, stp.mu, st.v, st.w, st.hdot)
        assert st.res_prev == rms
        target = max(min(red * r0, prev), REDUCTION_MIN * r0, floor)
        assert rms <= target * (1 + 1e-9), (rms, r0, prev, floor)
        n_clause += prev < red * r0 and target > floor
        prev = rms
    assert n_clause > 0     # the clause, not the reduction alone, set some of these targets
    # agitated to 100x the rest threshold (random velocities): no clause while it flows, the end residual kept
    rng = np.random.default_rng(3)
    threshold = 1e-6 * 1e4 * (2e-3) ** 2
    kick = rng.normal(size=st.v.shape)
    ke = 0.5 * np.sum(st.mass[:, None] * kick ** 2) / st.n
    st.v[:] += kick * np.sqrt(100.0 * threshold / ke)
    stp.step(st)
    assert backend.res_prev[-1] == np.inf and np.isfinite(st.res_prev)
    plain, st_plain = stepper_on(packed_state, {"tolerance": 1e-3}, control, 0.5 * t_i)
    assert plain.reduction == AUTO_REDUCTION and not plain.reduction_adaptive
    plain.step(st_plain)
    assert st_plain.res_prev == np.inf
    sheared, st_sh = sheared_stepper(packed_state, {"tolerance": 1e-3, "non_growth": True})
    assert sheared.reduction == 0.0 and not sheared.reduction_adaptive
    sheared.step(st_sh)
    assert st_sh.res_prev == np.inf


def test_raising_the_time_step_at_rest_keeps_the_kinetic_energy_down(tmp_path):
    # 10^3 disks (mu = 0.5, the rest scene: scripts/rest_study.py, seed 5) compressed by stress control at
    # 0.2 t_i to the equilibrium rule, then held 150 steps at 0.5 t_i. Under the default ("auto": 0.1 in these
    # stages) the residual grows ~15x from one step's end to the next warm start once the time step is raised,
    # 0.1 x 15 > 1: it rises 1.5x per step, the kinetic energy reaches 18x the threshold and the packing
    # consolidates by 1.35e-3. With solver.non_growth the kinetic energy stays within 2x the threshold and the
    # consolidation is halved (+6.5e-4, in one rearrangement with two logged steps at max_iterations). Not "at
    # rest" yet: over seeds 5-8 and 1500 steps it consolidates by 0.8e-4 to 1.8e-3 (default: 5.3e-4 to 3.6e-3),
    # kinetic energy at most 0.2-3.9x the threshold (default: 8-18x); and the clause is not the default because
    # on the 100-disk rest test it passes five seeds of seven where the default passes seven (docs/solver.md,
    # "The non-growth clause").
    import pandas as pd
    from helpers import load_script

    from cdsim.config import case_from_dict
    from cdsim.run import run_case

    rs = load_script("rest_study")
    out = {}
    for name, solver in (("non_growth", {"non_growth": True}), ("default", {})):
        d = rs.case(2, 1000, 0.5, 5, solver, 3000, 150, tmp_path / name)
        case = case_from_dict(d)
        res = run_case(case, tmp_path / name / "run")
        assert res.exit_code == 0, res.message
        log = pd.read_csv(tmp_path / name / "run" / "log.csv")
        comp, hold = log[log["stage_index"] == 0], log[log["stage_index"] == 1]
        assert "stage_end:equilibrium" in comp["event"].iloc[-1]
        threshold = rs.KIN_TOL * rs.P0 * rs.D_MEAN ** 2 * 1000
        out[name] = (float((hold["packing_fraction"] - comp["packing_fraction"].iloc[-1]).abs().max()),
                     float(hold["translational_energy"].max() / threshold))
    assert out["default"][0] > 5e-4 and out["default"][1] > 3.0, out       # the mechanism
    assert out["non_growth"][1] < 4.0 and out["non_growth"][1] < out["default"][1] / 3, out
    assert out["non_growth"][0] < out["default"][0], out


def test_non_growth_resumes_bitwise_and_reads_older_checkpoints(tmp_path):
    # the clause's memory (SimState.res_prev) is in the checkpoint: the rest scene of the suite's rest test
    # (100 disks, compressed to equilibrium, then held at 0.5 t_i), interrupted in its hold where the clause acts,
    # resumes to the uninterrupted run bit for bit; a checkpoint without res_prev (written before it existed)
    # loads with the SimState default (inf: no clause for the first solve)
    import h5py
    from helpers import load_script
    from test_faults import assert_interrupted_run_resumes_bitwise

    from cdsim.io.checkpoint import load_state

    rs = load_script("rest_seeds")
    d = rs.rest_test_case(5, {"non_growth": True})
    d["stages"][1]["until"] = {"steps": 60}
    d["output"] = dict(d["output"], checkpoint_every=25)
    assert_interrupted_run_resumes_bitwise(d, tmp_path, 130)   # compression: 108 steps (seed 5)
    ck = tmp_path / "ref" / "checkpoint.h5"
    st, _ = load_state(ck)
    assert np.isfinite(st.res_prev) and st.res_prev > 0.0
    with h5py.File(ck, "a") as f:
        del f.attrs["res_prev"]
    st_old, _ = load_state(ck)
    assert st_old.res_prev == np.inf
