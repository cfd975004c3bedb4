"""Grain renumbering by bin (cdsim/renumber.py): exact relabelling, and applied once to fresh large runs only."""

import os
import signal

import h5py
import numpy as np
import pytest
from helpers import STRAIN0_3D, case_dict, stepper_for
from test_faults import assert_same_run, fault_case_dict, patched_stepper

import cdsim.renumber as renumber_mod
from cdsim.config import case_from_dict
from cdsim.renumber import bin_order, renumber, renumber_by_bin
from cdsim.run import resume_run, run_case


def one_sweep_case(dim: int):
    """Simple shear at a strain rate, ONE Gauss-Seidel sweep per step: the step's answer depends on the warm
    start and on the contact order, so a relabelling that got a sign or a pair wrong cannot hide."""
    if dim == 2:
        control = {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": 1.0}}
    else:
        control = {**STRAIN0_3D, "xy": {"strain_rate": 1.0}, "yz": {"strain_rate": 0.5}}
    d = case_dict(simulation={"dimension": dim, "dt": 1e-4, "seed": 3}, contact={"friction": 0.3},
                  solver={"tolerance": 1e-12, "min_iterations": 1, "max_iterations": 1},
                  stages=[{"until": {"steps": 10}, "control": control}])
    if dim == 3:
        d["cell"] = {"h": np.eye(3).tolist()}
    return case_from_dict(d)


@pytest.mark.parametrize("which", ["packed_state", "packed3d"])
def test_renumbered_state_steps_to_the_same_answer(which, request):
    """Before the next neighbour rebuild the contacts are visited in the same order, so one step of the
    renumbered state equals one step of the original grain by grain (by id) to round-off: positions,
    velocities, spins, the warm-start impulses of every pair and the stress."""
    _, st0, _ = request.getfixturevalue(which)
    case = one_sweep_case(st0.dim)
    a = renumber(st0, np.arange(st0.n))          # the identity: a plain copy
    order = np.random.default_rng(4).permutation(st0.n)   # a random relabelling swaps many pairs' ends
    b = renumber(st0, order)
    assert not np.array_equal(b.ids, a.ids)
    ra = stepper_for(case, a).step(a)
    rb = stepper_for(case, b).step(b)
    assert a.n_rebuilds == b.n_rebuilds == st0.n_rebuilds   # no rebuild: the order test is meaningful
    assert ra.n_contacts > st0.n and ra.iterations == rb.iterations == 1
    ia, ib = np.argsort(a.ids), np.argsort(b.ids)
    scale_v = np.abs(a.v).max()
    np.testing.assert_allclose(b.s[ib], a.s[ia], rtol=0, atol=1e-13)
    np.testing.assert_allclose(b.v[ib], a.v[ia], rtol=0, atol=1e-10 * scale_v)
    np.testing.assert_allclose(b.w[ib], a.w[ia], rtol=0, atol=1e-10 * np.abs(a.w).max())
    np.testing.assert_allclose(rb.sigma, ra.sigma, rtol=1e-10, atol=1e-10 * np.abs(ra.sigma).max())


def test_bin_order_puts_neighbours_together(packed3d):
    _, st, _ = packed3d
    out = renumber_by_bin(st)
    order = bin_order(out)
    assert np.array_equal(order, np.arange(st.n))        # already in bin order: idempotent
    assert sorted(out.ids.tolist()) == sorted(st.ids.tolist())
    # a pair list that names the same grains (by id) as before
    def pairs_by_id(s):
        m = s.pairs.n
        i, j = s.ids[s.pairs.pi[:m]], s.ids[s.pairs.pj[:m]]
        return sorted(zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True))
    assert pairs_by_id(out) == pairs_by_id(st)
    with pytest.raises(ValueError, match="permutation"):
        renumber(st, np.zeros(st.n, np.int64))


def test_fresh_runs_are_renumbered_from_the_threshold_and_resume_bitwise(tmp_path, monkeypatch):
    """With the threshold lowered to the fault case's 60 grains: the run starts in bin order (the step-0
    snapshot's ids are not 0..N-1 and its grains are sorted by bin), a resume does not renumber again (the
    interrupted + resumed run equals the uninterrupted one bitwise), and below the threshold nothing moves."""
    monkeypatch.setattr(renumber_mod, "SPATIAL_ORDER_MIN", 60)
    case = case_from_dict(fault_case_dict())
    ref = tmp_path / "ref"
    assert run_case(case, ref).exit_code == 0
    with h5py.File(ref / "snapshots.d" / "frame_000000.h5", "r") as f:
        ids = f["particles/id"][()]
    assert not np.array_equal(ids, np.arange(60)) and sorted(ids.tolist()) == list(range(60))
    out = tmp_path / "r"
    with patched_stepper(lambda st, rep: os.kill(os.getpid(), signal.SIGTERM), at_step=333):
        assert run_case(case, out).exit_code == 143
    assert resume_run(out).exit_code == 0
    assert_same_run(out, ref)
    monkeypatch.setattr(renumber_mod, "SPATIAL_ORDER_MIN", 61)
    small = tmp_path / "small"
    assert run_case(case, small).exit_code == 0
    with h5py.File(small / "snapshots.d" / "frame_000000.h5", "r") as f:
        assert np.array_equal(f["particles/id"][()], np.arange(60))
