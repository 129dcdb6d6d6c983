#!/usr/bin/env bash
# Issue 40's graph recipe (gpu_graph_recipe.sh's training: tiny-graph on the navigation graph, no pretraining,
# gpu_common.sh's graph_recipe_sets) fine-tuned on the other two families in turn, within one 10-minute command:
# SynRxR-CE's paths on the graph (reported as SynRxR: SR, nDTW, SDTW) and SynREVERIE (SR, RGS). Each family is a
# run of its own (runs/gpu_family_FAMILY), evaluated on the whole val_unseen by the trainer's end-of-run table
# (the model with true and shuffled instructions, random waypoints, the expert); its logs and tables land in
# $OUT/FAMILY (paper_gpu_run.sh's files), packed into $OUT/FAMILY.tar when its run ends, so a cut command keeps
# the families it finished.
#   needs: .whl and .textmodel (the tokenizer files are enough: the tiny text encoder is random).
#   FAMILIES ("SynRxR-CE SynREVERIE"), TRAIN_HOUSES (200), VAL_HOUSES (12), FINETUNE_S (60) per family,
#   FINETUNE_ITERS (1200), LIMIT (270) per family: paper_gpu_run.sh's budget, the shared data build included in
#   the first; SETS: more --set overrides after the recipe's own (gpu_graph_recipe.sh's SETS, BATCH, CKPT_EVERY);
#   CONFIG (tiny-graph; small-graph: its 3-goal data), TEST_HOUSES (4) as in gpu_graph_recipe.sh.
# RxR's paths have up to data.rxr_max_hops (12) hops: its rollouts get 14 planning steps in training and 20 in
# the evaluation (tiny's 6 and 15 would end most episodes before their goal).
set -u
T0=$(date +%s)
OUT=${OUT:-/tmp/out}
. "$(dirname "$0")/gpu_common.sh"
R=$(graph_recipe_sets)
for FAM in ${FAMILIES:-SynRxR-CE SynREVERIE}; do
  F=""
  [ "$FAM" = SynRxR-CE ] && F="--set train.finetune_max_steps=14 --set eval.max_steps_rxr=20"
  rm -rf "runs/gpu_family_$FAM"
  CONFIG=${CONFIG:-tiny-graph} RUN_NAME="gpu_family_$FAM" PRETRAIN_ITERS=0 FINETUNE_ITERS=${FINETUNE_ITERS:-1200} \
    FINETUNE_S=${FINETUNE_S:-60} TRAIN_HOUSES=${TRAIN_HOUSES:-200} VAL_HOUSES=${VAL_HOUSES:-12} \
    TEST_HOUSES=${TEST_HOUSES:-4} \
    BASELINES=random,expert LIMIT=${LIMIT:-270} OUT="$OUT/$FAM" SETS="$R --set train.family=$FAM $F" \
    bash "$(dirname "$0")/paper_gpu_run.sh" 2>&1 | tail -40
  # one file per finished family (fewer files to copy back); the family still running stays as its files
  tar -C "$OUT" -cf "$OUT/$FAM.tar" "$FAM" && rm -rf "${OUT:?}/$FAM"
  echo "$FAM done at $(( $(date +%s) - T0 )) s"
done
