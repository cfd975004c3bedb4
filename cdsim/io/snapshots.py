"""Crash-safe snapshot time series of a run: HDF5 frame files plus an XDMF 3 index for ParaView.

Layout of the snapshot files in a run folder (a user-facing contract; ``FORMAT_VERSION`` = 1)::

    <run_dir>/
      snapshots.xdmf            XDMF 3 index over all frames: open THIS in ParaView
      snapshots.h5              small master file: one external link per frame + per-frame scalars
      snapshots.d/
        frame_000000.h5         one self-contained HDF5 file per frame (k = 0, 1, 2, ...)
        frame_000001.h5
        ...

``snapshots.d/frame_<k:06d>.h5`` (frame k of the series, written once and never modified)

- root attributes: ``format`` = "cdsim-snapshot-frame", ``format_version``, ``dim`` (d = 2 or 3),
  ``step`` (int), ``time`` (float), ``stage`` (int, as given by the run loop),
  ``n_particles`` (N), ``n_contacts`` (nc).
- ``/particles``: ``position`` (N, 3) real-space centres (z = 0 in 2D; ParaView wants 3
  components), ``radius`` (N,), ``velocity`` (N, 3) (fluctuating velocity as given to the
  writer; z = 0 in 2D), ``angular_velocity`` (N, 3) (``(0, 0, w)`` in 2D: only the z component
  is kept), ``id`` (N,) int64, ``mass`` (N,) when given [kg; kg/m in 2D], ``connectivity`` (N, 1)
  int64 = 0..N-1 (the Polyvertex topology of the XDMF grid). The particles are points with
  ``radius`` as point data: ParaView's Glyph filter with a Sphere of radius 0.5, scale array
  ``radius`` and scale factor 2 draws every grain at its true size, disks and spheres alike.
- ``/contacts``: ``points`` (2 nc, 3), the two end points of each contact line interleaved
  (row 2c = centre of particle i, row 2c+1 = centre of i + branch vector, i.e. the centre of
  j's periodic image: a contact across the boundary is a short segment sticking out of the cell),
  ``connectivity`` (nc, 2) int64 = [[0, 1], [2, 3], ...], ``normal_force`` (nc,),
  ``tangential_force`` (nc,) in 2D / (nc, 3) in 3D, ``particle_i``, ``particle_j`` (nc,) int64
  particle ids; 3D only: ``normal`` (nc, 3), the unit contact normal n (for glyphing: arrows
  along n, or along ``normal_force * normal``). nc may be 0 (all datasets then have a zero-length
  first axis). Forces are those that i exerts on j [N; per unit thickness in 2D], averaged over
  the step: normal along n = (b - a)/|b - a| (repulsive > 0; a zero-length segment gets n = 0);
  tangential: 2D the scalar component along t = (-n_y, n_x), 3D the tangential force vector
  itself in world coordinates (x, y, z; perpendicular to n), so that the total force is
  ``normal_force * n + tangential_force`` in 3D. cdsim runs store the force-bearing contacts
  (normal_force > 0) only.
- ``/cell``: ``points`` (2^d, 3) the cell corners (z = 0 in 2D), ordered in Gray code so that
  they are 0, a1, a1 + a2, a2 in 2D and 0, a1, a1 + a2, a2, a2 + a3, a1 + a2 + a3, a1 + a3, a3
  in 3D (the parallelepiped spanned by the columns of h); ``connectivity`` (d 2^(d-1), 2) int64,
  the cell edges (4 in 2D, 12 in 3D); ``h`` (d, d) the cell matrix whose COLUMNS are the basis
  vectors a_1..a_d; ``hdot`` (d, d) its velocity (when given; cdsim runs always do): the affine
  velocity of a point r is hdot h^-1 r.
- ``/walls`` (cases with ``[walls]`` only): ``position`` (2,) the bottom and top planes along the bounded axis (y in
  2D, z in 3D); ``points`` and ``connectivity``: each plane drawn over one cell period, a line (2 points) in 2D,
  a quadrilateral (4 points) in 3D. ``/particles/wall`` (N,) int64: -1 for a mobile grain, 0 or 1 for a grain
  glued to the bottom or top wall (rough walls). Contacts with a flat wall are contact lines from the grain
  centre to its foot on the plane, with ``particle_j`` = -1 (bottom) or -2 (top); contacts with a glued grain
  are ordinary grain-grain lines.
- All floats are float64, all integers int64.

``snapshots.h5`` (the master)

- ``/frames/<k:06d>``: HDF5 external link to ``/`` of ``snapshots.d/frame_<k:06d>.h5`` (path
  relative to the master's folder), so ``h5py.File("snapshots.h5")["frames/000003/particles/position"]``
  reads frame 3.
- ``/step`` (int64), ``/time`` (float64), ``/stage`` (int64), ``/n_particles``, ``/n_contacts``
  (int64): one entry per frame, in frame order.
- root attributes ``format`` = "cdsim-snapshots", ``format_version``, ``dim``, ``frames``.

``snapshots.xdmf`` (the ParaView index)

One Temporal collection; each frame is a Spatial collection of three Uniform grids, in this
order: ``particles`` (Polyvertex, GeometryType XYZ; point data ``radius``, ``velocity``,
``angular_velocity``, ``id``, ``mass``), ``contacts`` (Polyline with ``NodesPerElement="2"``; cell data
``normal_force``, ``tangential_force`` (Scalar in 2D, Vector in 3D), ``particle_i``, ``particle_j``,
and in 3D ``normal`` (Vector)) and ``cell`` (its edges as Polyline with
``NodesPerElement="2"``; the matrix ``h`` as a Grid-centred attribute, which ParaView shows as
field data ``h`` of d tuples of d components, tuple r = row r of h). Each grid carries its own
``<Time>``. Every array is its own HDF5 dataset (no HyperSlab), every DataItem states
``DataType`` and ``Precision``, and the HDF5 paths are relative to the .xdmf's folder, so a copied
run folder still opens. ParaView names the blocks differently per reader: select them by index
(0 particles, 1 contacts, 2 cell).

A frame without contacts (nc = 0) is shown in the .xdmf as ONE zero-length placeholder line at
the origin with ``normal_force`` = ``tangential_force`` = 0 (and ``normal`` = 0 in 3D) and
``particle_i`` = ``particle_j`` = -1 (inline data, marked by an XML comment); the frame file keeps
the true nc = 0. ParaView 5.11 cannot take an empty contacts grid: its Xdmf3 readers then drop
the block's cell arrays, its XDMFReader drops the whole block (shifting the block indices) and
empty inline data crash them. So in ParaView, count contacts with ``particle_i >= 0`` (e.g. a
Threshold); from HDF5 (h5py, ``read_snapshots``) nc is exact.

Crash safety: every file is written under a temporary name (``<name>.tmp``), fsync'ed, and moved
into place with ``os.replace`` (atomic on POSIX): on ``write()`` the frame file first, then the
master, then the .xdmf; when frames are dropped (new series, resume) the .xdmf first, then the
master, then the unlisted files are deleted. A crash at any moment therefore leaves both indexes
complete and readable, every frame they list on disk, and the .xdmf's frames a prefix of the
master's (after a crash inside ``write()``: equal, or one fewer); at worst a frame or temp file
that no index lists, which the next writer on that folder deletes. ParaView can open a running or
crashed run. The master is the reference for resuming. One writer per run folder at a time (there
is no lock).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

__all__ = ["SnapshotWriter", "read_snapshots", "read_frame", "FORMAT_VERSION"]

FORMAT_VERSION = 1
MASTER_NAME = "snapshots.h5"
XDMF_NAME = "snapshots.xdmf"
FRAMES_DIR = "snapshots.d"
_FRAME_FORMAT = "cdsim-snapshot-frame"
_MASTER_FORMAT = "cdsim-snapshots"
_TMP_SUFFIX = ".tmp"
_FRAME_FILE_RE = re.compile(r"^frame_\d{6,}\.h5$")
_FRAME_TMP_RE = re.compile(r"^frame_\d{6,}\.h5\.tmp$")


def _frame_name(index: int) -> str:
    return f"frame_{index:06d}.h5"


def _frame_relpath(index: int) -> str:
    """Path of frame ``index`` relative to the run folder (as written in both indexes)."""
    return f"{FRAMES_DIR}/{_frame_name(index)}"


@dataclass(frozen=True)
class _Frame:
    """What the indexes need to know about one frame (no arrays)."""

    index: int
    step: int
    time: float
    stage: int
    n_particles: int
    n_contacts: int
    n_corners: int
    n_edges: int
    has_mass: bool = False
    has_hdot: bool = False
    n_wall_points: int = 0      # cases with [walls]: points of /walls (0: no walls in the frame)


class _FrameTable:
    """The frames of the series as numpy columns (about 60 bytes per frame, no per-frame Python objects),
    so that a writer's memory stays flat over series of 10^5 frames. Indexing gives a :class:`_Frame`."""

    _COLUMNS = (("step", np.int64), ("time", np.float64), ("stage", np.int64), ("n_particles", np.int64),
                ("n_contacts", np.int64), ("n_corners", np.int64), ("n_edges", np.int64),
                ("has_mass", np.bool_), ("has_hdot", np.bool_), ("n_wall_points", np.int64))

    def __init__(self, frames: Iterable[_Frame] = ()):
        self._n = 0
        self._cols = {name: np.zeros(16, dtype) for name, dtype in self._COLUMNS}
        for fr in frames:
            self.append(fr)

    def __len__(self) -> int:
        return self._n

    def append(self, fr: _Frame) -> None:
        if fr.index != self._n:
            raise ValueError(f"frame index {fr.index} does not follow {self._n - 1}")
        cap = len(self._cols["step"])
        if self._n == cap:
            for name, col in self._cols.items():
                grown = np.zeros(2 * cap, col.dtype)
                grown[:cap] = col
                self._cols[name] = grown
        for name, _ in self._COLUMNS:
            self._cols[name][self._n] = getattr(fr, name)
        self._n += 1

    def truncate(self, n: int) -> None:
        self._n = min(self._n, int(n))

    def column(self, name: str) -> np.ndarray:
        return self._cols[name][: self._n]

    def __getitem__(self, k: int) -> _Frame:
        if k < 0:
            k += self._n
        if not 0 <= k < self._n:
            raise IndexError(k)
        return _Frame(k, *(self._cols[name][k].item() for name, _ in self._COLUMNS))

    def __iter__(self):
        return (self[k] for k in range(self._n))


# --------------------------------------------------------------------------- file helpers


def _fsync_path(path: Path) -> None:
    """fsync a closed file (or a directory) by path so that its data survive a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _commit(tmp: Path, final: Path) -> None:
    """Make the finished temp file ``tmp`` durable and atomically move it to ``final``."""
    _fsync_path(tmp)
    os.replace(tmp, final)
    _fsync_path(final.parent)


def _copy_bytes(src, dst, nbytes: int) -> None:
    """Copy the first ``nbytes`` of the open binary file ``src`` to ``dst`` (copy_file_range when the OS has
    it, else 1 MiB chunks)."""
    src.seek(0)
    dst.flush()
    left = nbytes
    if hasattr(os, "copy_file_range"):
        try:
            off_in, off_out = 0, dst.tell()
            while left > 0:
                n = os.copy_file_range(src.fileno(), dst.fileno(), left, off_in, off_out)
                if n == 0:
                    break
                off_in += n
                off_out += n
                left -= n
            dst.seek(off_out)
            if left == 0:
                return
            src.seek(off_in)
        except OSError:
            src.seek(nbytes - left)
            dst.seek(0, os.SEEK_END)
    while left > 0:
        chunk = src.read(min(left, 1 << 20))
        if not chunk:
            raise OSError("the file to copy is shorter than expected")
        dst.write(chunk)
        left -= len(chunk)


def _unlink_quietly(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


# --------------------------------------------------------------------------- validation


def _as_array(name: str, value, shape: tuple[int, ...], integer: bool = False) -> np.ndarray:
    """``value`` as a C-contiguous float64 (or int64) array of exactly ``shape``.

    An empty input (e.g. ``np.empty(0)`` for "no contacts") is reshaped to an empty ``shape``.
    Integer arrays must have an integer dtype (an empty float array is accepted).
    """
    a = np.asarray(value)
    if a.size == 0 and math.prod(shape) == 0:
        a = a.reshape(shape)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if integer:
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{name}: expected an integer array, got dtype {a.dtype}")
        return np.ascontiguousarray(a, dtype=np.int64)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) and a.size:
        raise ValueError(f"{name}: expected a real array, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _pad3(a: np.ndarray) -> np.ndarray:
    """(n, d) -> (n, 3) with zeros in the missing components (d <= 3)."""
    out = np.zeros((a.shape[0], 3), dtype=a.dtype)
    out[:, : a.shape[1]] = a
    return out


def _unit_rows(a: np.ndarray) -> np.ndarray:
    """(n, d) rows over their lengths, padded to (n, 3); a zero row stays zero."""
    length = np.linalg.norm(a, axis=1) if a.size else np.zeros(a.shape[0])
    return _pad3(a / np.where(length > 0, length, 1.0)[:, None])


def _cell_geometry(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (2^d, d) and edges (d 2^(d-1), 2) int64 of the cell spanned by the columns of ``h``.

    Corners are ordered by the Gray code (0, a1, a1+a2, a2 in 2D), so consecutive corners share
    an edge; an edge joins two corners that differ in one basis vector.
    """
    d = h.shape[0]
    gray = [i ^ (i >> 1) for i in range(2**d)]
    position_of = {g: k for k, g in enumerate(gray)}
    bits = np.array([[(g >> b) & 1 for b in range(d)] for g in gray], dtype=np.float64)  # (2^d, d)
    corners = bits @ h.T  # corner = sum_b bit_b a_b = h @ bits
    edges = [(k, position_of[g | (1 << b)]) for k, g in enumerate(gray) for b in range(d) if not (g >> b) & 1]
    return corners, np.array(edges, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------- XDMF text

_XDMF_HEAD = (
    '<?xml version="1.0" encoding="utf-8"?>\n'
    '<Xdmf Version="3.0">\n'
    "  <Domain>\n"
    '    <Grid Name="snapshots" GridType="Collection" CollectionType="Temporal">\n'
)
_XDMF_TAIL = "    </Grid>\n  </Domain>\n</Xdmf>\n"


def _data_item(dims: Iterable[int], integer: bool, ref: str, indent: str) -> str:
    kind = 'DataType="Int" Precision="8"' if integer else 'DataType="Float" Precision="8"'
    dim_text = " ".join(str(int(n)) for n in dims)
    return f'{indent}<DataItem Dimensions="{dim_text}" {kind} Format="HDF">{ref}</DataItem>\n'


def _attribute(name: str, kind: str, center: str, dims, integer: bool, ref: str, indent: str) -> str:
    return (
        f'{indent}<Attribute Name="{name}" AttributeType="{kind}" Center="{center}">\n'
        + _data_item(dims, integer, ref, indent + "  ")
        + f"{indent}</Attribute>\n"
    )


def _contacts_xml(f: str, nc: int, tangential: tuple[str, tuple[int, ...]], indent: str, dim: int = 2) -> str:
    """Topology, geometry and cell data of a contacts grid with nc >= 1 lines (3D: and ``normal``)."""
    return "".join(
        [
            f'{indent}<Topology TopologyType="Polyline" NumberOfElements="{nc}" NodesPerElement="2">\n',
            _data_item((nc, 2), True, f"{f}:/contacts/connectivity", indent + "  "),
            f"{indent}</Topology>\n",
            f'{indent}<Geometry GeometryType="XYZ">\n',
            _data_item((2 * nc, 3), False, f"{f}:/contacts/points", indent + "  "),
            f"{indent}</Geometry>\n",
            _attribute("normal_force", "Scalar", "Cell", (nc,), False, f"{f}:/contacts/normal_force", indent),
            _attribute(
                "tangential_force",
                tangential[0],
                "Cell",
                tangential[1],
                False,
                f"{f}:/contacts/tangential_force",
                indent,
            ),
            _attribute("particle_i", "Scalar", "Cell", (nc,), True, f"{f}:/contacts/particle_i", indent),
            _attribute("particle_j", "Scalar", "Cell", (nc,), True, f"{f}:/contacts/particle_j", indent),
            _attribute("normal", "Vector", "Cell", (nc, 3), False, f"{f}:/contacts/normal", indent) if dim == 3 else "",
        ]
    )


def _placeholder_contact_xml(dim: int, indent: str) -> str:
    """A contacts grid body for a frame without contacts: ONE zero-length line at the origin.

    Why: with zero cells, ParaView 5.11's Xdmf3 readers drop every cell array of the block (so
    the array set changes from frame to frame), its XDMFReader reports "Error in Update() of
    Topology" and drops the whole block (the block indices shift), and zero-size inline data
    crash the readers (abort / segfault). A single line of length 0 with zero forces and particle
    ids -1 keeps the block and its arrays in every reader and draws nothing. The data are inline
    (Format="XML") so that the frame file keeps the true nc = 0.
    """
    i2 = indent + "  "

    def inline(name: str, kind: str, dims: str, integer: bool, values: str) -> str:
        number = 'DataType="Int" Precision="8"' if integer else 'DataType="Float" Precision="8"'
        return (
            f'{indent}<Attribute Name="{name}" AttributeType="{kind}" Center="Cell">\n'
            f'{i2}<DataItem Dimensions="{dims}" {number} Format="XML">{values}</DataItem>\n'
            f"{indent}</Attribute>\n"
        )

    tangential = ("Scalar", "1", "0") if dim == 2 else ("Vector", "1 3", "0 0 0")
    return "".join(
        [
            f"{indent}<!-- no contacts in this frame: one zero-length placeholder line (forces 0, "
            "particle_i = particle_j = -1) keeps the block and its arrays in ParaView -->\n",
            f'{indent}<Topology TopologyType="Polyline" NumberOfElements="1" NodesPerElement="2">\n',
            f'{i2}<DataItem Dimensions="1 2" DataType="Int" Precision="8" Format="XML">0 1</DataItem>\n',
            f"{indent}</Topology>\n",
            f'{indent}<Geometry GeometryType="XYZ">\n',
            f'{i2}<DataItem Dimensions="2 3" DataType="Float" Precision="8" Format="XML">'
            "0 0 0 0 0 0</DataItem>\n",
            f"{indent}</Geometry>\n",
            inline("normal_force", "Scalar", "1", False, "0"),
            inline("tangential_force", tangential[0], tangential[1], False, tangential[2]),
            inline("particle_i", "Scalar", "1", True, "-1"),
            inline("particle_j", "Scalar", "1", True, "-1"),
            inline("normal", "Vector", "1 3", False, "0 0 0") if dim == 3 else "",
        ]
    )


def _frame_xml(frame: _Frame, dim: int) -> str:
    """The Spatial collection of one frame, as it appears inside the Temporal collection."""
    f = _frame_relpath(frame.index)
    t = repr(float(frame.time))
    n, nc = frame.n_particles, frame.n_contacts
    i3, i4, i5 = " " * 6, " " * 8, " " * 10
    tangential = ("Scalar", (nc,)) if dim == 2 else ("Vector", (nc, 3))
    parts = [
        f'{i3}<Grid Name="frame_{frame.index:06d}" GridType="Collection" CollectionType="Spatial">\n',
        f'{i4}<Time Value="{t}"/>\n',
        # particles
        f'{i4}<Grid Name="particles" GridType="Uniform">\n',
        f'{i5}<Time Value="{t}"/>\n',
        f'{i5}<Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">\n',
        _data_item((n, 1), True, f"{f}:/particles/connectivity", i5 + "  "),
        f"{i5}</Topology>\n",
        f'{i5}<Geometry GeometryType="XYZ">\n',
        _data_item((n, 3), False, f"{f}:/particles/position", i5 + "  "),
        f"{i5}</Geometry>\n",
        _attribute("radius", "Scalar", "Node", (n,), False, f"{f}:/particles/radius", i5),
        _attribute("velocity", "Vector", "Node", (n, 3), False, f"{f}:/particles/velocity", i5),
        _attribute(
            "angular_velocity", "Vector", "Node", (n, 3), False, f"{f}:/particles/angular_velocity", i5
        ),
        _attribute("id", "Scalar", "Node", (n,), True, f"{f}:/particles/id", i5),
        _attribute("mass", "Scalar", "Node", (n,), False, f"{f}:/particles/mass", i5) if frame.has_mass else "",
        _attribute("wall", "Scalar", "Node", (n,), True, f"{f}:/particles/wall", i5) if frame.n_wall_points else "",
        f"{i4}</Grid>\n",
        # contacts
        f'{i4}<Grid Name="contacts" GridType="Uniform">\n',
        f'{i5}<Time Value="{t}"/>\n',
        _contacts_xml(f, nc, tangential, i5, dim) if nc else _placeholder_contact_xml(dim, i5),
        f"{i4}</Grid>\n",
        # cell
        f'{i4}<Grid Name="cell" GridType="Uniform">\n',
        f'{i5}<Time Value="{t}"/>\n',
        f'{i5}<Topology TopologyType="Polyline" NumberOfElements="{frame.n_edges}" NodesPerElement="2">\n',
        _data_item((frame.n_edges, 2), True, f"{f}:/cell/connectivity", i5 + "  "),
        f"{i5}</Topology>\n",
        f'{i5}<Geometry GeometryType="XYZ">\n',
        _data_item((frame.n_corners, 3), False, f"{f}:/cell/points", i5 + "  "),
        f"{i5}</Geometry>\n",
        _attribute("h", "Matrix", "Grid", (dim, dim), False, f"{f}:/cell/h", i5),
        _attribute("hdot", "Matrix", "Grid", (dim, dim), False, f"{f}:/cell/hdot", i5) if frame.has_hdot else "",
        f"{i4}</Grid>\n",
        _walls_xml(f, frame.n_wall_points, dim, t, i4) if frame.n_wall_points else "",
        f"{i3}</Grid>\n",
    ]
    return "".join(parts)


def _walls_xml(f: str, npts: int, dim: int, t: str, indent: str) -> str:
    """The walls grid: two lines (2D) or two quadrilaterals (3D) over one cell period."""
    i5 = indent + "  "
    per = npts // 2
    kind = "Polyline" if dim == 2 else "Quadrilateral"
    return "".join([
        f'{indent}<Grid Name="walls" GridType="Uniform">\n',
        f'{i5}<Time Value="{t}"/>\n',
        f'{i5}<Topology TopologyType="{kind}" NumberOfElements="2" NodesPerElement="{per}">\n',
        _data_item((2, per), True, f"{f}:/walls/connectivity", i5 + "  "),
        f"{i5}</Topology>\n",
        f'{i5}<Geometry GeometryType="XYZ">\n',
        _data_item((npts, 3), False, f"{f}:/walls/points", i5 + "  "),
        f"{i5}</Geometry>\n",
        f"{indent}</Grid>\n",
    ])


def wall_geometry(h: np.ndarray, position) -> tuple[np.ndarray, np.ndarray]:
    """(points (2 2^(d-1), d), connectivity (2, 2^(d-1))) of the two wall planes over one period of the cell's
    periodic axes (2D: x from 0 to a_1; 3D: the parallelogram 0, a_1, a_1 + a_2, a_2), at the bounded axis's
    positions ``position`` (2,)."""
    d = h.shape[0]
    a = d - 1
    if d == 2:
        base = np.array([[0.0, 0.0], [h[0, 0], 0.0]])
    else:
        a1, a2 = h[:, 0].copy(), h[:, 1].copy()
        base = np.array([np.zeros(3), a1, a1 + a2, a2])
        base[:, a] = 0.0
    pts = []
    for w in range(2):
        p = base.copy()
        p[:, a] = position[w]
        pts.append(p)
    per = base.shape[0]
    return np.concatenate(pts), np.arange(2 * per, dtype=np.int64).reshape(2, per)


# --------------------------------------------------------------------------- writer


class SnapshotWriter:
    """Writes the snapshot series of one run folder (layout: see the module docstring).

    Parameters
    ----------
    run_dir
        Existing run folder; ``snapshots.h5``, ``snapshots.xdmf`` and ``snapshots.d/`` are created
        in it.
    dim
        Space dimension d (2: disks, 3: spheres).
    resume_after_step
        ``None``: start a new series (existing snapshot files in ``run_dir`` are replaced).
        ``K``: reopen the existing series, drop every frame with ``step > K`` (a crashed run may
        have written frames after its last checkpoint), keep the others and continue numbering
        after them. Raises ``FileNotFoundError`` when there is no series to resume.

    Every ``write()`` leaves complete, durable files on disk (module docstring, "Crash safety").
    ``frames`` is the number of frames in the series.
    """

    def __init__(self, run_dir: str | Path, dim: int, resume_after_step: int | None = None):
        self.run_dir = Path(run_dir)
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        self.dim = int(dim)
        if not self.run_dir.is_dir():
            raise FileNotFoundError(f"run folder {self.run_dir} does not exist")
        self.master_path = self.run_dir / MASTER_NAME
        self.xdmf_path = self.run_dir / XDMF_NAME
        self.frames_dir = self.run_dir / FRAMES_DIR
        self._closed = False
        if resume_after_step is None:
            self.frames_dir.mkdir(exist_ok=True)
            self._frames = _FrameTable()
        else:
            self._frames = _FrameTable(self._reopen(int(resume_after_step)))
        # Indexes first, then delete what they no longer list: a crash in between leaves only orphans.
        self._write_indexes(shrinking=True)
        self._remove_unlisted_files()

    # -- public API ----------------------------------------------------------------------

    @property
    def frames(self) -> int:
        """Number of frames in the series."""
        return len(self._frames)

    def write(
        self,
        *,
        step: int,
        time: float,
        stage: int,
        positions,
        radius,
        velocity,
        angular_velocity,
        ids,
        contact_a,
        contact_b,
        normal_force,
        tangential_force,
        particle_i,
        particle_j,
        h,
        mass=None,
        hdot=None,
        walls=None,
    ) -> None:
        """Append one frame and rewrite both indexes atomically.

        Shapes (float64 unless said; N particles, nc contacts, nc may be 0, d = ``dim``):
        ``positions`` (N, d) real-space centres; ``radius`` (N,); ``velocity`` (N, d);
        ``angular_velocity`` (N, 3) (in 2D only its z component is written; (N,), the rotation about z,
        is accepted too); ``ids`` (N,) int; ``contact_a``, ``contact_b`` (nc, d): the two end points of
        each contact line (centre of i, and centre of i + branch vector = centre of j's periodic image);
        ``normal_force`` (nc,); ``tangential_force`` (nc,) in 2D (component along t = (-n_y, n_x)) or
        (nc, 3) in 3D (the tangential force vector in world coordinates); ``particle_i``, ``particle_j``
        (nc,) int ids; ``h`` (d, d) cell matrix, columns = basis vectors; optional ``mass`` (N,) and
        ``hdot`` (d, d) cell velocity (written when given); ``walls`` (cases with walls): a dict with
        ``position`` (2,) the planes along the bounded axis and ``wall`` (N,) int (-1 mobile, 0 / 1 glued to
        the bottom / top wall). ``step`` must increase from frame to frame.
        In 3D the frame also gets the contacts' unit normals, computed from the segments.
        """
        if self._closed:
            raise ValueError("write() on a closed SnapshotWriter")
        d = self.dim
        step = int(step)
        time = float(time)
        stage = int(stage)
        if self._frames and step <= self._frames[-1].step:
            raise ValueError(f"step {step} does not follow the last written step {self._frames[-1].step}")
        pos = np.asarray(positions)
        if pos.ndim != 2:
            raise ValueError(f"positions: expected shape (N, {d}), got {pos.shape}")
        n = pos.shape[0]
        if n == 0:
            raise ValueError("a snapshot needs at least one particle (ParaView cannot read an empty grid)")
        pos = _as_array("positions", pos, (n, d))
        rad = _as_array("radius", radius, (n,))
        vel = _as_array("velocity", velocity, (n, d))
        if d == 2:
            omega = np.zeros((n, 3))
            w = np.asarray(angular_velocity)
            # (N, 3) with only z used (the solver's fixed-rank layout) or (N,): the file keeps (0, 0, w_z)
            omega[:, 2] = _as_array("angular_velocity", w, (n, 3))[:, 2] if w.ndim == 2 else \
                _as_array("angular_velocity", w, (n,))
        else:
            omega = _as_array("angular_velocity", angular_velocity, (n, 3))
        pid = _as_array("ids", ids, (n,), integer=True)
        ca = np.asarray(contact_a)
        nc = ca.shape[0] if ca.ndim == 2 else (0 if ca.size == 0 else -1)
        if nc < 0:
            raise ValueError(f"contact_a: expected shape (nc, {d}), got {ca.shape}")
        ca = _as_array("contact_a", ca, (nc, d))
        cb = _as_array("contact_b", contact_b, (nc, d))
        fn = _as_array("normal_force", normal_force, (nc,))
        ft = _as_array("tangential_force", tangential_force, (nc,) if d == 2 else (nc, 3))
        ci = _as_array("particle_i", particle_i, (nc,), integer=True)
        cj = _as_array("particle_j", particle_j, (nc,), integer=True)
        hm = _as_array("h", h, (d, d))
        ms = None if mass is None else _as_array("mass", mass, (n,))
        hd = None if hdot is None else _as_array("hdot", hdot, (d, d))
        corners, edges = _cell_geometry(hm)

        index = len(self._frames)
        final = self.frames_dir / _frame_name(index)
        tmp = final.with_name(final.name + _TMP_SUFFIX)
        with h5py.File(tmp, "w") as f:
            f.attrs.update(
                format=_FRAME_FORMAT,
                format_version=FORMAT_VERSION,
                dim=d,
                step=step,
                time=time,
                stage=stage,
                n_particles=n,
                n_contacts=nc,
            )
            g = f.create_group("particles")
            g["position"] = _pad3(pos)
            g["radius"] = rad
            g["velocity"] = _pad3(vel)
            g["angular_velocity"] = omega
            g["id"] = pid
            if ms is not None:
                g["mass"] = ms
            g["connectivity"] = np.arange(n, dtype=np.int64).reshape(n, 1)
            g = f.create_group("contacts")
            points = np.empty((2 * nc, 3))
            points[0::2] = _pad3(ca)
            points[1::2] = _pad3(cb)
            g["points"] = points
            g["connectivity"] = np.arange(2 * nc, dtype=np.int64).reshape(nc, 2)
            g["normal_force"] = fn
            g["tangential_force"] = ft
            g["particle_i"] = ci
            g["particle_j"] = cj
            if d == 3:
                g["normal"] = _unit_rows(cb - ca)
            g = f.create_group("cell")
            g["points"] = _pad3(corners)
            g["connectivity"] = edges
            g["h"] = hm
            if hd is not None:
                g["hdot"] = hd
            n_wall_points = 0
            if walls is not None:
                f["particles"]["wall"] = _as_array("walls['wall']", walls["wall"], (n,), integer=True)
                wpts, wcon = wall_geometry(hm, np.asarray(walls["position"], float))
                g = f.create_group("walls")
                g["position"] = np.asarray(walls["position"], float)
                g["points"] = _pad3(wpts)
                g["connectivity"] = wcon
                n_wall_points = wpts.shape[0]
        _commit(tmp, final)

        frame = _Frame(index, step, time, stage, n, nc, corners.shape[0], edges.shape[0], ms is not None,
                       hd is not None, n_wall_points)
        self._frames.append(frame)
        try:
            self._write_indexes()
        except BaseException:
            self._frames.truncate(index)  # the series on record stays the one on disk
            raise

    def flush(self) -> None:
        """Make sure everything written so far is on disk.

        ``write()`` already fsyncs and atomically replaces every file it touches, so this only
        re-syncs the folders; it exists so that callers can treat all writers alike.
        """
        if not self._closed:
            _fsync_path(self.frames_dir)
            _fsync_path(self.run_dir)

    def close(self) -> None:
        """Finish the series (idempotent). Nothing is left to write; further ``write()`` raises."""
        if not self._closed:
            self.flush()
            self._closed = True

    def __enter__(self) -> SnapshotWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SnapshotWriter({str(self.run_dir)!r}, dim={self.dim})  # {self.frames} frame(s)"

    # -- internals -----------------------------------------------------------------------

    def _reopen(self, last_step: int) -> list[_Frame]:
        """Frames of the existing series with ``step <= last_step``, read back from their files."""
        if not self.master_path.is_file():
            raise FileNotFoundError(f"cannot resume: no {MASTER_NAME} in {self.run_dir}")
        listed = _read_master(self.master_path)
        if listed["dim"] != self.dim:
            raise ValueError(f"cannot resume a {listed['dim']}D series with dim={self.dim}")
        frames = []
        for index, (relpath, step) in enumerate(zip(listed["paths"], listed["step"], strict=True)):
            if step > last_step:
                break  # steps increase along the series, so every later frame goes too
            if relpath != _frame_relpath(index):
                raise ValueError(f"{self.master_path}: frame {index} links to {relpath!r}")
            path = self.run_dir / relpath
            try:
                with h5py.File(path, "r") as f:
                    a = f.attrs
                    frames.append(
                        _Frame(
                            index,
                            int(a["step"]),
                            float(a["time"]),
                            int(a["stage"]),
                            int(a["n_particles"]),
                            int(a["n_contacts"]),
                            f["cell/points"].shape[0],
                            f["cell/connectivity"].shape[0],
                            "mass" in f["particles"],
                            "hdot" in f["cell"],
                            f["walls/points"].shape[0] if "walls" in f else 0,
                        )
                    )
            except (OSError, KeyError) as e:
                raise OSError(f"cannot resume: frame file {path} is unreadable ({e})") from e
        self.frames_dir.mkdir(exist_ok=True)
        return frames

    def _write_indexes(self, shrinking: bool = False) -> None:
        """Atomically rewrite both indexes so that they list exactly ``self._frames``.

        Invariant kept at every instant: the frames the .xdmf lists are a prefix of those the
        master lists, and every listed frame file exists. So when appending (the last frame is new),
        the master goes first; when dropping frames (``shrinking``: new series, resume), the .xdmf goes
        first.
        """
        if shrinking:
            self._write_xdmf(append=False)
            self._write_master(self._frames)
        else:
            self._write_master(self._frames)
            self._write_xdmf(append=True)

    def _write_master(self, frames: _FrameTable) -> None:
        tmp = self.master_path.with_name(MASTER_NAME + _TMP_SUFFIX)
        with h5py.File(tmp, "w") as f:
            f.attrs.update(
                format=_MASTER_FORMAT, format_version=FORMAT_VERSION, dim=self.dim, frames=len(frames)
            )
            group = f.create_group("frames")  # keep a reference: its id must stay open
            links = group.id.links
            for index in range(len(frames)):  # = group[name] = h5py.ExternalLink(path, "/"), 3x faster
                links.create_external(f"{index:06d}".encode(), _frame_relpath(index).encode(), b"/")
            for name in ("step", "time", "stage", "n_particles", "n_contacts"):
                f[name] = frames.column(name)
        _commit(tmp, self.master_path)

    def _write_xdmf(self, append: bool) -> None:
        """Rewrite the .xdmf (temp file, then atomic replace). ``append``: the on-disk file lists every frame
        but the last; it is copied (in the kernel where possible, not through Python memory) without its
        closing tags, and the last frame and the tags are added. Otherwise, or if the file does not end as
        this writer writes it, it is generated from the frame table, one frame at a time."""
        tmp = self.xdmf_path.with_name(XDMF_NAME + _TMP_SUFFIX)
        tail = _XDMF_TAIL.encode()
        with open(tmp, "wb") as f:
            prefix = self._xdmf_prefix_length(tail) if append and len(self._frames) else None
            if prefix is not None:
                with open(self.xdmf_path, "rb") as src:
                    _copy_bytes(src, f, prefix)
                f.write(_frame_xml(self._frames[-1], self.dim).encode())
            else:
                f.write(_XDMF_HEAD.encode())
                for fr in self._frames:
                    f.write(_frame_xml(fr, self.dim).encode())
            f.write(tail)
        _commit(tmp, self.xdmf_path)

    def _xdmf_prefix_length(self, tail: bytes) -> int | None:
        """Length of the on-disk .xdmf without its closing tags, if it ends with them, else None."""
        try:
            size = self.xdmf_path.stat().st_size
            with open(self.xdmf_path, "rb") as f:
                f.seek(max(0, size - len(tail)))
                end = f.read()
        except OSError:
            return None
        return size - len(tail) if end == tail and size >= len(_XDMF_HEAD) + len(tail) else None

    def _remove_unlisted_files(self) -> None:
        """Delete frame files the indexes do not list and leftover temp files of a crashed writer."""
        for name in (MASTER_NAME, XDMF_NAME):
            _unlink_quietly(self.run_dir / (name + _TMP_SUFFIX))
        listed = {_frame_name(index) for index in range(len(self._frames))}
        for entry in os.scandir(self.frames_dir):
            name = entry.name
            if (_FRAME_FILE_RE.match(name) and name not in listed) or _FRAME_TMP_RE.match(name):
                _unlink_quietly(Path(entry.path))
        _fsync_path(self.frames_dir)


# --------------------------------------------------------------------------- reader


def _read_master(path: Path) -> dict:
    """Frame list of a master file: relative frame paths (in order), step, time, stage, dim."""
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != _MASTER_FORMAT:
            raise ValueError(f"{path} is not a cdsim snapshot master file")
        group = f["frames"]
        names = sorted(group.keys(), key=int)  # not lexicographic: 1000000 follows 999999
        paths = []
        for name in names:
            link = group.get(name, getlink=True)
            if not isinstance(link, h5py.ExternalLink):
                raise ValueError(f"{path}: /frames/{name} is not an external link")
            paths.append(link.filename)
        out = {
            "dim": int(f.attrs["dim"]),
            "paths": paths,
            "step": [int(s) for s in f["step"][()]],
            "time": [float(t) for t in f["time"][()]],
            "stage": [int(s) for s in f["stage"][()]],
        }
    if not len(paths) == len(out["step"]) == len(out["time"]) == len(out["stage"]):
        raise ValueError(f"{path}: frame list and step/time/stage have different lengths")
    return out


def read_snapshots(run_dir: str | Path) -> list[dict]:
    """All frames of a run folder's series, in order, as listed by ``snapshots.h5``.

    Returns one dict per frame (see :func:`read_frame` for the keys). The keys are the frame file's own
    dataset names (``position``, ``id``, ...; the module docstring), not the argument names of
    ``SnapshotWriter.write`` (``positions``, ``ids``). Reads every frame into memory: for long series,
    read the frames one by one with :func:`read_frame` (``cdsim.post.runfolder.RunFolder.frame``).
    """
    run_dir = Path(run_dir)
    listed = _read_master(run_dir / MASTER_NAME)
    return [read_frame(run_dir / relpath, listed["dim"]) for relpath in listed["paths"]]


def read_frame(path: str | Path, dim: int) -> dict:
    """One frame file ``snapshots.d/frame_<k>.h5`` of a ``dim``-dimensional series, as a dict.

    Keys are the names of the frame file (module docstring), float64 / int64 arrays:

    - ``step`` (int), ``time`` (float), ``stage`` (int): the root attributes;
    - ``/particles``: ``position`` (N, d), ``radius`` (N,), ``velocity`` (N, d), ``angular_velocity``
      ((N,) in 2D: the z component; (N, 3) in 3D), ``id`` (N,), and ``mass`` (N,) when the file has it;
      the padding z = 0 of the 2D vectors is dropped;
    - ``/contacts``: ``normal_force`` (nc,), ``tangential_force`` ((nc,) in 2D, (nc, 3) in 3D),
      ``particle_i``, ``particle_j`` (nc,) ids, and in 3D ``normal`` (nc, 3); the interleaved end points
      ``/contacts/points`` (2 nc, 3) come split as ``contact_a`` = rows 0, 2, 4, ... (centre of i) and
      ``contact_b`` = rows 1, 3, 5, ... (centre of j's periodic image), both (nc, d);
    - ``/cell``: ``h`` (d, d) (columns = basis vectors), and ``hdot`` (d, d) when the file has it.

    The cell's corners and edges (``/cell/points``, ``/cell/connectivity``) and the topology arrays are
    not returned: they follow from ``h`` and the counts.
    """
    d = dim
    with h5py.File(path, "r") as f:
        p, c = f["particles"], f["contacts"]
        points = c["points"][()]
        omega = p["angular_velocity"][()]
        out = {
            "step": int(f.attrs["step"]),
            "time": float(f.attrs["time"]),
            "stage": int(f.attrs["stage"]),
            "position": p["position"][()][:, :d].copy(),
            "radius": p["radius"][()],
            "velocity": p["velocity"][()][:, :d].copy(),
            "angular_velocity": omega[:, 2].copy() if d == 2 else omega,
            "id": p["id"][()],
            "contact_a": points[0::2, :d].copy(),
            "contact_b": points[1::2, :d].copy(),
            "normal_force": c["normal_force"][()],
            "tangential_force": c["tangential_force"][()],
            "particle_i": c["particle_i"][()],
            "particle_j": c["particle_j"][()],
            "h": f["cell/h"][()],
        }
        if "mass" in p:
            out["mass"] = p["mass"][()]
        if "hdot" in f["cell"]:
            out["hdot"] = f["cell/hdot"][()]
        if "normal" in c:
            out["normal"] = c["normal"][()]
        if "walls" in f:   # cases with [walls]
            out["wall_position"] = f["walls/position"][()]
            out["wall"] = p["wall"][()]
    return out
