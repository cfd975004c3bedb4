"""FCLIB export of the next step's frictional contact problem (``cdsim export-problem``; docs/fclib.md).

The file follows the HDF5 layout of the FCLIB C library (Acary et al., INRIA RT-0444; fclib.h of
github.com/FrictionalContactLibrary/fclib, whose reader is the reference), local formulation u = W r + q:

    /fclib_local/spacedim            int32 (1,)   2 or 3
    /fclib_local/W/{nzmax,m,n,nz}    int32 (1,)   nz = -1: compressed columns (CSC)
    /fclib_local/W/p                 int32 (n+1,) column pointers
    /fclib_local/W/i                 int32 (nzmax,) row indices
    /fclib_local/W/x                 float64 (nzmax,)
    /fclib_local/vectors/q           float64 (m,)
    /fclib_local/vectors/mu          float64 (m / spacedim,) per contact
    /fclib_local/info/{title,description,math_info}   scalar NUL-terminated strings (H5LTmake_dataset_string)
    /guesses/number_of_guesses       int32 (1,) = 1
    /guesses/1/{u,r}                 float64 (m,) the warm start r0 and u0 = W r0 + q
    /solution/{u,r}                  float64 (m,) cdsim's solution of the step at the case's solver settings
    /cdsim/...                       provenance (ignored by FCLIB readers): contacts (i, j, shift, frame, ...)

Contact blocks [n, t] in 2D, [n, t1, t2] in 3D, r the impulse of grain i on grain j over the step, u the
target-shifted relative velocity (cdsim/export_fc.py). W is exactly symmetric, so its CSC arrays are also
its CSR arrays.

A step with a stress-controlled cell component is refused (:class:`ExportError`): the cell is then a body of
the sweep whose rate is clipped to a bound (cell.max_strain_rate), which neither fclib_local nor fclib_global
(equality constraints G only) can state, and in the local form it adds a rank-(components) term coupling
every pair of contacts, a dense W.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: math_info written to the file (fclib_info.math_info)
MATH_INFO = ("W = H M^-1 H^T symmetric positive semi-definite (rank <= degrees of freedom of the grains); "
             "Coulomb friction, one coefficient per contact; existence of a solution: W psd and the grains "
             "free (no bilateral constraint)")


class ExportError(Exception):
    """Bad input for an export (the CLI prints it, exit 2)."""


@dataclass
class Export:
    """What :func:`export_next_step` captured and wrote."""

    path: Path | None
    dim: int
    n: int                    # contacts
    W: object                 # scipy.sparse CSR
    q: np.ndarray
    mu: np.ndarray
    r0: np.ndarray            # warm start
    u0: np.ndarray
    r: np.ndarray             # cdsim's solution
    u: np.ndarray             # contact velocities of the solved grains
    iterations: int
    converged: bool
    problem: object           # the cdsim.bench_speed.Problem of the step (for cdsim's own solvers)
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- inputs
def stress_components(case, stage: int) -> list[str]:
    """The stress-controlled cell components of stage ``stage`` of ``case`` (e.g. ['xx', 'yy'])."""
    from cdsim.config import COMPONENTS, StressControl

    ctl = case.stages[stage].control
    return [c for c in COMPONENTS[case.dim] if isinstance(ctl.get(c), StressControl)]


def load_input(state: Path, case_path: Path | None = None, stage: int | None = None):
    """(case, state, stage index, notes) of ``cdsim export-problem STATE [--case C] [--stage K]``.

    STATE: a run folder (its checkpoint.h5 and case.toml), a run folder's checkpoint.h5 (the case.toml beside
    it), or any state file that particles.from accepts (a cdsim state, extended XYZ, LAMMPS data) with --case.
    A cdsim state is taken as it is (as cdsim resume does: its stage, masses, pairs and warm start); a packing
    file as a run starting from it would take it (initial_state, renumbered by bin from 16384 grains).
    The stage defaults to the state's; a finished run's state (stage = number of stages) takes the last."""
    from cdsim.config import CaseError, load_case
    from cdsim.initial import from_format, initial_state
    from cdsim.io.checkpoint import NotAStateError, load_state

    state = Path(state)
    notes: list[str] = []
    try:
        is_dir = state.is_dir()
    except (OSError, ValueError) as e:
        raise ExportError(f"{str(state)!r}: not a usable path ({e})") from None
    if is_dir:
        folder, state_file = state, state / "checkpoint.h5"
        if not state_file.exists():
            raise ExportError(f"{state}: a folder without checkpoint.h5 (give a run folder or a state file)")
    else:
        folder, state_file = state.parent, state
        if not state_file.exists():
            raise ExportError(f"{state}: no such file")
    if case_path is None:
        if not (folder / "case.toml").exists():
            raise ExportError(f"{state}: no case.toml beside the state: give the case with --case CASE.toml")
        case_path = folder / "case.toml"
    try:
        case = load_case(case_path)
    except CaseError as e:
        raise ExportError("; ".join(f"{case_path}: {p}: {m}" if p else f"{case_path}: {m}"
                                    for p, m in e.problems)) from None
    except (OSError, ValueError) as e:
        raise ExportError(f"{case_path}: {e}") from None
    probe = case.model_copy(update={"particles": case.particles.model_copy(update={"from_": str(state_file)})})
    fmt = from_format(probe, state_file)
    if fmt == "cdsim":
        try:
            st, _ = load_state(state_file)
        except NotAStateError as e:
            raise ExportError(str(e)) from None
        if st.dim != case.dim:
            raise ExportError(f"{state_file} holds a {st.dim}D state but {case_path} has simulation.dimension = "
                              f"{case.dim}")
    else:
        from cdsim.renumber import spatially_ordered

        try:
            st = spatially_ordered(initial_state(probe, Path(case_path).parent))
        except CaseError as e:
            raise ExportError("; ".join(f"{p}: {m}" if p else m for p, m in e.problems)) from None
    ns = len(case.stages)
    if stage is None:
        stage = min(int(st.stage), ns - 1)
        if st.stage >= ns:
            notes.append(f"the state finished its {ns} stage(s): the last stage's controls apply")
    elif not 0 <= stage < ns:
        raise ExportError(f"--stage {stage}: the case has {ns} stage(s), 0 .. {ns - 1}")
    return case, st, int(stage), notes


# --------------------------------------------------------------------------- the step
def capture_next_step(case, st, stage: int):
    """Step a copy of ``st`` once under stage ``stage``'s controls (cdsim.step.Stepper, the case's solver
    settings) and return (Problem as the solve phase received it, solution dict: P, v, w after the solve,
    shift of every contact's pair, iterations, converged, criterion). ``st`` is not changed."""
    from cdsim.bench_speed import CapturePhases, clone
    from cdsim.control import stage_control
    from cdsim.step import Stepper

    class _Capture(CapturePhases):
        solution: dict | None = None
        _pairs = None

        def narrow_phase(self, pairs, C, *args, **kwargs):
            self._pairs = pairs
            return super().narrow_phase(pairs, C, *args, **kwargs)

        def solve(self, n, C, v, w, inv_m, inv_I, cell, *args, **kwargs):
            out = super().solve(n, C, v, w, inv_m, inv_I, cell, *args, **kwargs)
            self.solution = dict(P=C.P[:n].copy(), v=v.copy(), w=w.copy(),
                                 shift=self._pairs.shift[C.pair[:n]].astype(np.int64),
                                 iterations=int(out[0]), converged=bool(out[1]), criterion=float(out[2]))
            return out

    s2 = clone(st)
    cap = _Capture(every=1)
    stp = Stepper(case, s2, backend=cap)
    stp.set_stage(*stage_control(case, stage, s2.radius, s2.cell_mass), solver=case.stage_solver(stage))
    if stp.control.any_stress:
        names = ", ".join(stress_components(case, stage))
        raise ExportError(f"stage {stage} ('{case.stage_name(stage)}') has stress-controlled cell components "
                          f"({names}): the cell is then a body of the solve with a rate bound, which FCLIB "
                          f"cannot state; export a step of a strain-controlled stage (--stage, or a case whose "
                          f"stage controls every component by strain_rate)")
    stp.step(s2)
    return cap.problems[0], cap.solution


# --------------------------------------------------------------------------- the file
def _string(group, name: str, text: str) -> None:
    """A scalar string dataset as H5LTmake_dataset_string writes it (H5T_C_S1, size strlen + 1, NUL-terminated)."""
    import h5py

    b = text.encode("ascii", errors="replace")
    tid = h5py.h5t.C_S1.copy()
    tid.set_size(len(b) + 1)
    tid.set_strpad(h5py.h5t.STR_NULLTERM)
    sid = h5py.h5s.create(h5py.h5s.SCALAR)
    did = h5py.h5d.create(group.id, name.encode(), tid, sid)
    did.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array(b + b"\0", dtype=f"S{len(b) + 1}"))


def _int1(group, name: str, value: int) -> None:
    group.create_dataset(name, data=np.array([int(value)], dtype=np.int32))


def write_fclib(path, dim: int, W, q, mu, guess_r, guess_u, sol_r, sol_u, title: str, description: str,
                meta: dict | None = None, math_info: str = MATH_INFO) -> None:
    """Write an FCLIB local problem with one guess and a solution (layout: module doc). W: scipy.sparse, square
    (m = dim nc), written as CSC (nz = -1); int32 indices as fclib's H5LTmake_dataset_int."""
    import h5py
    import scipy.sparse as sps

    Wc = sps.csc_matrix(W)
    Wc.sum_duplicates()
    Wc.sort_indices()
    m = Wc.shape[0]
    if Wc.shape != (m, m) or m % dim or q.shape != (m,) or mu.shape != (m // dim,):
        raise ValueError(f"write_fclib: W {Wc.shape}, q {q.shape}, mu {mu.shape} do not make a {dim}D problem")
    if Wc.nnz >= 2 ** 31:
        raise ValueError(f"write_fclib: {Wc.nnz} entries do not fit FCLIB's int32 indices")
    with h5py.File(path, "w") as f:
        g = f.create_group("fclib_local")
        _int1(g, "spacedim", dim)
        gw = g.create_group("W")
        _int1(gw, "nzmax", Wc.nnz)
        _int1(gw, "m", m)
        _int1(gw, "n", m)
        _int1(gw, "nz", -1)
        gw.create_dataset("p", data=Wc.indptr.astype(np.int32))
        gw.create_dataset("i", data=Wc.indices.astype(np.int32))
        gw.create_dataset("x", data=Wc.data.astype(np.float64))
        gv = g.create_group("vectors")
        gv.create_dataset("q", data=np.asarray(q, np.float64))
        gv.create_dataset("mu", data=np.asarray(mu, np.float64))
        gi = g.create_group("info")
        _string(gi, "title", title)
        _string(gi, "description", description)
        _string(gi, "math_info", math_info)
        gg = f.create_group("guesses")
        _int1(gg, "number_of_guesses", 1)
        g1 = gg.create_group("1")
        g1.create_dataset("u", data=np.asarray(guess_u, np.float64))
        g1.create_dataset("r", data=np.asarray(guess_r, np.float64))
        gs = f.create_group("solution")
        gs.create_dataset("u", data=np.asarray(sol_u, np.float64))
        gs.create_dataset("r", data=np.asarray(sol_r, np.float64))
        if meta:
            gc = f.create_group("cdsim")
            for k, v in meta.items():
                if isinstance(v, np.ndarray):
                    gc.create_dataset(k, data=v)
                else:
                    gc.attrs[k] = v


def read_fclib(path) -> dict:
    """dim, W (CSR), q, mu, and where present r0/u0 (the first guess), r/u (the solution) of an FCLIB local
    problem (any of fclib's three matrix storages)."""
    import h5py
    import scipy.sparse as sps

    with h5py.File(path, "r") as f:
        g = f["fclib_local"]
        d = int(np.ravel(g["spacedim"][()])[0])
        gw = g["W"]
        m, n, nz = (int(np.ravel(gw[k][()])[0]) for k in ("m", "n", "nz"))
        p, i, x = gw["p"][:], gw["i"][:], gw["x"][:]
        if nz >= 0:
            W = sps.coo_matrix((x[:nz], (p[:nz], i[:nz])), shape=(m, n)).tocsr()
        elif nz == -1:
            W = sps.csc_matrix((x, i, p), shape=(m, n)).tocsr()
        elif nz == -2:
            W = sps.csr_matrix((x, i, p), shape=(m, n))
        else:
            raise ValueError(f"{path}: unknown FCLIB matrix storage nz = {nz}")
        out = {"dim": d, "W": W, "q": g["vectors"]["q"][:], "mu": g["vectors"]["mu"][:]}
        if "guesses" in f and "1" in f["guesses"]:
            out["r0"] = f["guesses"]["1"]["r"][:]
            out["u0"] = f["guesses"]["1"]["u"][:]
        if "solution" in f:
            out["r"] = f["solution"]["r"][:]
            out["u"] = f["solution"]["u"][:]
    return out


# --------------------------------------------------------------------------- the whole export
def export_next_step(case, st, stage: int, path=None, source: str = "") -> Export:
    """Capture the next step of ``st`` under stage ``stage`` of ``case``, solve it as a run would, and (path not
    None) write it as an FCLIB file. Raises ExportError for a stress-controlled stage or a step without
    contacts."""
    from cdsim import __version__
    from cdsim.export_fc import contact_velocities, export_problem

    pb, sol = capture_next_step(case, st, stage)
    if pb.n == 0:
        raise ExportError(f"the next step (step {st.step + 1}) has no active contact: nothing to export")
    prob = export_problem(pb, sparse=True)
    W, q, mu, d = prob["W"], prob["q"], prob["mu"], prob["dim"]
    r0 = prob["r0"]
    u0 = contact_velocities(pb, pb.v0, pb.w0)
    r = sol["P"].ravel().copy()
    u = contact_velocities(pb, sol["v"], sol["w"])
    C = pb.C
    sv = case.stage_solver(stage)
    dt = float(case.stages[stage].dt or case.simulation.dt)
    meta = {
        "cdsim_version": __version__, "source": str(source), "stage": int(stage),
        "stage_name": case.stage_name(stage), "step": int(st.step) + 1, "dt": dt, "friction": float(pb.mu),
        "solver_tolerance": float(sv.tolerance), "solver_criterion": sv.stopping_rule, "solver_method": sv.method,
        "solver_max_iterations": int(sv.max_iterations), "solver_relaxation": float(sv.relaxation),
        "solver_iterations": int(sol["iterations"]), "solver_converged": bool(sol["converged"]),
        "units": "r impulse [N s] of grain i on grain j over the step (force = r / dt); u velocity [m/s]; "
                 "W [1/kg]; q [m/s]",
        "i": C.i[:pb.n].astype(np.int64), "j": C.j[:pb.n].astype(np.int64), "shift": sol["shift"],
        "ids_i": st.ids[C.i[:pb.n]].astype(np.int64), "ids_j": st.ids[C.j[:pb.n]].astype(np.int64),
        "frame": C.frame[:pb.n].copy(), "gap": C.gap[:pb.n].copy(), "target": C.target[:pb.n].copy(),
        "inv_W_local": np.stack([C.wn[:pb.n], C.wt[:pb.n]], 1),
    }
    title = f"cdsim {d}D step {st.step + 1}: {pb.n} contacts, {st.n} grains"
    descr = (f"cdsim {__version__}: the frictional contact problem of step {st.step + 1} (stage {stage} "
             f"'{case.stage_name(stage)}', dt = {dt:g} s, mu = {pb.mu:g}) of {source or 'a state'}; "
             f"{'disks' if d == 2 else 'spheres'} in a periodic cell, strain-controlled. Blocks [n, t"
             f"{'' if d == 2 else '1, t2'}] per contact; r = impulse of grain i on grain j [N s], u = relative "
             "velocity of j's contact point w.r.t. i's [m/s] shifted by cdsim's formal-velocity targets "
             "(u_n - c_n, u_t + c_t; docs/fclib.md). Guess 1: cdsim's warm start. Solution: cdsim's NLGS at "
             f"tolerance {sv.tolerance:g} ({sol['iterations']} iterations).")
    if path is not None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        try:
            write_fclib(tmp, d, W, q, mu, r0, u0, r, u, title, descr, meta)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return Export(Path(path) if path is not None else None, d, pb.n, W, q, mu, r0, u0, r, u, sol["iterations"],
                  sol["converged"], pb, meta)


def export_file(state, output, case_path=None, stage: int | None = None, overwrite: bool = False):
    """``cdsim export-problem``: (Export, notes). Raises ExportError on bad input."""
    output = Path(output)
    if output.exists() and not overwrite:
        raise ExportError(f"{output} exists: choose another name with -o or pass --overwrite")
    if output.is_dir():
        raise ExportError(f"{output} is a folder: -o names the HDF5 file to write")
    if not output.parent.exists():
        raise ExportError(f"{output.parent}: no such folder")
    case, st, k, notes = load_input(Path(state), case_path, stage)
    ex = export_next_step(case, st, k, output, source=str(state))
    return ex, notes
