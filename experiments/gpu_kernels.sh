#!/usr/bin/env bash
# `experiments.bench_kernels` on a GPU at the `paper` sizes (needs .whl as paper_gpu_run.sh does; about 2-3
# minutes): the detection loss's Hungarian matching of 12 x 15 poses (old while-loop solver per planning step
# against the loop-free solver per step and over every pose at once) and the graph memory's all-pairs distances and
# hop lists (serial loops against min-plus squaring and pointer doubling), each with compile time apart from call
# time and the kernels / loops of its compiled program. Writes $OUT/bench_kernels.json and $OUT/bench_kernels.log.
#   LIMIT (s, default 200): the benchmark's wall budget; NO_INSTALL (unset) and CONFIG=tiny to try it on a CPU.
#   Extra arguments go to the benchmark (e.g. --matching-variants dijkstra/scan,closure/batched).
# XLA's compile cache is not used here: a second run on the same machine would otherwise report cache hits as
# compile times.
set -u
T0=$(date +%s)
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"
gpu_install || exit 1
gpu_xla_env
unset JAX_COMPILATION_CACHE_DIR
timeout "${LIMIT:-200}" python3 -m experiments.bench_kernels --config "${CONFIG:-paper}" --out "$OUT/bench_kernels.json" \
  "$@" 2>&1 | drop_warp_noise | tee "$OUT/bench_kernels.log"
echo "script done at $(( $(date +%s) - T0 )) s"
