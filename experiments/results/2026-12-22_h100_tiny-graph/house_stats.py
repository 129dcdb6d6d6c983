"""Room counts and how close the goals of one house's SynR2R paths lie to each other, for a preset with overrides:
    python experiments/results/2026-12-22_h100_tiny-graph/house_stats.py [KEY=VALUE ...]
(tiny-graph's houses: none; run 3's: the env.scene overrides in NOTES.md). Houses of seeds 0-15, 16 paths each
drawn by the dataset's own sampler; "other goal within 3 m" is over ordered pairs of distinct paths of one house,
by the navigation graph's geodesic between their goal viewpoints."""
import sys

import numpy as np

import envs_mjx.episodes as E
from envs_mjx.navgraph import build_navgraph
from envs_mjx.scenes import generate_house
from experiments.configs import get_config

cfg = get_config("tiny-graph", sys.argv[1:])
close, rooms, geo = [], [], []
for seed in range(16):
    try:
        scene = generate_house(seed, cfg.env.scene)
        nav = build_navgraph(scene, agent_radius=cfg.env.agent.radius, agent_height=cfg.env.agent.height)
    except Exception as e:                   # the dataset build skips such seeds too
        print(f"seed {seed} skipped: {type(e).__name__}")
        continue
    ctx = E.house_context(scene, nav, cfg.env.agent.camera_height)
    paths = E.sample_r2r(ctx, cfg.data, np.random.default_rng(seed), 16, set())
    rooms.append(len(scene.rooms))
    for i, p in enumerate(paths):
        geo.append(nav.vp_geodesic[p.path[0], p.path[-1]])
        close += [nav.vp_geodesic[p.path[-1], q.path[-1]] <= 3.0 for j, q in enumerate(paths) if j != i]
print(f"houses {len(rooms)}, rooms per house {np.mean(rooms):.1f}, start-goal geodesic mean {np.mean(geo):.2f} m, "
      f"P(another path's goal within 3 m) {np.mean(close):.3f}")
