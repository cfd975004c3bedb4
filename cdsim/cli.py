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

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Contact Dynamics of rigid disks in a fully periodic, stress- or strain-controlled cell.")

SET_HELP = "Override a case value: key.path=value (TOML value; lists are 0-based: stages.1.control.xy.strain_rate=0.05)"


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
def validate(case: Path = typer.Argument(..., help="case file (TOML)"),
             set_: list[str] | None = typer.Option(None, "--set", help=SET_HELP)):
    """Check a case: print 'ok' (exit 0) or every problem with its TOML key (exit 2)."""
    c = _load(case, set_ or [])
    from cdsim.initial import feasibility_problems

    probs = feasibility_problems(c, case.parent)
    if probs:
        _fail_input(probs)
    typer.echo("ok")


@app.command()
def run(case: Path = typer.Argument(..., help="case file (TOML)"),
        output: Path | None = typer.Option(None, "-o", "--output", help="run folder (default: output.directory)"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace the run files of an existing folder"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar and no summary (batch jobs)"),
        set_: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
        json_out: bool = typer.Option(False, "--json", help="print summary.json on stdout at the end")):
    """Run a case into a run folder (case.toml, log.csv, snapshots.h5/.xdmf, checkpoint.h5, summary.json)."""
    c = _load(case, set_ or [])
    from cdsim.initial import feasibility_problems
    from cdsim.run import RunInputError, print_summary, run_case

    probs = feasibility_problems(c, case.parent)
    if probs:
        _fail_input(probs)
    out = output if output is not None else Path(c.output.directory or f"runs/{case.stem}")
    try:
        res = run_case(c, out, overwrite=overwrite, quiet=quiet, case_source=str(case), base_dir=case.parent,
                       progress=not quiet and not json_out)
    except RunInputError as e:
        _fail_input([("", str(e))])
    if json_out:
        typer.echo(json.dumps(res.summary, indent=2, default=str))
    elif not quiet:
        print_summary(res)
    elif res.exit_code not in (0,):
        typer.echo(f"cdsim: {res.status}: {res.message}", err=True)
    raise typer.Exit(res.exit_code)


@app.command()
def resume(run_dir: Path = typer.Argument(..., help="run folder with case.toml and checkpoint.h5"),
           quiet: bool = typer.Option(False, "--quiet", "-q"),
           json_out: bool = typer.Option(False, "--json")):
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
    raise typer.Exit(res.exit_code)


@app.command()
def init(scene: str = typer.Argument(..., help="demo | iso-compression | biaxial | simple-shear | mixed"),
         output: Path | None = typer.Option(None, "-o", "--output", help="file to write (default SCENE.toml)"),
         overwrite: bool = typer.Option(False, "--overwrite")):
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


def main():
    try:
        app()
    except KeyboardInterrupt:  # Ctrl-C outside a run loop
        sys.exit(130)


if __name__ == "__main__":
    main()
