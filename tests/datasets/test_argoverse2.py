"""Argoverse 2 reader and dataset on the real scenario (skipped when it is absent)."""

import json
import os
import os.path as osp
import sys

import numpy as np
import pytest
import torch
from torch_geometric.loader import DataLoader

from pyg_gorela.data import LANE_FEATURE_NAMES, LANE_RELATIONS, build_lane_graph, build_scene_graph
from pyg_gorela.datasets import Argoverse2
from pyg_gorela.datasets.argoverse2 import (
    ScenarioReadError,
    build_av2_scene,
    parse_av2_map,
    read_av2_map,
    read_av2_scenario,
    read_av2_tracks,
    scenario_paths,
)

pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow (the av2 extra) is needed to read AV2")


@pytest.fixture
def scenario(av2_scenario_dir):
    return read_av2_scenario(av2_scenario_dir)


def test_read_tracks(av2_scenario_dir, scenario):
    m, tracks, info = scenario
    tracks.validate()
    parquet, _ = scenario_paths(av2_scenario_dir)
    table = pq.read_table(parquet).to_pydict()
    ids = list(dict.fromkeys(table["track_id"]))
    assert tracks.track_ids == ids and info["scenario_id"] == osp.basename(av2_scenario_dir)
    assert tracks.num_history == 50 and tracks.future_position.shape == (len(ids), 60, 2)
    # every row lands at its (track, timestep)
    rows = np.random.default_rng(0).choice(len(table["track_id"]), 50, replace=False)
    for r in rows:
        a, t = ids.index(table["track_id"][r]), table["timestep"][r]
        pos = tracks.history_position[a, t] if t < 50 else tracks.future_position[a, t - 50]
        assert pos.tolist() == [table["position_x"][r], table["position_y"][r]]
        assert tracks.history_observed[a, t] if t < 50 else tracks.future_valid[a, t - 50]
        if t < 50:
            assert tracks.history_yaw[a, t] == table["heading"][r]
    n_rows = tracks.history_observed.sum() + tracks.future_valid.sum()
    assert n_rows == len(table["track_id"])
    cat = {tid: c for tid, c in zip(table["track_id"], table["object_category"])}
    assert tracks.predict.tolist() == [cat[t] in (2, 3) for t in ids]
    assert [tracks.track_ids[i] for i in np.flatnonzero(tracks.focal)] == [info["focal_track_id"]]
    assert (tracks.size > 0).all()


def test_read_map(scenario, av2_scenario_dir):
    m, _, _ = scenario
    m.validate()  # dangling references to lanes outside the crop were dropped
    _, map_json = scenario_paths(av2_scenario_dir)
    raw = json.load(open(map_json))
    assert len(m.lanes) == len(raw["lane_segments"]) and len(m.crosswalks) == len(raw["pedestrian_crossings"])
    seg = raw["lane_segments"][str(m.lanes[0].id)]
    assert m.lanes[0].left_mark == seg["left_lane_mark_type"] and m.lanes[0].lane_type == seg["lane_type"]
    assert all(len(c.polygon) == 4 for c in m.crosswalks)


def test_map_without_centerline(av2_scenario_dir):
    _, map_json = scenario_paths(av2_scenario_dir)
    raw = json.load(open(map_json))
    shipped, _ = parse_av2_map(raw)
    for seg in raw["lane_segments"].values():
        del seg["centerline"]
    derived, _ = parse_av2_map(raw)
    for a, b in zip(shipped.lanes, derived.lanes):
        assert len(b.centerline) == 10
        # the derived line runs midway between the boundaries, close to AV2's own centerline
        ends_a, ends_b = a.centerline[[0, -1]], b.centerline[[0, -1]]
        assert np.abs(ends_a - ends_b).max() < 0.5
    g = build_lane_graph(derived)
    assert all(g["lane", r, "lane"].num_edges > 0 for r in LANE_RELATIONS)


def test_lane_graph_of_real_map(scenario):
    m, _, _ = scenario
    g = build_lane_graph(m)
    lane = g["lane"]
    n_lane = int((~lane.is_crosswalk).sum())
    assert n_lane == sum(max(1, round(l.length / 3.0)) for l in m.lanes)
    # spacing: about 3 m for every lane at least 3 m long
    for e, l in enumerate(m.lanes):
        seg = lane.length[lane.entity == e]
        if l.length >= 3.0:
            assert 2.0 <= seg[0] <= 4.5
    assert abs(float(lane.length[~lane.is_crosswalk].mean()) - 3.0) < 0.5
    for r in LANE_RELATIONS:
        assert g["lane", r, "lane"].num_edges > 0, r
    # conflict edges at the intersection: between distinct intersection lanes, and crosswalk <-> lane
    inter = lane.x[:, LANE_FEATURE_NAMES.index("is_intersection")] == 1
    src, dst = g["lane", "conflict", "lane"].edge_index
    assert (inter[src] & inter[dst] & (lane.entity[src] != lane.entity[dst])).sum() > 10
    assert (lane.is_crosswalk[src] & ~lane.is_crosswalk[dst]).any()
    # crosswalk nodes: every crosswalk sampled
    cw_entities = set(lane.entity[lane.is_crosswalk].tolist())
    assert cw_entities == set(range(len(m.lanes), len(m.lanes) + len(m.crosswalks)))
    assert torch.isfinite(lane.x).all()


def test_scene_of_real_scenario(scenario):
    m, tracks, info = scenario
    data = build_scene_graph(build_lane_graph(m), tracks, scenario_id=info["scenario_id"])
    a = data["agent"]
    kept = tracks.history_observed[:, -1]
    assert a.num_nodes == kept.sum() and data.num_dropped_agents == (~kept).sum()
    # agents linked to lanes: one edge each way, to the nearest lane node
    e = data["agent", "to_lane", "lane"].edge_index
    assert torch.equal(e[0], torch.arange(a.num_nodes))
    d = torch.cdist(a.pose[:, :2].double(), data["lane"].pose[:, :2].double())
    assert torch.equal(e[1], d.argmin(1))
    focal = torch.nonzero(a.focal).flatten()
    assert len(focal) == 1 and a.lane_distance[focal] < 3.0 and a.predict[focal] and a.supervise[focal]
    assert a.goal_node[focal] >= 0
    # the scene frame is local: all positions within a few hundred metres of the origin
    assert data["lane"].pose[:, :2].abs().max() < 500 and data.origin.abs().max() > 400
    assert data["agent", "to_agent", "agent"].num_edges > 0
    assert all(
        torch.isfinite(v).all() for s in data.stores for v in s.values() if torch.is_tensor(v) and v.is_floating_point()
    )


def test_truncated_parquet(av2_scenario_dir, tmp_path):
    parquet, _ = scenario_paths(av2_scenario_dir)
    bad = tmp_path / "scenario_x.parquet"
    bad.write_bytes(open(parquet, "rb").read()[:5000])
    with pytest.raises(ScenarioReadError, match="could not read AV2 scenario parquet.*scenario_x"):
        read_av2_tracks(str(bad))
    (tmp_path / "m.json").write_text('{"lane_segments": {')
    with pytest.raises(ScenarioReadError, match="could not read AV2 map"):
        read_av2_map(str(tmp_path / "m.json"))
    with pytest.raises(ScenarioReadError, match="has no file"):
        read_av2_scenario(str(tmp_path))


def test_missing_pyarrow_message(monkeypatch, av2_scenario_dir):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"pip install pyg-gorela\[av2\]"):
        read_av2_tracks(scenario_paths(av2_scenario_dir)[0])


def _link_scenario(src_dir, dst_root, new_id):
    d = dst_root / new_id
    d.mkdir(parents=True)
    parquet, map_json = scenario_paths(src_dir)
    os.symlink(parquet, d / f"scenario_{new_id}.parquet")
    os.symlink(map_json, d / f"log_map_archive_{new_id}.json")
    return d


@pytest.mark.parametrize("num_workers", [0, 2])
def test_dataset_folder(av2_scenario_dir, tmp_path, num_workers):
    split = tmp_path / "av2" / "val"
    good = [osp.basename(av2_scenario_dir), "copy-1", "copy-2"]
    for sid in good:
        _link_scenario(av2_scenario_dir, split, sid)
    corrupt = _link_scenario(av2_scenario_dir, split, "corrupt")
    os.remove(corrupt / "scenario_corrupt.parquet")
    (corrupt / "scenario_corrupt.parquet").write_bytes(b"PAR1 this is not parquet")
    nomap = _link_scenario(av2_scenario_dir, split, "nomap")
    os.remove(nomap / "log_map_archive_nomap.json")

    ds = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=num_workers, log=False)
    assert len(ds) == 3 and ds.scenario_ids == sorted(good)
    assert set(ds.skipped) == {"corrupt", "nomap"}
    assert "corrupt" in ds.skipped and "parquet" in ds.skipped["corrupt"]
    assert "log_map_archive_nomap.json" in ds.skipped["nomap"]
    report = json.load(open(osp.join(ds.processed_dir, "report.json")))
    assert set(report["skipped"]) == {"corrupt", "nomap"}
    files = sorted(os.listdir(ds.processed_dir))
    assert files.count("report.json") == 1 and sum(f.endswith(".pt") for f in files) >= 3

    ref = build_av2_scene(av2_scenario_dir)
    data = ds[ds.scenario_ids.index(osp.basename(av2_scenario_dir))]
    assert data.scenario_id == ref.scenario_id
    assert torch.equal(data["agent"].x, ref["agent"].x) and torch.equal(data["lane"].x, ref["lane"].x)

    # a second instance reuses the processed files
    stamp = {f: os.stat(osp.join(ds.processed_dir, f)).st_mtime_ns for f in files}
    ds2 = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=num_workers, log=False)
    assert len(ds2) == 3
    assert {f: os.stat(osp.join(ds.processed_dir, f)).st_mtime_ns for f in files} == stamp
    # a new scenario is processed on the next instantiation, nothing else is redone
    _link_scenario(av2_scenario_dir, split, "copy-3")
    ds3 = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=num_workers, log=False)
    assert len(ds3) == 4
    assert os.stat(osp.join(ds.processed_dir, files[0])).st_mtime_ns == stamp[files[0]]

    batch = next(iter(DataLoader(ds3, batch_size=2)))
    assert batch.num_graphs == 2 and batch["agent"].x.shape[0] == 2 * ref["agent"].num_nodes


def test_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no folder"):
        Argoverse2(str(tmp_path), split="train")
