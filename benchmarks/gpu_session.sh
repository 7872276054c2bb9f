#!/usr/bin/env bash
# The GPU acceptance runs, one stage per device call (each call is limited to 600 s):
#   ../shared/gpu/stage.sh zarr .            # here, once per code change
#   call 1: bash .stage1/keep.sh              (carry [".stage1"])
#   call 2: source .stage2/install.sh && bash benchmarks/gpu_session.sh smoke   (carry [".stage2"])
#   later:  source /root/.warp-stage/env.sh && bash benchmarks/gpu_session.sh STAGE
# Stages (outputs under $OUT, ≤ 8 small files; stores go to /tmp on the device):
#   smoke       compile every kernel variant on cuda:0 (NVRTC, minutes the first time) and
#               check CPU/GPU agreement (benchmarks/gpu_smoke.py)
#   demo        the demo on cuda:0 and on the CPU, wall times and the per-cell summary
#   stress      bench stress, the full 245-scene matrix on cuda:0 (Robustness issue)
#   throughput  bench throughput, batches 1 … 1e5, f32 and f64 (Speed issue)
#   sweep       sweeps/phase_confinement_friction.toml (2223 points) on cuda:0, then its
#               phase figure (Sweeps issue); prints points, wall time, device
#   wp          bench work-precision on cuda:0
set -euo pipefail
stage="${1:?stage: smoke|demo|stress|throughput|sweep|wp}"
OUT="${OUT:-/tmp/gpu_out}"
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/device.txt" || true
case "$stage" in
  smoke)
    python benchmarks/gpu_smoke.py "$OUT/smoke.json" ;;
  demo)
    { time warp-metaboly demo --out /tmp/demo_gpu --device cuda:0; } 2>&1 | tail -14 | tee "$OUT/demo_gpu.txt"
    { time warp-metaboly demo --out /tmp/demo_cpu --device cpu; } 2>&1 | tail -14 | tee "$OUT/demo_cpu.txt" ;;
  stress)
    warp-metaboly bench stress --out "$OUT" --device cuda:0 | tee "$OUT/stress.txt" ;;
  throughput)
    warp-metaboly bench throughput --out "$OUT" --device cuda:0 --sizes 1 10 100 1000 10000 100000 | tee "$OUT/throughput.txt" ;;
  sweep)
    { time warp-metaboly sweep sweeps/phase_confinement_friction.toml \
        --out /tmp/phase.zarr --overwrite --device cuda; } 2>&1 | tail -8 | tee "$OUT/sweep.txt"
    warp-metaboly plot /tmp/phase.zarr --out "$OUT" | tee -a "$OUT/sweep.txt" ;;
  wp)
    warp-metaboly bench work-precision --out "$OUT" --device cuda:0 | tee "$OUT/wp.txt" ;;
  *) echo "unknown stage $stage" >&2; exit 2 ;;
esac
