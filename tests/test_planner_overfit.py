"""The planner learns: fine-tuning over-fits N_EPISODES training episodes to a high success rate on them.

`tiny` from its initialisation (model.init; the frozen perception and text encoder untrained), discrete mode with
the navigation graph's neighbours as candidates (env.candidates=graph), so the planner's choice is the only thing
being learnt: the expert's next viewpoint is always among the candidates, and the planner has to pick it, and STOP
at the goal, from its graph memory and the instruction. The training episodes come in groups sharing one start
pose with different goals (data.r2r_goals_per_start), at least data.goal_separation (3 m, the success radius)
apart along the floor: a planner that ignores the instruction walks both episodes of a start alike, and stopping at
either goal fails the other; with at least half the episodes sharing their start with another goal (checked), an
SR of 90 % needs the instruction.

Every iteration runs all N_EPISODES episodes twice (teacher and student forcing, train.finetune_batch =
N_EPISODES); the student's sampled success rate (metric sr_student) over the last WINDOW iterations must reach
MIN_SR. One compiled fine-tuning step (`make_train.compiled_steps`), ITERS iterations. The kinematic agent
(env.physics=kinematic): in discrete mode the agent teleports along the graph either way, and without MJX's
solver in the program the step compiles in some 10 s less (2 idle cores: 55 s instead of 66 s with the trace).

Measured (2 idle CPU cores, 2026-12-25, seed 0): the 8 episodes are 4 pairs sharing a start; at learning rate
2e-3 sr_student 0.12 / 0.25 / 0.75 / 0.88 at iterations 0 / 20 / 30 / 40, 1.0 from iteration 60 on (every
tenth iteration); ce_teacher 1.23 -> 0.002; 130 s with the compile. At 1e-3 (150 iterations, the earlier
setting) 1.0 came from iteration 90 in most samples. At 2e-3 over 100 iterations the last window averaged 0.96,
hence 120.
"""
from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
N_EPISODES, ITERS, WINDOW, MIN_SR = 8, 120, 10, 0.9
OVERRIDES = ["env.mode=discrete", "env.candidates=graph", "env.physics=kinematic", f"train.finetune_batch={N_EPISODES}",
             "train.finetune_lr=2e-3", "train.finetune_warmup=0", f"train.finetune_iters={ITERS}",
             f"train.data_root={ROOT / 'data'}"]


@pytest.fixture(scope="module")
def history():
    from experiments import build_dataset as bd
    from experiments.configs import get_config
    from experiments.fault_injection import poison_array
    from experiments.make_train import compiled_steps
    from experiments.train_data import load_train_data
    from p3nav_jax import model
    cfg = get_config("tiny", OVERRIDES)
    bd.build(cfg, out_root=cfg.train.data_root, progress=False)
    data = load_train_data(cfg, max_episodes=N_EPISODES)
    starts = np.round(np.asarray(data.start)[:, :2], 3)
    goals = np.round(np.asarray(data.goal), 3)
    # episodes whose start pose is another episode's with another goal (the two instructions of one path share
    # their start and their goal: they do not count)
    shared = sum(int(((starts == starts[i]).all(-1) & (goals != goals[i]).any(-1)).any())
                 for i in range(len(starts)))
    data = jax.tree_util.tree_map(jax.numpy.asarray, data)
    fns, _, step = compiled_steps(cfg)
    state = fns.finetune_init(model.init(jax.random.key(0), cfg.model), jax.random.key(1))
    poison, rows, t0 = poison_array(cfg.train, "finetune"), [], time.time()
    for it in range(ITERS):
        state, m = step(state, data, np.int32(it), poison)
        rows.append({k: float(v) for k, v in jax.device_get(m).items()})
    print(f"{N_EPISODES} episodes ({shared} share their start with another goal), {ITERS} iterations in "
          f"{time.time() - t0:.0f} s (compile included)")
    return rows, shared


def test_planner_overfits_a_few_episodes(history):
    rows, shared = history
    sr = np.array([r["sr_student"] for r in rows])
    ce = np.array([r["ce_teacher"] for r in rows])
    print("sr_student every 10 iterations:", np.round(sr[::10], 2).tolist())
    print("ce_teacher every 10 iterations:", np.round(ce[::10], 3).tolist())
    print(f"sr_student over the last {WINDOW} iterations: {sr[-WINDOW:].mean():.3f}")
    assert shared >= N_EPISODES // 2, f"only {shared} of {N_EPISODES} episodes share a start: pick others"
    assert np.isfinite(ce).all()
    assert ce[-WINDOW:].mean() < 0.5 * ce[:WINDOW].mean(), "the teacher-forced CE did not halve"
    assert sr[-WINDOW:].mean() >= MIN_SR, f"student SR over the last {WINDOW} iterations {sr[-WINDOW:].mean():.2f}"
