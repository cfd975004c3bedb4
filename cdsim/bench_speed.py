"""Speed benchmark (issues 6 and 12): dense packings under quasi-static simple shear, N = 10^3 .. 10^5, disks or
spheres.

``cdsim bench speed [--dimension 3] [--quick] [--out DIR] [--sizes ...]`` (or ``python scripts/bench_speed.py``)
writes speed.md and speed.csv (one row per N, one row per variant measurement) into the report folder.

Scene: grains of radius uniform in [0.8, 1.2] mm, density 2600, mu = 0.5, dt = 2e-4 s, solver tolerance from
the config default, simple shear at an xy rate of 1 /s (inertial number I ~ 1e-3: 5000 steps per unit
strain). 2D: fully strain-controlled (xx, yy fixed). 3D: at constant sigma_yy = 1e4 Pa (yy stress-controlled,
so the cell is a body of the sweep), xx, zz, xz, yz fixed.

Preparation (cached in <out>/packings, reused): a gas from the generator (packing fraction 0.8 in 2D, 0.4 in
3D), compressed isotropically at p = 1e4 Pa (every component stress-controlled, 300 steps) and sheared for
200 steps under the benchmark controls: a dense sheared packing at the frictional jamming density of its
pressure (2D phi ~ 0.81, Z ~ 2.4; 3D phi ~ 0.58, Z ~ 4.2), not a steady state. N = 10^5 is the 10^4 packing
tiled (TILED), sheared 10 steps: a direct preparation costs more than the whole benchmark.

Everything is measured through Stepper.step (cdsim/step.py) with a wrapped backend: :class:`TimedPhases`
forwards every phase function of cdsim/phases.py, times them (and the neighbour-list rebuilds of the
Stepper's detector) and counts warm-started contacts from the Contacts arrays (P_n > 0 after the narrow
phase, and still > 0 after the solve). Times are process CPU time (wall time is reported beside it): on a
shared machine the wall time also counts the time slices other processes take. Variant comparisons are
interleaved in one process on the same captured contact problems (:class:`CapturePhases`: copies of the
Contacts, velocities and cell the solve phase received), so that the machine's noise (a shared 2-core box)
hits them alike; medians of repeats are reported. The d = 2 specialised and parallel detection kernels and the
2-thread paths are measured in 2D only.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

P0 = 1.0e4
RHO = 2600.0
RATE = 1.0
DT = 2.0e-4
RADIUS = {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}
SIZES = (1000, 10000, 100000)
#: packing fraction of the generated gas per dimension (the 3D generator reaches about 0.4)
GAS_PHI = {2: 0.8, 3: 0.4}
#: (d, N) -> (prepared N, tiles per axis, shear steps after tiling): 10^5 grains are a tiled 10^4 packing (a
#: genuine one costs more than the whole benchmark in its compression: docs/performance.md)
TILED = {(2, 100000): (10000, (2, 5), 10), (3, 100000): (10000, (2, 5, 1), 10)}
#: (d, N) -> (compression steps, shear steps) where the default (300, 200) does not apply
PREP: dict = {}
#: the largest N per dimension with the frictionless scene, the accelerators, the solve variants on captured
#: problems (3D: time on a 2-core machine)
FRICTIONLESS_MAX = {2: 10000, 3: 1000}
ACCELERATORS_MAX = {2: 10000, 3: 1000}
VARIANTS_MAX = {2: 100000, 3: 100000}
#: the phase functions of a backend (cdsim/phases.py), all forwarded and timed by TimedPhases
PHASES = ("kinetic", "free_velocities", "narrow_phase", "warm_start", "solve", "contact_report", "store_warm_start",
          "integrate_positions", "remap", "remove_drift", "velocity_jump")


# --------------------------------------------------------------------------- cases and preparation
def case_dict(n: int, friction: float, seed: int, stages: list, threads: int = 1, dim: int = 2) -> dict:
    return {
        "simulation": {"dimension": dim, "seed": seed, "dt": DT},
        "particles": {"count": n, "density": RHO, "radius": dict(RADIUS)},
        "contact": {"friction": friction},
        "cell": {"packing_fraction": GAS_PHI[dim]},
        # reduction 0: the preparations of docs/performance.md and docs/solver.md were made without the reduction
        # condition, which the default ("auto") now takes in their compression stages
        "solver": {"max_iterations": 5000, "threads": threads, "reduction": 0.0},
        "stages": stages,
    }


def _components(dim: int):
    from cdsim.config import COMPONENTS

    return COMPONENTS[dim]


def iso_stage(dim: int = 2):
    control = {c: {"stress": P0 if c[0] == c[1] else 0.0} for c in _components(dim)}
    return {"name": "compress", "until": {"steps": 1}, "control": control}


def shear_stage(dim: int = 2):
    """Simple shear at xy rate RATE. 2D: fully strain-controlled (xx, yy fixed; the scene of the published 2D
    table). 3D: at constant sigma_yy = P0 (yy stress-controlled: the cell body is in the sweep), xx, zz, xz, yz
    fixed."""
    control = {c: {"strain_rate": RATE if c == "xy" else 0.0} for c in _components(dim)}
    if dim == 3:
        control["yy"] = {"stress": P0}
    return {"name": "shear", "until": {"steps": 1}, "control": control}


def make_stepper(case, st, stage: int = 0, backend=None):
    from cdsim.control import stage_control
    from cdsim.step import Stepper

    stp = Stepper(case, st) if backend is None else Stepper(case, st, backend=backend)
    stp.set_stage(*stage_control(case, stage, st.radius, st.cell_mass), solver=case.stage_solver(stage))
    return stp


def prepare(n: int, friction: float, seed: int, folder: Path, n_compress: int, n_shear: int, log=print,
            dim: int = 2):
    """A dense sheared packing (see module doc), cached as a cdsim checkpoint in folder."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state
    from cdsim.io.checkpoint import load_state, save_state
    from cdsim.renumber import SPATIAL_ORDER_MIN, spatially_ordered

    folder.mkdir(parents=True, exist_ok=True)
    tag = "" if dim == 2 else f"{dim}d_"
    order = "_bin" if n >= SPATIAL_ORDER_MIN else ""   # renumbered as a run renumbers it (cdsim.renumber)
    path = folder / f"packing_{tag}N{n}_mu{friction:g}_s{seed}_c{n_compress}_s{n_shear}{order}.h5"
    case = case_from_dict(case_dict(n, friction, seed, [iso_stage(dim), shear_stage(dim)], dim=dim))
    if path.exists():
        st, _ = load_state(path)
        return case, st
    if (dim, n) in TILED:
        base, reps, n_more = TILED[(dim, n)]
        _, st0 = prepare(base, friction, seed, folder, *_settings(False, base, dim)["prep"], log=log, dim=dim)
        # the numbering a run of this size starts with (cdsim.renumber: bin order from 16384 grains)
        st = spatially_ordered(tile(st0, *reps))
        stp = make_stepper(case, st, 1)
        t0 = time.perf_counter()
        for _ in range(n_more):
            rep = stp.step(st)
        log(f"  N={n}: {base} grains tiled {' x '.join(map(str, reps))}, sheared {n_more} steps, "
            f"Z={rep.coordination:.2f} ({time.perf_counter() - t0:.1f} s)")
        save_state(st, path)
        return case, st
    every = 100 if n >= 10000 else 0   # progress lines for the long preparations

    def progress(k, stp, rep, what):
        if every and (k + 1) % every == 0:
            log(f"    {what} {k + 1}: phi={stp.packing_fraction(st):.4f} Z={rep.coordination:.2f} "
                f"iterations={rep.iterations} ({time.perf_counter() - t0:.1f} s)")

    t0 = time.perf_counter()
    if n_shear > 0 and n_compress > 0:
        # the compressed packing is cached too (the same state as without the cache: checkpoints are exact)
        _, st = prepare(n, friction, seed, folder, n_compress, 0, log=log, dim=dim)
    else:
        st = spatially_ordered(initial_state(case))
        log(f"  prepare N={n} mu={friction:g}: gas at phi {GAS_PHI[dim]} in {time.perf_counter() - t0:.1f} s")
        stp = make_stepper(case, st, 0)
        for k in range(n_compress):
            progress(k, stp, stp.step(st), "compression step")
        log(f"  compressed {n_compress} steps, phi={stp.packing_fraction(st):.4f} "
            f"({time.perf_counter() - t0:.1f} s)")
        st.hdot[:] = 0.0
        if n_shear == 0:
            save_state(st, path)
            return case, st
    stp = make_stepper(case, st, 1)
    for k in range(n_shear):
        rep = stp.step(st)
        progress(k, stp, rep, "shear step")
    log(f"  sheared {n_shear} steps, phi={stp.packing_fraction(st):.4f}, Z={rep.coordination:.2f} "
        f"({time.perf_counter() - t0:.1f} s)")
    save_state(st, path)
    return case, st


def tile(st, *reps: int):
    """The periodic packing st repeated reps[a] times along each axis a (cell h diag(reps)), with its Verlet
    pairs and their warm-start impulses (and tangents) carried over: a dense packing of prod(reps) N grains
    without a long preparation. The copies are identical at first; the Gauss-Seidel order (by bin over the
    whole cell) differs from copy to copy, so they part at round-off level and the solver sees the whole
    system."""
    from cdsim.control import auto_cell_mass
    from cdsim.renumber import swapped_warm_start
    from cdsim.state import PairList, SimState

    d = st.dim
    if len(reps) != d:
        raise ValueError(f"tile: {len(reps)} repetitions for a {d}D state")
    n = st.n
    R = np.array(reps, np.int64)
    K = int(np.prod(R))
    D = np.diag(R.astype(float))
    # copy c at lattice position cps[c] (x fastest)
    cps = np.stack(np.unravel_index(np.arange(K), tuple(reps[::-1])), 1)[:, ::-1]
    s = np.concatenate([(st.s + c) / R for c in cps])
    rep = lambda x: np.concatenate([x] * K)  # noqa: E731
    p = st.pairs
    m = p.n
    pi, pj, sh = p.pi[:m].astype(np.int64), p.pj[:m].astype(np.int64), p.shift[:m].astype(np.int64)
    stride = np.concatenate([[1], np.cumprod(R[:-1])])
    new_i, new_j, new_s, swaps = [], [], [], []
    for c, a in enumerate(cps):
        a2 = a[None, :] + sh
        cj = ((a2 % R) * stride).sum(1)
        gi = c * n + pi
        gj = cj * n + pj
        gs = a2 // R
        swap = gi > gj   # keep pi < pj: the same pair seen from j (its warm start: swapped_warm_start)
        gi2 = np.where(swap, gj, gi)
        gj2 = np.where(swap, gi, gj)
        gs[swap] *= -1
        new_i.append(gi2)
        new_j.append(gj2)
        new_s.append(gs)
        swaps.append(swap)
    pairs = PairList.empty(d, int(K * m * 1.3) + 16)
    M = K * m
    pairs.pi[:M] = np.concatenate(new_i)
    pairs.pj[:M] = np.concatenate(new_j)
    pairs.shift[:M] = np.concatenate(new_s)
    pairs.P[:M] = rep(p.P[:m])
    pairs.tangent[:M] = rep(p.tangent[:m])
    swapped_warm_start(pairs, np.concatenate(swaps))
    pairs.n = M
    pairs.margin = p.margin
    h = st.h @ D
    out = SimState(dim=d, s=s, v=rep(st.v), w=rep(st.w), radius=rep(st.radius), mass=rep(st.mass),
                   inertia=rep(st.inertia), ids=np.arange(K * n, dtype=np.int64), image=np.zeros((K * n, d), np.int64),
                   disp=rep(st.disp), h=h, hdot=st.hdot @ D, T_acc=np.eye(d, dtype=np.int64), h0_run=h.copy(),
                   h0_stage=h.copy(), h_ref=st.h_ref @ D, pairs=pairs, dt_prev=st.dt_prev)
    out.cell_mass = auto_cell_mass(out.mass, out.radius, out.h)
    return out


def locality(case, st, repeats: int, random_order: bool = False) -> dict:
    """ns per contact update of the default solve: the packing's numbering (the generator's, random in space;
    a tiled packing: copy by copy) vs grains renumbered by bin and, with random_order, renumbered at random
    (the numbering a genuine packing of that size would have), on the first captured problems of each
    (interleaved repeats)."""
    from cdsim.renumber import renumber, renumber_by_bin

    states = {"generator_order": st, "bin_order": renumber_by_bin(st)}
    if random_order:
        states["random_order"] = renumber(st, np.random.default_rng(1).permutation(st.n))
    pbs = {k: capture_problems(case, s, 2) for k, s in states.items()}
    t: dict = {k: [] for k in states}
    for _ in range(repeats):
        for q in range(2):
            for k in states:
                x = pbs[k][q]
                it, dt_, _ = solve_variant(x, "forward", x.tol, 5000)
                t[k].append(dt_ / (it * x.n))
    return {f"{k}_ns_per_update": 1e9 * float(np.median(v)) for k, v in t.items()}


def clone(st):
    return copy.deepcopy(st)


# --------------------------------------------------------------------------- wrapped backends
class Backend:
    """A backend that forwards every phase function to ``base`` (cdsim.phases by default): the Stepper calls
    ``backend.<phase>(...)``, so a subclass sees (and may time or copy) every phase's arguments."""

    def __init__(self, base=None):
        if base is None:
            from cdsim import phases as base
        self.base = base

    def __getattr__(self, name: str) -> Any:
        if name == "base":   # not set yet (copy / pickle): no recursion
            raise AttributeError(name)
        return getattr(self.base, name)


class TimedPhases(Backend):
    """Times every phase of ``base`` (accumulated until ``reset``: ``times`` the process CPU time, ``wall`` the
    wall-clock time [s]), the neighbour-list rebuilds of a watched detector (key ``"detect"``), and counts the
    warm-started contacts of the last step: ``n_warm`` (P_n > 0 after the narrow phase, i.e. carried over from
    the previous step) and ``n_warm_hit`` (of those, still P_n > 0 after the solve). The counts are taken
    outside the timed calls. CPU time is the measure on a shared machine: wall time also counts the time
    slices other processes take from this one (see the module doc)."""

    def __init__(self, base=None):
        super().__init__(base)
        for name in PHASES:
            if name not in ("narrow_phase", "solve"):
                setattr(self, name, self._timed(name))
        self.reset()

    def reset(self) -> None:
        self.times = dict.fromkeys((*PHASES, "detect"), 0.0)
        self.wall = dict.fromkeys((*PHASES, "detect"), 0.0)
        self.n_warm = 0
        self.n_warm_hit = 0
        self._warm = None

    def _add(self, name: str, t0: tuple[float, float]) -> None:
        self.times[name] += time.process_time() - t0[0]
        self.wall[name] += time.perf_counter() - t0[1]

    def _timed(self, name: str):
        f = getattr(self.base, name)

        def call(*args, **kwargs):
            t0 = _tic()
            out = f(*args, **kwargs)
            self._add(name, t0)
            return out

        call.__name__ = name
        return call

    def narrow_phase(self, pairs, C, *args, **kwargs):
        t0 = _tic()
        out = self.base.narrow_phase(pairs, C, *args, **kwargs)
        self._add("narrow_phase", t0)
        n = out[0]
        self._warm = C.P[:n, 0] > 0.0
        self.n_warm = int(np.count_nonzero(self._warm))
        return out

    def solve(self, n, C, *args, **kwargs):
        t0 = _tic()
        out = self.base.solve(n, C, *args, **kwargs)
        self._add("solve", t0)
        if self._warm is not None and self._warm.shape[0] == n:
            self.n_warm_hit = int(np.count_nonzero(self._warm & (C.P[:n, 0] > 0.0)))
        return out

    def watch(self, detector) -> None:
        """Time detector.rebuild (the Stepper's neighbour-list rebuilds) under the key "detect"."""
        rebuild = detector.rebuild

        def timed_rebuild(st, margin):
            t0 = _tic()
            rebuild(st, margin)
            self._add("detect", t0)

        detector.rebuild = timed_rebuild


def _tic() -> tuple[float, float]:
    """(process CPU time, wall time) now."""
    return time.process_time(), time.perf_counter()


def cpu_time_of(threads: int):
    """The clock of a measurement: process CPU time for serial code, wall time for a multi-threaded one (process
    time would add up the threads)."""
    return time.process_time if threads <= 1 else time.perf_counter


# --------------------------------------------------------------------------- per-step measurement
def run_steps(case, st, nsteps: int, threads: int = 1, tangential=None):
    """Step a copy of st under the shear controls; returns per-step records and the stepper.

    tangential: None keeps the Stepper's choice (the normal-only sweep when mu = 0); True forces the full
    (frictional) sweep at mu = 0, for the comparison. Records: cpu and wall (the step's process CPU and wall
    time), detect (neighbour-list rebuild), narrow (narrow phase + free velocities + warm start), solve, rest
    (the remainder of the step), the time of every phase (``phase_<name>``), all CPU time [s] (with 2 threads
    the CPU time of both), solve_wall; iterations, contact counts, warm-start counts, residual."""
    c = case.model_copy(update={"solver": case.solver.model_copy(update={"threads": threads})})
    st = clone(st)
    tp = TimedPhases()
    stp = make_stepper(c, st, 1, backend=tp)
    tp.watch(stp.detector)
    if tangential is not None:
        stp.tangential = bool(tangential) or stp.mu != 0.0
    recs = []
    for _ in range(nsteps):
        tp.reset()
        t0 = _tic()
        rep = stp.step(st)
        cpu = time.process_time() - t0[0]
        wall = time.perf_counter() - t0[1]
        T = tp.times
        narrow = T["narrow_phase"] + T["free_velocities"] + T["warm_start"]
        recs.append(dict(cpu=cpu, wall=wall, detect=T["detect"], narrow=narrow, solve=T["solve"],
                         solve_wall=tp.wall["solve"], rest=cpu - T["detect"] - narrow - T["solve"],
                         phase_other=cpu - sum(T.values()), iters=rep.iterations,
                         n_active=rep.n_active, n_contacts=rep.n_contacts, rebuilt=rep.rebuilt,
                         warm=tp.n_warm, warm_hit=tp.n_warm_hit, residual=rep.residual,
                         **{f"phase_{k}": v for k, v in T.items()}))
    return recs, stp, st


def rebuild_time(st, threads: int, kernel: str | None, repeats: int):
    """Median time (CPU; wall with threads) of a full neighbour-list rebuild (binning + candidate pairs +
    warm-start transfer)."""
    from cdsim.detect import Detector

    clock = cpu_time_of(threads)
    times = []
    for _ in range(repeats):
        s2 = clone(st)
        det = Detector(st.dim, s2.n, threads=threads)
        if kernel:
            det.kernel = kernel
        det.capacity = max(det.capacity, int(st.pairs.n * 1.3))
        t0 = clock()
        det.rebuild(s2, st.pairs.margin)
        times.append(clock() - t0)
    return float(np.median(times)), s2.pairs.n


def detection_kernel_time(st, repeats: int, kernel: str = "2d") -> float:
    """Median time (CPU; wall for the parallel kernel) of the detection kernels alone (binning + candidate pairs
    into preallocated arrays); kernel: 2d (the 2D default), parallel (2D, numba prange) or generic (any d, the 3D
    default)."""
    from cdsim.cell import perpendicular_widths
    from cdsim.core.broadphase import (
        bin_particles,
        candidate_pairs,
        candidate_pairs_2d,
        candidate_pairs_parallel_2d,
        neighbour_offsets,
    )

    d = st.dim
    if kernel != "generic" and d != 2:
        raise ValueError(f"detection kernel {kernel!r} is 2D only")
    margin = st.pairs.margin
    cutoff = 2.0 * float(st.radius.max()) + margin
    nbins = np.maximum(1, np.floor(perpendicular_widths(st.h) / cutoff)).astype(np.int64)
    bin_of = np.zeros(st.n, np.int64)
    order = np.zeros(st.n, np.int64)
    bin_start = np.zeros(int(np.prod(nbins)) + 1, np.int64)
    cap = int(st.pairs.n * 1.5) + 16
    pi, pj, sh = np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, d), np.int32)
    counts = np.zeros(st.n + 1, np.int64)
    offsets = neighbour_offsets(d)
    clock = cpu_time_of(2 if kernel == "parallel" else 1)
    ts = []
    for _ in range(repeats + 1):
        t0 = clock()
        bin_particles(st.s, nbins, bin_of, bin_start, order)
        if kernel == "parallel":
            candidate_pairs_parallel_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, counts,
                                        pi, pj, sh)
        elif kernel == "generic":
            candidate_pairs(st.s, st.radius, st.h, nbins, offsets, margin, bin_of, bin_start, order, pi, pj, sh)
        else:
            candidate_pairs_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, pi, pj, sh)
        ts.append(clock() - t0)
    return float(np.median(ts[1:]))


def peak_memory(case, st) -> tuple[float, float]:
    """(peak bytes traced while building a stepper and doing 2 steps, bytes of the state's arrays)."""
    s2 = clone(st)
    state_bytes = sum(getattr(s2, k).nbytes for k in ("s", "v", "w", "radius", "mass", "inertia", "ids", "image",
                                                       "disp"))
    p = s2.pairs
    state_bytes += p.pi.nbytes + p.pj.nbytes + p.shift.nbytes + p.P.nbytes + p.tangent.nbytes
    tracemalloc.start()
    stp = make_stepper(case, s2, 1)
    stp.step(s2)
    stp.step(s2)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return float(peak + state_bytes), float(state_bytes)


# --------------------------------------------------------------------------- captured contact problems
def _rows(C, n: int):
    """A copy of the first n rows of every array of a Contacts (J stays (1, d, d) when the cell is off)."""
    cap = C.capacity
    return type(C)(*(a[:n].copy() if a.shape[0] == cap else a.copy() for a in C))


def _cell_copy(cell):
    from cdsim.state import CellBody

    return CellBody(cell.hdot.copy(), cell.hdot_raw.copy(), cell.bound.copy(), cell.comps.copy(), cell.mask.copy(),
                    float(cell.inv_mh))


@dataclass
class Problem:
    """One step's contact problem, as the solve phase saw it (copies), after the warm start was applied."""

    n: int
    C: Any             # Contacts with n rows; C.P is the warm start
    v0: np.ndarray     # velocities with the warm start applied
    w0: np.ndarray     # (N, 3)
    v_free: np.ndarray
    w_free: np.ndarray
    inv_m: np.ndarray
    inv_I: np.ndarray  # noqa: N815
    cell: Any          # CellBody at the start of the solve
    s: np.ndarray      # reduced positions (strip blocks)
    mu: float
    tol: float

    @property
    def dim(self) -> int:
        return self.v0.shape[1]

    @property
    def hdot(self) -> np.ndarray:
        return self.cell.hdot

    @property
    def P0(self) -> np.ndarray:  # noqa: N802
        """(n, d) the warm start [P_n, P_t1(, P_t2)]."""
        return self.C.P


class CapturePhases(Backend):
    """Forwards every phase to ``base`` and keeps a :class:`Problem` of every ``every``-th solve in ``problems``:
    the grains' free velocities (as the warm-start phase received them), the reduced positions (narrow
    phase) and, at the solve, the Contacts rows, velocities and cell."""

    def __init__(self, every: int = 1, base=None):
        super().__init__(base)
        self.every = int(every)
        self.problems: list[Problem] = []
        self.count = 0
        self._s = None
        self._free = None

    def narrow_phase(self, pairs, C, s, *args, **kwargs):
        self._s = s
        return self.base.narrow_phase(pairs, C, s, *args, **kwargs)

    def warm_start(self, n, C, v, w, *args, **kwargs):
        self._free = (v.copy(), w.copy())
        return self.base.warm_start(n, C, v, w, *args, **kwargs)

    def solve(self, n, C, v, w, inv_m, inv_I, cell, mu, tol, *args, **kwargs):
        if self.count % self.every == 0:
            self.problems.append(Problem(int(n), _rows(C, n), v.copy(), w.copy(), self._free[0], self._free[1],
                                         inv_m.copy(), inv_I.copy(), _cell_copy(cell), self._s.copy(), float(mu),
                                         float(tol)))
        self.count += 1
        return self.base.solve(n, C, v, w, inv_m, inv_I, cell, mu, tol, *args, **kwargs)


def capture_problems(case, st, nsteps: int, every: int = 1) -> list[Problem]:
    """Step a copy of st under the shear controls and keep the contact problem of every ``every``-th step."""
    st = clone(st)
    cap = CapturePhases(every)
    stp = make_stepper(case, st, 1, backend=cap)
    for _ in range(nsteps):
        stp.step(st)
    return cap.problems


def sheared_problems(dim: int, n: int, friction: float, count: int, folder: Path, seed: int = 1,
                     n_compress: int = 300, n_shear: int = 50, log=print, tile_reps: tuple | None = None):
    """The contact problems of ``count`` steps (every other step) of a dense packing sheared at constant
    sigma_yy: prepare's isotropic compression to P0 (cached in folder), then n_shear steps of xy shear with yy
    stress-controlled (the cell body in the solve) and the other components fixed. Returns (problems, info:
    coordination, packing fraction and sweeps of the last shear step). The scene of scripts/stopping_study.py,
    scripts/solver_methods.py and tests/test_stopping_rule.py. tile_reps: the packing of n / prod(tile_reps)
    grains compressed, tiled (tile), renumbered by bin (cdsim.renumber) and then sheared: a 10^5 problem
    without a 10^5 compression."""
    from cdsim.config import case_from_dict
    from cdsim.renumber import spatially_ordered

    if tile_reps:
        base = n // int(np.prod(tile_reps))
        _, st = prepare(base, friction, seed, folder, n_compress, 0, log=log, dim=dim)
        st = spatially_ordered(tile(st, *tile_reps))
        n = st.n
    else:
        _, st = prepare(n, friction, seed, folder, n_compress, 0, log=log, dim=dim)
    stage = shear_stage(dim)
    stage["control"]["yy"] = {"stress": P0}
    case = case_from_dict(case_dict(n, friction, seed, [iso_stage(dim), stage], dim=dim))
    st = clone(st)
    stp = make_stepper(case, st, 1)
    rep = None
    for _ in range(n_shear):
        rep = stp.step(st)
    info = {"Z": rep.coordination if rep else math.nan, "phi": stp.packing_fraction(st),
            "sweeps_at_default": rep.iterations if rep else 0}
    return capture_problems(case, st, 2 * count - 1, every=2), info


def _all_components(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(comps (ns, 2), mask (d, d)) of every upper-triangle component of the cell."""
    comps = np.array([(a, b) for a in range(dim) for b in range(a, dim)], np.int64)
    return comps, np.triu(np.ones((dim, dim)))


class Work:
    """Mutable copies of a problem for one solve: C (its P the warm start), v, w, cell."""

    def __init__(self, pb: Problem, mu: float | None = None, cell_on: bool = False, cell_off: bool = False):
        from cdsim.state import CellBody

        self.pb = pb
        self.C = pb.C._replace(P=pb.C.P.copy())
        self.v = pb.v0.copy()
        self.w = pb.w0.copy()
        self.mu = pb.mu if mu is None else mu
        c = pb.cell
        if cell_on and c.comps.shape[0] == 0:
            # a null cell: every component a body of the sweep, infinite mass (inv_mh = 0), no rate bound, zero
            # Jacobians: the cell branch of the sweep runs and changes nothing
            d = pb.dim
            comps, mask = _all_components(d)
            self.C = self.C._replace(J=np.zeros((pb.n, d, d)))
            c = CellBody(c.hdot, c.hdot_raw, np.full((d, d), np.inf), comps, mask, 0.0)
        elif cell_off and c.comps.shape[0] > 0:
            # the cell body taken out of the sweep (its rate frozen at the start-of-solve value): another
            # problem, measured for the cost per update of the cell branch only
            d = pb.dim
            c = CellBody(c.hdot, c.hdot_raw, c.bound, np.zeros((0, 2), np.int64), np.zeros((d, d)), 0.0)
        self.cell = _cell_copy(c)

    def anderson_work(self, period: int | None = None):
        """An anderson.AndersonWork for a solve of this problem (solver.acceleration = "anderson"; the
        frictionless layout when mu = 0, as the Stepper's)."""
        from cdsim.core import anderson

        nc = self.pb.dim if self.mu != 0.0 else 1
        kw = {} if period is None else {"period": period}
        return anderson.anderson_work(self.pb.n, nc, self.v.shape[0], self.pb.dim, **kw)

    @property
    def P(self) -> np.ndarray:  # noqa: N802
        return self.C.P

    @property
    def hdot(self) -> np.ndarray:
        return self.cell.hdot

    def r(self) -> np.ndarray:
        """The impulses as the r of cdsim/export_fc.py: contact blocks [P_n, P_t1(, P_t2)]."""
        return self.C.P.ravel().copy()

    def residual(self) -> float:
        """rms natural-map residual (velocity units, contact.natural_residual), per contact."""
        from cdsim.core.contact import DIM, natural_residual

        r2 = natural_residual(DIM[self.v.shape[1]], self.pb.n, self.C, self.mu, self.v, self.w, self.cell.hdot)
        return math.sqrt(r2 / max(1, self.pb.n))


#: the solve variants of solve_variant (see there)
VARIANTS = ("forward", "general", "reference", "cell_on", "cell_off", "symmetric", "shuffled", "identity_perm",
            "blocks")


def solve_variant(pb: Problem, variant: str, tol: float, max_it: int, min_it: int = 1, mu=None,
                  relax: float = 1.0, threads: int = 2):
    """Solve a copy of pb with a variant and the stopping rule of cdsim at tolerance tol, through the CPU
    backend's solve (cdsim/phases.py). Returns (iterations, seconds (CPU time; wall time for blocks), Work).
    Every variant runs the normal-only sweep when mu = 0, as the Stepper does, except ``general``.
    Variants: forward (the default: d-specialised sweep in the contact order), general (the frictional sweep
    even if mu = 0), reference (the generic reference sweep contact.sweep_reference, kernel 0), cell_on (the
    cell branch executed with a null cell, when the scene has none), cell_off (the stress-controlled cell body
    taken out of the sweep, when the scene has one: another problem, for the cost per update), symmetric
    (forward / backward), shuffled (a random contact order), identity_perm (the contact order through the index
    array), blocks (the strip-parallel sweep on
    ``threads`` threads, strip ordering included in the time; with a stress-controlled cell each strip sweeps
    with its own copy of the cell: sweep.sweep_blocks)."""
    from cdsim import phases
    from cdsim.core.sweep import strip_blocks

    if variant not in VARIANTS:
        raise ValueError(variant)
    wk = Work(pb, mu, cell_on=variant == "cell_on", cell_off=variant == "cell_off")
    n = pb.n
    tangential = wk.mu != 0.0 or variant == "general"
    kw: dict = {}
    if variant == "reference":
        kw["kernel"] = 0
    elif variant == "symmetric":
        kw["symmetric"] = True
    elif variant == "shuffled":
        kw["order"] = np.random.default_rng(0).permutation(n).astype(np.int64)
    elif variant == "identity_perm":
        kw["order"] = np.arange(n, dtype=np.int64)
    if variant == "blocks":
        import numba

        numba.set_num_threads(threads)
        perm = np.zeros(n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        part = np.zeros((threads, 4))
        t0 = time.perf_counter()
        strip_blocks(n, wk.C.i, wk.C.j, pb.s, threads, perm, bstart)
        it, conv, crit = phases.solve(n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, min_it, max_it,
                                      False, relax, tangential, order=perm, blocks=(bstart, threads, part))
        t = time.perf_counter() - t0
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    else:
        t0 = time.process_time()
        it, conv, crit = phases.solve(n, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, tol, min_it, max_it,
                                      False, relax, tangential, **kw)
        t = time.process_time() - t0
    return int(it), t, wk


def iterations_to_residual(pb: Problem, variant: str, target: float, max_it: int, mu=None, relax=1.0,
                           threads: int = 2):
    """Smallest iteration count k at which the variant's natural-map residual is <= target (k sweeps from
    the same start, found by running one sweep at a time and checking). None if not reached. Variants:
    forward, general, symmetric, blocks (its serial equivalent: the strip order, bitwise the same iterates)."""
    from cdsim import phases
    from cdsim.core import sweep
    from cdsim.core.contact import DIM
    from cdsim.core.sweep import strip_blocks

    wk = Work(pb, mu)
    n = pb.n
    kernel = phases.SWEEP_KERNEL[pb.dim]
    tangential = wk.mu != 0.0 or variant == "general"
    perm = np.zeros(0, np.int64)
    if variant == "blocks":
        perm = np.zeros(n, np.int64)
        strip_blocks(n, wk.C.i, wk.C.j, pb.s, threads, perm, np.zeros(threads + 2, np.int64))
    args = (perm, wk.C, wk.v, wk.w, pb.inv_m, pb.inv_I, wk.cell, wk.mu, relax, tangential)
    for k in range(1, max_it + 1):
        if variant == "symmetric" and k % 2 == 0:
            sweep.sweep(kernel, DIM[args[2].shape[1]], n - 1, -1, -1, *args)
        else:
            sweep.sweep(kernel, DIM[args[2].shape[1]], 0, n, 1, *args)
        if wk.residual() <= target:
            return k
    return None


def time_fixed_iterations(pb: Problem, variant: str, iters: int, relax=1.0, threads: int = 2, repeats: int = 3):
    """Median time of exactly `iters` sweeps of a variant (tolerance 0: no early stop)."""
    ts = []
    for _ in range(repeats):
        _, t, _ = solve_variant(pb, variant, 0.0, iters, min_it=iters, relax=relax, threads=threads)
        ts.append(t)
    return float(np.median(ts))


# --------------------------------------------------------------------------- JIT compile time
_PROBE = r"""
import time, sys
t0 = time.process_time()
from cdsim.bench_speed import _jit_probe
_jit_probe(int(sys.argv[1]))
t1 = time.process_time()
_jit_probe(int(sys.argv[1]))
t2 = time.process_time()
print((t1 - t0) - (t2 - t1))
"""


def _jit_probe(dim: int = 2):
    """A tiny shear run through every default kernel (generation, detection, narrow phase, solve, report)."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state

    case = case_from_dict(case_dict(60, 0.5, 3, [iso_stage(dim), shear_stage(dim)], dim=dim))
    st = initial_state(case)
    stp = make_stepper(case, st, 1)
    for _ in range(3):
        stp.step(st)


def jit_times(cache_dir: Path, dim: int = 2) -> tuple[float, float]:
    """(cold, cached) seconds of compilation: a fresh NUMBA_CACHE_DIR in a subprocess, then the same again.
    Each is the first-call CPU time minus the CPU time of a second identical call (import time included)."""
    import shutil

    shutil.rmtree(cache_dir, ignore_errors=True)   # cold: a cache folder that has never been filled
    cache_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), CDSIM_NUMBA_CACHE="1")
    out = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", _PROBE, str(dim)], env=env, capture_output=True, text=True,
                           timeout=900)
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        out.append(float(r.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


# --------------------------------------------------------------------------- machine
def machine() -> dict:
    import numba

    info = {"platform": platform.platform(), "python": platform.python_version(), "numba": numba.__version__,
            "numpy": np.__version__, "cpus": os.cpu_count(), "numba_threads": numba.config.NUMBA_NUM_THREADS}
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in lscpu.splitlines():
            k, _, v = line.partition(":")
            if k.strip() in ("Model name", "CPU(s)", "Thread(s) per core", "L1d cache", "L2 cache", "L3 cache",
                             "CPU max MHz"):
                info[k.strip()] = v.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        info["load_average_at_start"] = os.getloadavg()
    except OSError:
        pass
    return info


def fit_exponent(ns, ys) -> float:
    ns = np.asarray(ns, float)
    ys = np.asarray(ys, float)
    ok = (ns > 0) & (ys > 0)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(ns[ok]), np.log(ys[ok]), 1)[0])


# --------------------------------------------------------------------------- main
def _settings(quick: bool, n: int, dim: int = 2) -> dict:
    """prep = (compression steps, shear steps) of the preparation: the same in quick and full runs, so that
    they share the cached packings (PREP overrides it; a tiled size has none of its own)."""
    prep = PREP.get((dim, n), (300, 200) if (dim, n) not in TILED else (0, 0))
    big = n > 10000
    if quick:
        return dict(prep=prep, steps=3 if big else 10, repeats=2 if big else 3, threads_steps=3)
    # 12 steps at 10^5: the automatic alert follows the fastest grain, so the solver contacts per grain vary by
    # +-10 % from step to step (3.3-4.1 per sphere); 4 steps gave a median 12 % above the 10^4 one (noise)
    return dict(prep=prep, steps=12 if big else 30, repeats=3 if big else 5, threads_steps=3 if big else 8)


def preparation_note(dim: int, n: int) -> str:
    """How the packing of (dim, n) was made, for the report."""
    if (dim, n) in TILED:
        base, reps, n_more = TILED[(dim, n)]
        return f"tiled: the {base} packing x ({' x '.join(map(str, reps))}), sheared {n_more} steps"
    c, s = PREP.get((dim, n), (300, 200))
    return f"genuine: {c} compression + {s} shear steps"


def main(quick: bool = False, out: str | Path = "runs/bench_speed", sizes=None, skip_jit: bool = False,
         log=print, dim: int = 2) -> dict:
    """The whole benchmark into the report folder ``out``; dim = 3 runs it on spheres (module doc: the 3D
    scene shears at constant sigma_yy). In 3D the 2-thread paths are not measured (detection has no parallel
    3D kernel; the block-parallel sweep with the stress-controlled cell: scripts/solver_methods.py --threads), the
    frictionless scene and the accelerators only up to FRICTIONLESS_MAX / ACCELERATORS_MAX grains and the
    solve variants on captured problems up to VARIANTS_MAX grains (time)."""
    from cdsim.state import grain_volume

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = tuple(sizes or ((1000, 10000) if quick else SIZES))
    mach = machine()
    rows = []
    variants = []
    nan = float("nan")
    threads_on = dim == 2
    for n in sizes:
        t_size = time.perf_counter()
        cfg = _settings(quick, n, dim)
        log(f"N={n}: preparing ({preparation_note(dim, n)})")
        case, st = prepare(n, 0.5, 11, out / "packings", *cfg["prep"], log=log, dim=dim)
        fric0 = n <= FRICTIONLESS_MAX[dim]
        if fric0:
            case_f, st_f = prepare(n, 0.0, 11, out / "packings", *cfg["prep"], log=log, dim=dim)
        log(f"  measuring N={n}")
        # warm the kernels (also the variants) on this size
        run_steps(case, st, 1)
        if threads_on:
            run_steps(case, st, 1, threads=2)
        if fric0:
            run_steps(case_f, st_f, 1)
            run_steps(case_f, st_f, 1, tangential=True)
        # interleaved repeats: serial default, 2 threads; frictionless with/without the normal-only sweep
        res = {"serial": [], "threads2": [], "frictionless": [], "frictionless_general": []}
        for _ in range(cfg["repeats"]):
            res["serial"].append(run_steps(case, st, cfg["steps"])[0])
            if threads_on:
                res["threads2"].append(run_steps(case, st, cfg["threads_steps"], threads=2)[0])
            if fric0:
                res["frictionless"].append(run_steps(case_f, st_f, cfg["steps"])[0])
                res["frictionless_general"].append(run_steps(case_f, st_f, cfg["steps"], tangential=True)[0])

        def med(key, field, per=None, res=res):
            if not res[key]:
                return float("nan")
            vals = []
            for recs in res[key]:
                tot = sum(r[field] for r in recs)
                if per is None:
                    vals.append(tot / len(recs))
                else:
                    vals.append(tot / max(1, sum(per(r) for r in recs)))
            return float(np.median(vals))

        upd = lambda r: r["iters"] * r["n_active"]  # noqa: E731
        recs0 = res["serial"][0]
        nrep = max(cfg["repeats"], 7 if n <= 10000 else 3)
        default_kernel = "2d" if dim == 2 else "generic"
        t_rebuild, npairs = rebuild_time(st, 1, default_kernel, nrep)
        t_rebuild_gen = rebuild_time(st, 1, "generic", nrep)[0] if dim == 2 else t_rebuild
        t_rebuild_par = rebuild_time(st, 2, None, nrep)[0] if threads_on else nan
        t_kernel_gen = detection_kernel_time(st, nrep, "generic")
        t_kernel = detection_kernel_time(st, nrep) if dim == 2 else t_kernel_gen
        t_kernel_par = detection_kernel_time(st, nrep, "parallel") if threads_on else nan
        peak, state_bytes = peak_memory(case, st)
        steps_per_strain = 1.0 / (RATE * DT)
        phase_ms = {f"phase_ms_{k}": 1e3 * med("serial", f"phase_{k}") for k in (*PHASES, "detect")}
        phase_ms["phase_ms_other"] = 1e3 * med("serial", "phase_other")
        row = dict(
            N=n,
            prepared=preparation_note(dim, n),
            phi=round(float(grain_volume(st.radius, dim).sum() / abs(np.linalg.det(st.h))), 4),
            contacts_active=int(np.median([r["n_active"] for r in recs0])),
            Z=round(2 * float(np.median([r["n_contacts"] for r in recs0])) / n, 3),
            iters_per_step=float(np.mean([r["iters"] for recs in res["serial"] for r in recs])),
            updates_per_s=1.0 / med("serial", "solve", per=upd),
            ns_per_update=1e9 * med("serial", "solve", per=upd),
            s_per_step=med("serial", "cpu"),
            s_per_strain=med("serial", "cpu") * steps_per_strain,
            s_per_step_wall=med("serial", "wall"),
            cpu_share=med("serial", "cpu") / med("serial", "wall"),
            ns_per_update_wall=1e9 * med("serial", "solve_wall", per=upd),
            solve_frac=med("serial", "solve") / med("serial", "cpu"),
            detect_frac=med("serial", "detect") / med("serial", "cpu"),
            narrow_frac=med("serial", "narrow") / med("serial", "cpu"),
            narrow_us_per_particle=1e6 * med("serial", "narrow") / n,
            rest_us_per_particle=1e6 * med("serial", "rest") / n,
            rebuild_us_per_particle=1e6 * t_rebuild / n,
            rebuild_generic_us_per_particle=1e6 * t_rebuild_gen / n,
            rebuild_2threads_us_per_particle=1e6 * t_rebuild_par / n,
            detect_kernel_us_per_particle=1e6 * t_kernel / n,
            detect_kernel_2threads_us_per_particle=1e6 * t_kernel_par / n,
            detect_kernel_generic_us_per_particle=1e6 * t_kernel_gen / n,
            rebuilds_per_step=float(np.mean([r["rebuilt"] for recs in res["serial"] for r in recs])),
            warm_hit_rate=float(sum(r["warm_hit"] for r in recs0) / max(1, sum(r["n_contacts"] for r in recs0))),
            peak_bytes_per_particle=peak / n,
            state_bytes_per_particle=state_bytes / n,
            s_per_step_2threads=med("threads2", "wall"),
            speedup_2threads_step=med("serial", "wall") / med("threads2", "wall"),
            speedup_2threads_solve=med("serial", "solve_wall", per=upd) / med("threads2", "solve_wall", per=upd),
            iters_2threads=float(np.mean([r["iters"] for recs in res["threads2"] for r in recs]))
            if res["threads2"] else nan,
            frictionless_s_per_step=med("frictionless", "cpu"),
            frictionless_ns_per_update=1e9 * med("frictionless", "solve", per=upd),
            frictionless_general_ns_per_update=1e9 * med("frictionless_general", "solve", per=upd),
            frictionless_iters_per_step=float(np.mean([r["iters"] for recs in res["frictionless"] for r in recs]))
            if res["frictionless"] else nan,
            residual_median=float(np.median([r["residual"] for r in recs0])),
            **phase_ms,
        )
        log(f"  N={n}: {row['s_per_step']:.3g} s/step, {row['iters_per_step']:.0f} iterations/step, "
            f"{row['ns_per_update']:.1f} ns/update ({time.perf_counter() - t_size:.0f} s so far)")
        # cell branch and contact order, on captured problems (same problems for every variant). 2D: the scene
        # has no cell body, the cell branch runs with a null cell; 3D: the scene has one (sigma_yy), taken out
        if n <= VARIANTS_MAX[dim]:
            pbs = capture_problems(case, st, 3 if n <= 10000 else 2)
            cell_variant = "cell_on" if dim == 2 else "cell_off"
            t = {k: [] for k in ("forward", "reference", cell_variant, "identity_perm", "shuffled")}
            for _ in range(cfg["repeats"]):
                for pb in pbs:
                    for k in t:
                        it, dt_, _ = solve_variant(pb, k, pb.tol, 5000)
                        t[k].append(dt_ / (it * pb.n))
            ns = {k: 1e9 * float(np.median(v)) for k, v in t.items()}
            row.update(locality(case, st, cfg["repeats"], random_order=(dim, n) in TILED))
            row.update(cell_branch_ns_per_update=ns["cell_on"] if dim == 2 else ns["forward"],
                       plain_ns_per_update=ns["forward"] if dim == 2 else ns["cell_off"],
                       reference_sweep_ns_per_update=ns["reference"],
                       perm_identity_ns_per_update=ns["identity_perm"],
                       shuffled_ns_per_update=ns["shuffled"])
        rows.append(row)
        log("  " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}))
        if fric0 and n <= ACCELERATORS_MAX[dim]:
            variants += accelerators(n, case, st, case_f, st_f, quick, log)
        log(f"  N={n} done in {time.perf_counter() - t_size:.0f} s")
        # a partial report after every size (no exponents, no JIT yet): a long run that fails keeps its rows
        write_report(out, dict(machine=mach, rows=rows, variants=variants, exponents={}, python_overhead_s=nan,
                               jit_cold_s=None, jit_cached_s=None, quick=quick, dim=dim), figure=False)
    # Python-level overhead: a tiny system, where kernels cost ~ microseconds
    overhead = python_overhead(dim=dim)
    exps = {
        "per_iteration_vs_N": fit_exponent([r["N"] for r in rows], [r["ns_per_update"] * r["contacts_active"]
                                                                    for r in rows]),
        "per_detection_vs_N": fit_exponent([r["N"] for r in rows], [r["rebuild_us_per_particle"] * r["N"]
                                                                    for r in rows]),
        "detection_kernels_vs_N": fit_exponent([r["N"] for r in rows], [r["detect_kernel_us_per_particle"] * r["N"]
                                                                        for r in rows]),
        "narrow_phase_vs_N": fit_exponent([r["N"] for r in rows], [r["narrow_us_per_particle"] * r["N"]
                                                                   for r in rows]),
        "step_vs_N": fit_exponent([r["N"] for r in rows], [r["s_per_step"] for r in rows]),
    }
    jit = (None, None) if skip_jit else jit_times(out / "numba_cache_cold", dim)
    result = dict(machine=mach, rows=rows, variants=variants, exponents=exps, python_overhead_s=overhead,
                  jit_cold_s=jit[0], jit_cached_s=jit[1], quick=quick, dim=dim)
    write_report(out, result)
    return result


def python_overhead(n: int = 16, steps: int = 200, dim: int = 2) -> float:
    """Median CPU time of a step of 16 grains (kernels ~ us): the fixed Python cost of a step. The shear is
    strain-controlled in both dimensions (a 16-sphere gas under sigma_yy would shrink below two diameters)."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state

    shear = {"name": "shear", "until": {"steps": 1},
             "control": {c: {"strain_rate": RATE if c == "xy" else 0.0} for c in _components(dim)}}
    d = case_dict(n, 0.5, 5, [iso_stage(dim), shear], dim=dim)
    d["cell"] = {"packing_fraction": 0.5 if dim == 2 else 0.2}
    case = case_from_dict(d)
    st = initial_state(case)
    stp = make_stepper(case, st, 1)
    ts = []
    for _ in range(steps):
        t0 = time.process_time()
        stp.step(st)
        ts.append(time.process_time() - t0)
    return float(np.median(ts[10:]))


def accelerators(n, case, st, case_f, st_f, quick, log) -> list[dict]:
    """Convergence accelerators against plain NLGS at equal natural-map residual, frictional and frictionless:
    the residual plain NLGS reaches with cdsim's default stopping rule is the target of every variant."""
    out = []
    for label, c, s in (("mu=0.5", case, st), ("mu=0", case_f, st_f)):
        pbs = capture_problems(c, s, 12 if not quick else 2, every=3 if not quick else 1)
        for k, pb in enumerate(pbs):
            it0, _, wk = solve_variant(pb, "forward", pb.tol, 20000)
            target = wk.residual()
            for name, variant, relax in (("NLGS", "forward", 1.0), ("SOR 1.2", "forward", 1.2),
                                         ("SOR 1.5", "forward", 1.5), ("symmetric GS", "symmetric", 1.0),
                                         ("block-parallel (2 threads)", "blocks", 1.0)):
                if variant == "blocks" and pb.cell.comps.shape[0] > 0:
                    continue   # exact only without a stress-controlled cell (solve_variant)
                its = iterations_to_residual(pb, variant, target, 20000, relax=relax)
                t = time_fixed_iterations(pb, variant, its, relax=relax) if its else float("nan")
                out.append(dict(N=n, scene=label, problem=k, contacts=pb.n, variant=name,
                                iterations=its if its else -1, time_s=t, target_residual=target,
                                default_rule_iterations=it0))
        mine = [x for x in out if x["scene"] == label]
        names = list(dict.fromkeys(x["variant"] for x in mine))
        log(f"  accelerators N={n} {label}: " + ", ".join(
            f"{name}: {np.median([x['iterations'] for x in mine if x['variant'] == name]):.0f} it" for name in names))
    return out


# --------------------------------------------------------------------------- report
MAIN_COLS = [
    ("N", "N", "{:d}"), ("phi", "φ", "{:.3f}"), ("Z", "Z", "{:.2f}"), ("contacts_active", "solver contacts", "{:d}"),
    ("iters_per_step", "iterations/step", "{:.1f}"), ("updates_per_s", "contact updates/s", "{:.3g}"),
    ("ns_per_update", "ns/update", "{:.1f}"), ("s_per_step", "s/step", "{:.3g}"),
    ("s_per_strain", "s/unit strain", "{:.3g}"), ("s_per_step_wall", "wall s/step", "{:.3g}"),
    ("cpu_share", "CPU / wall", "{:.2f}"), ("solve_frac", "solve share", "{:.2f}"),
    ("rebuild_us_per_particle", "rebuild µs/particle", "{:.3f}"),
    ("detect_kernel_us_per_particle", "of which kernels µs/particle", "{:.3f}"),
    ("rebuilds_per_step", "rebuilds/step", "{:.3f}"),
    ("narrow_us_per_particle", "narrow phase µs/particle/step", "{:.3f}"),
    ("warm_hit_rate", "warm-start hit rate", "{:.3f}"),
    ("peak_bytes_per_particle", "peak bytes/particle", "{:.0f}"),
]
MODEL_COLS = [
    ("N", "N", "{:d}"),
    ("frictionless_ns_per_update", "μ=0, normal-only sweep ns/update", "{:.1f}"),
    ("frictionless_general_ns_per_update", "μ=0, full sweep ns/update", "{:.1f}"),
    ("plain_ns_per_update", "strain-controlled (no cell) ns/update", "{:.1f}"),
    ("reference_sweep_ns_per_update", "generic reference sweep (kernel 0) ns/update", "{:.1f}"),
    ("cell_branch_ns_per_update", "cell branch on ns/update", "{:.1f}"),
    ("detect_kernel_us_per_particle", "detection 2D kernel µs/particle", "{:.3f}"),
    ("detect_kernel_generic_us_per_particle", "detection d-generic kernel µs/particle", "{:.3f}"),
    ("perm_identity_ns_per_update", "Verlet order via index ns/update", "{:.1f}"),
    ("shuffled_ns_per_update", "shuffled order ns/update", "{:.1f}"),
    ("generator_order_ns_per_update", "grains in the run's order ns/update", "{:.1f}"),
    ("bin_order_ns_per_update", "grains renumbered by bin ns/update", "{:.1f}"),
    ("random_order_ns_per_update", "tiled packing renumbered at random ns/update", "{:.1f}"),
]
#: the same columns for 3D: no d = 2 detection kernel; the scene has a cell body (sigma_yy)
MODEL_COLS_3D = [
    ("N", "N", "{:d}"),
    ("frictionless_ns_per_update", "μ=0, normal-only sweep ns/update", "{:.1f}"),
    ("frictionless_general_ns_per_update", "μ=0, full sweep ns/update", "{:.1f}"),
    ("frictionless_iters_per_step", "μ=0 iterations/step", "{:.0f}"),
    ("plain_ns_per_update", "cell body taken out ns/update", "{:.1f}"),
    ("cell_branch_ns_per_update", "with the cell body (default) ns/update", "{:.1f}"),
    ("reference_sweep_ns_per_update", "generic reference sweep (kernel 0) ns/update", "{:.1f}"),
    ("perm_identity_ns_per_update", "contact order via index ns/update", "{:.1f}"),
    ("shuffled_ns_per_update", "shuffled order ns/update", "{:.1f}"),
    ("generator_order_ns_per_update", "grains in the run's order ns/update", "{:.1f}"),
    ("bin_order_ns_per_update", "grains renumbered by bin ns/update", "{:.1f}"),
    ("random_order_ns_per_update", "tiled packing renumbered at random ns/update", "{:.1f}"),
]
#: CPU time per step of every timed phase (TimedPhases), ms
PHASE_COLS = [("N", "N", "{:d}"), ("s_per_step", "s/step", "{:.3g}"),
              ("phase_ms_detect", "detection (rebuilds) ms", "{:.3g}"),
              ("phase_ms_narrow_phase", "narrow phase ms", "{:.3g}"),
              ("phase_ms_free_velocities", "free velocities ms", "{:.3g}"),
              ("phase_ms_warm_start", "warm start ms", "{:.3g}"),
              ("phase_ms_solve", "solve ms", "{:.4g}"),
              ("phase_ms_contact_report", "report ms", "{:.3g}"),
              ("phase_ms_store_warm_start", "store warm start ms", "{:.3g}"),
              ("phase_ms_integrate_positions", "positions ms", "{:.3g}"),
              ("phase_ms_kinetic", "kinetic sums ms", "{:.3g}"),
              ("phase_ms_other", "rest (Python, drift, remap, energy) ms", "{:.3g}"),
              ("detect_frac", "detection share", "{:.3f}"), ("narrow_frac", "narrow + warm start share", "{:.3f}"),
              ("solve_frac", "solve share", "{:.3f}")]
PAR_COLS = [
    ("N", "N", "{:d}"), ("s_per_step_wall", "1 thread wall s/step", "{:.3g}"),
    ("s_per_step_2threads", "2 threads wall s/step", "{:.3g}"),
    ("speedup_2threads_step", "step speed-up (wall)", "{:.2f}"),
    ("speedup_2threads_solve", "sweep speed-up (wall per update)", "{:.2f}"),
    ("iters_per_step", "iterations 1 thread", "{:.1f}"), ("iters_2threads", "iterations 2 threads", "{:.1f}"),
    ("rebuild_us_per_particle", "rebuild 1 thread µs/particle (CPU)", "{:.3f}"),
    ("rebuild_2threads_us_per_particle", "rebuild 2 threads µs/particle (wall)", "{:.3f}"),
    ("detect_kernel_us_per_particle", "detection kernels 1 thread µs/particle (CPU)", "{:.3f}"),
    ("detect_kernel_2threads_us_per_particle", "detection kernels 2 threads µs/particle (wall)", "{:.3f}"),
]


def _table(rows, cols) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "---|" * len(cols)
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in cols:
            v = r.get(key)
            cells.append("–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *body])


def accelerator_summary(variants: list[dict]) -> list[dict]:
    out = []
    keys = []
    for v in variants:
        k = (v["N"], v["scene"], v["variant"])
        if k not in keys:
            keys.append(k)
    for k in keys:
        vs = [v for v in variants if (v["N"], v["scene"], v["variant"]) == k]
        base = [b for b in variants if (b["N"], b["scene"], b["variant"]) == (k[0], k[1], "NLGS")]
        it = [v["iterations"] for v in vs]
        ratio_t = [v["time_s"] / b["time_s"] for v, b in zip(vs, base, strict=True) if v["iterations"] > 0]
        ratio_i = [v["iterations"] / b["iterations"] for v, b in zip(vs, base, strict=True) if v["iterations"] > 0]
        out.append(dict(N=k[0], scene=k[1], variant=k[2], problems=len(vs),
                        iterations=float(np.median(it)), failed=sum(1 for x in it if x < 0),
                        iter_ratio=float(np.median(ratio_i)) if ratio_i else float("nan"),
                        time_ratio=float(np.median(ratio_t)) if ratio_t else float("nan"),
                        time_ms=1e3 * float(np.median([v["time_s"] for v in vs]))))
    return out


def write_report(out: Path, res: dict, figure: bool = True) -> None:
    rows = res["rows"]
    with open(out / "speed.csv", "w", newline="") as f:
        keys = list(dict.fromkeys(k for r in rows for k in r))   # rows differ (variants measured up to a size)
        wr = csv.DictWriter(f, fieldnames=keys, restval="")
        wr.writeheader()
        for r in rows:
            wr.writerow(r)
    if res["variants"]:
        with open(out / "accelerators.csv", "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(res["variants"][0].keys()))
            wr.writeheader()
            for r in res["variants"]:
                wr.writerow(r)
    (out / "speed.json").write_text(json.dumps(res, indent=1, default=float), encoding="utf-8")
    m = res["machine"]
    dim = res.get("dim", 2)
    scene = "strain-controlled" if dim == 2 else "σ_yy = 10⁴ Pa stress-controlled, xx, zz, xz, yz fixed"
    lines = ["# cdsim speed benchmark", "",
             f"Machine: {m.get('Model name', '?')}, {m.get('CPU(s)', m.get('cpus'))} CPUs, "
             f"L2 {m.get('L2 cache', '?')}, L3 {m.get('L3 cache', '?')}; {m['platform']}; Python {m['python']}, "
             f"numba {m['numba']}, numpy {m['numpy']}; load average at start {m.get('load_average_at_start')}.",
             "", f"Dense {dim}D packings under quasi-static simple shear ({scene}, μ = 0.5, "
             "default tolerance), medians of interleaved repeats.", "", _table(rows, MAIN_COLS), "",
             *[f"* N = {r['N']}: {r.get('prepared', '?')}" for r in rows], "",
             "Fitted exponents (cost ∝ N^α): " + ", ".join(f"{k} α = {v:.3f}" for k, v in res["exponents"].items()),
             "", f"Python-level cost of a step (16 grains): {1e6 * res['python_overhead_s']:.0f} µs.",
             f"JIT compile time: cold {res['jit_cold_s']} s, cached {res['jit_cached_s']} s.", "",
             "## Phases (CPU time per step, TimedPhases)", "", _table(rows, PHASE_COLS), "",
             "## Model only what a scene needs", "", _table(rows, MODEL_COLS if dim == 2 else MODEL_COLS_3D), ""]
    if dim == 2:
        lines += ["## Two threads", "", _table(rows, PAR_COLS), ""]
    if res["variants"]:
        summ = accelerator_summary(res["variants"])
        cols = [("N", "N", "{:d}"), ("scene", "scene", "{}"), ("variant", "variant", "{}"),
                ("problems", "problems", "{:d}"), ("iterations", "median iterations", "{:.0f}"),
                ("failed", "not reached", "{:d}"), ("iter_ratio", "iterations / NLGS", "{:.2f}"),
                ("time_ratio", "time / NLGS", "{:.2f}"), ("time_ms", "median time ms", "{:.2f}")]
        lines += ["## Accelerators at equal natural-map residual", "",
                  "Target: the residual plain NLGS reaches with the default stopping rule on the same problem.",
                  "", _table(summ, cols), ""]
    (out / "speed.md").write_text("\n".join(lines), encoding="utf-8")
    if not figure:
        return
    try:
        plot_scaling(out, res)
    except Exception as e:  # noqa: BLE001 - a figure never fails the benchmark
        print(f"  (no figure: {e})")


def plot_scaling(out: Path, res: dict) -> None:
    """speed_scaling.png: time per sweep, per rebuild and per narrow phase against N, with a slope-1 guide."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    if len(rows) < 2:
        return
    N = np.array([r["N"] for r in rows], float)
    sweep = np.array([r["ns_per_update"] * r["contacts_active"] * 1e-9 for r in rows])
    rebuild = np.array([r["rebuild_us_per_particle"] * r["N"] * 1e-6 for r in rows])
    narrow = np.array([r["narrow_us_per_particle"] * r["N"] * 1e-6 for r in rows])
    fig, ax = plt.subplots(figsize=(5, 4))
    ex = res["exponents"]
    ax.loglog(N, sweep, "o-", label=f"one NLGS sweep (α = {ex['per_iteration_vs_N']:.2f})")
    ax.loglog(N, rebuild, "s-", label=f"neighbour-list rebuild (α = {ex['per_detection_vs_N']:.2f})")
    ax.loglog(N, narrow, "^-", label=f"narrow phase, per step (α = {ex['narrow_phase_vs_N']:.2f})")
    if all(r.get("bin_order_ns_per_update") is not None for r in rows):
        binned = np.array([r["bin_order_ns_per_update"] * r["contacts_active"] * 1e-9 for r in rows])
        ax.loglog(N, binned, "o--", color="C0", mfc="none",
                  label=f"sweep, grains renumbered by bin (α = {fit_exponent(N, binned):.2f})")
    ax.loglog(N, sweep[0] * N / N[0], "k:", lw=1, label="∝ N")
    ax.set_xlabel("N (grains)")
    ax.set_ylabel("CPU time [s]")
    ax.set_title(f"cdsim, dense {res.get('dim', 2)}D packing under shear")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "speed_scaling.png", dpi=120)
    plt.close(fig)
