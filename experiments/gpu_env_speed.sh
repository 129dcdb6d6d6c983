#!/usr/bin/env bash
# The environment at hardware speed (`bench env` on the `paper` houses), designed to finish within 6 minutes of GPU
# wall time including compiles (needs .whl as gpu_bench.sh does). Three runs, each cut at its share of LIMIT and
# writing its JSON to $OUT after every measured row, so one that overruns costs only its own figures:
#   physics   MJX (ms per mjx.step, env-steps/s) and kinematic physics at batches $BATCHES -> bench_env_physics.json
#   render    the tiled caster beside the brute-force one at batch $RENDER_BATCH, then $CHECK_RAYS panorama rays
#             from random free poses against vmapped mjx.ray (ids equal, depth difference) -> bench_env_render.json
#   kinematic $KIN_CHECK random actions through the MJX agent and the kinematic agent from the same start poses
#             (within 5 cm, overlaps) -> bench_env_kinematic.json
#   LIMIT (s, default 340); NO_INSTALL (unset) to try it on a CPU; CONFIG (paper); VIEWS, HW (12, 64);
#   BATCHES (1,1024); RENDER_BATCH (1024); CHECK_RAYS (1000000); KIN_CHECK (10000); HOUSES (4).
set -u
T0=$(date +%s)
LIMIT=${LIMIT:-340}
CONFIG=${CONFIG:-paper}
OUT=${OUT:-/tmp/out}
VIEWS=${VIEWS:-12}
HW=${HW:-64}
HOUSES=${HOUSES:-4}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"     # the same install and XLA settings as paper_gpu_run.sh
gpu_install || exit 1
gpu_xla_env
run() {  # share-of-LIMIT (percent), name, bench env args...
  local share=$1 name=$2; shift 2
  local left=$(( LIMIT - ($(date +%s) - T0) )) budget=$(( LIMIT * share / 100 ))
  [ "$budget" -gt "$left" ] && budget=$left
  [ "$budget" -le 10 ] && { echo "$name: skipped (no time left)"; return; }
  echo "== $name (budget $budget s)"
  timeout "$budget" python3 -m experiments.bench env --config "$CONFIG" --views "$VIEWS" --hw "$HW" \
    --houses "$HOUSES" --loop-max-batch 0 --repeats 2 --out "$OUT/bench_env_$name.json" "$@" 2>&1 \
    | drop_warp_noise | tee "$OUT/bench_env_$name.log"
}
run 47 physics --parts mjx,kinematic --batch "${BATCHES:-1,1024}" --actions 10
run 30 render --parts render --batch "${RENDER_BATCH:-1024}" --ref-max-rays 500000 --check-rays "${CHECK_RAYS:-1000000}"
run 23 kinematic --parts kinematic --batch 1 --actions 1 --repeats 1 --kinematic-check "${KIN_CHECK:-10000}"
echo "script done at $(( $(date +%s) - T0 )) s"
