"""Per-body and per-contact parameters whose storage depends on the scene, read through accessors that numba
resolves by TYPE when it compiles the caller (a scene pays only for what it uses):

  axis_inv_mass(inv_m, j, a)   inv_m (N,) a scalar inverse mass per body (grains: the same along every axis),
                               or (N + walls, d) an inverse mass per body and axis: a wall (cdsim/walls.py) is
                               a body whose imposed degrees of freedom have 0 and whose stress-controlled ones
                               1/M_wall. With a 1D array this compiles to inv_m[j], the code a scene without
                               walls always ran (bitwise the same results).
  friction_of(mu, k)           mu a float: every contact has it; mu an array (cap,): contact k's own (walls
                               with their own friction coefficient).
"""

import numpy as np
from numba import types
from numba.extending import overload


def axis_inv_mass(inv_m, j, a):
    """Inverse mass of body j along axis a (see the module docstring)."""
    if np.ndim(inv_m) == 1:
        return inv_m[j]
    return inv_m[j, a]


@overload(axis_inv_mass, inline="always", jit_options={"cache": True})
def _axis_inv_mass(inv_m, j, a):
    if isinstance(inv_m, types.Array) and inv_m.ndim == 1:
        return lambda inv_m, j, a: inv_m[j]
    if isinstance(inv_m, types.Array) and inv_m.ndim == 2:
        return lambda inv_m, j, a: inv_m[j, a]
    return None


def friction_of(mu, k):
    """Friction coefficient of contact k (see the module docstring)."""
    if np.ndim(mu) == 0:
        return mu
    return mu[k]


@overload(friction_of, inline="always", jit_options={"cache": True})
def _friction_of(mu, k):
    if isinstance(mu, types.Float):
        return lambda mu, k: mu
    if isinstance(mu, types.Array) and mu.ndim == 1:
        return lambda mu, k: mu[k]
    return None
