#!/usr/bin/env bash
# GPU checks on a CUDA machine: the CUDA kernels against their
# references, compute-sanitizer on the fused training pass, the kernel, Warp and mapper
# benchmarks, and an end-to-end run at paper settings. A short table last; logs packed into
# $OUT/logs.tar.xz (a call brings back at most 8 files).
#
# Run from the project root after staging Taichi/Warp into /tmp/site:
#   bash tools/device_checks.sh SUBCOMMAND...
# subcommands (run in the order given):
#   check    compile + tests at once: every process that compiles starts together (16 cores)
#   compile  every kernel the later subcommands time, one process each (the offline cache hands
#            them on), with the fused pass's CUDA test (f32 under compute-sanitizer memcheck, f64)
#   tests    Taichi CUDA kernel tests (pytest-xdist if there, else one process per file), the
#            fused pass's f64 CUDA test, Warp CUDA parity tests
#   sanitize the fused pass's CUDA test under compute-sanitizer --tool memcheck
#   quick    one short call with Taichi only: the fused pass's CUDA tests (memcheck f32, f64) while
#            both passes compile, then the K = 50 step of each
#   bench    kernel benchmark K = 10, 50, 100 (R = 9600) fused, K = 50 staged (kernel profile)
#            and fused block shapes; the Warp benchmark
#   scaling  kernel benchmark K = 10 and 100 (fused)
#   mapper   mapper benchmark, 10 and 50 synthetic objects (paper settings, 640x480), and 50 with the
#            staged pass and synchronising uploads (the "before")
#   e2e      MuJoCo scenes (tabletop 200 frames, room 120, EGL), tools/reconstruct.py --backend gpu
#            (paper preset), meshes + depth/masks + sha256 sums packed into $OUT
#   e2e-pack (CPU machine, once) the mujoco/pyopengl cp312 wheels and EGL debs into device_cache/e2e
#   e2e-evaluate  (CPU machine) regenerate the scenes, check the GT meshes against the device's,
#            TSDF on the device's depth/masks, evaluate both (E2E_FILES: folder of the e2e tars)
#   cache    the Taichi/Warp kernel caches into $OUT/kernel_cache.tar.xz (carry it back as
#            device_cache/kernel_cache.tar.xz: unchanged kernels then load instead of compiling)
# Carried extras (ignored folder device_cache/): kernel_cache.tar.xz; e2e/wheels/*.whl (mujoco,
# mujoco-core, pyopengl for cp312) and e2e/gl/*.deb (libEGL & co), made by e2e-pack.
# A visit (README, Benchmarks, GPU path): call 1 carry .device/1 `bash .device/1/stage.sh`; call 2
# at once carry .device/2 `bash .device/2/stage.sh && bash tools/device_checks.sh compile bench
# mapper scaling`; call 3 while warm carry device_cache `bash tools/device_checks.sh e2e`; call 4
# `bash tools/device_checks.sh tests` if device time is left. Each call must end within 600 s.
# E2E_BACKEND=cpu E2E_FRAMES=4 E2E_PRESET=fast rehearse the e2e path on the CPU machine.
# E2E_SCENES="tabletop:60" (name:frames, space-separated) picks the e2e scenes; E2E_PRESETS="paper
# paper-faithful" runs each scene once per preset (runs/<scene>, then runs/<scene>_<preset>).
set -uo pipefail
out=${OUT:-/tmp/priormap_device}
logs="$out/logs"
mkdir -p "$logs"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
export TI_OFFLINE_CACHE_FILE_PATH=${TI_OFFLINE_CACHE_FILE_PATH:-/tmp/ticache}
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache}
if [ -f device_cache/kernel_cache.tar.xz ] && [ ! -d "$TI_OFFLINE_CACHE_FILE_PATH" ]; then
  tar -C /tmp -xJf device_cache/kernel_cache.tar.xz
fi
if [ -f /tmp/priormap_training_pass ] && [ -z "${PRIORMAP_TRAINING_PASS:-}" ]; then
  export PRIORMAP_TRAINING_PASS=$(cat /tmp/priormap_training_pass)  # decided by an earlier call
fi
summary="$out/summary.txt"
touch "$summary"
note() { echo "$*" | tee -a "$summary"; }
indent() { sed 's/^/    /' | tee -a "$summary"; }
# time_it LABEL LOG LIMIT CMD...: run with a time limit, log, note the exit code and wall time
time_it() {
  local label=$1 log=$2 limit=$3
  shift 3
  local start=$SECONDS
  timeout "$limit" "$@" >"$log" 2>&1
  local rc=$?
  note "$label: rc $rc, $((SECONDS - start)) s"
  return $rc
}
kernels_bench() {  # kernels_bench NAME ARGS...: the kernel benchmark at paper size
  local name=$1
  shift
  time_it "kernels $*" "$logs/kernels_$name.txt" 150 python tools/benchmark.py kernels --backend gpu --rays 9600 \
    --repeats 10 "$@"
  grep -E "training pass|first step|ms per step|ratio to floor" "$logs/kernels_$name.txt" | indent
}
compile_kernels() {  # a tiny run that only compiles (and caches) one training pass
  timeout 400 python tools/benchmark.py kernels --backend gpu --objects 2 --rays 64 --repeats 1 "$@"
}
sanitize() {
  local log="$logs/memcheck_fused.txt"
  time_it "compute-sanitizer memcheck, fused pass CUDA test $*" "$log" 400 \
    compute-sanitizer --tool memcheck --report-api-errors no --print-limit 20 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q \
    -p no:cacheprovider tests/kernels/test_taichi_fused_cuda.py "$@"
  grep -E "ERROR SUMMARY|passed|failed|Invalid|rror" "$log" | head -8 | indent
}
run_tests() {  # the Taichi CUDA kernel tests (and, run alone, the fused pass's and Warp's), in parallel
  local taichi="tests/kernels/test_taichi_forward.py tests/kernels/test_taichi_backward.py
    tests/kernels/test_taichi_render.py tests/kernels/test_sampler.py tests/kernels/test_taichi_adamw.py
    tests/kernels/test_taichi_runtime.py"
  if python -c "import xdist" 2>/dev/null; then
    timeout 560 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider -n 12 $taichi \
      >"$logs/tests_taichi.txt" 2>&1 &
  else
    for file in $taichi; do
      timeout 560 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider "$file" \
        >"$logs/tests_$(basename "$file" .py).txt" 2>&1 &
    done
  fi
  if [ "$what" = tests ]; then
    timeout 560 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider \
      tests/kernels/test_taichi_fused_cuda.py >"$logs/tests_fused_cuda.txt" 2>&1 &
    timeout 300 python -m pytest -q -p no:cacheprovider tests/kernels/test_warp_culling.py \
      tests/kernels/test_warp_marching_cubes.py tests/kernels/test_warp_pointcloud.py \
      tests/kernels/test_warp_reprojection.py -k "matches_reference or sphere" >"$logs/tests_warp.txt" 2>&1 &
  fi
}
split_big() {  # a file comes back from the device only if <= 16 MiB: cut larger ones into parts
  if [ -f "$1" ] && [ "$(stat -c %s "$1")" -gt 15000000 ]; then
    split -b 15000000 "$1" "$1." && rm "$1"
  fi
}
# what the benchmarks cover (a short visit sets fewer): kernel benchmark object counts, fused block
# shapes (threads x rays) beside the default, mapper object counts, the "before" mapper run, and
# the kernel profile of the staged pass (compiled apart: the profiler is part of Taichi's cache key)
BENCH_OBJECTS=${BENCH_OBJECTS-"10 50 100"}
compile_jobs() {  # background jobs that compile (and cache) what bench, mapper and e2e run
  if [ "$STAGED_PROFILE" = 1 ]; then
    PRIORMAP_TAICHI_PROFILE=1 compile_kernels --training staged >"$logs/compile_staged_profile.txt" 2>&1 &
  fi
  compile_kernels --training staged >"$logs/compile_staged.txt" 2>&1 &
  if [ "$MAPPER_BEFORE" = 1 ]; then
    compile_kernels --training staged --model background >"$logs/compile_staged_background.txt" 2>&1 &
  fi
  for shape in $FUSED_SHAPES; do
    compile_kernels --training fused --block-threads "${shape%x*}" --block-rays "${shape#*x}" \
      >"$logs/compile_fused_$shape.txt" 2>&1 &
  done
  # the mapper's kernels (objects), its background model's training pass in a process of its own,
  # and the point queries of meshing (e2e)
  echo '{"background": {"enabled": false}}' >/tmp/no_background.json
  timeout 400 python tools/benchmark.py mapper --backend gpu --synthetic-objects 4 --frames 2 --warmup 1 \
    --config /tmp/no_background.json >"$logs/compile_mapper.txt" 2>&1 &
  compile_kernels --model background >"$logs/compile_background.txt" 2>&1 &
  timeout 400 python -c '
import numpy as np
from kernels.taichi import runtime
runtime.init("gpu")
from engine.config import BackgroundConfig
from kernels.spec import ModelSpec
from kernels.taichi.field import build_kernels
from kernels.taichi.params import ObjectModels
for spec in (ModelSpec(), BackgroundConfig().spec(ModelSpec())):
    models = ObjectModels(spec, runtime.dtype("f32"), capacity=1)
    models.initialise([0], seed=0)
    print(build_kernels(spec, runtime.dtype("f32")).query_points(models, np.zeros((8, 3)), 0, True)[0].shape)
' >"$logs/compile_queries.txt" 2>&1 &
  timeout 300 python -m pytest -q -p no:cacheprovider tests/kernels/test_warp_culling.py \
    tests/kernels/test_warp_marching_cubes.py tests/kernels/test_warp_pointcloud.py \
    tests/kernels/test_warp_reprojection.py -k "matches_reference or sphere" >"$logs/tests_warp.txt" 2>&1 &
}
decide_pass() {  # the training pass the rest of this machine's visit uses (kept in /tmp for later calls)
  # The object model's fused plan (87 KB) exceeds the 48 KB of shared memory Taichi 1.7.4 can give
  # a kernel (fused.TAICHI_SHARED_LIMIT_BYTES), so build_kernels trains it staged on CUDA whatever
  # this says; TRY_FUSED=1 with passing fused CUDA tests asks for the fused pass where a plan fits.
  if [ "${TRY_FUSED:-0}" = 1 ] && grep -q "ERROR SUMMARY: 0 errors" "$logs/memcheck_fused.txt" \
     && grep -q " passed" "$logs/memcheck_fused.txt" \
     && ! grep -q "failed" "$logs/memcheck_fused.txt" && grep -q " passed" "$logs/tests_fused_cuda_f64.txt" \
     && ! grep -q "failed" "$logs/tests_fused_cuda_f64.txt"; then
    echo fused >/tmp/priormap_training_pass
  else
    echo staged >/tmp/priormap_training_pass
  fi
  export PRIORMAP_TRAINING_PASS=$(cat /tmp/priormap_training_pass)
  note "training pass for the rest of the visit: $PRIORMAP_TRAINING_PASS (fused only with TRY_FUSED=1 and its CUDA tests and memcheck passing)"
}
FUSED_SHAPES=${FUSED_SHAPES-"128x4 64x2 96x5"}
MAPPER_OBJECTS=${MAPPER_OBJECTS-"50 10"}
MAPPER_BEFORE=${MAPPER_BEFORE-1}
STAGED_PROFILE=${STAGED_PROFILE-1}
WARP_BENCH=${WARP_BENCH-1}

command -v compute-sanitizer >/dev/null || export PATH=$PATH:/usr/local/cuda/bin
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader | indent
fi
python -c "import taichi, warp; print('taichi', taichi.__version__, 'warp', warp.config.version)" 2>/dev/null | indent

for what in "$@"; do
  case "$what" in
  check | compile | tests)
    # Everything that compiles starts at once, one process each (the offline cache hands the
    # kernels on to the timings); correctness first, timings later one at a time.
    export PRIORMAP_TAICHI_MEMORY_FRACTION=0.03
    start=$SECONDS
    if [ "$what" != tests ]; then
      sanitize -k f32 &
      timeout 560 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider \
        tests/kernels/test_taichi_fused_cuda.py -k f64 >"$logs/tests_fused_cuda_f64.txt" 2>&1 &
      compile_jobs
    fi
    if [ "$what" != compile ]; then
      run_tests
    fi
    wait
    unset PRIORMAP_TAICHI_MEMORY_FRACTION
    note "$what (parallel): $((SECONDS - start)) s"
    grep -H -E "first step|Error|rror:" "$logs"/compile_*.txt 2>/dev/null | sed "s|$logs/||" | head -12 | indent
    for log in "$logs"/tests_*.txt; do
      [ -f "$log" ] && echo "$(basename "$log" .txt): $(grep -E "passed|failed|error" "$log" | tail -1)"
    done | indent
    [ "$what" != tests ] && decide_pass
    ;;
  quick)
    # A visit of one call (Taichi only, ~7 min): the fused pass's CUDA tests (f32 under memcheck,
    # f64) run while the two training passes compile, then the paper-size step of each is timed
    # (the tests may still hold the card: the timings are an upper bound, said in the summary).
    export PRIORMAP_TAICHI_MEMORY_FRACTION=0.03
    start=$SECONDS
    sanitize -k f32 &
    timeout 380 env PRIORMAP_TEST_BACKEND=gpu python -m pytest -q -p no:cacheprovider \
      tests/kernels/test_taichi_fused_cuda.py -k f64 >"$logs/tests_fused_cuda_f64.txt" 2>&1 &
    compile_kernels --training fused >"$logs/compile_fused.txt" 2>&1 &
    fused_compile=$!
    compile_kernels --training staged >"$logs/compile_staged.txt" 2>&1 &
    staged_compile=$!
    wait "$fused_compile" "$staged_compile"
    unset PRIORMAP_TAICHI_MEMORY_FRACTION
    note "compiled both passes: $((SECONDS - start)) s; tests still running: $(jobs -r | wc -l)"
    kernels_bench fused_50 --objects 50 --training fused
    kernels_bench staged_50 --objects 50 --training staged
    # Taichi's own IR passes off (the CPU default): does CUDA keep its speed, and how fast is the compile?
    PRIORMAP_TAICHI_ADVANCED_OPTIMIZATION=0 kernels_bench fused_50_no_advanced_opt --objects 50 --training fused
    wait
    for log in "$logs"/tests_*.txt; do
      [ -f "$log" ] && echo "$(basename "$log" .txt): $(grep -E "passed|failed|error" "$log" | tail -1)"
    done | indent
    decide_pass
    ;;
  sanitize)
    sanitize
    ;;
  bench)
    for objects in $BENCH_OBJECTS; do
      kernels_bench "fused_$objects" --objects "$objects" --training fused
    done
    for shape in $FUSED_SHAPES; do
      kernels_bench "fused_50_$shape" --objects 50 --training fused --block-threads "${shape%x*}" \
        --block-rays "${shape#*x}"
    done
    if [ "$STAGED_PROFILE" = 1 ]; then
      PRIORMAP_TAICHI_PROFILE=1 kernels_bench staged_50_profile --objects 50 --training staged
    else
      kernels_bench staged_50 --objects 50 --training staged
    fi
    if [ "$WARP_BENCH" = 1 ]; then
      time_it "warp benchmark" "$logs/warp.txt" 200 python tools/benchmark.py warp --backend gpu
      tail -6 "$logs/warp.txt" | indent
    fi
    ;;
  scaling)
    for objects in 10 100; do
      kernels_bench "fused_$objects" --objects "$objects" --training fused
    done
    ;;
  mapper)
    for objects in $MAPPER_OBJECTS; do
      time_it "mapper $objects objects" "$logs/mapper_$objects.txt" 240 python tools/benchmark.py mapper \
        --backend gpu --synthetic-objects "$objects" --frames 16 --warmup 4 --json "$logs/mapper_$objects.json"
      grep -E "^\| |samples/s" "$logs/mapper_$objects.txt" | indent
    done
    # "before": the staged pass and synchronising uploads (the code paths the mapper used before
    # issue 12)
    if [ "$MAPPER_BEFORE" = 1 ]; then
      time_it "mapper 50 objects, staged pass + synchronising uploads" "$logs/mapper_50_before.txt" 240 \
        env PRIORMAP_TRAINING_PASS=staged PRIORMAP_SYNC_UPLOADS=1 python tools/benchmark.py mapper --backend gpu \
        --synthetic-objects 50 --frames 16 --warmup 4 --json "$logs/mapper_50_before.json"
      grep -E "^\| |samples/s" "$logs/mapper_50_before.txt" | indent
    fi
    ;;
  e2e)
    backend=${E2E_BACKEND:-gpu}
    presets=${E2E_PRESETS:-${E2E_PRESET:-paper}}  # the first one's run is runs/<scene>, the others' runs/<scene>_<preset>
    data=${E2E_DATA:-/tmp/e2e}
    pack=device_cache/e2e
    if [ "$backend" = gpu ]; then
      for deb in "$pack"/gl/*.deb; do dpkg -x "$deb" /; done
      ldconfig
      python -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
        "$pack"/wheels/*.whl 2>&1 | tail -2
      export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
      [ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ] && \
        export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
    fi
    export MUJOCO_GL=egl
    rm -rf "$data"
    for scene in ${E2E_SCENES:-tabletop:${E2E_FRAMES:-200} room:${E2E_FRAMES:-120}}; do
      name=${scene%:*}
      frames=${scene#*:}
      time_it "generate $name ($frames frames)" "$logs/generate_$name.txt" 400 python tools/generate_scene.py \
        --preset "$name" --frames "$frames" --out "$data/$name" --seed 0 --no-progress || continue
      runs=()
      for preset in $presets; do
        run=$name
        [ "$preset" = "${presets%% *}" ] || run=${name}_$preset
        runs+=("runs/$run")
        time_it "reconstruct $name --backend $backend --preset $preset" "$logs/reconstruct_$run.txt" 500 \
          python tools/reconstruct.py "$data/$name/seq0" --out "$data/runs/$run" --backend "$backend" \
          --preset "$preset" --seed 0 --no-progress
        python -c 'import json, statistics, sys
timings = json.load(open(sys.argv[1]))
rows = timings["per_frame"][5:] or timings["per_frame"]
keys = [key for key in rows[0] if key != "frame"]
print("median ms/frame after frame 5:", {key: round(statistics.median(row.get(key, 0.0) for row in rows), 1)
                                         for key in keys}, "final meshing ms", round(timings["final_meshing_ms"]))' \
          "$data/runs/$run/timings.json" 2>&1 | indent
      done
      # what the CPU machine needs to evaluate beside TSDF on the same frames: the meshes, this
      # machine's depth and masks (its renderer differs from the CPU machine's), checksums
      (cd "$data" && find "$name" -name "*.ply" -path "*meshes*" | sort | xargs sha256sum >"runs/$name/gt_meshes.sha256"
       cd "$data/$name/seq0" && sha256sum rgb/rgb_0.png rgb/rgb_1.png depth/depth_0.png >>"../../runs/$name/gt_meshes.sha256")
      tar -C "$data" -cJf "$out/e2e_$name.tar.xz" --exclude checkpoint.npz "${runs[@]}" "$name/seq0/depth" \
        "$name/seq0/semantic_instance" "$name/seq0/semantic_class" "$name/seq0/traj_w_c.txt" "$name/seq0/scene.json"
      note "e2e_$name.tar.xz: $(du -h "$out/e2e_$name.tar.xz" | cut -f1)"
      split_big "$out/e2e_$name.tar.xz"
    done
    ;;
  e2e-pack)
    # On the CPU machine, once: what e2e needs on the device and the device lacks, into
    # device_cache/e2e (~14 MB; carry device_cache in the e2e call, not beside .device/2: 64 MiB)
    pack=device_cache/e2e
    mkdir -p "$pack/wheels" "$pack/gl" /tmp/amd64/partial
    python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
      -d "$pack/wheels" mujoco==4.1.0 mujoco-core==4.1.0 pyopengl==4.0.0
    apt_options='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
    apt-get $apt_options update >/dev/null 2>&1
    (cd "$pack/gl" && apt-get $apt_options download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2 \
      >/dev/null 2>&1)
    ls "$pack"/wheels "$pack"/gl | indent
    note "device_cache/e2e: $(du -sh "$pack" | cut -f1)"
    ;;
  e2e-evaluate)
    # On the CPU machine, with the device's e2e_<scene>.tar.xz[.aa ...] in $E2E_FILES: regenerate
    # each scene here (same seed: the same GT meshes, checked by sha256), put the device's depth
    # and masks in place of the local renders (so both methods see the same frames; only the rgb
    # differs, by renderer), run the TSDF baseline on them, evaluate both.
    files=${E2E_FILES:?set E2E_FILES to the folder holding the device e2e_*.tar.xz files}
    data=${E2E_DATA:-data/e2e}
    mkdir -p "$data/device"
    for name in tabletop room; do
      ls "$files"/e2e_$name.tar.xz* >/dev/null 2>&1 || { note "$name: no e2e_$name.tar.xz in $files"; continue; }
      cat "$files"/e2e_$name.tar.xz* | tar -C "$data/device" -xJf -
      frames=$(ls "$data/device/$name/seq0/depth" | wc -l)
      time_it "generate $name here ($frames frames)" "$logs/generate_$name.txt" 3000 python tools/generate_scene.py \
        --preset "$name" --frames "$frames" --out "$data/$name" --seed 0 --no-progress || continue
      (cd "$data" && grep "meshes" "device/runs/$name/gt_meshes.sha256" | sha256sum -c --quiet) \
        && note "$name: GT meshes identical to the device's" || note "$name: GT MESHES DIFFER from the device's"
      for folder in depth semantic_instance semantic_class; do
        cp "$data/device/$name/seq0/$folder"/* "$data/$name/seq0/$folder/"
      done
      time_it "TSDF $name" "$logs/tsdf_$name.txt" 3000 python tools/reconstruct.py "$data/$name/seq0" \
        --out "$data/runs/${name}_tsdf" --method tsdf --seed 0 --no-progress
      for run in "$data/device/runs/$name" "$data/device/runs/${name}"_* "$data/runs/${name}_tsdf"; do
        [ -d "$run" ] || continue
        time_it "evaluate $run" "$logs/evaluate_$(basename "$run").txt" 3000 python tools/evaluate.py "$run" \
          --gt "$data/$name/seq0"
        [ -f "$run/eval/metrics.md" ] && head -30 "$run/eval/metrics.md" | indent
      done
    done
    ;;
  cache)
    tar -C "$(dirname "$TI_OFFLINE_CACHE_FILE_PATH")" -cJf "$out/kernel_cache.tar.xz" \
      "$(basename "$TI_OFFLINE_CACHE_FILE_PATH")" "$(basename "$WARP_CACHE_PATH")" 2>/dev/null
    note "kernel cache: $(du -h "$out/kernel_cache.tar.xz" | cut -f1) (cat kernel_cache.tar.xz.* if split)"
    split_big "$out/kernel_cache.tar.xz"
    ;;
  *)
    note "unknown subcommand $what"
    ;;
  esac
done
tar -C "$out" -cJf "$out/logs.tar.xz" logs && rm -rf "$logs"
echo "==== summary"
cat "$summary"
