"""Reading a run folder from Python (notebooks, scripts): ``cdsim.load(RUN)`` gives a :class:`Run`.

    import cdsim
    run = cdsim.load("runs/demo")
    run.log.q_over_p               # log.csv as a pandas DataFrame
    run.frames[-1]["position"]     # the last snapshot, read when asked for
    run.state().h                  # checkpoint.h5

Works on a finished, a running and a killed run (2D and 3D): a killed run has no summary.json
(``summary`` is None), a log.csv whose last line may be incomplete (dropped), and the frames that
snapshots.h5 lists (or, if it is unreadable, the frame files on disk). Every file is read on first access and
kept: call :meth:`Run.reload` (or ``cdsim.load`` again) to see what a running run has added since.

Only numpy, h5py and the standard library are imported here; pandas when ``log`` is first read, meshio for
``frame(k, as_mesh=True)``, pydantic (the case schema) for ``case``. Nothing imports the solver.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from cdsim.io.snapshots import read_frame
from cdsim.post.runfolder import TEXT_COLUMNS, NotARunError, RunFolder

__all__ = ["Run", "Frames", "load", "NotARunError"]

_PANDAS_HINT = "pip install 'cdsim[post]'  (or: pip install pandas)"


def load(path: str | os.PathLike) -> Run:
    """The run folder ``path`` (finished, running or killed) as a :class:`Run`."""
    return Run(path)


class Frames(Sequence):
    """The snapshots of a run as a lazy sequence: ``len``, ``frames[k]`` (negative from the end; a slice gives
    a Frames again), iteration. Each frame is read from its file when asked for, as the dict of numpy arrays
    that :func:`cdsim.io.snapshots.read_frame` returns (``step``, ``time``, ``stage``, ``position`` (N, d),
    ``radius``, ``velocity`` (N, d), ``angular_velocity`` ((N,) in 2D, (N, 3) in 3D), ``id``, the contacts,
    ``h`` ...). ``steps``, ``times``, ``stages`` are the frames' clocks without reading them."""

    def __init__(self, table: list[dict], dim: int):
        self._table = list(table)
        self.dim = dim

    def __len__(self) -> int:
        return len(self._table)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return Frames(self._table[k], self.dim)
        return read_frame(self.path(k), self.dim)

    def __iter__(self):
        for row in self._table:
            yield read_frame(row["path"], self.dim)

    def path(self, k: int) -> Path:
        """The frame file of frame k."""
        n = len(self._table)
        k = int(k)
        if not -n <= k < n:
            raise IndexError(f"frame {k} out of range: the run has {n} frame(s) (0..{n - 1}, or -1 = the last)")
        return Path(self._table[k]["path"])

    @property
    def steps(self) -> np.ndarray:
        return np.array([r["step"] for r in self._table], np.int64)

    @property
    def times(self) -> np.ndarray:
        return np.array([r["time"] for r in self._table], float)

    @property
    def stages(self) -> np.ndarray:
        return np.array([r["stage"] for r in self._table], np.int64)

    def __repr__(self) -> str:
        return f"<Frames: {len(self)} frame(s), {self.dim}D>"


class Run:
    """A run folder: ``log``, ``summary``, ``case``, ``frames``, ``frame(k)``, ``cell(k)``, ``state()``.

    - ``log``: log.csv as a pandas DataFrame (columns as in docs/run-folder.md; ``stage`` and ``event`` are
      text, an empty event is ""; numbers are parsed exactly as Python's float does). A last line without
      its end of line (a row being written, or cut by a kill) is dropped.
    - ``summary``: summary.json as a dict, or **None** when the run has none yet: it is still running, or it
      was killed (SIGKILL, out of memory) before it could write one.
    - ``case``: the validated :class:`cdsim.config.Case` of case.toml (or of checkpoint.h5's copy).
    - ``frames``: the snapshots, a lazy :class:`Frames` sequence.
    """

    def __init__(self, path: str | os.PathLike):
        p = Path(path)
        if p.is_file():
            raise NotARunError(f"{p} is a file: give the run folder (the folder with log.csv, case.toml ...)")
        self._folder = RunFolder(p)
        self.path = p

    def reload(self) -> Run:
        """Forget what was read: the next access reads the files again (a run still being written)."""
        for name in ("log", "summary", "case", "frames", "dim"):
            self.__dict__.pop(name, None)
        return self

    def __repr__(self) -> str:
        s = self.summary
        status = s.get("status", "?") if s else "no summary.json (running or killed)"
        return f"<cdsim Run {str(self.path)!r}: {self.dim}D, {len(self.frames)} frame(s), {status}>"

    @cached_property
    def dim(self) -> int:
        return self._folder.dim

    @cached_property
    def log(self):
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(f"cdsim.load(...).log is a pandas DataFrame: pandas is not installed; {_PANDAS_HINT}") \
                from None
        p = self.path / "log.csv"
        if not p.exists():
            raise FileNotFoundError(f"{self.path}: no log.csv (the run folder holds no log yet)")
        text = p.read_text(encoding="utf-8")
        if not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]  # a row being written, or cut by a kill
        header = text.split("\n", 1)[0].split(",")
        if not header or header == [""]:
            return pd.DataFrame()
        text_cols = [c for c in header if c in TEXT_COLUMNS]
        numeric_na = {c: ["nan", "-nan", "NaN", ""] for c in header if c not in TEXT_COLUMNS}
        # exact decimals: pandas < 3 needs the round-trip parser, from 3 on it is the default (and the option
        # is deprecated)
        exact = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
        return pd.read_csv(io.StringIO(text), dtype={c: str for c in text_cols}, keep_default_na=False,
                           na_values=numeric_na, **exact)

    @cached_property
    def summary(self) -> dict | None:
        """summary.json, or None: no summary yet (the run is still going, or it was killed)."""
        return self._folder.summary()

    @cached_property
    def case(self):
        from cdsim.config import case_from_dict, load_case, parse_toml_text

        p = self.path / "case.toml"
        if p.exists():
            return load_case(p)
        text = self._folder.case_text
        if not text:
            raise FileNotFoundError(f"{self.path}: no case.toml and no checkpoint.h5 holding the case")
        return case_from_dict(parse_toml_text(text, str(self.path / "checkpoint.h5")))

    @cached_property
    def frames(self) -> Frames:
        return Frames(self._folder.frame_table(), self.dim)

    def frame(self, k: int = -1, as_mesh: bool = False):
        """Frame k (negative: from the end) as a dict (like ``frames[k]``), or with ``as_mesh=True`` as a
        ``meshio.Mesh``: the particle centres as vertices (points (N, 3), z = 0 in 2D, one ``vertex`` cell per
        particle) with point data ``radius`` (N,), ``velocity`` (N, 3), ``angular_velocity`` (N, 3) (2D:
        (0, 0, omega)) and ``id`` (N,); ``mesh.write("f.vtu")`` gives a file ParaView opens."""
        fr = self.frames[k]
        if not as_mesh:
            return fr
        import meshio

        n = fr["radius"].shape[0]
        pad = np.zeros((n, 3))

        def three(a):
            out = pad.copy()
            out[:, : a.shape[1]] = a
            return out

        w = fr["angular_velocity"]
        omega = three(w) if w.ndim == 2 else np.column_stack([np.zeros(n), np.zeros(n), w])
        return meshio.Mesh(three(fr["position"]), [("vertex", np.arange(n, dtype=np.int64).reshape(n, 1))],
                           point_data={"radius": fr["radius"], "velocity": three(fr["velocity"]),
                                       "angular_velocity": omega, "id": fr["id"]})

    def cell(self, k: int = -1) -> np.ndarray:
        """The cell matrix h (d, d) of frame k (columns = the cell vectors), read alone from the frame file."""
        with h5py.File(self.frames.path(k), "r") as f:
            return f["cell/h"][()]

    def state(self):
        """The run's latest complete state, checkpoint.h5 (after a finished run: the final state), as a
        :class:`cdsim.state.SimState`. Raises cdsim.io.checkpoint.NotAStateError when there is none."""
        from cdsim.io.checkpoint import load_state

        return load_state(self.path / "checkpoint.h5")[0]
