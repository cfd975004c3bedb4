"""The run loop: stages, end conditions, log / snapshot / checkpoint triggers, signals, exit codes.

No numerics here: one call to ``Stepper.step`` per time step, the rest is bookkeeping on its report.

Exit codes (documented in the README):
  0    every stage ended by its own condition
  1    run failure (divergence guard, the cell shrank below the minimum width, an I/O error)
  2    bad input (case file, overrides, output folder that exists without --overwrite)
  3    a stage reached its safety limit (max_time / max_steps) before its condition
  130  interrupted by SIGINT (Ctrl-C), 143 by SIGTERM: clean stop after the current step, checkpoint written
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cdsim import __version__
from cdsim.cell import deformation_gradient, strain_components, stress_invariants, unremapped
from cdsim.config import COMPONENTS, Case, component_index, dump_resolved
from cdsim.control import CellControl, stage_control
from cdsim.detect import CellTooSmallError
from cdsim.initial import initial_state
from cdsim.io.checkpoint import save_state
from cdsim.io.csvlog import CsvLog
from cdsim.state import Energy, SimState
from cdsim.step import Stepper, StepReport
from cdsim.walls import WallControl

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT, EXIT_LIMIT = 0, 1, 2, 3
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}
#: written when the divergence guard stops a run: the state after the failing step (checkpoint.h5 keeps
#: the last good one)
FAILED_STATE = "failed_state.h5"
RUN_FILES = ("case.toml", "log.csv", "snapshots.h5", "snapshots.xdmf", "checkpoint.h5", "summary.json",
             FAILED_STATE, "error.txt")


class RunInputError(Exception):
    """Bad input found when starting a run (exit code 2)."""


class RunFailure(Exception):
    """The run cannot go on (exit code 1); the message names the step, the quantity and the likely cause."""


def wall_columns(dim: int) -> list[str]:
    """The log's wall columns (cases with [walls]): per wall its position along the bounded axis, its velocity
    and displacement per axis, the compressive normal stress it applies to the layer and the shear stress
    along each tangential axis (force per unit area on the layer along +axis); the gap; the works."""
    from cdsim.config import WALL_NAMES, WALL_TANGENTS

    cols = []
    for name in WALL_NAMES:
        cols += [f"wall_{name}_position", f"wall_{name}_normal_velocity", f"wall_{name}_normal_stress"]
        for t in WALL_TANGENTS[dim]:
            cols += [f"wall_{name}_velocity_{t}", f"wall_{name}_displacement_{t}", f"wall_{name}_shear_{t}"]
    return cols + ["wall_gap", "work_walls", "work_gravity"]


def log_columns(dim: int, walls: bool = False) -> list[str]:
    comps = list(COMPONENTS[dim])
    cols = ["step", "time", "stage", "stage_index"]
    cols += [f"strain_{c}" for c in comps] + ["volumetric_strain"]
    cols += [f"stage_strain_{c}" for c in comps] + ["stage_volumetric_strain"]
    cols += [f"stress_{c}" for c in comps] + ["p", "q", "q_over_p"]
    cols += ["packing_fraction", "coordination", "n_contacts", "n_active", "n_sliding", "iterations",
             "converged", "unconverged_steps", "residual", "residual_max", "max_overlap", "kinetic_energy",
             "translational_energy", "cell_kinetic_energy"]
    cols += [f"h_{c}" for c in comps] + [f"strain_rate_{c}" for c in comps]
    cols += ["rate_limited", "remaps", "rebuilds", "work_stress", "work_strain", "dissipation_friction",
             "dissipation_inelastic", "dissipation_cell", "work_correction"]
    if walls:
        cols += wall_columns(dim)
    return cols + ["wall_time", "event"]


@dataclass
class StageResult:
    index: int
    name: str
    steps: int = 0
    time: float = 0.0
    end_reason: str = ""
    strain: dict = field(default_factory=dict)


@dataclass
class RunResult:
    exit_code: int
    status: str
    message: str
    out_dir: Path
    summary: dict
    #: run --resume found the run already finished and did nothing
    already_finished: bool = False


class _Signals:
    """Turns SIGINT/SIGTERM into a flag checked after every step (clean stop, files closed)."""

    def __init__(self):
        self.received = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not in the main thread (e.g. a worker thread): no handlers
                pass
        return self

    def _handler(self, signum, frame):
        self.received = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def prepare_run_dir(out_dir: Path, overwrite: bool) -> None:
    try:
        _prepare_run_dir(out_dir, overwrite)
    except ValueError as e:  # e.g. an embedded NUL character in the path
        raise RunInputError(f"output directory {str(out_dir)!r} is not a usable path: {e}") from None


def _prepare_run_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise RunInputError(f"output directory {out_dir} exists and is not a folder")
    if out_dir.exists():
        ours = [f for f in RUN_FILES if (out_dir / f).exists()] + (
            ["snapshots.d"] if (out_dir / "snapshots.d").exists() else [])
        if ours and not overwrite:
            raise RunInputError(f"output directory {out_dir} already holds a run ({', '.join(ours)}): "
                                "choose another with -o, or pass --overwrite")
        if overwrite:
            import shutil

            for f in RUN_FILES:
                (out_dir / f).unlink(missing_ok=True)
            shutil.rmtree(out_dir / "snapshots.d", ignore_errors=True)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".cdsim_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise RunInputError(f"output directory {out_dir} cannot be written: {e.strerror or e}") from None


class Run:
    """One run of a case into a run folder (``run_case`` is the function to call)."""

    def __init__(self, case: Case, out_dir: Path, *, quiet: bool = True, case_source: str = "",
                 base_dir: Path | None = None, progress: bool = False, resume_state: SimState | None = None,
                 overrides: list[str] | None = None, history: dict | None = None):
        self.case = case
        self.out = Path(out_dir)
        self.quiet = quiet
        self.progress = progress
        self.case_source = case_source
        self.base_dir = base_dir
        self.dim = case.dim
        self.resume_state = resume_state
        self.t_start = time.perf_counter()
        self.jit_s = 0.0
        self.last_report: StepReport | None = None
        self.unconverged = 0
        self.overrides = list(overrides or [])
        history = history or {}
        self.started = history.get("started") or _now()
        self.resumes = int(history.get("resumes", -1)) + 1 if history else 0
        self.sim_s_before = float(history.get("simulation_s", 0.0))
        self.sim_cpu_before = float(history.get("simulation_cpu_s", 0.0))
        self.stage_results = [StageResult(**r) for r in history.get("stages", [])]
        if self.stage_results and self.stage_results[-1].end_reason == "interrupted":
            self.stage_results.pop()  # the resumed stage is reported once, when it really ends
        self.events = list(history.get("events", []))
        if history and not self.overrides:
            self.overrides = list(history.get("overrides", []))
        # run-loop counters that shape the output between checkpoints (restored on resume, so that a
        # resumed run writes the same log rows and snapshots as an uninterrupted one)
        self.loop_state = dict(history.get("loop", {})) if resume_state is not None else {}
        self.last_snap_strain: dict | None = None
        self.last_checkpoint_step: int | None = None

    # ------------------------------------------------------------------ helpers
    def _strain(self, st: SimState, ref: np.ndarray) -> dict:
        return strain_components(deformation_gradient(st.h, st.T_acc, ref))

    def _row(self, st: SimState, rep: StepReport, event: str) -> dict:
        c = self.case
        comps = COMPONENTS[self.dim]
        sym = 0.5 * (rep.sigma + rep.sigma.T)
        p, q = stress_invariants(rep.sigma)
        e_run = self._strain(st, st.h0_run)
        e_stage = self._strain(st, st.h0_stage)
        row = {"step": st.step, "time": st.time, "stage": c.stage_name(st.stage), "stage_index": st.stage}
        for comp in comps:
            k, l = component_index(comp)
            row[f"strain_{comp}"] = e_run[comp]
            row[f"stage_strain_{comp}"] = e_stage[comp]
            row[f"stress_{comp}"] = float(sym[k, l])
            row[f"h_{comp}"] = float(st.h[k, l])
            row[f"strain_rate_{comp}"] = float(st.hdot[k, l] / st.h[l, l])
        row["volumetric_strain"] = e_run["vol"]
        row["stage_volumetric_strain"] = e_stage["vol"]
        row.update(p=p, q=q, q_over_p=q / p if p != 0 else float("nan"),
                   packing_fraction=self.stepper.packing_fraction(st), coordination=rep.coordination,
                   n_contacts=rep.n_contacts, n_active=rep.n_active, n_sliding=rep.n_sliding,
                   iterations=rep.iterations, converged=rep.converged, unconverged_steps=self.unconverged,
                   residual=rep.residual, residual_max=rep.residual_max, max_overlap=rep.max_overlap,
                   kinetic_energy=rep.kinetic_energy, translational_energy=rep.translational_energy,
                   cell_kinetic_energy=rep.cell_kinetic_energy,
                   rate_limited=rep.rate_limited, remaps=st.n_remaps, rebuilds=st.n_rebuilds,
                   wall_time=time.perf_counter() - self.t_start, event=event)
        row.update(st.energy_stage.as_dict())
        if st.walls is not None:
            row.update(self._wall_row(st, rep))
        return row

    def _wall_row(self, st: SimState, rep: StepReport) -> dict:
        from cdsim.config import AXIS, WALL_NAMES, WALL_TANGENTS

        d = self.dim
        ws = st.walls
        tr = rep.wall_traction if rep.wall_traction is not None else np.zeros((2, d))
        row = {"wall_gap": ws.gap}
        for w, name in enumerate(WALL_NAMES):
            row[f"wall_{name}_position"] = float(ws.pos[w])
            row[f"wall_{name}_normal_velocity"] = float(ws.vel[w, d - 1])
            # compressive: the bottom wall pushes the layer along +axis, the top one along -axis
            row[f"wall_{name}_normal_stress"] = float(tr[w, d - 1] if w == 0 else -tr[w, d - 1])
            for t in WALL_TANGENTS[d]:
                a = AXIS[t]
                row[f"wall_{name}_velocity_{t}"] = float(ws.vel[w, a])
                row[f"wall_{name}_displacement_{t}"] = float(ws.disp[w, a])
                row[f"wall_{name}_shear_{t}"] = float(tr[w, a])
        return row

    def _snapshot(self, st: SimState, stage_index: int) -> None:
        if self.snaps is None:
            return
        h = st.h
        pos = st.s @ h.T
        pairs = st.pairs
        n = pairs.n
        dt = st.dt_prev if st.dt_prev > 0 else self.case.simulation.dt
        if self.case.output.snapshot_contacts and n:
            sel = np.nonzero(pairs.P[:n, 0] > 0.0)[0]
        else:
            sel = np.zeros(0, np.int64)
        pi = pairs.pi[sel].astype(np.int64)
        pj = pairs.pj[sel].astype(np.int64)
        ds = st.s[pj] + pairs.shift[sel] - st.s[pi]
        a = pos[pi]
        b = a + ds @ h.T
        P = pairs.P[sel]
        if self.dim == 2:
            tangential = P[:, 1] / dt   # along t = z x n, as a signed scalar
        else:
            # world vector P_t1 t1 + P_t2 t2, with t2 = n x t1 (cdsim/core/contact.py)
            nrm = b - a
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            t1 = pairs.tangent[sel]
            tangential = (P[:, 1:2] * t1 + P[:, 2:3] * np.cross(nrm, t1)) / dt
        pid_i, pid_j = st.ids[pi], st.ids[pj]
        fn = P[:, 0] / dt
        walls = None
        if st.walls is not None:
            ws = st.walls
            nm = ws.n_mobile
            flag = np.full(st.n, -1, np.int64)
            flag[nm:] = ws.glued_wall
            walls = {"position": ws.pos.copy(), "wall": flag}
            if self.case.output.snapshot_contacts:
                # flat-wall contacts (wall warm starts > 0): a line from the grain centre to its foot on the plane
                gi, gw = np.nonzero(ws.P[:, :, 0] > 0.0)
                ax = self.dim - 1
                wa = pos[gi]
                wb = wa.copy()
                wb[:, ax] = ws.pos[gw]
                Pw = ws.P[gi, gw]
                sign = np.where(gw == 0, -1.0, 1.0)
                if self.dim == 2:
                    wt = Pw[:, 1] / dt   # along t = z x n (the wall frame of cdsim/core/walls.py)
                else:
                    wt = np.zeros((gi.size, 3))
                    wt[:, 0] = Pw[:, 1] / dt
                    wt[:, 1] = sign * Pw[:, 2] / dt
                a, b = np.concatenate([a, wa]), np.concatenate([b, wb])
                fn = np.concatenate([fn, Pw[:, 0] / dt])
                tangential = np.concatenate([tangential, wt])
                pid_i = np.concatenate([pid_i, st.ids[gi]])
                pid_j = np.concatenate([pid_j, -1 - gw.astype(np.int64)])
        self.snaps.write(step=st.step, time=st.time, stage=stage_index, positions=pos, radius=st.radius,
                         velocity=st.v, angular_velocity=st.w, ids=st.ids,
                         contact_a=a, contact_b=b,
                         normal_force=fn, tangential_force=tangential,
                         particle_i=pid_i, particle_j=pid_j, h=h, mass=st.mass, hdot=st.hdot, walls=walls)

    def _sim_cpu(self) -> float:
        """CPU seconds of this process since the stepping started (all threads), plus those of earlier
        sessions of the run: on a shared machine the measure that other jobs do not inflate."""
        return self.sim_cpu_before + (time.process_time() - self.c_sim if hasattr(self, "c_sim") else 0.0)

    def _history(self) -> dict:
        """What summary.json reports about the whole run, kept in the checkpoint across resumes."""
        now = time.perf_counter()
        return {"stages": [r.__dict__ for r in self.stage_results], "events": self.events,
                "started": self.started, "resumes": self.resumes,
                "simulation_s": self.sim_s_before + (now - self.t_sim if hasattr(self, "t_sim") else 0.0),
                "simulation_cpu_s": self._sim_cpu(),
                "overrides": self.overrides,
                "loop": {"unconverged": self.unconverged, "last_snap_strain": self.last_snap_strain}}

    def _checkpoint(self, st: SimState, path: Path | None = None, extra: dict | None = None) -> None:
        """checkpoint.h5 (atomic replace); with ``path``, another file (failed_state.h5)."""
        attrs = {"run_history": json.dumps(self._history(), default=_json_default), **(extra or {})}
        save_state(st, path or self.out / "checkpoint.h5", case_toml=self.case_toml, extra=attrs)
        if path is None:
            self.last_checkpoint_step = st.step

    def _guard(self, st: SimState, rep: StepReport) -> None:
        """The divergence guard, after every step: raises RunFailure naming the step, the quantity and the
        likely cause. Thresholds (docs/run-folder.md, "Exit codes"): any NaN/Inf in the stress, the kinetic
        energy or the cell; a cell of non-positive volume; an overlap deeper than half the smallest radius;
        a grain moving farther than the largest radius in one step (runaway velocity)."""
        bad = _divergence(st, rep, self.stepper.dt)
        if bad:
            quantity, value, cause = bad
            raise RunFailure(f"step {st.step} (t = {st.time:.6g} s, stage '{self.case.stage_name(st.stage)}'): "
                             f"{quantity} {value}; likely cause: {cause}")

    # ------------------------------------------------------------------ the loop
    def execute(self) -> RunResult:
        """Set up, run every stage, write summary.json; never raises for a failing run (see exit codes)."""
        status, code, message = "completed", EXIT_OK, ""
        st = self.resume_state
        self.log = self.snaps = None
        progress = None
        # signals are caught from the very start: a SIGTERM while the sample is generated or the
        # kernels compile still ends in a clean stop with a summary
        with _Signals() as sig:
            try:
                st = self._setup()
                progress = _Progress(self) if self.progress else None
                if sig.received is None:
                    code, status, message = self._stages(st, sig, progress)
                else:
                    self._checkpoint(st)
                    code, status, message = self._interrupted(sig, st)
            except RunInputError:
                raise  # bad input found while setting up (no sample could be generated): exit 2, no summary
            except (RunFailure, CellTooSmallError) as e:
                status, code, message = "failed", EXIT_FAILURE, str(e) + self._keep_failed_state(st)
            except Exception as e:  # an unexpected error: still a summary, and the traceback on disk
                import traceback

                (self.out / "error.txt").write_text(traceback.format_exc(), encoding="utf-8")
                status, code = "failed", EXIT_FAILURE
                message = f"internal error {e.__class__.__name__}: {e} (traceback in error.txt)"
            finally:
                if progress:
                    progress.close()
                for w in (self.log, self.snaps):
                    if w is not None:
                        w.close()
        summary = self._summary(st, status, code, message)
        _write_json_atomic(self.out / "summary.json", summary)
        return RunResult(code, status, message, self.out, summary)

    def _keep_failed_state(self, st: SimState | None) -> str:
        """After a run failure: the state after the failing step goes to failed_state.h5 (for diagnosis);
        checkpoint.h5 is left as it was, the last good state. Returns the sentence for the message."""
        if st is None or not hasattr(self, "case_toml"):
            return ""
        try:
            self._checkpoint(st, self.out / FAILED_STATE, extra={"failure": "state after the failing step"})
            kept = f"; state after the failing step: {FAILED_STATE}"
        except Exception as e:  # noqa: BLE001 - a NaN state may not even be writable; the message matters more
            kept = f"; the failing state could not be written ({e.__class__.__name__})"
        last = (f"checkpoint.h5 (step {self.last_checkpoint_step})" if self.last_checkpoint_step is not None
                else "none (no checkpoint was written)")
        return f". Last good state: {last}{kept}"

    def _write_failure_row(self, st: SimState, rep: StepReport) -> None:
        """The log row of the step the guard stopped (event 'failed'), when its values can be formatted."""
        try:
            self.log.write(self._row(st, rep, "failed"))
        except Exception:  # noqa: BLE001 - a singular cell may make the strains uncomputable
            pass

    def _setup(self) -> SimState:
        case, dim, out = self.case, self.dim, self.out
        resuming = self.resume_state is not None
        if not resuming:
            # the sample first: a case whose sample cannot be generated is bad input (exit 2) and gets no
            # run files (only the empty folder, removed by run_case)
            from cdsim.config import CaseError
            from cdsim.renumber import spatially_ordered

            try:
                # from SPATIAL_ORDER_MIN grains the run starts renumbered by bin (memory locality of the
                # sweep; cdsim.renumber): once, here, never on resume (the checkpoint keeps the numbering)
                st0 = spatially_ordered(initial_state(case, self.base_dir))
            except CaseError as e:
                raise RunInputError("; ".join(f"{p}: {m}" if p else m for p, m in e.problems)) from None
            ov = "".join(f"\n#   --set {o}" for o in self.overrides)
            header = (f"# resolved by cdsim {__version__} from {self.case_source or '<memory>'}: every default "
                      f"made explicit{' (overrides:' + ov + ')' if ov else ''}\n")
            # the resolved case records where the run really went (-o overrides output.directory)
            resolved = case.model_copy(update={"output": case.output.model_copy(update={"directory": str(out)})})
            if case.particles.from_ is not None:  # an absolute path: the resolved case runs from anywhere
                from cdsim.initial import resolve_from_path

                src = str(resolve_from_path(case, self.base_dir).resolve())
                resolved = resolved.model_copy(update={"particles": case.particles.model_copy(update={"from_": src})})
            tmp = out / "case.toml.tmp"
            dump_resolved(resolved, tmp, header)
            os.replace(tmp, out / "case.toml")
        self.case_toml = (out / "case.toml").read_text(encoding="utf-8")
        st = self.resume_state if resuming else st0
        from cdsim.warmup import warmup

        # every method (and acceleration) a stage uses (stages.k.solver), so that no stage compiles in its
        # simulation time
        methods = dict.fromkeys((case.stage_solver(k).method, case.stage_solver(k).acceleration)
                                for k in range(len(case.stages)))
        self.jit_s = sum(warmup(dim, int(case.solver.threads), m, a) for m, a in methods)
        self.t_sim = time.perf_counter()
        self.c_sim = time.process_time()
        self.stepper = Stepper(case, st)
        resume_after = st.step if resuming else None
        from cdsim.io.snapshots import SnapshotWriter

        try:
            self.log = CsvLog(out / "log.csv", log_columns(dim, case.walls is not None), resume_after_step=resume_after)
            self.snaps = SnapshotWriter(out, dim, resume_after_step=resume_after)
        except (OSError, ValueError, KeyError) as e:
            if not resuming:
                raise
            raise RunInputError(f"cannot resume {out}: {e}") from None
        if not resuming:
            self._snapshot(st, 0)
            self._checkpoint(st)  # a last good state exists from the start (resume, divergence guard)
        else:
            self.last_checkpoint_step = st.step
        return st

    def _interrupted(self, sig: _Signals, st: SimState) -> tuple[int, str, str]:
        signum = sig.received
        return EXIT_SIGNAL.get(signum, 130), "interrupted", (
            f"stopped by signal {signal.Signals(signum).name} after step {st.step}; "
            f"resume with: cdsim resume {self.out}")

    def _stages(self, st: SimState, sig: _Signals, progress) -> tuple[int, str, str]:
        case = self.case
        dim = self.dim
        code, status, message = EXIT_OK, "completed", ""
        limit_hit = []
        for k in range(st.stage, len(case.stages)):
            stage = case.stages[k]
            control, dt = stage_control(case, k, st.radius, st.cell_mass)
            self.stepper.set_stage(control, dt, WallControl.from_stage(stage, dim) if case.walls else None,
                                   solver=case.stage_solver(k))
            if st.stage != k or st.stage_step == 0:
                st.stage = k
                st.stage_step = 0
                st.stage_time = 0.0
                st.h0_stage = unremapped(st.h, st.T_acc)
                st.energy_stage = Energy()
                st.eq_hold = 0
                self._stage_ke0(st, control)
            res = StageResult(k, case.stage_name(k))
            log_every = stage.log_every or case.output.log_every
            # a stage that sets a snapshot cadence replaces the global one (both keys)
            if stage.snapshot_every is not None or stage.snapshot_every_strain is not None:
                snap_every, snap_strain = stage.snapshot_every, stage.snapshot_every_strain
            else:
                snap_every, snap_strain = case.output.snapshot_every, case.output.snapshot_every_strain
            ck_every = case.output.checkpoint_every
            u = stage.until
            targets = u.strains()
            pref = _pressure_scale(control)
            last_snap_strain = self._strain(st, st.h0_stage)
            self.unconverged = 0
            if self.loop_state and st.stage_step > 0:  # resumed inside this stage: where the loop was
                self.unconverged = int(self.loop_state.get("unconverged", 0))
                last_snap_strain = self.loop_state.get("last_snap_strain") or last_snap_strain
            self.loop_state = {}
            self.last_snap_strain = last_snap_strain
            reason = None
            interrupted = False
            while reason is None and not interrupted:
                rep = self.stepper.step(st)
                self.last_report = rep
                try:
                    self._guard(st, rep)
                except RunFailure:
                    self._write_failure_row(st, rep)
                    raise
                if not rep.converged:
                    self.unconverged += 1
                events = []
                if rep.remapped:
                    events.append("remap")
                if rep.rate_limited:
                    events.append("rate_limited")
                # --- end conditions
                e_stage = self._strain(st, st.h0_stage)
                if _equilibrium(rep, control, u, st, pref, self.stepper):
                    st.eq_hold += 1
                else:
                    st.eq_hold = 0
                eps = 1e-9 * dt
                if u.time is not None and st.stage_time >= u.time - eps:
                    reason = "time"
                elif u.steps is not None and st.stage_step >= u.steps:
                    reason = "steps"
                elif any((e_stage[c] >= t) if t > 0 else (e_stage[c] <= t) for c, t in targets.items()):
                    reason = "strain"
                elif u.equilibrium and st.eq_hold >= u.hold_steps:
                    reason = "equilibrium"
                elif u.max_time is not None and st.stage_time >= u.max_time - eps:
                    reason = "limit"
                elif u.max_steps is not None and st.stage_step >= u.max_steps:
                    reason = "limit"
                # a signal stops the run after this step; it adds no log row, snapshot or event: what is
                # written is exactly what the uninterrupted run writes up to here, so that the resumed
                # run's files equal the uninterrupted run's (summary.json records the interruption)
                interrupted = sig.received is not None and reason is None
                if reason:
                    events.append(f"stage_end:{reason}")
                # --- output
                if st.step % log_every == 0 or reason or events:
                    self.log.write(self._row(st, rep, ";".join(events)))
                    self.unconverged = 0
                snap = reason is not None or (snap_every and st.step % snap_every == 0)
                if snap_strain and not snap:
                    if max(abs(e_stage[c] - last_snap_strain[c]) for c in COMPONENTS[dim]) >= snap_strain:
                        snap = True
                if snap:
                    self._snapshot(st, k)
                    last_snap_strain = e_stage
                    self.last_snap_strain = last_snap_strain
                if ck_every and st.step % ck_every == 0 and not reason and not interrupted:
                    self._checkpoint(st)
                if progress:
                    progress.update(st, rep, stage, e_stage)
            res.steps = st.stage_step
            res.time = st.stage_time
            res.end_reason = reason or "interrupted"
            res.strain = self._strain(st, st.h0_stage)
            self.stage_results.append(res)
            if interrupted:
                self._checkpoint(st)
                return self._interrupted(sig, st)
            if reason == "limit":
                limit_hit.append(res.name)
                self.events.append(f"stage '{res.name}' reached its safety limit at step {st.step}")
                if u.on_limit == "stop":
                    # the next stages would start from a state their author did not intend
                    st.stage = k + 1
                    st.stage_step = 0
                    self._checkpoint(st)
                    return EXIT_LIMIT, "limit_reached", (
                        f"stage '{res.name}' reached its safety limit (max_time/max_steps) before "
                        "its condition; later stages were not run (until.on_limit = 'stop')")
            # next stage starts fresh from here; a checkpoint marks the boundary
            st.stage = k + 1
            st.stage_step = 0
            self._checkpoint(st)
            if sig.received is not None and k + 1 < len(case.stages):  # stop between two stages
                return self._interrupted(sig, st)
        # over the whole run, resumed parts included
        limit_hit = [r.name for r in self.stage_results if r.end_reason == "limit"]
        if limit_hit:
            return EXIT_LIMIT, "limit_reached", (
                "stage(s) " + ", ".join(f"'{n}'" for n in limit_hit) + " reached their safety limit")
        return code, status, message

    def _stage_ke0(self, st: SimState, control: CellControl) -> None:
        K = np.zeros((self.dim, self.dim))
        from cdsim.core.integrate import kinetic_sums

        kt, kr, _, _ = kinetic_sums(st.v, st.w, st.mass, st.inertia, K)
        st.ke_stage0 = float(kt + kr + control.cell_kinetic_energy(st.hdot))

    def _summary(self, st: SimState | None, status: str, code: int, message: str) -> dict:
        rep = self.last_report
        now = time.perf_counter()
        final = {}
        if st is None:  # failed before a state existed
            return {"schema": "cdsim-summary/1", "cdsim_version": __version__, "case": self.case_source,
                    "run_dir": str(self.out), "status": status, "exit_code": code, "message": message,
                    "overrides": self.overrides, "started": self.started, "finished": _now(),
                    "hostname": platform.node(), "stages": [], "final": {}, "timings": {"jit_s": self.jit_s}}
        if rep is not None and np.all(np.isfinite(st.h)) and np.linalg.det(st.h) > 0:
            sym = 0.5 * (rep.sigma + rep.sigma.T)
            p, q = stress_invariants(rep.sigma)
            final = {
                "stress": {c: float(sym[component_index(c)]) for c in COMPONENTS[self.dim]},
                "p": p, "q": q, "q_over_p": q / p if p else None,
                "packing_fraction": self.stepper.packing_fraction(st), "coordination": rep.coordination,
                "n_contacts": rep.n_contacts, "kinetic_energy": rep.kinetic_energy,
                "max_overlap": rep.max_overlap, "iterations": rep.iterations, "residual": rep.residual,
            }
        final["h"] = st.h.tolist()
        try:
            final["strain"] = self._strain(st, st.h0_run)
        except (ArithmeticError, np.linalg.LinAlgError, ValueError):
            final["strain"] = {}
        sim_s = self.sim_s_before + (now - getattr(self, "t_sim", now))
        import h5py
        import numba

        return {
            "schema": "cdsim-summary/1",
            "cdsim_version": __version__,
            "case": self.case_source,
            "run_dir": str(self.out),
            "status": status,
            "exit_code": code,
            "message": message,
            "overrides": self.overrides,
            "started": self.started,
            "finished": _now(),
            "hostname": platform.node(),
            "resumes": self.resumes,
            "events": self.events,
            "dimension": self.dim,
            "n_particles": int(st.n),
            "steps": int(st.step),
            "time": float(st.time),
            "cell_mass": float(st.cell_mass),
            "remaps": int(st.n_remaps),
            "rebuilds": int(st.n_rebuilds),
            "stages": [r.__dict__ for r in self.stage_results],
            "final": final,
            "energy_run": st.energy_run.as_dict(),
            "timings": {"jit_s": self.jit_s, "simulation_s": sim_s, "simulation_cpu_s": self._sim_cpu(),
                        "total_s": now - self.t_start,
                        "steps_per_s": (st.step / sim_s) if sim_s > 0 else None},
            "versions": {"python": platform.python_version(), "numpy": np.__version__,
                         "numba": numba.__version__, "h5py": h5py.__version__},
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        }


def _pressure_scale(control: CellControl) -> float:
    """p_ref of the equilibrium rule: the mean |target| of the stress-controlled diagonal components, else
    the largest |off-diagonal target|; 0 when there is none (the rule then uses the current |p|)."""
    diag = [abs(control.target[k, l]) for k, l in control.stress_comps if k == l]
    if diag and max(diag) > 0:
        return float(np.mean(diag))
    offd = [abs(control.target[k, l]) for k, l in control.stress_comps if k != l]
    return float(max(offd)) if offd and max(offd) > 0 else 0.0


def _equilibrium(rep: StepReport, control: CellControl, u, st: SimState, pref: float, stepper: Stepper) -> bool:
    """Documented rule: every stress-controlled sigma_kl within stress_tolerance * p_ref of its target,
    and translational kinetic energy per grain <= kinetic_tolerance * p_ref * <d>^dim (p_ref: see
    _pressure_scale; the current |p| when it is 0). sigma_kl is the component the cell equation drives
    (the kl entry of the non-symmetrised moment, = the symmetric one at rest). Rotation is left
    out: a rattler keeps its spin forever in CD (no contact, no rolling resistance) without any bearing
    on the mechanical equilibrium of the packing."""
    p_ref = pref
    if p_ref <= 0.0 and stepper.wall_control is not None:
        # no stress-controlled cell component: the walls' imposed normal stresses set the scale
        wc = stepper.wall_control
        normal = np.abs(wc.value[:, st.dim - 1])[wc.stress[:, st.dim - 1]]
        p_ref = float(normal.mean()) if normal.size else 0.0
    if p_ref <= 0.0:
        p_ref = abs(stress_invariants(rep.sigma)[0])
        if p_ref <= 0.0:
            return False
    for k, l in control.stress_comps:
        if abs(rep.sigma[k, l] - control.target[k, l]) > u.stress_tolerance * p_ref:
            return False
    wc = stepper.wall_control
    if wc is not None and rep.wall_traction is not None:
        # every stress-controlled wall degree of freedom carries its target too (normal: compressive, so the
        # top wall's traction along +axis is minus its stress)
        a = st.dim - 1
        got = rep.wall_traction.copy()
        got[1, a] = -got[1, a]
        if np.any(np.abs(got - wc.value)[wc.stress] > u.stress_tolerance * p_ref):
            return False
    dmean = 2.0 * float(st.radius.mean())
    n_mobile = st.n if st.walls is None else st.walls.n_mobile   # (rough walls: glued grains move with the wall)
    return rep.translational_energy / n_mobile <= u.kinetic_tolerance * p_ref * dmean ** st.dim


#: divergence guard: an overlap deeper than this fraction of the smallest radius stops the run
GUARD_OVERLAP = 0.5
#: divergence guard: a grain covering more than this fraction of the largest radius in one step stops the run
GUARD_TRAVEL = 1.0


def _divergence(st: SimState, rep: StepReport, dt: float) -> tuple[str, str, str] | None:
    """(quantity, what is wrong with it, likely cause) if the step just taken diverged, else None.

    Cheap: O(1) tests on the step report, plus one O(N) pass over the velocities only when the kinetic
    energy allows a grain to be that fast (|v|^2 <= 2 KE_t / m_min)."""
    sigma_ok = bool(np.all(np.isfinite(rep.sigma)))
    if not sigma_ok or not (math.isfinite(rep.kinetic_energy) and math.isfinite(rep.cell_kinetic_energy)):
        what = "the stress" if not sigma_ok else "the kinetic energy"
        return (what, "is NaN or Inf",
                "velocities overflowing (dt far too large for the speeds, or an impulse blow-up in the solver), "
                "or a grain of zero or non-finite mass")
    if not (np.all(np.isfinite(st.h)) and np.all(np.isfinite(st.hdot))):
        return ("the cell matrix h (or its rate)", "is NaN or Inf",
                "a stress-controlled cell far too light (cell.mass) or an imposed strain rate far too large for dt")
    det = float(np.linalg.det(st.h))
    diag = np.diag(st.h)
    if det <= 0.0 or np.any(diag <= 0.0):
        return ("the cell", f"has collapsed or turned inside out (diagonal of h {np.array2string(diag, precision=3)}, "
                f"det h = {det:.3g})",
                "an imposed strain rate with |rate| dt >= 1, or a stress-controlled cell far too light "
                "(cell.mass) with cell.max_strain_rate raised")
    if st.walls is not None:
        a = st.dim - 1
        room = 2.0 * float(st.radius.max())
        if st.walls.pos[0] < room or st.walls.pos[1] > st.h[a, a] - room:
            return ("the walls", f"left the box along the bounded axis (planes at {st.walls.pos[0]:.4g} and "
                    f"{st.walls.pos[1]:.4g} m in a box of {st.h[a, a]:.4g} m; cdsim/walls.py, BOX_ROOM)",
                    "a wall moving outwards without end: an imposed outward velocity for too long, or a "
                    "stress-controlled wall over a layer that keeps dilating")
    if rep.wall_crossings:
        return ("the walls", f"were crossed: {rep.wall_crossings} grain centre(s) lie beyond a wall",
                "contacts with a wall closing faster than the solver holds them: dt too large for the wall's "
                "speed, or too few iterations (solver.max_iterations, solver.tolerance)")
    rmin = float(st.radius.min())
    if rep.max_overlap > GUARD_OVERLAP * rmin:
        d = 2.0 * float(st.radius.mean())
        return ("the largest overlap", f"is {rep.max_overlap:.3g} m ({rep.max_overlap / d:.3g} mean diameters), "
                f"deeper than {GUARD_OVERLAP:g} x the smallest radius ({GUARD_OVERLAP * rmin:.3g} m)",
                "contacts closing faster than the solver holds them: dt too large for the speeds, or too few "
                "iterations (solver.max_iterations, solver.tolerance) for this packing")
    rmax = float(st.radius.max())
    lim = GUARD_TRAVEL * rmax
    m_min = float(st.mass.min())
    if m_min > 0 and 2.0 * rep.translational_energy / m_min * dt * dt > lim * lim:
        speed = np.sqrt(np.einsum("ij,ij->i", st.v, st.v))
        i = int(np.argmax(speed))
        if speed[i] * dt > lim:
            return ("runaway velocity:", f"grain {int(st.ids[i])} moves {speed[i] * dt:.3g} m in one step "
                    f"(|v| = {speed[i]:.3g} m/s, dt = {dt:.3g} s), more than {GUARD_TRAVEL:g} x the largest "
                    f"radius ({lim:.3g} m)",
                    "energy fed in faster than it is dissipated: dt too large, a stress-controlled cell too light "
                    "(cell.mass) or too fast (cell.max_strain_rate), or an impulse blow-up in the solver "
                    "(see iterations and residual in log.csv)")
    return None


def _now() -> str:
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).astimezone().isoformat(timespec="seconds")


def _write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default), encoding="utf-8")
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


class _Progress:
    """A rich progress bar (stderr) with the stage's progress and a few live values."""

    def __init__(self, run: Run):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                          TimeElapsedColumn(), TextColumn("{task.fields[info]}"), console=self.console,
                          transient=False, refresh_per_second=4)
        self.p.start()
        self.task = None
        self.stage = None
        self.last = 0.0

    def update(self, st, rep, stage, e_stage):
        now = time.perf_counter()
        if self.stage != st.stage:
            self.stage = st.stage
            name = stage.name or f"stage{st.stage}"
            self.task = self.p.add_task(f"{name:>12}", total=1.0, info="")
            self.last = 0.0
        if now - self.last < 0.25:
            return
        self.last = now
        u = stage.until
        fr = []
        if u.time:
            fr.append(st.stage_time / u.time)
        if u.steps:
            fr.append(st.stage_step / u.steps)
        if u.max_time:
            fr.append(st.stage_time / u.max_time)
        if u.max_steps:
            fr.append(st.stage_step / u.max_steps)
        for c, t in u.strains().items():
            fr.append(e_stage[c] / t)
        frac = min(1.0, max(fr)) if fr else 0.0
        p, q = stress_invariants(rep.sigma)
        self.p.update(self.task, completed=frac,
                      info=f"step {st.step}  p {p:.3g}  q/p {q / p if p else 0:.3f}  z {rep.coordination:.2f}  "
                           f"it {rep.iterations}")

    def close(self):
        self.p.stop()


def run_case(case: Case, out_dir: str | os.PathLike, *, overwrite: bool = False, quiet: bool = True,
             case_source: str = "", base_dir: Path | None = None, progress: bool = False,
             overrides: list[str] | None = None) -> RunResult:
    """Run ``case`` into ``out_dir`` (created). Raises RunInputError for bad input (exit code 2).
    ``overrides`` (the --set strings that produced ``case``) are recorded in case.toml and summary.json."""
    out = Path(out_dir)
    try:
        created = not out.exists()
    except ValueError:
        created = False
    prepare_run_dir(out, overwrite)
    try:
        return Run(case, out, quiet=quiet, case_source=case_source, base_dir=base_dir, progress=progress,
                   overrides=overrides).execute()
    except RunInputError:
        if created:  # leave no trace of a run that could not start
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def comparable_case(c: Case, base_dir: Path | None) -> dict:
    """``c`` as the resolved dict that decides "is this the run of the same case?": output.directory aside
    (the folder is where the run is), particles.from made absolute the way the run wrote it into its
    case.toml (relative to ``base_dir``, the case file's folder). Used by ``run --resume`` and by sweeps."""
    from cdsim.config import resolved_dict

    d = resolved_dict(c)
    d.get("output", {}).pop("directory", None)
    if c.particles.from_ is not None:
        from cdsim.initial import resolve_from_path

        src = Path(c.particles.from_)
        d["particles"]["from"] = str((src if src.is_absolute() else resolve_from_path(c, base_dir)).resolve())
    return d


def run_or_resume(case: Case, out_dir: str | os.PathLike, *, case_source: str = "", base_dir: Path | None = None,
                  progress: bool = False, overrides: list[str] | None = None) -> RunResult:
    """``cdsim run --resume``: continue the run in ``out_dir`` if it holds an unfinished run of this very case
    (same resolved case; RunInputError if it holds another one), report a finished one as it is, else start
    the run. A run stopped by a safety limit with ``until.on_limit = "stop"`` counts as finished (exit code 3
    again, nothing run): "stop" means its later stages are not run; ``cdsim resume`` (``resume_run``) runs
    them on request. Safe to repeat in a batch script until it exits with something other than 130/143."""
    from cdsim.config import CaseError, load_case
    from cdsim.io.checkpoint import NotAStateError, load_state

    out = Path(out_dir)
    if not (out / "case.toml").exists():
        return run_case(case, out, overwrite=False, case_source=case_source, base_dir=base_dir,
                        progress=progress, overrides=overrides)
    try:
        theirs = load_case(out / "case.toml")
    except CaseError as e:
        raise RunInputError(f"{out / 'case.toml'}: {e}") from None

    if comparable_case(theirs, out) != comparable_case(case, base_dir):
        raise RunInputError(f"{out} holds a run of a different case (see {out / 'case.toml'}): choose another "
                            "folder with -o, or pass --overwrite to replace it")
    if not (out / "checkpoint.h5").exists():  # killed before its first checkpoint: start it again
        return run_case(case, out, overwrite=True, case_source=case_source, base_dir=base_dir,
                        progress=progress, overrides=overrides)
    try:
        st, attrs = load_state(out / "checkpoint.h5")
    except NotAStateError as e:
        raise RunInputError(f"cannot resume: {e}") from None
    # a run stopped by a safety limit with until.on_limit = "stop" is finished too: its checkpoint sits at the
    # start of the next stage, which "stop" means not to run (only an explicit `cdsim resume` runs it)
    try:
        ended = json.loads(attrs.get("run_history", "{}") or "{}").get("stages") or []
    except (TypeError, ValueError):
        ended = []
    last = ended[-1] if ended and isinstance(ended[-1], dict) else {}
    stopped = (st.stage < len(case.stages) and st.stage_step == 0 and last.get("end_reason") == "limit"
               and last.get("index") == st.stage - 1 and case.stages[st.stage - 1].until.on_limit == "stop")
    if st.stage >= len(case.stages) or stopped:
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
        if stopped:
            code = int(summary.get("exit_code", EXIT_LIMIT))
            message = (f"{out}: stopped before at the safety limit of stage '{last.get('name', '')}' "
                       "(until.on_limit = 'stop'), nothing to do; the later stages run only with: "
                       f"cdsim resume {out}")
            return RunResult(code, summary.get("status", "limit_reached"), message, out, summary,
                             already_finished=True)
        code = int(summary.get("exit_code", EXIT_OK))
        return RunResult(code, summary.get("status", "completed"), f"{out}: finished before, nothing to do",
                         out, summary, already_finished=True)
    return resume_run(out, progress=progress)


def resume_run(run_dir: str | os.PathLike, *, progress: bool = False) -> RunResult:
    """Continue a run from its checkpoint.h5, with its own case.toml."""
    from cdsim.config import CaseError, load_case
    from cdsim.io.checkpoint import NotAStateError, load_state

    out = Path(run_dir)
    if not (out / "case.toml").exists():
        raise RunInputError(f"{out} is not a run folder (no case.toml)")
    try:
        case = load_case(out / "case.toml")
    except CaseError as e:
        raise RunInputError(f"{out / 'case.toml'}: {e}") from None
    try:
        st, attrs = load_state(out / "checkpoint.h5")
    except NotAStateError as e:
        raise RunInputError(f"cannot resume: {e}") from None
    if st.stage >= len(case.stages):
        raise RunInputError(f"{out}: the run already finished all its stages")
    history = json.loads(attrs.get("run_history", "{}") or "{}")
    prev = {}
    if (out / "summary.json").exists():
        try:
            prev = json.loads((out / "summary.json").read_text())
        except ValueError:
            prev = {}
    source = prev.get("case") or str(out / "case.toml")
    return Run(case, out, case_source=source, progress=progress, resume_state=st,
               history=history or {"resumes": 0}).execute()


#: the window of the shear plateau in the terminal summary: rows of the shear stage whose shear strain is at
#: least this fraction of the stage's final shear strain (0.5: the last half of the shear)
PLATEAU_FROM = 0.5
#: a stage counts as a shear for the summary when its largest off-diagonal stage strain reaches this
SHEAR_MIN_STRAIN = 0.05


#: the log.csv columns the shear plateau of the summary reads
_PLATEAU_COLUMNS = ("step", "stage", "stage_index", "p", "packing_fraction", "coordination",
                    *(f"stage_strain_{c}" for c in ("xy", "xz", "yz")),
                    *(f"stress_{c}" for c in ("xx", "yy", "zz", "xy", "xz", "yz")))


def _read_log(path: Path, columns=_PLATEAU_COLUMNS) -> list[dict] | None:
    """The rows of log.csv, only ``columns`` (those it has), as floats (``stage`` as text); None when it
    cannot be read. A last line left incomplete by a kill is dropped."""
    import csv

    try:
        with open(path, newline="", encoding="utf-8") as f:
            rd = csv.reader(f)
            header = next(rd, None)
            if not header:
                return None
            idx = {c: header.index(c) for c in columns if c in header}
            out = []
            for row in rd:
                if len(row) != len(header):
                    continue
                d = {}
                try:
                    for c, i in idx.items():
                        d[c] = row[i] if c == "stage" else float(row[i])
                except ValueError:
                    continue
                out.append(d)
    except (OSError, UnicodeDecodeError, csv.Error):
        return None
    return out


def shear_plateau(run_dir: str | os.PathLike, plateau_from: float = PLATEAU_FROM) -> dict | None:
    """The stress ratio and packing fraction of the last stage of a run folder, if that stage is a shear.

    The shear component kl (k < l) is the off-diagonal component with the largest |stage_strain_kl| at the
    stage's last log row; the stage is a shear when that strain reaches SHEAR_MIN_STRAIN. tau = -sign(gamma)
    sigma_kl (compression positive: a packing resisting a positive shear has sigma_kl < 0), sigma_n =
    sigma_ll (the normal stress on the shear plane), mu* = tau / sigma_n, each row's ratio averaged over the
    log rows whose |stage_strain_kl| >= plateau_from x |gamma_end| (the last half by default). Returns None
    when there is no log.csv or no such stage."""
    rows = _read_log(Path(run_dir) / "log.csv")
    if not rows:
        return None
    last = rows[-1]
    k_stage = last.get("stage_index")
    stage_rows = [r for r in rows if r.get("stage_index") == k_stage]
    before = [r for r in rows if r.get("stage_index") != k_stage and r["step"] < stage_rows[0]["step"]]
    offdiag = [c for c in ("xy", "xz", "yz") if f"stage_strain_{c}" in last and f"stress_{c}" in last]
    if not offdiag:
        return None
    comp = max(offdiag, key=lambda c: abs(last[f"stage_strain_{c}"]))
    gamma_end = last[f"stage_strain_{comp}"]
    if not isinstance(gamma_end, float) or not abs(gamma_end) >= SHEAR_MIN_STRAIN:
        return None
    sign = 1.0 if gamma_end > 0 else -1.0
    normal = comp[1] * 2
    lo = plateau_from * abs(gamma_end)
    win = [r for r in stage_rows if abs(r[f"stage_strain_{comp}"]) >= lo]
    tau = [-sign * r[f"stress_{comp}"] for r in win]
    sig_n = [r[f"stress_{normal}"] for r in win]
    ratios = [t / s for t, s in zip(tau, sig_n, strict=True) if s > 0]
    if not ratios:
        return None
    start = before[-1] if before else stage_rows[0]
    n = len(win)
    return {"stage": last.get("stage"), "stage_index": int(k_stage), "component": comp, "normal": normal,
            "gamma_from": sign * lo, "gamma_to": gamma_end, "rows": n,
            "mu": float(np.mean(ratios)), "mu_std": float(np.std(ratios)),
            "tau": float(np.mean(tau)), "sigma_n": float(np.mean(sig_n)),
            "p": float(np.mean([r["p"] for r in win])),
            "packing_fraction": float(np.mean([r["packing_fraction"] for r in win])),
            "packing_fraction_start": float(start["packing_fraction"]),
            "coordination": float(np.mean([r["coordination"] for r in win]))}


def _fmt_strain(strain: dict) -> str:
    return ", ".join(f"{k} {v:+.4f}" for k, v in strain.items())


def print_summary(result: RunResult, file=sys.stdout) -> None:
    """The one-screen summary at the end of a run. Every number has its unit: SI (the case's units), stresses
    in Pa (2D: forces per unit thickness over lengths, so Pa as well), times in s, lengths in m; [–] marks a
    dimensionless number ([–], as in docs/run-folder.md); counts are followed by what they count."""
    s = result.summary
    f = s.get("final", {})
    t = s.get("timings", {})
    dim = s.get("dimension", "?")
    thick = " (disks of unit thickness)" if dim == 2 else " (spheres)" if dim == 3 else ""
    remaps = s.get("remaps", 0)
    lines = [
        f"cdsim {s['cdsim_version']}  {s['case']}  ->  {s['run_dir']}",
        f"status: {s['status']} (exit code {s['exit_code']})" + (f"  {s['message']}" if s["message"] else ""),
        f"{s.get('n_particles', '?')} grains, {dim}D{thick}, {s.get('steps', 0)} steps, "
        f"t = {s.get('time', 0.0):.6g} s, {remaps} Lees-Edwards remap{'' if remaps == 1 else 's'}, "
        f"{s.get('rebuilds', 0)} neighbour-list rebuilds",
        "stages:",
    ]
    for r in s.get("stages", []):
        lines.append(f"  {r['index']} {r['name']:<14} {r['steps']:>8} steps  t {r['time']:.5g} s  "
                     f"end: {r['end_reason']:<12} strain [–]: {_fmt_strain(r['strain'])}")
    sp = None
    with contextlib.suppress(Exception):  # the summary must never fail on a damaged log
        sp = shear_plateau(result.out_dir)
    if sp is not None:
        c = sp["component"]
        dphi = sp["packing_fraction"] - sp["packing_fraction_start"]
        tau_def = f"{'-' if sp['gamma_to'] > 0 else '+'}sigma_{c}"
        lines += [
            f"shear plateau (stage '{sp['stage']}', the last {100 * (1 - PLATEAU_FROM):.0f} % of its strain: "
            f"gamma_{c} {sp['gamma_from']:.3f} to {sp['gamma_to']:.3f} [–], mean of {sp['rows']} log rows):",
            f"  mu* = tau / sigma_n = {sp['mu']:.3f} [–]   (standard deviation over the rows {sp['mu_std']:.3f} [–])",
            f"  tau = {tau_def} = {sp['tau']:.5g} Pa,  sigma_n = sigma_{sp['normal']} = {sp['sigma_n']:.5g} Pa,  "
            f"p = {sp['p']:.5g} Pa",
            f"  packing fraction phi = {sp['packing_fraction']:.4f} [–], {sp['packing_fraction_start']:.4f} [–] at "
            f"the stage start: {'dilated' if dphi < 0 else 'compacted'} by {abs(dphi):.4f} [–]",
            f"  coordination {sp['coordination']:.3f} contacts per grain",
        ]
    if "p" in f:
        st = ", ".join(f"{k} {v:.5g} Pa" for k, v in f["stress"].items())
        qp = f["q_over_p"]
        lines.append(f"final (last step): stress [{st}]")
        lines.append(f"  p {f['p']:.5g} Pa, q {f['q']:.5g} Pa, q/p {'n/a' if qp is None else f'{qp:.4f}'} [–]")
        lines.append(f"  packing fraction {f['packing_fraction']:.4f} [–], coordination {f['coordination']:.3f} "
                     f"contacts per grain ({f['n_contacts']} force-bearing contacts)")
        lines.append(f"  max overlap {f['max_overlap']:.3g} m, {f['iterations']} solver iterations in the last step")
    if t:
        sps = t.get("steps_per_s")
        sim = t.get("simulation_s")
        tot = t.get("total_s")
        parts = [f"JIT/cache {t.get('jit_s', 0.0):.2f} s"]
        if sim is not None:
            parts.append(f"simulation {sim:.2f} s ({sps or 0:.1f} steps/s)")
        if tot is not None:
            parts.append(f"total {tot:.2f} s")
        lines.append("wall time: " + ", ".join(parts))
    print("\n".join(lines), file=file)
