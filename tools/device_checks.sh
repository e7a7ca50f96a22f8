#!/usr/bin/env bash
# GPU checks on a CUDA machine: the CUDA kernels against their
# references, then the kernel, Warp and mapper benchmarks. Writes logs under $OUT.
# Run after staging Taichi/Warp into /tmp/site:  bash tools/device_checks.sh [tests|bench|all]
set -uo pipefail
what=${1:-all}
out=${OUT:-/tmp/priormap_device}
mkdir -p "$out"
export PYTHONPATH=/tmp/site:$PWD
for wheel in .device/2/wheels/*.whl; do
  [ -f "$wheel" ] && python -m zipfile -e "$wheel" /tmp/site >/dev/null
done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
if [ "$what" = tests ] || [ "$what" = all ]; then
  PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider \
    tests/kernels/test_taichi_forward.py tests/kernels/test_taichi_backward.py \
    tests/kernels/test_taichi_render.py tests/kernels/test_sampler.py 2>&1 | tail -15 | tee "$out/taichi_tests.txt"
  # the opt-in shared-memory build of the fused training pass, in a process of its own
  PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider tests/kernels/test_taichi_fused_cuda.py 2>&1 \
    | tail -15 | tee "$out/taichi_fused_tests.txt"
  python -m pytest -q -p no:cacheprovider tests/kernels/test_warp_culling.py tests/kernels/test_warp_marching_cubes.py \
    tests/kernels/test_warp_pointcloud.py tests/kernels/test_warp_reprojection.py \
    -k "matches_reference or sphere" 2>&1 | tail -15 | tee "$out/warp_tests.txt"
fi
if [ "$what" = bench ] || [ "$what" = all ]; then
  python tools/benchmark.py kernels --backend gpu --objects 50 --rays 9600 --repeats 10 2>&1 | tail -20 | tee "$out/bench_kernels.txt"
  python tools/benchmark.py kernels --backend gpu --objects 50 --rays 9600 --repeats 10 --training fused 2>&1 \
    | tail -20 | tee "$out/bench_kernels_fused.txt"
  python tools/benchmark.py warp --backend gpu 2>&1 | tail -12 | tee "$out/bench_warp.txt"
  python tools/benchmark.py mapper --backend gpu --synthetic-objects 50 --frames 14 --warmup 4 \
    --json "$out/bench_mapper.json" 2>&1 | tail -12 | tee "$out/bench_mapper.txt"
fi
