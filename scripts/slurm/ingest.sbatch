#!/bin/bash
# Volt on Slurm (a): brick a volume into a .volt file on the shared file system.
#
# One task on one node: volt-brick streams the input once, with a bounded memory budget, and
# writes the output under a temporary name renamed into place when complete, so the render job
# never sees a half-written file.
#
# Submit:
#   INPUT=/shared/ocean.nrrd OUTPUT=/shared/ocean.volt sbatch scripts/slurm/ingest.sbatch
# or with arguments (anything after the first two goes to `volt-brick ingest` as it is):
#   sbatch scripts/slurm/ingest.sbatch /shared/ocean.raw /shared/ocean.volt --dims 4320,2160,50 --dtype f32
# Chain the render after it:
#   ingest=$(sbatch --parsable scripts/slurm/ingest.sbatch IN OUT.volt)
#   sbatch --dependency=afterok:$ingest --array=0-15 scripts/slurm/render.sbatch OUT.volt 'run/frame_%04d.png' …
#
# Settings (environment):
#   VOLT_BRICK   volt-brick binary                        (default: volt-brick on PATH)
#   INPUT        raw, .nrrd, .nhdr or .mhd input          (first argument instead; required)
#   OUTPUT       the .volt file to write                  (second argument instead; required)
#   BRICK        stored brick edge in voxels              (default: volt-brick's, 64)
#   CODEC        none | zstd | zstd:LEVEL                 (default: none)
#   MEMORY       volt-brick's memory budget, e.g. 24G     (default: 3/4 of the job's --mem)
#   THREADS      worker threads                           (default: --cpus-per-task)
#   INGEST_ARGS  more `volt-brick ingest` options, split on spaces (e.g. "--missing -999")
#   VERIFY=1     run `volt-brick verify` on the result
#   FORCE=1      replace an existing OUTPUT (default: an existing OUTPUT is kept, and the job
#                succeeds at once, so that a requeued or repeated ingest does no work twice)
#
# The #SBATCH lines are defaults; an option on the sbatch command line wins over them.
#
#SBATCH --job-name=volt-ingest
#SBATCH --ntasks=1
## Worker threads: reading, downsampling and brick encoding run in parallel.
#SBATCH --cpus-per-task=16
## Memory: volt-brick keeps to MEMORY (3/4 of this by default) and needs ~10% more for itself.
## The input is read once, sequentially; its page cache is reclaimable and is not part of this.
#SBATCH --mem=32G
## Wall time: ingest is mostly bound by reading the input; scripts/bench/ingest_vs_cp.sh
## compares it with cp on your file system.
#SBATCH --time=04:00:00
## Requeue on node failure: the temporary output of a killed run is abandoned, the rerun
## writes a new one (remove stale OUTPUT.tmp-* files when nothing runs).
#SBATCH --requeue
#SBATCH --open-mode=append
## Log (%j: job id), relative to the submit folder (or --chdir). The folder must exist.
#SBATCH --output=volt-ingest-%j.out

set -euo pipefail

if [ $# -ge 2 ]; then
  INPUT=$1
  OUTPUT=$2
  shift 2
fi
VOLT_BRICK=${VOLT_BRICK:-volt-brick}
: "${INPUT:?set INPUT (or give the input volume as the first argument)}"
: "${OUTPUT:?set OUTPUT (or give the .volt file as the second argument)}"

if [ -e "$OUTPUT" ] && [ "${FORCE:-0}" != 1 ]; then
  echo "volt-ingest.sbatch: $OUTPUT exists; nothing to do (FORCE=1 replaces it)"
  exit 0
fi
mkdir -p -- "$(dirname -- "$OUTPUT")"

args=(--progress never)
[ "${FORCE:-0}" = 1 ] && args+=(--force)
[ -n "${BRICK:-}" ] && args+=(--brick "$BRICK")
[ -n "${CODEC:-}" ] && args+=(--codec "$CODEC")
if [ -z "${MEMORY:-}" ] && [ -n "${SLURM_MEM_PER_NODE:-}" ]; then
  # SLURM_MEM_PER_NODE is in MB.
  MEMORY=$((SLURM_MEM_PER_NODE * 3 / 4))M
fi
[ -n "${MEMORY:-}" ] && args+=(--memory "$MEMORY")
THREADS=${THREADS:-${SLURM_CPUS_PER_TASK:-}}
[ -n "$THREADS" ] && args+=(--threads "$THREADS")
# shellcheck disable=SC2206 # INGEST_ARGS is a list of words by design
[ -n "${INGEST_ARGS:-}" ] && args+=($INGEST_ARGS)
args+=("$@")

echo "volt-ingest.sbatch: job ${SLURM_JOB_ID:-?} on $(hostname), restart ${SLURM_RESTART_COUNT:-0}"
echo "volt-ingest.sbatch: $VOLT_BRICK ingest $INPUT -o $OUTPUT ${args[*]}"
"$VOLT_BRICK" ingest "$INPUT" -o "$OUTPUT" "${args[@]}"
if [ "${VERIFY:-0}" = 1 ]; then
  # about 128 MiB of decoded bricks per thread
  "$VOLT_BRICK" verify "$OUTPUT" ${THREADS:+--threads "$THREADS"}
fi
"$VOLT_BRICK" info "$OUTPUT"
