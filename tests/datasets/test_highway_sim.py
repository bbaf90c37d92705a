import hashlib
import os

import pytest
import torch
from torch_geometric.loader import DataLoader

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.datasets import highway_sim as hs
from pyg_gorela.sim import HighwayMapConfig

SMALL = dict(warmup_seconds=8.0, scenes_per_map=2, log=False)


@pytest.fixture(scope="module")
def splits(tmp_path_factory):
    root = tmp_path_factory.mktemp("hs")
    return root, HighwaySim.splits(str(root), train=6, val=2, **SMALL)


def _digest(ds):
    return [
        hashlib.sha256(open(os.path.join(ds.processed_dir, f), "rb").read()).hexdigest()
        for f in ds.processed_file_names
        if f.endswith(".pt")
    ]


def test_schema_and_loader(splits):
    _, (train, val) = splits
    assert len(train) == 6 and len(val) == 2
    d = train[0]
    assert d["agent"].x.shape[1] == 5 and d["agent"].y.shape[1] == 12
    assert d["agent"].predict.all()
    assert d["agent"].supervise.float().mean() > 0.9
    assert d["lane"].pose.dtype == torch.float32 and d["lane"].length.mean() == pytest.approx(10.0, abs=1.5)
    for name in ("successor_1", "predecessor_1", "left", "right"):
        assert d["lane", name, "lane"].edge_index.shape[1] > 0
    batch = next(iter(DataLoader(train, batch_size=3, shuffle=True)))
    assert batch.num_graphs == 3
    assert batch["agent"].x.shape[0] == batch["agent"].num_nodes
    stats = train.stats
    assert len(stats) == 6 and all(s["num_agents"] == train[i]["agent"].num_nodes for i, s in enumerate(stats))


def test_splits_never_share_a_map(splits):
    _, (train, val) = splits
    a, b = {int(x) for x in train.seeds[:, 0]}, {int(x) for x in val.seeds[:, 0]}
    assert not a & b
    lane_a = {round(float(train[i]["lane"].pose[:, 2].sum()), 3) for i in range(len(train))}
    lane_b = {round(float(val[i]["lane"].pose[:, 2].sum()), 3) for i in range(len(val))}
    assert not lane_a & lane_b


def test_deterministic_and_cached(splits, tmp_path, monkeypatch):
    root, (train, _) = splits
    # a different root and a different batching of maps give byte-identical files
    again = HighwaySim(str(tmp_path), "train", num_scenes=6, maps_per_batch=1, **SMALL)
    assert _digest(again) == _digest(train)
    assert torch.equal(again[3]["agent"].y, train[3]["agent"].y)
    # another seed: other scenes
    other = HighwaySim(str(tmp_path), "train", num_scenes=2, seed=1, **SMALL)
    assert other.processed_dir != again.processed_dir
    assert not torch.equal(other[0]["lane"].pose[:3], again[0]["lane"].pose[:3])
    # present on disk: never regenerated
    monkeypatch.setattr(hs, "_generate_batch", lambda job: (_ for _ in ()).throw(AssertionError("regenerated")))
    HighwaySim(str(root), "train", num_scenes=6, **SMALL)


def test_default_workers_and_batches(tmp_path):
    ds = HighwaySim(str(tmp_path), "train", num_scenes=4, **SMALL)
    assert ds.num_workers == 0 and ds.maps_per_batch == ds.num_maps == 2
    # generating in this process leaves the caller's torch thread count alone
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        HighwaySim(str(tmp_path), "train", num_scenes=2, seed=5, **SMALL)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


def test_transform_does_not_touch_the_cache(splits):
    _, (train, _) = splits
    d = train[1]
    d["agent"].extra = torch.zeros(1)
    d.scenario_id = "changed"
    assert "extra" not in train[1]["agent"] and train[1].scenario_id != "changed"


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(num_scenes=-1), "num_scenes"),
        (dict(num_scenes=0), "num_scenes"),
        (dict(split="dev"), "split"),
        (dict(history_seconds=3.0, warmup_seconds=2.0), "history_seconds"),
        (dict(future_dt=0.33), "future_dt"),
        (dict(map_config=HighwayMapConfig(num_lanes=(0, 0))), "num_lanes"),
        (dict(lane_spacing=0.0), "lane_spacing"),
        (dict(scenes_per_map=0), "scenes_per_map"),
        (dict(seed=-3), "seed"),
    ],
)
def test_bad_input(tmp_path, kwargs, name):
    with pytest.raises(ValueError, match=name):
        HighwaySim(str(tmp_path), **{**dict(num_scenes=2, log=False), **kwargs})
    assert not os.path.exists(os.path.join(tmp_path, "processed"))
