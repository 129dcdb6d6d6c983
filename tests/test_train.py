"""Training as one program: `run_training` end to end in `tiny`, checkpoints, the CLI's resume after SIGKILL, the
non-finite stop, determinism, the time budget, the 2-device data-parallel step, and the pieces with independent
references.

Cost control (2 CPU cores): the reference and the time-budget runs are in-process `run_training` calls that share
one pair of compiled steps (`make_train.compiled_steps`: runs that differ only in trainer-loop settings share their
programs, so the second run traces and compiles nothing). The one CLI test (train, SIGKILL, `--resume`) runs the
same programs in two subprocesses, which trace them and read XLA's executables from the persistent compilation
cache the reference filled (the Makefile's `.jax_cache`; without one they compile their own); being the same
executables, their losses are bit-identical to the reference's. The 2-device check compiles its own program in a
subprocess with 2 forced host devices, beside the CLI runs: the fine-tuning step, whose program compiles in about
a third of the pretraining step's XLA time on CPU (both shard the batch through the same `parallel` code;
tests/test_parallel.py checks a sharded gradient against a float64 one). Every program keeps XLA's default
options: with cheap code generation for the training runs this file took longer as a whole, and for the 2-device
program alone its results move away from the reference's by more than the sharding does (some 6e-4 relative on
the first loss, 3e-3 on the gradient norm, sign flips of AdamW's first update on near-zero gradients).

Physics: the kinematic agent (env.physics=kinematic). The trainer, its checkpoints, resume, budgets and the
2-device sharding do not depend on the physics, and the fine-tuning step still walks its decisions through the
same executor (`envs_mjx.agent_env`) in continuous mode; MJX's step compiled and run is tests/test_env.py's (random
walk, move_to, the kinematic agent against MJX). With MJX here the file took 390 s alone instead of 310 s
(2 idle cores, empty compile cache, 2026-12-25; the reference run 257 s instead of 192 s).

Runs (module fixture `runs`), all `tiny` with P_ITERS pretraining iterations (stage 1 for the first) and F_ITERS
fine-tuning iterations:
  ref     in-process, uninterrupted, a checkpoint after every iteration (and the initial state)
  budget  in-process, both phases cut by a tiny wall-clock budget after their first iteration
  stopped in-process, its stop event (what SIGTERM sets) set from the start, then resumed in-process to the end
  killed  CLI, the same config from scratch, SIGKILLed as soon as its first mid-training checkpoint exists
  resumed CLI `--resume` of `killed`, with a NaN injected into the depth loss at pretraining iteration NAN_ITER
  dp2     ref's first fine-tuning step, from its pretrained checkpoint, on 2 (forced host) devices
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
P_ITERS, F_ITERS = 4, 2
OVERRIDES = [f"train.pretrain_iters={P_ITERS}", "train.perception_iters=1", f"train.finetune_iters={F_ITERS}",
             "train.pretrain_max_steps=3", "train.finetune_max_steps=3", "train.max_hops=2", "train.ckpt_every=1",
             "train.keep_checkpoints=20", "train.log_every=1", "env.physics=kinematic",
             f"train.data_root={ROOT / 'data'}"]
NAN_ITER, NAN_TERM = 3, "depth"      # a pretraining iteration: the resumed run needs the pretraining program only
PERCEPTION = ("backbone", "bev_encoder", "object_decoder", "map_decoder")


def _env(cache: Path, xla_flags: str | None = None) -> dict:
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
               PYTHONUNBUFFERED="1")
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    return env


def _cfg(*extra: str):
    from experiments.configs import get_config
    return get_config("tiny", OVERRIDES + list(extra))


def _cmd(out: Path, *extra: str, resume: bool = False) -> list[str]:
    # one program at a time: the killed run never reaches fine-tuning, the resumed one stops before it
    sets = [a for o in OVERRIDES + ["train.compile_ahead=false"] + list(extra) for a in ("--set", o)]
    return [sys.executable, "-m", "experiments.train", "--config", "tiny", "--out", str(out), "--no-eval", "--quiet",
            *sets] + (["--resume"] if resume else [])


_DP2 = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import jax, numpy as np
    from experiments import parallel
    from experiments.configs import get_config
    from experiments.fault_injection import poison_array
    from experiments.make_train import jit_steps, make_train
    from experiments.train import finetune_state
    from experiments.train_data import load_train_data
    from p3nav_jax.checkpoint import load_checkpoint
    ckpt, out, it = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    cfg = get_config("tiny", sys.argv[4:])
    assert len(jax.devices()) == 2, jax.devices()
    ck = load_checkpoint(ckpt)                      # the reference's pretrained state, as its trainer goes on
    mesh = parallel.make_mesh()
    fns = make_train(cfg, mesh=mesh)
    state = finetune_state(fns, {"params": ck["params"], "key": ck["extra"]["key"]})
    state, data = parallel.replicate((state, load_train_data(cfg)), mesh)
    _, fin = jit_steps(fns, mesh)
    args = (state, data, np.int32(it), poison_array(cfg.train, "finetune"))
    compiled = fin.lower(*args).compile()
    hlo = compiled.as_text()
    new, m = compiled(*args)
    flat = {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v)
            for path, v in jax.tree_util.tree_flatten_with_path(jax.device_get(new["params"]))[0]}
    np.savez(out / "dp2_params.npz", **flat)
    shards = sorted({d.id for d in new["params"]["planner"]["fusion"]["w"].sharding.device_set})
    (out / "dp2.json").write_text(json.dumps({"metrics": {k: float(v) for k, v in jax.device_get(m).items()},
                                              "all_reduce": "all-reduce" in hlo, "param_devices": shards}))
""")


def _flat(tree, prefix=()):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat(v, prefix + (k,)))
        return out
    return {prefix: np.asarray(tree)}


def _ckpt(run: Path, step: int) -> dict:
    from p3nav_jax.checkpoint import load_checkpoint
    return load_checkpoint(run / "checkpoints" / f"ckpt_{step:08d}.safetensors")


def _records(run: Path) -> dict[int, dict]:
    from experiments.logging_utils import read_jsonl
    return {r["step"]: r for r in read_jsonl(run / "train.jsonl") if "event" not in r}


def _losses(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k.startswith("loss/")}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from experiments.train import Terminated, run_training
    from p3nav_jax.checkpoint import list_checkpoints
    base = tmp_path_factory.mktemp("train")
    cache = Path(os.environ.get("JAX_COMPILATION_CACHE_DIR") or base / "jax_cache")
    ref, killed, budget = base / "ref", base / "killed", base / "budget"
    timings, quiet = {}, lambda *a: None

    t0 = time.time()
    with contextlib.redirect_stdout(io.StringIO()):
        run_training(_cfg(), ref, evaluate=False, progress=False, log=quiet)
    timings["ref"] = time.time() - t0
    dp_script = base / "dp2.py"
    dp_script.write_text(_DP2)
    pretrained = ref / "pretrained" / f"ckpt_{P_ITERS:08d}.safetensors"
    p_dp = subprocess.Popen([sys.executable, str(dp_script), str(pretrained), str(base), str(P_ITERS), *OVERRIDES],
                            cwd=ROOT, env=_env(cache, "--xla_force_host_platform_device_count=2"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.time()
    budget_out = io.StringIO()          # the trainer's phase messages (progress-bar writes) go to stdout
    with contextlib.redirect_stdout(budget_out):
        run_training(_cfg("train.pretrain_seconds=1e-6", "train.finetune_seconds=1e-6"), budget, evaluate=False,
                     progress=False, log=print)
    timings["budget"] = time.time() - t0
    t0 = time.time()
    stopped, stop = base / "stopped", threading.Event()
    stop.set()
    try:
        run_training(_cfg(), stopped, evaluate=False, progress=False, log=quiet, stop=stop)
        stop_exc = None
    except Terminated as e:
        stop_exc = e
    stopped_records = _records(stopped)
    run_training(_cfg(), stopped, resume=True, evaluate=False, progress=False, log=quiet)
    timings["stopped"] = time.time() - t0

    # killed: SIGKILL as soon as the first checkpoint after an iteration exists
    t0 = time.time()
    p = subprocess.Popen(_cmd(killed), cwd=ROOT, env=_env(cache), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    first = killed / "checkpoints" / "ckpt_00000001.safetensors"
    while not first.is_file():
        assert p.poll() is None, "the run ended before its first checkpoint"
        assert time.time() - t0 < 900, "no checkpoint within 900 s"
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    at_kill = list_checkpoints(killed / "checkpoints")[-1][0]
    killed_records = _records(killed)
    timings["killed"] = time.time() - t0

    t0 = time.time()
    p_res = subprocess.run(_cmd(killed, f"train.debug_nan_iter={NAN_ITER}", f"train.debug_nan_term={NAN_TERM}",
                                resume=True), cwd=ROOT, env=_env(cache), capture_output=True, text=True, timeout=1800)
    timings["resumed"] = time.time() - t0
    dp_log, _ = p_dp.communicate(timeout=1800)
    assert p_dp.returncode == 0, dp_log[-4000:]
    timings["dp2"] = time.time() - t0
    print("run wall times (s):", timings)
    return {"ref": ref, "killed": killed, "at_kill": at_kill, "killed_records": killed_records, "resumed": p_res,
            "dp2": base, "budget": budget, "budget_log": budget_out.getvalue(), "stopped": stopped,
            "stop_exc": stop_exc, "stopped_records": stopped_records}


# ---------------------------------------------------------------------------------------------- the runs
def test_reference_run_completes_with_finite_losses(runs):
    ref = runs["ref"]
    recs = _records(ref)
    assert sorted(recs) == list(range(P_ITERS + F_ITERS))
    for r in recs.values():
        assert all(math.isfinite(v) for v in _losses(r).values()), r
        assert math.isfinite(r["grad_norm"])
    assert [recs[i]["phase"] for i in range(P_ITERS + F_ITERS)] == ["pretrain"] * P_ITERS + ["finetune"] * F_ITERS
    assert recs[0]["stage"] == 1 and all(recs[i]["stage"] == 2 for i in range(1, P_ITERS))
    assert recs[0]["task"] == "none" and all(recs[i]["task"] in ("mlm", "sap") for i in range(1, P_ITERS))
    # stage 1 optimises only the perception part of the intermediate losses
    l0 = recs[0]
    assert l0["loss/total"] == pytest.approx(l0["loss/depth"] + l0["loss/obj_cls"] + l0["loss/obj_box"]
                                             + l0["loss/map"], rel=1e-5)
    ft = [recs[i] for i in range(P_ITERS, P_ITERS + F_ITERS)]
    assert any(r["grad_norm"] > 0 for r in ft), "fine-tuning never produced a gradient"
    for r in ft:
        assert r["loss/total"] == pytest.approx(0.2 * r["loss/ce_teacher"] + r["loss/ce_student"], rel=1e-5)
        # the share of supervised steps where STOP was the only choice; all of them -> nothing to learn, CE 0
        assert 0 <= r["metric/single_choice"] <= 1 and "loss/single_choice" not in r
        if r["metric/single_choice"] == 1:
            assert r["loss/ce_teacher"] == 0 and r["loss/ce_student"] == 0
    # run directory contents
    cfg = json.loads((ref / "config.json").read_text())
    assert cfg["name"] == "tiny" and cfg["train"]["pretrain_iters"] == P_ITERS
    run_json = json.loads((ref / "run.json").read_text())
    assert run_json["code_version"] and {"jax", "jaxlib", "mujoco", "numpy", "xla_flags"} <= set(run_json)
    import cv2
    img = cv2.imread(str(ref / "loss_curves.png"))
    assert img is not None and img.shape[0] > 100
    summary = json.loads((ref / "summary.json").read_text())
    assert summary["timings"]["pretrain"]["it_per_s"] > 0 and summary["timings"]["finetune"]["agent_steps_per_s"] > 0
    assert (ref / "pretrained" / f"ckpt_{P_ITERS:08d}.safetensors").is_file()
    steps = sorted(int(p.stem.split("_")[1]) for p in (ref / "checkpoints").glob("ckpt_*.safetensors"))
    assert steps == list(range(P_ITERS + F_ITERS + 1))


def _changed(a: dict, b: dict, prefix: tuple) -> list:
    return [k for k in a if k[:len(prefix)] == prefix and not np.array_equal(a[k], b[k])]


def test_stage1_trains_only_the_perception_modules(runs):
    p0, p1, p2 = (_flat(_ckpt(runs["ref"], i)["params"]) for i in range(3))
    perception = [k for k in p0 if k[0] == "perception" and k[1] in PERCEPTION]
    others = [k for k in p0 if k not in set(perception)]
    assert others and all(np.array_equal(p0[k], p1[k]) for k in others), "stage 1 changed a frozen module"
    for mod in PERCEPTION:
        assert _changed(p0, p1, ("perception", mod)), f"{mod} did not train in stage 1"
    # stage 2 (iteration 1) trains everything else as well
    for top in (("planner",), ("text",), ("perception", "waypoint_decoder"), ("perception", "scene_decoder")):
        assert _changed(p1, p2, top), f"{top} did not train in stage 2"


def test_finetuning_updates_only_the_planner(runs):
    before = _flat(_ckpt(runs["ref"], P_ITERS)["params"])
    after = _flat(_ckpt(runs["ref"], P_ITERS + F_ITERS)["params"])
    assert before.keys() == after.keys()
    frozen = [k for k in before if k[0] != "planner"]
    assert frozen and all(np.array_equal(before[k], after[k]) and before[k].dtype == after[k].dtype for k in frozen)
    moved = _changed(before, after, ("planner",))
    assert moved, "no planner parameter changed"
    # not just weight decay: some non-decayed (rank < 2) planner leaves moved too
    assert any(before[k].ndim < 2 for k in moved)


def test_same_config_and_seed_give_the_same_losses(runs):
    ref, killed = _records(runs["ref"]), runs["killed_records"]
    assert killed, "the killed run logged nothing before its checkpoint"
    for step, rec in killed.items():
        assert _losses(rec) == _losses(ref[step]), step


def test_resume_after_sigkill_continues_from_the_checkpoint(runs):
    res, at_kill = runs["resumed"], runs["at_kill"]
    recs = _records(runs["killed"])
    ref = _records(runs["ref"])
    resumed_steps = [s for s in recs if s >= at_kill]
    assert resumed_steps and min(resumed_steps) == at_kill
    assert f"resuming from" in res.stdout + res.stderr and f"iteration {at_kill}" in res.stdout + res.stderr
    for s in range(NAN_ITER):
        assert _losses(recs[s]) == _losses(ref[s]), s       # bit-identical continuation
    # identical optimiser state and parameters at the last common checkpoint
    a, b = _ckpt(runs["killed"], NAN_ITER), _ckpt(runs["ref"], NAN_ITER)
    for tree in ("params", "opt_state"):
        fa, fb = _flat(a[tree]), _flat(b[tree])
        assert fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa), tree


def test_non_finite_loss_stops_naming_step_and_term(runs):
    res = runs["resumed"]
    assert res.returncode == 3, res.stderr[-3000:]
    assert f"non-finite loss at iteration {NAN_ITER} (pretrain)" in res.stderr and f"{NAN_TERM}=nan" in res.stderr
    from p3nav_jax.checkpoint import latest_checkpoint
    last = latest_checkpoint(runs["killed"] / "checkpoints")
    assert last.endswith(f"ckpt_{NAN_ITER:08d}.safetensors") and last in res.stderr
    params = _flat(_ckpt(runs["killed"], NAN_ITER)["params"])
    assert all(np.isfinite(v).all() for v in params.values() if v.dtype.kind == "f")


def test_time_budget_ends_each_phase_with_a_complete_checkpoint(runs):
    from experiments.logging_utils import read_jsonl
    from p3nav_jax.checkpoint import list_checkpoints
    run, ref = runs["budget"], _records(runs["ref"])
    recs = _records(run)
    assert sorted(recs) == [0, P_ITERS], runs["budget_log"][-3000:]       # one iteration per phase
    assert _losses(recs[0]) == _losses(ref[0])
    events = [r for r in read_jsonl(run / "train.jsonl") if r.get("event") == "time_budget"]
    assert [(e["phase"], e["iterations_run"]) for e in events] == [("pretrain", 1), ("finetune", 1)]
    steps = [s for s, _ in list_checkpoints(run / "checkpoints")]
    assert steps == [0, P_ITERS, P_ITERS + F_ITERS]
    assert _ckpt(run, P_ITERS)["extra"]["iterations_run"] == 1
    assert _ckpt(run, P_ITERS + F_ITERS)["extra"]["iterations_run"] == 1
    assert "time budget" in runs["budget_log"]


def test_stop_event_checkpoints_the_state_and_resume_finishes_the_run(runs):
    """A set stop event (SIGTERM's doing in the CLI) ends the run after the iteration in flight with a checkpoint
    of that state under its own iteration count; --resume from it ends exactly where the uninterrupted run does."""
    from experiments.logging_utils import read_jsonl
    from experiments.train import Terminated
    run, e = runs["stopped"], runs["stop_exc"]
    assert isinstance(e, Terminated) and (e.step, e.phase) == (1, "pretrain"), e
    assert e.checkpoint.endswith("ckpt_00000001.safetensors") and "--resume" in str(e)
    assert sorted(runs["stopped_records"]) == [0]
    assert _losses(runs["stopped_records"][0]) == _losses(_records(runs["ref"])[0])
    events = [r for r in read_jsonl(run / "train.jsonl") if r.get("event") == "terminated"]
    assert [(r["phase"], r["iterations_run"]) for r in events] == [("pretrain", 1)]
    end = P_ITERS + F_ITERS
    assert sorted(_records(run)) == list(range(end))
    for tree in ("params", "opt_state"):
        fa, fb = _flat(_ckpt(run, end)[tree]), _flat(_ckpt(runs["ref"], end)[tree])
        assert fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa), tree


def test_sigterm_sets_the_stop_event_and_the_handler_comes_back():
    import signal
    from experiments.train import _catch_sigterm
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can be set only in the main thread")
    before, event = signal.getsignal(signal.SIGTERM), threading.Event()
    restore = _catch_sigterm(event)
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(100):                 # the handler runs in the main thread between bytecodes
        if event.is_set():
            break
        time.sleep(0.01)
    restore()
    assert event.is_set() and signal.getsignal(signal.SIGTERM) == before


def test_two_device_step_equals_one_device_step(runs):
    base = runs["dp2"]
    info = json.loads((base / "dp2.json").read_text())
    assert info["all_reduce"] and info["param_devices"] == [0, 1]
    rec = _records(runs["ref"])[P_ITERS]             # the reference's first fine-tuning iteration
    m = info["metrics"]
    for term in ("total", "ce_teacher", "ce_student"):
        assert m[term] == pytest.approx(rec[f"loss/{term}"], rel=1e-5, abs=1e-6), term
    assert m["grad_norm"] == pytest.approx(rec["grad_norm"], rel=1e-4)
    # parameters after the step (checkpoint P_ITERS + 1 of the reference is the same step on one device): equal up
    # to AdamW's first update (finetune_init starts a fresh optimiser), +-lr * g / (|g| + eps), whose sign only
    # flips for |g| ~ eps, so a tiny minority of entries may differ by up to lr; the frozen modules exactly
    p1 = _flat(_ckpt(runs["ref"], P_ITERS + 1)["params"])
    with np.load(base / "dp2_params.npz") as z:
        dp = {tuple(k.split("/")): z[k] for k in z.files}
    assert dp.keys() == p1.keys()
    lr0 = rec["lr"]
    total = off = 0
    for k in p1:
        diff = np.abs(dp[k].astype(np.float64) - p1[k])
        assert diff.max() <= (lr0 * 1.001 + 1e-7 if k[0] == "planner" else 0), k
        total += diff.size
        off += int((diff > 1e-6).sum())
    assert off <= 1e-3 * total, (off, total)


# ---------------------------------------------------------------------------------- independent references
def test_ground_truth_poses_against_numpy():
    import jax.numpy as jnp
    from experiments.make_train import ground_truth_poses
    rng = np.random.default_rng(1)
    B, Lp, T = 3, 6, 5
    path = rng.uniform(0, 10, (B, Lp, 2)).astype(np.float32)
    n = np.array([6, 3, 1])
    mask = np.arange(Lp)[None] < n[:, None]
    start = np.concatenate([path[:, 0], rng.uniform(-3, 3, (B, 1))], -1).astype(np.float32)
    poses, valid = ground_truth_poses(jnp.asarray(path), jnp.asarray(mask), jnp.asarray(start), T)
    for b in range(B):
        for t in range(T):
            i = min(t, n[b] - 1)
            if i == 0:
                want = start[b]
            else:
                d = path[b, i] - path[b, i - 1]
                want = [*path[b, i], math.atan2(d[1], d[0])]
            np.testing.assert_allclose(np.asarray(poses[t, b]), want, rtol=1e-6, atol=1e-6)
            assert bool(valid[t, b]) == (t < n[b])


def test_og_target_picks_the_matching_query():
    import jax.numpy as jnp
    from experiments.make_train import og_target
    rng = np.random.default_rng(2)
    B, Q, C = 4, 7, 5
    world = rng.uniform(0, 5, (B, Q, 2)).astype(np.float32)
    logits = rng.normal(size=(B, Q, C)).astype(np.float32)
    t_xy = rng.uniform(0, 5, (B, 2)).astype(np.float32)
    t_cls = rng.integers(0, C, B)
    got = np.asarray(og_target(jnp.asarray(world), jnp.asarray(logits), jnp.asarray(t_xy), jnp.asarray(t_cls)))
    logsig = -np.log1p(np.exp(-logits.astype(np.float64)))
    cost = np.linalg.norm(world - t_xy[:, None], axis=-1) - logsig[np.arange(B), :, t_cls]
    assert got.tolist() == np.argmin(cost, -1).tolist()


def test_logging_utils(tmp_path):
    from experiments.logging_utils import JsonlLog, code_version, plot_curves, read_jsonl
    log = JsonlLog(tmp_path / "a.jsonl")
    for s in range(5):
        log.write({"step": s, "phase": "pretrain" if s < 3 else "finetune", "loss/total": 1.0 / (s + 1)})
    log.close()
    with open(tmp_path / "a.jsonl", "a") as f:
        f.write('{"step": 5, "loss')                      # torn last line
    assert [r["step"] for r in read_jsonl(tmp_path / "a.jsonl")] == [0, 1, 2, 3, 4]
    JsonlLog(tmp_path / "a.jsonl", truncate_after=3).close()
    assert [r["step"] for r in read_jsonl(tmp_path / "a.jsonl")] == [0, 1, 2]
    import cv2
    path = plot_curves(read_jsonl(tmp_path / "a.jsonl"), tmp_path / "c.png")
    assert cv2.imread(path).shape[2] == 3
    assert isinstance(code_version(), str) and code_version(tmp_path) == "unknown"


def test_a_run_from_before_a_later_field_resumes():
    """A run directory's config written before data.min_goals_per_start existed resumes under the field's
    earlier-behaviour value (configs.LATER_FIELDS) and is refused under another."""
    from experiments.configs import to_dict
    from experiments.train import _check_resume_config
    from p3nav_jax.checkpoint import CheckpointError
    stored = to_dict(_cfg())
    del stored["data"]["min_goals_per_start"]
    _check_resume_config(stored, _cfg())
    with pytest.raises(CheckpointError, match="data.min_goals_per_start"):
        _check_resume_config(stored, _cfg("data.min_goals_per_start=2"))


def test_cli_config_errors_exit_2_without_touching_disk(tmp_path, capsys):
    from experiments.train import main
    out = tmp_path / "run"
    assert main(["--config", "tiny", "--set", "train.no_such_key=1", "--out", str(out)]) == 2
    assert "unknown config key 'train.no_such_key'" in capsys.readouterr().err
    assert main(["--config", "tiny", "--set", "eval.train_baselines=random,oracle", "--out", str(out)]) == 2
    assert "eval.train_baselines: ['oracle']" in capsys.readouterr().err
    assert main(["--config", "tiny", "--set", "eval.train_instructions=shuffled", "--out", str(out)]) == 2
    assert "eval.train_instructions: ['shuffled']" in capsys.readouterr().err
    assert main(["--config", "no_such_preset", "--out", str(out)]) == 2
    assert main(["--config", "tiny", "--set", "train.xla_options=level0", "--out", str(out)]) == 2
    assert "train.xla_options: expected comma-separated KEY=VALUE" in capsys.readouterr().err
    assert not out.exists()


def test_resumed_summary_keeps_the_earlier_processes_timings(tmp_path):
    from experiments.train import with_earlier
    path = tmp_path / "summary.json"
    first = {"iterations": 3, "timings": {"pretrain_compile_s": 210.0}}
    assert with_earlier(first, path, resumed=True) == first                    # nothing earlier on disk
    path.write_text(json.dumps(first))
    assert with_earlier({"iterations": 5}, path, resumed=False) == {"iterations": 5}   # a fresh run starts over
    second = with_earlier({"iterations": 5, "timings": {"eval_s": 9.0}}, path, resumed=True)
    assert second == {"iterations": 5, "timings": {"eval_s": 9.0}, "earlier": [first]}
    path.write_text(json.dumps(second))
    third = with_earlier({"iterations": 6}, path, resumed=True)
    assert third["earlier"] == [first, {"iterations": 5, "timings": {"eval_s": 9.0}}]   # oldest first, flat
    path.write_text("{not json")
    warnings = []
    assert with_earlier({"iterations": 7}, path, resumed=True, log=warnings.append) == {"iterations": 7}
    assert "not readable" in warnings[0] and str(path) in warnings[0]
