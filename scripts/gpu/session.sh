#!/usr/bin/env bash
# Everything measured on the GPU machine in one call (GPU time is scarce; a call may run at most
# 10 minutes), each step skipped when too little of the call's time is left:
#
#   DEADLINE_S=570 scripts/gpu/session.sh [SIZES]     (default SIZES "512 1024 2048")
#
# 1. scripts/gpu/run_all.sh: device, self-test (CPU/GPU parity, slab law), CLI self-test,
#    paging vs pinned cuMemcpy, paged vs in-core, per-frame split (generated 512³ volume);
# 2. `volt-render trade --backend cuda` (the GPU columns of docs/ACCURACY.md) on the .volt
#    files carried in .dev/data (scripts/gpu/build.sh copies them there);
# 3. Nsight Compute on one launch each of the paged and in-core kernels, when ncu is installed
#    (VOLT_NCU=0 skips it);
# 4. scripts/gpu/scale.sh SIZES: 1920×1080 frame time against volume size.
# Everything is written to $OUT/gpu/ and packed into $OUT/gpu.tar.gz at the end (the device
# tool brings back at most 8 files), so a step that fails still leaves the others' results.
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
deadline=${DEADLINE_S:-570}
sizes=${1:-512 1024 2048}
top=${OUT:-$PWD/target/gpu-out}
res=$top/gpu
mkdir -p "$res"
left() { echo $((deadline - SECONDS)); }
pack() { tar -czf "$top/gpu.tar.gz" -C "$top" gpu && echo "packed $top/gpu.tar.gz"; }
trap pack EXIT

OUT=$res VOLT_OCEAN_DEADLINE_S=$((deadline - 330)) timeout $(($(left) - 200)) bash scripts/gpu/run_all.sh
echo "run_all.sh exit $? at ${SECONDS} s"

bin=${VOLT_GPU_BIN:-$PWD/.dev/bin}
for f in .dev/data/*.volt; do
  [ -f "$f" ] || continue
  name=$(basename "$f" .volt)
  scene=docs/accuracy/scenes/$name.json
  [ -f "$scene" ] || continue
  if [ "$(left)" -lt 150 ]; then echo "trade $name: skipped (time)"; continue; fi
  echo "== trade $name (GPU settings, CPU reference)"
  timeout 60 "$bin/volt-render" trade "$f" --scene "$scene" --backend cuda --repeat 2 \
    --out "$res/trade-$name" 2>&1 | tail -n 40
  echo "trade $name exit ${PIPESTATUS[0]} at ${SECONDS} s"
done

# The multi-GPU path (--devices) with the one GPU there is: frames byte-identical to a plain run.
if [ -f .dev/data/walnut.volt ] && [ "$(left)" -gt 120 ]; then
  echo "== --devices 0 against a plain CUDA render"
  for mode in plain devices; do
    extra=""
    [ "$mode" = devices ] && extra="--devices 0"
    timeout 60 "$bin/volt-render" .dev/data/walnut.volt -o "/tmp/volt-dev-$mode/f_%02d.png" \
      --backend cuda --orbit 6 --size 320x240 --force --progress never $extra 2>&1 | tail -n 2
  done
  if cmp -s <(cat /tmp/volt-dev-plain/*.png) <(cat /tmp/volt-dev-devices/*.png); then
    echo "--devices 0: frames identical to the plain run"
  else
    echo "--devices 0: FRAMES DIFFER from the plain run"
  fi
fi

# Nsight Compute on the paged and the in-core kernel (why paged is slower), when ncu is there.
NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu 2>/dev/null | head -n1)
if [ -n "$NCU" ] && [ "${VOLT_NCU:-1}" = 1 ] && [ "$(left)" -gt 250 ]; then
  echo "== ncu ($NCU)"
  mkdir -p "$res/ncu"
  # One launch of each kernel of the 512³ ET-on render (docs/BENCHMARKS.md, run 4): lanes
  # active per warp instruction, instruction counts, occupancy and stall state; the in-core
  # marcher, the default paged kernel (`segments-last`: its walk and its march) and the nested loops.
  for k in volt_incore volt_seg_walk volt_seg_march_r80_last volt_render; do
    VOLT_GPU_OUT=$res/ncu VOLT_BENCH_TAG=ncu timeout 120 "$NCU" --section SpeedOfLight \
      --section Occupancy --section WarpStateStats --section InstructionStats \
      --section SchedulerStats --section ComputeWorkloadAnalysis \
      --metrics smsp__thread_inst_executed_per_inst_executed.ratio,smsp__inst_executed.sum,smsp__sass_thread_inst_executed_op_dfma_pred_on.sum,smsp__sass_thread_inst_executed_op_dadd_pred_on.sum,smsp__sass_thread_inst_executed_op_dmul_pred_on.sum,smsp__inst_executed_op_texture.sum \
      -k regex:"^$k\$" -c 1 "$bin/volt-render-lib-tests" --ignored --exact \
      backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1 >"$res/ncu-$k.txt" 2>&1
    echo "ncu $k exit $? (report: ncu-$k.txt in the archive)"
  done
fi

if [ "$(left)" -gt 60 ]; then
  OUT=$res VOLT_SCALE_KERNELS=${VOLT_SCALE_KERNELS-ahead-run compiler} timeout $(($(left) - 15)) \
    bash scripts/gpu/scale.sh "$sizes" 2>&1 | tee "$res/scale.log"
fi
echo "session.sh done at ${SECONDS} s"
