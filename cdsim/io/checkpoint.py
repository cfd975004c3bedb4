"""checkpoint.h5: the complete state of a run, enough to resume it bit for bit or to start another case.

Layout: root attributes ``format = "cdsim-state"``, ``format_version``, ``cdsim_version``, ``dim``, and
the scalar clocks of :class:`cdsim.state.SimState`; datasets ``/particles/<field>``, ``/cell/<field>``,
``/pairs/<field>`` (the neighbour list with its warm-start impulses), ``/energy_run``, ``/energy_stage``
(attributes), and ``/case_toml`` (the resolved case that produced it, as text).
Writing goes to a temporary file in the same folder, is fsync'ed, then atomically replaces the old
checkpoint: a crash at any moment leaves either the old or the new checkpoint, never a broken one.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from cdsim import __version__
from cdsim.state import Energy, PairList, SimState, angular_array

FORMAT = "cdsim-state"
#: 2: pairs carry P (cap, d) and tangent (cap, d), w is (N, 3) in 2D too; format 1 files are still read
FORMAT_VERSION = 2
_PARTICLE_FIELDS = ("s", "v", "w", "radius", "mass", "inertia", "ids", "image", "disp")
_CELL_FIELDS = ("h", "hdot", "T_acc", "h0_run", "h0_stage", "h_ref")
_SCALARS = ("cell_mass", "step", "time", "stage", "stage_step", "stage_time", "dt_prev", "n_remaps",
            "n_rebuilds", "eq_hold", "ke_stage0", "ke_run0", "res_prev")
#: scalars that older checkpoints lack (read as the SimState default)
_SCALARS_SINCE = ("res_prev",)


class NotAStateError(ValueError):
    """The file is missing, unreadable, or not a cdsim checkpoint."""


def save_state(st: SimState, path: str | os.PathLike, case_toml: str = "", extra: dict | None = None) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["cdsim_version"] = __version__
        f.attrs["dim"] = st.dim
        for k in _SCALARS:
            f.attrs[k] = getattr(st, k)
        for k, v in (extra or {}).items():
            f.attrs[k] = v
        g = f.create_group("particles")
        for k in _PARTICLE_FIELDS:
            g.create_dataset(k, data=getattr(st, k))
        g = f.create_group("cell")
        for k in _CELL_FIELDS:
            g.create_dataset(k, data=getattr(st, k))
        g = f.create_group("pairs")
        p = st.pairs
        g.attrs["n"] = p.n
        g.attrs["margin"] = p.margin
        for k in ("pi", "pj", "shift", "P", "tangent"):
            g.create_dataset(k, data=getattr(p, k)[: p.n])
        for name, en in (("energy_run", st.energy_run), ("energy_stage", st.energy_stage)):
            g = f.create_group(name)
            for k, v in en.as_dict().items():
                g.attrs[k] = v
        if st.walls is not None:   # cases with [walls] (cdsim/walls.py)
            g = f.create_group("walls")
            g.attrs["mass"] = st.walls.mass
            g.attrs["n_mobile"] = st.walls.n_mobile
            for k in ("pos", "vel", "disp", "P", "glued_wall"):
                g.create_dataset(k, data=getattr(st.walls, k))
        f.create_dataset("case_toml", data=case_toml)
        f.flush()
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def load_state(path: str | os.PathLike) -> tuple[SimState, dict]:
    """Read a checkpoint. Returns (state, attributes). Raises NotAStateError with a clear reason."""
    path = Path(path)
    try:
        exists, is_dir = path.exists(), path.is_dir()
    except (OSError, ValueError) as e:  # e.g. an embedded NUL character
        raise NotAStateError(f"{str(path)!r}: not a usable path ({e})") from None
    if not exists:
        raise NotAStateError(f"{path}: no such file")
    if is_dir:
        raise NotAStateError(f"{path}: a folder, not a checkpoint file (a run folder's state is <run>/checkpoint.h5)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise NotAStateError(f"{path}: not an HDF5 file ({e.__class__.__name__})") from None
    with f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode(errors="replace")
        if fmt != FORMAT:
            what = "a cdsim snapshot file" if str(fmt).startswith("cdsim-snapshot") else "an HDF5 file"
            raise NotAStateError(f"{path}: {what} but not a cdsim state (no format='{FORMAT}' attribute)")
        try:
            ver = int(f.attrs.get("format_version", -1))
        except (TypeError, ValueError):
            ver = -1
        if ver not in (1, FORMAT_VERSION):
            raise NotAStateError(f"{path}: cdsim state format {ver}, this cdsim reads 1 and {FORMAT_VERSION}")
        try:
            dim = int(f.attrs["dim"])
            kw = {k: np.array(f["particles"][k]) for k in _PARTICLE_FIELDS}
            kw.update({k: np.array(f["cell"][k]) for k in _CELL_FIELDS})
            g = f["pairs"]
            n = int(g.attrs["n"])
            pl = PairList.empty(dim, max(n, 16))
            for k in ("pi", "pj", "shift"):
                getattr(pl, k)[:n] = np.array(g[k])
            if ver == 1:  # 2D: Pn (n,), Pt (n,); the tangent z x n is rebuilt by the narrow phase
                pl.P[:n, 0] = np.array(g["Pn"])
                pl.P[:n, 1] = np.array(g["Pt"])
            else:
                pl.P[:n] = np.array(g["P"])
                pl.tangent[:n] = np.array(g["tangent"])
            pl.n = n
            pl.margin = float(g.attrs["margin"])
            scal = {}
            for k in _SCALARS:
                if k in _SCALARS_SINCE and k not in f.attrs:
                    continue    # a checkpoint written before this scalar existed: the SimState default
                val = f.attrs[k]
                scal[k] = val.item() if hasattr(val, "item") else val
            ens = {}
            for name in ("energy_run", "energy_stage"):
                ens[name] = Energy(**{k: float(v) for k, v in f[name].attrs.items()})
            walls = None
            if "walls" in f:
                from cdsim.walls import WallState

                g = f["walls"]
                walls = WallState(**{k: np.array(g[k]) for k in ("pos", "vel", "disp", "P", "glued_wall")},
                                  mass=float(g.attrs["mass"]), n_mobile=int(g.attrs["n_mobile"]))
            attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
            attrs["case_toml"] = f["case_toml"][()].decode() if isinstance(f["case_toml"][()], bytes) \
                else str(f["case_toml"][()])
        except KeyError as e:
            raise NotAStateError(f"{path}: incomplete cdsim state (missing {e})") from None
        except (ValueError, TypeError, OSError) as e:
            raise NotAStateError(f"{path}: damaged cdsim state ({e.__class__.__name__}: {e})") from None
    for k in ("step", "stage", "stage_step", "n_remaps", "n_rebuilds", "eq_hold"):
        scal[k] = int(scal[k])
    kw["w"] = angular_array(kw["w"], kw["radius"].shape[0])
    st = SimState(dim=dim, pairs=pl, energy_run=ens["energy_run"], energy_stage=ens["energy_stage"], walls=walls,
                  **kw, **scal)
    return st, attrs
