"""Parameter sweeps: one base case, a grid and/or a list of override sets, one run folder per point.

A sweep file (TOML, see docs/batch.md and configs/sweep_friction.toml)::

    base = "demo.toml"                    # the base case, relative to the sweep file
    output = "runs/sweep_friction"        # output root, relative to the working directory
    executor = "local"                    # or "dask"
    [set]                                 # fixed overrides, applied to every point
    "particles.count" = 200
    [grid]                                # cartesian product, in this order
    "contact.friction" = [0.1, 0.3, 0.5]
    "simulation.seed" = [1, 2]
    [[points]]                            # explicit override sets, added to the grid's points
    "contact.friction" = 0.0

Every point is a list of ``--set`` overrides (``key.path=value``, the value in TOML syntax) applied to the
base case by exactly the code that ``cdsim run --set`` uses (:func:`cdsim.config.apply_overrides`).

The life of a sweep (``run_sweep``): load and check the sweep file (pydantic, located errors) -> build
and validate EVERY point's case (schema and feasibility) -> refuse the sweep if any point is invalid
(nothing is run) -> plan (skip the points whose run folder holds a finished run of the same resolved
case, resume the interrupted ones, run the rest) -> warm the numba cache once in this process -> run the
points on a local process pool or on Dask -> write ``<output>/index.csv``.

Each point runs :func:`cdsim.run.run_case` in-process in a worker (not ``cdsim run`` as a subprocess):
a worker process loads the compiled numba kernels once and reuses them for all its points, instead of
paying the interpreter start, the imports and the kernel loading (about 1 s) per point; the case dict
travels already validated; and the result comes back as a value, not by parsing files. Local workers are
started with the ``spawn`` method (no state forked from a parent that already ran numba) and ignore
SIGINT/SIGTERM while idle: the run loop installs its own handlers for the time of a run (clean stop after
the current step, checkpoint written, exit 130/143), so a Ctrl-C or a ``scancel`` stops the running
points cleanly and a rerun of the sweep resumes them. Dask runs its tasks in worker threads, where no
signal handler can be installed; that is harmless (the handlers are skipped) but an interrupted Dask
sweep loses its in-flight runs, which the next run of the sweep starts over.

Exit codes of ``cdsim sweep``: 0 every point succeeded (ran now or before), 1 at least one run did not
end with exit code 0 (the index is complete nonetheless), 2 bad sweep input (nothing was run),
130 / 143 the sweep was interrupted by SIGINT / SIGTERM (index written, rerun to continue).
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SWEEP_OK, SWEEP_FAILED, SWEEP_BAD_INPUT = 0, 1, 2
INDEX_NAME = "index.csv"
ERROR_FILE = "error.txt"
#: final observables copied from summary.json["final"] into the index
OBSERVABLES = ("p", "q", "q_over_p", "packing_fraction", "coordination", "n_contacts")
JOBQUEUE_CLASSES = {"slurm": "SLURMCluster", "pbs": "PBSCluster", "sge": "SGECluster", "lsf": "LSFCluster",
                    "htcondor": "HTCondorCluster", "oar": "OARCluster", "moab": "MoabCluster"}
DASK_MISSING = ("Dask is an optional extra of cdsim: install it with  pip install 'cdsim[dask]'  "
                "(dask, distributed, and dask-jobqueue for batch-queue clusters)")
_INTERRUPTED = {signal.SIGINT: 130, signal.SIGTERM: 143}
_NAME_OK = re.compile(r"[^A-Za-z0-9._+=-]")
_MAX_NAME = 120


class SweepInputError(Exception):
    """Bad sweep input (exit code 2): every problem as (where, message); nothing was run."""

    def __init__(self, problems: list[tuple[str, str]]):
        self.problems = problems
        super().__init__("\n".join(f"{p}: {m}" if p else m for p, m in problems))


# --------------------------------------------------------------------------- the sweep file schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class JobQueue(BaseModel):
    """[dask.jobqueue]: a dask-jobqueue cluster. ``kind`` picks the class, ``jobs`` the number of batch jobs;
    every other key is passed to the class unchanged (cores, memory, queue, account, walltime, ...)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    kind: Literal["slurm", "pbs", "sge", "lsf", "htcondor", "oar", "moab"]
    jobs: int = Field(1, ge=1, description="batch jobs to submit (cluster.scale(jobs=...))")

    def cluster_kwargs(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class DaskSettings(_Strict):
    """[dask]: where the Dask workers are. Neither address nor jobqueue: a LocalCluster on this machine."""

    scheduler: str | None = Field(None, description="address of a running scheduler, e.g. tcp://host:8786")
    scheduler_file: str | None = Field(None, description="a scheduler file (dask scheduler --scheduler-file)")
    jobqueue: JobQueue | None = None

    @model_validator(mode="after")
    def _one_place(self):
        given = [k for k in ("scheduler", "scheduler_file", "jobqueue") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of dask.scheduler, dask.scheduler_file, dask.jobqueue (got {', '.join(given)})")
        return self


class SweepFile(_Strict):
    """A whole sweep file."""

    base: str = Field(description="base case file, relative to the sweep file")
    output: str | None = Field(None, description="output root (default runs/<sweep file stem>), relative to cwd")
    set_: dict[str, Any] = Field(default_factory=dict, alias="set", description="overrides for every point")
    grid: dict[str, Any] = Field(default_factory=dict, description="key.path -> list of values (product)")
    points: list[dict[str, Any]] = Field(default_factory=list, description="explicit override sets")
    labels: dict[str, str] = Field(default_factory=dict, description="key.path -> short name in folder names")
    executor: Literal["local", "dask"] = "local"
    workers: int | None = Field(None, ge=1, description="local processes / LocalCluster workers (default: CPUs)")
    dask: DaskSettings = DaskSettings()


# --------------------------------------------------------------------------- values, keys, names
def toml_value(v: Any) -> str:
    """A Python value as a TOML value literal (the right-hand side of a ``--set`` override)."""
    import datetime as _dt

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (_dt.datetime, _dt.date, _dt.time)):
        return v.isoformat()
    raise TypeError(f"cannot write {type(v).__name__} as a TOML value")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def short_value(v: Any) -> str:
    """A value as it appears in a folder name: 0.3, 1e4, 2, 1e-5, true, bidisperse."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isfinite(v):
        d = Decimal(repr(v)).normalize()
        sign, digits, exp = d.as_tuple()
        plain = format(d, "f")
        mant = "".join(map(str, digits))
        mant = mant[0] + ("." + mant[1:] if len(mant) > 1 else "")
        expo = ("-" if sign else "") + f"{mant}e{exp + len(digits) - 1}"
        return expo if len(expo) < len(plain) else plain
    if isinstance(v, str):
        return v
    return toml_value(v)


def csv_value(v: Any) -> str:
    return v if isinstance(v, str) else toml_value(v)


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """{"contact": {"friction": x}} -> {"contact.friction": x}. A key that holds a dot is a full path and
    takes its value whole (so ``"particles.radius" = {distribution = "mono", value = 1e-3}`` replaces the
    table); a plain key holding a table is descended."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and "." not in k:
            out.update(_flatten(v, path))
        else:
            out[path] = v
    return out


def _quote_path(path: str) -> str:
    return json.dumps(path) if ("." in path or not path) else path


def _check_key(key: str) -> str | None:
    parts = key.split(".")
    if any(not p.strip() for p in parts) or "=" in key:
        return "is not a key path like contact.friction or stages.1.control.xy.strain_rate"
    return None


def _labels(keys: list[str], user: dict[str, str]) -> dict[str, str]:
    """The shortest unique suffix of each key path: contact.friction -> friction."""
    split = {k: k.split(".") for k in keys}
    out = {}
    for k in keys:
        if k in user:
            out[k] = user[k]
            continue
        p = split[k]
        n = 1
        while n < len(p):
            suf = p[-n:]
            clash = any(o != k and split[o][-n:] == suf for o in keys) or ".".join(suf) in user.values()
            if not clash and not suf[0].isdigit():
                break
            n += 1
        out[k] = ".".join(p[-n:])
    return out


def _sanitize(name: str) -> str:
    s = _NAME_OK.sub("_", name).strip(".")
    return s or "point"


# --------------------------------------------------------------------------- the sweep and its points
@dataclass
class Point:
    index: int
    name: str
    values: dict[str, Any]          # swept key path -> value at this point
    overrides: list[str]            # every --set of this point: fixed ones first, then the swept values
    run_dir: Path                   # as the user sees it (relative to cwd when the output root is)
    data: dict | None = None        # the case dict after the overrides (validated)
    dim: int = 2
    action: str = "run"             # run | skip | resume
    reason: str = ""
    result: dict | None = None      # what the worker returned (or what the run folder holds, when skipped)


@dataclass
class Sweep:
    path: Path
    spec: SweepFile
    base: Path
    root: Path
    keys: list[str]
    fixed: list[str]
    points: list[Point]
    executor: str
    workers: int | None


def _toml_path(loc: tuple) -> str:
    return ".".join(str(p) if isinstance(p, int) else _quote_path(str(p)) for p in loc)


def load_sweep(path: str | os.PathLike, overrides: list[str] | tuple = (), output: str | os.PathLike | None = None,
               executor: str | None = None, workers: int | None = None) -> Sweep:
    """Read and check a sweep file and build its points (not yet validated against the case schema).

    ``overrides`` (``--set`` strings) are applied to every point after the file's [set] table; ``output``,
    ``executor`` and ``workers`` replace the file's values. Raises SweepInputError.
    """
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepInputError([("", f"sweep file not found: {p}")]) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SweepInputError([("", f"cannot read sweep file {p}: {e}")]) from None
    except tomllib.TOMLDecodeError as e:
        raise SweepInputError([("", f"{p}: TOML syntax error: {e}")]) from None
    try:
        spec = SweepFile.model_validate(raw)
    except ValidationError as e:
        probs = []
        for err in e.errors(include_url=False):
            loc = tuple("set" if x == "set_" else x for x in err["loc"])
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key (typo?): not part of the sweep file schema"
            elif err["type"] == "missing":
                msg = "required key is missing"
            elif msg.startswith("Value error, "):
                msg = msg[len("Value error, "):]
            probs.append((_toml_path(loc), msg))
        raise SweepInputError(probs) from None

    problems: list[tuple[str, str]] = []
    if executor is not None and executor not in ("local", "dask"):
        problems.append(("--executor", f"'{executor}' is not an executor: use local or dask"))
    fixed_map = _flatten(spec.set_)
    for k in fixed_map:
        if (why := _check_key(k)):
            problems.append((f"set.{_quote_path(k)}", why))
    fixed = [f"{k}={toml_value(v)}" for k, v in fixed_map.items()]
    cli_keys = []
    for ov in overrides:
        if "=" not in ov:
            problems.append((ov, "an override is key.path=value (value in TOML syntax)"))
            continue
        cli_keys.append(ov.split("=", 1)[0].strip())
    fixed += list(overrides)

    grid = _flatten(spec.grid)
    for k, vals in grid.items():
        where = f"grid.{_quote_path(k)}"
        if (why := _check_key(k)):
            problems.append((where, why))
        elif not isinstance(vals, list):
            problems.append((where, "must be a list of values, e.g. [0.1, 0.3, 0.5]"))
        elif not vals:
            problems.append((where, "is empty: give at least one value"))
        else:
            lits = [toml_value(v) for v in vals]
            dup = sorted({x for x in lits if lits.count(x) > 1})
            if dup:
                problems.append((where, f"value(s) {', '.join(dup)} appear more than once"))
    explicit = []
    for j, pt in enumerate(spec.points):
        flat = _flatten(pt)
        for k in flat:
            if (why := _check_key(k)):
                problems.append((f"points.{j}.{_quote_path(k)}", why))
        explicit.append(flat)
    keys = list(grid)
    for flat in explicit:
        keys += [k for k in flat if k not in keys]
    for k in keys:
        if k in fixed_map or k in cli_keys:
            problems.append((f"grid.{_quote_path(k)}" if k in grid else "points",
                             f"{k} is swept and also fixed by {'[set]' if k in fixed_map else '--set'}: "
                             "keep one"))
    for k in [*fixed_map, *cli_keys, *keys]:
        if k == "output.directory" or k.startswith("output.directory."):
            problems.append((k, "the sweep sets output.directory of every point (<output root>/<point name>): "
                                "choose the root with output = ... or -o"))
    for k in spec.labels:
        if k not in keys:
            problems.append((f"labels.{_quote_path(k)}", "is not a swept key path (not in grid or points)"))
    if not grid and not spec.points:
        problems.append(("grid", "the sweep has no points: give [grid] and/or [[points]]"))
    if problems:
        raise SweepInputError(problems)

    labels = _labels(keys, spec.labels)
    if len(set(labels.values())) != len(labels):
        raise SweepInputError([("labels", "two swept keys have the same label: "
                                + ", ".join(f"{k} -> {v}" for k, v in labels.items()))])

    value_sets: list[tuple[str, dict[str, Any]]] = []
    if grid:
        for combo in itertools.product(*grid.values()):
            value_sets.append(("grid", dict(zip(grid, combo, strict=True))))
    for j, flat in enumerate(explicit):
        value_sets.append((f"points.{j}", flat))
    seen: dict[str, str] = {}
    for where, vals in value_sets:
        sig = json.dumps({k: toml_value(v) for k, v in sorted(vals.items())})
        if sig in seen:
            problems.append((where, f"repeats the point of {seen[sig]} ({_describe(vals)})"))
        seen.setdefault(sig, where)
    if problems:
        raise SweepInputError(problems)

    base = (p.parent / spec.base) if not Path(spec.base).is_absolute() else Path(spec.base)
    root = Path(output) if output is not None else Path(spec.output or f"runs/{p.stem}")
    points: list[Point] = []
    names: set[str] = set()
    for i, (_, vals) in enumerate(value_sets):
        name = "__".join(f"{labels[k]}={short_value(v)}" for k, v in vals.items()) or "base"
        name = _sanitize(name)
        if len(name) > _MAX_NAME:
            import hashlib

            name = name[:_MAX_NAME - 10] + "__" + hashlib.sha1(name.encode()).hexdigest()[:8]
        if name in names:
            name = f"{name}__{i}"
        names.add(name)
        ovs = fixed + [f"{k}={toml_value(v)}" for k, v in vals.items()]
        points.append(Point(i, name, dict(vals), ovs, root / name))
    return Sweep(p, spec, base, root, keys, fixed, points, executor or spec.executor,
                 workers if workers is not None else spec.workers)


def _describe(vals: dict) -> str:
    return ", ".join(f"{k}={toml_value(v)}" for k, v in vals.items()) or "the base case"


def validate_sweep(sweep: Sweep) -> None:
    """Build and check every point's case (schema and feasibility) BEFORE anything runs.

    Raises SweepInputError naming each bad key path and the points that have it; on success every point
    carries its case dict (with output.directory = its run folder).
    """
    from cdsim.config import CaseError, apply_overrides, case_from_dict, read_case_dict
    from cdsim.initial import feasibility_problems

    try:
        base = read_case_dict(sweep.base)
    except CaseError as e:
        raise SweepInputError([("base", m) for _, m in e.problems]) from None
    by_problem: dict[tuple[str, str], list[str]] = {}
    for pt in sweep.points:
        data = copy.deepcopy(base)
        try:
            apply_overrides(data, pt.overrides + [f"output.directory={toml_value(str(pt.run_dir))}"])
            case = case_from_dict(data)
            probs = feasibility_problems(case, sweep.base.parent)
        except CaseError as e:
            probs = e.problems
        if pt.run_dir.exists() and not pt.run_dir.is_dir():
            probs = list(probs) + [("output", f"{pt.run_dir} exists and is not a folder")]
        for prob in probs:
            by_problem.setdefault(prob, []).append(pt.name)
        if not probs:
            pt.data = data
            pt.dim = case.dim
    existing = sweep.root.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        by_problem[("output", f"the output root {sweep.root} cannot be created or written ({existing})")] = []
    if sweep.executor == "dask":
        try:
            import distributed  # noqa: F401
        except ImportError:
            by_problem[("executor", DASK_MISSING)] = []
        if sweep.spec.dask.jobqueue is not None:
            try:
                for prob in jobqueue_problems(sweep.spec.dask.jobqueue):
                    by_problem[prob] = []
            except ImportError:
                by_problem[("dask.jobqueue", "needs dask-jobqueue: " + DASK_MISSING)] = []
    if by_problem:
        n_bad = len({n for names in by_problem.values() for n in names})
        out = []
        if n_bad:
            out.append(("", f"{n_bad} of {len(sweep.points)} points of {sweep.path} are invalid; nothing was run"))
        for (where, msg), names in by_problem.items():
            if names:
                which = (f"all {len(names)} points" if len(names) == len(sweep.points) and len(names) > 1
                         else ("point " if len(names) == 1 else "points ") + ", ".join(names))
                msg = f"{msg}  [{which}]"
            out.append((where, msg))
        raise SweepInputError(out)


def _case_source(sweep: Sweep, pt: Point) -> str:
    return " ".join([str(sweep.base)] + [f"--set {o}" for o in pt.overrides])


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _same_case(run_dir: Path, data: dict, base_dir: Path) -> bool:
    """The run folder's case.toml is the resolved case of ``data`` (output.directory aside, particles.from
    compared as the absolute path the run wrote), the same test as ``cdsim run --resume``."""
    from cdsim.config import CaseError, case_from_dict, load_case
    from cdsim.run import comparable_case

    try:
        old = load_case(run_dir / "case.toml")
    except (CaseError, OSError):
        return False
    return comparable_case(old, run_dir) == comparable_case(case_from_dict(copy.deepcopy(data)), base_dir)


def plan_sweep(sweep: Sweep) -> None:
    """Decide, per point, run / skip / resume from what its run folder holds."""
    for pt in sweep.points:
        d = pt.run_dir
        summary = _read_json(d / "summary.json")
        if not (d / "case.toml").exists():
            pt.action, pt.reason = "run", ""
        elif not _same_case(d, pt.data, sweep.base.parent.resolve()):
            pt.action, pt.reason = "run", "the case changed since the last run: running again (overwrite)"
        elif summary is None:
            pt.action, pt.reason = "run", "no summary.json (the run was killed): starting over"
        elif summary.get("exit_code") == 0:
            pt.action, pt.reason = "skip", "finished before (exit 0, same resolved case)"
            pt.result = {"exit_code": 0, "status": summary.get("status", "completed"),
                         "message": summary.get("message", ""), "summary": summary}
        elif summary.get("exit_code") in (130, 143) and (d / "checkpoint.h5").exists():
            pt.action, pt.reason = "resume", f"interrupted before (exit {summary['exit_code']}): resuming"
        else:
            pt.action, pt.reason = "run", (f"last run {summary.get('status')} (exit {summary.get('exit_code')}): "
                                           "running again")


# --------------------------------------------------------------------------- the worker side
_STOP = None  # a multiprocessing Event in local workers: set when the sweep is being stopped


def _worker_init(stop_event=None) -> None:
    """Local pool workers: ignore SIGINT/SIGTERM between runs (the run loop installs its own handlers
    during a run and restores these after), so that a Ctrl-C stops the running points cleanly and does
    not kill idle workers (which would break the pool)."""
    global _STOP
    _STOP = stop_event
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def run_point(task: dict) -> dict:
    """Run (or resume) one point in this process; never raises. Returns exit_code, status, message,
    summary (the summary.json dict, or None) and wall_s."""
    t0 = time.perf_counter()
    if _STOP is not None and _STOP.is_set():
        return {"exit_code": None, "status": "not_run", "message": "the sweep was stopped before this point",
                "summary": None, "wall_s": 0.0}
    out = Path(task["run_dir"])
    try:
        from cdsim.config import case_from_dict
        from cdsim.run import RunInputError, resume_run, run_case

        (out / ERROR_FILE).unlink(missing_ok=True)
        res = None
        if task["action"] == "resume":
            try:
                res = resume_run(out)
            except RunInputError:
                res = None  # e.g. the checkpoint says all stages are done: start over
        if res is None:
            case = case_from_dict(task["data"])
            res = run_case(case, out, overwrite=True, quiet=True, case_source=task["source"],
                           base_dir=Path(task["base_dir"]), overrides=task.get("overrides"))
        return {"exit_code": res.exit_code, "status": res.status, "message": res.message, "summary": res.summary,
                "wall_s": time.perf_counter() - t0}
    except Exception as e:  # noqa: BLE001 - one bad point must not stop the sweep: record it
        try:
            from cdsim.run import RunInputError

            if isinstance(e, RunInputError):
                return {"exit_code": 2, "status": "bad_input", "message": str(e), "summary": None,
                        "wall_s": time.perf_counter() - t0}
        except ImportError:
            pass
        tb = traceback.format_exc()
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / ERROR_FILE).write_text(tb, encoding="utf-8")
        except OSError:
            pass
        return {"exit_code": 1, "status": "error", "message": f"{type(e).__name__}: {e} (traceback in {ERROR_FILE})",
                "summary": None, "wall_s": time.perf_counter() - t0}


# --------------------------------------------------------------------------- executors
class _Interrupted(BaseException):
    def __init__(self, signum: int):
        self.signum = signum


class _ParentSignals:
    """In the sweep's own process: SIGINT/SIGTERM interrupt the wait for results (main thread only)."""

    def __init__(self):
        self.old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise _Interrupted(signum)

    def __exit__(self, *exc):
        for sig, old in self.old.items():
            signal.signal(sig, old)


def default_workers() -> int:
    """CPUs this process may use (the affinity mask: what Slurm or taskset granted), else the CPU count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _run_local(tasks: list[dict], workers: int, on_result: Callable[[dict, dict], None]) -> int | None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, as_completed, wait

    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(stop,))
    futs = {pool.submit(run_point, t): t for t in tasks}
    stopped = None
    hard = False
    done = set()

    def collect(fs):
        for f in as_completed(fs):
            done.add(f)
            on_result(futs[f], _future_result(f))

    try:
        with _ParentSignals():
            try:
                collect(list(futs))
            except _Interrupted as e:
                stopped = e.signum
                stop.set()  # a worker that picks a point from now on does not start it
                for f in futs:
                    f.cancel()
                try:
                    left = [f for f in futs if f not in done and not f.cancelled()]
                    while left:
                        # running points stop cleanly after their current step; the signal is sent again
                        # every second for a point that was still setting up (no handler yet: ignored)
                        for proc in list((getattr(pool, "_processes", None) or {}).values()):
                            try:
                                os.kill(proc.pid, signal.SIGINT)
                            except OSError:
                                pass
                        finished, _ = wait(left, timeout=1.0, return_when=FIRST_COMPLETED)
                        for f in finished:
                            done.add(f)
                            on_result(futs[f], _future_result(f))
                        left = [f for f in left if f not in finished]
                except _Interrupted:
                    hard = True  # a second signal: stop waiting
    finally:
        pool.shutdown(wait=not hard, cancel_futures=True)
    return stopped


def _future_result(f) -> dict:
    try:
        return f.result()
    except Exception as e:  # noqa: BLE001 - a dead worker (segfault, OOM kill): record, go on
        return {"exit_code": 1, "status": "error", "message": f"worker failed: {type(e).__name__}: {e}",
                "summary": None, "wall_s": None}


def make_dask_client(settings: DaskSettings, workers: int):
    """A distributed.Client (and the cluster it owns, or None) for the [dask] settings."""
    try:
        import distributed
    except ImportError:
        raise SweepInputError([("executor", DASK_MISSING)]) from None
    if settings.scheduler or settings.scheduler_file:
        where = "dask.scheduler" if settings.scheduler else "dask.scheduler_file"
        try:
            sfile = os.path.expanduser(settings.scheduler_file) if settings.scheduler_file else None
            client = distributed.Client(address=settings.scheduler, scheduler_file=sfile, timeout=30)
        except (OSError, TimeoutError, ValueError) as e:
            raise SweepInputError([(where, f"cannot connect to the Dask scheduler: {e}")]) from None
        return client, None
    if settings.jobqueue is not None:
        cluster = make_jobqueue_cluster(settings.jobqueue)
        try:
            cluster.scale(jobs=settings.jobqueue.jobs)
            return distributed.Client(cluster), cluster
        except Exception as e:  # noqa: BLE001 - e.g. sbatch not found: nothing ran yet, say why
            cluster.close()
            raise SweepInputError([("dask.jobqueue", f"cannot start the {settings.jobqueue.kind} cluster: "
                                                      f"{type(e).__name__}: {e}")]) from None
    try:
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=logging.ERROR)
    except Exception as e:  # noqa: BLE001
        raise SweepInputError([("dask", f"cannot start a Dask LocalCluster: {type(e).__name__}: {e}")]) from None
    return distributed.Client(cluster), cluster


def jobqueue_problems(jq: JobQueue) -> list[tuple[str, str]]:
    """Keys of [dask.jobqueue] that the dask-jobqueue class does not take (raises ImportError without it)."""
    import inspect

    import dask_jobqueue

    cls = getattr(dask_jobqueue, JOBQUEUE_CLASSES[jq.kind])
    known = set()
    for c in (cls, *getattr(cls, "job_cls", object).__mro__):
        init = c.__dict__.get("__init__")
        if init is not None:
            known |= {n for n, p in inspect.signature(init).parameters.items()
                      if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    known -= {"self", "scheduler", "job_cls"}
    return [(f"dask.jobqueue.{k}", f"not a parameter of dask_jobqueue.{cls.__name__} (see its documentation)")
            for k in jq.cluster_kwargs() if k not in known]


def make_jobqueue_cluster(jq: JobQueue):
    """SLURMCluster / PBSCluster / ... with the [dask.jobqueue] keys passed through (not scaled yet).

    ``processes`` defaults to ``cores`` (one single-threaded Dask worker per core: a cdsim run is
    single-threaded, and threads of one worker process would share h5py's global lock)."""
    try:
        import dask_jobqueue
    except ImportError:
        raise SweepInputError([("dask.jobqueue", "needs dask-jobqueue: " + DASK_MISSING)]) from None
    kwargs = jq.cluster_kwargs()
    if "cores" in kwargs and "processes" not in kwargs:
        kwargs["processes"] = kwargs["cores"]
    cls = getattr(dask_jobqueue, JOBQUEUE_CLASSES[jq.kind])
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise SweepInputError([("dask.jobqueue", f"{cls.__name__}: {e}")]) from None
    except ValueError as e:
        raise SweepInputError([("dask.jobqueue", f"{cls.__name__}: {e}")]) from None


def _run_dask(tasks: list[dict], client, on_result: Callable[[dict, dict], None]) -> int | None:
    import distributed

    token = uuid.uuid4().hex[:8]
    futs = {}
    for t in tasks:
        f = client.submit(run_point, t, key=f"cdsim-point-{t['index']}-{token}", pure=False, retries=0)
        futs[f.key] = (f, t)
    stopped = None
    try:
        with _ParentSignals():
            for f in distributed.as_completed([f for f, _ in futs.values()]):
                on_result(futs[f.key][1], _future_result(f))
    except _Interrupted as e:
        stopped = e.signum
        client.cancel([f for f, _ in futs.values()])
    return stopped


# --------------------------------------------------------------------------- the index
def index_columns(sweep: Sweep) -> list[str]:
    return (["point"] + sweep.keys + ["run_dir", "action", "exit_code", "status"] + list(OBSERVABLES)
            + ["steps", "time", "wall_time_s", "message", "overrides"])


def index_row(sweep: Sweep, pt: Point) -> dict:
    r = pt.result or {}
    s = r.get("summary") or {}
    final = s.get("final") or {}
    row = {"point": pt.index}
    for k in sweep.keys:
        row[k] = csv_value(pt.values[k]) if k in pt.values else ""
    action = {"run": "ran", "resume": "resumed", "skip": "skipped"}[pt.action] if pt.result else "not_run"
    if r.get("status") == "not_run":
        action = "not_run"
    row.update(run_dir=pt.name, action=action,
               exit_code="" if r.get("exit_code") is None else r["exit_code"],
               status=r.get("status", "not_run"))
    for k in OBSERVABLES:
        v = final.get(k)
        row[k] = "" if v is None else v
    timings = s.get("timings") or {}
    row.update(steps=s.get("steps", ""), time=s.get("time", ""),
               wall_time_s="" if timings.get("total_s") is None else round(timings["total_s"], 3),
               message=" | ".join(str(r.get("message", "")).splitlines()),
               overrides=" ".join(f"--set {o}" for o in pt.overrides))
    return row


def write_index(sweep: Sweep) -> Path:
    path = sweep.root / INDEX_NAME
    sweep.root.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=index_columns(sweep))
        w.writeheader()
        for pt in sweep.points:
            w.writerow(index_row(sweep, pt))
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- the whole sweep
@dataclass
class SweepResult:
    exit_code: int
    index: Path | None
    rows: list[dict]
    counts: dict[str, int]
    wall_s: float
    warmup_s: float = 0.0
    executor: str = "local"
    workers: int | None = None
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"exit_code": self.exit_code, "index": str(self.index) if self.index else None,
                "counts": self.counts, "wall_s": self.wall_s, "warmup_s": self.warmup_s,
                "executor": self.executor, "workers": self.workers, "runs": self.rows}


def _quiet(msg: str) -> None:
    pass


def run_sweep(path: str | os.PathLike, *, overrides: list[str] | tuple = (), output: str | os.PathLike | None = None,
              executor: str | None = None, workers: int | None = None, dry_run: bool = False,
              echo: Callable[[str], None] = _quiet, client=None) -> SweepResult:
    """Load, validate, plan and run a sweep; write <output>/index.csv. Raises SweepInputError (exit 2).

    ``client``: an existing distributed.Client to use for executor dask (not closed here).
    """
    t0 = time.perf_counter()
    sweep = load_sweep(path, overrides, output, executor, workers)
    validate_sweep(sweep)
    plan_sweep(sweep)
    todo = [pt for pt in sweep.points if pt.action != "skip"]
    n_skip = len(sweep.points) - len(todo)
    counts = {"points": len(sweep.points), "to_run": len(todo), "skipped": n_skip}
    nworkers = sweep.workers or default_workers()
    if dry_run:
        rows = [dict(point=pt.index, name=pt.name, run_dir=str(pt.run_dir), action=pt.action, reason=pt.reason,
                     overrides=pt.overrides) for pt in sweep.points]
        return SweepResult(0, None, rows, counts, time.perf_counter() - t0, executor=sweep.executor,
                           workers=nworkers)

    echo(f"sweep {sweep.path}: {len(sweep.points)} points, {len(todo)} to run, {n_skip} finished before "
         f"-> {sweep.root}")
    for pt in sweep.points:
        if pt.reason and pt.action != "skip":
            echo(f"  {pt.name}: {pt.reason}")
    try:
        write_index(sweep)
    except OSError as e:
        raise SweepInputError([("output", f"cannot write {sweep.root / INDEX_NAME}: {e.strerror or e}")]) from None
    owned_client = None
    cluster = None
    if todo and sweep.executor == "dask" and client is None:
        owned_client, cluster = make_dask_client(sweep.spec.dask, nworkers)  # bad settings: exit 2, nothing ran
        client = owned_client
    warm = 0.0
    stopped = None
    if todo:
        from cdsim.warmup import warmup

        tw = time.perf_counter()
        for dim in sorted({pt.dim for pt in todo}):
            warmup(dim)
        warm = time.perf_counter() - tw
        echo(f"numba kernels ready in {warm:.2f} s (this process; the workers load them from the cache)")
        tasks = [dict(index=pt.index, name=pt.name, run_dir=str(pt.run_dir.resolve()), action=pt.action,
                      data=pt.data, source=_case_source(sweep, pt), base_dir=str(sweep.base.parent.resolve()),
                      overrides=list(pt.overrides))
                 for pt in todo]
        by_index = {pt.index: pt for pt in sweep.points}
        state = {"done": 0, "last_write": time.perf_counter()}

        def on_result(task: dict, result: dict) -> None:
            pt = by_index[task["index"]]
            pt.result = result
            state["done"] += 1
            wall = result.get("wall_s")
            echo(f"[{state['done']}/{len(tasks)}] {pt.name}: {result['status']} (exit {result['exit_code']})"
                 + (f" in {wall:.1f} s" if wall else "")
                 + (f": {result['message']}" if result["exit_code"] not in (0, None) and result["message"] else ""))
            if time.perf_counter() - state["last_write"] > 2.0:
                write_index(sweep)
                state["last_write"] = time.perf_counter()

        try:
            if sweep.executor == "dask":
                d = sweep.spec.dask
                where = (f"dask-jobqueue {d.jobqueue.kind}, {d.jobqueue.jobs} jobs" if d.jobqueue is not None
                         else f"scheduler {d.scheduler or d.scheduler_file}" if (d.scheduler or d.scheduler_file)
                         else f"LocalCluster, {nworkers} workers" if owned_client is not None
                         else "the given client")
                echo(f"executor dask ({where})")
                stopped = _run_dask(tasks, client, on_result)
            else:
                n = min(nworkers, len(tasks))
                echo(f"executor local ({n} worker processes)")
                stopped = _run_local(tasks, n, on_result)
        finally:
            if owned_client is not None:
                owned_client.close()
            if cluster is not None:
                cluster.close()
    index = write_index(sweep)
    rows = [index_row(sweep, pt) for pt in sweep.points]
    failed = sum(1 for r in rows if r["exit_code"] not in ("", 0))
    not_run = sum(1 for r in rows if r["action"] == "not_run")
    counts.update(ran=sum(1 for r in rows if r["action"] in ("ran", "resumed")), failed=failed,
                  succeeded=sum(1 for r in rows if r["exit_code"] == 0), not_run=not_run)
    if stopped is not None:
        code = _INTERRUPTED.get(stopped, 130)
    elif failed or not_run:
        code = SWEEP_FAILED
    else:
        code = SWEEP_OK
    wall = time.perf_counter() - t0
    echo(f"index: {index}  ({counts['succeeded']} ok, {failed} failed, {n_skip} skipped, {not_run} not run) "
         f"in {wall:.1f} s")
    return SweepResult(code, index, rows, counts, wall, warm, sweep.executor, nworkers)
