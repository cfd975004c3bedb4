"""cdsim: Contact Dynamics of rigid grains in a fully periodic cell whose basis vectors are dynamic.

Only the version lives here; import submodules explicitly (``cdsim.run``, ``cdsim.config``) so that
``cdsim --version`` and ``cdsim validate`` do not pay for numba compilation. ``cdsim.load(RUN)`` (a run
folder read back for notebooks: cdsim/io/runload.py) is imported on first use, so ``import cdsim`` stays cheap.
"""

__version__ = "0.1.0"
__all__ = ["__version__", "load"]


def __getattr__(name: str):
    if name == "load":
        from cdsim.io.runload import load

        return load
    raise AttributeError(f"module 'cdsim' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | {"load"})
