"""The `tiny` dataset builds (atomically, resuming an interrupted build), reads back through the VLN-CE readers,
keeps unseen houses out of training, and its stored targets load into the jitted lookups."""
import dataclasses
import json
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import dataset as ds
from envs_mjx import episodes as E
from envs_mjx import episodes_io as eio
from envs_mjx import scenes
from envs_mjx import targets as T
from experiments import build_dataset as bd
from experiments.configs import get_config

CFG = get_config("tiny")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Build tiny once, interrupted after the houses, then resumed without regenerating any house."""
    root = tmp_path_factory.mktemp("data")
    with pytest.MonkeyPatch.context() as mp:
        def boom(*a, **k):
            raise RuntimeError("interrupted")
        mp.setattr(bd, "assemble_episodes", boom)
        with pytest.raises(RuntimeError, match="interrupted"):
            bd.build(CFG, root, workers=1, progress=False)
    final = root / CFG.name
    work = root / f".{CFG.name}.build-{bd.config_hash(CFG)[:16]}"
    assert not final.exists() and work.is_dir()
    n_houses = len(list((work / "houses").glob("??????.json")))
    assert n_houses >= 5
    with pytest.MonkeyPatch.context() as mp:
        def no_regen(*a, **k):
            raise AssertionError("a finished house was generated again")
        mp.setattr(scenes, "generate_house", no_regen)
        out = bd.build(CFG, root, workers=1, progress=False)
    assert out == final and not work.exists()
    return final


def test_files_read_back_and_splits_are_disjoint(built):
    m = ds.load_manifest(built)
    train = set(m["houses"]["train"])
    unseen = set(m["houses"]["val_unseen"]) | set(m["houses"]["test_unseen"])
    assert len(train) == CFG.data.train_houses and not train & unseen
    assert len(m["houses"]["val_unseen"]) == CFG.data.val_unseen_houses
    for fam in E.FAMILIES:
        vocabs, pairs = [], {}
        for split in E.SPLITS:
            eps, vocab, gt = ds.load_split(built, fam, split)
            assert eps, (fam, split)
            vocabs.append(vocab["word_list"])
            scene_ids = {e.scene_id for e in eps}
            assert all((built / sid).is_file() and sid.endswith(".glb") for sid in scene_ids)   # y-up meshes
            if split in ("train", "val_seen"):
                assert scene_ids <= train
            else:
                assert scene_ids <= set(m["houses"][split]) and not scene_ids & train
            assert set(gt) == {str(e.episode_id) for e in eps} and all(type(e.episode_id) is int for e in eps)
            pairs[split] = {(e.scene_id, *sorted(map(tuple, (e.reference_path[0], e.reference_path[-1])))) for e in eps}
            for e in eps:
                words = [vocab["itos"][t] for t in e.instruction_tokens if t != eio.PAD_INDEX]
                # VLN-CE's instruction_tokens keep the first VLNCE_TOKEN_LEN words (long RxR descriptions are cut)
                assert words == eio.split_words(e.instruction_text)[:eio.VLNCE_TOKEN_LEN]
                sx, sy, _ = eio.habitat_to_world(e.start_position)
                np.testing.assert_allclose(eio.habitat_to_world(gt[str(e.episode_id)]["locations"][0])[:2], (sx, sy),
                                           atol=1e-5)
                assert gt[str(e.episode_id)]["actions"][-1] == eio.ACTION_STOP
                if fam == "SynREVERIE":
                    assert e.extra["target_class"] and e.extra["success_viewpoints"]
                    assert e.extra["info"]["reference_viewpoints"][-1] in e.extra["success_viewpoints"]
        assert all(v == vocabs[0] for v in vocabs)          # one vocabulary per family
        if fam != "SynREVERIE":                              # REVERIE val_seen: new targets (paths may repeat)
            assert not pairs["train"] & pairs["val_seen"]
        st = m["stats"][fam]["splits"]["train"]
        eps, _, _ = ds.load_split(built, fam, "train")
        assert st["episodes"] == len(eps)
        assert abs(st["words_mean"] - np.mean([len(e.instruction_text.split()) for e in eps])) < 1e-9
    r2r = m["stats"]["SynR2R-CE"]["splits"]["train"]
    assert 5 <= r2r["viewpoints_min"] and r2r["viewpoints_max"] <= 7 and 5.0 <= r2r["geodesic_mean"] <= 15.0


def test_second_build_is_a_no_op(built):
    before = (built / ds.MANIFEST).stat().st_mtime_ns
    assert bd.build(CFG, built.parent, workers=1, progress=False) == built
    assert (built / ds.MANIFEST).stat().st_mtime_ns == before


def test_a_second_builder_of_the_folder_waits_for_the_first(built):
    """Two builders of one folder (two test workers or trainers on one fresh data root): the second waits on the
    first's lock, then finds the folder up to date; here the test holds the lock of the built folder."""
    done = threading.Event()

    def second():
        bd.build(CFG, built.parent, workers=1, progress=False)
        done.set()

    with bd.build_lock(built.parent):
        t = threading.Thread(target=second, daemon=True)
        t.start()
        assert not done.wait(1.0), "the second build did not wait for the lock"
    assert done.wait(60), "the second build did not go on once the lock was free"
    t.join()


def test_a_manifest_from_before_a_later_field_has_its_earlier_value(built, tmp_path):
    """A dataset whose manifest predates data.min_goals_per_start (the key absent) was built as value 1 builds:
    it has the settings of a config with 1 and differs from one with 2 (configs.LATER_FIELDS)."""
    import shutil
    from experiments.configs import to_dict
    old = tmp_path / "old"
    shutil.copytree(built, old)
    m = json.loads((old / ds.MANIFEST).read_text())
    del m["config"]["data"]["min_goals_per_start"]
    (old / ds.MANIFEST).write_text(json.dumps(m))
    assert bd.dataset_differences(old, to_dict(CFG), compare=None) == []
    strict = dataclasses.replace(CFG, data=dataclasses.replace(CFG.data, min_goals_per_start=2))
    assert bd.dataset_differences(old, to_dict(strict), compare=None) == [
        "data.min_goals_per_start: dataset=1, expected=2"]


def test_config_hash_tracks_data_sections():
    h = bd.config_hash(CFG)
    assert bd.config_hash(dataclasses.replace(CFG, optim=dataclasses.replace(CFG.optim, lr=1.0))) == h
    assert bd.config_hash(dataclasses.replace(CFG, data=dataclasses.replace(CFG.data, r2r_paths_train=7))) != h
    assert bd.config_hash(dataclasses.replace(CFG, model=dataclasses.replace(CFG.model, bev_size=11))) != h
    # training seeds share the data; the episode seed is the data's own
    assert bd.config_hash(dataclasses.replace(CFG, seed=CFG.seed + 1)) == h
    assert bd.config_hash(dataclasses.replace(CFG, data=dataclasses.replace(CFG.data, episode_seed=1))) != h


def test_stored_targets_load_and_look_up(built):
    m = ds.load_manifest(built)
    seeds = m["house_seeds"]["train"] + m["house_seeds"]["val_unseen"]
    tables = ds.load_tables(built, seeds, "template_text", max_objects=CFG.env.scene.max_objects)
    eps, _, _ = ds.load_split(built, "SynR2R-CE", "train")
    rows = {E.house_id(s): k for k, s in enumerate(seeds)}
    arr = ds.episode_arrays(eps[:4], rows, max_path=8, max_viewpoints=CFG.env.scene.max_viewpoints)
    spec = T.target_spec(CFG.model, CFG.data, CFG.env.scene)
    out = jax.jit(lambda t, h, p: T.batch_targets(t, h, p, spec))(tables, jnp.asarray(arr["house"]),
                                                                   jnp.asarray(arr["start"]))
    assert out["map_latent"].shape == (4, CFG.model.map_latent_dim)
    assert out["wp_heatmap"].shape == (4, spec.heatmap_size, spec.heatmap_size)
    # the stored latent of a pose is the embedding of that pose's stored description
    rec = ds.load_house(built, seeds[arr["house"][0]])
    x, y, yaw = arr["start"][0]
    g = np.rint((np.array([x, y]) - rec.arrays["pose_origin"]) / spec.pose_spacing).astype(int)
    ny, nx = rec.arrays["pose_shape"]
    a = int(np.rint(yaw / (2 * math.pi / spec.pose_headings))) % spec.pose_headings
    u = rec.arrays["map_text_index"][min(max(g[1], 0), ny - 1), min(max(g[0], 0), nx - 1), a]
    want = bd.make_embedder(CFG)([rec.meta["map_texts"][u]])[0]
    np.testing.assert_allclose(np.asarray(out["map_latent"][0]), want, atol=2e-3)     # stored as float16
    assert abs(np.linalg.norm(want) - 1) < 1e-5
    # the reference path starts at the start pose and ends at the goal
    np.testing.assert_allclose(arr["ref_path"][:, 0], arr["start"][:, :2], atol=1e-5)
    last = arr["ref_mask"].sum(1) - 1
    np.testing.assert_allclose(arr["ref_path"][np.arange(4), last], arr["goal"], atol=1e-5)
    sem = ds.load_tables(built, [seeds[arr["house"][0]]], "semantic_map")
    assert sem.latents.shape == (rec.arrays["map_semantic"][..., 0].size, CFG.model.map_latent_dim)


def test_reverie_arrays_and_pictures(built):
    m = ds.load_manifest(built)
    seeds = m["house_seeds"]["val_unseen"]
    eps, _, _ = ds.load_split(built, "SynREVERIE", "val_unseen")
    arr = ds.episode_arrays(eps, {E.house_id(s): k for k, s in enumerate(seeds)}, max_path=8,
                            max_viewpoints=CFG.env.scene.max_viewpoints)
    for k, e in enumerate(eps):
        assert arr["target_object"][k] == e.extra["target_object_id"]
        assert arr["success_vps"][k, e.extra["info"]["reference_viewpoints"][-1]]
    import cv2
    for fam in E.FAMILIES:
        img = cv2.imread(str(built / "pictures" / f"{fam}.png"))
        assert img is not None and img.shape[0] > 200 and img.shape[1] >= 560
        assert m["examples"][fam]["instruction"]
    assert json.loads((built / ds.MANIFEST).read_text())["config_hash"] == bd.config_hash(CFG)


def test_goals_per_start_and_the_shared_start_count(built):
    """The R2R and RxR splits have CFG.data.*_goals_per_start goals per start (at most; R2R train: most starts,
    the others where a house had no further goal data.goal_separation away), and the manifest's count of episodes
    sharing their start with another goal, and its bound on a language-blind policy (per start, the episodes of its
    most frequent goal), equal counts made here from the episode files' raw JSON."""
    import gzip
    m = ds.load_manifest(built)
    k = {"SynR2R-CE": CFG.data.r2r_goals_per_start, "SynRxR-CE": CFG.data.rxr_goals_per_start}
    assert k["SynR2R-CE"] >= 2
    for fam in k:
        for split in E.SPLITS:
            path = ds.episode_paths(built, fam, split)[0]
            with gzip.open(path, "rt") as f:
                raw = json.load(f)["episodes"]
            goals, per_goal = {}, {}
            for e in raw:
                start = (e["scene_id"], tuple(np.round(e["start_position"], 3)))
                goal = tuple(np.round(e["goals"][0]["position"], 3))
                goals.setdefault(start, set()).add(goal)
                per_goal[start + goal] = per_goal.get(start + goal, 0) + 1
            sizes = [len(g) for g in goals.values()]
            shared = sum(len(goals[(e["scene_id"], tuple(np.round(e["start_position"], 3)))]) > 1 for e in raw)
            blind = sum(max(per_goal[s + g] for g in gs) for s, gs in goals.items())
            st = m["stats"][fam]["splits"][split]
            assert (st["shared_start_episodes"], st["starts"]) == (shared, len(goals)), (fam, split)
            assert st["blind_reachable_episodes"] == blind and len(goals) <= blind <= len(raw), (fam, split)
            assert (blind < len(raw)) == (shared > 0), (fam, split)
            assert max(sizes) <= k[fam]
            if fam == "SynR2R-CE" and split == "train":
                assert 2 * sizes.count(k[fam]) >= len(sizes) and shared >= len(raw) // 2
    # the report states the bound only where it holds: goals of a start at least twice the success radius apart
    sep = CFG.data.goal_separation
    assert "language-blind" not in bd.summary_table(m, CFG.env.success_distance)
    sp = m["stats"]["SynR2R-CE"]["splits"]["train"]
    assert (f"train {100 * sp['blind_reachable_episodes'] / sp['episodes']:.1f} %"
            in bd.summary_table(m, sep / 2).split("language-blind policy succeeds on at most ")[1])


def test_dataset_slot_limits_cover_every_house(built):
    """env.render.slots = 'dataset' (tiny's) resolves to the furthest slot of each type any house of the dataset,
    every split, uses (recomputed here from the generator's scenes), and 'all' leaves the env config alone."""
    from envs_mjx.scene_types import slot_usage
    from experiments.train_data import env_config
    root = built
    seeds = sorted({int(s) for v in ds.load_manifest(root)["house_seeds"].values() for s in v})
    want = np.max([slot_usage(h.geom_type, h.geom_mask) for h in (scenes.generate_house(s, CFG.env.scene)
                                                                  for s in seeds)], 0)
    assert CFG.env.render.slots == "dataset"
    got = env_config(CFG, root).render.slot_limits
    assert got == tuple(want.tolist()) and sum(got) < sum(CFG.env.scene.__dict__[k] for k in
                                                          ("max_boxes", "max_spheres", "max_capsules", "max_ellipsoids"))
    everything = get_config("tiny", ["env.render.slots=all"])
    assert env_config(everything, root) is everything.env
    explicit = get_config("tiny", ["env.render.slot_limits=(100,12,12,12)"])
    assert env_config(explicit, root).render.slot_limits == (100, 12, 12, 12)
