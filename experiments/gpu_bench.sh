#!/usr/bin/env bash
# GPU benchmarks that explain the `paper` pretraining step's time, designed to finish within 10 minutes (needs .whl
# as paper_gpu_run.sh does): the perception trunk's forward + backward inside a one-step scan, with
# both convolution implementations (model.conv_impl im2col / lax) and decoders switched off (`bench perception`;
# VARIANTS picks which), the heatmap head's transposed convolutions (`bench upsample`), and the environment's
# physics and panoramic rendering at the pretraining batch (`bench env`). Each benchmark writes its JSON to $OUT
# and is cut at its share of LIMIT, so one that overruns costs only its own figures.
#   LIMIT (s, default 540); NO_INSTALL (unset) to try it on a CPU; CONFIG (paper).
#   BENCHES (default "perception upsample env"): which to run; "schedule" (not in the default: it needs a run of
#          its own) runs `bench schedule` on one batch of 32 val_unseen episodes of reduced `paper` houses (built on
#          the host CPU first) with the untrained model, lock-step planning against quorum 0 (eval.plan_quorum).
set -u
T0=$(date +%s)
LIMIT=${LIMIT:-540}
CONFIG=${CONFIG:-paper}
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"     # the same install and XLA settings as paper_gpu_run.sh
gpu_install || exit 1
gpu_xla_env
bench() {  # share-of-LIMIT (percent), name, args...
  local share=$1 name=$2; shift 2
  local left=$(( LIMIT - ($(date +%s) - T0) )) budget=$(( LIMIT * share / 100 ))
  [ "$budget" -gt "$left" ] && budget=$left
  [ "$budget" -le 10 ] && { echo "$name: skipped (no time left)"; return; }
  echo "== $name (budget $budget s)"
  timeout "$budget" python3 -m experiments.bench "$name" --config "$CONFIG" --out "$OUT/bench_$name.json" "$@" 2>&1 \
    | drop_warp_noise | tee "$OUT/bench_$name.log"
}
BENCHES=${BENCHES:-perception upsample env}
on() { case " $BENCHES " in *" $1 "*) return 0;; esac; return 1; }
on perception && bench 60 perception --batch 12 --conv-impls im2col,lax --variants ${VARIANTS:-full,trunk_only,no_waypoint}
on upsample && bench 10 upsample --batch 12
on env && bench 30 env --batch 12,1024 --houses 2 --actions 10 --repeats 2 --ref-max-rays 0 --loop-max-batch 0 \
  --set env.agent.solver_iterations=2
if on schedule; then
  S="--set data.train_houses=1 --set data.val_unseen_houses=2 --set data.test_unseen_houses=1"
  JAX_PLATFORMS=cpu python3 -m experiments.build_dataset --config "$CONFIG" $S --out data/bench --workers 16 \
    > "$OUT/build_bench.log" 2>&1 || { tail -20 "$OUT/build_bench.log"; exit 1; }
  bench 100 schedule $S --set eval.batch_size=32 --set env.agent.solver_iterations=2 --data data/bench \
    --policies model --quorums 1,0
fi
echo "script done at $(( $(date +%s) - T0 )) s"
