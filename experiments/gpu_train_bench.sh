#!/usr/bin/env bash
# The pretraining step's throughput on one GPU, the new program beside the earlier one in one process
# (`experiments.bench_train --programs`): compile s, it/s, agent steps/s, achieved TFLOP/s and MFU, kernels per
# iteration and XLA's memory, table on stdout and JSON after every row in $OUT/bench_train.json. Designed to
# finish within 8 minutes: the `paper` pretraining step compiled in 176 s on an H100 before, so each program
# compiles once (XLA's cache in the working tree, .jax_cache_gpu/, makes a second run on the same machine skip
# the compiles) and runs ITERS timed iterations after one warm-up. The new program is measured first, so a run
# cut at LIMIT still has it; the earlier one's row follows.
#   needs: .whl and .textmodel, as paper_gpu_run.sh (README "Running on a GPU").
#   LIMIT (s, default 420): wall budget of the benchmark (the install and a ~20 s data build come before it).
#   CONFIG (paper); NO_INSTALL (unset) to try it on a CPU (CONFIG=tiny NO_INSTALL=1 ITERS=1).
#   ITERS (3); PROGRAMS (packed:bfloat16,scan:float32); TRAIN_HOUSES (2: a pretraining batch needs 12 episodes).
#   SETS: extra --set overrides for the data build and both programs (e.g. "--set train.perceive_chunk=24"; with
#         "--set model.text_encoder=random --set data.map_text_encoder=random" a random text encoder of the same
#         size, the same FLOPs, needs only the tokenizer files of .textmodel, not its weights).
set -u
T0=$(date +%s)
LIMIT=${LIMIT:-420}
CONFIG=${CONFIG:-paper}
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"
gpu_install || exit 1
D="--set data.train_houses=${TRAIN_HOUSES:-2} --set data.val_unseen_houses=1 --set data.test_unseen_houses=1"
gpu_build_data "$OUT/build.log" $D ${SETS:-} || exit 1
gpu_xla_env
timeout "$LIMIT" python3 -m experiments.bench_train --config "$CONFIG" $D ${SETS:-} --phase pretrain \
  --iters "${ITERS:-3}" --programs "${PROGRAMS:-packed:bfloat16,scan:float32}" --json "$OUT/bench_train.json" 2>&1 \
  | drop_warp_noise | tee "$OUT/bench_train.log"
echo "script done at $(( $(date +%s) - T0 )) s"
