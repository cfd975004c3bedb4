#!/usr/bin/env bash
# One cdsim run per friction coefficient: a plain bash loop over --set and -o, checking exit codes.
#
#   scripts/batch_loop.sh                                  # configs/demo.toml at mu = 0.1 0.3 0.5
#   FRICTIONS="0 0.2 0.4" ROOT=runs/mu scripts/batch_loop.sh --set particles.count=200
#
# Produces $ROOT/friction=<mu>/ (a complete run folder each: case.toml with the overridden friction,
# log.csv, snapshots, checkpoint.h5, summary.json). Extra arguments go to every `cdsim run`.
# Run it again and the finished runs (summary.json with exit_code 0) are skipped, interrupted ones
# (exit 130/143) resumed, failed ones run again. Exit status: 0 all runs succeeded, 1 some failed,
# 2 bad input (stops at once: every run would fail the same way), 130/143 interrupted.
set -u -o pipefail

CASE=${CASE:-configs/demo.toml}
ROOT=${ROOT:-runs/batch_friction}
FRICTIONS=${FRICTIONS:-"0.1 0.3 0.5"}
CDSIM=${CDSIM:-cdsim}

# the exit code recorded in a run folder's summary.json ("" when there is none)
recorded_exit() {
    [ -f "$1/summary.json" ] || return 0
    python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["exit_code"])' "$1/summary.json" 2>/dev/null
}

# compile the numba kernels once (or load them from the cache) before the loop
$CDSIM warmup || exit 1

failed=()
for mu in $FRICTIONS; do
    out="$ROOT/friction=$mu"
    case "$(recorded_exit "$out")" in
        0)
            echo "friction=$mu: done before, skipped ($out)"
            continue ;;
        130|143)
            echo "friction=$mu: interrupted before, resuming"
            $CDSIM resume --quiet "$out" ;;
        *)
            echo "friction=$mu: running -> $out"
            $CDSIM run "$CASE" --quiet --overwrite --set "contact.friction=$mu" -o "$out" "$@" ;;
    esac
    rc=$?
    case $rc in
        0) echo "friction=$mu: ok" ;;
        2) echo "friction=$mu: bad input (exit 2): fix the case or the overrides" >&2; exit 2 ;;
        130|143) echo "interrupted (exit $rc): run the script again to resume" >&2; exit $rc ;;
        3) echo "friction=$mu: a stage reached its safety limit (exit 3), see $out/summary.json" >&2
           failed+=("$mu") ;;
        *) echo "friction=$mu: failed (exit $rc), see $out/summary.json" >&2
           failed+=("$mu") ;;
    esac
done

if [ ${#failed[@]} -gt 0 ]; then
    echo "failed: friction = ${failed[*]}" >&2
    exit 1
fi
echo "all runs succeeded: $ROOT"
