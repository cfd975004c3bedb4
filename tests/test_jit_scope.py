"""A scene pays only for what it uses: the numba code a warmup compiles holds the kernels of that dimension and
thread count, and nothing more (cdsim/core/sweep.py chooses the solver's variant by argument types).

Each check runs in a fresh interpreter with an empty numba cache (NUMBA_CACHE_DIR in tmp_path): with every
kernel compiled there, a dispatcher's signatures list exactly the callers that reached it (a solve loaded from
the cache would not register its callees at all). A second interpreter on the same cache then loads the solve
signatures instead of compiling them: cache=True still works with the type-level variants."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: warm up (dim, threads) steps one after the other; after each, print the signatures of the dispatchers below,
#: as the dimension of their dimension tag / arrays, and the solve cache statistics
PROBE = r"""
import json, sys
from cdsim.core import contact, sweep
from cdsim.warmup import warmup

KERNELS = {"sweep_2d": sweep.sweep_2d, "sweep_3d": sweep.sweep_3d, "sweep_with": sweep.sweep_with,
           "sweep": sweep.sweep, "sweep_blocks": sweep.sweep_blocks, "strip_blocks": sweep.strip_blocks,
           "solve": sweep.solve, "sweep_reference": contact.sweep_reference}


def dims(sig):
    # the dimension of a signature: its dimension tag's length, else the width of its velocity array
    for t in sig:
        if type(t).__name__ == "UniTuple":
            return t.count
    for t in sig:
        if type(t).__name__ == "Array" and t.ndim == 2 and t.dtype.name == "float64":
            return "array2d"  # (sweep_2d / sweep_3d take no tag: any signature counts)
    return "other"


out = []
for step in json.loads(sys.argv[1]):
    warmup(*step)
    out.append({"step": step,
                "sigs": {k: [dims(s) for s in f.signatures] for k, f in KERNELS.items()},
                "solve_hits": sum(sweep.solve.stats.cache_hits.values()),
                "solve_misses": sum(sweep.solve.stats.cache_misses.values())})
print("PROBE" + json.dumps(out))
"""


def probe(cache: Path, steps):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), CDSIM_NUMBA_CACHE="1")
    r = subprocess.run([sys.executable, "-c", PROBE, json.dumps(steps)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("PROBE")][-1]
    return json.loads(line[len("PROBE"):])


@pytest.mark.parametrize("dim", [2, 3])
def test_warmup_compiles_only_the_kernels_of_its_dimension(tmp_path, dim):
    other = 5 - dim
    own_sweep, other_sweep = f"sweep_{dim}d", f"sweep_{other}d"
    # the two-thread path once, in 2D (where detection has its parallel kernel too): its compile is long
    steps = [[dim, 1], [dim, 2]] if dim == 2 else [[dim, 1]]
    res = probe(tmp_path, steps)
    sigs = res[0]["sigs"]
    # serial: one solve, one sweep, the specialised kernel of this dimension and only it
    assert sigs["solve"] == [dim] and sigs["sweep_with"] == [dim]
    assert len(sigs[own_sweep]) == 1
    assert sigs[other_sweep] == []            # no 3D sweep in a 2D scene (and vice versa)
    assert sigs["sweep_reference"] == []      # no generic reference sweep
    assert sigs["sweep"] == []                # no run-time dispatch
    assert sigs["sweep_blocks"] == [] and sigs["strip_blocks"] == []   # no parallel path with threads = 1
    assert res[0]["solve_misses"] == 1 and res[0]["solve_hits"] == 0   # compiled (an empty cache)
    if len(res) > 1:
        # threads = 2: the block-parallel solve as well (both stages), still this dimension only
        sigs = res[1]["sigs"]
        assert sigs["solve"] == [dim, dim]
        assert sigs["sweep_blocks"] == [dim] and len(sigs["strip_blocks"]) == 1
        assert sigs[other_sweep] == [] and sigs["sweep_reference"] == [] and sigs["sweep"] == []
        # the blocks' sweep from bstart[b] (int64) besides the serial forward sweep from 0 (a literal) of the
        # threads = 1 warmup before it (signatures accumulate in one interpreter)
        assert len(sigs[own_sweep]) == 2 and sigs["sweep_with"] == [dim, dim]
    # a new interpreter loads the solve from the cache and compiles nothing of the solver: with threads = 2 both
    # stages (stress- and strain-controlled) take the block-parallel solve, so it is the only solve it loads
    again = probe(tmp_path, steps[-1:])[0]
    assert again["solve_hits"] == 1 and again["solve_misses"] == 0
    assert again["sigs"][own_sweep] == [] and again["sigs"]["sweep_blocks"] == []
