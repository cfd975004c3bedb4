"""The 3D side of the case schema: six cell components per stage, 3x3 upper-triangular h, the 3D strain
keys, the generator's 3D packing-fraction bound, and the shipped 3D scenes. Every refusal names its TOML
key path; `cdsim validate` turns it into exit 2 with no traceback."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest
import tomli_w
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import (
    MAX_GENERATED_PACKING_FRACTION,
    CaseError,
    StrainRateControl,
    StressControl,
    case_from_dict,
    load_case,
)
from cdsim.templates import TEMPLATES

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

ISO3 = {"xx": {"stress": 1.0e4}, "yy": {"stress": 1.0e4}, "zz": {"stress": 1.0e4},
        "xy": {"stress": 0.0}, "xz": {"stress": 0.0}, "yz": {"stress": 0.0}}
ISO2 = {"xx": {"stress": 1.0e4}, "yy": {"stress": 1.0e4}, "xy": {"stress": 0.0}}


def case3d(**over) -> dict:
    d = {
        "simulation": {"dimension": 3, "dt": 1e-4, "seed": 1},
        "particles": {"count": 300, "density": 2600.0,
                      "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        "cell": {"packing_fraction": 0.4},
        "stages": [{"name": "compress", "until": {"equilibrium": True, "max_time": 1.0},
                    "control": copy.deepcopy(ISO3)}],
    }
    d.update(over)
    return d


def case2d() -> dict:
    d = case3d()
    d["simulation"]["dimension"] = 2
    d["cell"] = {"packing_fraction": 0.5}
    d["stages"][0]["control"] = copy.deepcopy(ISO2)
    return d


def problems(d: dict) -> list[tuple[str, str]]:
    with pytest.raises(CaseError) as err:
        case_from_dict(d)
    return err.value.problems


def paths(d: dict) -> list[str]:
    return [p for p, _ in problems(d)]


def cli_validate(tmp_path: Path, d: dict) -> tuple[int, str]:
    p = tmp_path / "case.toml"
    p.write_text(tomli_w.dumps(d))
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r.exit_code, r.output


# --------------------------------------------------------------------------- accepted
def test_dimension_3_is_accepted():
    c = case_from_dict(case3d())
    assert c.dim == 3 and set(c.stages[0].control) == {"xx", "yy", "zz", "xy", "xz", "yz"}


def test_3d_mixed_controls_and_strain_targets_accepted():
    d = case3d()
    d["stages"].append({"name": "triaxial", "until": {"strain_zz": -0.2},
                        "control": {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "zz": {"strain_rate": -0.5},
                                    "xy": {"strain_rate": 0.0}, "xz": {"strain_rate": 0.0},
                                    "yz": {"strain_rate": 0.0}}})
    d["stages"].append({"name": "shear", "until": {"strain_xz": 1.0, "strain_yz": -0.5},
                        "control": {"xx": {"strain_rate": 0.0}, "yy": {"strain_rate": 0.0},
                                    "zz": {"stress": 1e4}, "xy": {"strain_rate": 0.0},
                                    "xz": {"strain_rate": 1.0}, "yz": {"strain_rate": -1.0}}})
    c = case_from_dict(d)
    assert c.stages[1].until.strains() == {"zz": -0.2}
    assert c.stages[2].until.strains() == {"xz": 1.0, "yz": -0.5}


def test_3d_cell_h_upper_triangular_accepted():
    d = case3d(cell={"h": [[0.02, 0.004, -0.003], [0.0, 0.021, 0.005], [0.0, 0.0, 0.019]]})
    assert case_from_dict(d).cell.h[0][1] == 0.004


# --------------------------------------------------------------------------- refused, naming the key
@pytest.mark.parametrize("comp", ["xx", "yy", "zz", "xy", "xz", "yz"])
def test_3d_missing_component_names_its_key(comp):
    d = case3d()
    d["stages"].append({"until": {"time": 0.1}, "control": copy.deepcopy(ISO3)})
    del d["stages"][1]["control"][comp]
    probs = problems(d)
    assert [p for p, _ in probs] == [f"stages.1.control.{comp}"]
    assert "missing" in probs[0][1] and "xx, yy, zz, xy, xz, yz" in probs[0][1]


@pytest.mark.parametrize("comp", ["zz", "xz", "yz"])
def test_2d_case_naming_a_3d_component_is_refused(comp):
    d = case2d()
    d["stages"][0]["control"][comp] = {"stress": 0.0}
    probs = problems(d)
    assert [p for p, _ in probs] == [f"stages.0.control.{comp}"]
    assert f"'{comp}'" in probs[0][1] and "2D" in probs[0][1]


def test_2d_case_with_a_3d_strain_target_is_refused():
    d = case2d()
    d["stages"][0]["until"]["strain_zz"] = -0.1
    probs = problems(d)
    assert [p for p, _ in probs] == ["stages.0.until.strain_zz"]
    assert "2D" in probs[0][1]


@pytest.mark.parametrize("comp, upper", [("yx", "xy"), ("zx", "xz"), ("zy", "yz")])
def test_3d_lower_triangular_component_refused_with_hint(comp, upper):
    d = case3d()
    d["stages"][0]["control"][comp] = {"strain_rate": 0.0}
    probs = problems(d)
    assert [p for p, _ in probs] == [f"stages.0.control.{comp}"]
    msg = probs[0][1]
    assert "lower-triangular" in msg and f"control {upper} instead" in msg


def test_2d_lower_triangular_hint_only_where_the_transpose_exists():
    d = case2d()
    d["stages"][0]["control"]["yx"] = {"stress": 0.0}
    d["stages"][0]["control"]["zx"] = {"stress": 0.0}
    probs = dict(problems(d))
    assert "control xy instead" in probs["stages.0.control.yx"]
    assert "unknown component 'zx' in 2D" in probs["stages.0.control.zx"]


def test_3d_tensile_zz_target_refused():
    d = case3d()
    d["stages"][0]["control"]["zz"] = {"stress": -1.0}
    assert paths(d) == ["stages.0.control.zz.stress"]


@pytest.mark.parametrize("h, needle", [
    ([[0.02, 0.0], [0.0, 0.02]], "3x3"),
    ([[0.02, 0.0, 0.0], [0.0, 0.02, 0.0]], "3x3"),
    ([[0.02, 0.0, 0.0], [0.0, 0.02, 0.0], [0.001, 0.0, 0.02]], "h[2][0]"),
    ([[0.02, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.001, 0.02]], "h[2][1]"),
    ([[0.02, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, -0.02]], "h[2][2]"),
])
def test_3d_cell_h_must_be_3x3_upper_triangular(h, needle):
    probs = problems(case3d(cell={"h": h}))
    assert [p for p, _ in probs] == ["cell.h"] and needle in probs[0][1]


def test_3d_packing_fraction_bound():
    lim = MAX_GENERATED_PACKING_FRACTION[3]
    assert 0.4 <= lim < 0.64  # the 0.4 is reachable; random close packing is not
    case_from_dict(case3d(cell={"packing_fraction": lim}))
    probs = problems(case3d(cell={"packing_fraction": lim + 0.01}))
    assert [p for p, _ in probs] == ["cell.packing_fraction"] and "in 3D" in probs[0][1]


# --------------------------------------------------------------------------- the command line
@pytest.mark.parametrize("edit, key", [
    (lambda d: d["stages"][0]["control"].pop("zz"), "stages.0.control.zz"),
    (lambda d: d["stages"][0]["control"].pop("xz"), "stages.0.control.xz"),
    (lambda d: d["stages"][0]["control"].pop("yz"), "stages.0.control.yz"),
    (lambda d: d["stages"][0]["control"].update(zy={"stress": 0.0}), "stages.0.control.zy"),
])
def test_validate_3d_bad_input_exits_2_naming_the_key(tmp_path, edit, key):
    d = case3d()
    edit(d)
    code, out = cli_validate(tmp_path, d)
    assert code == 2, out
    assert f"error: {key}: " in out and "Traceback" not in out


def test_validate_2d_case_naming_zz_exits_2(tmp_path):
    d = case2d()
    d["stages"][0]["control"]["zz"] = {"stress": 1e4}
    code, out = cli_validate(tmp_path, d)
    assert code == 2 and "error: stages.0.control.zz: " in out and "Traceback" not in out


def test_validate_3d_ok(tmp_path):
    code, out = cli_validate(tmp_path, case3d())
    assert code == 0 and out.strip() == "ok", out


# --------------------------------------------------------------------------- shipped 3D scenes
SCENES_3D = sorted(k for k in TEMPLATES if k.endswith("-3d"))


def test_3d_scenes_are_offered():
    assert SCENES_3D == ["iso-compression-3d", "jamming-3d", "plane-shear-3d", "simple-shear-3d", "triaxial-3d"]


@pytest.mark.parametrize("scene", SCENES_3D)
def test_3d_scene_is_linked_from_configs_and_validates(scene):
    name = TEMPLATES[scene][0]
    link = ROOT / "configs" / name
    assert link.is_symlink() and os.readlink(link) == f"../cdsim/scenes/{name}"
    r = runner.invoke(app, ["validate", str(link)])
    assert r.exit_code == 0 and r.output.strip() == "ok", r.output
    c = load_case(link)
    assert c.dim == 3
    if c.walls is not None:
        # a case with walls controls the periodic components only (the walls replace zz, xz, yz), and its top
        # wall compresses the gas by an imposed normal stress
        for st in c.stages:
            assert set(st.control) == {"xx", "yy", "xy"}
        assert hasattr(c.stages[0].walls.top.normal, "stress")
        return
    for st in c.stages:
        assert set(st.control) == {"xx", "yy", "zz", "xy", "xz", "yz"}
    first = c.stages[0].control  # every 3D scene starts from a gas compressed by stress control
    assert all(isinstance(first[k], StressControl) for k in first)
    assert [first[k].stress for k in ("xy", "xz", "yz")] == [0.0, 0.0, 0.0]


def test_3d_scene_protocols():
    tri = load_case(ROOT / "configs" / "triaxial_3d.toml").stages[1]
    assert tri.until.strains() == {"zz": -0.20} and isinstance(tri.control["zz"], StrainRateControl)
    assert tri.control["xx"].stress == tri.control["yy"].stress == 1.0e4
    assert all(tri.control[k].strain_rate == 0.0 for k in ("xy", "xz", "yz"))
    sh = load_case(ROOT / "configs" / "simple_shear_3d.toml").stages[1]
    assert sh.until.strains()["xy"] >= 2.0 and sh.control["xy"].strain_rate > 0
    assert isinstance(sh.control["yy"], StressControl)
    assert all(sh.control[k].strain_rate == 0.0 for k in ("xz", "yz"))
    jam = load_case(ROOT / "configs" / "jamming_3d.toml")
    assert jam.contact.friction == 0.0 and jam.stages[0].until.equilibrium
