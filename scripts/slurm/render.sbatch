#!/bin/bash
# Volt on Slurm (b): render a camera path as an array job.
#
# Each array task renders its share of the frames of one .volt file on a shared file system:
# volt-render reads its shard from SLURM_ARRAY_TASK_ID with SLURM_ARRAY_TASK_COUNT (or
# SLURM_ARRAY_TASK_MIN/MAX) and renders frames i, i+N, i+2N, … (task i of N, counted from the
# array's first id). Frames are written under a temporary name and renamed, and --resume skips
# every frame already there, so a requeued or resubmitted task only renders what is missing.
# docs/CLUSTER.md explains memory, GPUs, the cache and requeueing.
#
# Submit (settings from the environment; sbatch passes it on with the default --export=ALL):
#   VOLT_FILE=/shared/ocean.volt OUT='/shared/run1/frame_%04d.png' ORBIT=360:20 SIZE=1920x1080 \
#     sbatch --array=0-15 scripts/slurm/render.sbatch
# or with arguments (anything after the first two goes to volt-render as it is):
#   sbatch --array=0-15 scripts/slurm/render.sbatch /shared/ocean.volt '/shared/run1/frame_%04d.png' \
#     --orbit 360:20 --size 1920x1080 --colormap thermal
# Then the closing step (frames check, video) once every task has ended:
#   sbatch --dependency=afterany:<jobid> scripts/slurm/finish.sbatch   (same OUT and ORBIT/FRAMES)
#
# Settings (environment):
#   VOLT_RENDER  volt-render binary                        (default: volt-render on PATH)
#   VOLT_FILE    the .volt file (first argument instead)   (required)
#   OUT          output pattern, e.g. 'run1/frame_%04d.png' (second argument instead; required)
#   ORBIT        N[:ELEVATION]: an orbit of N frames        (or a camera path in SCENE)
#   SCENE        scene file (docs/SCENE.md)
#   SIZE         WxH
#   FRAMES       a frame range A..B of the camera path (default: all of it)
#   BACKEND      auto | cpu | cuda                         (default: auto; use cuda with --gres=gpu:1)
#   CACHE        brick cache in MiB (default: half of the job's memory on the CPU backend,
#                volt-render's own default on a GPU; see "Sizing --cache" in docs/CLUSTER.md)
#   STATS_DIR    where stats-<task>.jsonl go               (default: the frames' folder)
#   RENDER_ARGS  more volt-render options, split on spaces (e.g. "--colormap thermal --shading";
#                "--shard 5/16" with --array=5 redoes one shard of a 16-task run on its own)
#   VOLT_KERNEL_CACHE  CUDA backend: folder of compiled kernels (default ~/.cache/volt); may be
#                shared by all tasks (written atomically): tasks that start later reuse them
#
# The #SBATCH lines are defaults; an option on the sbatch command line wins over them.
#
## Array: one task per shard. 0-15%4 would run at most 4 at a time. Resubmit with the same
## range to finish a run: the shard of a task depends on the array's first id and its size.
#SBATCH --array=0-7
#SBATCH --job-name=volt-render
## One process per task: volt-render renders its frames one after another.
#SBATCH --ntasks=1
## CPU threads per task (the CPU backend uses them all; with a GPU 2 are plenty).
#SBATCH --cpus-per-task=4
## Memory per task: the brick cache (CACHE, on the CPU backend) + ~40 bytes per pixel of frame
## buffers (float RGBA image, its 8-bit copy, PNG encoder) + ~200 MB. The .volt file is memory
## mapped: its pages are page cache, shared by the tasks of a node and reclaimable, not part
## of this (see docs/CLUSTER.md).
#SBATCH --mem=8G
## GPUs per task: uncomment for the CUDA backend (with BACKEND=cuda). Slurm then sets
## CUDA_VISIBLE_DEVICES to the task's GPU, which volt-render sees as device 0.
##SBATCH --gres=gpu:1
## Wall time per task.
#SBATCH --time=01:00:00
## Requeue a task that dies with its node or is preempted; --resume keeps the frames it wrote.
#SBATCH --requeue
## A requeued task appends to its log instead of truncating it.
#SBATCH --open-mode=append
## Log per task (%A: array job id, %a: task id), relative to the submit folder (or --chdir).
## The folder must exist when the job starts.
#SBATCH --output=volt-render-%A_%a.out

set -euo pipefail

if [ $# -ge 2 ]; then
  VOLT_FILE=$1
  OUT=$2
  shift 2
fi
VOLT_RENDER=${VOLT_RENDER:-volt-render}
: "${VOLT_FILE:?set VOLT_FILE (or give the .volt file as the first argument)}"
: "${OUT:?set OUT to an output pattern such as run1/frame_%04d.png (or give it as the second argument)}"
BACKEND=${BACKEND:-auto}

if [ ! -r "$VOLT_FILE" ]; then
  echo "volt-render.sbatch: cannot read $VOLT_FILE on $(hostname) (is it on a shared file system?)" >&2
  exit 2
fi
out_dir=$(dirname -- "$OUT")
mkdir -p -- "$out_dir"
STATS_DIR=${STATS_DIR:-$out_dir}
mkdir -p -- "$STATS_DIR"
task=${SLURM_ARRAY_TASK_ID:-all}

# volt-render numbers shards from the array's first id with SLURM_ARRAY_TASK_COUNT shards, so
# the ids must be contiguous: a step (0-14:2) or a list (0,3,7) would leave frames unrendered.
if [ -n "${SLURM_ARRAY_TASK_COUNT:-}" ] && [ -n "${SLURM_ARRAY_TASK_MIN:-}" ] &&
  [ -n "${SLURM_ARRAY_TASK_MAX:-}" ] &&
  [ $((SLURM_ARRAY_TASK_MAX - SLURM_ARRAY_TASK_MIN + 1)) -ne "$SLURM_ARRAY_TASK_COUNT" ]; then
  echo "volt-render.sbatch: array ids ${SLURM_ARRAY_TASK_MIN}..${SLURM_ARRAY_TASK_MAX} are not contiguous" \
    "(${SLURM_ARRAY_TASK_COUNT} tasks): submit with --array=A-B (a %K throttle is fine)" >&2
  exit 2
fi

args=(--resume --progress never --backend "$BACKEND" --stats "$STATS_DIR/stats-$task.jsonl")
[ -n "${ORBIT:-}" ] && args+=(--orbit "$ORBIT")
[ -n "${SCENE:-}" ] && args+=(--scene "$SCENE")
[ -n "${SIZE:-}" ] && args+=(--size "$SIZE")
[ -n "${FRAMES:-}" ] && args+=(--frames "$FRAMES")
if [ -z "${CACHE:-}" ] && [ "$BACKEND" = cpu ] && [ -n "${SLURM_MEM_PER_NODE:-}" ]; then
  # SLURM_MEM_PER_NODE is in MB: give half of the task's memory to the brick cache.
  CACHE=$((SLURM_MEM_PER_NODE / 2))
  [ "$CACHE" -ge 64 ] || CACHE=64
fi
[ -n "${CACHE:-}" ] && args+=(--cache "$CACHE")
# shellcheck disable=SC2206 # RENDER_ARGS is a list of words by design
[ -n "${RENDER_ARGS:-}" ] && args+=($RENDER_ARGS)
args+=("$@")

# The CPU backend's threads: what Slurm gave the task (task/none does not bind CPUs).
if [ -n "${SLURM_CPUS_PER_TASK:-}" ] && [ -z "${RAYON_NUM_THREADS:-}" ]; then
  export RAYON_NUM_THREADS=$SLURM_CPUS_PER_TASK
fi

echo "volt-render.sbatch: job ${SLURM_JOB_ID:-?} task $task of ${SLURM_ARRAY_TASK_COUNT:-1}" \
  "(ids ${SLURM_ARRAY_TASK_MIN:-?}..${SLURM_ARRAY_TASK_MAX:-?}) on $(hostname)," \
  "restart ${SLURM_RESTART_COUNT:-0}, CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-unset}," \
  "threads ${RAYON_NUM_THREADS:-all}"
echo "volt-render.sbatch: $VOLT_RENDER $VOLT_FILE -o $OUT ${args[*]}"
rc=0
"$VOLT_RENDER" "$VOLT_FILE" -o "$OUT" "${args[@]}" || rc=$?
echo "volt-render.sbatch: task $task exit $rc at $(date -Is)"
# Non-zero (1: some frame failed) marks the task FAILED; resubmitting redoes only missing frames.
exit "$rc"
