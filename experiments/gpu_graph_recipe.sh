#!/usr/bin/env bash
# Issue 40's GPU recipe on the navigation graph: `paper_gpu_run.sh` with CONFIG=tiny-graph (the planner of `tiny`
# learning the graph, no pretraining) at GPU scale, then the learning curve (every kept checkpoint on val_unseen,
# true, shuffled and same-start instructions: experiments.learning_curve) and val_seen, within one 10-minute command.
# Everything lands in $OUT: eval.md, learning_curve.png, val_seen.md and all.tar (logs, summary, train.jsonl,
# the curve's JSON, the picture strip, the val_seen results), the tar rewritten after each stage, so a cut run
# keeps what it finished.
#   needs: .whl and .textmodel (the tokenizer files are enough: the tiny text encoder is random).
#   TRAIN_HOUSES (400), VAL_HOUSES (12), TEST_HOUSES (4: a single house may hold no start with small-graph's 3
#   goals, and an empty split is refused), FINETUNE_S (150), FINETUNE_ITERS (1200), BATCH (64), CKPT_EVERY (300),
#   LIMIT (430: the training script's budget, data build included; the curve and val_seen take ~220 s more);
#   PRETRAIN_ITERS (0: none, as tiny-graph), PRETRAIN_S (60): pretraining before fine-tuning (paper_gpu_run.sh's);
#   SETS: more --set overrides after the recipe's own. NO_INSTALL=1 tries it on a CPU.
#   CONFIG (tiny-graph): the preset; small-graph is the wider planner on data where every start leads to 3 goals
#   that only the instruction tells apart (experiments/results/2026-12-25_h200_small-graph, run B: CONFIG=small-graph
#   TRAIN_HOUSES=240 FINETUNE_ITERS=1050 FINETUNE_S=300 CKPT_EVERY=350 LIMIT=470 VAL_SEEN_EPISODES=128).
# The recipe's own overrides: gpu_common.sh's graph_recipe_sets. Figures: experiments/results/
# 2026-12-22_h100_tiny-graph, 2026-12-24_h200_tiny-graph.
set -u
T0=$(date +%s)
OUT=${OUT:-/tmp/out}
W=/tmp/recipe_out
CONFIG=${CONFIG:-tiny-graph}
RUN=$PWD/runs/gpu_$CONFIG
rm -rf "$W" "$RUN"; mkdir -p "$W" "$OUT"     # a new run each time (the settings may differ)
. "$(dirname "$0")/gpu_common.sh"
R=$(graph_recipe_sets)
pack() {
  cp "$RUN/eval.md" "$OUT/" 2>/dev/null; cp "$RUN/learning_curve.png" "$OUT/" 2>/dev/null
  cp "$W/val_seen/tables.md" "$OUT/val_seen.md" 2>/dev/null
  tar -C / -cf "$OUT/all.tar" --exclude="checkpoints" "${W#/}" "${RUN#/}" 2>/dev/null
  echo "packed at $(( $(date +%s) - T0 )) s"
}
CONFIG=$CONFIG PRETRAIN_ITERS=${PRETRAIN_ITERS:-0} PRETRAIN_S=${PRETRAIN_S:-60} FINETUNE_ITERS=${FINETUNE_ITERS:-1200} FINETUNE_S=${FINETUNE_S:-150} \
  TRAIN_HOUSES=${TRAIN_HOUSES:-400} VAL_HOUSES=${VAL_HOUSES:-12} TEST_HOUSES=${TEST_HOUSES:-4} \
  BASELINES=random,expert LIMIT=${LIMIT:-430} \
  OUT=$W SETS="$R" bash "$(dirname "$0")/paper_gpu_run.sh"
pack
NO_INSTALL=1 gpu_install >/dev/null      # the import path (the wheels were installed above)
gpu_xla_env
D="--set data.train_houses=${TRAIN_HOUSES:-400} --set data.val_unseen_houses=${VAL_HOUSES:-12}"
D="$D --set data.test_unseen_houses=${TEST_HOUSES:-4}"   # paper_gpu_run.sh's data settings: the same dataset is read
S="$D --set env.mode=discrete --set env.agent.solver_iterations=2 $R"
python3 -m experiments.learning_curve --config "$CONFIG" --run "$RUN" $S 2>&1 | drop_warp_noise | tee "$W/curve.log"
pack
python3 -m experiments.evaluate --config "$CONFIG" --checkpoint "$RUN/checkpoints" --split val_seen \
  --family r2r --policy model,random,expert --instructions true,shuffled,same_start \
  --max-episodes "${VAL_SEEN_EPISODES:-256}" --out "$W/val_seen" $S 2>&1 | drop_warp_noise \
  | tee "$W/val_seen.log" | tail -30
pack
echo "recipe done at $(( $(date +%s) - T0 )) s"
