#!/usr/bin/env bash
# The `paper` config end to end on one GPU, designed to finish within 10 minutes: install the wheels in .whl/,
# build a reduced SynR2R-CE dataset, pretrain and fine-tune under time budgets, evaluate val_unseen (the model and
# the shortest-path expert), and copy logs, summary, tables and the picture strip of one evaluated episode to $OUT
# (7 files: build.log and train.log, and under $OUT/run summary.json, loss_curves.png, eval.md, the strip and
# rest.tar).
#
# Across runs: the run directory (runs/gpu_$CONFIG), the dataset (data/) and XLA's compile cache (.jax_cache_gpu/)
# are git-ignored paths of the working tree, which stay on the machine between runs. So a run cut short is
# continued by running the script again on the same machine (`--resume`): one cut short in the evaluation resumes
# at the final checkpoint and only evaluates, with the evaluation's program loaded from the cache when the first
# run compiled it. Run it again with the SAME settings below (a resume checks the config).
#
#   needs: .whl (mujoco, mujoco-mjx, trimesh, glfw wheels for cp312) and .textmodel
#          (python -m experiments.pack_text_model .textmodel); both are git-ignored. See README "Running on a GPU".
#   LIMIT (s, default 560): wall budget of the whole script; the trainer gets what the data build leaves, and
#          the copy to $OUT runs after it (keep LIMIT some 20 s under any outer timeout). A trainer still running
#          at the limit gets SIGTERM and checkpoints the state it reached (exit status 143; the end-of-run
#          evaluation is then skipped, and gpu_graph_recipe.sh's learning curve includes that checkpoint).
#   CONFIG (paper), NO_INSTALL (unset): for trying the script on a CPU (CONFIG=tiny NO_INSTALL=1).
#   RUN_NAME (gpu_$CONFIG): the run folder under runs/ (another name: a run apart from the preset's).
#   PRETRAIN_S, FINETUNE_S (default 60, 40): the phases' time budgets; TRAIN_HOUSES, VAL_HOUSES, TEST_HOUSES
#          (16, 2, 1).
#   PRETRAIN_ITERS (default 5000): 0 skips pretraining and its compile (the model is fine-tuned from its
#          initialisation: for a LIMIT too short for both compiles; say so beside its figures).
#   FINETUNE_ITERS (default 2000): 0 skips fine-tuning and its compile; with PRETRAIN_ITERS=0 as well the
#          evaluation's program is the only compile (for a LIMIT too short for anything but evaluating the model at
#          its initialisation).
#   BASELINES (default expert): comma-separated baselines evaluated beside the model (empty: the model only; each
#          one is another batch of continuous MJX rollouts, latency bound on a GPU).
#   SETS: extra --set overrides for the data build and the trainer, after the script's own (a later --set of the
#          same key wins), e.g. a learning recipe for another preset.
#
# Why these overrides (docs/design.md "GPU: compile flags and physics" has the measurements behind them):
# - 16 training houses (1,024 episodes) build in a fraction of the time of 72 and are more than a few minutes of
#   pretraining can see; 2 val_unseen houses give the evaluation its 32 episodes.
# - fine-tuning teleports (env.mode=discrete): MJX physics on the GPU is latency bound (32 ms per mjx.step at any
#   batch), so a continuous fine-tuning iteration would take about a minute; the evaluation stays continuous.
# - 2 solver iterations instead of 8 (CPU: wall penetration 1.56 cm vs 1.22 cm).
# - eval.log_steps: lines from inside the evaluation (a planning round at most every 5 s, a summary per batch),
#   whose continuous-mode walking is the longest part of a run (H200, 2026-12-16, lock-step planning: 32
#   val_unseen episodes still unfinished after some 6 minutes, and the cut run said nothing of how far they had
#   got). eval.plan_quorum=0 (the default, set here to say so): episodes plan as their own walks end, so the batch
#   lasts about as long as its busiest episode's actions instead of the sum of every step's slowest walk.
# - XLA: no autotuning and no Triton GEMM fusions (cuBLAS serves the matmuls): both cut compile time, the long
#   pole of a short run (the XLA of JAX 0.11 no longer knows --xla_gpu_enable_llvm_module_compilation_parallelism).
set -u
T0=$(date +%s)
LIMIT=${LIMIT:-560}
CONFIG=${CONFIG:-paper}     # another preset only to try the script itself (CONFIG=tiny NO_INSTALL=1 on a CPU)
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
. "$(dirname "$0")/gpu_common.sh"
gpu_install || exit 1
D="--set data.train_houses=${TRAIN_HOUSES:-16} --set data.val_unseen_houses=${VAL_HOUSES:-2}"
D="$D --set data.test_unseen_houses=${TEST_HOUSES:-1}"
gpu_build_data "$OUT/build.log" $D ${SETS:-} || exit 1
gpu_xla_env
RUN=$PWD/runs/${RUN_NAME:-gpu_$CONFIG}
RESUME=
if [ -f "$RUN/run.json" ]; then RESUME=--resume; echo "continuing $RUN (left by an earlier run)"; fi
REM=$(( LIMIT - ($(date +%s) - T0) ))
timeout "$REM" python3 -m experiments.train --config "$CONFIG" $D --out "$RUN" --quiet $RESUME \
  --set env.mode=discrete --set env.agent.solver_iterations=2 \
  --set train.pretrain_iters="${PRETRAIN_ITERS:-5000}" --set train.perception_iters=50 \
  --set train.pretrain_seconds="${PRETRAIN_S:-60}" \
  --set train.finetune_iters="${FINETUNE_ITERS:-2000}" --set train.finetune_seconds="${FINETUNE_S:-40}" \
  --set train.ckpt_every=100000 \
  --set train.log_every=10 --set eval.max_episodes=32 --set eval.batch_size=32 \
  --set eval.train_baselines="(${BASELINES-expert})" --set eval.pictures=1 --set eval.log_steps=true --set eval.plan_quorum=0 \
  ${SETS:-} 2>&1 | drop_warp_noise | tee "$OUT/train.log"
# Everything but the checkpoints (a paper checkpoint is 650 MB): the tables, summary, loss curves and picture strip
# as files, the rest of the run directory as one tar.
mkdir -p "$OUT/run"
for f in summary.json loss_curves.png eval.md; do
  [ -e "$RUN/$f" ] && cp "$RUN/$f" "$OUT/run/"
done
STRIP=$(ls "$RUN"/pictures/*.png 2>/dev/null | head -1)
[ -n "$STRIP" ] && cp "$STRIP" "$OUT/run/"
tar -C "$RUN" -cf "$OUT/run/rest.tar" --exclude="pictures/*.png" \
  $(cd "$RUN" && ls -d config.json run.json train.jsonl pictures 2>/dev/null)
ls -la "$RUN" "$RUN/checkpoints" "$OUT/run" 2>/dev/null
echo "script done at $(( $(date +%s) - T0 )) s"
