#!/usr/bin/env bash
# GPU checks on the `device` machine (see ../shared/DEVICE.md): the CUDA kernels against their
# references, compute-sanitizer on the fused training pass, the kernel, Warp and mapper
# benchmarks, and an end-to-end run. Logs under $OUT; a short table last.
#
# Run from the project root after staging Taichi/Warp into /tmp/site:
#   bash tools/device_checks.sh SUBCOMMAND...
# subcommands (several may be given, in order):
#   survey   compile in parallel, then time: fused pass (sanitizer + block-shape variants), staged
#            pass with the kernel profile, mapper (50 synthetic objects)
#   tests    Taichi CUDA kernel tests, the fused pass's CUDA test, Warp CUDA parity tests
#   sanitize the fused pass's CUDA test under compute-sanitizer --tool memcheck
#   bench    kernel benchmark K = 10, 50, 100 (R = 9600), staged vs fused; Warp benchmark
#   mapper   mapper benchmark, 10 and 50 synthetic objects (paper settings, 640x480)
#   e2e      generate tabletop/room with MuJoCo (EGL), reconstruct --backend gpu, pack meshes
#   cache    pack the Taichi/Warp kernel caches into $OUT (carry them back as device_cache/)
# Kernel caches: TI_OFFLINE_CACHE_FILE_PATH / WARP_CACHE_PATH under /tmp; a carried
# device_cache/kernel_cache.tar.xz is unpacked first, so unchanged kernels load instead of compiling.
set -uo pipefail
out=${OUT:-/tmp/priormap_device}
mkdir -p "$out"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
export TI_OFFLINE_CACHE_FILE_PATH=/tmp/ticache WARP_CACHE_PATH=/tmp/warpcache
for wheel in .device/2/wheels/*.whl ../.device/2/wheels/*.whl; do
  [ -f "$wheel" ] && python -m zipfile -e "$wheel" /tmp/site >/dev/null
done
if [ -f device_cache/kernel_cache.tar.xz ] && [ ! -d /tmp/ticache ]; then
  tar -C /tmp -xJf device_cache/kernel_cache.tar.xz
fi
summary="$out/summary.txt"
touch "$summary"
note() { echo "$*" | tee -a "$summary"; }
# time_it LABEL LOG TIMEOUT CMD...: run, log, note the exit code and wall time
time_it() {
  local label=$1 log=$2 limit=$3
  shift 3
  local start=$SECONDS
  timeout "$limit" "$@" >"$log" 2>&1
  local rc=$?
  note "$label: rc $rc, $((SECONDS - start)) s"
  return $rc
}
kbench() {  # kbench LOG ARGS...: kernel benchmark at paper size
  local log=$1
  shift
  time_it "kernels $*" "$log" 300 python tools/benchmark.py kernels --backend gpu --rays 9600 --repeats 10 "$@"
  grep -E "training pass|ms per step|ratio to floor" "$log" | sed 's/^/    /' | tee -a "$summary"
}
warm_kernels() {  # a tiny run that only compiles (and caches) one training pass
  timeout 300 python tools/benchmark.py kernels --backend gpu --objects 2 --rays 64 --repeats 1 "$@"
}
fused_test() {
  PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider tests/kernels/test_taichi_fused_cuda.py "$@"
}
sanitize() {
  local log="$out/memcheck_fused.txt"
  time_it "compute-sanitizer memcheck, fused CUDA test $*" "$log" 330 \
    compute-sanitizer --tool memcheck --print-limit 20 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q \
    -p no:cacheprovider tests/kernels/test_taichi_fused_cuda.py "$@"
  grep -E "ERROR SUMMARY|passed|failed|Invalid|error" "$log" | head -8 | sed 's/^/    /' | tee -a "$summary"
}

command -v compute-sanitizer >/dev/null || export PATH=$PATH:/usr/local/cuda/bin
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv | tee "$out/gpu.txt" \
  | tee -a "$summary"
python -c "import taichi, warp; print('taichi', taichi.__version__, 'warp', warp.__version__)" 2>/dev/null \
  | tee -a "$summary"

for what in "$@"; do
  case "$what" in
  survey)
    # Phase A: every kernel this visit times compiles at once (one process each; the offline
    # cache hands them to phase B), the sanitizer run among them.
    export PRIORMAP_TAICHI_MEMORY_FRACTION=0.06
    start=$SECONDS
    sanitize -k f32 &
    for shape in 128x4 64x2 128x8; do
      warm_kernels --training fused --block-threads "${shape%x*}" --block-rays "${shape#*x}" \
        >"$out/warm_fused_$shape.txt" 2>&1 &
    done
    warm_kernels --training fused >"$out/warm_fused.txt" 2>&1 &
    PRIORMAP_TAICHI_PROFILE=1 warm_kernels --training staged >"$out/warm_staged_profile.txt" 2>&1 &
    PRIORMAP_TAICHI_PROFILE=1 warm_kernels --training fused >"$out/warm_fused_profile.txt" 2>&1 &
    timeout 300 python tools/benchmark.py mapper --backend gpu --synthetic-objects 4 --frames 2 --warmup 1 \
      >"$out/warm_mapper.txt" 2>&1 &
    wait
    note "phase A (parallel compiles): $((SECONDS - start)) s"
    grep -h -E "first step|Error|error" "$out"/warm_*.txt | sort | uniq -c | head -12 | sed 's/^/    /' | tee -a "$summary"
    unset PRIORMAP_TAICHI_MEMORY_FRACTION
    # Phase B: timings, one at a time
    kbench "$out/bench_fused_50.txt" --objects 50 --training fused
    for shape in 128x4 64x2 128x8; do
      kbench "$out/bench_fused_50_$shape.txt" --objects 50 --training fused --block-threads "${shape%x*}" \
        --block-rays "${shape#*x}"
    done
    PRIORMAP_TAICHI_PROFILE=1 kbench "$out/bench_staged_50_profile.txt" --objects 50 --training staged
    PRIORMAP_TAICHI_PROFILE=1 kbench "$out/bench_fused_50_profile.txt" --objects 50 --training fused
    time_it "mapper 50 objects" "$out/bench_mapper_50.txt" 300 python tools/benchmark.py mapper --backend gpu \
      --synthetic-objects 50 --frames 14 --warmup 4 --json "$out/bench_mapper_50.json"
    grep -E "^\| (data|warp|optimisation|total) " "$out/bench_mapper_50.txt" | sed 's/^/    /' | tee -a "$summary"
    ;;
  sanitize)
    sanitize
    ;;
  tests)
    time_it "Taichi CUDA kernel tests" "$out/taichi_tests.txt" 560 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q \
      -p no:cacheprovider tests/kernels/test_taichi_forward.py tests/kernels/test_taichi_backward.py \
      tests/kernels/test_taichi_render.py tests/kernels/test_sampler.py tests/kernels/test_taichi_adamw.py
    tail -2 "$out/taichi_tests.txt" | sed 's/^/    /' | tee -a "$summary"
    # the shared-memory build of the fused pass, in a process of its own
    time_it "fused pass CUDA test" "$out/taichi_fused_tests.txt" 400 fused_test
    tail -2 "$out/taichi_fused_tests.txt" | sed 's/^/    /' | tee -a "$summary"
    time_it "Warp CUDA parity tests" "$out/warp_tests.txt" 300 python -m pytest -q -p no:cacheprovider \
      tests/kernels/test_warp_culling.py tests/kernels/test_warp_marching_cubes.py \
      tests/kernels/test_warp_pointcloud.py tests/kernels/test_warp_reprojection.py -k "matches_reference or sphere"
    tail -2 "$out/warp_tests.txt" | sed 's/^/    /' | tee -a "$summary"
    ;;
  bench)
    for objects in 10 50 100; do
      kbench "$out/bench_fused_$objects.txt" --objects "$objects" --training fused
    done
    kbench "$out/bench_staged_50.txt" --objects 50 --training staged
    time_it "warp benchmark" "$out/bench_warp.txt" 200 python tools/benchmark.py warp --backend gpu
    tail -6 "$out/bench_warp.txt" | sed 's/^/    /' | tee -a "$summary"
    ;;
  mapper)
    for objects in 10 50; do
      time_it "mapper $objects objects" "$out/bench_mapper_$objects.txt" 400 python tools/benchmark.py mapper \
        --backend gpu --synthetic-objects "$objects" --frames 16 --warmup 4 --json "$out/bench_mapper_$objects.json"
      grep -E "^\| (data|warp|optimisation|total) " "$out/bench_mapper_$objects.txt" | sed 's/^/    /' \
        | tee -a "$summary"
    done
    ;;
  e2e)
    bash tools/device_e2e.sh "$out" 2>&1 | tee "$out/e2e.txt" | tail -20 | tee -a "$summary"
    ;;
  cache)
    tar -C /tmp -cJf "$out/kernel_cache.tar.xz" ticache warpcache 2>/dev/null
    note "kernel cache: $(du -h "$out/kernel_cache.tar.xz" | cut -f1)"
    ;;
  *)
    note "unknown subcommand $what"
    ;;
  esac
done
echo "==== summary"
cat "$summary"
