"""Read a run folder (case.toml, log.csv, snapshots, summary.json, checkpoint.h5) for post-processing.

Only the run folder is read, never the case file it came from, so a copied or moved folder works the
same. A run that is still being written (or that crashed) is fine too:

- ``log.csv`` is flushed row by row: a last line without its end-of-line (a row being written) and any
  row with the wrong number of fields are skipped, never an error;
- the snapshot list is re-read from ``snapshots.h5`` on every call (the writer replaces it atomically
  after each new frame), so frames added meanwhile show up; when the master is missing or unreadable the
  ``snapshots.d/frame_*.h5`` files are used directly;
- ``summary.json`` exists only once the run has ended; ``checkpoint.h5`` is replaced atomically.

Nothing here imports the solver: numpy, h5py and the standard library only.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from cdsim.io.snapshots import read_frame

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

__all__ = ["RunFolder", "RunLog", "NotARunError", "read_log", "run_info", "format_info", "json_clean", "column_unit"]

# Columns of log.csv that are text, not numbers (everything else is parsed as float).
TEXT_COLUMNS = ("stage", "event")
_FRAME_RE = re.compile(r"^frame_(\d{6,})\.h5$")


class NotARunError(ValueError):
    """The path is neither a cdsim run folder nor a cdsim checkpoint."""


#: log.csv columns with an energy (per unit thickness in 2D): J/m in 2D, J in 3D
ENERGY_COLUMNS = ("kinetic_energy", "translational_energy", "cell_kinetic_energy", "work_stress", "work_strain",
                  "dissipation_friction", "dissipation_inelastic", "dissipation_cell", "work_correction")


def column_unit(name: str, dim: int = 2) -> str:
    """The SI unit of a log.csv column (the table of docs/run-folder.md); "–" for a dimensionless quantity,
    a count or a flag. 2D quantities are per unit thickness: energies in J/m (3D: J)."""
    if name in ENERGY_COLUMNS:
        return "J/m" if dim == 2 else "J"
    if name in ("time", "wall_time"):
        return "s"
    if name in ("p", "q") or name.startswith("stress_"):
        return "Pa"
    if name == "max_overlap" or name.startswith("h_"):
        return "m"
    if name.startswith("strain_rate_"):
        return "1/s"
    return "–"


@dataclass
class RunLog:
    """log.csv as columns: ``columns`` (header order), ``data[name]`` a float array (text columns: a list)."""

    columns: list[str]
    data: dict
    skipped: int = 0          # malformed or partial rows that were dropped

    def __len__(self) -> int:
        return len(self.data[self.columns[0]]) if self.columns else 0

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __getitem__(self, name: str):
        return self.data[name]

    def last(self) -> dict:
        """The last row as a dict of Python scalars ({} for an empty log)."""
        if not len(self):
            return {}
        out = {}
        for c in self.columns:
            v = self.data[c][-1]
            out[c] = v if isinstance(v, str) else float(v)
        return out

    def stage_spans(self) -> list[dict]:
        """Consecutive runs of ``stage_index``: index, name, first and last row, first and last step/time."""
        if not len(self) or "stage_index" not in self.data:
            return []
        si = np.asarray(self.data["stage_index"])
        names = self.data.get("stage", [""] * len(self))
        spans = []
        start = 0
        for r in range(1, len(si) + 1):
            if r == len(si) or si[r] != si[start]:
                spans.append({
                    "index": int(si[start]), "name": names[start], "row_first": start, "row_last": r - 1,
                    "step_first": int(self.data["step"][start]), "step_last": int(self.data["step"][r - 1]),
                    "time_first": float(self.data["time"][start]), "time_last": float(self.data["time"][r - 1]),
                })
                start = r
        return spans


def _to_float(text: str) -> float:
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_log(path: str | os.PathLike) -> RunLog:
    """Read log.csv, tolerating a partial last line and malformed rows (counted in ``skipped``)."""
    path = Path(path)
    with open(path, encoding="utf-8", newline="") as f:
        text = f.read()
    lines = text.split("\n")
    if not text.endswith("\n"):
        # the last line has no end-of-line yet: a row being written (or cut by a crash)
        partial = lines.pop()
        skipped = 1 if partial.strip() else 0
    else:
        lines.pop()  # the empty string after the final "\n"
        skipped = 0
    rows = list(csv.reader(lines))
    if not rows:
        return RunLog([], {}, skipped)
    header = [c.strip() for c in rows[0]]
    good = []
    for row in rows[1:]:
        if len(row) != len(header):
            skipped += 1
            continue
        good.append(row)
    data = {}
    for k, name in enumerate(header):
        col = [r[k] for r in good]
        data[name] = col if name in TEXT_COLUMNS else np.array([_to_float(x) for x in col], dtype=float)
    return RunLog(header, data, skipped)


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


class RunFolder:
    """A run folder, or a lone ``checkpoint.h5`` (then only ``case``/``checkpoint`` are available).

    Every accessor re-reads its file, so a run being written can be polled.
    """

    def __init__(self, path: str | os.PathLike):
        p = Path(path)
        if p.is_file():
            self.checkpoint_path = p
            self.path = p.parent
            self.is_checkpoint_only = True
            if not _is_checkpoint(p):
                raise NotARunError(f"{p} is a file but not a cdsim checkpoint (HDF5 with format='cdsim-state')")
        elif p.is_dir():
            self.path = p
            self.checkpoint_path = p / "checkpoint.h5"
            self.is_checkpoint_only = False
            known = ("case.toml", "log.csv", "snapshots.h5", "summary.json", "checkpoint.h5", "snapshots.d")
            if not any((p / f).exists() for f in known):
                raise NotARunError(f"{p} is not a cdsim run folder (none of {', '.join(known)})")
        else:
            raise NotARunError(f"{p}: no such file or folder")

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    # ------------------------------------------------------------------ files
    def file(self, name: str) -> Path:
        return self.path / name

    def has(self, name: str) -> bool:
        return (not self.is_checkpoint_only) and (self.path / name).exists()

    # ------------------------------------------------------------------ case
    @property
    def case_text(self) -> str:
        if self.has("case.toml"):
            return self.file("case.toml").read_text(encoding="utf-8")
        ck = self.checkpoint_attrs()
        return ck.get("case_toml", "") if ck else ""

    @property
    def case(self) -> dict:
        """The resolved case as a plain dict (parsed TOML, not validated: any cdsim version reads)."""
        if self.has("case.toml"):
            return _read_toml(self.file("case.toml"))
        text = self.case_text
        try:
            return tomllib.loads(text) if text else {}
        except tomllib.TOMLDecodeError:
            return {}

    def stage_names(self) -> list[str]:
        stages = self.case.get("stages", [])
        return [s.get("name") or f"stage{k}" for k, s in enumerate(stages)]

    @property
    def dim(self) -> int:
        c = self.case
        if c.get("simulation", {}).get("dimension"):
            return int(c["simulation"]["dimension"])
        s = self.summary()
        if s and s.get("dimension"):
            return int(s["dimension"])
        return 2

    # ------------------------------------------------------------------ log / summary
    def log(self) -> RunLog:
        if not self.has("log.csv"):
            raise FileNotFoundError(f"{self.path}: no log.csv")
        return read_log(self.file("log.csv"))

    def summary(self) -> dict | None:
        """summary.json (present once the run ended, whatever the outcome), or None."""
        if not self.has("summary.json"):
            return None
        try:
            return json.loads(self.file("summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None

    def seconds_since_update(self) -> float | None:
        """Age of the newest of log.csv / snapshots.h5 / checkpoint.h5 (a hint whether a run is alive)."""
        ages = []
        for name in ("log.csv", "snapshots.h5", "checkpoint.h5"):
            if self.has(name):
                ages.append(time.time() - self.file(name).stat().st_mtime)
        return min(ages) if ages else None

    # ------------------------------------------------------------------ checkpoint
    def checkpoint_attrs(self) -> dict | None:
        """Root attributes of checkpoint.h5 (step, time, stage, ...) plus n_particles and case_toml."""
        p = self.checkpoint_path
        if not p.exists():
            return None
        try:
            with h5py.File(p, "r") as f:
                if f.attrs.get("format") != "cdsim-state":
                    return None
                out = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
                for k, v in out.items():
                    if isinstance(v, bytes):
                        out[k] = v.decode()
                if "particles/ids" in f:
                    out["n_particles"] = int(f["particles/ids"].shape[0])
                if "cell/h" in f:
                    out["h"] = f["cell/h"][()].tolist()
                if "case_toml" in f:
                    raw = f["case_toml"][()]
                    out["case_toml"] = raw.decode() if isinstance(raw, bytes) else str(raw)
                if "pairs" in f:
                    try:
                        pn = _pair_impulses(f)[0]
                    except KeyError:
                        pn = np.zeros(0)
                    out["n_pairs"] = int(f["pairs"].attrs.get("n", pn.shape[0]))
                    out["n_force_bearing"] = int(np.count_nonzero(pn > 0))
                try:
                    out["state"] = _checkpoint_observables(f, out)
                except (KeyError, ValueError, np.linalg.LinAlgError):
                    out["state"] = {}
                return out
        except OSError:
            return None

    def load_checkpoint(self):
        """The full state via cdsim.io.checkpoint.load_state: (SimState, attributes)."""
        from cdsim.io.checkpoint import load_state

        return load_state(self.checkpoint_path)

    # ------------------------------------------------------------------ snapshots
    def frame_table(self) -> list[dict]:
        """One dict per listed frame: index, path (absolute), step, time, stage, n_particles, n_contacts."""
        if self.is_checkpoint_only:
            return []
        master = self.file("snapshots.h5")
        if master.exists():
            try:
                return self._frames_from_master(master)
            except (OSError, KeyError, ValueError):
                pass  # being replaced right now, or damaged: fall back to the frame files
        return self._frames_from_files()

    def _frames_from_master(self, master: Path) -> list[dict]:
        with h5py.File(master, "r") as f:
            if f.attrs.get("format") != "cdsim-snapshots":
                raise ValueError("not a cdsim snapshot master")
            group = f["frames"]
            names = sorted(group.keys(), key=int)
            cols = {k: f[k][()] for k in ("step", "time", "stage", "n_particles", "n_contacts") if k in f}
            out = []
            for k, name in enumerate(names):
                link = group.get(name, getlink=True)
                rel = link.filename if isinstance(link, h5py.ExternalLink) else None
                if rel is None:
                    raise ValueError("frame is not an external link")
                out.append({"index": k, "path": self.path / rel,
                            **{c: (float(v[k]) if c == "time" else int(v[k])) for c, v in cols.items()}})
        return out

    def _frames_from_files(self) -> list[dict]:
        d = self.file("snapshots.d")
        if not d.is_dir():
            return []
        found = sorted((int(m.group(1)), e) for e in os.listdir(d) if (m := _FRAME_RE.match(e)))
        out = []
        for k, (_, name) in enumerate(found):
            p = d / name
            try:
                with h5py.File(p, "r") as f:
                    a = f.attrs
                    out.append({"index": k, "path": p, "step": int(a["step"]), "time": float(a["time"]),
                                "stage": int(a["stage"]), "n_particles": int(a["n_particles"]),
                                "n_contacts": int(a["n_contacts"])})
            except (OSError, KeyError):
                break  # a frame being written: the series ends before it
        return out

    def n_frames(self) -> int:
        return len(self.frame_table())

    def frame(self, k: int = -1) -> dict:
        """Snapshot ``k`` (0-based; negative counts from the end, -1 = last) as read_snapshots gives it.

        Keys: index, step, time, stage, dim, position (N, d), radius, velocity (N, d), angular_velocity,
        id, contact_a, contact_b (nc, d), normal_force, tangential_force, particle_i, particle_j, h (d, d), and
        mass, hdot when the frame has them (cdsim.io.snapshots.read_frame).
        """
        table = self.frame_table()
        if not table:
            raise FileNotFoundError(f"{self.path}: no snapshots")
        n = len(table)
        if not -n <= k < n:
            raise IndexError(f"snapshot {k} out of range: the run has {n} snapshots (0..{n - 1}, or -1 = last)")
        row = table[k]
        with h5py.File(row["path"], "r") as f:
            d = int(f.attrs["dim"])
        return {"index": row["index"], "dim": d, **read_frame(row["path"], d)}


def _pair_impulses(f: h5py.File) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The pairs' impulses of a checkpoint in the contact frame: P_n (n,), the tangential part (n, d - 1)
    and the 3D tangent t1 (n, 3) (None in 2D / when absent). Checkpoint format 2 stores ``P`` (n, d) =
    [P_n, P_t] (2D, along t = z x n) or [P_n, P_t1, P_t2] (3D, t2 = n x t1) and ``tangent``; format 1
    (2D) stored ``Pn`` and ``Pt``."""
    g = f["pairs"]
    if "P" in g:
        P = g["P"][()]
        P = P.reshape(len(P), -1)
        tangent = g["tangent"][()] if "tangent" in g else None
        return P[:, 0], P[:, 1:], tangent
    return g["Pn"][()], g["Pt"][()].reshape(-1, 1), None


def _checkpoint_observables(f: h5py.File, attrs: dict) -> dict:
    """Packing fraction (2D: pi r^2, 3D: 4/3 pi r^3 over det h), coordination and the contact stress of a
    checkpoint's state (tensor, p, q; 3D: q = sqrt(3 J2)).

    Forces are the stored impulses over ``dt_prev``; the kinetic part of the stress is left out. The contact
    frame is rebuilt from the current branch vectors: n = l / |l|, 2D t = (-n_y, n_x); 3D t1 = the stored
    tangent projected on the plane normal to n, t2 = n x t1 (cdsim/core/contact.py). Without a stored 3D
    tangent only p is given (the trace needs the normal impulses only: tr(f (x) l) = f_n |l|).
    """
    h = f["cell/h"][()]
    d = h.shape[0]
    r = f["particles/radius"][()]
    V = abs(float(np.linalg.det(h)))
    n = len(r)
    vol = np.pi * r**2 if d == 2 else 4.0 / 3.0 * np.pi * r**3
    out = {"packing_fraction": float(vol.sum() / V)}
    pn, pt, tangent = _pair_impulses(f)
    pos = pn > 0
    out["n_contacts"] = int(pos.sum())
    out["coordination"] = 2.0 * out["n_contacts"] / n if n else float("nan")
    dt = float(attrs.get("dt_prev") or 0.0)
    if dt > 0 and pos.any():
        s = f["particles/s"][()]
        pi, pj = f["pairs/pi"][()][pos].astype(int), f["pairs/pj"][()][pos].astype(int)
        shift = f["pairs/shift"][()][pos]
        l = (s[pj] + shift - s[pi]) @ h.T
        nn = l / np.linalg.norm(l, axis=1)[:, None]
        if d == 2:
            t = np.stack([-nn[:, 1], nn[:, 0]], axis=1)
            fv = (pn[pos][:, None] * nn + pt[pos][:, :1] * t) / dt
        elif tangent is not None:
            t1 = tangent[pos] - np.sum(tangent[pos] * nn, axis=1)[:, None] * nn
            t1 /= np.maximum(np.linalg.norm(t1, axis=1), 1e-300)[:, None]
            t2 = np.cross(nn, t1)
            fv = (pn[pos][:, None] * nn + pt[pos][:, :1] * t1 + pt[pos][:, 1:2] * t2) / dt
        else:
            p = float(np.sum(pn[pos] / dt * np.linalg.norm(l, axis=1)) / (3.0 * V))
            out.update(p=p, stress_note="3D: p only (no tangent frame stored), contact part, no kinetic part")
            return out
        sig = np.einsum("ci,cj->ij", fv, l) / V
        sym = 0.5 * (sig + sig.T)
        ev = np.linalg.eigvalsh(sym)
        p = float(np.trace(sym) / d)
        if d == 2:
            q = float((ev[-1] - ev[0]) / 2)
            stress = {"xx": float(sym[0, 0]), "yy": float(sym[1, 1]), "xy": float(sym[0, 1])}
        else:
            dev = sym - p * np.eye(3)
            q = float(np.sqrt(1.5 * np.sum(dev * dev)))      # sqrt(3 J2)
            stress = {k: float(sym["xyz".index(k[0]), "xyz".index(k[1])]) for k in ("xx", "yy", "zz", "xy", "xz", "yz")}
        out.update(p=p, q=q, q_over_p=q / p if p else float("nan"), stress=stress,
                   stress_note="contact part only (impulses / dt_prev), no kinetic part"
                   + ("; q = sqrt(3 J2)" if d == 3 else ""))
    return out


def json_clean(o):
    """``o`` with numpy scalars as Python ones and NaN / Inf as None (strict JSON)."""
    if isinstance(o, dict):
        return {k: json_clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_clean(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def _is_checkpoint(p: Path) -> bool:
    try:
        with h5py.File(p, "r") as f:
            return f.attrs.get("format") == "cdsim-state"
    except OSError:
        return False


# --------------------------------------------------------------------------- cdsim info
def _end_reasons_from_log(log: RunLog) -> dict[int, str]:
    """stage index -> reason, from the ``stage_end:<reason>`` events of log.csv."""
    out = {}
    if "event" not in log or "stage_index" not in log:
        return out
    for ev, si in zip(log["event"], log["stage_index"], strict=True):
        for part in (ev or "").split(";"):
            if part.startswith("stage_end:"):
                out[int(si)] = part.split(":", 1)[1]
    return out


def run_info(path: str | os.PathLike) -> dict:
    """What ``cdsim info`` prints, as a dict: from summary.json when the run ended, else from log.csv,
    checkpoint.h5 and the snapshots (a run still going, crashed or killed)."""
    rf = RunFolder(path)
    case = rf.case
    names = rf.stage_names()
    info: dict = {"path": str(rf.path if not rf.is_checkpoint_only else rf.checkpoint_path),
                  "kind": "checkpoint" if rf.is_checkpoint_only else "run folder",
                  "dimension": rf.dim, "case_stages": names}
    parts = case.get("particles", {})
    info["case"] = {
        "count": parts.get("count"), "from": parts.get("from"),
        "friction": case.get("contact", {}).get("friction"), "dt": case.get("simulation", {}).get("dt"),
        "seed": case.get("simulation", {}).get("seed"),
        "stages": [{"name": n, "until": s.get("until", {}),
                    "control": {k: v for k, v in s.get("control", {}).items()}}
                   for n, s in zip(names, case.get("stages", []), strict=True)],
    }
    ck = rf.checkpoint_attrs()
    if ck:
        info["checkpoint"] = {k: ck.get(k) for k in ("step", "time", "stage", "stage_step", "n_particles",
                                                     "n_remaps", "cdsim_version", "h", "n_force_bearing")}
    summary = None if rf.is_checkpoint_only else rf.summary()
    log = None
    if not rf.is_checkpoint_only and rf.has("log.csv"):
        try:
            log = rf.log()
        except OSError:
            log = None
    frames = rf.frame_table()
    info["snapshots"] = {"frames": len(frames), "last_step": frames[-1]["step"] if frames else None,
                         "last_time": frames[-1]["time"] if frames else None}
    if summary:
        info["source"] = "summary.json"
        info["status"] = summary.get("status")
        info["exit_code"] = summary.get("exit_code")
        info["message"] = summary.get("message", "")
        info["events"] = summary.get("events", [])
        info["n_particles"] = summary.get("n_particles")
        info["steps"] = summary.get("steps")
        info["time"] = summary.get("time")
        info["cdsim_version"] = summary.get("cdsim_version")
        info["stages"] = [{"index": s["index"], "name": s["name"], "steps": s.get("steps"), "time": s.get("time"),
                           "end_reason": s.get("end_reason"), "strain": s.get("strain", {})}
                          for s in summary.get("stages", [])]
        fin = summary.get("final", {})
        info["final"] = {k: fin.get(k) for k in ("stress", "p", "q", "q_over_p", "packing_fraction", "coordination",
                                                  "n_contacts", "strain", "h") if k in fin}
        info["timings"] = summary.get("timings", {})
    else:
        info["source"] = "log.csv + checkpoint.h5" if log is not None else "checkpoint.h5"
        age = rf.seconds_since_update()
        info["seconds_since_update"] = age
        if rf.is_checkpoint_only:
            info["status"] = "checkpoint only (no summary.json or log.csv read)"
        else:
            info["status"] = ("running?" if age is not None and age < 60 else "incomplete") + " (no summary.json)"
        info["exit_code"] = None
        info["n_particles"] = (ck or {}).get("n_particles") or (frames[-1]["n_particles"] if frames else None) \
            or parts.get("count")
        stages = []
        if log is not None and len(log):
            reasons = _end_reasons_from_log(log)
            for sp in log.stage_spans():
                r = sp["row_last"]
                strain = {c[len("stage_strain_"):]: float(log[c][r]) for c in log.columns
                          if c.startswith("stage_strain_")}
                stages.append({"index": sp["index"], "name": sp["name"], "end_reason": reasons.get(sp["index"],
                               "(not ended)"), "last_step": sp["step_last"], "strain": strain})
            last = log.last()
            info["steps"] = int(last["step"])
            info["time"] = last["time"]
            info["final"] = {k: last[k] for k in ("p", "q", "q_over_p", "packing_fraction", "coordination",
                                                  "n_contacts") if k in last}
            info["final"]["stress"] = {c[len("stress_"):]: last[c] for c in log.columns if c.startswith("stress_")}
            info["final"]["strain"] = {c[len("strain_"):]: last[c] for c in log.columns
                                       if c.startswith("strain_") and not c.startswith("strain_rate")}
            info["timings"] = {"wall_time_at_last_row_s": last.get("wall_time")}
            info["log_rows"] = len(log)
            info["log_skipped_rows"] = log.skipped
        elif ck:
            info["steps"] = ck.get("step")
            info["time"] = ck.get("time")
            k = int(ck.get("stage", 0))
            stages = [{"index": i, "name": n, "end_reason": "done" if i < k else "(in progress)"}
                      for i, n in enumerate(names[: k + 1])]
            info["final"] = {"h": ck.get("h"), **(ck.get("state") or {})}
        info["stages"] = stages
    info["resume"] = _resume_hint(rf, info, ck, len(names))
    return info


def _resume_hint(rf: RunFolder, info: dict, ck: dict | None, n_stages: int) -> str | None:
    """How to go on with an unfinished run (None for a finished one or a lone checkpoint)."""
    if rf.is_checkpoint_only:
        return None
    import shlex

    run = shlex.quote(str(rf.path))
    case = shlex.quote(str(rf.path / "case.toml"))
    status = info.get("status") or ""
    left = ck is not None and ck.get("stage") is not None and int(ck["stage"]) < n_stages
    how = f"`cdsim resume {run}` (or `cdsim run {case} -o {run} --resume`)"
    at = f"checkpoint.h5, step {ck.get('step')}" if ck else ""
    if status == "completed":
        return None
    if status == "failed":
        return (f"the run failed: {how} would restart from the last good state ({at}) and, the run being "
                "deterministic, fail at the same step; change the case (a smaller dt, more solver.max_iterations) "
                f"and run it again with --overwrite") if ck else None
    if not rf.has("checkpoint.h5"):
        return f"no checkpoint.h5 to continue from: `cdsim run {case} -o {run} --resume` starts the run again"
    if not left:
        return None
    if status == "limit_reached":
        # `run --resume` leaves a run that stopped at a limit with on_limit = "stop" as it is (run_or_resume)
        return f"to run the stages that were not run: `cdsim resume {run}`, from {at}"
    if status.startswith("running?"):
        return f"if it is no longer running (killed), continue it with {how}, from {at}"
    return f"to continue it: {how}, from {at}"


def _g(v, fmt=".5g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, fmt)
    return str(v)


#: units of the case values that ``cdsim info`` shows (SI, as the case): until and control keys
_CASE_UNITS = {"time": "s", "max_time": "s", "stress": "Pa", "strain_rate": "1/s"}


def _u(v, unit: str, fmt: str = ".5g") -> str:
    """A value and its unit ("-" when unknown)."""
    text = _g(v, fmt)
    return text if text == "-" or not unit else f"{text} {unit}"


def format_info(info: dict) -> str:
    """The text of ``cdsim info``: every number with its unit (SI; 2D quantities per unit thickness)."""
    lines = [f"{info['kind']}: {info['path']}"]
    c = info["case"]
    lines.append(f"case: {info['dimension']}D, {_g(info.get('n_particles'))} grains"
                 + (f" (case count {c['count']})" if c.get("count") and c["count"] != info.get("n_particles") else "")
                 + f", friction {_g(c.get('friction'))}, dt {_u(c.get('dt'), 's')}, seed {_g(c.get('seed'))}"
                 + (f", from {c['from']}" if c.get("from") else ""))
    for s in c.get("stages", []):
        ctl = ", ".join(f"{k} " + "/".join(f"{a}={_u(b, _CASE_UNITS.get(a, ''))}" for a, b in v.items())
                        for k, v in s["control"].items())
        until = ", ".join(f"{k}={_u(v, _CASE_UNITS.get(k, ''))}" for k, v in s["until"].items()
                          if k not in ("stress_tolerance", "kinetic_tolerance", "hold_steps") and v is not False)
        lines.append(f"  stage {s['name']}: until {until}; control {ctl}")
    st = info.get("status")
    ec = info.get("exit_code")
    lines.append(f"status: {st}" + (f" (exit {ec})" if ec is not None else "")
                 + (f": {info['message']}" if info.get("message") else "") + f"   [from {info['source']}]")
    if info.get("seconds_since_update") is not None:
        lines.append(f"  files last updated {info['seconds_since_update']:.0f} s ago")
    for e in info.get("events", []):
        lines.append(f"  event: {e}")
    lines.append(f"steps {_g(info.get('steps'))}, time {_u(info.get('time'), 's')}")
    lines.append(f"stages reached: {len(info.get('stages', []))} of {len(info['case_stages'])}")
    for s in info.get("stages", []):
        strain = ", ".join(f"{k} {v:+.4f}" for k, v in (s.get("strain") or {}).items() if v is not None)
        steps = (f"{s['steps']} steps" if s.get("steps") is not None
                 else f"to step {s['last_step']}" if s.get("last_step") is not None else "")
        if s.get("time") is not None:
            steps += f", {_u(s['time'], 's', '.4g')}"
        lines.append(f"  {s['index']} {s['name']:<14} {steps:<24} end: {s.get('end_reason') or '-':<13}"
                     + (f" strain [–]: {strain}" if strain else ""))
    f = info.get("final", {})
    if f.get("p") is not None or f.get("packing_fraction") is not None:
        stress = ", ".join(f"{k} {_g(v)}" for k, v in (f.get("stress") or {}).items())
        lines.append(f"final: p {_u(f.get('p'), 'Pa')}, q {_u(f.get('q'), 'Pa')}, "
                     f"q/p {_g(f.get('q_over_p'), '.4f')}, "
                     f"packing fraction {_g(f.get('packing_fraction'), '.4f')}, z {_g(f.get('coordination'), '.3f')}, "
                     f"contacts {_g(f.get('n_contacts'))}" + (f"\n       stress [Pa]: {stress}" if stress else ""))
        if f.get("strain"):
            lines.append("       strain from the start [–]: "
                         + ", ".join(f"{k} {v:+.4f}" for k, v in f["strain"].items() if v is not None))
    sn = info["snapshots"]
    if sn["frames"]:
        lines.append(f"snapshots: {sn['frames']} (last at step {sn['last_step']}, t {_u(sn['last_time'], 's')})")
    if info.get("checkpoint"):
        ck = info["checkpoint"]
        lines.append(f"checkpoint: step {ck.get('step')}, t {_u(ck.get('time'), 's')}, stage index {ck.get('stage')}, "
                     f"{ck.get('n_particles')} grains")
    t = info.get("timings") or {}
    if "total_s" in t:
        lines.append(f"timings: total {t['total_s']:.2f} s (JIT/cache {t.get('jit_s', 0):.2f} s, simulation "
                     f"{t.get('simulation_s', 0):.2f} s, {t.get('steps_per_s') or 0:.1f} steps/s)")
    elif t.get("wall_time_at_last_row_s") is not None:
        lines.append(f"timings: {t['wall_time_at_last_row_s']:.2f} s of wall time at the last log row")
    if info.get("resume"):
        lines.append(f"resume: {info['resume']}")
    return "\n".join(lines)
