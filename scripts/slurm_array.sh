#!/bin/bash
# A Slurm job array: one cdsim run per array index, the friction coefficient chosen by the index.
#
#   cdsim warmup                       # once, on the login node: fills the numba cache for all tasks
#   mkdir -p logs && sbatch scripts/slurm_array.sh
#   sbatch scripts/slurm_array.sh      # again later: finished tasks exit at once, timed-out ones resume,
#                                      # tasks whose case changed (CASE, --set, defaults) run afresh
#
# Produces runs/array_friction/friction=<mu>/ (a complete run folder per task) and one Slurm log per
# task in logs/. The job's exit code (sacct -j <jobid> -o JobID,State,ExitCode) is cdsim's: 0 ok,
# 1 failure, 2 bad input, 3 safety limit reached, 143 stopped at the time limit (resumable).
#
#SBATCH --job-name=cdsim-friction
#SBATCH --array=0-4
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=02:00:00
#SBATCH --output=logs/%x_%A_%a.out
#SBATCH --signal=B:TERM@120
# --signal: SIGTERM to this script's shell 120 s before the time limit. The shell passes it on to cdsim
# (forward below): cdsim stops after the current step, writes checkpoint.h5 and exits 143.

set -u
FRICTIONS=(0.0 0.1 0.2 0.3 0.5)          # keep --array=0-(N-1) in step with this list
CASE=${CASE:-configs/demo.toml}
ROOT=${ROOT:-runs/array_friction}
CDSIM=${CDSIM:-cdsim}
# . /path/to/cdsim/.venv/bin/activate    # or: module load ...; the environment cdsim is installed in

i=${SLURM_ARRAY_TASK_ID:?"not inside a job array: run it with sbatch (or set SLURM_ARRAY_TASK_ID)"}
if [ "$i" -ge "${#FRICTIONS[@]}" ]; then
    echo "array index $i has no friction value (${#FRICTIONS[@]} values)" >&2
    exit 2
fi
mu=${FRICTIONS[$i]}
out="$ROOT/friction=$mu"
echo "task $i on $(hostname): friction = $mu -> $out"

# Run a command in the background with SIGTERM and SIGINT passed on to it (Slurm signals this shell only,
# B: above), and return its exit code: 143 after a forwarded SIGTERM, as cdsim's own.
forward() {
    "$@" &
    child=$!
    trap 'kill -TERM "$child" 2>/dev/null' TERM
    trap 'kill -INT "$child" 2>/dev/null' INT
    while :; do
        wait "$child"
        rc=$?
        [ "$rc" -le 128 ] && break
        # a trapped signal makes `wait` return early (status > 128) while cdsim finishes its step: wait again
        # until it has exited, and take its own exit code
        if ! kill -0 "$child" 2>/dev/null; then
            wait "$child" 2>/dev/null
            last=$?
            [ "$last" -ne 127 ] && rc=$last
            break
        fi
    done
    trap - TERM INT
    return "$rc"
}

# the --set options among the extra arguments (for `cdsim validate`, which takes no run options)
sets=()
args=("$@")
for ((k = 0; k < ${#args[@]}; k++)); do
    case ${args[k]} in
        --set) sets+=(--set "${args[k + 1]:-}"); k=$((k + 1)) ;;
        --set=*) sets+=("${args[k]}") ;;
    esac
done

# load the compiled kernels from the cache (compiles them if `cdsim warmup` was not run beforehand)
$CDSIM warmup || exit 1

# --resume: the same case finished before is left as it is (exit code as recorded), the same case
# interrupted, timed out or killed is resumed from its checkpoint.h5, an empty folder is run.
forward $CDSIM run "$CASE" --quiet --resume --set "contact.friction=$mu" -o "$out" "$@"
rc=$?
if [ "$rc" -eq 2 ] && [ -f "$out/case.toml" ] &&
    $CDSIM validate "$CASE" --set "contact.friction=$mu" ${sets[@]+"${sets[@]}"} >/dev/null 2>&1; then
    # a valid case that --resume refused: the folder holds a run of another case (CASE, the overrides or the
    # defaults changed since), or one it cannot continue. Replace it with the run of this case.
    echo "$out holds a run that --resume cannot continue (message above): running it afresh" >&2
    forward $CDSIM run "$CASE" --quiet --overwrite --set "contact.friction=$mu" -o "$out" "$@"
    rc=$?
fi
exit "$rc"
