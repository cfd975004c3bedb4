"""Units everywhere a number is shown (plots, info, the render's legend, the log.csv column table of
docs/run-folder.md) and the CLI polish of issue 14: "did you mean" for unknown keys, help text for every
option, flags shown as flags in --help, resume hints from `cdsim info`, summary.json after a resume."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_post import make_run, square_lattice
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.post.runfolder import column_unit, format_info, run_info
from cdsim.run import log_columns

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
UNIT = re.compile(r"\[([^\]]+)\]\s*$")   # a label ends with its unit in brackets


# ----------------------------------------------------------------------------- figures
@pytest.fixture
def saved_figures(monkeypatch):
    """Every matplotlib Figure saved while the test runs (the plot functions save, they do not return)."""
    from matplotlib.figure import Figure

    figs = []
    orig = Figure.savefig

    def savefig(self, *a, **k):
        figs.append(self)
        return orig(self, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return figs


def _lattice_run(path: Path) -> Path:
    pos, radius, h, pairs, shifts = square_lattice(6, 1.0)
    vel = np.random.default_rng(3).normal(size=(len(pos), 2))
    force = np.random.default_rng(4).exponential(size=len(pairs))
    return make_run(path, [dict(pos=pos, radius=radius, h=h, pairs=pairs, shifts=shifts, vel=vel, force=force)],
                    n=len(pos))


def _labelled_axes(fig):
    """(axes, x label, y label) of the visible cartesian axes of a figure (colour bars included)."""
    return [(ax, ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes
            if ax.get_visible() and ax.name != "polar"]


def test_every_plot_axis_and_colour_bar_has_a_unit(tmp_path, saved_figures):
    from cdsim.post.analyze import analyze_run
    from cdsim.post.plots import plot_run

    run = _lattice_run(tmp_path / "run")
    manifest = plot_run(run)
    n_plot = len(saved_figures)
    assert n_plot == 7
    analyze_run(run, 0)
    assert len(saved_figures) == n_plot + 3          # forces, orientation, velocity map
    for fig in saved_figures:
        for ax, xl, yl in _labelled_axes(fig):
            if ax.get_label() == "<colorbar>":
                lab = xl or yl
                assert UNIT.search(lab), f"colour bar without a unit: {lab!r}"
                continue
            assert UNIT.search(xl), f"x axis without a unit: {xl!r} ({fig.axes[0].get_title()})"
            assert UNIT.search(yl), f"y axis without a unit: {yl!r} ({fig.axes[0].get_title()})"
        for ax in fig.axes:
            if ax.name == "polar":                      # radius and angle units in the title
                assert re.search(r"\[(1/rad|–)\]", ax.get_title()) and "°" in ax.get_title()
    # the labels themselves, from the figures and in plots.json
    stress = saved_figures[0]
    assert [ax.get_ylabel() for ax in stress.axes[:2]] == ["σ [Pa]", "σ [Pa]"]
    assert stress.axes[0].get_xlabel() == "accumulated strain Σ|Δε| [–]"
    assert stress.axes[1].get_xlabel() == "t [s]"
    p_q = manifest["figures"]["p_q"]["panels"]
    assert [(pn["x"], pn["y"]) for pn in p_q] == [("accumulated strain Σ|Δε| [–]", "p, q [Pa]"), ("t [s]", "p, q [Pa]")]
    vmap = saved_figures[-1]
    cbar = [ax for ax in vmap.axes if ax.get_label() == "<colorbar>"]
    assert len(cbar) == 1 and cbar[0].get_ylabel() == "fluctuating speed |v − v_affine| [m/s]"
    assert (vmap.axes[0].get_xlabel(), vmap.axes[0].get_ylabel()) == ("x [m]", "y [m]")


def test_strain_axis_of_any_log_column_names_its_unit(tmp_path):
    from cdsim.post.plots import plot_run

    run = _lattice_run(tmp_path / "run")
    for col, unit in (("strain_xy", "–"), ("time", "s"), ("h_xx", "m"), ("kinetic_energy", "J/m"),
                      ("strain_rate_xy", "1/s"), ("stress_xx", "Pa")):
        m = plot_run(run, tmp_path / col, strain=col)
        assert m["strain_axis"] == f"{col} [{unit}]"
        assert m["figures"]["overview"]["panels"][0]["x"] == f"{col} [{unit}]"


def test_energy_columns_are_per_unit_thickness_in_2d():
    assert column_unit("kinetic_energy", 2) == "J/m" and column_unit("kinetic_energy", 3) == "J"
    assert column_unit("dissipation_cell", 2) == "J/m" and column_unit("translational_energy", 3) == "J"
    assert column_unit("stress_xy", 2) == column_unit("p", 3) == "Pa"
    assert column_unit("converged", 2) == "–" and column_unit("wall_time", 3) == "s"


# ----------------------------------------------------------------------------- the units table of the docs
def _doc_column_units() -> dict[str, str]:
    """docs/run-folder.md, log.csv table: {pattern: unit} with <kl> patterns as given."""
    text = (ROOT / "docs" / "run-folder.md").read_text(encoding="utf-8")
    section = text.split("## log.csv", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        for name in re.findall(r"`([^`]+)`", cells[0]):
            out[name] = cells[1]
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_every_log_column_is_in_the_units_table_with_the_code_unit(dim):
    from cdsim.config import COMPONENTS

    doc = _doc_column_units()
    expanded = {}
    for pattern, unit in doc.items():
        names = [pattern.replace("<kl>", c) for c in COMPONENTS[3]] if "<kl>" in pattern else [pattern]
        for n in names:
            expanded[n] = unit
    for col in log_columns(dim):
        assert col in expanded, f"log.csv column {col!r} is not in docs/run-folder.md"
        unit = expanded[col]
        m = re.fullmatch(r"(\S+) \(3D: (\S+)\)", unit)
        doc_unit = (m.group(1) if dim == 2 else m.group(2)) if m else unit
        doc_unit = "–" if doc_unit == "0/1" else doc_unit
        assert doc_unit == column_unit(col, dim), f"{col}: docs say {unit!r}, code {column_unit(col, dim)!r}"


# ----------------------------------------------------------------------------- cdsim info
def test_info_text_shows_units(tmp_path):
    run = _lattice_run(tmp_path / "run")
    text = format_info(run_info(run))
    assert "dt 0.001 s" in text
    assert "steps 100, time 0.1 s" in text
    assert "final: p 10 Pa, q 0.5 Pa" in text
    assert "strain [–]:" in text
    assert "t 0.01 s" in text                               # last snapshot
    assert "resume:" not in text                            # completed: nothing to resume


LIMITED_CASE = """\
[simulation]
dt = 2.0e-4
[particles]
count = 40
density = 2600.0
radius = { distribution = "uniform", min = 0.8e-3, max = 1.2e-3 }
[cell]
packing_fraction = 0.5
[output]
log_every = 10
checkpoint_every = 20
[[stages]]
name = "a"
until = { steps = 20 }
control = { xx = { strain_rate = -0.5 }, yy = { strain_rate = -0.5 }, xy = { strain_rate = 0.0 } }
[[stages]]
name = "b"
until = { strain_xy = 1.0, max_steps = 20 }
control = { xx = { strain_rate = 0.0 }, yy = { strain_rate = 0.0 }, xy = { strain_rate = 2.0 } }
[[stages]]
name = "c"
until = { steps = 20 }
control = { xx = { strain_rate = 0.0 }, yy = { strain_rate = 0.0 }, xy = { strain_rate = 2.0 } }
"""


@pytest.fixture(scope="module")
def limited_run(tmp_path_factory):
    """A run stopped by the safety limit of its second stage (exit 3), its third stage not run."""
    d = tmp_path_factory.mktemp("limited")
    (d / "case.toml").write_text(LIMITED_CASE)
    out = d / "run"
    r = runner.invoke(app, ["run", str(d / "case.toml"), "-o", str(out), "--quiet"])
    assert r.exit_code == 3, r.output
    return out


def test_info_says_how_to_resume_an_unfinished_run(limited_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(limited_run, run)
    first = json.loads((run / "summary.json").read_text())
    info = run_info(run)
    assert info["status"] == "limit_reached"
    hint = info["resume"]
    # stopped at a limit with on_limit = "stop": only `cdsim resume` runs the rest (`run --resume` leaves it)
    assert f"`cdsim resume {run}`" in hint and "--resume" not in hint
    assert "stages that were not run" in hint and "step 40" in hint
    assert f"resume: {hint}" in format_info(info)
    # killed: no summary.json (a file older than 60 s reads "incomplete")
    summary = (run / "summary.json").read_bytes()
    (run / "summary.json").unlink()
    info = run_info(run)
    assert info["status"].endswith("(no summary.json)") and "cdsim resume" in info["resume"]
    (run / "summary.json").write_bytes(summary)
    # the suggested command works; the resumed run keeps the limit (exit 3) and covers the whole run
    r = runner.invoke(app, ["resume", str(run), "--quiet"])
    assert r.exit_code == 3, r.output
    s = json.loads((run / "summary.json").read_text())
    assert s["resumes"] == 1 and s["status"] == "limit_reached"
    assert [(x["name"], x["end_reason"]) for x in s["stages"]] == [("a", "steps"), ("b", "limit"), ("c", "steps")]
    assert s["timings"]["simulation_s"] > first["timings"]["simulation_s"]     # summed over the resumes
    assert s["timings"]["total_s"] < s["timings"]["simulation_s"] + first["timings"]["total_s"]
    assert run_info(run)["resume"] is None                                       # every stage ran
    assert "resume:" not in format_info(run_info(run))


def test_info_on_a_failed_run_does_not_suggest_a_plain_resume(tmp_path):
    run = _lattice_run(tmp_path / "run")
    s = json.loads((run / "summary.json").read_text())
    s.update(status="failed", exit_code=1)
    (run / "summary.json").write_text(json.dumps(s))
    assert run_info(run)["resume"] is None        # no checkpoint: no last good state to talk about
    s.update(status="interrupted", exit_code=130)
    (run / "summary.json").write_text(json.dumps(s))
    hint = run_info(run)["resume"]
    assert "no checkpoint.h5" in hint and "--resume" in hint


# ----------------------------------------------------------------------------- did you mean
def test_unknown_key_suggests_the_closest_valid_key(tmp_path):
    (tmp_path / "case.toml").write_text(LIMITED_CASE)
    demo = str(tmp_path / "case.toml")
    assert runner.invoke(app, ["validate", demo]).exit_code == 0
    r = runner.invoke(app, ["validate", demo, "--set", "cel.mass=1"])
    assert r.exit_code == 2
    assert "error: cel: unknown key (typo?): not part of the case schema; did you mean `cell.mass`?" in r.output
    p = tmp_path / "typo.toml"
    p.write_text(LIMITED_CASE + "[contact]\nfrction = 0.3\n")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and "contact.frction" in r.output and "did you mean `contact.friction`?" in r.output
    r = runner.invoke(app, ["validate", demo, "--set", "stages.1.until.strain_xyy=1",
                            "--set", "particles.radius.mx=1e-3", "--set", "output.dir=x"])
    assert "stages.1.until.strain_xyy: unknown key" in r.output
    assert "did you mean `stages.1.until.strain_xy`?" in r.output
    assert "did you mean `particles.radius.max`?" in r.output          # the member of the radius union
    assert "did you mean `output.directory`?" in r.output              # a prefix of one key
    r = runner.invoke(app, ["validate", demo, "--set", "solver.zzz=1"])
    assert "solver.zzz: unknown key" in r.output and "the keys here are tolerance, max_iterations" in r.output


# ----------------------------------------------------------------------------- --help
def _commands():
    import typer.main

    root = typer.main.get_command(app)
    out = []

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, [*path, name])
        else:
            out.append((path, cmd))

    walk(root, [])
    return out


def test_every_option_has_help_text():
    missing = [f"cdsim {' '.join(path)} {p.opts[0]}" for path, cmd in _commands() for p in cmd.params
               if getattr(p, "param_type_name", "") == "option" and not (p.help or "").strip()]
    assert not missing, missing


@pytest.mark.parametrize("path", [["run"], ["sweep"], ["resume"], ["init"], ["bench", "speed"], ["validate"]])
def test_flags_render_as_flags_in_help(path):
    r = runner.invoke(app, [*path, "--help"], terminal_width=120)
    assert r.exit_code == 0, r.output
    assert "<bool>" not in r.output and "<list" not in r.output, r.output
    if path in (["run"], ["sweep"]):
        assert re.search(r"^\s+--json\s+print", r.output, re.M), r.output
        assert re.search(r"^\s+--set KEY=VALUE\s+Override", r.output, re.M), r.output
        assert re.search(r"^\s+--help\s+Show", r.output, re.M), r.output


def test_all_commands_help_without_type_placeholders_for_flags():
    for path, _cmd in _commands():
        r = runner.invoke(app, [*path, "--help"], terminal_width=120)
        assert r.exit_code == 0 and "<bool>" not in r.output and "<list" not in r.output, (path, r.output)


# ----------------------------------------------------------------------------- the render's force legend
def _pv_render_module():
    from helpers import load_script

    return load_script("pv_render")


def test_force_legend_says_which_width_is_which_force():
    pv = _pv_render_module()
    lines = pv.force_legend(f_ref=30.0, rmax_tube=5e-4, fn_mean=10.0, fn_max=80.0, chain_ref=3.0, chain_width=0.5,
                            dim=2)
    text = "\n".join(lines)
    assert "[N/m]" in text and "f_n >= 30 N/m (3 <f_n>): radius 0.5 <R> = 0.0005 m" in text
    assert "f_n = 15 N/m: 0.00025 m" in text and "f_n = 7.5 N/m: 0.000125 m" in text
    assert "<f_n> = 10 N/m, largest 80 N/m (per unit thickness)" in text
    text3 = "\n".join(pv.force_legend(30.0, 5e-4, 10.0, 80.0, 0.0, 0.3, 3))
    assert "N/m" not in text3 and "f_n >= 30 N (the largest f_n)" in text3
