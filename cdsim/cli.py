"""The ``cdsim`` command line: thin typer wrappers over plain functions (cdsim.run, cdsim.config).

Bad input never shows a traceback: every problem is printed as ``error: <toml.path>: <rule>`` on stderr
and the exit code is 2. See cdsim/run.py for the exit codes of a run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from cdsim import __version__
from cdsim.templates import TEMPLATES

# rich_markup_mode=None: click's plain help. typer's rich help panel (typer.rich_utils) prints every option's
# display_type_rich(), flags included, so every flag (--quiet, --json, --help) read "<bool>"; the plain
# formatter leaves the type out for flags (TyperOption.get_help_record) and shows metavars as given.
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="Contact Dynamics of rigid disks in a fully periodic, stress- or strain-controlled cell.")

SET_HELP = ("Override a case value: key.path=value (TOML value; lists are 0-based: "
            "stages.1.control.xy.strain_rate=0.05); repeatable")
SET_METAVAR = "KEY=VALUE"


def _version(value: bool):
    if value:
        typer.echo(f"cdsim {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")):
    pass


def _fail_input(problems: list[tuple[str, str]], source: str = "") -> None:
    for path, msg in problems:
        where = f"{path}: " if path else ""
        typer.echo(f"error: {where}{msg}", err=True)
    raise typer.Exit(2)


def _load(case_path: Path, overrides: list[str]):
    from cdsim.config import CaseError, load_case

    try:
        return load_case(case_path, overrides)
    except CaseError as e:
        _fail_input(e.problems)


@app.command()
def validate(case: Path = typer.Argument(..., metavar="CASE", help="case file (TOML)"),
             set_: list[str] | None = typer.Option(None, "--set", metavar=SET_METAVAR, help=SET_HELP)):
    """Check a case: print 'ok' (exit 0) or every problem with its TOML key (exit 2)."""
    c = _load(case, set_ or [])
    from cdsim.initial import feasibility_problems

    probs = feasibility_problems(c, case.parent)
    if probs:
        _fail_input(probs)
    typer.echo("ok")


@app.command()
def run(case: Path = typer.Argument(..., metavar="CASE", help="case file (TOML)"),
        output: Path | None = typer.Option(None, "-o", "--output", help="run folder (default: output.directory)"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace the run files of an existing folder"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar and no summary (batch jobs)"),
        set_: list[str] | None = typer.Option(None, "--set", metavar=SET_METAVAR, help=SET_HELP),
        json_out: bool = typer.Option(False, "--json", help="print summary.json on stdout at the end"),
        resume_: bool = typer.Option(False, "--resume", help="continue the unfinished run of this case in the folder "
                                     "(as cdsim resume), leave a finished one as it is, else start it")):
    """Run a case into a run folder (case.toml, log.csv, snapshots.h5/.xdmf, checkpoint.h5, summary.json)."""
    c = _load(case, set_ or [])
    from cdsim.initial import feasibility_problems
    from cdsim.run import RunInputError, print_summary, run_case, run_or_resume

    probs = feasibility_problems(c, case.parent)
    if probs:
        _fail_input(probs)
    out = output if output is not None else Path(c.output.directory or f"runs/{case.stem}")
    if resume_ and overwrite:
        _fail_input([("", "--resume continues the run in the folder, --overwrite replaces it: give one of them")])
    try:
        if resume_:
            res = run_or_resume(c, out, case_source=str(case), base_dir=case.parent, overrides=set_ or [],
                                progress=not quiet and not json_out)
        else:
            res = run_case(c, out, overwrite=overwrite, quiet=quiet, case_source=str(case), base_dir=case.parent,
                           overrides=set_ or [],
                           progress=not quiet and not json_out)
    except RunInputError as e:
        _fail_input([("", str(e))])
    if res.already_finished:  # run --resume on a finished run
        typer.echo(res.message, err=True)
        raise typer.Exit(res.exit_code)
    if json_out:
        typer.echo(json.dumps(res.summary, indent=2, default=str))
    elif not quiet:
        print_summary(res)
    elif res.exit_code not in (0,):
        typer.echo(f"cdsim: {res.status}: {res.message}", err=True)
    raise typer.Exit(res.exit_code)


@app.command()
def resume(run_dir: Path = typer.Argument(..., metavar="RUN", help="run folder with case.toml and checkpoint.h5"),
           quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar and no summary (batch jobs)"),
           json_out: bool = typer.Option(False, "--json", help="print summary.json on stdout at the end")):
    """Continue an interrupted run from its checkpoint.h5 (same final state as an uninterrupted run)."""
    from cdsim.run import RunInputError, print_summary, resume_run

    try:
        res = resume_run(run_dir, progress=not quiet and not json_out)
    except RunInputError as e:
        _fail_input([("", str(e))])
    if json_out:
        typer.echo(json.dumps(res.summary, indent=2, default=str))
    elif not quiet:
        print_summary(res)
    elif res.exit_code != 0:
        typer.echo(f"cdsim: {res.status}: {res.message}", err=True)
    raise typer.Exit(res.exit_code)


@app.command()
def init(scene: str = typer.Argument(..., metavar="SCENE", help=" | ".join(TEMPLATES)),
         output: Path | None = typer.Option(None, "-o", "--output", help="file to write (default SCENE.toml)"),
         overwrite: bool = typer.Option(False, "--overwrite", help="replace the file if it exists")):
    """Write a commented template case for a named scene."""
    from cdsim.templates import TEMPLATES, template_text

    if scene not in TEMPLATES:
        _fail_input([("", f"unknown scene '{scene}': choose one of {', '.join(TEMPLATES)}")])
    out = output or Path(f"{scene}.toml")
    if out.exists() and not overwrite:
        _fail_input([("", f"{out} exists: choose another name with -o or pass --overwrite")])
    out.write_text(template_text(scene), encoding="utf-8")
    typer.echo(f"wrote {out}")


@app.command()
def warmup():
    """Compile (or load from the cache) every numba kernel once; prints the time it took."""
    from cdsim.warmup import warmup as _w

    typer.echo(f"kernels ready in {_w():.2f} s")


@app.command()
def plot(run_dir: Path = typer.Argument(..., metavar="RUN", help="run folder"),
         out: Path | None = typer.Option(None, "--out", help="folder for the figures (default RUN/plots)"),
         strain: str = typer.Option("auto", "--strain", metavar="auto|COLUMN",
                                    help="x axis 'against strain': auto (accumulated strain "
                                    "sum |d strain|) or a log.csv column, e.g. strain_xy"),
         profiles: bool = typer.Option(False, "--profiles",
                                       help="runs with walls: profiles across the gap (packing fraction, "
                                       "velocity, stress ratio, inertial number) from the last stage's snapshots"),
         window: str | None = typer.Option(None, "--window", metavar="G0:G1",
                                           help="with --profiles: the wall shear strain window (default: the "
                                           "second half of the last stage)")):
    """PNG figures of stress, p, q/p, the stress ratio mu* of shear stages, packing fraction, coordination and
    iterations against strain and time; with --profiles, the profiles across the gap of a run with walls."""
    from cdsim.post.plots import plot_run
    from cdsim.post.runfolder import NotARunError

    win = None
    if window is not None:
        try:
            g0, g1 = (float(x) for x in window.split(":"))
            win = (g0, g1)
        except ValueError:
            _fail_input([("--window", f"{window!r}: give two numbers G0:G1, e.g. 2:10")])
    try:
        m = plot_run(run_dir, out, strain)
        if profiles:
            from cdsim.post.profiles import write_profiles

            pr = write_profiles(run_dir, out, win)
            m["files"] += pr["files"]
    except (NotARunError, FileNotFoundError, KeyError, ValueError, ImportError) as e:
        _fail_input([("", str(e).strip("'\""))])
    typer.echo(f"{m['rows']} log rows, {len(m['stages'])} stage(s): wrote {len(m['files'])} files to "
               f"{Path(m['files'][0]).parent}")


@app.command()
def info(run: Path = typer.Argument(..., metavar="RUN", help="run folder, or a checkpoint.h5 file"),
         json_out: bool = typer.Option(False, "--json", help="print the information as JSON")):
    """Short summary of a run folder (finished, running or crashed) or of a checkpoint.h5 file."""
    from cdsim.post.runfolder import NotARunError, format_info, json_clean, run_info

    try:
        d = run_info(run)
    except (NotARunError, OSError) as e:
        _fail_input([("", str(e))])
    typer.echo(json.dumps(json_clean(d), indent=2, default=str) if json_out else format_info(d))


@app.command()
def analyze(run_dir: Path = typer.Argument(..., metavar="RUN", help="run folder"),
            snapshot: int = typer.Option(-1, "--snapshot", help="snapshot index, 0-based (negative: from the end; "
                                         "default -1 = last)"),
            out: Path | None = typer.Option(None, "--out", help="folder for the results (default RUN/analysis)"),
            min_contacts: int | None = typer.Option(None, "--min-contacts", min=1,
                                                    help="rattler rule: fewer force-bearing contacts than this "
                                                         "(iteratively); default d + 1 if frictionless, else 2"),
            json_out: bool = typer.Option(False, "--json", help="print the results as JSON")):
    """Fabric, coordination without rattlers, force distribution, orientations and velocity map of a snapshot."""
    from cdsim.post.analyze import analyze_run, format_analysis
    from cdsim.post.runfolder import NotARunError, json_clean

    try:
        res = analyze_run(run_dir, snapshot, out, min_contacts=min_contacts)
    except (NotARunError, FileNotFoundError, IndexError, KeyError, ValueError, ImportError) as e:
        _fail_input([("", str(e).strip("'\""))])
    typer.echo(json.dumps(json_clean(res), indent=2) if json_out else format_analysis(res))


@app.command("export")
def export_frames(run_dir: Path = typer.Argument(..., metavar="RUN", help="run folder (with snapshots.h5)"),
                  fmt: str = typer.Option(..., "--format", "-f", metavar="FMT",
                                          help="vtu (VTK XML + .pvd), vtk (legacy VTK + .vtk.series), gsd "
                                               "(HOOMD trajectory with the cell, for OVITO), xyz (extended XYZ) or "
                                               "lammps-data (LAMMPS sphere data file): the last two are packings "
                                               "that particles.from reads back; case-insensitive"),
                  output: Path = typer.Option(..., "-o", "--output", metavar="DIR",
                                              help="folder to write (created if missing)"),
                  frames: str = typer.Option("all", "--frames", metavar="SPEC",
                                             help="all (default), last, an index (negative from the end), a "
                                                  "slice a:b:c, or a comma list of these"),
                  overwrite: bool = typer.Option(False, "--overwrite",
                                                 help="replace files of the same names in the folder")):
    """Write snapshot frames for meshio, ParaView (.pvd), OVITO (GSD) or as packings (extended XYZ, LAMMPS data) that
    particles.from reads back (docs/export.md)."""
    from cdsim.io.export import ExportError, export_run

    try:
        res = export_run(run_dir, output, fmt, frames=frames, overwrite=overwrite)
    except ExportError as e:
        _fail_input([(e.option, e.message)])
    typer.echo(f"{len(res.frames)} frame(s) as {res.format}: wrote {len(res.files)} files to {res.out_dir}")


@app.command("export-problem")
def export_problem_cmd(state: Path = typer.Argument(..., metavar="STATE",
                                                    help="run folder, its checkpoint.h5, or any state file "
                                                         "particles.from accepts (with --case)"),
                       output: Path = typer.Option(..., "-o", "--output", metavar="FILE",
                                                    help="FCLIB HDF5 file to write"),
                       case: Path | None = typer.Option(None, "--case", metavar="CASE",
                                                        help="case file (TOML); default: case.toml beside STATE"),
                       stage: int | None = typer.Option(None, "--stage", metavar="K",
                                                        help="whose controls apply (0-based); default: the "
                                                             "state's stage"),
                       overwrite: bool = typer.Option(False, "--overwrite", help="replace the file if it exists")):
    """Write the next step's frictional contact problem, warm start and cdsim's solution as an FCLIB file
    (docs/fclib.md). Exit 2 on bad input or a stage with a stress-controlled cell component."""
    from cdsim.fclib import ExportError as FclibError
    from cdsim.fclib import export_file

    try:
        ex, notes = export_file(state, output, case, stage, overwrite=overwrite)
    except FclibError as e:
        _fail_input([("", str(e))])
    for n in notes:
        typer.echo(f"note: {n}", err=True)
    m = ex.meta
    typer.echo(f"wrote {ex.path}: {ex.dim}D, {ex.n} contacts, W {ex.W.shape[0]} x {ex.W.shape[1]} "
               f"({ex.W.nnz} entries), step {m['step']} of stage {m['stage']} '{m['stage_name']}'; cdsim solution "
               f"in {ex.iterations} iterations ({'converged' if ex.converged else 'not converged'})")


@app.command()
def sweep(sweep_file: Path = typer.Argument(..., metavar="SWEEP",
                                            help="sweep file (TOML): base case, output root, grid and/or points"),
          executor: str | None = typer.Option(None, "--executor", metavar="local|dask",
                                              help="local (process pool, default) or dask"),
          workers: int | None = typer.Option(None, "--workers", min=1,
                                             help="local worker processes / LocalCluster workers (default: CPUs)"),
          output: Path | None = typer.Option(None, "-o", "--output", help="output root (default: the file's output)"),
          set_: list[str] | None = typer.Option(None, "--set", metavar=SET_METAVAR,
                                                help=SET_HELP + "; applied to every point"),
          dry_run: bool = typer.Option(False, "--dry-run", help="validate every point and print the plan; run nothing"),
          json_out: bool = typer.Option(False, "--json", help="print the result (or the plan) as JSON on stdout")):
    """Run a parameter sweep: one run folder per point and an index.csv; finished points are skipped on a rerun.

    Exit 0: every point succeeded; 1: some run did not exit 0 (see index.csv); 2: bad sweep input, nothing run;
    130/143: interrupted (run it again to continue). See docs/batch.md.
    """
    from cdsim.sweep import SweepInputError, run_sweep

    try:
        res = run_sweep(sweep_file, overrides=set_ or [], output=output, executor=executor, workers=workers,
                        dry_run=dry_run, echo=lambda m: typer.echo(m, err=True))
    except SweepInputError as e:
        _fail_input(e.problems)
    if json_out:
        typer.echo(json.dumps(res.as_dict(), indent=2, default=str))
    elif dry_run:
        for r in res.rows:
            why = f"  ({r['reason']})" if r["reason"] else ""
            sets = " ".join(f"--set {o}" for o in r["overrides"])
            typer.echo(f"{r['action']:<7} {r['run_dir']}{why}\n        {sets}")
        typer.echo(f"{res.counts['points']} points: {res.counts['to_run']} to run, {res.counts['skipped']} finished "
                   f"before (dry run: nothing was run)")
    else:
        typer.echo(f"{res.index}")
    raise typer.Exit(res.exit_code)


bench_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Benchmarks: accuracy against published values, speed.")
app.add_typer(bench_app, name="bench")


@bench_app.command("accuracy")
def bench_accuracy(quick: bool = typer.Option(False, "--quick", help="CI sizes (a few minutes)"),
                   out: Path | None = typer.Option(None, "--out", help="report folder"),
                   only: list[str] | None = typer.Option(None, "--only", metavar="CASE",
                                                         help="run only this case (repeatable)")):
    """Published granular physics and analytic CD results, and speed against error (docs/accuracy.md).

    Writes accuracy.md / accuracy.json / figures in the report folder; exit 1 if a check fails."""
    from cdsim.bench_accuracy import CASES
    from cdsim.bench_accuracy import main as accuracy_main

    bad = [c for c in (only or []) if c not in CASES]
    if bad:
        _fail_input([("--only", f"unknown case {b!r}: one of {', '.join(CASES)}") for b in bad])
    folder = out or Path("runs/bench_accuracy_quick" if quick else "runs/bench_accuracy")
    checks = accuracy_main(quick=quick, out=folder, only=only or None)
    typer.echo((Path(folder) / "accuracy.md").read_text(encoding="utf-8"))
    raise typer.Exit(1 if any(c.passed is False for c in checks) else 0)


@bench_app.command("speed")
def bench_speed(quick: bool = typer.Option(False, "--quick", help="N = 10^3 and 10^4 only, fewer steps (minutes)"),
                out: Path | None = typer.Option(None, "--out", help="report folder"),
                sizes: list[int] | None = typer.Option(None, "--sizes", metavar="N", help="grain counts (repeatable)"),
                skip_jit: bool = typer.Option(False, "--skip-jit", help="do not measure the JIT compile times"),
                dimension: int = typer.Option(2, "--dimension", help="2 (disks) or 3 (spheres)")):
    """Speed on dense sheared packings: contact updates/s, detection, s/step and s/unit strain, iterations,
    memory, JIT, warm start, variants and threads (docs/performance.md).

    Writes speed.md / speed.csv / accelerators.csv / speed.json in the report folder."""
    from cdsim.bench_speed import main as speed_main

    bad = [n for n in (sizes or []) if n < 100]
    if bad:
        _fail_input([("--sizes", f"{b}: at least 100 grains") for b in bad])
    if dimension not in (2, 3):
        _fail_input([("--dimension", f"{dimension}: 2 or 3")])
    tag = "" if dimension == 2 else f"_{dimension}d"
    folder = out or Path(f"runs/bench_speed{tag}_quick" if quick else f"runs/bench_speed{tag}")
    speed_main(quick=quick, out=folder, sizes=sizes or None, skip_jit=skip_jit, log=typer.echo, dim=dimension)
    typer.echo((Path(folder) / "speed.md").read_text(encoding="utf-8"))


def main():
    try:
        app()
    except KeyboardInterrupt:  # Ctrl-C outside a run loop
        sys.exit(130)


if __name__ == "__main__":
    main()
