"""How the data of r36_sep3_goalword_300it was made: a copy of a tiny-graph dataset whose SynR2R-CE instructions
are all replaced by "Go to the ROOM." (the type of the room holding the goal). The argument is the dataset's own
folder (the one holding episodes/ and houses/: DATA/tiny-graph for the preset's settings, DATA/tiny-graph-data-HASH
for others, as experiments.build_dataset.dataset_dir names it):
    cp -r DATA COPY && python make_goal_word_data.py COPY/tiny-graph
    python -m experiments.train --config tiny-graph --out RUN --set train.data_root=COPY
"""
import gzip, json, os, sys
from envs_mjx import dataset as ds, episodes_io as eio
from envs_mjx import instructions as ins
from experiments.configs import get_config
root = sys.argv[1]
cfg = get_config("tiny-graph")
cache = {}
for split in ("train", "val_unseen", "val_seen", "test_unseen"):
    p = f"{root}/episodes/SynR2R-CE/{split}.json.gz"
    d = json.load(gzip.open(p, "rt"))
    n = 0
    for e in d["episodes"]:
        seed = e["info"]["house_seed"]
        if seed not in cache:
            cache[seed] = ds.house_scene(ds.load_house(root, seed), cfg.env.scene)
        sc = cache[seed]
        xy = eio.habitat_to_world(e["goals"][0]["position"])[:2]
        r = ins.room_at(sc, xy)
        kind = sc.rooms[r].kind if r >= 0 else "room"
        e["instruction"]["instruction_text"] = f"Go to the {kind}."
        n += 1
    with gzip.open(p + ".tmp", "wt") as f:       # the copy's file is replaced only once the new one is whole
        json.dump(d, f)
    os.replace(p + ".tmp", p)
    print(split, n, d["episodes"][0]["instruction"]["instruction_text"])
