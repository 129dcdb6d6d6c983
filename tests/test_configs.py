"""Config presets and the `--set key=value` override mechanism (experiments.configs)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Literal, Optional

import pytest

from experiments.configs import (Config, ConfigError, apply_overrides, derive, from_dict, get_config, list_configs,
                                 to_dict, valid_keys)
from p3nav_jax.config import ModelConfig, OptimConfig


# A small schema with the field types no preset uses yet (tuples, Optional), nested one level.
@dataclass(frozen=True)
class _Inner:
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[float, str] = (0.5, "a")
    limit: Optional[int] = None
    mode: Literal["fast", "slow"] = "fast"


@dataclass(frozen=True)
class _Outer:
    name: str = "x"
    flag: bool = False
    inner: _Inner = field(default_factory=_Inner)


def test_presets_load():
    assert {"tiny", "paper"} <= set(list_configs())
    tiny, paper = get_config("tiny"), get_config("paper")
    assert isinstance(tiny, Config) and isinstance(paper, Config)
    assert (tiny.name, paper.name) == ("tiny", "paper")
    assert paper.model == ModelConfig(compute_dtype="bfloat16") and paper.optim == OptimConfig()
    assert tiny.model.d_model < paper.model.d_model
    with pytest.raises(ConfigError, match="tiny"):  # unknown preset lists the available ones
        get_config("tinny")


def test_tiny_graph_is_tiny_on_the_navigation_graph():
    """tiny-graph (make train): tiny's model, the planner trained and evaluated on the navigation graph, no
    pretraining; its evaluation labels the family SynR2R (discrete), never SynR2R-CE."""
    from experiments import train as T
    tiny, g = get_config("tiny"), get_config("tiny-graph")
    assert g.model == tiny.model and g.env.scene == tiny.env.scene and g.env.render == tiny.env.render
    assert (g.env.mode, g.env.candidates, g.eval.discrete, g.train.pretrain_iters) == ("discrete", "graph", "all", 0)
    assert g.data.train_houses > tiny.data.train_houses and g.train.finetune_iters > tiny.train.finetune_iters
    assert "evaluated on SynR2R val_unseen in discrete mode" in T.table_legend(g, ("model",), ("true",))


def test_small_graph_lets_only_the_instruction_tell_goals_apart():
    """small-graph (issue 40's GPU preset): tiny-graph's perception, evaluation and schedule, a wider planner, and
    data whose starts each lead to several goals with disjoint success regions (goals of a start at least twice the
    success radius apart along the floor, and no start with fewer), so a language-blind walker reaches at most one
    goal of a start: at most a third of any split."""
    g, s = get_config("tiny-graph"), get_config("small-graph")
    assert (s.env.mode, s.env.candidates, s.eval.discrete, s.train.pretrain_iters) == ("discrete", "graph", "all", 0)
    assert s.data.r2r_goals_per_start >= 3 and s.data.goal_separation >= 2 * s.env.success_distance
    assert s.data.min_goals_per_start == s.data.r2r_goals_per_start == s.data.rxr_goals_per_start
    counts = (s.data.r2r_paths_train, s.data.r2r_paths_val_seen, s.data.r2r_paths_unseen)
    assert all(n % s.data.r2r_goals_per_start == 0 for n in counts)      # no group cut short by a path count
    assert s.env.scene.min_rooms > g.env.scene.max_rooms and s.model.d_model == 4 * g.model.d_model
    perception = ("backbone_widths", "bev_size", "depth_bins", "num_object_queries", "num_scene_queries")
    assert all(getattr(s.model, f) == getattr(g.model, f) for f in perception)
    assert "text" in s.train.finetune_modules and s.train.goal_dist_weight > 0


def test_tiny_lm_is_tiny_with_the_pretrained_text_encoder():
    """tiny-lm: tiny's every field but the instruction encoder, MiniLM's (its parameter tree is the packaged
    MiniLM's, projected to d_model by the planner's text projection)."""
    import jax
    from p3nav_jax import model, text
    tiny, lm = get_config("tiny"), get_config("tiny-lm")
    assert dataclasses.replace(lm, name="tiny", model=tiny.model) == tiny
    text_fields = {f for f in ModelConfig.__dataclass_fields__ if f.startswith("text_")}
    assert {f for f in text_fields if getattr(lm.model, f) != getattr(tiny.model, f)} == text_fields
    assert dataclasses.replace(lm.model, **{f: getattr(tiny.model, f) for f in text_fields}) == tiny.model
    shapes = model.param_shapes(lm.model)
    minilm, _ = text.load_pretrained()
    assert jax.tree_util.tree_structure(shapes["text"]) == jax.tree_util.tree_structure(minilm)
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda s, a: s.shape == a.shape, shapes["text"],
                                                                minilm)))
    assert shapes["planner"]["text_proj"]["dense"]["w"].shape == (384, lm.model.d_model)


def test_overrides_parse_to_field_types():
    cfg = get_config("tiny", ["model.d_model=48", "optim.lr=3e-4", "optim.schedule=linear", "seed=7",
                              "env.mode=discrete", "name=run1", "model.bev_cell=0.25"])
    assert cfg.model.d_model == 48 and type(cfg.model.d_model) is int
    assert cfg.optim.lr == 3e-4 and type(cfg.optim.lr) is float
    assert cfg.optim.schedule == "linear" and cfg.env.mode == "discrete"
    assert cfg.seed == 7 and cfg.name == "run1" and cfg.model.bev_cell == 0.25
    # untouched fields keep the preset's values
    assert cfg.model.n_heads == get_config("tiny").model.n_heads
    # an int written for a float field is a float
    assert type(get_config("tiny", ["optim.lr=1"]).optim.lr) is float


@pytest.mark.parametrize("text, expected", [("true", True), ("False", False), ("1", True), ("0", False),
                                            ("yes", True), ("off", False)])
def test_bool_override(text, expected):
    cfg = apply_overrides(_Outer(), [f"flag={text}"])
    assert cfg.flag is expected


def test_tuple_optional_literal_overrides():
    cfg = apply_overrides(_Outer(), ["inner.sizes=3,4,5", "inner.pair=(2.5, b)", "inner.limit=9",
                                     "inner.mode=slow"])
    assert cfg.inner.sizes == (3, 4, 5) and all(type(v) is int for v in cfg.inner.sizes)
    assert cfg.inner.pair == (2.5, "b") and type(cfg.inner.pair[0]) is float
    assert cfg.inner.limit == 9 and cfg.inner.mode == "slow"
    assert apply_overrides(cfg, ["inner.limit=none"]).inner.limit is None
    assert apply_overrides(cfg, ["inner.sizes=()"]).inner.sizes == ()
    with pytest.raises(ConfigError, match="inner.pair"):  # fixed-length tuple of the wrong length
        apply_overrides(cfg, ["inner.pair=1,a,b"])
    with pytest.raises(ConfigError, match="inner.sizes"):
        apply_overrides(cfg, ["inner.sizes=1,x"])


def test_unknown_key_lists_valid_keys():
    cfg = get_config("tiny")
    with pytest.raises(ConfigError) as e:
        apply_overrides(cfg, ["model.d_modle=3"])
    msg = str(e.value)
    assert "model.d_modle" in msg
    for key in ("model.d_model", "optim.lr", "env.render.height", "seed"):
        assert key in msg
    assert set(valid_keys(cfg)) >= {"model.d_model", "optim.lr", "env.scene.max_rooms", "seed", "name"}
    with pytest.raises(ConfigError, match="nosuch"):
        apply_overrides(cfg, ["nosuch=1"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(cfg, ["model.d_model"])


@pytest.mark.parametrize("item, key, type_name", [
    ("model.d_model=abc", "model.d_model", "int"),
    ("model.d_model=1.5", "model.d_model", "int"),
    ("optim.lr=fast", "optim.lr", "float"),
    ("seed=true", "seed", "int"),
])
def test_bad_value_names_key_and_type(item, key, type_name):
    with pytest.raises(ConfigError) as e:
        get_config("tiny", [item])
    assert repr(key) in str(e.value) and type_name in str(e.value)


def test_bad_bool_and_literal_values():
    with pytest.raises(ConfigError, match=r"'flag'.*bool"):
        apply_overrides(_Outer(), ["flag=maybe"])
    with pytest.raises(ConfigError) as e:
        get_config("tiny", ["optim.schedule=exponential"])
    assert "optim.schedule" in str(e.value) and "cosine" in str(e.value)  # lists the allowed values


def test_section_used_as_leaf_and_leaf_as_section():
    with pytest.raises(ConfigError, match="section"):
        get_config("tiny", ["model=3"])
    with pytest.raises(ConfigError, match="section"):
        get_config("tiny", ["env.render=16"])
    with pytest.raises(ConfigError, match="leaf"):
        get_config("tiny", ["seed.value=3"])


def test_to_dict_from_dict_round_trip():
    for cfg in (get_config("tiny"), get_config("paper", ["model.bev_size=11", "optim.schedule=constant"])):
        d = to_dict(cfg)
        assert d["model"]["d_model"] == cfg.model.d_model and isinstance(d["env"]["render"], dict)
        assert from_dict(Config, d) == cfg
        assert from_dict(Config, json.loads(json.dumps(d))) == cfg
    outer = apply_overrides(_Outer(), ["inner.sizes=7,8", "inner.pair=1.5,z"])
    plain = json.loads(json.dumps(to_dict(outer)))
    assert to_dict(outer) == plain  # to_dict is already JSON-shaped (tuples as lists)
    back = from_dict(_Outer, plain)
    assert back == outer and isinstance(back.inner.sizes, tuple) and isinstance(back.inner.pair, tuple)


def test_from_dict_rejects_unknown_and_missing_keys():
    d = to_dict(get_config("tiny"))
    d["model"]["d_modle"] = 3
    with pytest.raises(ConfigError, match="d_modle"):
        from_dict(Config, d)
    d = to_dict(get_config("tiny"))
    del d["optim"]["lr"]
    with pytest.raises(ConfigError, match="lr"):
        from_dict(Config, d)
    # opting in to defaults for missing keys (e.g. reading a config written before a field existed)
    assert from_dict(Config, d, allow_missing=True).optim.lr == OptimConfig().lr


def test_configs_are_frozen():
    cfg = get_config("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.d_model = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.env.render.height = 1
    # overrides return new objects and leave the original alone
    changed = apply_overrides(cfg, ["model.d_model=64"])
    assert changed.model.d_model == 64 and cfg.model.d_model == get_config("tiny").model.d_model


def test_derive_changes_only_named_fields():
    base = get_config("paper")
    ab = derive(base, "paper_bev11", model=dict(bev_size=11))
    assert ab.name == "paper_bev11" and ab.model.bev_size == 11
    assert dataclasses.replace(ab, name="paper", model=base.model) == base
