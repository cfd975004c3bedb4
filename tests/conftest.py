import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from helpers import case_dict  # noqa: E402


def make_packed(out, tilt=0.0, n=180):
    """A jammed 2D packing (polydisperse disks, mu = 0.3) at p = 1e4 Pa from a stress-controlled
    compression of a gas, in a cell tilted by `tilt`: (case, state, run folder)."""
    d = case_dict(
        simulation={"dimension": 2, "dt": 1e-4, "seed": 7},
        particles={"count": n, "density": 2600.0,
                   "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        contact={"friction": 0.3},
        # reduction 0: the packing the tests' measured figures refer to (made before the default became "auto")
        solver={"tolerance": 1e-6, "max_iterations": 5000, "reduction": 0.0},
        output={"log_every": 10},
        stages=[{"name": "compress", "until": {"equilibrium": True, "max_time": 1.0, "kinetic_tolerance": 1e-8},
                 "control": {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "xy": {"stress": 0.0}}}],
    )
    import numpy as np

    area = n * np.pi * (1e-3 ** 2 + 0.4e-3 ** 2 / 12) / 0.6
    L = float(np.sqrt(area))
    d["cell"] = {"h": [[L, tilt * L], [0.0, L]]}
    return run_packed(d, out)


def run_packed(d: dict, out):
    """Run the compression case dict d into out: (case, final state, out)."""
    from cdsim.config import case_from_dict
    from cdsim.io.checkpoint import load_state
    from cdsim.run import run_case

    case = case_from_dict(d)
    res = run_case(case, out)
    assert res.exit_code == 0, res.message
    st, _ = load_state(out / "checkpoint.h5")
    return case, st, out


@pytest.fixture(scope="session")
def packed_state(tmp_path_factory):
    return make_packed(tmp_path_factory.mktemp("packed"))


@pytest.fixture(scope="session")
def packed_tilted(tmp_path_factory):
    return make_packed(tmp_path_factory.mktemp("packed_tilted"), tilt=0.47)


def make_packed3d(out, n=160, mu=0.3):
    """A jammed 3D packing (polydisperse spheres) at p = 1e4 Pa from a compression of a gas by stress on the
    diagonal, the off-diagonal components held at zero rate, so that h stays diagonal: (case, state, folder)."""
    comps = {"xx": {"stress": 1e4}, "yy": {"stress": 1e4}, "zz": {"stress": 1e4},
             "xy": {"strain_rate": 0.0}, "xz": {"strain_rate": 0.0}, "yz": {"strain_rate": 0.0}}
    d = case_dict(
        simulation={"dimension": 3, "dt": 1e-4, "seed": 5},
        particles={"count": n, "density": 2600.0,
                   "radius": {"distribution": "uniform", "min": 0.8e-3, "max": 1.2e-3}},
        contact={"friction": mu},
        solver={"tolerance": 1e-5, "max_iterations": 5000, "reduction": 0.0},   # as packed_state's
        output={"log_every": 10},
        stages=[{"name": "compress", "until": {"equilibrium": True, "max_time": 1.0, "kinetic_tolerance": 1e-8},
                 "control": comps}],
    )
    d["cell"] = {"packing_fraction": 0.3}
    return run_packed(d, out)


@pytest.fixture(scope="session")
def packed3d(tmp_path_factory):
    return make_packed3d(tmp_path_factory.mktemp("packed3d"))


#: the slowest test files, slowest first (module fixtures and long physics checks): they are collected first, so
#: that pytest-xdist's loadfile scheduler (pyproject.toml) starts them first instead of leaving one of them to run
#: alone at the end while the other core idles
SLOW_FILES = ("test_accuracy.py", "test_walls.py", "test_hard_cases.py", "test_cell_control3d.py",
              "test_cell_control.py", "test_jit_scope.py", "test_stopping_rule.py", "test_batch_scripts.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))   # stable: a file's order is kept
