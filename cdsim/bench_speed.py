"""Speed benchmark (issue 6): dense 2D packings under quasi-static simple shear, N = 10^3 .. 10^5.

``cdsim bench speed [--quick] [--out DIR] [--sizes ...]`` (or ``python scripts/bench_speed.py``) writes
speed.md and speed.csv (one row per N, one row per variant measurement) into the report folder.

Scene: bidisperse-ish disks (radius uniform in [0.8, 1.2] mm, density 2600), mu = 0.5, dt = 2e-4 s,
solver tolerance from the config default, simple shear fully strain-controlled (xx, yy fixed, xy at
1 /s, inertial number I ~ 1e-3: 5000 steps per unit strain).

Preparation (cached in <out>/packings, reused): a gas at packing fraction 0.8 from the generator,
compressed isotropically at p = 1e4 Pa (stress-controlled, a few hundred steps) and sheared for a few
hundred steps under the benchmark controls. This is a dense sheared packing (phi ~ 0.82-0.84, Z ~ 3),
not a steady state; the rate of contacts updates and the detection cost depend on density and contact
count, not on strain history. N = 10^5 uses fewer preparation steps (--quick: fewer everywhere).

Everything measured through Stepper.step (cdsim/step.py), which times its phases (detection, narrow
phase, solve, rest) and, with stats=True, counts warm-started contacts. Variant comparisons are
interleaved in one process on the same captured contact problems (copies of the solver's arrays), so
that the machine's noise (a shared 2-core box) hits them alike; medians of repeats are reported.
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

import numpy as np

P0 = 1.0e4
RHO = 2600.0
RATE = 1.0
DT = 2.0e-4
RADIUS = {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}
SIZES = (1000, 10000, 100000)
#: N -> (prepared N, tiles along x, along y, shear steps after tiling): 10^5 grains are a tiled 10^4 packing
TILED = {100000: (10000, 2, 5, 10)}


# --------------------------------------------------------------------------- cases and preparation
def case_dict(n: int, friction: float, seed: int, stages: list, threads: int = 1) -> dict:
    return {
        "simulation": {"dimension": 2, "seed": seed, "dt": DT},
        "particles": {"count": n, "density": RHO, "radius": dict(RADIUS)},
        "contact": {"friction": friction},
        "cell": {"packing_fraction": 0.8},
        "solver": {"max_iterations": 5000, "threads": threads},
        "stages": stages,
    }


def iso_stage():
    return {"name": "compress", "until": {"steps": 1},
            "control": {"xx": {"stress": P0}, "yy": {"stress": P0}, "xy": {"stress": 0.0}}}


def shear_stage():
    return {"name": "shear", "until": {"steps": 1},
            "control": {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0}, "xy": {"strain_rate": RATE}}}


def make_stepper(case, st, stage: int = 0):
    from cdsim.control import stage_control
    from cdsim.step import Stepper

    stp = Stepper(case, st)
    stp.set_stage(*stage_control(case, stage, st.radius, st.cell_mass))
    return stp


def prepare(n: int, friction: float, seed: int, folder: Path, n_compress: int, n_shear: int, log=print):
    """A dense sheared packing (see module doc), cached as a cdsim checkpoint in folder."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state
    from cdsim.io.checkpoint import load_state, save_state

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"packing_N{n}_mu{friction:g}_s{seed}_c{n_compress}_s{n_shear}.h5"
    case = case_from_dict(case_dict(n, friction, seed, [iso_stage(), shear_stage()]))
    if path.exists():
        st, _ = load_state(path)
        return case, st
    if n in TILED:
        base, kx, ky, n_more = TILED[n]
        _, st0 = prepare(base, friction, seed, folder, *_settings(False, base)["prep"], log=log)
        st = tile(st0, kx, ky)
        stp = make_stepper(case, st, 1)
        t0 = time.perf_counter()
        for _ in range(n_more):
            rep = stp.step(st)
        log(f"  N={n}: {base} grains tiled {kx} x {ky}, sheared {n_more} steps, Z={rep.coordination:.2f} "
            f"({time.perf_counter() - t0:.1f} s)")
        save_state(st, path)
        return case, st
    t0 = time.perf_counter()
    st = initial_state(case)
    log(f"  prepare N={n} mu={friction:g}: gas at phi 0.8 in {time.perf_counter() - t0:.1f} s")
    stp = make_stepper(case, st, 0)
    for _ in range(n_compress):
        stp.step(st)
    log(f"  compressed {n_compress} steps, phi={stp.packing_fraction(st):.4f} ({time.perf_counter() - t0:.1f} s)")
    st.hdot[:] = 0.0
    stp = make_stepper(case, st, 1)
    for _ in range(n_shear):
        rep = stp.step(st)
    log(f"  sheared {n_shear} steps, Z={rep.coordination:.2f} ({time.perf_counter() - t0:.1f} s)")
    save_state(st, path)
    return case, st


def tile(st, kx: int, ky: int):
    """The periodic packing st repeated kx x ky times (cell h diag(kx, ky)), with its Verlet pairs and their
    warm-start impulses carried over: a dense packing of kx ky N grains without a long preparation.
    The copies are identical at first; the Gauss-Seidel order (by bin over the whole cell) differs from copy
    to copy, so they part at round-off level and the solver sees the whole system."""
    from cdsim.control import auto_cell_mass
    from cdsim.state import PairList, SimState

    n = st.n
    K = kx * ky
    D = np.diag([float(kx), float(ky)])
    cps = [(a, b) for b in range(ky) for a in range(kx)]
    s = np.concatenate([np.stack([(st.s[:, 0] + a) / kx, (st.s[:, 1] + b) / ky], 1) for a, b in cps])
    rep = lambda x: np.concatenate([x] * K)  # noqa: E731
    p = st.pairs
    m = p.n
    pi, pj, sh = p.pi[:m].astype(np.int64), p.pj[:m].astype(np.int64), p.shift[:m].astype(np.int64)
    new_i, new_j, new_s = [], [], []
    for c, (a, b) in enumerate(cps):
        a2 = a + sh[:, 0]
        b2 = b + sh[:, 1]
        cj = (b2 % ky) * kx + (a2 % kx)
        gi = c * n + pi
        gj = cj * n + pj
        gs = np.stack([a2 // kx, b2 // ky], 1)
        swap = gi > gj   # keep pi < pj: the same pair seen from j (impulse components unchanged)
        gi2 = np.where(swap, gj, gi)
        gj2 = np.where(swap, gi, gj)
        gs[swap] *= -1
        new_i.append(gi2)
        new_j.append(gj2)
        new_s.append(gs)
    pairs = PairList.empty(2, int(K * m * 1.3) + 16)
    M = K * m
    pairs.pi[:M] = np.concatenate(new_i)
    pairs.pj[:M] = np.concatenate(new_j)
    pairs.shift[:M] = np.concatenate(new_s)
    pairs.Pn[:M] = rep(p.Pn[:m])
    pairs.Pt[:M] = rep(p.Pt[:m])
    pairs.n = M
    pairs.margin = p.margin
    h = st.h @ D
    out = SimState(dim=2, s=s, v=rep(st.v), w=rep(st.w), radius=rep(st.radius), mass=rep(st.mass),
                   inertia=rep(st.inertia), ids=np.arange(K * n, dtype=np.int64), image=np.zeros((K * n, 2), np.int64),
                   disp=rep(st.disp), h=h, hdot=st.hdot @ D, T_acc=np.eye(2, dtype=np.int64), h0_run=h.copy(),
                   h0_stage=h.copy(), h_ref=st.h_ref @ D, pairs=pairs, dt_prev=st.dt_prev)
    out.cell_mass = auto_cell_mass(out.mass, out.radius, out.h)
    return out


def renumber_by_bin(st):
    """A copy of st with the grains renumbered in cell-list bin order (neighbours close in memory), pairs
    and impulses carried over. The run's own numbering is the generator's (random in space)."""
    from cdsim.cell import perpendicular_widths
    from cdsim.core.broadphase import bin_particles

    out = clone(st)
    cutoff = 2.0 * float(st.radius.max()) + st.pairs.margin
    nbins = np.maximum(1, np.floor(perpendicular_widths(st.h) / cutoff)).astype(np.int64)
    bin_of = np.zeros(st.n, np.int64)
    order = np.zeros(st.n, np.int64)
    bin_particles(st.s, nbins, bin_of, np.zeros(int(np.prod(nbins)) + 1, np.int64), order)
    inv = np.empty(st.n, np.int64)
    inv[order] = np.arange(st.n)
    for k in ("s", "v", "w", "radius", "mass", "inertia", "ids", "image", "disp"):
        setattr(out, k, np.ascontiguousarray(getattr(st, k)[order]))
    p = out.pairs
    m = p.n
    a, b = inv[p.pi[:m]], inv[p.pj[:m]]
    swap = a > b
    p.pi[:m] = np.where(swap, b, a)
    p.pj[:m] = np.where(swap, a, b)
    p.shift[:m][swap] *= -1
    return out


def locality(case, st, repeats: int) -> dict:
    """ns per contact update of the default solve: the generator's numbering vs grains renumbered by bin,
    on the first captured problems of each (interleaved repeats)."""
    st2 = renumber_by_bin(st)
    pa = capture_problems(case, st, 2)
    pb_ = capture_problems(case, st2, 2)
    ta, tb = [], []
    for _ in range(repeats):
        for x, y in zip(pa, pb_, strict=True):
            it, t, _ = solve_variant(x, "forward", x.tol, 5000)
            ta.append(t / (it * x.n))
            it, t, _ = solve_variant(y, "forward", y.tol, 5000)
            tb.append(t / (it * y.n))
    return dict(generator_order_ns_per_update=1e9 * float(np.median(ta)),
                bin_order_ns_per_update=1e9 * float(np.median(tb)))


def clone(st):
    return copy.deepcopy(st)


# --------------------------------------------------------------------------- per-step measurement
def run_steps(case, st, nsteps: int, threads: int = 1, skip_tangential=None):
    """Step a copy of st under the shear controls; returns per-step records and the stepper."""
    c = case.model_copy(update={"solver": case.solver.model_copy(update={"threads": threads})})
    st = clone(st)
    stp = make_stepper(c, st, 1)
    if skip_tangential is not None:
        stp.skip_tangential = bool(skip_tangential) and stp.mu == 0.0
    stp.stats = True
    recs = []
    for _ in range(nsteps):
        t0 = time.perf_counter()
        rep = stp.step(st)
        wall = time.perf_counter() - t0
        td, tn, ts, tr = stp.last_times
        recs.append(dict(wall=wall, detect=td, narrow=tn, solve=ts, rest=tr, iters=rep.iterations,
                         n_active=rep.n_active, n_contacts=rep.n_contacts, rebuilt=rep.rebuilt,
                         warm=stp.n_warm, warm_hit=stp.n_warm_hit, residual=rep.residual))
    return recs, stp, st


def rebuild_time(st, threads: int, kernel: str | None, repeats: int):
    """Median wall time of a full neighbour-list rebuild (binning + candidate pairs + warm-start transfer)."""
    from cdsim.detect import Detector

    times = []
    for _ in range(repeats):
        s2 = clone(st)
        det = Detector(2, s2.n, threads=threads)
        if kernel:
            det.kernel = kernel
        det.capacity = max(det.capacity, int(st.pairs.n * 1.3))
        t0 = time.perf_counter()
        det.rebuild(s2, st.pairs.margin)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), s2.pairs.n


def detection_kernel_time(st, repeats: int, kernel: str = "2d") -> float:
    """Median time of the detection kernels alone (binning + candidate pairs into preallocated arrays);
    kernel: 2d (the default), parallel (2D, numba prange) or generic (any d)."""
    from cdsim.cell import perpendicular_widths
    from cdsim.core.broadphase import (
        bin_particles,
        candidate_pairs,
        candidate_pairs_2d,
        candidate_pairs_parallel_2d,
        neighbour_offsets,
    )

    margin = st.pairs.margin
    cutoff = 2.0 * float(st.radius.max()) + margin
    nbins = np.maximum(1, np.floor(perpendicular_widths(st.h) / cutoff)).astype(np.int64)
    bin_of = np.zeros(st.n, np.int64)
    order = np.zeros(st.n, np.int64)
    bin_start = np.zeros(int(np.prod(nbins)) + 1, np.int64)
    cap = int(st.pairs.n * 1.5) + 16
    pi, pj, sh = np.zeros(cap, np.int32), np.zeros(cap, np.int32), np.zeros((cap, 2), np.int32)
    counts = np.zeros(st.n + 1, np.int64)
    offsets = neighbour_offsets(2)
    ts = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        bin_particles(st.s, nbins, bin_of, bin_start, order)
        if kernel == "parallel":
            candidate_pairs_parallel_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, counts,
                                        pi, pj, sh)
        elif kernel == "generic":
            candidate_pairs(st.s, st.radius, st.h, nbins, offsets, margin, bin_of, bin_start, order, pi, pj, sh)
        else:
            candidate_pairs_2d(st.s, st.radius, st.h, nbins, margin, bin_of, bin_start, order, pi, pj, sh)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts[1:]))


def peak_memory(case, st) -> tuple[float, float]:
    """(peak bytes traced while building a stepper and doing 2 steps, bytes of the state's arrays)."""
    s2 = clone(st)
    state_bytes = sum(getattr(s2, k).nbytes for k in ("s", "v", "w", "radius", "mass", "inertia", "ids", "image",
                                                       "disp"))
    p = s2.pairs
    state_bytes += p.pi.nbytes + p.pj.nbytes + p.shift.nbytes + p.Pn.nbytes + p.Pt.nbytes
    tracemalloc.start()
    stp = make_stepper(case, s2, 1)
    stp.step(s2)
    stp.step(s2)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return float(peak + state_bytes), float(state_bytes)


# --------------------------------------------------------------------------- captured contact problems
@dataclass
class Problem:
    """One step's contact problem, as the solver saw it (copies), after the warm start was applied."""

    n: int
    arrays: dict      # ci, cj, nx, ny, dsx, dsy, rci, rcj, wn, wt, cn, ct (n,)
    Pn0: np.ndarray   # warm start
    Pt0: np.ndarray
    v0: np.ndarray    # velocities with the warm start applied
    w0: np.ndarray
    v_free: np.ndarray
    w_free: np.ndarray
    inv_m: np.ndarray
    inv_I: np.ndarray  # noqa: N815
    hdot: np.ndarray
    s: np.ndarray
    mu: float
    tol: float


def capture_problems(case, st, nsteps: int, every: int = 1) -> list[Problem]:
    """Step a copy of st under the shear controls and keep the contact problem of every ``every``-th step."""
    st = clone(st)
    stp = make_stepper(case, st, 1)
    out = []
    orig = stp._solve
    count = [0]

    def spy(st_, n_act, hdot, hdot_raw, hbound, cell_on, inv_mh):
        if count[0] % every == 0:
            names = ("ci", "cj", "nx", "ny", "dsx", "dsy", "rci", "rcj", "wn", "wt", "cn", "ct")
            arrays = {k: getattr(stp, k)[:n_act].copy() for k in names}
            out.append(Problem(n_act, arrays, stp.Pn[:n_act].copy(), stp.Pt[:n_act].copy(), st_.v.copy(),
                               st_.w.copy(), stp.v_free.copy(), stp.w_free.copy(), stp.inv_mass.copy(),
                               stp.inv_inertia.copy(), hdot.copy(), st_.s.copy(), stp.mu, stp.tol))
        count[0] += 1
        return orig(st_, n_act, hdot, hdot_raw, hbound, cell_on, inv_mh)

    stp._solve = spy
    for _ in range(nsteps):
        stp.step(st)
    return out


class Work:
    """Mutable copies of a problem for one solve."""

    def __init__(self, pb: Problem, mu: float | None = None):
        self.pb = pb
        self.a = pb.arrays
        self.Pn = pb.Pn0.copy()
        self.Pt = pb.Pt0.copy()
        self.v = pb.v0.copy()
        self.w = pb.w0.copy()
        self.mu = pb.mu if mu is None else mu
        self.hdot = pb.hdot.copy()
        self.hdot_raw = pb.hdot.copy()
        self.hbound = np.full((2, 2), np.inf)
        self.z = np.zeros(1)

    def common(self):
        a = self.a
        return (a["ci"], a["cj"], a["nx"], a["ny"], a["dsx"], a["dsy"], a["rci"], a["rcj"], a["wn"], a["wt"],
                a["cn"], a["ct"], self.Pn, self.Pt, self.mu, self.v, self.w, self.pb.inv_m, self.pb.inv_I)

    def residual(self) -> float:
        """rms natural-map residual (velocity units) / rms of q's normal part: a scale-free number."""
        from cdsim.core import cd2d

        a = self.a
        r2 = cd2d.natural_residual_2d(self.pb.n, a["ci"], a["cj"], a["nx"], a["ny"], a["dsx"], a["dsy"], a["rci"],
                                      a["rcj"], a["cn"], a["ct"], self.Pn, self.Pt, self.mu, self.v, self.w,
                                      self.hdot)
        return math.sqrt(r2 / max(1, self.pb.n))


def solve_variant(pb: Problem, variant: str, tol: float, max_it: int, min_it: int = 1, mu=None,
                  relax: float = 1.0, threads: int = 2):
    """Solve a copy of pb with a variant and the stopping rule of cdsim at tolerance tol.
    Returns (iterations, seconds, Work). Variants: forward, symmetric, shuffled, identity_perm, blocks,
    general (the frictional sweep even if mu = 0), cell_on (the cell branch executed with a null cell)."""
    from cdsim.core import cd2d

    wk = Work(pb, mu)
    n = pb.n
    args = wk.common()
    hd, hr, hb = wk.hdot, wk.hdot_raw, wk.hbound
    z = wk.z
    if variant in ("forward", "general"):
        skip = variant == "forward" and wk.mu == 0.0
        t0 = time.perf_counter()
        it, conv, crit = cd2d.nlgs_solve_2d_auto(n, *args, hd, hr, hb, False, z, z, z, 0.0, relax, tol, min_it,
                                                 max_it, False, skip)
    elif variant == "cell_on":
        Z = np.zeros(n)
        t0 = time.perf_counter()
        it, conv, crit = cd2d.nlgs_solve_2d(n, *args, hd, hr, hb, True, Z, Z, Z, 0.0, relax, tol, min_it, max_it,
                                            False)
    elif variant in ("symmetric", "shuffled", "identity_perm"):
        if variant == "shuffled":
            perm = np.random.default_rng(0).permutation(n).astype(np.int64)
        else:
            perm = np.arange(n, dtype=np.int64)
        t0 = time.perf_counter()
        it, conv, crit = cd2d.nlgs_solve_perm_2d(n, perm, variant == "symmetric", *args, hd, hr, hb, False, z, z,
                                                 z, 0.0, relax, tol, min_it, max_it, False)
    elif variant == "blocks":
        import numba

        numba.set_num_threads(threads)
        perm = np.zeros(n, np.int64)
        bstart = np.zeros(threads + 2, np.int64)
        part = np.zeros((threads, 4))
        t0 = time.perf_counter()
        cd2d.strip_blocks_2d(n, a_ci(pb), a_cj(pb), pb.s, threads, perm, bstart)
        it, conv, crit = cd2d.nlgs_solve_blocks_2d(n, perm, bstart, threads, part, *args, hd, hr, hb, relax, tol,
                                                   min_it, max_it, False)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    else:
        raise ValueError(variant)
    return int(it), time.perf_counter() - t0, wk


def a_ci(pb):
    return pb.arrays["ci"]


def a_cj(pb):
    return pb.arrays["cj"]


def iterations_to_residual(pb: Problem, variant: str, target: float, max_it: int, mu=None, relax=1.0,
                           threads: int = 2):
    """Smallest iteration count k at which the variant's natural-map residual is <= target (k sweeps from
    the same start, found by running one sweep at a time and checking). None if not reached."""
    from cdsim.core import cd2d

    wk = Work(pb, mu)
    n = pb.n
    args = wk.common()
    z = wk.z
    if variant in ("symmetric", "blocks"):
        if variant == "blocks":
            perm = np.zeros(n, np.int64)
            cd2d.strip_blocks_2d(n, a_ci(pb), a_cj(pb), pb.s, threads, perm, np.zeros(threads + 2, np.int64))
        else:
            perm = np.arange(n, dtype=np.int64)
    for k in range(1, max_it + 1):
        if variant in ("forward", "general"):
            cd2d.nlgs_sweep_2d(n, *args, wk.hdot, wk.hdot_raw, wk.hbound, False, z, z, z, 0.0, relax)
        elif variant == "symmetric":
            if k % 2 == 1:
                cd2d.nlgs_sweep_perm_2d(0, n, 1, perm, *args, wk.hdot, wk.hdot_raw, wk.hbound, False, z, z, z, 0.0,
                                        relax)
            else:
                cd2d.nlgs_sweep_perm_2d(n - 1, -1, -1, perm, *args, wk.hdot, wk.hdot_raw, wk.hbound, False, z, z, z,
                                        0.0, relax)
        else:
            cd2d.nlgs_sweep_perm_2d(0, n, 1, perm, *args, wk.hdot, wk.hdot_raw, wk.hbound, False, z, z, z, 0.0,
                                    relax)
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
t0 = time.perf_counter()
from cdsim.bench_speed import _jit_probe
_jit_probe()
t1 = time.perf_counter()
_jit_probe()
t2 = time.perf_counter()
print((t1 - t0) - (t2 - t1))
"""


def _jit_probe():
    """A tiny shear run through every default kernel (generation, detection, narrow phase, solve, report)."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state

    case = case_from_dict(case_dict(60, 0.5, 3, [iso_stage(), shear_stage()]))
    st = initial_state(case)
    stp = make_stepper(case, st, 1)
    for _ in range(3):
        stp.step(st)


def jit_times(cache_dir: Path) -> tuple[float, float]:
    """(cold, cached) seconds of compilation: a fresh NUMBA_CACHE_DIR in a subprocess, then the same again.
    Each is the first-call time minus the time of a second identical call (import time included)."""
    import shutil

    shutil.rmtree(cache_dir, ignore_errors=True)   # cold: a cache folder that has never been filled
    cache_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), CDSIM_NUMBA_CACHE="1")
    out = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=900)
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
def _settings(quick: bool, n: int) -> dict:
    """prep = (compression steps, shear steps) of the preparation: the same in quick and full runs, so that
    they share the cached packings."""
    prep = (300, 200) if n <= 10000 else (0, 0)
    if quick:
        return dict(prep=prep, steps=10 if n <= 10000 else 3, repeats=3 if n <= 10000 else 2, threads_steps=3)
    return dict(prep=prep, steps=30 if n <= 10000 else 4, repeats=5 if n <= 10000 else 3,
                threads_steps=8 if n <= 10000 else 3)


def main(quick: bool = False, out: str | Path = "runs/bench_speed", sizes=None, skip_jit: bool = False,
         log=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = tuple(sizes or ((1000, 10000) if quick else SIZES))
    mach = machine()
    rows = []
    variants = []
    for n in sizes:
        cfg = _settings(quick, n)
        log(f"N={n}: preparing")
        case, st = prepare(n, 0.5, 11, out / "packings", *cfg["prep"], log=log)
        # the frictionless scene only up to 10^4 grains (its preparation is as long as the frictional one)
        fric0 = n <= 10000
        if fric0:
            case_f, st_f = prepare(n, 0.0, 11, out / "packings", *cfg["prep"], log=log)
        # warm the kernels (also the variants) on this size
        run_steps(case, st, 1)
        run_steps(case, st, 1, threads=2)
        if fric0:
            run_steps(case_f, st_f, 1)
            run_steps(case_f, st_f, 1, skip_tangential=False)
        # interleaved repeats: serial default, 2 threads; frictionless with/without the normal-only sweep
        res = {"serial": [], "threads2": [], "frictionless": [], "frictionless_general": []}
        for _ in range(cfg["repeats"]):
            res["serial"].append(run_steps(case, st, cfg["steps"])[0])
            res["threads2"].append(run_steps(case, st, cfg["threads_steps"], threads=2)[0])
            if fric0:
                res["frictionless"].append(run_steps(case_f, st_f, cfg["steps"])[0])
                res["frictionless_general"].append(run_steps(case_f, st_f, cfg["steps"], skip_tangential=False)[0])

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
        t_rebuild, npairs = rebuild_time(st, 1, "2d", nrep)
        t_rebuild_gen, _ = rebuild_time(st, 1, "generic", nrep)
        t_rebuild_par, _ = rebuild_time(st, 2, None, nrep)
        t_kernel = detection_kernel_time(st, nrep)
        t_kernel_par = detection_kernel_time(st, nrep, "parallel")
        t_kernel_gen = detection_kernel_time(st, nrep, "generic")
        peak, state_bytes = peak_memory(case, st)
        steps_per_strain = 1.0 / (RATE * DT)
        row = dict(
            N=n,
            phi=round(float(np.pi * (st.radius ** 2).sum() / abs(np.linalg.det(st.h))), 4),
            contacts_active=int(np.median([r["n_active"] for r in recs0])),
            Z=round(2 * float(np.median([r["n_contacts"] for r in recs0])) / n, 3),
            iters_per_step=float(np.mean([r["iters"] for recs in res["serial"] for r in recs])),
            updates_per_s=1.0 / med("serial", "solve", per=upd),
            ns_per_update=1e9 * med("serial", "solve", per=upd),
            s_per_step=med("serial", "wall"),
            s_per_strain=med("serial", "wall") * steps_per_strain,
            solve_frac=med("serial", "solve") / med("serial", "wall"),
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
            speedup_2threads_solve=med("serial", "solve", per=upd) / med("threads2", "solve", per=upd),
            iters_2threads=float(np.mean([r["iters"] for recs in res["threads2"] for r in recs])),
            frictionless_s_per_step=med("frictionless", "wall"),
            frictionless_ns_per_update=1e9 * med("frictionless", "solve", per=upd),
            frictionless_general_ns_per_update=1e9 * med("frictionless_general", "solve", per=upd),
            residual_median=float(np.median([r["residual"] for r in recs0])),
        )
        # cell branch and contact order, on captured problems (same problems for every variant)
        pbs = capture_problems(case, st, 3 if n <= 10000 else 2)
        t_plain, t_cell, t_shuf, t_ident = [], [], [], []
        for _ in range(cfg["repeats"]):
            for pb in pbs:
                it, t, _ = solve_variant(pb, "forward", pb.tol, 5000)
                t_plain.append(t / (it * pb.n))
                it, t, _ = solve_variant(pb, "cell_on", pb.tol, 5000)
                t_cell.append(t / (it * pb.n))
                it, t, _ = solve_variant(pb, "identity_perm", pb.tol, 5000)
                t_ident.append(t / (it * pb.n))
                it, t, _ = solve_variant(pb, "shuffled", pb.tol, 5000)
                t_shuf.append(t / (it * pb.n))
        row.update(locality(case, st, cfg["repeats"]))
        row.update(cell_branch_ns_per_update=1e9 * float(np.median(t_cell)),
                   plain_ns_per_update=1e9 * float(np.median(t_plain)),
                   perm_identity_ns_per_update=1e9 * float(np.median(t_ident)),
                   shuffled_ns_per_update=1e9 * float(np.median(t_shuf)))
        rows.append(row)
        log("  " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}))
        if fric0:
            variants += accelerators(n, case, st, case_f, st_f, quick, log)
    # Python-level overhead: a tiny system, where kernels cost ~ microseconds
    overhead = python_overhead()
    exps = {
        "per_iteration_vs_N": fit_exponent([r["N"] for r in rows], [r["ns_per_update"] * r["contacts_active"]
                                                                    for r in rows]),
        "per_detection_vs_N": fit_exponent([r["N"] for r in rows], [r["rebuild_us_per_particle"] * r["N"]
                                                                    for r in rows]),
        "detection_kernels_vs_N": fit_exponent([r["N"] for r in rows], [r["detect_kernel_us_per_particle"] * r["N"]
                                                                        for r in rows]),
        "narrow_phase_vs_N": fit_exponent([r["N"] for r in rows], [r["narrow_us_per_particle"] * r["N"]
                                                                   for r in rows]),
    }
    jit = (None, None) if skip_jit else jit_times(out / "numba_cache_cold")
    result = dict(machine=mach, rows=rows, variants=variants, exponents=exps, python_overhead_s=overhead,
                  jit_cold_s=jit[0], jit_cached_s=jit[1], quick=quick)
    write_report(out, result)
    return result


def python_overhead(n: int = 16, steps: int = 200) -> float:
    """Median wall time of a step of 16 grains (kernels ~ us): the fixed Python cost of a step."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state

    d = case_dict(n, 0.5, 5, [iso_stage(), shear_stage()])
    d["cell"] = {"packing_fraction": 0.5}
    case = case_from_dict(d)
    st = initial_state(case)
    stp = make_stepper(case, st, 1)
    ts = []
    for _ in range(steps):
        t0 = time.perf_counter()
        stp.step(st)
        ts.append(time.perf_counter() - t0)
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
                its = iterations_to_residual(pb, variant, target, 20000, relax=relax)
                t = time_fixed_iterations(pb, variant, its, relax=relax) if its else float("nan")
                out.append(dict(N=n, scene=label, problem=k, contacts=pb.n, variant=name,
                                iterations=its if its else -1, time_s=t, target_residual=target,
                                default_rule_iterations=it0))
        log(f"  accelerators N={n} {label}: " + ", ".join(
            f"{v['variant']}: {np.median([x['iterations'] for x in out if x['variant'] == v['variant'] and x['scene'] == label and x['N'] == n]):.0f} it"  # noqa: E501
            for v in out[-5:]))
    return out


# --------------------------------------------------------------------------- report
MAIN_COLS = [
    ("N", "N", "{:d}"), ("phi", "φ", "{:.3f}"), ("Z", "Z", "{:.2f}"), ("contacts_active", "solver contacts", "{:d}"),
    ("iters_per_step", "iterations/step", "{:.1f}"), ("updates_per_s", "contact updates/s", "{:.3g}"),
    ("ns_per_update", "ns/update", "{:.1f}"), ("s_per_step", "s/step", "{:.3g}"),
    ("s_per_strain", "s/unit strain", "{:.3g}"), ("solve_frac", "solve share", "{:.2f}"),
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
    ("cell_branch_ns_per_update", "cell branch on ns/update", "{:.1f}"),
    ("detect_kernel_us_per_particle", "detection 2D kernel µs/particle", "{:.3f}"),
    ("detect_kernel_generic_us_per_particle", "detection d-generic kernel µs/particle", "{:.3f}"),
    ("perm_identity_ns_per_update", "Verlet order via index ns/update", "{:.1f}"),
    ("shuffled_ns_per_update", "shuffled order ns/update", "{:.1f}"),
    ("generator_order_ns_per_update", "grains in generator order ns/update", "{:.1f}"),
    ("bin_order_ns_per_update", "grains renumbered by bin ns/update", "{:.1f}"),
]
PAR_COLS = [
    ("N", "N", "{:d}"), ("s_per_step", "1 thread s/step", "{:.3g}"),
    ("s_per_step_2threads", "2 threads s/step", "{:.3g}"), ("speedup_2threads_step", "step speed-up", "{:.2f}"),
    ("speedup_2threads_solve", "sweep speed-up (per update)", "{:.2f}"),
    ("iters_per_step", "iterations 1 thread", "{:.1f}"), ("iters_2threads", "iterations 2 threads", "{:.1f}"),
    ("rebuild_us_per_particle", "rebuild 1 thread µs/particle", "{:.3f}"),
    ("rebuild_2threads_us_per_particle", "rebuild 2 threads µs/particle", "{:.3f}"),
    ("detect_kernel_us_per_particle", "detection kernels 1 thread µs/particle", "{:.3f}"),
    ("detect_kernel_2threads_us_per_particle", "detection kernels 2 threads µs/particle", "{:.3f}"),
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


def write_report(out: Path, res: dict) -> None:
    rows = res["rows"]
    with open(out / "speed.csv", "w", newline="") as f:
        keys = list(rows[0].keys()) if rows else []
        wr = csv.DictWriter(f, fieldnames=keys)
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
    lines = ["# cdsim speed benchmark", "",
             f"Machine: {m.get('Model name', '?')}, {m.get('CPU(s)', m.get('cpus'))} CPUs, "
             f"L2 {m.get('L2 cache', '?')}, L3 {m.get('L3 cache', '?')}; {m['platform']}; Python {m['python']}, "
             f"numba {m['numba']}, numpy {m['numpy']}; load average at start {m.get('load_average_at_start')}.",
             "", "Dense packings under quasi-static simple shear (strain-controlled, μ = 0.5, default tolerance), "
             "medians of interleaved repeats.", "", _table(rows, MAIN_COLS), "",
             "Fitted exponents (cost ∝ N^α): " + ", ".join(f"{k} α = {v:.3f}" for k, v in res["exponents"].items()),
             "", f"Python-level cost of a step (16 grains): {1e6 * res['python_overhead_s']:.0f} µs.",
             f"JIT compile time: cold {res['jit_cold_s']} s, cached {res['jit_cached_s']} s.", "",
             "## Model only what a scene needs", "", _table(rows, MODEL_COLS), "",
             "## Two threads", "", _table(rows, PAR_COLS), ""]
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
    ax.loglog(N, sweep[0] * N / N[0], "k:", lw=1, label="∝ N")
    ax.set_xlabel("N (grains)")
    ax.set_ylabel("wall time [s]")
    ax.set_title("cdsim, dense 2D packing under shear")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "speed_scaling.png", dpi=120)
    plt.close(fig)
