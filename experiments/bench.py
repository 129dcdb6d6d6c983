"""Benchmarks: `python -m experiments.bench SUBCOMMAND [options]` (no subcommand: every registered one with
its defaults).

env   physics env-steps/s and panoramic renders/s (and rays/s) of the batched MJX environment at several
      batch sizes; the fast caster (`envs_mjx.render.cast_rays`) against vmapped `mjx.ray` over the same
      rays; the batched (vmapped) programs against a per-environment Python loop of the single-environment
      program. Compile time (first call minus a timed call) is reported apart from run time (mean of timed
      repeats, each ended by block_until_ready).

    python -m experiments.bench env [--batch 1,8,64] [--views 12 --hw 64] [--out bench_env.json]

Other benchmarks (model, train) register themselves in SUBCOMMANDS with (add_arguments, run).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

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


# ----------------------------------------------------------------------------------------- env
def _env_arguments(p: argparse.ArgumentParser):
    p.add_argument("--config", default="tiny", help="config preset whose env section (houses, agent) is used")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. env.agent.solver_iterations=2")
    p.add_argument("--batch", default="1,8,64", help="comma-separated batch sizes")
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--hw", type=int, default=64, help="height = width of every view")
    p.add_argument("--actions", type=int, default=10, help="low-level actions per timed physics call (lax.scan)")
    p.add_argument("--houses", type=int, default=8, help="distinct generated houses, cycled over the batch")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--ref-max-rays", type=int, default=2_000_000,
                   help="skip vmapped mjx.ray where batch * rays exceeds this (its memory grows with rays * geoms)")
    p.add_argument("--loop-max-batch", type=int, default=8, help="largest batch also timed as a Python loop")
    p.add_argument("--out", default="bench_env.json")


def _env_setup(args):
    from envs_mjx import navgraph as ng
    from envs_mjx.env import NavEnv, stack_episodes
    from envs_mjx.scenes import generate_house
    from experiments.configs import get_config

    cfg = get_config(args.config, args.set).env
    cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, num_views=args.views, height=args.hw,
                                                              width=args.hw))
    env = NavEnv(cfg)
    eps = []
    for seed in range(args.houses):
        scene = generate_house(seed, cfg.scene)
        g = ng.build_navgraph(scene, cfg.agent.radius)
        vp = g.viewpoints[g.vp_mask]
        eps.append(env.episode_arrays(scene, (vp[0, 0], vp[0, 1], 0.0), vp[-1], navgraph=g))
    return cfg, env, eps, stack_episodes


def _run_env(args) -> dict:
    from envs_mjx import render
    from envs_mjx.env import FORWARD, TURN_LEFT

    cfg, env, eps, stack_episodes = _env_setup(args)
    batches = [int(b) for b in str(args.batch).split(",") if b]
    n_act = args.actions
    rays_per_env = args.views * args.hw * args.hw
    local = jnp.asarray(render.panorama_rays(cfg.render))
    cam_h = cfg.agent.camera_height

    def rollout(state, actions):
        return jax.lax.scan(lambda s, a: (env.step(s, a), None), state, actions)[0]

    def world_rays(state):
        yaw = state.pose[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        d = jnp.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
        o = jnp.broadcast_to(jnp.stack([state.pose[0], state.pose[1], jnp.float32(cam_h)]), d.shape)
        return o, d

    def fast_cast(state):
        o, d = world_rays(state)
        return render.cast_rays(env.model(state.episode), state.data, o, d, bodyexclude=env.agent_body)

    def ref_cast(state):
        o, d = world_rays(state)
        return render.cast_rays_reference(env.model(state.episode), state.data, o, d, bodyexclude=env.agent_body)

    fns = dict(reset=jax.jit(jax.vmap(env.reset)), rollout=jax.jit(jax.vmap(rollout)),
               observe=jax.jit(jax.vmap(env.observe)), fast=jax.jit(jax.vmap(fast_cast)),
               ref=jax.jit(jax.vmap(ref_cast)))
    single = dict(reset=jax.jit(env.reset), rollout=jax.jit(rollout), observe=jax.jit(env.observe))
    actions1 = jnp.asarray(np.where(np.arange(n_act) % 3 == 2, TURN_LEFT, FORWARD), jnp.int32)

    results = []
    for b in batches:
        ep = stack_episodes([eps[i % len(eps)] for i in range(b)])
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        state = jax.block_until_ready(fns["reset"](keys, ep))
        acts = jnp.tile(actions1[None], (b, 1))
        row = dict(batch=b, rays_per_env=rays_per_env)
        first, run, _ = _timed(fns["rollout"], state, acts, repeats=args.repeats)
        row["physics"] = dict(compile_s=first - run, call_s=run, env_steps_per_s=b * n_act / run)
        first, run, _ = _timed(fns["observe"], state, repeats=args.repeats)
        row["render"] = dict(compile_s=first - run, call_s=run, renders_per_s=b / run, rays_per_s=b * rays_per_env / run)
        first, run, (dist_f, id_f) = _timed(fns["fast"], state, repeats=args.repeats)
        row["caster"] = dict(fast_compile_s=first - run, fast_call_s=run, fast_rays_per_s=b * rays_per_env / run)
        if b * rays_per_env <= args.ref_max_rays:
            first, run, (dist_r, id_r) = _timed(fns["ref"], state, repeats=max(1, args.repeats // 2))
            row["caster"].update(mjx_ray_compile_s=first - run, mjx_ray_call_s=run,
                                 mjx_ray_rays_per_s=b * rays_per_env / run,
                                 speedup_vs_mjx_ray=run / row["caster"]["fast_call_s"],
                                 ids_equal=float(np.mean(np.asarray(id_f) == np.asarray(id_r))),
                                 max_abs_dist_diff=float(np.max(np.abs(np.asarray(dist_f) - np.asarray(dist_r)))))
        if b <= args.loop_max_batch:
            # the same work as a Python loop over environments of the single-environment programs
            per = [jax.tree_util.tree_map(lambda x, i=i: x[i], state) for i in range(b)]
            loop_step = lambda: [single["rollout"](s, actions1) for s in per]
            loop_obs = lambda: [single["observe"](s) for s in per]
            first, run, _ = _timed(loop_step, repeats=args.repeats)
            row["physics"].update(loop_env_steps_per_s=b * n_act / run,
                                  batched_vs_loop=row["physics"]["env_steps_per_s"] / (b * n_act / run))
            first, run, _ = _timed(loop_obs, repeats=args.repeats)
            row["render"].update(loop_renders_per_s=b / run, batched_vs_loop=row["render"]["renders_per_s"] / (b / run))
        results.append(row)
        _print_row(row)
    out = dict(benchmark="env", device=_device(), config=args.config, overrides=args.set, views=args.views, hw=args.hw,
               actions_per_call=n_act, substeps_per_action=cfg.agent.physics_substeps,
               geoms=int(env.mj_model.ngeom), results=results)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.out}")
    return out


_HEADER = (f"{'batch':>5} | {'steps/s':>9} {'loop':>9} {'x':>5} {'compile':>7} | {'renders/s':>9} {'rays/s':>10} "
           f"{'loop':>9} {'x':>5} {'compile':>7} | {'fast rays/s':>11} {'mjx.ray/s':>10} {'speedup':>7}")


def _print_row(row, _printed=[False]):
    if not _printed[0]:
        print(_HEADER)
        print("-" * len(_HEADER))
        _printed[0] = True
    p, r, c = row["physics"], row["render"], row["caster"]
    f = lambda x, w, fmt=".3g": f"{x:>{w}{fmt}}" if x is not None else f"{'-':>{w}}"
    print(f"{row['batch']:>5} | {f(p['env_steps_per_s'], 9)} {f(p.get('loop_env_steps_per_s'), 9)} "
          f"{f(p.get('batched_vs_loop'), 5, '.2f')} {f(p['compile_s'], 7, '.1f')} | {f(r['renders_per_s'], 9)} "
          f"{f(r['rays_per_s'], 10)} {f(r.get('loop_renders_per_s'), 9)} {f(r.get('batched_vs_loop'), 5, '.2f')} "
          f"{f(r['compile_s'], 7, '.1f')} | {f(c['fast_rays_per_s'], 11)} {f(c.get('mjx_ray_rays_per_s'), 10)} "
          f"{f(c.get('speedup_vs_mjx_ray'), 7, '.1f')}", flush=True)


register("env", _env_arguments, _run_env)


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
