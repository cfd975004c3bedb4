"""Run the accuracy harness: published granular physics and analytic CD results (docs/accuracy.md).

    python scripts/validate.py [--quick] [--out DIR] [--only CASE ...]

Same as ``cdsim bench accuracy``. Full size: about 30-60 minutes on 2 cores; --quick: a few minutes.
"""

import argparse
import sys

from cdsim.bench_accuracy import CASES, main

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--only", nargs="*", choices=CASES)
    a = ap.parse_args()
    out = a.out or ("runs/bench_accuracy_quick" if a.quick else "runs/bench_accuracy")
    checks = main(quick=a.quick, out=out, only=a.only)
    failed = [c for c in checks if c.passed is False]
    print(open(f"{out}/accuracy.md").read())
    sys.exit(1 if failed else 0)
