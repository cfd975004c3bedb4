#!/bin/bash
# A Slurm job array: one cdsim run per array index, the friction coefficient chosen by the index.
#
#   cdsim warmup                       # once, on the login node: fills the numba cache for all tasks
#   mkdir -p logs && sbatch scripts/slurm_array.sh
#   sbatch scripts/slurm_array.sh      # again later: finished tasks exit at once, timed-out ones resume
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
# --signal: SIGTERM to this script's process 120 s before the time limit. The script `exec`s cdsim, so
# cdsim itself gets it: it stops after the current step, writes checkpoint.h5 and exits 143.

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

# load the compiled kernels from the cache (compiles them if `cdsim warmup` was not run beforehand)
$CDSIM warmup || exit 1

code=""
if [ -f "$out/summary.json" ]; then
    code=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["exit_code"])' "$out/summary.json")
fi
case "$code" in
    0)       echo "already finished: $out"; exit 0 ;;
    130|143) exec $CDSIM resume --quiet "$out" ;;
    *)       exec $CDSIM run "$CASE" --quiet --overwrite --set "contact.friction=$mu" -o "$out" "$@" ;;
esac
