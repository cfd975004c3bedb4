#!/usr/bin/env bash
# One cdsim run per friction coefficient: a plain bash loop over --set and -o, checking exit codes.
#
#   scripts/batch_loop.sh                                  # configs/demo.toml at mu = 0.1 0.3 0.5
#   FRICTIONS="0 0.2 0.4" ROOT=runs/mu scripts/batch_loop.sh --set particles.count=200
#
# Produces $ROOT/friction=<mu>/ (a complete run folder each: case.toml with the overridden friction,
# log.csv, snapshots, checkpoint.h5, summary.json). Extra arguments go to every `cdsim run`.
# Every value is run with `cdsim run CASE --resume`, which compares the folder's case.toml with the case
# asked for (CASE, the friction, the extra arguments, the cdsim defaults): the same case finished before is
# left as it is (nothing recomputed; its recorded exit code counts), the same case interrupted, killed or
# failed is resumed from its checkpoint.h5 (the last good state), an empty folder is run. A folder holding
# another case (CASE or the overrides changed since) is refused by --resume; if the new case is valid
# (`cdsim validate`), the script then runs it afresh with --overwrite: a rerun never keeps a stale result.
# Exit status: 0 all runs succeeded, 1 some failed, 2 bad input (stops at once: every run would fail the
# same way), 130/143 interrupted.
set -u -o pipefail

CASE=${CASE:-configs/demo.toml}
ROOT=${ROOT:-runs/batch_friction}
FRICTIONS=${FRICTIONS:-"0.1 0.3 0.5"}
CDSIM=${CDSIM:-cdsim}

# the --set options among the extra arguments (for `cdsim validate`, which takes no run options)
sets=()
args=("$@")
for ((k = 0; k < ${#args[@]}; k++)); do
    case ${args[k]} in
        --set) sets+=(--set "${args[k + 1]:-}"); k=$((k + 1)) ;;
        --set=*) sets+=("${args[k]}") ;;
    esac
done

# compile the numba kernels once (or load them from the cache) before the loop
$CDSIM warmup || exit 1

failed=()
for mu in $FRICTIONS; do
    out="$ROOT/friction=$mu"
    echo "friction=$mu: -> $out"
    $CDSIM run "$CASE" --quiet --resume --set "contact.friction=$mu" -o "$out" "$@"
    rc=$?
    if [ "$rc" -eq 2 ] && [ -f "$out/case.toml" ] &&
        $CDSIM validate "$CASE" --set "contact.friction=$mu" ${sets[@]+"${sets[@]}"} >/dev/null 2>&1; then
        # a valid case that --resume refused: the folder holds a run of another case (CASE, the overrides or the
        # defaults changed since), or one it cannot continue. Replace it with the run of this case.
        echo "friction=$mu: $out holds a run that --resume cannot continue (message above): running it afresh" >&2
        $CDSIM run "$CASE" --quiet --overwrite --set "contact.friction=$mu" -o "$out" "$@"
        rc=$?
    fi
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
