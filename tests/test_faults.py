"""Faults (GitHub issue 5): bad input, the divergence guard, interrupt and resume, kill -9, determinism, memory.

* bad input: one test per class of problem (TOML syntax, unknown key, wrong type, missing key, impossible
  value, inconsistent controls, a `from` file that is missing or not a state, the output folder), each
  through the CLI: exit 2, one line per problem naming the TOML key and the rule, no traceback; and a
  hypothesis property: random mutations of valid cases never give anything but ok or those messages;
* the divergence guard: NaN, runaway velocity, runaway overlap, a collapsed cell, a cell too small: exit 1,
  a message naming the step, the quantity and the likely cause, checkpoint.h5 left as the last good state
  and failed_state.h5 written;
* SIGINT / SIGTERM: exit 130 / 143 with every file closed and a checkpoint; the resumed run's log.csv equals
  the uninterrupted run's but the wall_time column, its snapshots and final state are bitwise identical;
* kill -9 (a real subprocess, killed at several moments): every earlier log row and snapshot stays
  readable, and resuming reaches the uninterrupted run's final state bit for bit;
* determinism: the same case and seed twice give identical log.csv (but wall_time) and snapshot data;
* memory: the resident set size does not grow with the number of steps (snapshots every few steps).
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import CaseError, case_from_dict, read_case_dict
from cdsim.initial import feasibility_problems
from cdsim.io.checkpoint import load_state, save_state
from cdsim.io.snapshots import read_snapshots
from cdsim.run import FAILED_STATE, RunInputError, resume_run, run_case

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

ISO = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}
SHEAR = {"xx": {"strain_rate": 0.0}, "yy": {"stress": 1e4}, "xy": {"strain_rate": 10.0}}


def fault_case_dict(**over) -> dict:
    """A small two-stage case (60 grains, ~1100 steps, a remap, unconverged steps, both snapshot cadences,
    checkpoints that fall between log rows): every piece of run-loop state that a resume must restore."""
    d = {
        "simulation": {"dt": 1e-4, "seed": 12},
        "particles": {"count": 60, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}, "velocity_rms": 0.01},
        "contact": {"friction": 0.4, "restitution_normal": 0.2},
        "cell": {"packing_fraction": 0.6},
        "solver": {"tolerance": 1e-6, "max_iterations": 25},
        "output": {"log_every": 7, "checkpoint_every": 100, "snapshot_every": 50},
        "stages": [
            {"name": "compress", "until": {"time": 0.04}, "control": copy.deepcopy(ISO)},
            {"name": "shear", "until": {"strain_xy": 0.9}, "control": copy.deepcopy(SHEAR),
             "snapshot_every_strain": 0.1},
        ],
    }
    for k, v in over.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
    return d


def write_case(path: Path, data: dict) -> Path:
    path.write_text(tomli_w.dumps(data))
    return path


# --------------------------------------------------------------------------- comparing run folders
def log_without_wall_time(run: Path) -> list[list[str]]:
    rows = list(csv.reader(io.StringIO((run / "log.csv").read_text())))
    k = rows[0].index("wall_time")
    return [r[:k] + r[k + 1:] for r in rows]


def snapshot_arrays(run: Path) -> list[dict]:
    return read_snapshots(run)


def assert_same_snapshots(a: Path, b: Path) -> None:
    fa, fb = snapshot_arrays(a), snapshot_arrays(b)
    assert len(fa) == len(fb), (len(fa), len(fb))
    for x, y in zip(fa, fb, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"frame at step {x['step']}: {key}")


def state_arrays(path: Path) -> dict:
    st, attrs = load_state(path)
    out = {k: getattr(st, k) for k in ("s", "v", "w", "h", "hdot", "image", "disp", "h_ref", "T_acc")}
    out.update({f"pairs.{k}": getattr(st.pairs, k)[: st.pairs.n] for k in ("pi", "pj", "shift", "P", "tangent")})
    out.update({f"scalar.{k}": getattr(st, k) for k in ("step", "time", "stage", "dt_prev", "n_remaps",
                                                        "n_rebuilds", "eq_hold", "ke_stage0", "stage_time")})
    out.update({f"energy_run.{k}": v for k, v in st.energy_run.as_dict().items()})
    return out


def assert_same_state(a: Path, b: Path) -> None:
    sa, sb = state_arrays(a), state_arrays(b)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def assert_same_run(a: Path, b: Path) -> None:
    """Bitwise: the log (but wall_time), every snapshot array, and the final checkpoint."""
    assert log_without_wall_time(a) == log_without_wall_time(b)
    assert_same_snapshots(a, b)
    assert_same_state(a / "checkpoint.h5", b / "checkpoint.h5")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run of the fault case."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    res = run_case(case_from_dict(fault_case_dict()), out)
    assert res.exit_code == 0, res.message
    return out


# =========================================================================== bad input
def cli(*args) -> tuple[int, str]:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r.exit_code, r.output


def assert_bad_input(code: int, out: str, *needles: str, max_lines: int = 2) -> None:
    assert code == 2, out
    assert "Traceback" not in out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert 1 <= len(lines) <= max_lines, out
    assert all(ln.startswith("error: ") for ln in lines), out
    for n in needles:
        assert n in out, (n, out)


@pytest.fixture
def demo(tmp_path) -> Path:
    return write_case(tmp_path / "case.toml", fault_case_dict())


def test_bad_input_toml_syntax_names_line_and_column(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[simulation]\ndt = 1e-4\n[particles\ncount = 3\n")
    code, out = cli("validate", p)
    assert_bad_input(code, out, "TOML syntax error", "line 3", "column")
    p.write_text('[simulation]\ndt = "1e-4\n')
    assert_bad_input(*cli("run", p, "-o", tmp_path / "never"), "line 2")
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("override, key", [
    ("contact.frictoin=0.3", "contact.frictoin"),
    ("stages.0.until.strain=0.1", "stages.0.until.strain"),
    ("extra.key=1", "extra"),
    ("particles.radius.mean=1e-3", "particles.radius.mean"),
])
def test_bad_input_unknown_key(demo, override, key):
    assert_bad_input(*cli("validate", demo, "--set", override), f"error: {key}: unknown key")


@pytest.mark.parametrize("override, key, rule", [
    ('contact.friction="0.3"', "contact.friction", "must be a number (got the string '0.3')"),
    ("particles.count=60.5", "particles.count", "must be an integer"),
    ("cell.remap=1", "cell.remap", "must be true or false"),
    ("output=3", "output", "must be a table"),
    ("stages={a=1}", "stages", "must be a list"),
    ("stages.0.control.xx=3", "stages.0.control.xx", "must be a table"),
    ("solver.criterion=\"mean\"", "solver.criterion", "must be 'quad', 'max', 'error', 'residual' or 'flow'"),
    ('particles.radius={distribution="gauss", value=1.0}', "particles.radius", "distribution must be one of"),
])
def test_bad_input_wrong_type(demo, override, key, rule):
    assert_bad_input(*cli("validate", demo, "--set", override), f"error: {key}: ", rule)


def test_solver_method_takes_only_its_stopping_rules(demo):
    # APGD stops on the residual or the flow rule (the flow bound is a speed, its measure the same velocity
    # residual as Gauss-Seidel's); Newton on the residual rule only
    code, out = cli("validate", demo, "--set", 'solver.method="apgd"', "--set", 'solver.criterion="flow"')
    assert code == 0, out
    assert_bad_input(*cli("validate", demo, "--set", 'solver.method="newton"', "--set", 'solver.criterion="flow"'),
                     "error: solver: ", "method 'newton' stops on 'residual' only")
    assert_bad_input(*cli("validate", demo, "--set", 'solver.method="apgd"', "--set", 'solver.criterion="quad"'),
                     "error: solver: ", "method 'apgd' stops on 'residual' or 'flow' only")


def test_anderson_acceleration_takes_gauss_seidel_and_its_rules(demo):
    # Anderson extrapolates Gauss-Seidel sweeps: not another method's iterates, and not under the error rule (its
    # estimate assumes the decay of plain sweeps)
    code, out = cli("validate", demo, "--set", 'solver.acceleration="anderson"', "--set", 'solver.criterion="flow"')
    assert code == 0, out
    assert_bad_input(*cli("validate", demo, "--set", 'solver.acceleration="anderson"', "--set",
                          'solver.method="apgd"'),
                     "error: solver: ", "acceleration 'anderson' accelerates Gauss-Seidel sweeps")
    assert_bad_input(*cli("validate", demo, "--set", 'solver.acceleration="anderson"', "--set",
                          'solver.criterion="error"'),
                     "error: solver: ", "the error estimate assumes the decay of plain Gauss-Seidel sweeps")
    assert_bad_input(*cli("validate", demo, "--set", 'solver.acceleration="aitken"'),
                     "error: solver.acceleration: ", "must be 'none' or 'anderson'")


def test_bad_input_missing_required_keys(tmp_path):
    d = fault_case_dict()
    del d["simulation"]["dt"]
    del d["particles"]["density"]
    code, out = cli("validate", write_case(tmp_path / "c.toml", d))
    assert_bad_input(code, out, "error: simulation.dt: required key is missing",
                     "a generated sample needs particles.density")
    d = fault_case_dict()
    del d["stages"][1]["control"]["yy"]
    assert_bad_input(*cli("validate", write_case(tmp_path / "c.toml", d)),
                     "error: stages.1.control.yy: missing: every component (xx, yy, xy) needs stress")
    d = fault_case_dict()
    del d["stages"]
    assert_bad_input(*cli("validate", write_case(tmp_path / "c.toml", d)), "stages: required key is missing")


@pytest.mark.parametrize("override, key, rule", [
    ("contact.friction=-0.1", "contact.friction", "must be greater than or equal to 0"),
    ("contact.restitution_normal=1.5", "contact.restitution_normal", "less than or equal to 1"),
    ("simulation.dt=0.0", "simulation.dt", "greater than 0"),
    ("simulation.dt=nan", "simulation.dt", "finite"),
    ("particles.count=1", "particles.count", "greater than or equal to 2"),
    ("particles.count=1000000000000", "particles.count", "at most"),
    ("cell.packing_fraction=0.85", "cell.packing_fraction", "not reachable by the generator"),
    ("particles.count=4", "cell.packing_fraction", "must be at least"),
    ('particles.radius={distribution="lognormal", median=1e-3, sigma=0.01, min=1e-3, max=1.0000001e-3}',
     "particles.radius", "keep too little of the distribution"),
    ("solver.min_iterations=50", "solver", "min_iterations must be <= max_iterations"),
    ("simulation.dimension=4", "simulation.dimension", "must be 2 or 3"),
])
def test_bad_input_impossible_value(demo, override, key, rule):
    assert_bad_input(*cli("validate", demo, "--set", override), f"error: {key}: ", rule)


def test_lognormal_bounds_are_bad_input_for_run_too(demo, tmp_path):
    """Issue 5 (a): this used to raise GenerationError as a traceback with exit 1."""
    ov = 'particles.radius={distribution="lognormal", median=1e-3, sigma=0.01, min=1e-3, max=1.0000001e-3}'
    assert_bad_input(*cli("run", demo, "-o", tmp_path / "r", "--set", ov), "particles.radius")
    assert not (tmp_path / "r").exists()


def test_generation_failure_is_bad_input_and_leaves_nothing(tmp_path, monkeypatch):
    """A sample the generator cannot build (checked only when generating) is bad input too (exit 2)."""
    import cdsim.initial
    from cdsim.generate import GenerationError

    def fail(*a, **k):
        raise GenerationError("could not remove the overlaps of 60 grains at packing fraction 0.6")

    monkeypatch.setattr(cdsim.initial, "generate_sample", fail)
    with pytest.raises(RunInputError, match="cell.packing_fraction: could not remove the overlaps"):
        run_case(case_from_dict(fault_case_dict()), tmp_path / "r")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("override, key, rule", [
    ("stages.0.control.xx={stress=1e4, strain_rate=0.1}", "stages.0.control.xx", "gives both stress and strain_rate"),
    ("stages.0.control.yy={stress=-5.0}", "stages.0.control.yy.stress", "tensile"),
    ("stages.1.until.strain_xy=-0.5", "stages.1.until.strain_xy", "never reached"),
    ("stages.0.control.yx={stress=0.0}", "stages.0.control.yx", "lower-triangular"),
    ("stages.0.until={}", "stages.0.until", "no end condition"),
    ("stages.0.until={equilibrium=true}", "stages.0.until", "might never be reached"),
    ("stages.1.name=\"compress\"", "stages.1.name", "used twice"),
])
def test_bad_input_inconsistent_controls(demo, override, key, rule):
    assert_bad_input(*cli("validate", demo, "--set", override), f"error: {key}: ", rule)


def _from_case(tmp_path, src) -> Path:
    d = fault_case_dict()
    d["particles"] = {"from": str(src)}
    del d["cell"]
    return write_case(tmp_path / "from.toml", d)


def test_bad_input_from_file(tmp_path, reference):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["x"] = 1
    broken = tmp_path / "nan.h5"
    st, _ = load_state(reference / "checkpoint.h5")
    st.v[3, 0] = np.nan
    save_state(st, broken)
    heavy = tmp_path / "zero_mass.h5"
    st, _ = load_state(reference / "checkpoint.h5")
    st.mass[5] = 0.0
    save_state(st, heavy)
    cases = [
        (tmp_path / "nothere.h5", "no such file"),
        (text, "not an HDF5 file"),
        (plain, "not a cdsim state"),
        (reference / "snapshots.d" / "frame_000001.h5", "a cdsim snapshot file but not a cdsim state"),
        (reference, "a folder, not a checkpoint file"),
        (broken, "v has NaN or Inf values"),
        (heavy, "mass must be > 0"),
    ]
    for src, rule in cases:
        code, out = cli("validate", _from_case(tmp_path, src))
        assert_bad_input(code, out, "error: particles.from: ", rule)
        code, out = cli("run", _from_case(tmp_path, src), "-o", tmp_path / "r")
        assert_bad_input(code, out, "particles.from", rule)
        assert not (tmp_path / "r").exists()
    assert cli("validate", _from_case(tmp_path, reference / "checkpoint.h5"))[0] == 0


def test_bad_input_output_folder(demo, tmp_path, reference):
    before = (reference / "log.csv").read_bytes()
    assert_bad_input(*cli("run", demo, "-o", reference), "already holds a run", "--overwrite")
    assert (reference / "log.csv").read_bytes() == before
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert_bad_input(*cli("run", demo, "-o", blocker), "exists and is not a folder")
    assert_bad_input(*cli("run", demo, "-o", blocker / "sub"), "cannot be written")
    assert_bad_input(*cli("run", demo, "--set", 'output.directory="a\u0000b"'), "not a usable path")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            assert_bad_input(*cli("run", demo, "-o", ro / "r"), "cannot be written")
        finally:
            ro.chmod(0o700)


def test_bad_input_overrides(demo):
    assert_bad_input(*cli("validate", demo, "--set", "stages.5.dt=1e-4"), "stages.5.dt", "no such place")
    assert_bad_input(*cli("validate", demo, "--set", "contact.friction"), "key.path=value")
    assert_bad_input(*cli("validate", demo, "--set", "stages.x.dt=1e-4"), "no such place")


def test_resume_bad_input(tmp_path, reference):
    assert_bad_input(*cli("resume", tmp_path), "not a run folder")
    assert_bad_input(*cli("resume", reference), "already finished")
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(reference, broken)
    with h5py.File(broken / "checkpoint.h5", "a") as f:  # pretend it stopped inside stage 1
        f.attrs["stage"], f.attrs["stage_step"] = 1, 5
    text = (broken / "log.csv").read_text()
    (broken / "log.csv").write_text(text.replace("wall_time", "wall", 1))
    assert_bad_input(*cli("resume", broken), "cannot resume", "columns differ")
    (broken / "checkpoint.h5").write_bytes(b"garbage")
    assert_bad_input(*cli("resume", broken), "cannot resume", "not an HDF5 file")


# --------------------------------------------------------------------------- hypothesis: no traceback ever
_VALUES = hs.one_of(
    hs.sampled_from([0, 1, -1, 2, 3, 7, 10 ** 7, 10 ** 12, 2 ** 63 - 1, -(2 ** 63)]),
    hs.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, 1e300, -1e300, 1e-4, 0.85, 2.0, float("nan"),
                     float("inf"), -float("inf")]),
    hs.booleans(),
    hs.sampled_from(["", "auto", "stop", "mono", "quad", "xx", "0.3", "\u0000", "../nothere.h5", "x" * 300]),
    hs.just([]), hs.just({}), hs.just([1.0, 2.0]), hs.just([[1.0, 0.0], [0.0, 1.0]]),
    hs.just([[0.02, 0.0], [0.0, 0.02]]), hs.just({"stress": 1.0}), hs.just({"strain_rate": -0.5}),
    hs.just({"distribution": "lognormal", "median": 1e-3, "sigma": 0.5}),
)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def _mutate(data: dict, draw) -> dict:
    d = copy.deepcopy(data)
    for _ in range(draw(hs.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        path = draw(hs.sampled_from(paths))
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        last = path[-1]
        op = draw(hs.sampled_from(["replace", "delete", "add", "rename"]))
        if op == "replace":
            parent[last] = copy.deepcopy(draw(_VALUES))  # hs.just() hands out one shared object
        elif op == "delete":
            del parent[last]
        elif op == "add" and isinstance(parent[last], dict):
            parent[last][draw(hs.sampled_from(["x", "count", "stress", "from", "h", "until", "dt", "xy"]))] = \
                copy.deepcopy(draw(_VALUES))
        elif op == "rename" and isinstance(parent, dict):
            parent[str(last) + draw(hs.sampled_from(["_", "s", "x"]))] = parent.pop(last)
    return d


def _bases(tmp_path_factory) -> list[dict]:
    bases = [fault_case_dict()]
    for name in ("polydisperse_ratio10", "tiny_cell", "shear_friction", "no_contact"):
        bases.append(read_case_dict(ROOT / "configs" / "hard" / f"{name}.toml"))
    bases.append(read_case_dict(ROOT / "configs" / "demo.toml"))
    return bases


@pytest.fixture(scope="module")
def base_cases(tmp_path_factory, reference):
    bases = _bases(tmp_path_factory)
    d = fault_case_dict()
    d["particles"] = {"from": str(reference / "checkpoint.h5")}
    del d["cell"]
    bases.append(d)
    return bases


def _validate_like_the_cli(data: dict) -> list:
    """What `cdsim validate` does with a parsed case: the schema, then the feasibility checks."""
    try:
        case = case_from_dict(data)
    except CaseError as e:
        return e.problems
    return feasibility_problems(case, ROOT)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hs.data())
def test_random_mutations_never_give_a_traceback(base_cases, data):
    base = data.draw(hs.sampled_from(base_cases))
    mutated = _mutate(base, data.draw)
    problems = _validate_like_the_cli(mutated)  # anything but CaseError propagates and fails the test
    for path, msg in problems:
        assert isinstance(path, str) and isinstance(msg, str) and msg.strip()
        assert "Traceback" not in msg and "\n" not in msg
        assert len(msg) < 400, msg


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hs.data())
def test_random_mutations_through_the_cli(base_cases, tmp_path_factory, data):
    """The same, end to end through `cdsim validate` on a TOML file, text-level damage included."""
    base = data.draw(hs.sampled_from(base_cases))
    mutated = _mutate(base, data.draw)
    try:
        text = tomli_w.dumps(mutated)
    except (TypeError, ValueError):  # e.g. a NUL character: not writable as TOML; damage the text instead
        text = tomli_w.dumps(base)
    if data.draw(hs.booleans()):
        k = data.draw(hs.integers(0, len(text)))
        text = text[:k] + data.draw(hs.sampled_from(["[", "]", "=", '"', "\n[[stages]]\n", "x", "{", "\u00e9"])) \
            + text[k:]
    p = tmp_path_factory.mktemp("hyp") / "case.toml"
    p.write_text(text, encoding="utf-8")
    code, out = cli("validate", p)
    assert code in (0, 2), out
    assert "Traceback" not in out
    if code == 2:
        assert all(ln.startswith("error: ") for ln in out.splitlines() if ln.strip()), out


# =========================================================================== divergence guard
def assert_interrupted_run_resumes_bitwise(d: dict, tmp_path: Path, at_step: int) -> None:
    """The case dict d run uninterrupted, and run again with a SIGINT after step at_step (exit 130) then
    resumed (cdsim resume): the two runs are the same bit for bit (assert_same_run)."""
    import os
    import signal

    from cdsim.run import resume_run

    ref = tmp_path / "ref"
    assert run_case(case_from_dict(d), ref).exit_code == 0
    out = tmp_path / "r"
    with patched_stepper(lambda st, rep: os.kill(os.getpid(), signal.SIGINT), at_step=at_step):
        assert run_case(case_from_dict(d), out).exit_code == 130
    assert resume_run(out).exit_code == 0
    assert_same_run(out, ref)


@contextlib.contextmanager
def patched_stepper(action, at_step: int):
    """Every Stepper that cdsim.run creates calls ``action(state, report)`` after step ``at_step``."""
    import cdsim.run as run_mod

    base = run_mod.Stepper

    class Faulty(base):
        def step(self, st):
            rep = super().step(st)
            if st.step == at_step:
                action(st, rep)
            return rep

    run_mod.Stepper = Faulty
    try:
        yield
    finally:
        run_mod.Stepper = base


def _nan_velocity(st, rep):
    st.v[7, 1] = np.nan
    rep.kinetic_energy = float("nan")


def _runaway(st, rep):
    st.v[11] = [3.0e3, 0.0]  # 0.3 m in one step of 1e-4 s
    rep.translational_energy += 0.5 * st.mass[11] * 9e6


def _overlap(st, rep):
    rep.max_overlap = 0.6 * float(st.radius.min())


def _collapse(st, rep):
    st.h[1, 1] = -st.h[1, 1]


@pytest.mark.parametrize("action, words", [
    (_nan_velocity, ["the kinetic energy is NaN or Inf", "likely cause: velocities overflowing"]),
    (_runaway, ["runaway velocity: grain 11 moves 0.3 m in one step", "likely cause: energy fed in"]),
    (_overlap, ["the largest overlap is", "deeper than 0.5 x the smallest radius", "likely cause: contacts"]),
    (_collapse, ["the cell has collapsed", "likely cause: an imposed strain rate"]),
])
def test_divergence_guard(tmp_path, action, words):
    out = tmp_path / "r"
    with patched_stepper(action, at_step=234):
        res = run_case(case_from_dict(fault_case_dict()), out)
    assert res.exit_code == 1 and res.status == "failed"
    msg = res.message
    assert msg.startswith("step 234 (t = 0.0234 s, stage 'compress'): "), msg
    for w in words:
        assert w in msg, msg
    assert "Last good state: checkpoint.h5 (step 200); state after the failing step: failed_state.h5" in msg
    # the last good state is on disk, untouched; the failing one beside it for diagnosis
    assert load_state(out / "checkpoint.h5")[0].step == 200
    assert load_state(out / FAILED_STATE)[0].step == 234
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 1 and summary["message"] == msg
    last = log_without_wall_time(out)[-1]
    assert last[0] == "234" and last[-1] == "failed"
    assert not (out / "error.txt").exists()


def test_divergence_guard_through_the_cli(tmp_path, demo):
    with patched_stepper(_runaway, at_step=120):
        r = runner.invoke(app, ["run", str(demo), "-o", str(tmp_path / "r"), "--quiet"])
    assert r.exit_code == 1
    assert "cdsim: failed: step 120" in r.output and "runaway velocity" in r.output and "Traceback" not in r.output


def test_natural_divergence_a_cell_too_light_and_too_fast(tmp_path):
    """No injection: a stress-controlled cell of negligible mass with the rate bound lifted collapses
    within a step; the guard names it (exit 1) instead of running on with garbage."""
    d = fault_case_dict(cell={"packing_fraction": 0.3, "mass": 1e-30, "max_strain_rate": 1e30})
    res = run_case(case_from_dict(d), tmp_path / "r")
    assert res.exit_code == 1, res.message
    assert res.message.startswith("step 1 ") and "likely cause" in res.message
    assert (tmp_path / "r" / FAILED_STATE).exists()
    assert load_state(tmp_path / "r" / "checkpoint.h5")[0].step == 0


def test_the_guard_costs_no_false_alarm_on_a_fast_elastic_gas(tmp_path):
    d = fault_case_dict(particles={"velocity_rms": 2.0}, contact={"restitution_normal": 1.0, "friction": 0.0},
                        cell={"packing_fraction": 0.2})
    d["stages"] = [{"until": {"steps": 300}, "control": {c: {"strain_rate": 0.0} for c in ("xx", "yy", "xy")}}]
    res = run_case(case_from_dict(d), tmp_path / "r")
    assert res.exit_code == 0, res.message


# =========================================================================== interrupt and resume
@pytest.mark.parametrize("sig, code, at_step", [
    (signal.SIGINT, 130, 345),     # inside the compression, between checkpoints and log rows
    (signal.SIGTERM, 143, 777),    # inside the shear, after snapshots triggered by strain
    (signal.SIGINT, 130, 400),     # the last step of the compression: stops between the two stages
])
def test_interrupt_then_resume_equals_the_uninterrupted_run(tmp_path, reference, sig, code, at_step):
    out = tmp_path / "r"
    with patched_stepper(lambda st, rep: os.kill(os.getpid(), sig), at_step=at_step):
        res = run_case(case_from_dict(fault_case_dict()), out)
    assert res.exit_code == code and res.status == "interrupted"
    assert f"after step {at_step}" in res.message
    st, _ = load_state(out / "checkpoint.h5")
    assert st.step == at_step
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == code
    # no trace of the interruption in the log or the snapshots: they are a prefix of the reference
    ref_log = log_without_wall_time(reference)
    got = log_without_wall_time(out)
    assert got == ref_log[: len(got)] and int(got[-1][0]) <= at_step < int(ref_log[len(got)][0])
    res = resume_run(out)
    assert res.exit_code == 0, res.message
    assert_same_run(out, reference)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumes"] == 1 and [s["end_reason"] for s in summary["stages"]] == ["time", "strain"]


def test_determinism_same_case_same_seed(tmp_path, reference):
    res = run_case(case_from_dict(fault_case_dict()), tmp_path / "again")
    assert res.exit_code == 0
    assert_same_run(tmp_path / "again", reference)
    # and a different seed really gives another run
    res = run_case(case_from_dict(fault_case_dict(simulation={"seed": 13})), tmp_path / "other")
    assert log_without_wall_time(tmp_path / "other") != log_without_wall_time(reference)


def test_run_resume_flag(tmp_path, demo, reference):
    out = tmp_path / "r"
    with patched_stepper(lambda st, rep: os.kill(os.getpid(), signal.SIGTERM), at_step=500):
        code, _ = cli("run", demo, "-o", out, "--quiet")
    assert code == 143
    code, output = cli("run", demo, "-o", out, "--quiet", "--resume")
    assert code == 0, output
    assert_same_run(out, reference)
    code, output = cli("run", demo, "-o", out, "--quiet", "--resume")  # finished: nothing to do
    assert code == 0 and "nothing to do" in output
    assert_bad_input(*cli("run", demo, "-o", out, "--resume", "--set", "contact.friction=0.1"),
                     "holds a run of a different case")


# --------------------------------------------------------------------------- kill -9
def _cdsim(*args) -> list[str]:
    return [sys.executable, "-m", "cdsim", *map(str, args)]


def _complete_log_rows(run: Path, ncols: int) -> list[list[str]]:
    text = (run / "log.csv").read_text()
    complete = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(complete)))
    assert all(len(r) == ncols for r in rows), "a complete log line with the wrong width"
    return rows


def _kill_when(proc, run: Path, min_rows: int, timeout: float = 120.0) -> bool:
    """SIGKILL the process once its log has at least min_rows rows; False if it finished first."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return False
        try:
            n = (run / "log.csv").read_bytes().count(b"\n")
        except FileNotFoundError:
            n = 0
        if n >= min_rows:
            proc.kill()
            proc.wait()
            return True
        time.sleep(0.01)
    raise AssertionError("the run did not get going")


def test_kill_9_at_several_moments_then_resume(tmp_path, reference):
    """Kill the real CLI process three times (log rows 30, 90, 140 of ~240), each time check what is on disk,
    resume it, and at the end compare with the uninterrupted run bit for bit."""
    case = write_case(tmp_path / "case.toml", fault_case_dict())
    out = tmp_path / "r"
    ncols = len(log_without_wall_time(reference)[0]) + 1
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(_cdsim("run", case, "-o", out, "--quiet"), env=env)
    kills = 0
    for rows in (30, 90, 140):
        if not _kill_when(proc, out, rows):
            break
        kills += 1
        # every complete log row and every listed snapshot is readable
        logged = _complete_log_rows(out, ncols)
        frames = read_snapshots(out)
        assert [f["step"] for f in frames] == sorted(f["step"] for f in frames)
        assert load_state(out / "checkpoint.h5")[0].step >= 0 and len(logged) > 1
        assert not (out / "summary.json").exists() or json.loads((out / "summary.json").read_text())
        proc = subprocess.Popen(_cdsim("resume", out, "--quiet"), env=env)
    assert proc.wait(timeout=300) == 0
    assert kills >= 2
    assert_same_run(out, reference)


# =========================================================================== memory
def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
@pytest.mark.parametrize("snapshot_every, bound_mb", [(0, 0.5), (10, 3.0)])
def test_memory_does_not_grow_with_steps(tmp_path, snapshot_every, bound_mb):
    """2400 steps with a log row every step: the resident set size between step 1200 and step 2400 (after the
    first remap at step ~1000, which loads its kernels) grows by less than 0.5 MB without snapshots (measured:
    a few kB), and by less than 3 MB with a snapshot every 10 steps (120 more frames; measured ~0.5 MB).
    The writer keeps ~60 bytes per frame and nothing else is kept per step; HDF5 needs ~1-2 kB per frame
    transiently while it rewrites the master file, which raises the high-water mark by that much
    (docs/hard-cases.md, "Memory")."""
    import cdsim.run as run_mod

    rss = {}
    base = run_mod.Stepper

    class Measured(base):
        def step(self, st):
            rep = super().step(st)
            if st.step in (1200, 1800, 2400):
                import gc

                gc.collect()
                rss[st.step] = _rss_kb()
            return rep

    d = fault_case_dict(output={"log_every": 1, "snapshot_every": snapshot_every, "checkpoint_every": 500},
                        solver={"max_iterations": 10})
    d["stages"] = [{"until": {"steps": 2400}, "control": copy.deepcopy(SHEAR)}]
    run_mod.Stepper = Measured
    try:
        res = run_case(case_from_dict(d), tmp_path / "r")
    finally:
        run_mod.Stepper = base
    assert res.exit_code == 0, res.message
    assert len(read_snapshots(tmp_path / "r")) == (241 if snapshot_every else 2)
    growth_mb = (rss[2400] - rss[1200]) / 1024
    assert growth_mb < bound_mb, rss
