"""cdsim: Contact Dynamics of rigid grains in a fully periodic cell whose basis vectors are dynamic.

Only the version lives here; import submodules explicitly (``cdsim.run``, ``cdsim.config``) so that
``cdsim --version`` and ``cdsim validate`` do not pay for numba compilation.
"""

__version__ = "0.1.0"
