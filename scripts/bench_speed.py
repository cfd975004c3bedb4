#!/usr/bin/env python
"""Speed benchmark (issues 6, 12): the same as ``cdsim bench speed``; see cdsim/bench_speed.py.

    python scripts/bench_speed.py [--dimension 3] [--quick] [--out DIR] [--sizes 1000 10000 100000] [--skip-jit]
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
    ap.add_argument("--dimension", type=int, choices=(2, 3), default=2, help="2 (disks) or 3 (spheres)")
    a = ap.parse_args()
    tag = "" if a.dimension == 2 else f"_{a.dimension}d"
    out = a.out or (f"runs/bench_speed{tag}_quick" if a.quick else f"runs/bench_speed{tag}")
    main(quick=a.quick, out=out, sizes=a.sizes, skip_jit=a.skip_jit, dim=a.dimension)
    print((Path(out) / "speed.md").read_text(encoding="utf-8"))
