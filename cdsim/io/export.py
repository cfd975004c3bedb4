"""``cdsim export``: a run folder's snapshot frames as VTK files (through meshio) or as a GSD trajectory.

The HDF5/XDMF snapshots (``cdsim/io/snapshots.py``) are what ParaView opens; this module writes the same
frames for the tools that do not read them: meshio users (``meshio.read`` of one ``.vtu`` or ``.vtk`` per
frame), ParaView time series through ``.pvd`` / ``.vtk.series`` indexes, and OVITO, ``gsd.hoomd`` or
MDAnalysis through a GSD file (HOOMD schema) that keeps the triclinic cell. User documentation: docs/export.md.

Output folder, ``vtu`` (VTK XML, binary, float64) and ``vtk`` (legacy VTK 5.1, binary)::

    DIR/particles_<k:06d>.vtu   vertex cells; point data radius, velocity, angular_velocity, id (, mass)
    DIR/contacts_<k:06d>.vtu    one line per force-bearing contact, centre of i -> centre of j's periodic
                                image; cell data normal_force, tangential_force, particle_i, particle_j
                                (3D: normal)
    DIR/cell_<k:06d>.vtu        the 2^d corners of the cell (Gray-code order, as in the frame file) and its
                                4 (2D) / 12 (3D) edges as lines; cell data axis (the basis vector an edge
                                runs along)
    DIR/particles.pvd, contacts.pvd, cell.pvd    ParaView time indexes (vtu); for vtk
    DIR/particles.vtk.series, contacts.vtk.series, cell.vtk.series (ParaView's PVD reader takes XML files only)
    DIR/frames.csv              frame, step, time, stage, n_particles, n_contacts of every exported frame

``k`` is the frame's index in the run's series (``snapshots.d/frame_<k>.h5``). A frame without contacts gets
one zero-length placeholder line at the origin with zero forces and ``particle_i = particle_j = -1``, as in
``snapshots.xdmf`` (meshio can neither write nor read an empty mesh).

``gsd`` (HOOMD schema): ``DIR/trajectory.gsd``, one frame per exported snapshot, ``configuration/step`` = the
run's step; box [Lx, Ly, Lz, xy, xz, yz] = [h_xx, h_yy, h_zz, h_xy/h_yy, h_xz/h_zz, h_yz/h_zz] (2D: Lz = 1,
xz = yz = 0, dimensions = 2), positions shifted by the cell centre c = h (1/2, ..., 1/2) into HOOMD's box
centred at the origin (run position = GSD position + c; c is ``log/cdsim/origin``); see :func:`gsd_frame`.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from cdsim.io.snapshots import FRAMES_DIR, MASTER_NAME, _cell_geometry, _read_master, read_frame

__all__ = ["FORMATS", "ExportError", "ExportResult", "parse_frames", "export_run", "gsd_box", "gsd_frame",
           "vtk_meshes"]

FORMATS = ("vtu", "vtk", "gsd", "xyz", "lammps-data")
#: the per-frame packing formats that ``particles.from`` reads back (cdsim/io/packing_formats.py): the grains and
#: the cell only, no contacts; one file per frame
PACKING_EXT = {"xyz": "xyz", "lammps-data": "data"}
KINDS = ("particles", "contacts", "cell")
GSD_NAME = "trajectory.gsd"
FRAMES_CSV = "frames.csv"
GSD_INSTALL = "pip install gsd   (or: pip install 'cdsim[export]')"
_TMP = ".tmp"


class ExportError(ValueError):
    """Bad input to an export, with the command-line option (or argument) it concerns."""

    def __init__(self, option: str, message: str):
        super().__init__(f"{option}: {message}" if option else message)
        self.option = option
        self.message = message


@dataclass
class ExportResult:
    format: str
    out_dir: Path
    frames: list[int]                                   # indices into the run's series
    files: list[Path] = field(default_factory=list)     # every file written, indexes included


# --------------------------------------------------------------------------- --frames


def _index(token: str, n: int, spec: str) -> int:
    try:
        k = int(token)
    except ValueError:
        raise ExportError("--frames", f"{spec!r}: {token!r} is not a frame index (an integer), 'last', 'all' "
                                      "or a slice a:b:c") from None
    if not -n <= k < n:
        raise ExportError("--frames", f"{spec!r}: frame {k} is out of range: the run has {n} frame(s), "
                                      f"0..{n - 1} (or -{n}..-1 from the end)")
    return k % n


def parse_frames(spec: str, n: int) -> list[int]:
    """The frame indices that ``spec`` selects among ``n`` frames, sorted, each once.

    ``spec``: ``all``; ``last``; an index k (negative from the end, -1 = last); a Python slice ``a:b``
    or ``a:b:c`` over range(n) (any part may be empty; out-of-range bounds are clipped as in Python); or a
    comma list of these (their union). Raises :class:`ExportError` (option ``--frames``) for a malformed
    spec, an index out of range, a zero slice step, or a selection without any frame.
    """
    text = str(spec).strip()
    if not text:
        raise ExportError("--frames", "empty: give all, last, an index, a slice a:b:c or a comma list")
    chosen: set[int] = set()
    for raw in text.split(","):
        token = raw.strip().lower()
        if token == "all":
            chosen.update(range(n))
        elif token == "last":
            if n:
                chosen.add(n - 1)
        elif ":" in token:
            parts = token.split(":")
            if len(parts) > 3:
                raise ExportError("--frames", f"{spec!r}: {raw.strip()!r}: a slice is a:b or a:b:c")
            try:
                bounds = [int(p) if p.strip() else None for p in parts]
            except ValueError:
                raise ExportError("--frames", f"{spec!r}: {raw.strip()!r}: slice bounds must be integers") from None
            if len(bounds) == 3 and bounds[2] == 0:
                raise ExportError("--frames", f"{spec!r}: {raw.strip()!r}: the slice step cannot be zero")
            chosen.update(range(n)[slice(*bounds)])
        elif token:
            chosen.add(_index(token, n, spec))
        else:
            raise ExportError("--frames", f"{spec!r}: empty item in the comma list")
    if not chosen:
        raise ExportError("--frames", f"{spec!r} selects no frame (the run has {n} frame(s))")
    return sorted(chosen)


# --------------------------------------------------------------------------- per-frame data


def _pad3(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    out = np.zeros((a.shape[0], 3))
    out[:, : a.shape[1]] = a
    return out


def _omega3(frame: dict, dim: int) -> np.ndarray:
    w = np.asarray(frame["angular_velocity"], dtype=np.float64)
    if dim == 3:
        return w.reshape(-1, 3)
    out = np.zeros((w.shape[0], 3))
    out[:, 2] = w
    return out


def _edge_axes(corners: np.ndarray, edges: np.ndarray, h: np.ndarray) -> np.ndarray:
    """For each edge, the index of the basis vector (column of h) it is parallel to."""
    d = h.shape[0]
    delta = corners[edges[:, 1]] - corners[edges[:, 0]]  # (ne, d): +- one column of h
    s = np.linalg.solve(h, delta.T).T                     # +- a unit vector in reduced coordinates
    return np.argmax(np.abs(s), axis=1).astype(np.int64) if d else np.zeros(0, np.int64)


def vtk_meshes(frame: dict, dim: int):
    """The three meshio meshes of one frame (a dict of :func:`cdsim.io.snapshots.read_frame`):
    ``{"particles": ..., "contacts": ..., "cell": ...}``. All points are 3D (z = 0 in 2D)."""
    import meshio

    pos = _pad3(frame["position"])
    n = pos.shape[0]
    pdata = {
        "radius": np.asarray(frame["radius"], np.float64),
        "velocity": _pad3(frame["velocity"]),
        "angular_velocity": _omega3(frame, dim),
        "id": np.asarray(frame["id"], np.int64),
    }
    if "mass" in frame:
        pdata["mass"] = np.asarray(frame["mass"], np.float64)
    particles = meshio.Mesh(pos, [("vertex", np.arange(n, dtype=np.int64).reshape(n, 1))], point_data=pdata)

    nc = len(frame["normal_force"])
    if nc:
        points = np.empty((2 * nc, 3))
        points[0::2] = _pad3(frame["contact_a"])
        points[1::2] = _pad3(frame["contact_b"])
        cdata = {
            "normal_force": np.asarray(frame["normal_force"], np.float64),
            "tangential_force": np.asarray(frame["tangential_force"], np.float64),
            "particle_i": np.asarray(frame["particle_i"], np.int64),
            "particle_j": np.asarray(frame["particle_j"], np.int64),
        }
        if dim == 3:
            cdata["normal"] = np.asarray(frame["normal"], np.float64)
    else:  # placeholder: one zero-length line, as in snapshots.xdmf (meshio cannot write an empty mesh)
        points = np.zeros((2, 3))
        cdata = {
            "normal_force": np.zeros(1),
            "tangential_force": np.zeros(1) if dim == 2 else np.zeros((1, 3)),
            "particle_i": np.full(1, -1, np.int64),
            "particle_j": np.full(1, -1, np.int64),
        }
        if dim == 3:
            cdata["normal"] = np.zeros((1, 3))
    lines = np.arange(points.shape[0], dtype=np.int64).reshape(-1, 2)
    contacts = meshio.Mesh(points, [("line", lines)], cell_data={k: [v] for k, v in cdata.items()})

    h = np.asarray(frame["h"], np.float64)
    corners, edges = _cell_geometry(h)
    cell = meshio.Mesh(_pad3(corners), [("line", edges)], cell_data={"axis": [_edge_axes(corners, edges, h)]})
    return {"particles": particles, "contacts": contacts, "cell": cell}


def gsd_box(h) -> list[float]:
    """HOOMD box [Lx, Ly, Lz, xy, xz, yz] of an upper-triangular cell matrix h (columns = basis vectors).

    HOOMD's basis is a1 = (Lx, 0, 0), a2 = (xy Ly, Ly, 0), a3 = (xz Lz, yz Lz, Lz): exactly the columns of
    an upper-triangular h, so Lx = h_xx, Ly = h_yy, Lz = h_zz, xy = h_xy / h_yy, xz = h_xz / h_zz,
    yz = h_yz / h_zz. 2D: [h_xx, h_yy, 1, h_xy / h_yy, 0, 0].
    """
    h = np.asarray(h, dtype=np.float64)
    d = h.shape[0]
    if h.shape not in ((2, 2), (3, 3)):
        raise ValueError(f"h: expected a 2x2 or 3x3 matrix, got shape {h.shape}")
    lower = np.abs(np.tril(h, -1)).max()
    if lower > 1e-12 * np.abs(h).max():
        raise ValueError(f"h is not upper triangular (largest entry below the diagonal {lower:g}): HOOMD's box "
                         "needs a1 along x and a2 in the xy plane")
    if np.any(np.diag(h) <= 0):
        raise ValueError("h has a diagonal entry <= 0")
    if d == 2:
        return [h[0, 0], h[1, 1], 1.0, h[0, 1] / h[1, 1], 0.0, 0.0]
    return [h[0, 0], h[1, 1], h[2, 2], h[0, 1] / h[1, 1], h[0, 2] / h[2, 2], h[1, 2] / h[2, 2]]


def _rows_of(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row indices of the particles with ids ``wanted``."""
    order = np.argsort(ids, kind="stable")
    pos = np.clip(np.searchsorted(ids[order], wanted), 0, max(len(ids) - 1, 0))
    rows = order[pos] if len(ids) else np.zeros(0, np.int64)
    if wanted.size and not np.array_equal(ids[rows], wanted):
        bad = wanted[ids[rows] != wanted][:5]
        raise ValueError(f"contact particle ids not among the frame's particle ids: {bad.tolist()}")
    return rows.astype(np.int64)


def gsd_frame(frame: dict, dim: int, index: int):
    """One ``gsd.hoomd.Frame`` of a snapshot frame (a dict of :func:`cdsim.io.snapshots.read_frame`).

    Particles keep the frame's row order (GSD particle k = row k; the cdsim id is ``log/particles/id``).
    ``position`` = run position - c, c = h (1/2, ..., 1/2) the cell centre (``log/cdsim/origin``, 3 components);
    the frame's positions are wrapped into the cell, so they lie in HOOMD's box [-1/2, 1/2)^d (reduced).
    ``diameter`` = 2 radius; ``velocity`` the fluctuating velocity; one type (``disk`` / ``sphere``).
    With masses: ``mass``, ``moment_inertia`` = (I, I, I) in 3D (I = 2/5 m r^2) and (0, 0, I) in 2D
    (I = m r^2 / 2: HOOMD rotates 2D particles about z only), ``angmom`` = the HOOMD quaternion
    P = 2 q x (0, I w) with q = (1, 0, 0, 0) (orientation not tracked), i.e. (0, 2 I w_x, 2 I w_y, 2 I w_z).
    Contacts are bonds of type ``contact`` between the rows of particle_i and particle_j. Logged, in
    float64 / int64: ``particles/id``, ``particles/angular_velocity`` (N, 3), ``bonds/normal_force``,
    ``bonds/tangential_force``, ``bonds/particle_i``, ``bonds/particle_j`` (3D: ``bonds/normal``),
    ``cdsim/time``, ``cdsim/stage``, ``cdsim/frame`` (the index in the run's series), ``cdsim/h`` (d, d),
    ``cdsim/hdot`` (when the frame has it), ``cdsim/origin``. The schema stores positions, velocities,
    diameters, masses and the box in float32.
    """
    import gsd.hoomd

    h = np.asarray(frame["h"], np.float64)
    box = gsd_box(h)
    centre = _pad3((h @ np.full(dim, 0.5))[None, :])[0]
    pos = _pad3(frame["position"]) - centre
    radius = np.asarray(frame["radius"], np.float64)
    ids = np.asarray(frame["id"], np.int64)
    omega = _omega3(frame, dim)
    n = len(radius)

    g = gsd.hoomd.Frame()
    g.configuration.step = int(frame["step"])
    g.configuration.dimensions = dim
    g.configuration.box = box
    p = g.particles
    p.N = n
    p.types = ["disk" if dim == 2 else "sphere"]
    p.typeid = np.zeros(n, np.uint32)
    p.position = pos
    p.diameter = 2.0 * radius
    p.velocity = _pad3(frame["velocity"])
    if "mass" in frame:
        mass = np.asarray(frame["mass"], np.float64)
        inertia = (0.5 if dim == 2 else 0.4) * mass * radius ** 2
        p.mass = mass
        p.moment_inertia = np.column_stack([inertia] * 3) if dim == 3 else \
            np.column_stack([np.zeros(n), np.zeros(n), inertia])
        angmom = np.zeros((n, 4))
        angmom[:, 1:] = 2.0 * inertia[:, None] * omega
        p.angmom = angmom

    pi = np.asarray(frame["particle_i"], np.int64)
    pj = np.asarray(frame["particle_j"], np.int64)
    nc = len(pi)
    b = g.bonds
    b.N = nc
    b.types = ["contact"]
    b.typeid = np.zeros(nc, np.uint32)
    b.group = np.column_stack([_rows_of(ids, pi), _rows_of(ids, pj)]).astype(np.uint32).reshape(nc, 2)

    log = {
        "particles/id": ids,
        "particles/angular_velocity": omega,
        "bonds/normal_force": np.asarray(frame["normal_force"], np.float64).reshape(nc),
        "bonds/tangential_force": np.asarray(frame["tangential_force"], np.float64).reshape(
            (nc,) if dim == 2 else (nc, 3)),
        "bonds/particle_i": pi,
        "bonds/particle_j": pj,
        "cdsim/time": np.array([float(frame["time"])]),
        "cdsim/stage": np.array([int(frame["stage"])], np.int64),
        "cdsim/frame": np.array([int(index)], np.int64),
        "cdsim/h": h,
        "cdsim/origin": centre,
    }
    if dim == 3:
        log["bonds/normal"] = np.asarray(frame["normal"], np.float64).reshape(nc, 3)
    if "hdot" in frame:
        log["cdsim/hdot"] = np.asarray(frame["hdot"], np.float64)
    g.log = log
    return g


# --------------------------------------------------------------------------- writing


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + _TMP)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _frame_file(kind: str, k: int, ext: str) -> str:
    return f"{kind}_{k:06d}.{ext}"


def pvd_text(entries: Iterable[tuple[float, str]]) -> str:
    """A ParaView .pvd collection: one DataSet per (time, relative file name)."""
    rows = "".join(f'    <DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(name)}/>\n'
                   for t, name in entries)
    return ('<?xml version="1.0"?>\n'
            '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
            "  <Collection>\n" + rows + "  </Collection>\n</VTKFile>\n")


def series_text(entries: Iterable[tuple[float, str]]) -> str:
    """A ParaView .series file (JSON): the time index ParaView reads for legacy .vtk files."""
    rows = ",\n".join(f"    {json.dumps({'name': name, 'time': float(t)})}" for t, name in entries)
    return '{\n  "file-series-version": "1.0",\n  "files": [\n' + rows + "\n  ]\n}\n"


def _planned_files(fmt: str, frames: Sequence[int]) -> list[str]:
    if fmt == "gsd":
        return [GSD_NAME, FRAMES_CSV]
    if fmt in PACKING_EXT:
        return [_frame_file("particles", k, PACKING_EXT[fmt]) for k in frames] + [FRAMES_CSV]
    index_ext = "pvd" if fmt == "vtu" else "vtk.series"
    names = [_frame_file(kind, k, fmt) for k in frames for kind in KINDS]
    return names + [f"{kind}.{index_ext}" for kind in KINDS] + [FRAMES_CSV]


def write_packing_frame(fr: dict, dim: int, fmt: str, path: Path) -> None:
    """One frame as a packing file that ``particles.from`` reads (extended XYZ or LAMMPS data, sphere style):
    positions, radii, the fluctuating velocities and spins (what the state holds), ids, the cell h; LAMMPS data
    also the grain masses (as densities). The contacts are not written (a state file keeps them)."""
    from cdsim.io.packing_formats import write_extxyz, write_lammps_data

    omega = fr["angular_velocity"]
    args = (fr["position"][:, :dim], fr["radius"], fr["h"], fr["velocity"][:, :dim], omega, fr["id"])
    if fmt == "xyz":
        write_extxyz(*args, path=path)
    else:
        mass = fr.get("mass")
        if mass is None:
            raise ExportError("--format", f"{fmt}: the run's frames carry no grain masses (needed for the density "
                                          "column of LAMMPS' sphere style)")
        write_lammps_data(*args, path=path, mass=mass)


def _check_run(run_dir: Path) -> dict:
    if not run_dir.exists():
        raise ExportError("RUN", f"{run_dir}: no such run folder")
    if not run_dir.is_dir():
        raise ExportError("RUN", f"{run_dir} is not a folder (give the run folder, not a file in it)")
    master = run_dir / MASTER_NAME
    if not master.is_file():
        hint = " (snapshots.d/ exists but snapshots.h5 is missing)" if (run_dir / FRAMES_DIR).is_dir() else ""
        raise ExportError("RUN", f"{run_dir} is not a cdsim run folder with snapshots: no {MASTER_NAME}{hint}")
    try:
        listed = _read_master(master)
    except (OSError, KeyError, ValueError) as e:
        raise ExportError("RUN", f"{master} is unreadable: {e}") from None
    if not listed["paths"]:
        raise ExportError("RUN", f"{run_dir} has no snapshot frames yet")
    return listed


def export_run(run_dir: str | Path, out_dir: str | Path, fmt: str, frames: str = "all", overwrite: bool = False,
               progress: Callable[[int, int], None] | None = None) -> ExportResult:
    """Write the selected frames of a run folder in format ``fmt`` (vtu, vtk, gsd, xyz or lammps-data, any case)
    into ``out_dir``.

    ``frames``: see :func:`parse_frames`. Existing files of the names this export writes are refused
    (:class:`ExportError` on ``-o``) unless ``overwrite``; other files in ``out_dir`` are left alone. Every file
    is written under a temporary name and renamed into place. Frames are read and written one at a time.
    ``progress(done, total)`` is called after each frame. Raises :class:`ExportError` for bad input.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    fmt_l = str(fmt).strip().lower()
    if fmt_l not in FORMATS:
        raise ExportError("--format", f"unknown format {fmt!r}: choose one of {', '.join(FORMATS)}")
    listed = _check_run(run_dir)
    dim = listed["dim"]
    selected = parse_frames(frames, len(listed["paths"]))
    if fmt_l == "gsd":
        try:
            import gsd.hoomd  # noqa: F401
        except ImportError:
            raise ExportError("--format", f"gsd export needs the gsd package: {GSD_INSTALL}") from None
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError("-o", f"{out_dir} exists and is not a folder")
    planned = _planned_files(fmt_l, selected)
    if not overwrite and out_dir.is_dir():
        clash = [name for name in planned if (out_dir / name).exists()]
        if clash:
            more = f" (and {len(clash) - 1} more of the files to write)" if len(clash) > 1 else ""
            raise ExportError("-o", f"{out_dir / clash[0]} exists{more}: choose another folder or pass --overwrite")
    out_dir.mkdir(parents=True, exist_ok=True)

    result = ExportResult(fmt_l, out_dir, selected)
    rows = []
    index: dict[str, list[tuple[float, str]]] = {kind: [] for kind in KINDS}
    trajectory = None
    gsd_tmp = out_dir / (GSD_NAME + _TMP)
    try:
        if fmt_l == "gsd":
            import gsd.hoomd

            trajectory = gsd.hoomd.open(str(gsd_tmp), "w")
        for done, k in enumerate(selected, start=1):
            fr = read_frame(run_dir / listed["paths"][k], dim)
            rows.append((k, fr["step"], fr["time"], fr["stage"], len(fr["radius"]), len(fr["normal_force"])))
            if trajectory is not None:
                trajectory.append(gsd_frame(fr, dim, k))
            elif fmt_l in PACKING_EXT:
                name = _frame_file("particles", k, PACKING_EXT[fmt_l])
                tmp = out_dir / (name + _TMP)
                write_packing_frame(fr, dim, fmt_l, tmp)
                os.replace(tmp, out_dir / name)
                result.files.append(out_dir / name)
            else:
                import meshio

                for kind, mesh in vtk_meshes(fr, dim).items():
                    name = _frame_file(kind, k, fmt_l)
                    tmp = out_dir / (name + _TMP)
                    meshio.write(tmp, mesh, file_format=fmt_l, binary=True)
                    os.replace(tmp, out_dir / name)
                    result.files.append(out_dir / name)
                    index[kind].append((fr["time"], name))
            if progress is not None:
                progress(done, len(selected))
        if trajectory is not None:
            trajectory.close()
            trajectory = None
            os.replace(gsd_tmp, out_dir / GSD_NAME)
            result.files.append(out_dir / GSD_NAME)
    finally:
        if trajectory is not None:  # an error while writing: leave no half-written trajectory behind
            trajectory.close()
        if gsd_tmp.exists():
            gsd_tmp.unlink()
    if fmt_l in ("vtu", "vtk"):
        for kind in KINDS:
            if fmt_l == "vtu":
                name, text = f"{kind}.pvd", pvd_text(index[kind])
            else:
                name, text = f"{kind}.vtk.series", series_text(index[kind])
            _write_text(out_dir / name, text)
            result.files.append(out_dir / name)
    tmp = out_dir / (FRAMES_CSV + _TMP)
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["frame", "step", "time", "stage", "n_particles", "n_contacts"])
        for k, step, t, stage, n, nc in rows:
            w.writerow([k, step, repr(float(t)), stage, n, nc])
    os.replace(tmp, out_dir / FRAMES_CSV)
    result.files.append(out_dir / FRAMES_CSV)
    return result

