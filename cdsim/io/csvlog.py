"""log.csv: one row per log interval over all stages, fixed columns, flushed row by row.

Each row is written with a single write() and flushed, so a killed run leaves every earlier row intact
(the OS keeps what was written even if the process dies; at worst the last line is incomplete). On resume
the rows after the checkpoint's step (and an incomplete last line) are dropped, so the log of a resumed run
is the log of the uninterrupted one (but the wall_time column).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np


def _fmt(x) -> str:
    if isinstance(x, (bool, np.bool_)):
        return "1" if x else "0"
    if isinstance(x, (float, np.floating)):
        return repr(float(x))  # shortest round-trip repr: bitwise reproducible text ('nan', 'inf' too)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return str(x)


class CsvLog:
    def __init__(self, path: str | os.PathLike, columns: list[str], resume_after_step: int | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        if resume_after_step is not None and self.path.exists():
            kept = self._rows_up_to(int(resume_after_step))
            tmp = self.path.with_name(self.path.name + ".tmp")
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(self.columns)
                w.writerows(kept)
            os.replace(tmp, self.path)
            self._f = open(self.path, "a", encoding="utf-8", newline="")
        else:
            self._f = open(self.path, "w", encoding="utf-8", newline="")
            self._write_line(self.columns)

    def _rows_up_to(self, last_step: int) -> list[list[str]]:
        """The complete rows of the existing log with step <= last_step. A killed run may have left a
        partial last line (no newline): it is dropped, as is any row of the wrong width."""
        text = self.path.read_bytes().decode("utf-8", errors="replace")
        text = text[: text.rfind("\n") + 1]  # only complete lines
        reader = csv.reader(io.StringIO(text, newline=""))
        header = next(reader, None)
        if header != self.columns:
            raise ValueError(f"{self.path}: columns differ from this run's; cannot resume into it")
        kept = []
        for row in reader:
            if len(row) != len(self.columns):
                continue
            try:
                step = int(row[0])
            except ValueError:
                continue
            if step <= last_step:
                kept.append(row)
        return kept

    def _write_line(self, values) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        self._f.write(buf.getvalue())
        self._f.flush()

    def write(self, row: dict) -> None:
        self._write_line([_fmt(row.get(c, "")) for c in self.columns])

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
