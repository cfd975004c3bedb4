"""kill -9 + resume reaches the uninterrupted run's final state (docs/hard-cases.md, "Interrupt, kill -9 and resume").

    python scripts/kill9_resume_demo.py [--case configs/demo.toml] [--out /tmp/k9] [--kills 2]

Runs the case once uninterrupted (the reference), then again with SIGKILL sent at random moments
(`--kills` times, each after the previous resume started; the run is resumed with `cdsim resume` after each
kill), and compares: log.csv without its wall_time column, every snapshot array, the final checkpoint.
Exit 0 when all three are identical.
"""

from __future__ import annotations

import argparse
import csv
import io
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cdsim.io.checkpoint import load_state
from cdsim.io.snapshots import read_snapshots


def _log(run: Path) -> list[list[str]]:
    rows = list(csv.reader(io.StringIO((run / "log.csv").read_text())))
    k = rows[0].index("wall_time")
    return [r[:k] + r[k + 1:] for r in rows]


def _cdsim(*args: str) -> list[str]:
    return [sys.executable, "-m", "cdsim", *args]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="configs/demo.toml")
    ap.add_argument("--out", type=Path, default=Path("/tmp/k9"))
    ap.add_argument("--kills", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    shutil.rmtree(a.out, ignore_errors=True)
    ref, run = a.out / "ref", a.out / "run"
    common = ["--quiet", "--set", "output.checkpoint_every=500"]
    t0 = time.perf_counter()
    subprocess.run(_cdsim("run", a.case, "-o", str(ref), *common), check=True)
    t_ref = time.perf_counter() - t0
    print(f"$ cdsim run {a.case} -o {ref} {' '.join(common)}   # reference, {t_ref:.1f} s")
    cmd = _cdsim("run", a.case, "-o", str(run), *common)
    print(f"$ cdsim run {a.case} -o {run} {' '.join(common)} &")
    proc = subprocess.Popen(cmd)
    for k in range(a.kills):
        wait = rng.uniform(0.3, 0.8) * t_ref
        time.sleep(wait)
        if proc.poll() is not None:
            print(f"  (finished before kill {k + 1})")
            break
        proc.send_signal(signal.SIGKILL)
        rc = proc.wait()
        ck = load_state(run / "checkpoint.h5")[0].step if (run / "checkpoint.h5").exists() else None
        rows = len(_log(run)) - 1
        print(f"$ kill -9   # after {wait:.1f} s: exit {rc}, checkpoint at step {ck}, {rows} log rows on disk, "
              f"summary.json {'present' if (run / 'summary.json').exists() else 'absent'}")
        print(f"$ cdsim resume {run} --quiet" + (" &" if k + 1 < a.kills else ""))
        proc = subprocess.Popen(_cdsim("resume", str(run), "--quiet"))
    rc = proc.wait()
    print(f"  exit {rc}")
    same_log = _log(run) == _log(ref)
    fa, fb = read_snapshots(run), read_snapshots(ref)
    same_snaps = len(fa) == len(fb) and all(np.array_equal(x[k], y[k]) for x, y in zip(fa, fb, strict=True) for k in x)
    sa, sb = load_state(run / "checkpoint.h5")[0], load_state(ref / "checkpoint.h5")[0]
    same_state = all(np.array_equal(getattr(sa, k), getattr(sb, k)) for k in ("s", "v", "w", "h", "hdot"))
    print(f"log.csv: {len(_log(ref)) - 1} rows, identical but wall_time: {same_log}")
    print(f"snapshots: {len(fb)} frames, bitwise identical: {same_snaps}")
    print(f"final state (step {sb.step}) bitwise identical: {same_state}")
    return 0 if (rc == 0 and same_log and same_snaps and same_state) else 1


if __name__ == "__main__":
    sys.exit(main())
