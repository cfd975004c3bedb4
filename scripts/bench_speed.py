#!/usr/bin/env python
"""Speed benchmark (issue 6): the same as ``cdsim bench speed``; see cdsim/bench_speed.py.

    python scripts/bench_speed.py [--quick] [--out DIR] [--sizes 1000 10000 100000] [--skip-jit]
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cdsim.bench_speed import main  # noqa: E402

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N = 10^3 and 10^4 only, fewer steps")
    ap.add_argument("--out", default=None, help="report folder (default runs/bench_speed[_quick])")
    ap.add_argument("--sizes", type=int, nargs="+", default=None)
    ap.add_argument("--skip-jit", action="store_true")
    a = ap.parse_args()
    out = a.out or ("runs/bench_speed_quick" if a.quick else "runs/bench_speed")
    main(quick=a.quick, out=out, sizes=a.sizes, skip_jit=a.skip_jit)
    print((Path(out) / "speed.md").read_text(encoding="utf-8"))
