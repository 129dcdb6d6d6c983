"""Benchmarks: `python -m experiments.bench SUBCOMMAND [options]` (no subcommand: every registered one with
its defaults).

env   per batch size: MJX physics (env-steps/s, ms per mjx.step), kinematic physics (env.physics=kinematic,
      env-steps/s and the ratio to MJX) and panoramic rendering: env.observe, and the tiled caster
      (`envs_mjx.ray_tiles`, the env's) beside the brute-force one (every ray against every slot) in the same
      run (a ratio; fallback tiles per panorama), and vmapped `mjx.ray` where small enough. Compile time (first
      call minus a timed call) apart from run time (mean of timed repeats, each ended by block_until_ready);
      the JSON is rewritten after every batch row. --check-rays N compares the tiled caster with mjx.ray over
      N rays from random free poses; --kinematic-check N compares the kinematic agent's end positions with the
      MJX agent's over N random actions.

    python -m experiments.bench env [--batch 1,8,64] [--parts mjx,kinematic,render] [--views 12 --hw 64]
        [--check-rays 1000000] [--kinematic-check 10000] [--out bench_env.json]

optim one AdamW update over a config's whole parameter tree, per leaf (the project's `adamw_update`) against
      the same arithmetic over one raveled vector: StableHLO lines, lower and XLA compile time, call time.

    python -m experiments.bench optim [--config paper] [--out bench_optim.json]

upsample  the waypoint heatmap head (transposed convolutions + MLP), forward and forward + backward, with the
      project's sub-pixel `conv_transpose2d` against the same head through `lax.conv_transpose` (conv_impl=lax).

    python -m experiments.bench upsample [--config paper] [--batch 12] [--out bench_upsample.json]

perception  one forward and one forward + backward of the perception trunk's weighted intermediate losses
      (`perception.perceive_and_predict` + `intermediate_losses`) on random panoramas and targets of a config's
      shapes, with every decoder on (the baseline) and with each decoder switched off in turn, then all four off
      (backbone + LSS + BEV encoder): where a step's time goes, as the difference to the baseline.

      --conv-impls im2col,lax runs every variant with both convolution implementations (model.conv_impl);
      --context scan (default) evaluates inside a one-step lax.scan with rematerialisation, as the training steps do.

    python -m experiments.bench perception [--config paper] [--batch 12] [--conv-impls im2col,lax]

walk  a batch of multi-hop continuous-mode walks (random navigation-graph paths of mixed lengths) with
      `NavEnv.walk_hops` against the hop-synchronised move_to schedule it replaced (the baseline): same actions,
      call and compile time.

    python -m experiments.bench walk [--config tiny] [--batch 16] [--hops 8] [--out bench_walk.json]

schedule  one batch of evaluation episodes through the compiled rollout under several planning quorums
      (eval.plan_quorum; the first, default lock-step 1, is the baseline): seconds per batch, planning rounds,
      loop iterations, and whether every episode's path was the same.

    python -m experiments.bench schedule [--config tiny] [--policies model,random,expert] [--quorums 1,0]

Other benchmarks (model, train) register themselves in SUBCOMMANDS with (add_arguments, run).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import add_config_arguments

SUBCOMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], dict]]] = {}


def register(name: str, add_arguments: Callable, run: Callable):
    SUBCOMMANDS[name] = (add_arguments, run)


def _timed(fn, *args, repeats: int = 3) -> tuple[float, float, object]:
    """(first-call seconds, mean seconds of `repeats` further calls, output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return first, (time.perf_counter() - t0) / repeats, out


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def _write_out(out: dict, path: str | None, announce: bool = True):
    """JSON to path, atomically (a reader, or a run cut short, never sees half a file)."""
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=2)
        os.replace(tmp, path)
        if announce:
            print(f"wrote {path}")


# ----------------------------------------------------------------------------------------- env
ENV_PARTS = ("mjx", "kinematic", "render")


def _env_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p, what="config preset whose env section (houses, agent) is used")
    p.add_argument("--batch", default="1,8,64", help="comma-separated batch sizes")
    p.add_argument("--parts", default=",".join(ENV_PARTS),
                   help=f"comma-separated, from {', '.join(ENV_PARTS)}: MJX physics, kinematic physics, rendering")
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--hw", type=int, default=64, help="height = width of every view")
    p.add_argument("--actions", type=int, default=10, help="low-level actions per timed physics call (lax.scan)")
    p.add_argument("--houses", type=int, default=8, help="distinct generated houses, cycled over the batch")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--ref-max-rays", type=int, default=2_000_000,
                   help="skip vmapped mjx.ray where batch * rays exceeds this (its memory grows with rays * geoms)")
    p.add_argument("--loop-max-batch", type=int, default=8, help="largest batch also timed as a Python loop")
    p.add_argument("--check-rays", type=int, default=0,
                   help="after the timings: this many panorama rays (random free poses) through the tiled caster "
                        "against vmapped mjx.ray at full float32 precision (ids equal, depth difference)")
    p.add_argument("--kinematic-check", type=int, default=0,
                   help="after the timings: this many random actions through the MJX agent (a random walk) and "
                        "the kinematic agent from the same start poses (end positions within 5 cm, overlaps)")
    p.add_argument("--out", default="bench_env.json")


def _env_setup(args, physics: str = "mjx"):
    """-> (env config, NavEnv, one EpisodeArrays per house starting at its first viewpoint, the houses'
    navigation graphs, stack_episodes)."""
    from envs_mjx import navgraph as ng
    from envs_mjx.env import NavEnv, stack_episodes
    from envs_mjx.scene_types import slot_usage
    from envs_mjx.scenes import generate_house
    from experiments.configs import get_config

    cfg = get_config(args.config, args.set).env
    cfg = dataclasses.replace(cfg, physics=physics, render=dataclasses.replace(
        cfg.render, num_views=args.views, height=args.hw, width=args.hw))
    scenes = [generate_house(seed, cfg.scene) for seed in range(args.houses)]
    if cfg.render.slots == "dataset" and not cfg.render.slot_limits:
        # as training resolves it over its dataset (experiments.train_data.env_config): over these houses
        limits = np.max([slot_usage(s.geom_type, s.geom_mask) for s in scenes], 0)
        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, slot_limits=tuple(int(n) for n in limits)))
    env = NavEnv(cfg)
    eps, graphs = [], []
    for scene in scenes:
        g = ng.build_navgraph(scene, cfg.agent.radius)
        vp = g.viewpoints[g.vp_mask]
        eps.append(env.episode_arrays(scene, (vp[0, 0], vp[0, 1], 0.0), vp[-1], navgraph=g))
        graphs.append(g)
    return cfg, env, eps, graphs, stack_episodes


def _env_parts(text: str) -> list[str]:
    parts = [p for p in text.split(",") if p]
    unknown = [p for p in parts if p not in ENV_PARTS]
    if not parts or unknown:
        raise ValueError(f"--parts: expected a comma-separated list from {list(ENV_PARTS)}, got {text!r}")
    return parts


def _panorama_casters(env, cfg):
    """{name: jitted vmapped (state) -> (dist, ids, fallback tiles)} through `render.cast_panorama`: the tiled and
    the dense caster over the env's slots (render.slot_limits: the slots the houses use), and the brute-force
    baseline, the dense caster over every slot (parked ones included); and mjx_ray, the reference."""
    from envs_mjx import render
    local = jnp.asarray(render.panorama_rays(cfg.render))
    cam_h = cfg.agent.camera_height

    def world_rays(state):
        c, s = jnp.cos(state.pose[2]), jnp.sin(state.pose[2])
        d = jnp.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
        return jnp.stack([state.pose[0], state.pose[1], jnp.float32(cam_h)]), d

    def caster(rcfg, slots):
        def cast(state):
            o, d = world_rays(state)
            return render.cast_panorama(env.model(state.episode), state.data, o, d, rcfg, env.agent_body,
                                        with_fallback=True, slots=slots)
        return jax.jit(jax.vmap(cast))

    def ref(state):
        o, d = world_rays(state)
        return render.cast_rays_reference(env.model(state.episode), state.data, jnp.broadcast_to(o, d.shape), d,
                                          bodyexclude=env.agent_body)

    rc = cfg.render
    return dict(tiled=caster(dataclasses.replace(rc, caster="tiled"), env.render_slots),
                dense=caster(dataclasses.replace(rc, caster="dense"), env.render_slots),
                dense_all=caster(dataclasses.replace(rc, caster="dense"), None), mjx_ray=jax.jit(jax.vmap(ref)))


def _rollout_fn(env):
    def rollout(state, actions):
        return jax.lax.scan(lambda s, a: (env.step(s, a), None), state, actions)[0]
    return rollout


def _run_env(args) -> dict:
    """MJX physics, kinematic physics and panoramic rendering per batch size; every row is printed and the JSON
    rewritten as soon as it is measured (a run cut short keeps its rows)."""
    from envs_mjx.env import FORWARD, TURN_LEFT, NavEnv

    parts = _env_parts(args.parts)
    batches = [int(b) for b in str(args.batch).split(",") if b]
    cfg, env, eps, _, stack_episodes = _env_setup(args)
    env_k = NavEnv(dataclasses.replace(cfg, physics="kinematic"))
    n_act = args.actions
    rays_per_env = args.views * args.hw * args.hw
    casters = _panorama_casters(env, cfg)
    fns = dict(reset=jax.jit(jax.vmap(env.reset)), mjx=jax.jit(jax.vmap(_rollout_fn(env))),
               kinematic=jax.jit(jax.vmap(_rollout_fn(env_k))), observe=jax.jit(jax.vmap(env.observe)))
    single = dict(mjx=jax.jit(_rollout_fn(env)), observe=jax.jit(env.observe))
    actions1 = jnp.asarray(np.where(np.arange(n_act) % 3 == 2, TURN_LEFT, FORWARD), jnp.int32)
    out = dict(benchmark="env", device=_device(), config=args.config, overrides=args.set, views=args.views, hw=args.hw,
               actions_per_call=n_act, substeps_per_action=cfg.agent.physics_substeps,
               solver_iterations=cfg.agent.solver_iterations, kinematic_substeps=cfg.agent.kinematic_substeps,
               kinematic_passes=cfg.agent.kinematic_passes, tile_candidates=list(cfg.render.tile_candidates),
               tile_size=cfg.render.tile_size, geoms=int(env.mj_model.ngeom), slot_limits=list(cfg.render.slot_limits),
               slots_rendered=int(env.render_slots.sum()), slots=int(env.num_slots), results=[])
    for b in batches:
        ep = stack_episodes([eps[i % len(eps)] for i in range(b)])
        state = jax.block_until_ready(fns["reset"](jax.random.split(jax.random.PRNGKey(0), b), ep))
        acts = jnp.tile(actions1[None], (b, 1))
        row = dict(batch=b, rays_per_env=rays_per_env)
        for name in ("mjx", "kinematic"):
            if name in parts:
                first, run, _ = _timed(fns[name], state, acts, repeats=args.repeats)
                row[name] = dict(compile_s=first - run, call_s=run, env_steps_per_s=b * n_act / run)
        if "mjx" in row:
            row["mjx"]["ms_per_mjx_step"] = 1e3 * row["mjx"]["call_s"] / (n_act * cfg.agent.physics_substeps)
            if "kinematic" in row:
                row["kinematic"]["speedup_vs_mjx"] = row["kinematic"]["env_steps_per_s"] / row["mjx"]["env_steps_per_s"]
        if "render" in parts:
            _render_row(row, fns, casters, state, b, rays_per_env, args)
        if b <= args.loop_max_batch and "mjx" in parts:
            # the same work as a Python loop over environments of the single-environment programs
            per = [jax.tree_util.tree_map(lambda x, i=i: x[i], state) for i in range(b)]
            _, run, _ = _timed(lambda: [single["mjx"](s, actions1) for s in per], repeats=args.repeats)
            row["mjx"].update(loop_env_steps_per_s=b * n_act / run,
                              batched_vs_loop=row["mjx"]["env_steps_per_s"] / (b * n_act / run))
        out["results"].append(row)
        _print_row(row)
        _write_out(out, args.out, announce=False)
    if args.check_rays:
        out["check_rays"] = _check_rays(args, env, eps, stack_episodes, fns, casters)
        _write_out(out, args.out, announce=False)
    if args.kinematic_check:
        out["kinematic_check"] = _kinematic_check(args, env, env_k, eps, stack_episodes, fns)
        _write_out(out, args.out, announce=False)
    _write_out(out, args.out)
    return out


def _render_row(row, fns, casters, state, b, rays_per_env, args):
    """row['render']: env.observe (its caster and shading), the tiled and dense casters over the used slots and the
    brute-force dense caster over every slot side by side, plus vmapped mjx.ray where batch * rays <=
    --ref-max-rays."""
    first, run, _ = _timed(fns["observe"], state, repeats=args.repeats)
    r = row["render"] = dict(observe_compile_s=first - run, observe_call_s=run, panoramas_per_s=b / run)
    got = {}
    for name in ("tiled", "dense", "dense_all"):
        first, run, got[name] = _timed(casters[name], state, repeats=args.repeats)
        r[name] = dict(compile_s=first - run, call_s=run, panoramas_per_s=b / run, rays_per_s=b * rays_per_env / run)
    r["tiled"]["fallback_tiles_per_panorama"] = float(np.mean(np.asarray(got["tiled"][2])))
    r["tiled_speedup_vs_dense"] = r["dense"]["call_s"] / r["tiled"]["call_s"]
    r["tiled_speedup_vs_dense_all"] = r["dense_all"]["call_s"] / r["tiled"]["call_s"]
    r["dense_speedup_vs_dense_all"] = r["dense_all"]["call_s"] / r["dense"]["call_s"]
    r["tiled_ids_equal_dense"] = float(np.mean(np.asarray(got["tiled"][1]) == np.asarray(got["dense"][1])))
    r["dense_ids_equal_dense_all"] = float(np.mean(np.asarray(got["dense"][1]) == np.asarray(got["dense_all"][1])))
    if b * rays_per_env <= args.ref_max_rays:
        first, run, (dist_r, id_r) = _timed(casters["mjx_ray"], state, repeats=max(1, args.repeats // 2))
        r["mjx_ray"] = dict(compile_s=first - run, call_s=run, rays_per_s=b * rays_per_env / run,
                            ids_equal_tiled=float(np.mean(np.asarray(got["tiled"][1]) == np.asarray(id_r))),
                            max_abs_dist_diff=float(np.max(np.abs(np.asarray(got["tiled"][0]) - np.asarray(dist_r)))))
        r["tiled_speedup_vs_mjx_ray"] = run / r["tiled"]["call_s"]


def _random_free_states(env, eps, stack_episodes, fns, n: int, seed: int):
    """n reset states at random navigation-graph-cell positions (viewpoints jittered by up to 0.3 m, kept where
    the geodesic field is finite) and random yaw, houses cycled."""
    rng = np.random.default_rng(seed)
    picked = []
    for i in range(n):
        e = eps[i % len(eps)]
        field, origin, res = np.asarray(e.field), np.asarray(e.field_origin), float(e.field_resolution)
        free = np.argwhere(np.isfinite(field))
        iy, ix = free[rng.integers(len(free))]
        xy = origin + res * np.array([ix, iy], np.float64)
        picked.append(e._replace(start_pose=np.array([*xy, rng.uniform(-np.pi, np.pi)], np.float32)))
    return fns["reset"](jax.random.split(jax.random.PRNGKey(seed), n), stack_episodes(picked))


def _check_rays(args, env, eps, stack_episodes, fns, casters) -> dict:
    """--check-rays: panoramas from random free poses through the tiled caster against vmapped mjx.ray (chunks
    of at most --ref-max-rays rays)."""
    rays = args.views * args.hw * args.hw
    chunk = max(1, min(args.ref_max_rays, 2_000_000) // rays)
    total = chunk * max(1, -(-args.check_rays // (rays * chunk)))     # whole chunks: one compiled batch size
    equal = checked = fallback = 0
    worst = 0.0
    for start in range(0, total, chunk):
        st = _random_free_states(env, eps, stack_episodes, fns, min(chunk, total - start), seed=start + 1)
        dist, ids, fb = casters["tiled"](st)
        dist_r, id_r = casters["mjx_ray"](st)
        equal += int(np.sum(np.asarray(ids) == np.asarray(id_r)))
        checked += int(np.asarray(ids).size)
        fallback += int(np.sum(np.asarray(fb)))
        worst = max(worst, float(np.max(np.abs(np.asarray(dist) - np.asarray(dist_r)))))
    res = dict(rays=checked, panoramas=total, ids_equal=equal / checked, ids_differing=checked - equal,
               max_abs_dist_diff=worst, fallback_tiles_per_panorama=fallback / total)
    print(f"tiled caster vs mjx.ray over {checked} rays: ids equal {res['ids_equal']:.6f} "
          f"({res['ids_differing']} differ), max |depth diff| {worst:.2e}, fallback tiles/panorama "
          f"{res['fallback_tiles_per_panorama']:.2f}", flush=True)
    return res


def _kinematic_check(args, env, env_k, eps, stack_episodes, fns, steps: int = 50) -> dict:
    """--kinematic-check N: a random walk of N actions (N / steps episodes of `steps` actions, FORWARD half the
    time) through the MJX agent; the kinematic agent takes each action from the same start pose. Reports the
    fraction of end positions within 5 cm (all actions, and those where MJX collided) and the largest overlap of
    either agent's end poses with the house (radius minus the capsule axis' distance to the nearest primitive,
    `kinematic.deepest_overlap`, exact for the houses' upright primitives)."""
    from envs_mjx import kinematic
    from envs_mjx.env import FORWARD, TURN_LEFT, TURN_RIGHT
    b = max(1, -(-args.kinematic_check // steps))
    rng = np.random.default_rng(0)
    actions = rng.choice([FORWARD, TURN_LEFT, TURN_RIGHT], p=[0.5, 0.25, 0.25], size=(b, steps)).astype(np.int32)
    st = _random_free_states(env, eps, stack_episodes, fns, b, seed=123)

    def walk(s, acts):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.pose, s.collided)
        return jax.lax.scan(body, s, acts)[1]

    def one(s, pose, action):
        s = env_k.reset(jax.random.PRNGKey(0), s.episode._replace(start_pose=pose))
        return env_k.step(s, action).pose

    a = env.cfg.agent
    z = (env.agent_z[0] + a.radius, env.agent_z[1] - a.radius)

    def overlap(s, pose):
        g = env.num_slots
        return kinematic.deepest_overlap(env.slot_types, pose[:2], z, a.radius, s.data.geom_xpos[:g],
                                         s.data.geom_xmat[:g], s.episode.model["geom_size"][:g])[0]

    t0 = time.perf_counter()
    poses, collided = jax.jit(jax.vmap(walk))(st, jnp.asarray(actions))
    prev = jnp.concatenate([st.pose[:, None], poses[:, :-1]], 1)
    got = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0))))(st, prev, jnp.asarray(actions))
    ov = jax.jit(jax.vmap(jax.vmap(overlap, in_axes=(None, 0))))
    ov_mjx, ov_kin, ov_start = np.asarray(ov(st, poses)), np.asarray(ov(st, got)), np.asarray(ov(st, prev))
    err = np.linalg.norm(np.asarray(got)[..., :2] - np.asarray(poses)[..., :2], axis=-1)
    hit = np.asarray(collided)
    worst = np.unravel_index(np.argmax(ov_kin), ov_kin.shape)
    res = dict(actions=int(err.size), within_5cm=float(np.mean(err < 0.05)),
               collided_actions=int(hit.sum()), collided_within_5cm=float(np.mean(err[hit] < 0.05)) if hit.any() else None,
               max_position_diff=float(err.max()), max_overlap_kinematic=float(ov_kin.max()),
               max_overlap_mjx=float(ov_mjx.max()), over_2cm_kinematic=int((ov_kin > 0.02).sum()),
               over_2cm_mjx=int((ov_mjx > 0.02).sum()), over_2cm_start=int((ov_start > 0.02).sum()),
               # the worst kinematic end pose: its action, its start pose's overlap (the MJX walk's pose) and MJX's
               worst_kinematic=dict(action=int(actions[worst]), start_overlap=float(ov_start[worst]),
                                    mjx_overlap=float(ov_mjx[worst]), start_pose=np.asarray(prev)[worst].tolist(),
                                    house=int(worst[0] % len(eps))),
               seconds=time.perf_counter() - t0)
    print(f"kinematic vs MJX over {res['actions']} actions: within 5 cm {res['within_5cm']:.4f} "
          f"(collided: {res['collided_actions']}, within 5 cm {res['collided_within_5cm']}), max overlap "
          f"kinematic {res['max_overlap_kinematic']:.4f} m, MJX {res['max_overlap_mjx']:.4f} m", flush=True)
    return res


_HEADER = (f"{'batch':>5} | {'mjx st/s':>9} {'ms/step':>7} {'loop x':>6} {'compile':>7} | {'kin st/s':>9} "
           f"{'x mjx':>6} {'compile':>7} | {'pano/s':>8} {'tiled/s':>8} {'dense/s':>8} {'all/s':>8} {'x all':>5} "
           f"{'fb':>5} {'compile':>7} | {'mjx.ray x':>9}")


def _print_row(row, _printed=[False]):
    if not _printed[0]:
        print(_HEADER)
        print("-" * len(_HEADER))
        _printed[0] = True
    p, k, r = row.get("mjx", {}), row.get("kinematic", {}), row.get("render", {})
    t, dn, da = r.get("tiled", {}), r.get("dense", {}), r.get("dense_all", {})
    f = lambda x, w, fmt=".3g": f"{x:>{w}{fmt}}" if x is not None else f"{'-':>{w}}"
    print(f"{row['batch']:>5} | {f(p.get('env_steps_per_s'), 9)} {f(p.get('ms_per_mjx_step'), 7, '.2f')} "
          f"{f(p.get('batched_vs_loop'), 6, '.2f')} {f(p.get('compile_s'), 7, '.1f')} | "
          f"{f(k.get('env_steps_per_s'), 9)} {f(k.get('speedup_vs_mjx'), 6, '.1f')} {f(k.get('compile_s'), 7, '.1f')} | "
          f"{f(r.get('panoramas_per_s'), 8)} {f(t.get('panoramas_per_s'), 8)} {f(dn.get('panoramas_per_s'), 8)} "
          f"{f(da.get('panoramas_per_s'), 8)} {f(r.get('tiled_speedup_vs_dense_all'), 5, '.1f')} "
          f"{f(t.get('fallback_tiles_per_panorama'), 5, '.1f')} "
          f"{f(t.get('compile_s'), 7, '.1f')} | {f(r.get('tiled_speedup_vs_mjx_ray'), 9, '.1f')}", flush=True)


register("env", _env_arguments, _run_env)


# ---------------------------------------------------------------------------------------- walk
def _walk_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p, what="config preset whose env section (houses, agent) is used")
    p.add_argument("--batch", type=int, default=16, help="episodes walking at once")
    p.add_argument("--hops", type=int, default=8, help="hops per walk (train.max_hops is 8)")
    p.add_argument("--houses", type=int, default=4, help="distinct generated houses, cycled over the batch")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default="bench_walk.json")


def hop_synchronised_walk(env, st, hops, hop_mask, max_steps: int | jax.Array):
    """The executors' former schedule, kept as `bench walk`'s baseline and the test reference of walk_hops:
    vmapped move_to one hop at a time for the whole batch, so each hop lasts as long as its slowest episode.
    st: batched State; hops (B, H, 2); hop_mask (B, H). -> (state, blocked (B,), consumed (B,))."""
    h = hops.shape[1]
    move = jax.vmap(env.move_to)

    def cond(c):
        _, i, going, _, _ = c
        return (i < h) & jnp.any(going & hop_mask[:, jnp.minimum(i, h - 1)])

    def body(c):
        s, i, going, blocked, consumed = c
        on = going & hop_mask[:, i] & ~s.done
        s2, info = move(s, hops[:, i], jnp.where(on, max_steps, 0))
        hit = on & info["blocked"]
        done_hop = on & (info["reached"] | info["blocked"])
        return s2, i + 1, going & on & ~hit & info["reached"], blocked | hit, consumed + done_hop.astype(jnp.int32)

    b = hops.shape[0]
    init = (st, jnp.int32(0), jnp.ones((b,), bool), jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32))
    s, _, _, blocked, consumed = jax.lax.while_loop(cond, body, init)
    return s, blocked, consumed


def _run_walk(args) -> dict:
    """A batch of multi-hop walks along random navigation-graph paths of 1..--hops hops (as the planner's hop
    lists, of mixed lengths) with env.walk_hops (one loop over actions) against the hop-synchronised move_to
    schedule it replaced, on the same states: compile and call time, and a check that both took the same actions."""
    args.views, args.hw = 1, 1                       # walking renders nothing
    cfg, env, eps, graphs, stack_episodes = _env_setup(args)
    rng = np.random.default_rng(0)
    hops = np.zeros((args.batch, args.hops, 2), np.float32)
    mask = np.zeros((args.batch, args.hops), bool)
    for b in range(args.batch):
        g = graphs[b % len(graphs)]
        v = int(np.flatnonzero(g.vp_mask)[0])             # _env_setup's start viewpoint
        for k in range(int(rng.integers(1, args.hops + 1))):
            nbrs = np.flatnonzero(g.adjacency[v])
            if not len(nbrs):
                break
            v = int(rng.choice(nbrs))
            hops[b, k], mask[b, k] = g.viewpoints[v], True
    ep = stack_episodes([eps[i % len(eps)] for i in range(args.batch)])
    state = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.batch),
                                                                ep))
    n = cfg.agent.max_move_steps
    new = jax.jit(lambda s, h, m: jax.vmap(env.walk_hops, in_axes=(0, 0, 0, None))(s, h, m, n)[0])
    old = jax.jit(lambda s, h, m: hop_synchronised_walk(env, s, h, m, n)[0])
    rows = {}
    for name, fn in (("hop_synchronised", old), ("walk_hops", new)):
        first, run, out = _timed(fn, state, jnp.asarray(hops), jnp.asarray(mask), repeats=args.repeats)
        rows[name] = dict(compile_s=first - run, call_s=run, actions=np.asarray(out.step_count).tolist())
    same = rows["walk_hops"]["actions"] == rows["hop_synchronised"]["actions"]
    acts = np.asarray(rows["walk_hops"]["actions"])
    print(f"{'schedule':>17} | {'call s':>8} {'compile s':>9} | batch {args.batch}, hops 1..{args.hops} "
          f"(mean {mask.sum(1).mean():.1f}), actions per episode mean {acts.mean():.1f} max {acts.max()}")
    for name, r in rows.items():
        print(f"{name:>17} | {r['call_s']:>8.3f} {r['compile_s']:>9.1f}")
    speedup = rows["hop_synchronised"]["call_s"] / rows["walk_hops"]["call_s"]
    print(f"walk_hops is x{speedup:.2f} the hop-synchronised schedule; same actions per episode: {same}")
    out = dict(benchmark="walk", device=_device(), config=args.config, overrides=args.set, batch=args.batch,
               hops=args.hops, hops_per_walk=mask.sum(1).tolist(), results=rows, speedup=speedup, same_actions=same,
               substeps_per_action=cfg.agent.physics_substeps)
    _write_out(out, args.out)
    return out


register("walk", _walk_arguments, _run_walk)


# ---------------------------------------------------------------------------------------- schedule
def _schedule_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p)
    p.add_argument("--data", default=None, help="dataset folder (default: train.data_root/NAME, built if missing)")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--family", default="r2r", help="r2r or rxr (continuous mode; discrete mode never walks)")
    p.add_argument("--policies", default="model,random,expert")
    p.add_argument("--quorums", default="1,0", help="eval.plan_quorum values; the first is the baseline")
    p.add_argument("--checkpoint", default=None, help="model parameters (default: model.init with --seed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", default="bench_schedule.json")


def _run_schedule(args) -> dict:
    """One batch of evaluation episodes (eval.batch_size of the split's first) through the compiled rollout under
    each planning quorum (a traced argument: one program): seconds per batch, planning rounds, loop iterations,
    and a check that every quorum gave every episode the same path."""
    from experiments import evaluate as EV
    from experiments import eval_data as D
    from experiments import rollout as R
    from experiments.configs import get_config
    from p3nav_jax import model as M
    cfg = get_config(args.config, args.set)
    quorums = [float(q) for q in args.quorums.split(",") if q]
    policies = [p for p in args.policies.split(",") if p]
    if not quorums or not policies:
        raise SystemExit("--quorums and --policies: expected comma-separated non-empty lists")
    fam = D.canonical_family(args.family)
    if fam in D.DISCRETE_FAMILIES:
        raise SystemExit(f"--family {args.family}: discrete mode teleports, its schedule has nothing to compare")
    prep = EV.prepare(cfg, args.split, args.data)
    eps = EV._family_episodes(cfg, prep, fam)[:cfg.eval.batch_size]
    if args.checkpoint:
        params = EV.load_params(cfg, args.checkpoint)[0]
    else:
        t0 = time.perf_counter()
        params = jax.block_until_ready(M.init(jax.random.PRNGKey(args.seed), cfg.model))
        print(f"model.init (seed {args.seed}, untrained): {time.perf_counter() - t0:.1f} s")
    tokenize = EV.make_tokenizer(cfg)
    rows, first_s = [], None
    for pol in policies:
        base = None
        for q in quorums:
            run = lambda: R.run_batches(cfg, params, eps, pol, prep.spec, prep.sizes, tokenize, prep.tables,
                                        quorum=q)[0][1]
            if first_s is None:
                t0 = time.perf_counter()
                run()
                first_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                out = run()
            sec = (time.perf_counter() - t0) / args.repeats
            base = base or (sec, out)
            rows.append(dict(policy=pol, quorum=q, batch_s=sec, rounds=int(out.rounds),
                             iterations=int(out.iterations), busiest_actions=int(out.actions.max()),
                             mean_actions=float(out.actions[:len(eps)].mean()),
                             planning_steps=float(out.planning_steps[:len(eps)].mean()),
                             same_paths=bool(np.array_equal(out.path, base[1].path)),
                             speedup=base[0] / sec))
    print(f"{args.config}, {fam} {args.split}, {len(eps)} episodes in a batch of {cfg.eval.batch_size}, "
          f"{_device()}; first call (compile + run) {first_s:.1f} s")
    print(f"{'policy':>7} {'quorum':>6} | {'batch s':>8} {'x base':>6} | {'rounds':>6} {'iters':>6} | "
          f"{'busiest':>7} {'mean act':>8} {'steps':>5} | same paths")
    for r in rows:
        print(f"{r['policy']:>7} {r['quorum']:>6.2f} | {r['batch_s']:>8.2f} {r['speedup']:>6.2f} | {r['rounds']:>6} "
              f"{r['iterations']:>6} | {r['busiest_actions']:>7} {r['mean_actions']:>8.1f} "
              f"{r['planning_steps']:>5.1f} | {r['same_paths']}")
    out = dict(benchmark="schedule", device=_device(), config=args.config, overrides=args.set, family=fam,
               split=args.split, episodes=len(eps), batch=cfg.eval.batch_size, checkpoint=args.checkpoint,
               first_call_s=first_s, substeps_per_action=cfg.env.agent.physics_substeps, results=rows)
    _write_out(out, args.out)
    return out


register("schedule", _schedule_arguments, _run_schedule)


# ---------------------------------------------------------------------------------------- optim
def _optim_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p, what="config preset whose model's parameter tree is updated")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench_optim.json")


def _flat_adamw(cfg, params, mu, nu, grads, step, loss):
    """The AdamW step of `p3nav_jax.optim.adamw_update` (every leaf trainable, rank >= 2 decayed, global-norm
    clip, non-finite guard) written over ONE raveled vector: the baseline against which the per-leaf update's
    program size and compile time are compared. mu, nu: (N,) float32 -> (params, mu, nu, step)."""
    from jax.flatten_util import ravel_pytree
    from p3nav_jax.optim import decay_mask, global_norm, make_schedule

    decay = jnp.asarray(np.concatenate([np.full(x.size, d) for x, d in zip(jax.tree.leaves(params),
                                                                           jax.tree.leaves(decay_mask(params)))]))
    p, unravel = ravel_pytree(params)
    g = ravel_pytree(grads)[0]
    norm = global_norm(g)
    if cfg.clip_norm is not None and cfg.clip_norm > 0:
        g = g * jnp.where(norm > cfg.clip_norm, cfg.clip_norm / jnp.maximum(norm, 1e-30), 1.0)
    lr, t = make_schedule(cfg)(step), (step + 1).astype(jnp.float32)
    mu2, nu2 = cfg.b1 * mu + (1 - cfg.b1) * g, cfg.b2 * nu + (1 - cfg.b2) * jnp.square(g)
    pw = jnp.where(decay, p - lr * cfg.weight_decay * p, p)
    pw = pw - lr * (mu2 / (1 - cfg.b1 ** t)) / (jnp.sqrt(nu2 / (1 - cfg.b2 ** t)) + cfg.eps)
    ok = jnp.isfinite(loss) & jnp.isfinite(norm)
    return (unravel(jnp.where(ok, pw, p)), jnp.where(ok, mu2, mu), jnp.where(ok, nu2, nu),
            step + ok.astype(jnp.int32))


def _compile_and_time(fn, args, repeats):
    """(compile_timing.compile_timed's times with 'hlo_lines' and 'call_s', the compiled function's output)."""
    from experiments.compile_timing import compile_timed
    compiled, times = compile_timed(jax.jit(fn), args, count_lines=True)
    _, run, out = _timed(compiled, *args, repeats=repeats)
    return {**times, "call_s": run}, out


def _run_optim(args) -> dict:
    """Compile and run time of one AdamW update over the config's whole parameter tree: the project's
    per-leaf `adamw_update` against the same arithmetic over one raveled vector (`_flat_adamw`), in one run.
    The two results are checked to agree, so the baseline is the same computation."""
    from experiments.configs import get_config
    from experiments.make_train import pretrain_optim
    from p3nav_jax import model as model_lib
    from p3nav_jax.optim import adamw_init, adamw_update

    cfg = get_config(args.config, args.set)
    ocfg = pretrain_optim(cfg)
    params = jax.jit(lambda k: model_lib.init(k, cfg.model))(jax.random.key(0))
    grads = jax.tree.map(lambda x: 1e-3 * jnp.cos(x), params)
    opt, loss = adamw_init(params), jnp.float32(1.0)
    n = sum(x.size for x in jax.tree.leaves(params))
    per_leaf = lambda pr, st, gr, l: adamw_update(gr, st, pr, ocfg, guard=l)[:2]
    row_leaf, (p_leaf, _) = _compile_and_time(per_leaf, (params, opt, grads, loss), args.repeats)
    flat = lambda pr, mu, nu, gr, st, l: _flat_adamw(ocfg, pr, mu, nu, gr, st, l)
    zeros = jnp.zeros((n,), jnp.float32)
    row_flat, (p_flat, *_) = _compile_and_time(flat, (params, zeros, zeros, grads, jnp.int32(0), loss),
                                               args.repeats)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(p_leaf), jax.tree.leaves(p_flat)))
    if diff > 1e-6:
        raise AssertionError(f"the flat baseline disagrees with adamw_update by {diff:g}")
    rows = {"per_leaf": row_leaf, "flat": row_flat}
    print(f"{'update':>8} | {'lines':>7} {'trace s':>7} {'lower s':>7} {'XLA s':>6} {'call ms':>8}")
    for name, r in rows.items():
        print(f"{name:>8} | {r['hlo_lines']:>7} {r['trace_s']:>7.1f} {r['lower_s']:>7.1f} {r['xla_compile_s']:>6.1f} "
              f"{1e3 * r['call_s']:>8.2f}")
    out = dict(benchmark="optim", device=_device(), config=args.config, overrides=args.set,
               leaves=len(jax.tree.leaves(params)), parameters=n, max_abs_param_diff=diff, results=rows,
               xla_compile_ratio_per_leaf_over_flat=row_leaf["xla_compile_s"] / row_flat["xla_compile_s"],
               call_ratio_per_leaf_over_flat=row_leaf["call_s"] / row_flat["call_s"])
    print(f"per-leaf / flat: XLA compile x{out['xla_compile_ratio_per_leaf_over_flat']:.2f}, "
          f"call x{out['call_ratio_per_leaf_over_flat']:.2f}")
    _write_out(out, args.out)
    return out


register("optim", _optim_arguments, _run_optim)


# ---------------------------------------------------------------------------------------- upsample
def _upsample_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p, what="config preset whose waypoint heatmap head is run")
    p.add_argument("--batch", type=int, default=12, help="panoramas (the paper's pretraining batch is 12)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench_upsample.json")


def _run_upsample(args) -> dict:
    """Forward and forward + backward of the waypoint decoder's heatmap head (`waypoint_decoder.heatmap_head`:
    log2(U) transposed convolutions, layer norm, ReLU, per-pixel MLP) with `model.conv_impl=im2col` (the sub-pixel
    form) against the same head through `lax.conv_transpose` (`conv_impl=lax`), in one run; outputs and gradients
    are checked to agree."""
    from experiments.configs import get_config
    from p3nav_jax import waypoint_decoder as wd

    mcfg = get_config(args.config, args.set).model
    s, c = mcfg.bev_size, mcfg.d_model
    params = wd.waypoint_decoder_init(jax.random.key(0), mcfg)
    params = {"up": params["up"], "head": params["head"]}
    x = jax.random.normal(jax.random.key(1), (args.batch, s * s, c), jnp.float32)

    rows, outs = {}, {}
    for name, impl in (("sub_pixel", "im2col"), ("lax_conv_transpose", "lax")):
        fwd = lambda p, y, m=dataclasses.replace(mcfg, conv_impl=impl): wd.heatmap_head(p, y, m)
        grad = jax.grad(lambda p, y, f=fwd: jnp.sum(jnp.sin(f(p, y))), (0, 1))
        r_f, o_f = _compile_and_time(fwd, (params, x), args.repeats)
        r_g, o_g = _compile_and_time(grad, (params, x), args.repeats)
        rows[name] = {"forward": r_f, "forward_backward": r_g}
        outs[name] = (o_f, o_g)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(outs["sub_pixel"]),
                                                              jax.tree.leaves(outs["lax_conv_transpose"])))
    scale = max(float(jnp.max(jnp.abs(a))) for a in jax.tree.leaves(outs["lax_conv_transpose"]))
    if diff > 1e-4 * max(scale, 1.0):
        raise AssertionError(f"the sub-pixel head disagrees with the lax.conv_transpose head by {diff:g}")
    print(f"{'conv transpose':>18} | {'fwd ms':>8} {'fwd+bwd ms':>10} {'XLA s (f, f+b)':>15}")
    for name, r in rows.items():
        print(f"{name:>18} | {1e3 * r['forward']['call_s']:>8.2f} {1e3 * r['forward_backward']['call_s']:>10.2f} "
              f"{r['forward']['xla_compile_s']:>7.1f} {r['forward_backward']['xla_compile_s']:>7.1f}")
    ratio = rows["lax_conv_transpose"]["forward_backward"]["call_s"] / rows["sub_pixel"]["forward_backward"]["call_s"]
    out = dict(benchmark="upsample", device=_device(), config=args.config, overrides=args.set, batch=args.batch,
               input_shape=list(x.shape), heatmap_side=s * mcfg.waypoint_upsample, max_abs_diff=diff,
               results=rows, fwd_bwd_speedup_sub_pixel_over_lax=ratio)
    print(f"forward + backward: sub-pixel x{ratio:.1f} faster than lax.conv_transpose")
    _write_out(out, args.out)
    return out


register("upsample", _upsample_arguments, _run_upsample)


# -------------------------------------------------------------------------------------- perception
PERCEPTION_VARIANTS = {"full": (), "trunk_only": ("object", "map", "waypoint", "scene"), "no_waypoint": ("waypoint",),
                       "no_map": ("map",), "no_object": ("object",), "no_scene": ("scene",)}


def _perception_arguments(p: argparse.ArgumentParser):
    add_config_arguments(p, what="config preset (model, and the env's panorama size)")
    p.add_argument("--batch", type=int, default=12, help="panoramas (the paper's pretraining batch is 12)")
    p.add_argument("--variants", default=",".join(PERCEPTION_VARIANTS),
                   help=f"comma-separated, from {', '.join(PERCEPTION_VARIANTS)} (full is always run: the baseline)")
    p.add_argument("--conv-impls", default="im2col",
                   help="comma-separated model.conv_impl values, each run with every variant")
    p.add_argument("--context", choices=("scan", "plain"), default="scan",
                   help="scan: inside a one-step lax.scan with rematerialisation, as the training steps run it "
                        "(XLA compiles loop bodies differently); plain: a bare jit")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench_perception.json")


def perception_inputs(cfg, batch: int, seed: int = 0):
    """Random (Observation, Targets) of cfg's shapes: panoramas (B, K, H, W, 3) / (B, K, H, W) from cfg.env.render,
    Ng = cfg.env.scene.max_objects object targets and Pg = cfg.model.num_waypoints waypoint targets, each with
    its first half valid (the kernels' shapes, not their values, set the time)."""
    from p3nav_jax import perception as P
    from p3nav_jax.observation import Observation
    from p3nav_jax.waypoint_decoder import heatmap_target

    m, r = cfg.model, cfg.env.render
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    ng, pg = cfg.env.scene.max_objects, m.num_waypoints
    first_half = lambda n: jnp.broadcast_to(jnp.arange(n) < max(n // 2, 1), (batch, n))
    wp, wm = f32(rng.uniform(-3, 3, (batch, pg, 2))), first_half(pg)
    obs = Observation(rgb=f32(rng.uniform(size=(batch, r.num_views, r.height, r.width, 3))),
                      depth=f32(rng.uniform(0.3, r.max_depth, (batch, r.num_views, r.height, r.width))))
    tg = P.Targets(obj_cls=jnp.asarray(rng.integers(0, m.num_object_classes, (batch, ng))),
                   obj_box=f32(rng.uniform(0.2, 2, (batch, ng, 7))), obj_mask=first_half(ng),
                   map_latent=f32(rng.normal(size=(batch, m.map_latent_dim))), wp_heatmap=heatmap_target(wp, wm, m),
                   wp_pos=wp, wp_mask=wm, future_latent=f32(rng.normal(size=(batch, pg, m.map_latent_dim))))
    return obs, tg


def _run_perception(args) -> dict:
    """Forward and forward + backward of the intermediate losses per convolution impl and variant
    (PERCEPTION_VARIANTS: decoders switched off through the model's use_*_decoder flags, parameters unchanged),
    each compiled once and timed; each impl's 'full' is the baseline of the same run, and every row reports its
    time saved against it."""
    from experiments.configs import get_config
    from p3nav_jax import perception as P
    from p3nav_jax.layers import CONV_IMPLS

    cfg = get_config(args.config, args.set)
    names = ["full"] + [v for v in args.variants.split(",") if v and v != "full"]
    impls = [i for i in args.conv_impls.split(",") if i]
    unknown = [v for v in names if v not in PERCEPTION_VARIANTS] + [i for i in impls if i not in CONV_IMPLS]
    if not impls:
        raise ValueError(f"--conv-impls is empty; expected a comma-separated list from {list(CONV_IMPLS)}")
    if unknown:
        raise ValueError(f"--variants / --conv-impls: unknown {unknown}; expected names from "
                         f"{list(PERCEPTION_VARIANTS)} and impls from {list(CONV_IMPLS)}")
    params = jax.jit(lambda k: P.perception_init(k, cfg.model))(jax.random.key(0))
    obs, tg = perception_inputs(cfg, args.batch)

    def in_context(loss):
        if args.context == "plain":
            return loss
        body = jax.checkpoint(lambda c, xs, p: (c + loss(p, *xs), None))
        return lambda p, o, t: jax.lax.scan(lambda c, xs: body(c, xs, p), jnp.zeros(()),
                                            jax.tree.map(lambda a: a[None], (o, t)))[0]

    out = dict(benchmark="perception", device=_device(), config=args.config, overrides=args.set, batch=args.batch,
               context=args.context, panorama=list(obs.rgb.shape[1:]), results={})
    print(f"{'variant':>19} | {'fwd ms':>9} {'fwd+bwd ms':>10} {'saved ms':>9} {'XLA s (f, f+b)':>15}")
    label = lambda name, impl: name if len(impls) == 1 else f"{name}@{impl}"
    for impl in impls:
        for name in names:
            off = {f"use_{d}_decoder": False for d in PERCEPTION_VARIANTS[name]}
            mcfg = dataclasses.replace(cfg.model, conv_impl=impl, **off)
            loss = in_context(lambda p, o, t, c=mcfg: P.intermediate_losses(P.perceive_and_predict(p, o, c), t,
                                                                             c)["total"])
            r_f, l_f = _compile_and_time(loss, (params, obs, tg), args.repeats)
            r_g, (l_g, _) = _compile_and_time(jax.value_and_grad(loss), (params, obs, tg), args.repeats)
            if not (np.isfinite(float(l_f)) and np.isfinite(float(l_g))):
                raise AssertionError(f"{name} ({impl}): non-finite loss {float(l_f)}, {float(l_g)}")
            key = label(name, impl)
            base = r_g if name == "full" else out["results"][label("full", impl)]["forward_backward"]
            r = out["results"][key] = {"conv_impl": impl, "off": list(PERCEPTION_VARIANTS[name]), "loss": float(l_f),
                                       "forward": r_f, "forward_backward": r_g,
                                       "fwd_bwd_saved_s": base["call_s"] - r_g["call_s"]}
            print(f"{key:>19} | {1e3 * r_f['call_s']:>9.1f} {1e3 * r_g['call_s']:>10.1f} "
                  f"{1e3 * r['fwd_bwd_saved_s']:>9.1f} {r_f['xla_compile_s']:>7.1f} {r_g['xla_compile_s']:>7.1f}",
                  flush=True)
            _write_out(out, args.out, announce=False)      # after every row: a run cut short keeps what it measured
    print(f"wrote {args.out}")
    return out


register("perception", _perception_arguments, _run_perception)


# ---------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd")
    for name, (add, _) in SUBCOMMANDS.items():
        add(sub.add_parser(name))
    if not argv:
        return {name: run(sub.choices[name].parse_args([])) for name, (_, run) in SUBCOMMANDS.items()}
    args = parser.parse_args(argv)
    if args.cmd is None:
        parser.error(f"choose a benchmark: {', '.join(SUBCOMMANDS)}")
    return SUBCOMMANDS[args.cmd][1](args)


if __name__ == "__main__":
    main()
