"""Packings made elsewhere: extended XYZ and LAMMPS data files (``atom_style sphere``), read and written.

``particles.from`` takes, besides a cdsim state (``checkpoint.h5``), the two plain formats below; the format
comes from ``particles.format`` when given, else from the file name (:func:`packing_format`). The readers
return a :class:`Packing` (arrays only; cdsim.initial turns it into a state) or raise
:class:`PackingFormatError`, whose message names the file, the line and the column (1-based) and what was
expected there. The writers produce files the readers take back exactly (floats written as shortest
round-trip decimals), and that OVITO, ASE and LAMMPS read.

Extended XYZ (``.xyz``, ``.extxyz``), one frame::

    2
    Lattice="0.01 0.0 0.0 0.002 0.01 0.0 0.0 0.0 0.01" Properties=species:S:1:pos:R:3:radius:R:1:id:I:1 pbc="T T T"
    X 0.0012 0.0031 0.0007 0.001 0
    X 0.0052 0.0061 0.0047 0.0012 1

- line 1: the number of particles N; line 2: ``key=value`` pairs (values with spaces in double quotes);
  then exactly N particle lines (trailing blank lines allowed; a second frame is refused).
- ``Lattice`` (required): the three cell vectors a1, a2, a3, one after the other; they are the columns of
  h. cdsim's h is upper triangular (a1 along x, a2 in the xy plane): another orientation is rotated rigidly
  (positions, velocities and spins with it); a left-handed or flat cell is refused.
- ``Properties`` (required): ``name:type:count`` triples, type S (string), R (real), I (integer) or L
  (logical), in the column order of the particle lines. cdsim reads ``pos:R:3`` (required), ``radius:R:1``
  (required, > 0), ``velo:R:3`` (velocity, optional), ``omega:R:3`` (angular velocity, optional) and
  ``id:I:1`` (particle id >= 0, optional: else 0..N-1); other properties (species, colour, ...) are
  skipped. There is no density: ``particles.density`` is required.
- optional keys: ``Origin="x y z"`` (subtracted from the positions), ``pbc="T T T"`` (every axis of the
  dimension must be periodic), ``dimension=2|3`` (must equal ``simulation.dimension``); others are ignored.
- 2D: the x, y components are used: positions, a1, a2, velocities (x, y) and omega's z component (``omega``
  may also be ``omega:R:1``, the spin about z); the third lattice vector and every other z component are
  ignored. The writer puts z = 0, a3 = (0, 0, 2 r_max), ``pbc="T T F"`` and ``dimension=2``.

LAMMPS data file (``.data``, ``.lmp``, ``.lammps``, or a name starting with ``data.``), ``atom_style sphere``::

    LAMMPS data file ...            (line 1: a comment)

    3 atoms
    1 atom types

    0.0 0.0123 xlo xhi
    0.0 0.0123 ylo yhi
    0.0 0.0123 zlo zhi
    0.0012 0.0 0.0 xy xz yz         (optional: a triclinic box)

    Atoms # sphere

    1 1 0.002 2600.0 0.0012 0.0031 0.0007     atom-ID atom-type diameter density x y z [ix iy iz]
    ...

    Velocities                      (optional)

    1 0.0 0.0 0.0 0.0 0.0 0.0                 atom-ID vx vy vz wx wy wz

- the cell: a1 = (xhi - xlo, 0, 0), a2 = (xy, yhi - ylo, 0), a3 = (xz, yz, zhi - zlo) (LAMMPS's restricted
  triclinic box is already cdsim's upper-triangular h); positions are taken relative to (xlo, ylo, zlo)
  and image flags, when given, add their periods. General triclinic boxes (``avec`` ...) are not read.
- ``atom-ID`` >= 1, unique: the cdsim id is atom-ID - 1; ``atom-type`` is ignored; ``diameter`` > 0 and
  ``density`` > 0 per grain give the radius and the mass (``particles.density``, when given, replaces the
  file's densities). The Atoms section holds exactly ``N atoms`` lines, a Velocities section (sphere:
  velocity and angular velocity) one line per atom. Other header lines LAMMPS knows (bonds, ...) and other
  sections (Masses, ...) are skipped; ``#`` starts a comment.
- 2D: z, zlo/zhi, xz, yz, vz, wx and wy are ignored. The density is cdsim's: a disk of unit thickness has
  m = rho pi r^2, whatever LAMMPS itself makes of the file in 2D; in 3D, m = 4/3 pi r^3 rho as in LAMMPS.
  The writer puts z = 0 and zlo zhi = -r_max r_max.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FORMATS", "Packing", "PackingFormatError", "packing_format", "read_packing", "read_extxyz",
           "read_lammps_data", "write_extxyz", "write_lammps_data", "deep_overlaps"]

#: the values of particles.format
FORMATS = ("cdsim", "extxyz", "lammps-data")
_EXTXYZ_SUFFIXES = (".xyz", ".extxyz")
_LAMMPS_SUFFIXES = (".data", ".lmp", ".lammps")


class PackingFormatError(ValueError):
    """A packing file that cannot be used: ``path:line:column: what was expected`` (line/column 1-based)."""

    def __init__(self, path, line: int | None, column: int | None, message: str):
        self.path, self.line, self.column = str(path), line, column
        where = str(path) if line is None else f"{path}:{line}:{column or 1}"
        super().__init__(f"{where}: {message}")


@dataclass
class Packing:
    """A packing read from a file. position (N, d) relative to the cell origin (image flags applied, not
    wrapped); radius (N,); h (d, d) upper triangular; velocity (N, d) and angular_velocity (N, 3) or None;
    ids (N,) int64; density (N,) or None (the file has none); line (N,) the line of each grain's record."""

    path: str
    format: str
    dim: int
    position: np.ndarray
    radius: np.ndarray
    h: np.ndarray
    velocity: np.ndarray | None
    angular_velocity: np.ndarray | None
    ids: np.ndarray
    density: np.ndarray | None
    line: np.ndarray


def packing_format(path) -> str:
    """The format of a ``particles.from`` file by its name: extxyz, lammps-data or cdsim (anything else)."""
    p = Path(path)
    name, suffix = p.name.lower(), p.suffix.lower()
    if suffix in _EXTXYZ_SUFFIXES:
        return "extxyz"
    if suffix in _LAMMPS_SUFFIXES or name.startswith("data."):
        return "lammps-data"
    return "cdsim"


def read_packing(path, fmt: str, dim: int) -> Packing:
    if fmt == "extxyz":
        return read_extxyz(path, dim)
    if fmt == "lammps-data":
        return read_lammps_data(path, dim)
    raise ValueError(f"unknown packing format {fmt!r}: one of {', '.join(FORMATS[1:])}")


# --------------------------------------------------------------------------- text helpers
def _read_lines(path) -> list[str]:
    p = Path(path)
    try:
        if not p.exists():
            raise PackingFormatError(p, None, None, "no such file")
        if p.is_dir():
            raise PackingFormatError(p, None, None, "a folder, not a packing file")
        text = p.read_text(encoding="utf-8")
    except (OSError, ValueError) as e:
        if isinstance(e, PackingFormatError):
            raise
        raise PackingFormatError(p, None, None, f"cannot read it ({e.__class__.__name__}: {e})") from None
    return [ln.rstrip("\r") for ln in text.split("\n")]


_FIELD = re.compile(r"\S+")


def _columns(text: str) -> list[int]:
    """1-based start column of every whitespace-separated field of a line."""
    return [m.start() + 1 for m in _FIELD.finditer(text)]


def _col(text: str, k: int) -> int:
    """Column of field k (0-based) of a line; past the end for a missing field."""
    cols = _columns(text)
    return cols[k] if k < len(cols) else len(text.rstrip()) + 1


def _number(tok: str, path, lineno: int, col: int, what: str) -> float:
    try:
        x = float(tok)
    except ValueError:
        raise PackingFormatError(path, lineno, col, f"expected a number ({what}), got {tok!r}") from None
    if not math.isfinite(x):
        raise PackingFormatError(path, lineno, col, f"{what} is {tok}: expected a finite number")
    return x


def _integer(tok: str, path, lineno: int, col: int, what: str) -> int:
    try:
        return int(tok)
    except ValueError:
        raise PackingFormatError(path, lineno, col, f"expected an integer ({what}), got {tok!r}") from None


def _rotate_upper(hfull: np.ndarray, path, lineno: int, col: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(h, Q) with hfull = Q h, h upper triangular with a positive diagonal; Q is None when hfull already is."""
    det = float(np.linalg.det(hfull))
    if not det > 0:
        raise PackingFormatError(path, lineno, col, f"the cell vectors span a {'flat' if det == 0 else 'left-handed'} "
                                                    f"cell (det = {det:.4g}): a right-handed cell is needed")
    if not np.any(np.tril(hfull, -1)) and np.all(np.diag(hfull) > 0):
        return hfull.copy(), None
    q, r = np.linalg.qr(hfull)
    sign = np.sign(np.diag(r))
    q, r = q * sign, sign[:, None] * r
    r = np.triu(r)
    return r, q


# --------------------------------------------------------------------------- extended XYZ
_TYPES = {"S", "R", "I", "L"}


def _key_values(text: str, path, lineno: int) -> dict[str, tuple[str, int, int]]:
    """key=value pairs of an extended XYZ comment line: {lower-case key: (value, key column, value column)}."""
    out = {}
    i, n = 0, len(text)
    while i < n:
        if text[i].isspace():
            i += 1
            continue
        k0 = i
        while i < n and not text[i].isspace() and text[i] != "=":
            i += 1
        key = text[k0:i]
        if i < n and text[i] == "=":
            i += 1
            if i < n and text[i] in "\"{":
                close = '"' if text[i] == '"' else "}"
                end = text.find(close, i + 1)
                if end < 0:
                    raise PackingFormatError(path, lineno, i + 1, f"the value of {key} opens with {text[i]} "
                                                                  f"but has no closing {close}")
                value, v0, i = text[i + 1:end], i + 2, end + 1
            else:
                v0 = i
                while i < n and not text[i].isspace():
                    i += 1
                value, v0 = text[v0:i], v0 + 1
        else:
            value, v0 = "T", k0 + 1  # a bare key is a true flag
        out[key.lower()] = (value, k0 + 1, v0)
    return out


def _numbers_in(value: str, v0: int, count: int, key: str, path, lineno: int) -> list[float]:
    toks = [(m.group(), v0 + m.start()) for m in _FIELD.finditer(value)]
    if len(toks) != count:
        raise PackingFormatError(path, lineno, v0, f"{key} needs {count} numbers, found {len(toks)}")
    return [_number(t, path, lineno, c, f"{key} component {k + 1}") for k, (t, c) in enumerate(toks)]


def read_extxyz(path, dim: int) -> Packing:
    """Read a one-frame extended XYZ file (module docstring) for a case of dimension ``dim``."""
    lines = _read_lines(path)
    first = lines[0] if lines else ""
    tok = first.split()
    if len(tok) != 1:
        raise PackingFormatError(path, 1, _col(first, 0) if tok else 1,
                                 "expected the number of particles (one integer) on line 1"
                                 + (f", got {first.strip()!r}" if tok else ", got an empty line"))
    n = _integer(tok[0], path, 1, _col(first, 0), "the number of particles")
    if n < 0:
        raise PackingFormatError(path, 1, _col(first, 0), f"the number of particles must be >= 0, got {n}")
    if len(lines) < 2:
        raise PackingFormatError(path, 2, 1, "expected the comment line (Lattice=\"...\" Properties=...), "
                                             "the file ends after line 1")
    kv = _key_values(lines[1], path, 2)
    if "lattice" not in kv:
        raise PackingFormatError(path, 2, 1, 'no Lattice="ax ay az bx by bz cx cy cz" key: the periodic cell is '
                                             "needed (the three cell vectors)")
    lat, _, lat_col = kv["lattice"]
    vec = np.array(_numbers_in(lat, lat_col, 9, "Lattice", path, 2)).reshape(3, 3)
    hfull = vec[:dim, :dim].T.copy()  # columns = cell vectors
    if "dimension" in kv:
        val, _, vcol = kv["dimension"]
        if val.strip() not in ("2", "3"):
            raise PackingFormatError(path, 2, vcol, f"dimension must be 2 or 3, got {val!r}")
        if int(val) != dim:
            raise PackingFormatError(path, 2, vcol, f"the file holds a {val}D packing (dimension={val}) but "
                                                    f"simulation.dimension = {dim}")
    if "pbc" in kv:
        val, _, vcol = kv["pbc"]
        flags = val.split()
        if len(flags) != 3 or any(f.upper() not in ("T", "F", "TRUE", "FALSE", "1", "0") for f in flags):
            raise PackingFormatError(path, 2, vcol, f'pbc must be three flags such as "T T T", got {val!r}')
        open_axes = [ax for ax, f in zip("xyz"[:dim], flags[:dim], strict=True) if f.upper() in ("F", "FALSE", "0")]
        if open_axes:
            raise PackingFormatError(path, 2, vcol, f"pbc says the cell is not periodic along {', '.join(open_axes)}: "
                                                    "cdsim's cell is periodic in every direction")
    origin = np.zeros(dim)
    if "origin" in kv:
        val, _, vcol = kv["origin"]
        origin = np.array(_numbers_in(val, vcol, 3, "Origin", path, 2))[:dim]
    if "properties" not in kv:
        raise PackingFormatError(path, 2, 1, "no Properties=... key: cdsim needs at least "
                                             "Properties=species:S:1:pos:R:3:radius:R:1")
    props, _, pcol = kv["properties"]
    parts = props.split(":")
    if len(parts) % 3:
        raise PackingFormatError(path, 2, pcol, f"Properties must be name:type:count triples, got {props!r}")
    fields = {}  # name -> (first field index, count, type)
    names, at = [], 0
    for k in range(0, len(parts), 3):
        name, typ, cnt = parts[k], parts[k + 1], parts[k + 2]
        if typ not in _TYPES or not cnt.isdigit() or int(cnt) < 1:
            raise PackingFormatError(path, 2, pcol, f"Properties: {name}:{typ}:{cnt} is not name:type:count with "
                                                    "type S, R, I or L and count >= 1")
        fields[name.lower()] = (at, int(cnt), typ)
        names.append(f"{name}:{typ}:{cnt}")
        at += int(cnt)
    width = at
    need = {"pos": ((2, 3) if dim == 2 else (3,), "R"), "radius": ((1,), "R")}
    optional = {"velo": ((2, 3) if dim == 2 else (3,), "R"), "omega": ((1, 3) if dim == 2 else (3,), "R"),
                "id": ((1,), "I")}
    for name, (counts, typ) in {**need, **optional}.items():
        if name not in fields:
            if name in need:
                raise PackingFormatError(path, 2, pcol, f"Properties has no {name}:{typ}:{counts[-1]} column")
            continue
        _, cnt, t = fields[name]
        if t != typ or cnt not in counts:
            raise PackingFormatError(path, 2, pcol, f"Properties: {name} must be "
                                                    + " or ".join(f"{name}:{typ}:{c}" for c in counts)
                                                    + f", got {name}:{t}:{cnt}")
    layout = " ".join(names)

    for k in range(n):
        if 2 + k >= len(lines) or not lines[2 + k].strip():
            ends = all(not ln.strip() for ln in lines[2 + k:])
            raise PackingFormatError(path, 3 + k, 1, f"line 1 announces {n} particles but "
                                     + ("the file ends" if ends else "this line is empty")
                                     + f" after {k} particle line(s): expected {n} lines of {width} fields ({layout})")
    pos_at, pos_n, _ = fields["pos"]
    rad_at = fields["radius"][0]
    data = np.empty((n, width), float)
    real_cols = [k for name, (a, c, t) in fields.items() if t in ("R", "I") and name in (*need, *optional)
                 for k in range(a, a + c)]
    colname = {}
    for name, (a, c, _t) in fields.items():
        for k in range(c):
            colname[a + k] = name if c == 1 else f"{name} component {k + 1}"
    ids = np.arange(n, dtype=np.int64)
    id_at = fields["id"][0] if "id" in fields else None
    for k in range(n):
        lineno = 3 + k
        text = lines[2 + k]
        tok = text.split()
        if len(tok) != width:
            col = _col(text, width)
            raise PackingFormatError(path, lineno, col, f"expected {width} fields ({layout}), found {len(tok)}")
        for c in real_cols:
            t = tok[c]
            if c == id_at:
                v = _integer_fast(t, path, lineno, text, c, "id")
                if v < 0:
                    raise PackingFormatError(path, lineno, _col(text, c), f"id must be >= 0, got {v}")
                ids[k] = v
                continue
            try:
                x = float(t)
            except ValueError:
                raise PackingFormatError(path, lineno, _col(text, c),
                                         f"expected a number ({colname[c]}), got {t!r}") from None
            if not math.isfinite(x):
                raise PackingFormatError(path, lineno, _col(text, c), f"{colname[c]} is {t}: expected a finite number")
            data[k, c] = x
        if not data[k, rad_at] > 0:
            raise PackingFormatError(path, lineno, _col(text, rad_at), f"radius must be > 0, got {tok[rad_at]}")
    rest = next((k for k in range(2 + n, len(lines)) if lines[k].strip()), None)
    if rest is not None:
        text = lines[rest]
        tok = text.split()
        if len(tok) == 1 and tok[0].isdigit():
            raise PackingFormatError(path, rest + 1, _col(text, 0),
                                     "a second frame starts here: cdsim reads a one-frame file (extract the frame "
                                     "you want, e.g. with ase.io.read(..., index=-1) and ase.io.write)")
        raise PackingFormatError(path, rest + 1, _col(text, 0),
                                 f"line 1 announces {n} particles but more lines follow: expected the end of the file")
    _check_unique_ids(ids, path, np.arange(3, 3 + n), lines, id_at)
    pos = data[:, pos_at:pos_at + min(pos_n, dim)] - origin
    vel = omega = None
    if "velo" in fields:
        a = fields["velo"][0]
        vel = data[:, a:a + dim].copy()
    if "omega" in fields:
        a, cnt, _ = fields["omega"]
        omega = np.zeros((n, 3))
        if dim == 2:
            omega[:, 2] = data[:, a + cnt - 1]
        else:
            omega[:] = data[:, a:a + 3]
    h, q = _rotate_upper(hfull, path, 2, lat_col)
    if q is not None:  # a rigid rotation to cdsim's orientation: r' = Q^T r
        pos = pos @ q
        vel = None if vel is None else vel @ q
        if omega is not None and dim == 3:
            omega = omega @ q
    return Packing(str(path), "extxyz", dim, pos, data[:, rad_at].copy(), h, vel, omega, ids, None,
                   np.arange(3, 3 + n))


def _integer_fast(tok, path, lineno, text, c, what) -> int:
    try:
        return int(tok)
    except ValueError:
        raise PackingFormatError(path, lineno, _col(text, c), f"expected an integer ({what}), got {tok!r}") from None


def _check_unique_ids(ids: np.ndarray, path, line: np.ndarray, lines: list[str], id_field: int | None,
                      what: str = "id") -> None:
    if ids.size < 2:
        return
    order = np.argsort(ids, kind="stable")
    dup = np.nonzero(ids[order][1:] == ids[order][:-1])[0]
    if dup.size:
        a, b = order[dup[0]], order[dup[0] + 1]
        lno = int(line[b])
        col = _col(lines[lno - 1], id_field) if id_field is not None else 1
        raise PackingFormatError(path, lno, col, f"{what} {int(ids[b])} is used twice (also on line "
                                                 f"{int(line[a])}): {what}s must be unique")


# --------------------------------------------------------------------------- LAMMPS data
_HEADER_COUNTS = ("atoms", "bonds", "angles", "dihedrals", "impropers", "atom types", "bond types",
                  "angle types", "dihedral types", "improper types", "extra bond per atom",
                  "extra angle per atom", "extra dihedral per atom", "extra improper per atom",
                  "extra special per atom", "ellipsoids", "lines", "triangles", "bodies")


def _strip_comment(text: str) -> tuple[str, str]:
    """(text before '#', the comment after it)."""
    k = text.find("#")
    return (text, "") if k < 0 else (text[:k], text[k + 1:].strip())


def _is_title(text: str) -> bool:
    body = _strip_comment(text)[0].strip()
    return bool(body) and body[0].isalpha()


def read_lammps_data(path, dim: int) -> Packing:
    """Read a LAMMPS data file of atom_style sphere (module docstring) for a case of dimension ``dim``."""
    lines = _read_lines(path)
    box = {}
    n_atoms = None
    k = 1  # line 1 is the title comment
    while k < len(lines) and not _is_title(lines[k]):
        text = lines[k]
        body = _strip_comment(text)[0]
        tok = body.split()
        lineno = k + 1
        k += 1
        if not tok:
            continue
        words = " ".join(t for t in tok if t[:1].isalpha() or t[:1] == "_")
        nums = [t for t in tok if not (t[:1].isalpha() or t[:1] == "_")]
        if words in ("xlo xhi", "ylo yhi", "zlo zhi", "xy xz yz"):
            want = 3 if words == "xy xz yz" else 2
            if len(nums) != want or tok[want:] != words.split():
                raise PackingFormatError(path, lineno, _col(text, 0),
                                         f"expected {want} numbers then '{words}'")
            vals = [_number(t, path, lineno, _col(text, j), f"{words.split()[min(j, want - 1)]}")
                    for j, t in enumerate(nums)]
            if words in box:
                raise PackingFormatError(path, lineno, _col(text, 0), f"'{words}' is given twice")
            box[words] = (vals, lineno, text)
            if want == 2 and not vals[1] > vals[0]:
                raise PackingFormatError(path, lineno, _col(text, 1), f"{words.split()[1]} = {nums[1]} must be "
                                                                      f"greater than {words.split()[0]} = {nums[0]}")
        elif words in _HEADER_COUNTS:
            if len(nums) != 1 or tok[1:] != words.split():
                raise PackingFormatError(path, lineno, _col(text, 0), f"expected one integer then '{words}'")
            cnt = _integer(nums[0], path, lineno, _col(text, 0), f"number of {words}")
            if cnt < 0:
                raise PackingFormatError(path, lineno, _col(text, 0), f"the number of {words} must be >= 0")
            if words == "atoms":
                n_atoms = cnt
        elif words in ("avec", "bvec", "cvec", "abc origin"):
            raise PackingFormatError(path, lineno, _col(text, len(nums)),
                                     "a general triclinic box (avec, bvec, cvec) is not read: write the restricted "
                                     "triclinic box (xlo xhi, ylo yhi, zlo zhi, xy xz yz)")
        else:
            raise PackingFormatError(path, lineno, _col(text, 0),
                                     f"unknown header line {body.strip()!r}: expected a LAMMPS header line such as "
                                     "'4 atoms', '1 atom types', '0.0 10.0 xlo xhi' or '0.0 0.0 0.0 xy xz yz'")
    if n_atoms is None:
        raise PackingFormatError(path, 2, 1, "no 'N atoms' line in the header")
    for words in ("xlo xhi", "ylo yhi") + (("zlo zhi",) if dim == 3 else ()):
        if words not in box:
            raise PackingFormatError(path, min(k + 1, len(lines)), 1, f"no '{words}' line in the header (the box is "
                                                                  "needed: cdsim's cell is periodic)")
    lo = np.array([box[w][0][0] for w in ("xlo xhi", "ylo yhi", "zlo zhi") if w in box])[:dim]
    length = [box[w][0][1] - box[w][0][0] for w in ("xlo xhi", "ylo yhi", "zlo zhi") if w in box][:dim]
    xy, xz, yz = box["xy xz yz"][0] if "xy xz yz" in box else (0.0, 0.0, 0.0)
    h = np.diag(length).astype(float)
    h[0, 1] = xy
    if dim == 3:
        h[0, 2], h[1, 2] = xz, yz

    # sections
    sections: dict[str, tuple[int, str, list[int]]] = {}  # name -> (title line, style hint, data line numbers)
    while k < len(lines):
        text = lines[k]
        if not text.strip():
            k += 1
            continue
        if not _is_title(text):
            raise PackingFormatError(path, k + 1, _col(text, 0), "expected a section title (Atoms, Velocities, ...)")
        body, hint = _strip_comment(text)
        name = " ".join(body.split())
        title_line = k + 1
        if name in sections:
            raise PackingFormatError(path, title_line, 1, f"a second {name} section (the first is on line "
                                                          f"{sections[name][0]})")
        k += 1
        rows = []
        while k < len(lines) and not _is_title(lines[k]):
            if _strip_comment(lines[k])[0].strip():
                rows.append(k + 1)
            k += 1
        sections[name] = (title_line, hint, rows)
    if "Atoms" not in sections:
        raise PackingFormatError(path, len(lines), 1, "no Atoms section")
    title_line, hint, rows = sections["Atoms"]
    if hint and hint.split()[0] != "sphere":
        raise PackingFormatError(path, title_line, lines[title_line - 1].find("#") + 1,
                                 f"the Atoms section is of atom_style {hint.split()[0]!r}: cdsim reads atom_style "
                                 "sphere (atom-ID atom-type diameter density x y z)")
    if len(rows) != n_atoms:
        where = rows[n_atoms] if len(rows) > n_atoms else (rows[-1] + 1 if rows else title_line + 1)
        raise PackingFormatError(path, where, 1, f"the header announces {n_atoms} atoms (line "
                                                 f"{_header_line(lines, 'atoms')}) but the Atoms section (line "
                                                 f"{title_line}) has {len(rows)} line(s)")
    n = n_atoms
    names = ("atom-ID", "atom-type", "diameter", "density", "x", "y", "z", "ix", "iy", "iz")
    ids = np.empty(n, np.int64)
    dia = np.empty(n)
    rho = np.empty(n)
    pos = np.empty((n, 3))
    img = np.zeros((n, 3), np.int64)
    for a, lineno in enumerate(rows):
        text = _strip_comment(lines[lineno - 1])[0]
        tok = text.split()
        if len(tok) not in (7, 10):
            col = _col(text, 7 if len(tok) > 7 else len(tok))
            raise PackingFormatError(path, lineno, col, f"expected 7 fields (atom-ID atom-type diameter density x y z)"
                                                        f" or 10 (with image flags ix iy iz), found {len(tok)}")
        ids[a] = _integer(tok[0], path, lineno, _col(text, 0), "atom-ID")
        if ids[a] < 1:
            raise PackingFormatError(path, lineno, _col(text, 0), f"atom-ID must be >= 1, got {tok[0]}")
        _integer(tok[1], path, lineno, _col(text, 1), "atom-type")
        vals = [_number(tok[j], path, lineno, _col(text, j), names[j]) for j in range(2, 7)]
        if not vals[0] > 0:
            raise PackingFormatError(path, lineno, _col(text, 2), f"diameter must be > 0, got {tok[2]} (cdsim's "
                                                                  "grains have a finite size)")
        if not vals[1] > 0:
            raise PackingFormatError(path, lineno, _col(text, 3), f"density must be > 0, got {tok[3]}")
        dia[a], rho[a], pos[a] = vals[0], vals[1], vals[2:5]
        if len(tok) == 10:
            img[a] = [_integer(tok[j], path, lineno, _col(text, j), names[j]) for j in range(7, 10)]
    line_of = np.array(rows, np.int64)
    _check_unique_ids(ids, path, line_of, lines, 0, "atom-ID")
    vel = omega = None
    if "Velocities" in sections:
        vtitle, _, vrows = sections["Velocities"]
        if len(vrows) != n:
            where = vrows[n] if len(vrows) > n else (vrows[-1] + 1 if vrows else vtitle + 1)
            raise PackingFormatError(path, where, 1, f"the header announces {n} atoms but the Velocities section "
                                                     f"(line {vtitle}) has {len(vrows)} line(s)")
        index = {int(i): a for a, i in enumerate(ids)}
        vel, omega = np.zeros((n, 3)), np.zeros((n, 3))
        seen = {}
        vnames = ("atom-ID", "vx", "vy", "vz", "wx", "wy", "wz")
        for lineno in vrows:
            text = _strip_comment(lines[lineno - 1])[0]
            tok = text.split()
            if len(tok) != 7:
                raise PackingFormatError(path, lineno, _col(text, 7 if len(tok) > 7 else len(tok)),
                                         f"expected 7 fields (atom-ID vx vy vz wx wy wz), found {len(tok)}")
            i = _integer(tok[0], path, lineno, _col(text, 0), "atom-ID")
            if i not in index:
                raise PackingFormatError(path, lineno, _col(text, 0), f"atom-ID {i} is not in the Atoms section")
            if i in seen:
                raise PackingFormatError(path, lineno, _col(text, 0), f"atom-ID {i} has a velocity already (line "
                                                                      f"{seen[i]})")
            seen[i] = lineno
            v = [_number(tok[j], path, lineno, _col(text, j), vnames[j]) for j in range(1, 7)]
            vel[index[i]], omega[index[i]] = v[:3], v[3:]
        vel = vel[:, :dim].copy()
        if dim == 2:
            omega[:, :2] = 0.0
    r = pos[:, :dim] - lo + img[:, :dim] @ h.T
    return Packing(str(path), "lammps-data", dim, r, 0.5 * dia, h, vel, omega, ids - 1, rho, line_of)


def _header_line(lines: list[str], words: str) -> int:
    for k, text in enumerate(lines[1:], start=2):
        tok = _strip_comment(text)[0].split()
        if " ".join(tok[1:]) == words:
            return k
    return 2


# --------------------------------------------------------------------------- writers
def _as_arrays(positions, radius, h, velocity, angular_velocity, ids):
    h = np.array(h, float)
    d = h.shape[0]
    if h.shape not in ((2, 2), (3, 3)):
        raise ValueError(f"h must be 2x2 or 3x3, got shape {h.shape}")
    radius = np.asarray(radius, float).reshape(-1)
    n = radius.shape[0]
    pos = np.asarray(positions, float)
    if pos.shape != (n, d):
        raise ValueError(f"positions: expected shape ({n}, {d}), got {pos.shape}")
    vel = None if velocity is None else np.asarray(velocity, float).reshape(n, d)
    om = None
    if angular_velocity is not None:
        w = np.asarray(angular_velocity, float)
        if w.ndim == 1:
            om = np.zeros((n, 3))
            om[:, 2] = w
        else:
            om = w.reshape(n, 3).copy()
        if d == 2:
            om[:, :2] = 0.0
    ids = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids).astype(np.int64).reshape(n)
    return pos, radius, h, d, n, vel, om, ids


def _atomic_write(path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _r(x) -> str:
    return repr(float(x))


def write_extxyz(positions, radius, h, velocity=None, angular_velocity=None, ids=None, *, path,
                 species: str = "X") -> None:
    """Write one extended XYZ frame (module docstring) that :func:`read_extxyz` (and OVITO, ASE) read back.

    positions (N, d) real-space centres (written as given: wrap them first if you want them inside the cell);
    radius (N,); h (d, d), columns = cell vectors; velocity (N, d); angular_velocity (N, 3), or (N,) the spin
    about z in 2D; ids (N,) int >= 0 (default 0..N-1). ``species`` fills the species column (X: a dummy
    element)."""
    pos, radius, h, d, n, vel, om, ids = _as_arrays(positions, radius, h, velocity, angular_velocity, ids)
    a = np.zeros((3, 3))
    a[:d, :d] = h.T  # rows = cell vectors
    if d == 2:
        a[2, 2] = 2.0 * float(radius.max()) if n else 1.0
    props = "species:S:1:pos:R:3:radius:R:1" + (":velo:R:3" if vel is not None else "") \
        + (":omega:R:3" if om is not None else "") + ":id:I:1"
    pbc = "T T T" if d == 3 else "T T F"
    out = [str(n), f'Lattice="{" ".join(_r(x) for x in a.ravel())}" Properties={props} pbc="{pbc}" dimension={d}']
    zero = "0.0"
    for k in range(n):
        row = [species, *(_r(x) for x in pos[k]), *((zero,) if d == 2 else ()), _r(radius[k])]
        if vel is not None:
            row += [*(_r(x) for x in vel[k]), *((zero,) if d == 2 else ())]
        if om is not None:
            row += [_r(x) for x in om[k]]
        row.append(str(int(ids[k])))
        out.append(" ".join(row))
    _atomic_write(path, "\n".join(out) + "\n")


def write_lammps_data(positions, radius, h, velocity=None, angular_velocity=None, ids=None, *, path,
                      density=None, mass=None, atom_type=None) -> None:
    """Write a LAMMPS data file of atom_style sphere (module docstring) that :func:`read_lammps_data` reads back.

    Arguments as :func:`write_extxyz`, plus the grain density: ``density`` (a number or (N,)) or ``mass``
    (N,) (then density = mass / grain volume, the 2D volume of a disk of unit thickness being pi r^2); one of
    them is required. atom-ID = id + 1; ``atom_type`` (N,) int >= 1 (default 1). The box is triclinic
    (an xy xz yz line is always written) with its origin at 0."""
    pos, radius, h, d, n, vel, om, ids = _as_arrays(positions, radius, h, velocity, angular_velocity, ids)
    if (density is None) == (mass is None):
        raise ValueError("write_lammps_data needs exactly one of density= and mass= (LAMMPS sphere has a density "
                         "column)")
    if mass is not None:
        vol = np.pi * radius ** 2 if d == 2 else 4.0 / 3.0 * np.pi * radius ** 3
        rho = np.asarray(mass, float).reshape(n) / vol
    else:
        rho = np.broadcast_to(np.asarray(density, float), (n,))
    types = np.ones(n, np.int64) if atom_type is None else np.asarray(atom_type).astype(np.int64).reshape(n)
    if n and (ids.min() < 0 or types.min() < 1):
        raise ValueError("ids must be >= 0 and atom types >= 1")
    from cdsim import __version__

    rmax = float(radius.max()) if n else 0.5
    hz = (0.0, float(h[2, 2])) if d == 3 else (-rmax, rmax)
    xz, yz = (h[0, 2], h[1, 2]) if d == 3 else (0.0, 0.0)
    out = [f"LAMMPS data file written by cdsim {__version__} (atom_style sphere, {d}D"
           + ("; cdsim ignores z, zlo zhi, xz yz in 2D)" if d == 2 else ")"), "",
           f"{n} atoms", f"{int(types.max()) if n else 1} atom types", "",
           f"0.0 {_r(h[0, 0])} xlo xhi", f"0.0 {_r(h[1, 1])} ylo yhi", f"{_r(hz[0])} {_r(hz[1])} zlo zhi",
           f"{_r(h[0, 1])} {_r(xz)} {_r(yz)} xy xz yz", "", "Atoms # sphere", ""]
    for k in range(n):
        z = _r(pos[k, 2]) if d == 3 else "0.0"
        out.append(f"{int(ids[k]) + 1} {int(types[k])} {_r(2.0 * radius[k])} {_r(rho[k])} {_r(pos[k, 0])} "
                   f"{_r(pos[k, 1])} {z}")
    if vel is not None or om is not None:
        v = np.zeros((n, 3)) if vel is None else np.pad(vel, ((0, 0), (0, 3 - d)))
        w = np.zeros((n, 3)) if om is None else om
        out += ["", "Velocities", ""]
        for k in range(n):
            out.append(f"{int(ids[k]) + 1} " + " ".join(_r(x) for x in (*v[k], *w[k])))
    _atomic_write(path, "\n".join(out) + "\n")


# --------------------------------------------------------------------------- overlaps
def deep_overlaps(s: np.ndarray, radius: np.ndarray, h: np.ndarray, depth: float,
                  chunk: int = 1 << 16) -> tuple[int, tuple[int, int, float] | None]:
    """Pairs of grains overlapping by more than ``depth`` (r_i + r_j - |l| > depth, over the periodic images
    within one cell of each other): (how many, the deepest as (i, j, overlap) or None). Binning in reduced
    coordinates, numpy only; exact for a cell at least two largest diameters wide."""
    s = np.asarray(s, float)
    n, d = s.shape
    if n < 2:
        return 0, None
    cutoff = 2.0 * float(radius.max())
    widths = 1.0 / np.linalg.norm(np.linalg.inv(h), axis=1)
    nb = np.maximum(1, np.floor(widths / cutoff)).astype(np.int64)
    nb = np.minimum(nb, max(1, int(round(n ** (1.0 / d))) * 2))  # no more bins than needed
    b = np.minimum(np.floor(np.mod(s, 1.0) * nb).astype(np.int64), nb - 1)
    flat = np.ravel_multi_index(tuple(b.T), tuple(nb))
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=int(np.prod(nb)))
    start = np.concatenate(([0], np.cumsum(counts)))
    found, best = 0, None
    import itertools

    for off in itertools.product((-1, 0, 1), repeat=d):
        for i0 in range(0, n, chunk):
            ii_all = np.arange(i0, min(n, i0 + chunk))
            t = b[ii_all] + np.array(off)
            shift = np.floor_divide(t, nb)
            t = t - shift * nb
            tflat = np.ravel_multi_index(tuple(t.T), tuple(nb))
            cnt = counts[tflat]
            tot = int(cnt.sum())
            if not tot:
                continue
            ii = np.repeat(ii_all, cnt)
            first = np.repeat(start[tflat], cnt)
            within = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            jj = order[first + within]
            nn = np.repeat(shift, cnt, axis=0)
            keep = ii < jj
            ii, jj, nn = ii[keep], jj[keep], nn[keep]
            if not ii.size:
                continue
            l = (s[jj] + nn - s[ii]) @ h.T
            ov = radius[ii] + radius[jj] - np.sqrt(np.einsum("ij,ij->i", l, l))
            deep = ov > depth
            if np.any(deep):
                found += int(deep.sum())
                m = int(np.argmax(np.where(deep, ov, -np.inf)))
                if best is None or ov[m] > best[2]:
                    best = (int(ii[m]), int(jj[m]), float(ov[m]))
    return found, best
