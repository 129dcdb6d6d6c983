"""Houses for the data tests (imported by test modules; pytest puts tests/ on sys.path)."""
from envs_mjx.navgraph import build_navgraph
from envs_mjx.scenes import generate_house


def navigable_houses(cfg, n: int, max_seed: int | None = 40) -> list:
    """[(scene, navgraph)] of the first n seeds (below max_seed; None: no bound) whose generated house admits a
    navigation graph; seeds whose graph cannot be built (ValueError, IndexError) are skipped, as the dataset
    builder skips them."""
    out, seed = [], 0
    while len(out) < n and (max_seed is None or seed < max_seed):
        scene = generate_house(seed, cfg.env.scene)
        seed += 1
        try:
            out.append((scene, build_navgraph(scene, agent_radius=cfg.env.agent.radius)))
        except (ValueError, IndexError):
            continue
    return out
