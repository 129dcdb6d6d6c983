#!/usr/bin/env bash
# The multi-process start of experiments.train on one host with 2 GPUs, one process per GPU, joined by
# jax.distributed (experiments.multihost_check: parameters initialised on each process's own CPU and placed
# replicated over both GPUs, one jitted program, process 0's once-only step while process 1 waits). About a minute.
#   Writes $OUT/multihost_0.json and multihost_1.json (one JSON line each) and their .log files.
#   NO_INSTALL (unset) to try it on a CPU (then both processes use the CPU).
set -u
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"
gpu_install || exit 1
PORT=${PORT:-12391}
for i in 0 1; do
  CUDA_VISIBLE_DEVICES=$i JAX_COORDINATOR_ADDRESS=127.0.0.1:$PORT JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=$i SLEEP=3 \
    timeout 300 python3 -m experiments.multihost_check > "$OUT/multihost_$i.json" 2> "$OUT/multihost_$i.log" &
done
wait
for i in 0 1; do echo "process $i: $(tail -1 "$OUT/multihost_$i.json")"; tail -3 "$OUT/multihost_$i.log" | drop_warp_noise; done
