"""The evaluation rollout: a batch of episodes, any policy, one compiled program.

    out = rollout_fn(cfg, spec)(params, batch, tables, policy_id, discrete, step_limit, key, quorum)

Every planning step of an episode asks the policy for an action (STOP, or a list of hop positions in the world
frame) and the environment executes it (`envs_mjx.agent_env`, the fine-tuning rollout's rules): continuous mode
(SynR2R-CE, SynRxR-CE) walks to each hop in turn (`NavEnv.walk_start` / `walk_action`: move_to hop by hop, MJX
physics, low-level FORWARD / TURN actions), discrete mode (SynREVERIE) teleports along navigation-graph edges (each
hop to the neighbouring viewpoint nearest the hop position). Metrics are computed at the end inside the same program
(`p3nav_jax.metrics.navigation_metrics_batch`, `reverie_metrics_batch`).

Schedule: one `lax.while_loop` whose iteration is a planning round (if due) and then one low-level action of
every walking episode. A planning round decides the next step of every running episode whose last step is over;
it is due once at least `quorum` (eval.plan_quorum) of the running episodes wait, or when none walks. With
quorum 1 the batch plans in lock-step (a step lasts as long as the batch's longest walk: the time of a batch is
about the sum over steps of the slowest walk, which made continuous-mode evaluation on a GPU, where each action
is tens of milliseconds of latency-bound MJX physics, take many minutes); smaller quorums let episodes plan as
their own walks end, so the loop lasts about as long as the episode with the most actions, at the price of more
planning rounds (each one runs the policy on the whole batch). An episode's decisions depend only on its own
state, key and step (per-episode keys), so the per-episode results are the same under every quorum (tested);
only `RolloutOutput.rounds` / `iterations` change.

The policy, the mode and the step limit are traced scalars, so ONE compiled program serves every policy
(`lax.switch` over `eval_policies.Policies`: only the chosen branch runs) and every family (`lax.cond` between
the two executors of `envs_mjx.agent_env`); only the batch shapes (`eval_data.Sizes`), the configs and the
`RolloutSpec` are static.

Conventions: an episode ends at STOP, at the family's planning-step limit (the agent stops where it is, as in
ETPNav), or after `env.max_episode_steps` low-level actions (VLN-CE's 500). STOP is recorded by setting the
environment's `done` flag and counting one action, which is exactly what `NavEnv.step(state, STOP)` does, without
running its (vmapped, hence unconditional) physics branch. The evaluation env records every pose
(`max_path_len >= max_episode_steps + 1`), so trajectories are complete.

Metric conventions (docs/reference.md, `p3nav_jax.metrics`): success = ended by STOP (the policy's, or the forced
one at the planning-step limit, as in ETPNav; an episode cut by `env.max_episode_steps` never succeeds, as in
VLN-CE) within 3 m geodesic (`<=`, metrics.within_success); SPL over the Euclidean executed path; nDTW against the episode's dense ground-truth
locations (the gt file's `locations`, 0.25 m apart, which is what VLN-CE's NDTW measure reads), executed positions
deduplicated as VLN-CE does; REVERIE success = the final viewpoint sees the target (`success_viewpoints`), RGS = the
grounded object id equals the target id.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import agent_env
from envs_mjx.env import make_env
from envs_mjx.episodes import REVERIE_GOAL_RADIUS
from envs_mjx.navgraph import geodesic_lookup
from p3nav_jax import metrics as MT
from p3nav_jax import model as M

from .eval_data import FAMILIES, EvalBatch, is_discrete, HostEpisode, Sizes, stack_batch, step_limit
from .eval_policies import POLICIES, POLICY_ID, Policies, PolicyState, nearest_viewpoint

__all__ = ["RolloutSpec", "RolloutOutput", "eval_env_config", "rollout_spec", "rollout_fn", "run_batches"]


class RolloutSpec(NamedTuple):
    """Static knobs of the compiled rollout (hashable)."""
    max_steps: int               # scan length: the largest planning-step limit of the families evaluated
    max_hops: int                # hops executed per planning step
    record: bool                 # also return the model's per-step outputs (pictures)
    grounding_radius: float
    random_stop_prob: float
    random_min_distance: float
    random_max_distance: float
    log_steps: bool = False      # print planning rounds and batches (eval.log_steps; host side: not in the program)
    modules: bool = False        # per-step intermediate-module quantities of the model (`module_metrics`, Figure 3)


def rollout_spec(cfg, families=FAMILIES, record: bool = False, modules: bool | None = None) -> RolloutSpec:
    """modules: compute the Figure 3 quantities in the program (default eval.module_metrics; needs the target
    tables at run time)."""
    e = cfg.eval
    hops = e.max_hops if e.max_hops > 0 else int(getattr(getattr(cfg, "train", None), "max_hops", 8))
    if hops < 1:
        raise ValueError(f"eval.max_hops = {e.max_hops} (train.max_hops = {hops}): expected >= 1")
    for f in ("max_steps_r2r", "max_steps_rxr", "max_steps_reverie", "batch_size"):
        if getattr(e, f) < 1:
            raise ValueError(f"eval.{f} = {getattr(e, f)}: expected >= 1")
    return RolloutSpec(max(step_limit(cfg, f) for f in families), min(hops, cfg.model.graph_max_nodes - 1),
                       bool(record), float(e.grounding_radius), float(e.random_stop_prob),
                       float(e.random_min_distance), float(e.random_max_distance), bool(e.log_steps),
                       bool(e.module_metrics if modules is None else modules))


def eval_env_config(env_cfg):
    """The environment config of evaluation: the pose history holds every action of an episode."""
    need = env_cfg.max_episode_steps + 1
    if env_cfg.agent.max_path_len >= need:
        return env_cfg
    return dataclasses.replace(env_cfg, agent=dataclasses.replace(env_cfg.agent, max_path_len=need))


# ================================================================================================ output
class RolloutOutput(NamedTuple):
    """metrics: dict of (B,) per-episode values (both navigation and REVERIE metrics; `family_metrics` picks);
    path (B, L, 3) executed poses, path_len (B,); planning_steps (B,) steps taken; actions (B,) low-level actions
    (STOP included); pred_object (B,); final_vp (B,) nearest viewpoint at the end; stopped (B,) ended by STOP (not
    by the action budget); trace: per planning step (leading axis T) pose (T, B, 3) at decision time, active (T, B),
    stop, hops, hop_mask; records: the model's per-step outputs (T, B, ...) when spec.record, else {}; modules: the
    model's per-step intermediate-module quantities (T, B, ...) (`module_metrics.step_quantities`; 'valid' False
    on the other policies' steps) when spec.modules, else {}; rounds ()
    planning rounds and iterations () loop iterations (each one low-level action of every walking episode) the
    batch took: its schedule, which `plan_quorum` sets and the per-episode results do not depend on."""
    metrics: dict
    path: jax.Array
    path_len: jax.Array
    planning_steps: jax.Array
    actions: jax.Array
    pred_object: jax.Array
    final_vp: jax.Array
    stopped: jax.Array
    trace: dict
    records: dict
    rounds: jax.Array
    iterations: jax.Array
    modules: dict


# ================================================================================================ program
class _Loop(NamedTuple):
    """The rollout loop's carry. walk: the batch's walks (env.Walk, leading axis B), whose `state` is the
    environment state of every episode; pending (B,) a planning step was decided and its walk has not been
    concluded; pend_stop, pend_final (B,) that step's STOP and whether it was the episode's last allowed step;
    t (B,) planning steps taken; trace / records (T, B, ...) per planning step, written at (t, episode)."""
    walk: Any
    ps: PolicyState
    pending: jax.Array
    pend_stop: jax.Array
    pend_final: jax.Array
    t: jax.Array
    trace: dict
    records: dict
    modules: dict
    rounds: jax.Array
    iterations: jax.Array


def _zeros_like_shapes(shapes):
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _write_step(arrays: dict, values: dict, t: jax.Array, mask: jax.Array) -> dict:
    """arrays (T, B, ...) with values (B, ...) written at row t (B,) of the episodes where mask (B,)."""
    rows = jnp.where(mask, t, next(iter(arrays.values())).shape[0]) if arrays else t
    cols = jnp.arange(t.shape[0])
    return {k: a.at[rows, cols].set(values[k].astype(a.dtype), mode="drop") for k, a in arrays.items()}


class StepLog:
    """The host side of `eval.log_steps`: the running batch's clock, whether its lines are told, the last line's
    time. One per compiled program (`_program`), so the program's callback and `run_batches` share it."""
    EVERY_S = 5.0                   # seconds between two lines of a batch

    def __init__(self):
        self.start, self.on, self.last = 0.0, True, -1e9

    def begin(self, on: bool):
        self.start, self.on, self.last = time.perf_counter(), on, -1e9

    def round(self, r, planned, running, step, actions):
        now = time.perf_counter()
        if self.on and running > 0 and (r == 0 or now - self.last >= self.EVERY_S):
            self.last = now
            print(f"  eval planning round {int(r) + 1}: {int(planned)} of {int(running)} running episodes planned "
                  f"(their step {int(step) + 1} at most), busiest at {int(actions)} low-level actions, "
                  f"{now - self.start:.1f} s into the batch", flush=True)


def _build(cfg, spec: RolloutSpec, log: StepLog):
    env = make_env(eval_env_config(cfg.env))
    pol = Policies(cfg, env, spec)
    branches = (pol.model, pol.random, pol.forward, pol.expert)
    walk_start = jax.vmap(env.walk_start)
    walking = lambda w: agent_env.walking(env, w)

    def run(params, batch: EvalBatch, tables, policy_id, discrete, limit, key, quorum):
        b = batch.valid.shape[0]
        policy_id = jnp.asarray(policy_id, jnp.int32)
        discrete = jnp.asarray(discrete, bool)
        limit = jnp.asarray(limit, jnp.int32)
        quorum = jnp.asarray(quorum, jnp.float32)
        k_reset, k_loop = jax.random.split(key)
        st = jax.vmap(env.reset)(jax.random.split(k_reset, b), batch.episode)
        st = st._replace(done=st.done | ~batch.valid)          # padding rows never move
        nav = agent_env.NavGraph(viewpoints=batch.viewpoints, vp_mask=batch.vp_mask, adjacency=batch.adjacency)
        text = M.encode_instruction(params, batch.tokens, batch.token_mask, cfg.model)
        cur, _ = nearest_viewpoint(batch, st.pose[:, :2])
        visited = (jnp.arange(batch.viewpoints.shape[1])[None] == cur[:, None]) & discrete
        ps = PolicyState(agent=M.init_agent_state(cfg.model, b), text=text, expert_idx=jnp.zeros((b,), jnp.int32),
                         blocked=jnp.zeros((b,), bool), visited=visited, pred_object=jnp.full((b,), -1, jnp.int32),
                         stopped=jnp.zeros((b,), bool))
        t0 = jnp.zeros((b,), jnp.int32)
        keys0 = jax.random.split(k_loop, b)
        # per-step model outputs (pictures): the other branches return zeros of the same shapes
        rec_shape, mod_shape = jax.eval_shape(lambda p, s, e, bt, tb, k: pol.model(p, s, e, bt, tb, k, t0, discrete)[2:],
                                              params, ps, st, batch, tables, keys0)

        def pad_record(fn):
            """Every branch returns the model's record and module structures (zeros where it has none)."""
            def wrapped(*a):
                ps2, act, rec, *mod = fn(*a)
                mod = mod[0] if mod else {}
                return (ps2, act, rec if rec else _zeros_like_shapes(rec_shape),
                        mod if mod else _zeros_like_shapes(mod_shape))
            return wrapped

        wrapped = [pad_record(f) for f in branches]
        h = spec.max_hops
        trace_shape = {"pose": ((3,), jnp.float32), "active": ((), bool), "stop": ((), bool),
                       "hops": ((h, 2), jnp.float32), "hop_mask": ((h,), bool)}
        trace0 = {k: jnp.zeros((spec.max_steps, b) + shp, dt) for k, (shp, dt) in trace_shape.items()}
        records0 = {k: jnp.zeros((spec.max_steps,) + r.shape, r.dtype) for k, r in rec_shape.items()}
        modules0 = {k: jnp.zeros((spec.max_steps,) + r.shape, r.dtype) for k, r in mod_shape.items()}
        no_hops = jnp.zeros((b, h, 2), jnp.float32), jnp.zeros((b, h), bool)
        c0 = _Loop(walk=walk_start(st, *no_hops), ps=ps, pending=jnp.zeros((b,), bool),
                   pend_stop=jnp.zeros((b,), bool), pend_final=jnp.zeros((b,), bool), t=t0, trace=trace0,
                   records=records0, modules=modules0, rounds=jnp.int32(0), iterations=jnp.int32(0))

        def plan(c: _Loop) -> _Loop:
            """A planning round: every running episode whose last step is concluded decides its next one."""
            st = c.walk.state
            need = ~st.done & batch.valid & ~c.pending
            keys = jax.vmap(jax.random.fold_in)(keys0, c.t)
            ps2, act, rec, mod = jax.lax.switch(policy_id, wrapped, params, c.ps, st, batch, tables, keys, c.t,
                                                discrete)
            hop_mask = act.hop_mask & ~act.stop[:, None] & need[:, None]
            begun = agent_env.begin_walks(env, st, act.hops, hop_mask, discrete, nav)
            walk = agent_env.select_rows(need, begun, c.walk)
            ps2 = agent_env.select_rows(need, ps2._replace(pred_object=act.pred_object), c.ps)
            trace = _write_step(c.trace, {"pose": st.pose, "active": need, "stop": act.stop & need,
                                          "hops": act.hops, "hop_mask": hop_mask}, c.t, need)
            records = _write_step(c.records, rec, c.t, need)
            modules = _write_step(c.modules, mod, c.t, need)
            # always in the program, told or not by the host (StepLog.on): one program for both settings
            jax.debug.callback(log.round, c.rounds, need.sum(), (~st.done & batch.valid).sum(),
                               jnp.max(jnp.where(need, c.t, -1)), st.step_count.max())
            return c._replace(walk=walk, ps=ps2, pending=c.pending | need,
                              pend_stop=jnp.where(need, act.stop, c.pend_stop),
                              pend_final=jnp.where(need, c.t >= limit - 1, c.pend_final),
                              t=c.t + need.astype(jnp.int32), trace=trace, records=records, modules=modules,
                              rounds=c.rounds + 1)

        def conclude(c: _Loop) -> _Loop:
            """Episodes whose step's walk is over: STOP (the policy's, or the step limit's) and the policy state
            that the walk's outcome feeds (blocked, expert progress, visited viewpoints)."""
            w, ps = c.walk, c.ps
            st = w.state
            fin = c.pending & ~walking(w)
            stop_now = fin & ~st.done & (c.pend_stop | c.pend_final)
            st = agent_env.stop_episodes(st, stop_now)
            cur, _ = nearest_viewpoint(batch, st.pose[:, :2])
            here = jnp.arange(batch.viewpoints.shape[1])[None] == cur[:, None]
            ps = ps._replace(blocked=jnp.where(fin, w.blocked, ps.blocked),
                             visited=ps.visited | (here & discrete & fin[:, None]),
                             expert_idx=ps.expert_idx + jnp.where(fin, w.consumed, 0), stopped=ps.stopped | stop_now)
            return c._replace(walk=w._replace(state=st), ps=ps, pending=c.pending & ~fin)

        def iteration(c: _Loop) -> _Loop:
            running = ~c.walk.state.done & batch.valid
            waiting = running & ~c.pending
            on = walking(c.walk)
            n_run = running.sum()
            # plan once enough of the running episodes wait (quorum 1: all of them, i.e. lock-step planning steps);
            # always when none walks, else nothing could move
            go_plan = waiting.any() & ((waiting.sum() >= quorum * n_run) | ~on.any())
            c = jax.lax.cond(go_plan, plan, lambda c: c, c)
            on = walking(c.walk)
            walk = jax.lax.cond(on.any(), lambda w: agent_env.advance_walks(env, w), lambda w: w, c.walk)
            return conclude(c._replace(walk=walk, iterations=c.iterations + 1))

        # every iteration plans for some episode or moves every walking one: a finite bound, for safety only
        bound = b * spec.max_steps + env.cfg.max_episode_steps + 2
        c = jax.lax.while_loop(lambda c: jnp.any(~c.walk.state.done & batch.valid) & (c.iterations < bound),
                               iteration, c0)
        st, ps, trace = c.walk.state, c.ps, c.trace

        traj = st.path[..., :2]
        mask = st.path_mask
        geo = jax.vmap(lambda ep, xy: geodesic_lookup(ep.field, ep.field_origin, ep.field_resolution, xy))(
            st.episode, traj)
        final_geo = jax.vmap(lambda ep, xy: geodesic_lookup(ep.field, ep.field_origin, ep.field_resolution, xy))(
            st.episode, st.pose[:, :2])
        nav = MT.navigation_metrics_batch(traj, mask, final_geo, geo, batch.shortest, batch.ref_path, batch.ref_mask,
                                          ps.stopped)
        final_vp, vp_dist = nearest_viewpoint(batch, st.pose[:, :2])
        rev_success = jnp.take_along_axis(batch.success_vps, final_vp[:, None], 1)[:, 0] & (
            vp_dist <= REVERIE_GOAL_RADIUS)
        rev = MT.reverie_metrics_batch(rev_success, ps.pred_object, batch.target_object, nav["path_length"],
                                       batch.shortest)
        metrics = dict(nav)
        metrics.update({"rev_sr": rev["sr"], "rev_spl": rev["spl"], "rgs": rev["rgs"], "rgspl": rev["rgspl"]})
        return RolloutOutput(metrics=metrics, path=st.path, path_len=st.path_len, planning_steps=c.t,
                             actions=st.step_count, pred_object=ps.pred_object, final_vp=final_vp,
                             stopped=ps.stopped, trace=trace, records=c.records if spec.record else {},
                             rounds=c.rounds, iterations=c.iterations, modules=c.modules)

    return jax.jit(run)


class _ProgramConfig(NamedTuple):
    """The parts of a Config the rollout program reads (hashable: the program cache's key); predictor: the frozen
    waypoint predictor's architecture (model.external_waypoints runs with a trained one in params)."""
    env: Any
    model: Any
    data: Any
    predictor: Any = None


@functools.lru_cache(maxsize=16)
def _program(pcfg: _ProgramConfig, spec: RolloutSpec) -> tuple[Any, StepLog]:
    """(jitted rollout, its StepLog), one per (env, model, data, spec)."""
    log = StepLog()
    return _build(pcfg, spec, log), log


def _program_for(cfg, spec: RolloutSpec) -> tuple[Any, StepLog]:
    return _program(_ProgramConfig(env=cfg.env, model=cfg.model, data=cfg.data,
                                   predictor=getattr(cfg, "predictor", None)), spec._replace(log_steps=False))


def rollout_fn(cfg, spec: RolloutSpec):
    """The jitted rollout program for (cfg.env, cfg.model, cfg.data, spec), cached so that every policy, family
    and batch of the same shapes reuses one compiled program:
        fn(params, batch: EvalBatch, tables (HouseTables or None), policy_id, discrete, step_limit, key, quorum)
            -> RolloutOutput
    tables are read when cfg.model.external_waypoints or spec.modules (pass None otherwise)."""
    return _program_for(cfg, spec)[0]


def run_batches(cfg, params, episodes: list[HostEpisode], policy: str, spec: RolloutSpec, sizes: Sizes,
                tokenize, tables=None, key=None, progress=None, limit: int | None = None, log_steps: bool = True,
                quorum: float | None = None) -> list[tuple[list[HostEpisode], Any]]:
    """Run every episode (one family) in batches of cfg.eval.batch_size through the compiled program.
    tokenize(texts, max_len) -> (ids, mask) numpy; limit: planning-step limit (default the family's; a traced
    argument, so any value runs the same program); log_steps: False silences spec.log_steps's lines
    (a warm-up); quorum: the planning schedule (default cfg.eval.plan_quorum; traced, so any value runs the same
    program). -> [(episodes of the batch, RolloutOutput as numpy)]."""
    if policy not in POLICY_ID:
        raise ValueError(f"policy = {policy!r}: expected one of {POLICIES}")
    quorum = cfg.eval.plan_quorum if quorum is None else quorum
    if not 0.0 <= quorum <= 1.0:
        raise ValueError(f"eval.plan_quorum = {quorum}: expected a fraction in [0, 1]")
    fams = {e.family for e in episodes}
    if len(fams) != 1:
        raise ValueError(f"episodes: expected one family per call, got {sorted(fams)}")
    fam = fams.pop()
    fn, log = _program_for(cfg, spec)
    bs = cfg.eval.batch_size
    key = jax.random.key(cfg.eval.seed) if key is None else key
    limit = min(step_limit(cfg, fam) if limit is None else limit, spec.max_steps)
    params = jax.device_put(params)          # once, not per batch (checkpoints load as numpy)
    tables = None if tables is None else jax.device_put(tables)
    out = []
    for i in range(0, len(episodes), bs):
        chunk = episodes[i:i + bs]
        ids, mask = tokenize([e.instruction for e in chunk], sizes.token_len)
        batch = stack_batch(chunk, ids, mask, sizes, bs)
        log.begin(spec.log_steps and log_steps)
        res = fn(params, batch, tables, POLICY_ID[policy], is_discrete(cfg, fam), limit, jax.random.fold_in(key, i),
                 quorum)
        out.append((chunk, jax.tree_util.tree_map(np.asarray, res)))
        if spec.log_steps and log_steps:
            r = out[-1][1]
            print(f"  eval batch {i // bs + 1}: {len(chunk)} episodes, {int(r.rounds)} planning rounds, "
                  f"{int(r.iterations)} loop iterations (busiest episode {int(r.actions.max())} low-level actions), "
                  f"{time.perf_counter() - log.start:.1f} s", flush=True)
        if progress is not None:
            progress(len(chunk))
    return out
