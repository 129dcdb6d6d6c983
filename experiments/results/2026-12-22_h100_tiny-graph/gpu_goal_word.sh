# The one-sentence-instruction run (goal_word/): tiny-graph at GPU scale on data whose SynR2R-CE instructions are
# "Go to the ROOM." (make_goal_word_data.py of 2026-12-22_cpu_tiny_graph). H, V houses; B batch; I iterations; L
# the trainer's limit (s). Run from the repository root with OUT set: OUT=DIR bash THIS_FILE.
. experiments/gpu_common.sh; gpu_install || exit 1; T0=$(date +%s); CONFIG=tiny-graph
D="--set data.train_houses=${H:-120} --set data.val_unseen_houses=${V:-12} --set data.test_unseen_houses=1"
gpu_build_data "$OUT/build.log" $D || exit 1
DS=$(python3 -c "import sys; from experiments.configs import get_config; from experiments.build_dataset import dataset_dir; print(dataset_dir(get_config('tiny-graph', sys.argv[1:])))" ${D//--set /}) || exit 1
python3 experiments/results/2026-12-22_cpu_tiny_graph/make_goal_word_data.py "$DS" 2>&1 | drop_warp_noise | tail -4
gpu_xla_env
timeout "${L:-230}" python3 -m experiments.train --config tiny-graph $D --out runs/gw --quiet --set env.agent.solver_iterations=2 --set train.finetune_batch=${B:-64} --set train.finetune_iters=${I:-600} --set train.finetune_seconds=60 --set train.finetune_modules=planner,text --set eval.batch_size=${B:-64} --set eval.max_episodes=0 --set "eval.train_baselines=(random)" --set train.ckpt_every=100000 2>&1 | drop_warp_noise | grep -v "it/s\]" | tail -22
cp runs/gw/eval.md runs/gw/summary.json runs/gw/train.jsonl "$OUT/" 2>/dev/null; echo "done at $(( $(date +%s) - T0 )) s"
