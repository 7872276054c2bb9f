#!/usr/bin/env bash
# The GPU acceptance runs. Device calls are limited to 600 s and the machine goes back after
# 30 s idle, so one call runs several stages, each under its own time limit:
#   python benchmarks/precompile_cuda.py .wpcache && tar -cJf .wpcache.tar.xz .wpcache
#   stage .stage1/ and .stage2/ (Warp's wheel split for the carry limit), once per code change
#   call 1: bash .stage1/keep.sh              (carry [".stage1"])
#   call 2: source .stage2/install.sh && bash benchmarks/gpu_session.sh smoke scale …
#           (carry [".stage2", ".wpcache.tar.xz"])
#   later:  source /root/.warp-stage/env.sh && bash benchmarks/gpu_session.sh STAGE …
# The kernel cache built on a CPU machine (benchmarks/precompile_cuda.py) is unpacked to
# /tmp/.wpcache and used through WARP_CACHE_PATH: NVRTC then runs only for what it lacks (the
# count is printed at the end). Stages (outputs under $OUT, i.e. $WORK; stores go to /tmp on the device):
#   smoke       CPU/GPU agreement, host and graph loops (benchmarks/gpu_smoke.py)
#   profile     per-kernel GPU time of 5 steps of 1e4 cells, f64 and f32 (gpu_profile.py), f64
#               also with the row layout of the per-cell work arrays (batch.per_cell_zeros)
#               and the block-per-cell kernels (WARP_METABOLY_FACTOR=block: k_factor_block and
#               k_newton_dir_block; WARP_METABOLY_BAND=block: k_band_block; WARP_METABOLY_HESS=block:
#               k_point_hess_block) in the cell and the
#               row layout, at 1e4 and at 32 cells
#   scale       bench scale: 1e4 cells x 3 cycles, f32 and f64 (the Speed target)
#   scale_block the same with the block kernels in the row layout (into block/)
#   demo_block  the demo on cuda:0 with the block kernels and on the CPU, wall times
#   throughput  bench throughput, batches 1 … 1e5, f32 and f64, NumPy reference and JAX
#   demo        the demo on cuda:0 and on the CPU, wall times
#   stress      bench stress, the full 245-scene matrix on cuda:0 (Robustness issue)
#   sweep       sweeps/phase_confinement_friction.toml (2223 points) on cuda:0 and its phase
#               figure (Sweeps issue)
#   sweep_resume  the same sweep with --resume (a later call completes a sweep cut by its limit;
#               on a fresh machine it resumes phase_gpu.zarr.tar.gz when the call carries one)
#   slice       the phase spec at the confinements $SLICE_D (default 0.75 0.775: 78 points, some
#               recovered by sub-steps), a short probe of the sweep and its recovery on CUDA
#   wp          bench work-precision on cuda:0
#   precision   the phase spec's d-slice in float32 and float64 (one sweep; the convergence table)
#   limits      the SI's limits at the default resolution (benchmarks/gpu_limits.py)
#   share2      sweeps/quick.toml with 2 Dask workers sharing the GPU and with none (Multi-GPU)
#   adjoint     bench gradient-check (4 objectives x 11 parameters against central differences)
#               and bench adjoint --cells 64 (the gradients' cost against the forward run)
# STAGE_LIMIT (seconds, default 240) caps each stage; NAME=SECONDS overrides one, e.g.
# `bash benchmarks/gpu_session.sh smoke=60 scale=200`.
set -uo pipefail
# A device call brings back at most 8 files from $OUT: the stages write into $WORK, packed
# after every stage (so a call cut at its limit still brings back the stages before) into
# $OUT/gpu_session.tar.gz, and the sweep's store into $OUT/phase_gpu.zarr.tar.gz (compared
# with the committed CPU store by benchmarks/compare_stores.py, there and here).
OUT="${OUT:-/tmp/gpu_out}"
WORK="${WORK:-/tmp/gpu_work}"
mkdir -p "$OUT" "$WORK"
pack() { tar -czf "$OUT/gpu_session.tar.gz.tmp" -C "$WORK" . && mv "$OUT/gpu_session.tar.gz.tmp" "$OUT/gpu_session.tar.gz"; }
# -P: the source tree's warp_metaboly/ (cwd) must not shadow the installed wheel, which maps kernels/
WM="python -P -m warp_metaboly"
export PYTHONUNBUFFERED=1   # stages cut by their time limit still leave their progress lines
DEV="${DEV:-cuda:0}"
SCALE_PREC="${SCALE_PREC:-f64 f32}"
SCALE_SOLVER="${SCALE_SOLVER:-newton}"   # bench scale's solvers (a row each, speeds compared)
TP_SIZES="${TP_SIZES:-1 10 100 1000 10000 100000}"   # bench throughput's batch sizes
SWEEP_SPEC="${SWEEP_SPEC:-sweeps/phase_confinement_friction.toml}"   # the sweep stages' spec
SWEEP_BS="${SWEEP_BS:-}"   # the sweep stage's --batch-size (empty: "auto", one batch of 2223 on a GPU)
SLICE_D="${SLICE_D:-0.75 0.775}"   # the slice stage's confinements
if [ -f .wpcache.tar.xz ] && [ ! -d /tmp/.wpcache ]; then tar -xJf .wpcache.tar.xz -C /tmp; fi
[ -d /tmp/.wpcache ] && export WARP_CACHE_PATH=/tmp/.wpcache
ncubin() { find /tmp/.wpcache -name '*.cubin' -o -name '*.ptx' 2>/dev/null | wc -l; }
n0=$(ncubin)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$WORK/device.txt" 2>&1 || true
stage() {
  case "$1" in
    smoke) python benchmarks/gpu_smoke.py "$OUT/smoke.json" ;;
    profile) # the default and the block kernels first (a stage cut by its limit keeps those)
             B="WARP_METABOLY_FACTOR=block WARP_METABOLY_BAND=block WARP_METABOLY_HESS=block"
             python benchmarks/gpu_profile.py "$OUT/profile_f64.json" --device $DEV
             env $B python benchmarks/gpu_profile.py "$OUT/profile_f64_block.json" --device $DEV
             env $B WARP_METABOLY_LAYOUT=row python benchmarks/gpu_profile.py "$OUT/profile_f64_block_row.json" --device $DEV
             python benchmarks/gpu_profile.py "$OUT/profile_f64_small.json" --device $DEV --cells 32 --steps 20
             env $B WARP_METABOLY_LAYOUT=row python benchmarks/gpu_profile.py "$OUT/profile_f64_block_row_small.json" --device $DEV --cells 32 --steps 20
             env $B WARP_METABOLY_LAYOUT=row python benchmarks/gpu_profile.py "$OUT/profile_f32_block_row.json" --device $DEV --precision f32
             python benchmarks/gpu_profile.py "$OUT/profile_f32.json" --device $DEV --precision f32 ;;
    scale) $WM bench scale --device $DEV --cells 10000 --cycles 3 --out "$OUT" \
             --precision $SCALE_PREC --solver $SCALE_SOLVER ;;
    scale_block)   # the same with the block kernels (row layout), into $OUT/block
      mkdir -p "$OUT/block"
      WARP_METABOLY_FACTOR=block WARP_METABOLY_BAND=block WARP_METABOLY_HESS=block \
        WARP_METABOLY_LAYOUT=row $WM bench scale --device $DEV --cells 10000 --cycles 3 \
        --out "$OUT/block" --precision $SCALE_PREC --solver $SCALE_SOLVER ;;
    demo_block)   # the demo on cuda:0 with the block kernels, then on the CPU
      rm -rf /tmp/demo_gpu /tmp/demo_cpu
      { time env WARP_METABOLY_FACTOR=block WARP_METABOLY_BAND=block WARP_METABOLY_HESS=block \
          WARP_METABOLY_LAYOUT=row $WM demo --out /tmp/demo_gpu --device $DEV; } 2>&1 | tail -14
      { time $WM demo --out /tmp/demo_cpu --device cpu; } 2>&1 | tail -14 ;;
    throughput) $WM bench throughput --out "$OUT" --device $DEV \
                  --sizes $TP_SIZES ;;
    demo)
      rm -rf /tmp/demo_gpu /tmp/demo_cpu; { time $WM demo --out /tmp/demo_gpu --device $DEV; } 2>&1 | tail -14
      { time $WM demo --out /tmp/demo_cpu --device cpu; } 2>&1 | tail -14 ;;
    stress) $WM bench stress --out "$OUT" --device $DEV ;;
    sweep|sweep_resume)   # sweep_resume completes a store cut by a stage limit
      mode=--overwrite; [ "$1" = sweep_resume ] && mode=--resume
      # a store brought back by an earlier call (a fresh machine after a take-back) and
      # carried as phase_gpu.zarr.tar.gz: resume it rather than start again
      if [ "$mode" = --resume ] && [ ! -d /tmp/phase.zarr ] && [ -f phase_gpu.zarr.tar.gz ]; then
        tar -xzf phase_gpu.zarr.tar.gz -C /tmp; echo "resuming the carried store"; fi
      { time $WM sweep "$SWEEP_SPEC" ${SWEEP_BS:+--batch-size $SWEEP_BS} \
          --out /tmp/phase.zarr $mode --device ${DEV%%:*}; } 2>&1 | tail -8
      $WM plot /tmp/phase.zarr --kind phase --out "$OUT"
      # a complete store against the committed CPU reference of the spec (tracked, so it
      # travels with the working tree)
      if python -P -c "import sys, zarr; sys.exit(not zarr.open_group('/tmp/phase.zarr', mode='r').attrs.get('complete'))"; then
        python benchmarks/compare_stores.py /tmp/phase.zarr \
          benchmarks/results/phase_confinement_friction_cpu.zarr.tar.gz; fi ;;
    slice)   # the phase spec at the confinements $SLICE_D only (default 0.75 and 0.775: 78
             # points, one batch, 5 of them recovered by sub-steps on the CPU): a short probe of
             # the sweep's GPU work and of the recovery path on CUDA, never run there before
             # (stops 16-17: all three sweep calls were taken back about when their first batch
             # would have reached the GPU)
      python -P - <<'PY' > /tmp/slice_d.toml
import os, tomllib
from warp_metaboly.config import dump_toml
d = tomllib.load(open("sweeps/phase_confinement_friction.toml", "rb"))
d["grid"]["confinement"] = [float(x) for x in os.environ["SLICE_D"].split()]
d["description"] = "phase spec slice d = " + os.environ["SLICE_D"]
print(dump_toml(d))
PY
      { time $WM sweep /tmp/slice_d.toml --out /tmp/slice_d.zarr --overwrite --device ${DEV%%:*}; } 2>&1 | tail -6 ;;
    wp) # the reference (one cell, n_el 80, T/800) on the CPU: latency-bound on a GPU, it ran
        # past a whole 120 s stage (8.8 s on one CPU core)
        $WM bench work-precision --out "$OUT" --device $DEV --reference-device cpu ;;
    precision)   # the phase spec's d-slice (µ̄ 1e-5, ζ 5e-5) in float32 and float64, one sweep
      python -P - <<'PY' > /tmp/slice.toml
import tomllib
from warp_metaboly.config import dump_toml
d = tomllib.load(open("sweeps/phase_confinement_friction.toml", "rb"))   # its numerics
d.update(description="phase spec d-slice, f32 vs f64", sweep={"trajectories": "none"},
         cell=[{"mu_bar": 1e-5, "zeta": 5e-5}],
         grid={"confinement": d["grid"]["confinement"],
               "numerics": {"precision": ["f32", "f64"]}})
print(dump_toml(d))
PY
      { time $WM sweep /tmp/slice.toml --out /tmp/slice.zarr --overwrite --device ${DEV%%:*}; } 2>&1 | tail -6
      $WM plot /tmp/slice.zarr --out "$OUT" --kind convergence ;;
    limits) python benchmarks/gpu_limits.py "$OUT/limits.json" --device $DEV ;;
    adjoint)   # every scalar gradient against central differences on the device, then its cost
        $WM bench gradient-check --objective speed power area radius --device $DEV --out "$OUT"
        $WM bench adjoint --cells 64 --device $DEV --out "$OUT" ;;
    share2)
      { time $WM sweep sweeps/quick.toml --out /tmp/q1.zarr --overwrite --device ${DEV%%:*}; } 2>&1 | tail -4
      { time $WM sweep sweeps/quick.toml --out /tmp/q2.zarr --overwrite --device ${DEV%%:*} --workers 2; } 2>&1 | tail -4
      python benchmarks/compare_stores.py /tmp/q1.zarr /tmp/q2.zarr ;;
    *) echo "unknown stage $1" >&2; return 2 ;;
  esac
}
for arg in "$@"; do
  name="${arg%%=*}"; limit="${STAGE_LIMIT:-240}"
  [ "$name" != "$arg" ] && limit="${arg#*=}"
  t0=$(date +%s)
  ( export -f stage; export RET="$OUT" OUT="$WORK" WM DEV SCALE_PREC SCALE_SOLVER TP_SIZES SWEEP_SPEC SWEEP_BS SLICE_D; timeout -k 5 "$limit" bash -c "stage $name" ) 2>&1 \
    | grep -v "^Warp CUDA warning" | tee "$WORK/$name.txt"
  rc=${PIPESTATUS[0]}
  echo "$name rc=$rc $(( $(date +%s) - t0 )) s" | tee -a "$WORK/stages.txt"
  # the store, finished or cut by the limit (with SWEEP_BS its finished batches survive)
  case "$name" in
    sweep*) [ -d /tmp/phase.zarr ] && tar -czf "$OUT/phase_gpu.zarr.tar.gz" -C /tmp phase.zarr ;;
    slice) [ -d /tmp/slice_d.zarr ] && tar -czf "$WORK/slice_d.zarr.tar.gz" -C /tmp slice_d.zarr ;;
  esac
  pack
done
echo "kernel cache: $n0 binaries carried, $(( $(ncubin) - n0 )) compiled on this machine" | tee -a "$WORK/stages.txt"
pack
