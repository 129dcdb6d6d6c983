"""The map-semantics hook (`experiments.map_semantics`): a plug-in encoder changes the targets the dataset build
writes and nothing else, its stored targets are its outputs for each pose's crop and description, and the two
built-in targets (T, V_m) are the hook's built-ins."""
import json

import numpy as np
import pytest

from envs_mjx import dataset as ds
from envs_mjx import targets as T
from experiments import build_dataset as bd
from experiments import map_semantics as MS
from experiments.configs import ConfigError, apply_overrides, get_config

import stand_in_map_encoder as SI

CFG = get_config("tiny")
PLUGIN = "stand_in_map_encoder:histogram_encoder"
SEED = 0


@pytest.fixture(scope="module")
def houses(tmp_path_factory):
    """One tiny house built with the default target and with the stand-in plug-in (build_house: no episodes
    assembly, no text pass)."""
    roots = {}
    for name, cfg in (("default", CFG), ("plugin", apply_overrides(CFG, [f"data.map_target={PLUGIN}"]))):
        root = tmp_path_factory.mktemp(name)
        assert bd.build_house(SEED, cfg, str(root))["ok"]
        roots[name] = root
    return roots


def test_plugin_changes_only_the_map_targets(houses):
    a, b = houses["default"] / "houses", houses["plugin"] / "houses"
    stem = ds.house_stem(SEED)
    assert sorted(p.name for p in b.iterdir()) == sorted([p.name for p in a.iterdir()] + [f"{stem}_map.npz"])
    for p in a.iterdir():
        if p.suffix == ".npz":
            with np.load(p) as za, np.load(b / p.name) as zb:
                assert za.files == zb.files
                for k in za.files:
                    assert za[k].dtype == zb[k].dtype and np.array_equal(za[k], zb[k]), (p.name, k)
        elif p.suffix == ".json":
            assert json.loads(p.read_text()) == json.loads((b / p.name).read_text()), p.name


def test_plugin_targets_are_the_encoders_outputs(houses):
    """Every grid pose's stored plug-in latent is the stand-in of that pose's stored crop labels and description
    (recomputed from the files, so the build's pose bookkeeping is checked too), and load_tables serves them."""
    rec = ds.load_house(houses["plugin"], SEED)
    a = rec.arrays
    assert a["map_latents_target"] == PLUGIN
    lab, tix = a["map_labels"], a["map_text_index"]
    texts = [rec.meta["map_texts"][k] for k in tix.reshape(-1)]
    want = SI.expected(lab.reshape(-1, *lab.shape[3:]), texts, CFG.model.map_latent_dim)
    got = a["map_latents"].reshape(-1, CFG.model.map_latent_dim)
    assert a["map_latents"].dtype == np.float16 and a["map_latents"].shape == a["map_semantic"].shape
    np.testing.assert_array_equal(got, want.astype(np.float16))
    assert np.unique(got, axis=0).shape[0] > 1                      # not constant: the check can tell poses apart
    tab = ds.load_tables(houses["plugin"], [SEED], PLUGIN)
    np.testing.assert_array_equal(np.asarray(tab.latents)[np.asarray(tab.pose_index[0])],
                                  a["map_latents"].astype(np.float32))
    vm = [ds.load_tables(houses[k], [SEED], "semantic_map") for k in ("default", "plugin")]
    np.testing.assert_array_equal(np.asarray(vm[0].latents), np.asarray(vm[1].latents))
    with pytest.raises(ValueError, match="no targets of data.map_target = 'other_mod:enc' stored"):
        ds.load_tables(houses["plugin"], [SEED], "other_mod:enc")


def test_builtins_behind_the_hook(houses):
    """V_m through the hook is the stored map_semantic of the default build at every computed pose, and T through
    the hook is the sentence embedding the text pass stores (make_embedder)."""
    from envs_mjx.navgraph import build_navgraph
    from envs_mjx.scenes import generate_house
    scene = generate_house(SEED, CFG.env.scene)
    nav = build_navgraph(scene, agent_radius=CFG.env.agent.radius, agent_height=CFG.env.agent.height)
    spec = T.target_spec(CFG.model, CFG.data, CFG.env.scene)
    seen = {}
    record = lambda c, t: seen.update(crops=c, texts=t) or np.zeros((len(t), spec.latent_dim), np.float32)
    grid = T.build_pose_grid(scene, spec, CFG.data, navgraph=nav, encoders={"probe": record})
    vm = MS.map_semantics(seen["crops"], seen["texts"], MS.make_encoder(CFG, "semantic_map"))
    stored = ds.load_house(houses["default"], SEED).arrays["map_semantic"]
    # the probe saw the computed poses; each appears in the stored grid with its V_m
    flat = stored.reshape(-1, spec.latent_dim)
    assert {r.tobytes() for r in vm.astype(np.float16)} == {r.tobytes() for r in flat}
    np.testing.assert_array_equal(grid["semantic"], stored)
    enc = MS.make_encoder(CFG, "template_text")
    assert enc.reads == "text"
    some = seen["texts"][:3]
    np.testing.assert_array_equal(MS.map_semantics(None, some, enc), bd.make_embedder(CFG)(some))


def test_bad_plugins_fail_with_one_line():
    with pytest.raises(ConfigError, match="'data.map_target' must be"):
        get_config("tiny", ["data.map_target=a b"])
    with pytest.raises(ValueError, match="data.map_target = 'no_such_module_x:f': cannot import the plug-in"):
        MS.make_encoder(apply_overrides(CFG, ["data.map_target=no_such_module_x:f"]))
    enc = MS.make_encoder(apply_overrides(CFG, ["data.map_target=stand_in_map_encoder:wrong_width"]))
    with pytest.raises(ValueError, match=r"returned shape \(2, 17\).*expected \(2, 16\)"):
        MS.map_semantics(np.zeros((2, 4, 4), np.uint8), ["a", "b"], enc)
