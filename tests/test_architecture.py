"""The import and jit contract of cdsim/core/__init__.py: nothing in ``cdsim.core`` imports from outside it except
numpy, numba and the standard library's math, os and typing; every numba dispatcher of the package lives in
``cdsim.core`` and is compiled with the project's options (on-disk cache, no fastmath, nogil)."""

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CORE = ROOT / "cdsim" / "core"

#: top-level modules that a core module may import (besides cdsim.core itself)
ALLOWED = {"numpy", "numba", "math", "os", "typing", "__future__"}


def foreign_imports(source: str) -> list[str]:
    """The imported module names of ``source`` that break the contract (every import statement, at any depth:
    an import inside a function is an import too)."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level > 0:  # relative: inside the package
                continue
            names = [node.module or ""]
        else:
            continue
        for name in names:
            if name == "cdsim.core" or name.startswith("cdsim.core."):
                continue
            if name.split(".")[0] not in ALLOWED:
                bad.append(name)
    return bad


def test_the_checker_catches_what_it_must():
    # the check can fail: an I/O import, a Python-layer import at function level, a from-import of the layer above
    assert foreign_imports("import h5py\n") == ["h5py"]
    assert foreign_imports("def f():\n    from cdsim.state import SimState\n") == ["cdsim.state"]
    assert foreign_imports("from cdsim import config\n") == ["cdsim"]
    assert foreign_imports("import numpy as np\nfrom numba.extending import overload\nfrom .contact import x\n"
                           "from cdsim.core.bodies import y\nimport math, os\n") == []


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=lambda p: p.name)
def test_core_imports_only_numpy_numba_and_the_standard_library(path):
    assert foreign_imports(path.read_text()) == [], f"{path.relative_to(ROOT)} imports outside the contract"


def core_cache_on() -> bool:
    from cdsim import core

    return core._CACHE


def _dispatchers(package: str):
    from numba.core.dispatcher import Dispatcher

    pkg = importlib.import_module(package)
    out = []
    for info in pkgutil.walk_packages(pkg.__path__, package + "."):
        if info.name.endswith("__main__"):  # importing it would run the CLI
            continue
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if isinstance(obj, Dispatcher) and obj.__module__ == mod.__name__:
                out.append((info.name, name, obj))
    return out


@pytest.mark.skipif(not core_cache_on(), reason="CDSIM_NUMBA_CACHE turns the on-disk cache off in this environment")
def test_every_kernel_is_cached_without_fastmath():
    from numba.core.caching import NullCache

    found = _dispatchers("cdsim.core")
    assert len(found) > 50  # the sweep, contact, bodies, ... kernels: a walk that found none would pass vacuously
    for mod, name, d in found:
        assert not isinstance(d._cache, NullCache), f"{mod}.{name}: cache=True missing"
        assert d.targetoptions.get("fastmath") is False, f"{mod}.{name}: fastmath must be off"
        assert d.targetoptions.get("nogil") is True, f"{mod}.{name}: nogil missing"


def test_no_kernel_outside_core():
    # hot loops live in cdsim.core only: the Python layer above holds no numba dispatcher of its own
    import cdsim

    outside = [(m, n) for m, n, _ in _dispatchers("cdsim") if not m.startswith("cdsim.core")]
    assert outside == []
    assert cdsim  # the package itself imports
