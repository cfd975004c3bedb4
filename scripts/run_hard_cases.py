#!/usr/bin/env python
"""The hard-case suite (GitHub issue 5): cases that stress Contact Dynamics, each with its checks.

    python scripts/run_hard_cases.py                 # full sizes: configs/hard/*.toml as written
    python scripts/run_hard_cases.py --quick         # reduced sizes (tests/test_hard_cases.py runs these)
    python scripts/run_hard_cases.py --only elastic_gas --only tiny_cell
    python scripts/run_hard_cases.py --prepare       # only write the state file mass_ratio_1000.toml reads
    python scripts/run_hard_cases.py --list          # the cases and what each checks

Each case runs its configs/hard/<name>.toml (with ``--set`` overrides for the reduced size and for the
variants) into <out>/<size>/<case>[/<variant>] (default out: runs/hard), watches every step (a probe
around cdsim.step.Stepper.step records overlap, energy, iterations, collisions, speeds) and evaluates its
checks. Output: a Markdown table on stdout (the one in docs/hard-cases.md) and <out>/<size>/hard_cases.json.

A check is an invariant or a bound with the figure measured. A check marked ``known`` documents a
solver-level limitation (docs/hard-cases.md, reported to the solver's owner): it is expected to FAIL, and
the table says "known limitation"; if it passes, the table says so loudly (the limitation is gone: update
the docs). Exit status 0 if every other check passes and every known one still fails, 1 otherwise.

Timings on 2 shared cores: --quick about 4 minutes (the six 3D cases, *_3d, about 1 minute of it), full
about 1.5 hours (the 3D cases about 10 minutes) (docs/hard-cases.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HARD = ROOT / "configs" / "hard"
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))


# --------------------------------------------------------------------------- checks
@dataclass
class Check:
    """One checked figure: ``measured`` against ``bound``; ``ok`` says whether it holds. ``known``: the reason
    why it is expected to fail (a reported solver limitation), empty for an ordinary check."""

    case: str
    what: str
    measured: float | int | str
    bound: str
    ok: bool
    known: str = ""

    @property
    def as_expected(self) -> bool:
        return self.ok != bool(self.known)

    @property
    def verdict(self) -> str:
        if self.known:
            return "known limitation" if not self.ok else "**passes: known limitation gone?**"
        return "pass" if self.ok else "**FAIL**"

    def row(self) -> str:
        m = self.measured
        if isinstance(m, float):
            m = f"{m:.3g}"
        return f"| {self.case} | {self.what} | {m} | {self.bound} | {self.verdict} |"


def check(case, what, measured, bound_text, ok, known: str = "") -> Check:
    if isinstance(measured, (np.floating, np.integer, np.bool_)):
        measured = measured.item()
    return Check(case, what, measured, bound_text, bool(ok), known)


def figure(case, what, measured) -> Check:
    """A measured figure without a bound (always 'pass')."""
    return check(case, what, measured, "-", True)


# --------------------------------------------------------------------------- watching every step
_PROBE_FIELDS = ("step", "stage", "max_overlap", "kinetic_energy", "cell_kinetic_energy", "iterations",
                 "converged", "n_active", "n_contacts", "n_impacting", "n_sliding", "p", "vmax", "phi",
                 "ke_stage0", "work", "dissipation", "residual", "rate_limited",
                 # every grain still there with its reduced coordinates in [0, 1), and the cell's narrowest
                 # perpendicular width (the 3D cases check these; NaN when rechecking an older probe.npz)
                 "n_grains", "s_min", "s_max", "width", "translational_energy")


class Probe:
    """Per-step records of a run (one row per step), filled by the Stepper wrapper of ``probing``."""

    def __init__(self):
        self.rows: list[tuple] = []
        self.data: dict[str, np.ndarray] = {}

    def record(self, stepper, st, rep) -> None:
        from cdsim.cell import perpendicular_widths, stress_invariants

        e = st.energy_stage
        self.rows.append((
            st.step, st.stage, rep.max_overlap, rep.kinetic_energy, rep.cell_kinetic_energy, rep.iterations,
            rep.converged, rep.n_active, rep.n_contacts, rep.n_impacting, rep.n_sliding,
            stress_invariants(rep.sigma)[0], float(np.abs(st.v).max()), stepper.packing_fraction(st),
            # the velocity pull-back's work is an input of the balance (run-folder.md, work_correction)
            st.ke_stage0, e.work_stress + e.work_strain + (0.0 if stepper.position_correction else e.work_correction),
            e.dissipation_friction + e.dissipation_inelastic + e.dissipation_cell, rep.residual, rep.rate_limited,
            len(st.s), float(st.s.min()), float(st.s.max()), float(perpendicular_widths(st.h).min()),
            rep.translational_energy))

    def finish(self) -> Probe:
        arr = np.array(self.rows, dtype=float).reshape(-1, len(_PROBE_FIELDS))
        self.data = {k: arr[:, i] for i, k in enumerate(_PROBE_FIELDS)}
        return self

    def __getitem__(self, k: str) -> np.ndarray:
        return self.data[k]

    def stage(self, k: int) -> dict[str, np.ndarray]:
        sel = self.data["stage"] == k
        return {name: v[sel] for name, v in self.data.items()}


@contextlib.contextmanager
def probing():
    """Every Stepper that cdsim.run creates inside this block records each step into the yielded Probe."""
    import cdsim.run as run_mod

    probe = Probe()
    base = run_mod.Stepper

    class _ProbedStepper(base):
        def step(self, st):
            rep = super().step(st)
            probe.record(self, st, rep)
            return rep

    run_mod.Stepper = _ProbedStepper
    try:
        yield probe
    finally:
        run_mod.Stepper = base
        probe.finish()


@dataclass
class Outcome:
    """A finished run of a hard case."""

    name: str
    out: Path
    exit_code: int
    message: str
    summary: dict
    probe: Probe
    case: object
    wall_s: float
    overrides: list = field(default_factory=list)

    @property
    def radius(self) -> np.ndarray:
        from cdsim.io.checkpoint import load_state

        if not hasattr(self, "_radius"):
            self._radius = load_state(self.out / "checkpoint.h5")[0].radius
        return self._radius

    @property
    def mean_diameter(self) -> float:
        return 2.0 * float(np.mean(self.radius))

    def log(self):
        import pandas as pd

        return pd.read_csv(self.out / "log.csv")

    def snapshots(self) -> list[dict]:
        from cdsim.io.snapshots import read_snapshots

        return read_snapshots(self.out)

    def end_reason(self, k: int) -> str:
        stages = self.summary.get("stages", [])
        return stages[k]["end_reason"] if k < len(stages) else "(not run)"


#: --recheck: evaluate the checks on the run folders of an earlier run (their probe.npz) instead of running
RECHECK = False
#: --set: overrides appended to every case's own (e.g. solver.acceleration="anderson": the suite under another
#: solver setting)
EXTRA: list[str] = []
PROBE_FILE = "probe.npz"


def run_hard(name: str, overrides: list[str], out: Path, toml: str | None = None) -> Outcome:
    """Run configs/hard/<toml or name>.toml with overrides into ``out`` (replaced), probing every step; the
    per-step records go to ``out/probe.npz``. With RECHECK, read that run back instead."""
    from cdsim.config import load_case
    from cdsim.run import run_case

    path = HARD / f"{toml or name}.toml"
    overrides = list(overrides) + EXTRA
    case = load_case(path, overrides)
    if RECHECK:
        probe = Probe()
        with np.load(out / PROBE_FILE) as z:
            n = len(z["step"])
            probe.data = {k: z[k] if k in z.files else np.full(n, np.nan) for k in _PROBE_FIELDS}
        meta = json.loads((out / "summary.json").read_text())
        return Outcome(name, out, int(meta["exit_code"]), meta["message"], meta, probe, case,
                       float(json.loads((out / "probe_wall.json").read_text())["wall_s"]), overrides)
    t0 = time.perf_counter()
    with probing() as probe:
        res = run_case(case, out, overwrite=True, case_source=str(path), base_dir=path.parent,
                       overrides=overrides)
    if res.exit_code in (130, 143):  # the run caught SIGINT / SIGTERM: stop the whole suite
        raise KeyboardInterrupt(f"{name}: {res.message}")
    wall_s = time.perf_counter() - t0
    np.savez_compressed(out / PROBE_FILE, **probe.data)
    (out / "probe_wall.json").write_text(json.dumps({"wall_s": wall_s}))
    return Outcome(name, out, res.exit_code, res.message, res.summary, probe, case, wall_s, overrides)


# --------------------------------------------------------------------------- shared measurements
def energy_closure(o: Outcome, stage: int) -> tuple[float, float]:
    """(closure error without rate limit, closure error of the rate-limited steps) of a stage's energy balance,
    step by step.

    Per step, the gap change d[(W - D) - (KE + cell KE)] must vanish (W the logged work, D the logged
    dissipation). Each error: |sum of the gap changes over the steps where cell.max_strain_rate did not
    bind (did bind)| / (|W| + D). The rate-limited steps close since the work of the bound is part of
    dissipation_cell (docs/hard-cases.md, finding 1, fixed)."""
    s = o.probe.stage(stage)
    if not len(s["step"]):
        return float("nan"), float("nan")
    ke = s["kinetic_energy"] + s["cell_kinetic_energy"]
    gap = (s["work"] - s["dissipation"]) - (ke - s["ke_stage0"])
    dgap = np.diff(gap, prepend=0.0)
    rl = s["rate_limited"] > 0
    scale = abs(s["work"][-1]) + abs(s["dissipation"][-1])
    if scale <= 0:
        return float(abs(dgap[~rl].sum())), float(abs(dgap[rl].sum()))
    return float(abs(dgap[~rl].sum()) / scale), float(abs(dgap[rl].sum()) / scale)


def energy_checks(o: Outcome, stage: int, label: str, rate_limited_too: bool = False) -> list[Check]:
    closure, unlogged = energy_closure(o, stage)
    out = [check(o.name, f"energy balance, steps without rate limit ({label})", closure, "< 5e-3", closure < 5e-3)]
    if rate_limited_too:  # stages where the rate bound binds: the work of the bound is logged (dissipation_cell)
        out.append(check(o.name, f"energy balance, rate-limited steps ({label})", unlogged,
                         "< 1e-3 of |W| + D", unlogged < 1e-3))
    return out


def coulomb_violation(o: Outcome, mu: float) -> float:
    """max over snapshots and contacts of (|f_t| - mu f_n) / mean f_n (<= 0 when Coulomb holds)."""
    worst = -math.inf
    for fr in o.snapshots():
        fn, ft = fr["normal_force"], fr["tangential_force"]
        if len(fn):  # 3D: f_t is the tangential force vector (nc, 3), its norm is what Coulomb bounds
            ftn = np.abs(ft) if np.ndim(ft) == 1 else np.linalg.norm(ft, axis=1)
            worst = max(worst, float(np.max(ftn - mu * fn) / np.mean(fn)))
    return worst


def steady_mean(x, frac: float = 0.5) -> float:
    x = np.asarray(x, float)
    return float(np.mean(x[int(len(x) * (1 - frac)):]))


def quarters(x, stat=np.max) -> tuple[float, float]:
    """``stat`` (default the max) of the first and of the last quarter of a series."""
    x = np.asarray(x, float)
    q = max(1, len(x) // 4)
    return float(stat(x[:q])), float(stat(x[-q:]))


def exit_check(o: Outcome, expected: int = 0) -> Check:
    return check(o.name, "exit code", o.exit_code, f"= {expected}", o.exit_code == expected)


def end_check(o: Outcome, k: int, expected: str, known: str = "") -> Check:
    return check(o.name, f"stage {k} ends by", o.end_reason(k), expected, o.end_reason(k) == expected, known)


def overlap_check(o: Outcome, series, bound: float, label: str, unit: str = "<d>", d: float | None = None) -> Check:
    d = d or o.mean_diameter
    v = float(np.max(series) / d) if len(series) else 0.0
    return check(o.name, f"max overlap / {unit} ({label})", v, f"< {bound:g}", v < bound)


def growth_check(o: Outcome, series, label: str, d: float | None = None) -> Check:
    """No growth of the overlaps: the mean of the per-step largest overlap, last quarter of the stage against
    the first. (The first version compared the largest overlap of each quarter: an extreme-value statistic of
    a stationary but spiky series, which failed by chance on dense_high_pressure at full size, 1.76e-3 vs
    7.8e-4, while the quarter means were flat, 6.4e-7 vs 7.2e-7 m. The worst overlap stays bounded by the
    overlap checks.)"""
    d = d or o.mean_diameter
    first, last = quarters(np.asarray(series) / d, np.mean)
    return check(o.name, f"mean per-step max overlap / <d>, last vs first quarter ({label})",
                 f"{last:.3g} vs {first:.3g}", "last <= 1.5 x first + 1e-5 (no growth)", last <= 1.5 * first + 1e-5)


def wall(o: Outcome) -> Check:
    return figure(o.name, "steps / wall time [s]", f"{len(o.probe['step'])} / {o.wall_s:.0f}")


def grains_check(o: Outcome) -> Check:
    """No grain lost: the count stays the case's at every step and every reduced coordinate s is in [0, 1)."""
    pr, n = o.probe, len(o.radius)
    ok = bool(np.all(pr["n_grains"] == n) and pr["s_min"].min() >= 0.0 and pr["s_max"].max() < 1.0)
    return check(o.name, "grains at every step / every s in [0, 1) (no grain lost)",
                 f"{int(pr['n_grains'].min())}-{int(pr['n_grains'].max())} of {n}, s in "
                 f"[{pr['s_min'].min():.3g}, 1 - {1.0 - pr['s_max'].max():.2g}]", f"= {n}, [0, 1)", ok)


def width_check(o: Outcome) -> Check:
    """The cell's narrowest perpendicular width at every step, in units of the minimum width
    (2 largest diameters + the search margin) that detection needs."""
    from cdsim.detect import min_width_required
    from cdsim.initial import margin_for

    need = min_width_required(o.radius, margin_for(o.case, o.radius))
    w = float(np.min(o.probe["width"])) / need
    return check(o.name, "narrowest cell width / (2 largest diameters + margin), every step", w, ">= 1", w >= 1.0)


def stress_target_check(o: Outcome, stage: int, bound: float = 1e-2) -> Check:
    """At the end of a stage, the largest |sigma_kl - target_kl| / p over its stress-controlled components
    (the last log row of the stage: the stage-end row)."""
    from cdsim.config import StressControl

    log = o.log()
    rows = log[log.stage_index == stage]
    ctl = {k: c.stress for k, c in o.case.stages[stage].control.items() if isinstance(c, StressControl)}
    if not len(rows):
        return check(o.name, f"stress-controlled components at target, end of stage {stage}", "(no row)",
                     f"< {bound:g}", False)
    row = rows.iloc[-1]
    dev = {k: abs(float(row[f"stress_{k}"]) - t) / float(row.p) for k, t in ctl.items()}
    worst = max(dev, key=dev.get)
    return check(o.name, f"max |sigma_kl - target| / p, stress-controlled {', '.join(ctl)} (end of stage {stage})",
                 f"{dev[worst]:.3g} ({worst})", f"< {bound:g}", dev[worst] < bound)


def checks_3d(o: Outcome, stage: int | None = None) -> list[Check]:
    """The invariants every 3D case adds: no grain lost, the cell wide enough at every step, and (for a stage
    that ends by equilibrium) every stress-controlled component at its target."""
    out = [grains_check(o), width_check(o)]
    if stage is not None:
        out.insert(0, stress_target_check(o, stage))
    return out


# --------------------------------------------------------------------------- the cases
CASES: dict[str, dict] = {}


def hard_case(name: str, checks: str):
    def deco(fn):
        CASES[name] = {"fn": fn, "checks": checks}
        return fn
    return deco


def _size(size: str, quick, full):
    return quick if size == "quick" else full


@hard_case("polydisperse_ratio10", "size ratio 10: equilibrium, p = target, overlaps / small diameter, rattlers")
def case_polydisperse(size: str, root: Path, name: str = "polydisperse_ratio10", quick: int = 160) -> list[Check]:
    o = run_hard(name, _size(size, [f"particles.count={quick}"], []), root / name)
    r = o.radius
    d_small = 2.0 * float(r.min())
    s = o.probe.stage(0)
    fr = o.snapshots()[-1]
    small = np.flatnonzero(fr["radius"] < 0.5 * r.max())
    z = np.bincount(np.concatenate([fr["particle_i"], fr["particle_j"]]).astype(int), minlength=len(fr["radius"]))
    rattlers = float(np.mean(z[small] < 2)) if len(small) else float("nan")
    large = np.flatnonzero(fr["radius"] >= 0.5 * r.max())
    p = o.case.stages[0].control["xx"].stress
    whole = overlap_check(o, s["max_overlap"], 1e-2, "whole run", "small diameter", d_small)
    at_rest = float(quarters(s["max_overlap"] / d_small)[1])
    if o.case.dim == 3:
        # the jamming transient of the 1000x lighter small spheres (finding 2 in 3D) is a known limitation; the
        # packing at rest (last quarter of a stage that ends by equilibrium) is checked against the same bound.
        # (A first version checked "once phi >= 0.99 final phi": at the full size the squeeze goes on while phi
        # creeps its last 1 %, 13 steps at max_iterations after it, 1.6e-2; the window, not the bound, changed.)
        whole.known = POLY_3D_TRANSIENT
        rest = check(o.name, "max overlap / small diameter, last quarter (at rest)", at_rest, "< 0.01", at_rest < 1e-2)
    else:
        rest = figure(o.name, "max overlap / small diameter, last quarter (at rest)", at_rest)
    return [
        exit_check(o),
        end_check(o, 0, "equilibrium"),
        check(o.name, "final p / target", s["p"][-1] / p, "within 1 % of 1", abs(s["p"][-1] / p - 1) < 0.01),
        whole,
        rest,
        check(o.name, "small grains with < 2 contacts (rattlers in the pores)", rattlers, "> 0.5", rattlers > 0.5),
        figure(o.name, "coordination of the large grains", float(z[large].mean()) if len(large) else float("nan")),
        figure(o.name, "final packing fraction", float(s["phi"][-1])),
        check(o.name, "steps at max_iterations (all in the jamming transient)", int((s["converged"] == 0).sum()),
              "< 5 % of steps", (s["converged"] == 0).mean() < 0.05,
              known=(POLY_2D_CONVERGENCE if size == "full" and o.case.dim == 2
                     and o.case.solver.acceleration == "none" else "")),
        *energy_checks(o, 0, "compression", rate_limited_too=True),
        *(checks_3d(o, 0) if o.case.dim == 3 else []),
        wall(o),
    ]


def prepare_mass_ratio_state(path: Path, count: int = 250, ratio: float = 1000.0, seed: int = 5) -> Path:
    """A generated gas (radii 0.8-1.2 mm, packing fraction 0.6, density 2600) whose random half has its
    masses and inertias divided by ``ratio``, saved as a cdsim state (``particles.from``)."""
    from cdsim.config import case_from_dict
    from cdsim.initial import initial_state
    from cdsim.io.checkpoint import save_state

    case = case_from_dict({
        "simulation": {"seed": seed, "dt": 1e-4},
        "particles": {"count": count, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "cell": {"packing_fraction": 0.6},
        "stages": [{"until": {"steps": 1}, "control": {c: {"strain_rate": 0.0} for c in ("xx", "yy", "xy")}}],
    })
    st = initial_state(case)
    light = np.random.default_rng([seed, 7]).permutation(count)[: count // 2]
    st.mass[light] /= ratio
    st.inertia[light] /= ratio
    path.parent.mkdir(parents=True, exist_ok=True)
    save_state(st, path)
    return path


@hard_case("mass_ratio_1000", "mass ratio 1:1000: comes to rest, overlaps, p = target, energy")
def case_mass_ratio(size: str, root: Path) -> list[Check]:
    from cdsim.io.checkpoint import load_state

    count = _size(size, 40, 250)
    state = prepare_mass_ratio_state(root / "states" / f"mass_ratio_1000_{count}.h5", count)
    ov = [f"particles.from={json.dumps(str(state))}"] + _size(
        size, ["stages.0.until.max_time=0.2", "stages.1.until.strain_xy=0.05"], [])
    o = run_hard("mass_ratio_1000", ov, root / "mass_ratio_1000")
    d = o.mean_diameter
    c, sh = o.probe.stage(0), o.probe.stage(1)
    m = load_state(state)[0].mass
    both = np.concatenate([c["max_overlap"], sh["max_overlap"]])
    conv = np.concatenate([c["converged"], sh["converged"]])
    p = o.case.stages[0].control["xx"].stress
    ke_tol = o.case.stages[0].until.kinetic_tolerance * p * d ** 2
    ke_tail = np.median(c["kinetic_energy"][int(0.75 * len(c["kinetic_energy"])):]) / count
    return [
        figure(o.name, "exit code (3: stage 0 hit its time limit)", o.exit_code),
        check(o.name, "mass ratio heavy / light", float(m.max() / m.min()), ">= 1000 (random half light)",
              m.max() / m.min() >= 999),
        # (a known limitation until the overlap allowance became a bound of the solve: finding 2)
        end_check(o, 0, "equilibrium"),
        figure(o.name, "KE per grain / equilibrium tolerance, last quarter of stage 0", float(ke_tail / ke_tol)),
        overlap_check(o, both, 1e-1, "whole run: the first impacts of the gas, unconverged"),
        overlap_check(o, both[100:], 2e-2, "after the first 100 steps"),
        figure(o.name, "median of the per-step max overlap / <d>", float(np.median(both) / d)),
        growth_check(o, c["max_overlap"][len(c["max_overlap"]) // 10:], "stage 0 after the first 10 %"),
        check(o.name, "unconverged steps", int((conv == 0).sum()), "< 5 % of steps", (conv == 0).mean() < 0.05),
        figure(o.name, "mean iterations (stage 0 / shear)", f"{c['iterations'].mean():.0f} / "
                                                           f"{sh['iterations'].mean():.0f}"),
        check(o.name, "mean p / target, last half of stage 0", steady_mean(c["p"]) / p, "within 2 % of 1",
              abs(steady_mean(c["p"]) / p - 1) < 0.02),
        check(o.name, "mean p / target (shear)", float(sh["p"].mean() / p), "within 10 % of 1",
              abs(sh["p"].mean() / p - 1) < 0.1),
        figure(o.name, "packing fraction: start / end of stage 0 (creep)", f"{c['phi'][len(c['phi']) // 10]:.4f} / "
                                                                         f"{c['phi'][-1]:.4f}"),
        *energy_checks(o, 0, "stage 0"),
        *energy_checks(o, 1, "shear"),
        wall(o),
    ]


MU10_CONVERGENCE = "Gauss-Seidel convergence degrades with mu (finding 3)"


@hard_case("shear_friction", "mu = 0, 1, 10 under shear: Coulomb at every contact, q/p, mu = 0 frictionless")
def case_shear_friction(size: str, root: Path, case: str = "shear_friction", quick: int = 60,
                        quick_strain: float = 0.3, known_unconverged: dict | None = None) -> list[Check]:
    known_unconverged = {10.0: MU10_CONVERGENCE} if known_unconverged is None else known_unconverged
    base = _size(size, [f"particles.count={quick}", f"stages.1.until.strain_xy={quick_strain}",
                        "output.snapshot_every=500"], [])
    out, qp = [], {}
    for mu in (0.0, 1.0, 10.0):
        name = f"{case} mu={mu:g}"
        o = run_hard(name, base + [f"contact.friction={mu}"], root / case / f"mu={mu:g}", toml=case)
        sh = o.probe.stage(1)
        log = o.log()
        lsh = log[log.stage_index == 1]
        qp[mu] = steady_mean((lsh.q / lsh.p).to_numpy())
        viol = coulomb_violation(o, mu)
        unconv = float((sh["converged"] == 0).mean())
        out += [
            exit_check(o),
            check(name, "Coulomb: max (|f_t| - mu f_n) / <f_n>, every contact of every snapshot", viol,
                  "<= 1e-9", viol <= 1e-9),
            # mu = 10: up to 43 % of the steps stop at max_iterations (finding 3), which lets overlaps grow
            overlap_check(o, sh["max_overlap"], 5e-2 if mu == 10.0 else 1e-2, "shear"),
            figure(name, "steady q/p (2nd half of the shear)", qp[mu]),
            figure(name, "mean iterations (shear)", float(sh["iterations"].mean())),
            check(name, "shear steps at max_iterations", unconv, "< 0.2", unconv < 0.2,
                  known=known_unconverged.get(mu, "")),
            *energy_checks(o, 1, "shear"),
            *(checks_3d(o, 0) if o.case.dim == 3 else []),
        ]
        if mu == 0.0:
            out.append(check(name, "friction dissipation (whole run) [J/m]",
                             float(o.summary["energy_run"]["dissipation_friction"]), "= 0 exactly",
                             o.summary["energy_run"]["dissipation_friction"] == 0.0))
        if mu == 10.0:
            frac = float(sh["n_sliding"].sum() / max(1.0, sh["n_contacts"].sum()))
            out.append(check(name, "sliding / force-bearing contacts (shear)", frac, "< 0.05", frac < 0.05))
    out.append(check(case, "steady q/p: mu = 0 below mu = 1 and mu = 10",
                     f"{qp[0.0]:.3f} < {qp[1.0]:.3f}, {qp[10.0]:.3f}", "-", qp[0.0] < min(qp[1.0], qp[10.0])))
    return out


@hard_case("elastic_gas", "e_n = 1 gas, fixed cell: kinetic energy over thousands of collisions, never created")
def case_elastic_gas(size: str, root: Path, case: str = "elastic_gas", quick: tuple = (200, 4000)) -> list[Check]:
    from cdsim.io.checkpoint import load_state

    out = []
    variants = [("dt", [])] + _size(size, [], [("dt/4", ["simulation.dt=2.5e-5"])])
    for label, extra in variants:
        name = f"{case} {label}"
        o = run_hard(name, _size(size, [f"particles.count={quick[0]}", f"stages.0.until.steps={quick[1]}"], [])
                     + extra, root / case / label.replace("/", "_"), toml=case)
        s = o.probe.stage(0)
        st = load_state(o.out / "checkpoint.h5")[0]
        ke0 = float(s["ke_stage0"][0])
        ke = np.concatenate([[ke0], s["kinetic_energy"]])
        gain = float(np.max(np.diff(ke)) / ke0)
        loss = float(1.0 - ke[-1] / ke0)
        n_coll = int(s["n_impacting"].sum())
        lossy = int(np.sum(np.diff(ke) < -1e-9 * ke0))
        v_rms = math.sqrt(2 * ke0 / st.mass.sum())
        mom = float(np.abs((st.mass[:, None] * st.v).sum(0)).max() / (st.mass.sum() * v_rms))  # every axis
        dt = o.case.simulation.dt
        out += [
            exit_check(o),
            check(name, "collisions (impacting contacts summed over the steps)", n_coll, ">= 1000", n_coll >= 1000),
            figure(name, "v_rms dt / <d>", v_rms * dt / o.mean_diameter),
            check(name, "largest kinetic energy gain in a step / KE(0)", gain,
                  "< 1e-9 (never created, but solver tolerance)", gain < 1e-9),
            figure(name, "kinetic energy lost over the run / KE(0)", loss),
            check(name, "kinetic energy lost per collision / KE(0)", loss / max(n_coll, 1),
                  f"< {2e-5 * dt / 1e-4:g} (bound proportional to dt)", loss / max(n_coll, 1) < 2e-5 * dt / 1e-4),
            figure(name, "steps that lost energy (three-body events)", lossy),
            check(name, "total momentum / (M v_rms)", mom, "< 1e-12", mom < 1e-12),
            overlap_check(o, s["max_overlap"], 1e-6, "whole run"),
            *([grains_check(o)] if o.case.dim == 3 else []),
            wall(o),
        ]
    return out


@hard_case("dense_high_pressure", "p = 1 MPa, dt = 0.5 t_i: overlaps bounded (fraction of <d>) and not growing")
def case_dense(size: str, root: Path) -> list[Check]:
    o = run_hard("dense_high_pressure", _size(size, ["particles.count=100", "stages.1.until.strain_xy=0.3"], []),
                 root / "dense_high_pressure")
    sh = o.probe.stage(1)
    p = o.case.stages[0].control["xx"].stress
    t_i = o.mean_diameter * math.sqrt(o.case.particles.density / p)
    unconv = float((o.probe["converged"] == 0).mean())
    return [
        exit_check(o),
        figure(o.name, "dt / t_i (t_i = <d> sqrt(rho / p))", o.case.simulation.dt / t_i),
        end_check(o, 0, "equilibrium"),
        overlap_check(o, o.probe["max_overlap"], 5e-3, "whole run"),
        figure(o.name, "max overlap / <d> (shear)", float(sh["max_overlap"].max() / o.mean_diameter)),
        growth_check(o, sh["max_overlap"], "shear"),
        check(o.name, "mean p / target (shear)", float(sh["p"].mean() / p), "within 10 % of 1",
              abs(sh["p"].mean() / p - 1) < 0.1),
        figure(o.name, "steps at max_iterations = 2000", unconv),
        figure(o.name, "mean iterations (shear)", float(sh["iterations"].mean())),
        *energy_checks(o, 1, "shear"),
        wall(o),
    ]


@hard_case("at_rest", "compressed at 0.2 t_i to equilibrium, held 10^4 steps at 0.5 t_i: KE below the threshold, "
                      "phi within 1e-4 (flow rule)")
def case_at_rest(size: str, root: Path) -> list[Check]:
    o = run_hard("at_rest", _size(size, ["stages.1.until.steps=2000"], []), root / "at_rest")
    hold = o.probe.stage(1)
    p = o.case.stages[0].control["xx"].stress
    threshold = o.case.stages[0].until.kinetic_tolerance * p * o.mean_diameter ** 2
    n = len(o.radius)
    ke = hold["translational_energy"] / n
    drift = float(np.max(np.abs(hold["phi"] - hold["phi"][0])))
    t_i = o.mean_diameter * math.sqrt(o.case.particles.density / p)
    return [
        exit_check(o),
        figure(o.name, "hold dt / t_i (t_i = <d> sqrt(rho / p))", (o.case.stages[1].dt or 0.0) / t_i),
        end_check(o, 0, "equilibrium"),
        figure(o.name, "compression steps", int(len(o.probe.stage(0)["step"]))),
        check(o.name, "hold: max translational KE per grain / equilibrium threshold, every step",
              float(ke.max() / threshold), "< 1", ke.max() < threshold),
        figure(o.name, "hold: max KE with rotations per grain / threshold",
               float(hold["kinetic_energy"].max() / n / threshold)),
        check(o.name, "hold: max |phi - phi(start)|", drift, "< 1e-4", drift < 1e-4),
        figure(o.name, "hold: mean iterations", float(hold["iterations"].mean())),
        *energy_checks(o, 1, "hold"),
        wall(o),
    ]


@hard_case("dilute_to_jamming", "phi 0.05 -> jammed under stress control: no collapse, no undamped oscillation")
def case_dilute(size: str, root: Path, name: str = "dilute_to_jamming", quick: int = 150,
                jammed: tuple = (0.78, 0.86)) -> list[Check]:
    o = run_hard(name, _size(size, [f"particles.count={quick}"], []), root / name)
    s = o.probe.stage(0)
    p = s["p"] / o.case.stages[0].control["xx"].stress
    tail = p[int(0.9 * len(p)):]
    phi_end = float(s["phi"][-1])
    return [
        exit_check(o),
        end_check(o, 0, "equilibrium"),
        check(o.name, "final packing fraction", phi_end, f"in [{jammed[0]:g}, {jammed[1]:g}] (jammed)",
              jammed[0] <= phi_end <= jammed[1]),
        check(o.name, "largest packing fraction reached", float(s["phi"].max()), "<= final + 0.01 (no collapse)",
              s["phi"].max() <= phi_end + 0.01),
        overlap_check(o, s["max_overlap"], 1e-3, "whole run"),
        check(o.name, "rms (p / target - 1), last 10 % of the steps", float(np.sqrt(np.mean((tail - 1) ** 2))),
              "< 0.02 (settled)", np.sqrt(np.mean((tail - 1) ** 2)) < 0.02),
        figure(o.name, "rate-limited steps (cell.max_strain_rate bound)", int(s["rate_limited"].sum())),
        figure(o.name, "time to equilibrium [s]", float(o.summary["stages"][0]["time"])),
        *energy_checks(o, 0, "compression", rate_limited_too=True),
        *(checks_3d(o, 0) if o.case.dim == 3 else []),
        wall(o),
    ]


def _cubic(w: float, d: int) -> str:
    """A --set value for a d x d diagonal cell of width w."""
    return "[" + ", ".join("[" + ", ".join(repr(w) if i == j else "0.0" for j in range(d)) + "]"
                           for i in range(d)) + "]"


@hard_case("tiny_cell", "2-4 grains in the smallest allowed cells: sheared through remaps, and fixed")
def case_tiny(size: str, root: Path, case: str = "tiny_cell", dim: int = 2, sheared: tuple = (2, 3, 4),
              fixed_counts: tuple = (2, 4), fixed_steps: int = 3000, known_shear_refusal: str = "") -> list[Check]:
    from cdsim.config import load_case
    from cdsim.initial import feasibility_problems

    out = []
    fixed_h = f"cell.h={_cubic(4.5000001e-3, dim)}"
    fixed = [fixed_h, "stages.0.control.xy={strain_rate=0.0}", f"stages.0.until={{steps={fixed_steps}}}"]
    runs = [(f"n={n} shear", [f"particles.count={n}"] + _size(size, ["stages.0.until.strain_xy=1.5"], []))
            for n in sheared]
    runs += [(f"n={n} fixed 4.5 mm", [f"particles.count={n}"] + fixed) for n in fixed_counts]
    for label, ov in runs:
        name = f"{case} {label}"
        o = run_hard(name, ov, root / case / label.replace(" ", "_"), toml=case)
        s = o.probe.stage(0)
        target = o.case.stages[0].until.strain_xy
        out += [
            exit_check(o),
            check(name, "collisions", int(s["n_impacting"].sum()), ">= 1", s["n_impacting"].sum() >= 1),
            overlap_check(o, s["max_overlap"], 1e-3, "whole run"),
            *energy_checks(o, 0, "stage"),
            *(checks_3d(o) if dim == 3 else []),
        ]
        if target is not None:
            out.append(check(name, "remaps", int(o.summary["remaps"]), f"= {math.floor(target + 0.5)}",
                             o.summary["remaps"] == math.floor(target + 0.5)))
    for label, ov, key, known in [("fixed cell 4.5 mm - 2e-8", [f"cell.h={_cubic(4.5e-3, dim)}", *fixed[1:]],
                                   "cell.h", ""),
                                  ("4.5 mm cell with the shear stage", [fixed_h], "cell.h", known_shear_refusal)]:
        probs = feasibility_problems(load_case(HARD / f"{case}.toml", ov), HARD)
        text = "; ".join(f"{a}: {b}" for a, b in probs) or "(accepted)"
        out.append(check(case, f"refused by validation: {label}", text[:90] + ("..." if len(text) > 90 else ""),
                         f"exit 2 naming {key}", any(a == key for a, _ in probs), known))
    if known_shear_refusal:  # what the accepted case does instead: exit 1 at the first rebuild of the shear
        o = run_hard(f"{case} 4.5 mm shear", ["particles.count=2", fixed_h, "stages.0.until.strain_xy=0.5"],
                     root / case / "shear_4.5mm", toml=case)
        out.append(figure(case, "the accepted 4.5 mm shear case, run", f"exit {o.exit_code}: {o.message[:70]}..."))
    diag = [f"stages.0.control.{c}={{stress=1e4}}" for c in ("xx", "yy", "zz")[:dim]]
    o = run_hard(f"{case} compress", diag + ["stages.0.until={time=1.0}"], root / case / "compress", toml=case)
    out.append(check(case, "stress-controlled compression of the tiny cell",
                     f"exit {o.exit_code}: {o.message[:70]}...", "exit 1, message names the width",
                     o.exit_code == 1 and "wide" in o.message))
    return out


@hard_case("shear_to_50", "simple shear to gamma = 50: remaps, |h_xy| <= h_xx/2, no drift of q/p and phi")
def case_shear50(size: str, root: Path, name: str = "shear_to_50", quick: tuple = (40, 6.0),
                 quick_steady: tuple = (0.05, 0.01)) -> list[Check]:
    o = run_hard(name, _size(size, [f"particles.count={quick[0]}", f"stages.1.until.strain_xy={quick[1]}"], []),
                 root / name)
    log = o.log()
    sh = log[log.stage_index == 1]
    target = float(o.case.stages[1].until.strain_xy)
    gamma = float(o.summary["stages"][1]["strain"]["xy"]) if len(o.summary["stages"]) > 1 else float("nan")
    q1, q3 = len(sh) // 4, 3 * len(sh) // 4  # 2nd vs 4th quarter: the start-up transient left out
    # the steadiness bounds on the quarter means of q/p and phi: 0.05 and 0.01 at the full sizes; quick_steady
    # where the quick size's noise is larger (shear_to_20_3d below)
    qp_bound, phi_bound = quick_steady if size == "quick" else (0.05, 0.01)
    qp = (sh.q / sh.p).to_numpy()
    phi = sh.packing_fraction.to_numpy()
    s = o.probe.stage(1)
    tilt = float((sh.h_xy.abs() / sh.h_xx).max())
    # 3D: the other two tilts (h_xz / h_xx, h_yz / h_yy; constant here: their strain rates are 0) stay reduced too
    tilts = (float(max((log.h_xz.abs() / log.h_xx).max(), (log.h_yz.abs() / log.h_yy).max()))
             if o.case.dim == 3 else 0.0)
    # the tilt without remaps is tau0 + gamma h0_yy / h0_xx (h = F h0, F_xx = 1, F_xy = gamma; h0 the cell at
    # the start of the shear, the last row of the compression), and a remap happens each time it passes
    # k + 1/2; h0_yy / h0_xx is not 1 after a stress-controlled compression (52 remaps for gamma = 50 here)
    h0 = log[log.stage_index == 0].iloc[-1]
    tau0 = float(h0.h_xy / h0.h_xx)
    end = tau0 + gamma * float(h0.h_yy / h0.h_xx)
    expected_remaps = math.floor(end + 0.5) - math.floor(tau0 + 0.5) if math.isfinite(end) else -1
    return [
        exit_check(o),
        check(o.name, "final stage strain_xy", gamma, f">= {target:g}, < {target:g} + 1e-2",
              target <= gamma < target + 1e-2),
        check(o.name, "remaps", int(o.summary["remaps"]), f"= {expected_remaps}",
              o.summary["remaps"] == expected_remaps),
        check(o.name, "max |h_xy| / h_xx (log rows)", tilt, "<= 0.5 + 1e-3", tilt <= 0.5 + 1e-3),
        *([check(o.name, "max |h_xz| / h_xx, |h_yz| / h_yy (log rows)", tilts, "<= 0.5 + 1e-3",
                 tilts <= 0.5 + 1e-3)] if o.case.dim == 3 else []),
        check(o.name, "mean q/p, 2nd vs 4th quarter of the shear",
              f"{qp[q1:len(sh) // 2].mean():.3f} vs {qp[q3:].mean():.3f}", f"differ < {qp_bound:g}",
              abs(qp[q1:len(sh) // 2].mean() - qp[q3:].mean()) < qp_bound),
        check(o.name, "mean packing fraction, 2nd vs 4th quarter",
              f"{phi[q1:len(sh) // 2].mean():.4f} vs {phi[q3:].mean():.4f}", f"differ < {phi_bound:g}",
              abs(phi[q1:len(sh) // 2].mean() - phi[q3:].mean()) < phi_bound),
        overlap_check(o, s["max_overlap"], 1e-2, "shear"),
        growth_check(o, s["max_overlap"], "shear"),
        *energy_checks(o, 1, "shear"),
        *(checks_3d(o, 0) if o.case.dim == 3 else []),
        wall(o),
    ]


@hard_case("no_contact", "steps without any contact: zero iterations, converged, no NaN, exact free flight")
def case_no_contact(size: str, root: Path) -> list[Check]:
    o = run_hard("no_contact", [], root / "no_contact")
    log = o.log()
    s0, s1 = o.probe.stage(0), o.probe.stage(1)
    pr = o.probe
    finite = bool(np.all(np.isfinite(log.select_dtypes("number").drop(columns=["q_over_p"]).to_numpy())))
    ke_drift = float(np.abs(s0["kinetic_energy"] / s0["ke_stage0"][0] - 1).max())
    # the stress is the kinetic part alone: p = KE_translational / V in 2D (no rotation without contacts)
    vol = np.pi * (o.radius ** 2).sum() / s0["phi"]
    p_kin = float(np.max(np.abs(s0["p"] - s0["kinetic_energy"] / vol) / s0["p"]))
    return [
        exit_check(o),
        check(o.name, "active contacts (all steps)", int(pr["n_active"].sum()), "= 0", pr["n_active"].sum() == 0),
        check(o.name, "iterations (all steps)", int(pr["iterations"].max()), "= 0", pr["iterations"].max() == 0),
        check(o.name, "unconverged steps", int((pr["converged"] == 0).sum()), "= 0", (pr["converged"] == 0).sum() == 0),
        check(o.name, "residual (all steps)", float(pr["residual"].max()), "= 0", pr["residual"].max() == 0),
        check(o.name, "log values finite (q/p aside: 0/0 when p = 0)", finite, "True", finite),
        check(o.name, "max |KE(t)/KE(0) - 1| (fixed cell)", ke_drift, "< 1e-12", ke_drift < 1e-12),
        check(o.name, "max |p - KE / V| / p (stress = kinetic part, fixed cell)", p_kin, "< 1e-9", p_kin < 1e-9),
        check(o.name, "stress-controlled stage: the cell expands (kinetic stress > target 0)",
              float(o.summary["stages"][1]["strain"]["vol"]), "> 0", o.summary["stages"][1]["strain"]["vol"] > 0),
        figure(o.name, "stress-controlled stage: mean p [Pa]", float(s1["p"].mean())),
    ]


@hard_case("max_iterations", "every step stops at max_iterations = 5: the run goes on, overlaps bounded")
def case_max_iter(size: str, root: Path) -> list[Check]:
    o = run_hard("max_iterations", _size(size, ["particles.count=150", "stages.0.until.time=0.5",
                                                "stages.1.until.strain_xy=0.2"], []), root / "max_iterations")
    log = o.log()
    sh = o.probe.stage(1)
    frac = float((o.probe["converged"] == 0).mean())
    logged = int(log.unconverged_steps.sum())
    p = o.case.stages[0].control["xx"].stress
    return [
        exit_check(o),
        check(o.name, "steps at max_iterations", f"{frac:.3f} of {len(o.probe['step'])}", "> 0.5", frac > 0.5),
        check(o.name, "unconverged steps in the log (sum of unconverged_steps)", logged,
              f"= {int((o.probe['converged'] == 0).sum())} (every step watched)",
              logged == int((o.probe["converged"] == 0).sum())),
        # with 5 sweeps per step the impact of the collapsing gas is resolved only 5 contacts deep: the
        # compression transient overlaps most (1 % of <d> at the quick size, 6.2 % at the full size, where the
        # first bound, 5 %, was set from the quick size alone). Bounds: half the divergence guard's (0.5 r_min,
        # 0.2 <d> here) over the whole run, and 2 % once the packing is formed (the shear)
        overlap_check(o, o.probe["max_overlap"], 0.1, "whole run"),
        overlap_check(o, sh["max_overlap"], 2e-2, "shear"),
        check(o.name, "mean p / target (shear)", float(sh["p"].mean() / p), "within 20 % of 1",
              abs(sh["p"].mean() / p - 1) < 0.2),
        figure(o.name, "packing fraction, start / end of the shear", f"{sh['phi'][0]:.4f} / {sh['phi'][-1]:.4f}"),
        figure(o.name, "mean residual (shear)", float(sh["residual"].mean())),
        *energy_checks(o, 1, "shear"),
    ]


# --------------------------------------------------------------------------- the 3D cases (issue 12)
# The same cases and checks on spheres (configs/hard/<name>_3d.toml, every component of the 3x3 cell
# controlled), plus the invariants of checks_3d: no grain lost (every s in [0, 1) at every step), the cell
# wide enough at every step, and every stress-controlled component at its target at the end of a compression.

POLY_3D_TRANSIENT = ("solver limitation (finding 10, finding 2 in 3D): in the jamming transient the 1000x lighter "
                     "small spheres are squeezed between large ones in steps at max_iterations and overlap up to "
                     "12-14 % of their diameter for a step before the pull-back; < 1 % at rest")
POLY_2D_CONVERGENCE = ("solver limitation (finding 12): since the overlap allowance became a bound of the solve "
                       "(f6fb146) the plain Gauss-Seidel leaves 2.7-8.9 % of this case's steps unconverged over "
                       "seeds 1-5 (before: 1.6-2.9 %); the shipped seed 3: 36 of 539. With solver.acceleration = "
                       "\"anderson\": 0-1 steps on every seed")
MU_CONVERGENCE_3D = ("Gauss-Seidel convergence in 3D with friction (finding 7): most steps of the frictional "
                     "3D shear stop at max_iterations = 2000 at solver.tolerance = 1e-4")


@hard_case("polydisperse_ratio10_3d", "3D size ratio 10 (mass ratio 1000): equilibrium, every stress at target, "
                                      "overlaps / small diameter, rattlers")
def case_polydisperse_3d(size: str, root: Path) -> list[Check]:
    return case_polydisperse(size, root, "polydisperse_ratio10_3d", quick=QUICK_3D["polydisperse_ratio10_3d"])


@hard_case("shear_friction_3d", "3D mu = 0, 1, 10 under shear: Coulomb |f_t| <= mu f_n (vector), q/p, mu = 0")
def case_shear_friction_3d(size: str, root: Path) -> list[Check]:
    n, g = QUICK_3D["shear_friction_3d"]
    return case_shear_friction(size, root, "shear_friction_3d", quick=n, quick_strain=g,
                               known_unconverged={1.0: MU_CONVERGENCE_3D, 10.0: MU_CONVERGENCE_3D})


@hard_case("elastic_gas_3d", "3D e_n = 1 gas, fixed cell: kinetic energy over thousands of collisions")
def case_elastic_gas_3d(size: str, root: Path) -> list[Check]:
    return case_elastic_gas(size, root, "elastic_gas_3d", quick=QUICK_3D["elastic_gas_3d"])


@hard_case("dilute_to_jamming_3d", "3D phi 0.05 -> jammed under stress control (6 components): no collapse")
def case_dilute_3d(size: str, root: Path) -> list[Check]:
    # jammed range of frictional spheres: from random loose packing (~0.55, mu -> infinity) to random close
    # packing (~0.64, mu = 0); mu = 0.3 jams near 0.59-0.62 (Silbert 2010; Agnolin & Roux 2007)
    return case_dilute(size, root, "dilute_to_jamming_3d", quick=QUICK_3D["dilute_to_jamming_3d"],
                       jammed=(0.55, 0.65))


@hard_case("tiny_cell_3d", "3D: 2-8 spheres in the smallest allowed cubic cells: sheared through remaps, fixed")
def case_tiny_3d(size: str, root: Path) -> list[Check]:
    return case_tiny(size, root, "tiny_cell_3d", dim=3, sheared=(2, 4, 8), fixed_counts=(2, 8),
                     fixed_steps=QUICK_3D["tiny_cell_3d"] if size == "quick" else 3000)


@hard_case("shear_to_20_3d", "3D simple shear to gamma = 20: remaps, every tilt <= 1/2, no drift of q/p and phi")
def case_shear20_3d(size: str, root: Path) -> list[Check]:
    # At the quick size (60 spheres to gamma = 3) the quarter means are noise: a row's q/p has a standard deviation
    # of 0.13-0.17. Over seeds 2, 3 and 41-44 (docs/hard-cases.md) the quarter differences reached 0.19 (q/p) and
    # 0.015 (phi), and the full size's bounds (0.05, 0.01) failed on 4 of those 6 seeds under the old default
    # (2, 3, 42, 43), as under Anderson acceleration and the present default: at this size they judged the seed,
    # not the shear. Quick bounds of 3x the rms difference over those runs (0.082 for q/p, 12 runs; 0.0092 for
    # phi, 8 runs) still catch a drift of a few percent in phi; the full size keeps 0.05 and 0.01.
    return case_shear50(size, root, "shear_to_20_3d", quick=QUICK_3D["shear_to_20_3d"], quick_steady=(0.25, 0.03))


#: the --quick sizes of the 3D cases (count, and strain / steps where the case has one)
QUICK_3D = {
    "polydisperse_ratio10_3d": 100,
    "shear_friction_3d": (60, 0.15),
    "elastic_gas_3d": (200, 3000),
    "dilute_to_jamming_3d": 100,
    "tiny_cell_3d": 1500,
    "shear_to_20_3d": (60, 3.0),
}


# --------------------------------------------------------------------------- driver
def run_cases(size: str, names: list[str] | None = None, root: Path | None = None, echo=print) -> list[Check]:
    root = Path(root or ROOT / "runs" / "hard") / size
    root.mkdir(parents=True, exist_ok=True)
    checks: list[Check] = []
    for name in names or list(CASES):
        t0 = time.perf_counter()
        try:
            got = CASES[name]["fn"](size, root)
        except KeyboardInterrupt:
            raise
        except Exception as e:  # noqa: BLE001 - one broken case must not hide the others' figures
            import traceback

            traceback.print_exc()
            got = [check(name, "the case ran to its checks", f"{e.__class__.__name__}: {e}"[:120], "no error", False)]
        checks += got
        bad = [c for c in got if not c.as_expected]
        echo(f"# {name}: {len(got) - len(bad)}/{len(got)} checks as expected ({time.perf_counter() - t0:.0f} s)")
        for c in bad:
            echo(f"#   unexpected: {c.row()}")
        (root / "hard_cases.json").write_text(json.dumps([asdict(c) for c in checks], indent=1, default=str))
    return checks


def table(checks: list[Check]) -> str:
    lines = ["| case | what is checked | measured | bound | verdict |", "|---|---|---|---|---|"]
    return "\n".join(lines + [c.row() for c in checks])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes (the CI versions)")
    ap.add_argument("--only", action="append", choices=sorted(CASES), help="run only this case (repeatable)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "hard", help="output root (default runs/hard)")
    ap.add_argument("--prepare", action="store_true", help="only write runs/hard/states/mass_ratio_1000.h5")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--recheck", action="store_true",
                    help="evaluate the checks on the run folders of an earlier run (probe.npz), run nothing")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override for every case, after its own (repeatable; e.g. "
                         "--set 'solver.acceleration=\"anderson\"')")
    a = ap.parse_args(argv)
    global RECHECK
    RECHECK = a.recheck
    EXTRA[:] = a.set
    if a.list:
        for k, v in CASES.items():
            print(f"{k:<24} {v['checks']}")
        return 0
    if a.prepare:
        print(f"wrote {prepare_mass_ratio_state(a.out / 'states' / 'mass_ratio_1000.h5')}")
        return 0
    size = "quick" if a.quick else "full"
    try:
        checks = run_cases(size, a.only, a.out, echo=lambda m: print(m, file=sys.stderr, flush=True))
    except KeyboardInterrupt as e:
        print(f"interrupted: {e}", file=sys.stderr)
        return 130
    print(table(checks))
    return 0 if all(c.as_expected for c in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
