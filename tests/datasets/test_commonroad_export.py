"""HighwaySim -> CommonRoad XML (commonroad-io's writer) -> CommonRoad dataset round trip, and sim-to-real
evaluation of a checkpoint on CommonRoad files."""

import os
import os.path as osp

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad", reason="the exporter writes with commonroad-io (the commonroad extra)")

from commonroad.common.file_reader import CommonRoadFileReader  # noqa: E402

from pyg_gorela.data.map import Lane, MapElements  # noqa: E402
from pyg_gorela.datasets import HIGHWAY_SIM_PROTOCOL, CommonRoad, ForecastProtocol, HighwaySim  # noqa: E402
from pyg_gorela.datasets.commonroad import TrackRecording, cut_windows, read_commonroad  # noqa: E402
from pyg_gorela.datasets.highway_sim import map_seeds  # noqa: E402
from pyg_gorela.sim import HighwayMapConfig, SceneProtocol, generate_highway_map, simulate_scenes  # noqa: E402
from pyg_gorela.datasets.commonroad_export import export_highway_sim, to_commonroad  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
SHARED = os.environ.get("PYG_GORELA_COMMONROAD_DIR", osp.join(REPO, "..", "shared", "data", "commonroad"))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("exported")
    info = export_highway_sim(str(root / "test" / "map0.xml"), seed=0, split="test", map_index=0)
    return str(root), info


def test_commonroad_io_reads_the_export(exported):
    _, info = exported
    scenario, _ = CommonRoadFileReader(info["path"]).open()
    assert scenario.dt == pytest.approx(0.1)
    assert len(scenario.lanelet_network.lanelets) == info["num_lanes"]
    assert len(scenario.dynamic_obstacles) == info["num_vehicles"]
    # first history step of the first scene to the last future step of the last: 0.4 + 3 * 6.5 + 6 s
    assert info["duration"] == pytest.approx(25.9)


def test_round_trip_map_and_tracks(exported):
    _, info = exported
    map_seed, key = (int(x) for x in map_seeds(0, "test", 1)[0])
    hmap = generate_highway_map(map_seed, HighwayMapConfig())
    ref_map = hmap.to_map_elements()
    sc = read_commonroad(info["path"])
    assert sc.repairs == {"dropped_obstacles": [], "dropped_references": 0}
    assert [lane.id for lane in sc.map.lanes] == [lane.id for lane in ref_map.lanes]
    for a, b in zip(ref_map.lanes, sc.map.lanes):
        for name in (
            "successors",
            "predecessors",
            "left_neighbor",
            "right_neighbor",
            "lane_type",
            "left_mark",
            "right_mark",
            "is_intersection",
            "speed_limit",
        ):
            assert getattr(a, name) == getattr(b, name), (a.id, name)
        for name in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-6)
        assert b.width == pytest.approx(a.width, abs=1e-6)
    # lanelet 0 has a left neighbour of id 0 somewhere: the writer's gap is filled
    assert any(lane.left_neighbor == 0 or lane.right_neighbor == 0 for lane in sc.map.lanes)
    # the tracks of HighwaySim's four scenes, to 1e-6 m (track ids are CommonRoad obstacle ids)
    # the exported file holds every vehicle of the map: the scenes of the whole map, not of a scene radius
    ref = simulate_scenes([hmap], [key], SceneProtocol(scene_radius=None))
    windows, empty = cut_windows(sc.recording, HIGHWAY_SIM_PROTOCOL)
    assert len(windows) == len(ref) == 4 and empty == 0
    for (t0, got), want in zip(windows, ref):
        want = want.tracks
        assert got.num_agents == want.num_agents
        for name in ("history_observed", "future_valid", "predict", "object_type"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        for name in ("history_position", "future_position", "history_velocity", "size"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=0, atol=1e-6, err_msg=name)
        d = np.angle(np.exp(1j * (got.history_yaw - want.history_yaw)))
        assert np.abs(d[want.history_observed]).max() < 1e-6
        assert (got.history_dt, got.future_dt) == (want.history_dt, want.future_dt)


def test_round_trip_scene_graphs(exported, tmp_path):
    root, _ = exported
    hs = HighwaySim(str(tmp_path / "hs"), split="test", num_scenes=4, seed=0, scene_radius=None, log=False)
    cr = CommonRoad(
        root,
        split="test",
        protocol=HIGHWAY_SIM_PROTOCOL,
        spacing=hs.lane_spacing,
        num_workers=0,
        processed_root=str(tmp_path / "processed"),
        log=False,
    )
    assert len(cr) == 4
    for i in range(4):
        a, b = hs[i], cr[i]
        assert a.edge_types == b.edge_types
        for et in a.edge_types:
            assert torch.equal(a[et].edge_index, b[et].edge_index), et
        for store in ("lane", "agent"):
            for name, va in a[store].items():
                if name == "focal":  # HighwaySim draws it at random, the reader takes the longest future
                    continue
                vb = b[store][name]
                if torch.is_tensor(va) and va.is_floating_point():
                    torch.testing.assert_close(vb, va, rtol=0, atol=1e-6, msg=f"{store}.{name}")
                elif torch.is_tensor(va):
                    assert torch.equal(va, vb), f"{store}.{name}"
        torch.testing.assert_close(b.origin, a.origin, rtol=0, atol=1e-6)


def test_to_commonroad_rejects_what_commonroad_cannot_hold():
    lane = Lane(id=-1, centerline=[[0.0, 0.0], [10.0, 0.0]])
    with pytest.raises(ValueError, match="must be >= 0 to be CommonRoad ids, got -1"):
        to_commonroad(MapElements(lanes=[lane]))
    observed = np.array([[True, False, True]])
    rec = TrackRecording(
        track_ids=["7"],
        object_type=np.zeros(1, np.int64),
        size=np.ones((1, 2)),
        position=np.zeros((1, 3, 2)),
        yaw=np.zeros((1, 3)),
        speed=np.zeros((1, 3)),
        observed=observed,
        dt=0.1,
    )
    with pytest.raises(ValueError, match="track '7': observed steps have a gap"):
        to_commonroad(MapElements(lanes=[Lane(id=0, centerline=[[0.0, 0.0], [10.0, 0.0]])]), rec)


# --- evaluation across domains -------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    pytest.importorskip("lightning")
    from pyg_gorela import cli

    root = tmp_path_factory.mktemp("train")
    assert cli.main(["train", "--smoke", "--root", str(root / "data"), "--out", str(root / "run")]) == 0
    return str(root / "run" / "checkpoints" / "last.ckpt")


def test_evaluate_exported_scenes_equals_highway_sim(checkpoint, exported, capsys, tmp_path):
    from torch_geometric.loader import DataLoader

    from pyg_gorela import cli
    from pyg_gorela.training.evaluate_checkpoint import load_checkpoint
    from pyg_gorela.training.evaluation import evaluate
    from pyg_gorela.training.module import build_model

    root, _ = exported
    rows = cli.evaluate_main([checkpoint, "--dataset", "commonroad", "--root", root, "--split", "test"])
    printed = capsys.readouterr().out
    assert "| gorela |" in printed and "| constant_velocity |" in printed and "minCTE_6" in printed
    assert "4 scenes from 1 of 1 files (5 history steps at 0.1 s, 12 future steps at 0.5 s" in printed
    # the same four scenes as HighwaySim's test split of whole-map scenes (what the file holds): the same metrics
    hs = HighwaySim(str(tmp_path / "hs"), split="test", num_scenes=4, seed=0, scene_radius=None, log=False)
    loader = DataLoader(hs, batch_size=8)
    ref = {
        "gorela": evaluate(load_checkpoint(checkpoint).model, loader, along_cross_track=True),
        "constant_velocity": evaluate(build_model("constant_velocity", 12, 0.5, 0.1), loader, along_cross_track=True),
    }
    for model in ("gorela", "constant_velocity"):
        assert rows[model]["num_agents"] == ref[model]["num_agents"]
        for metric in ("minADE_6", "minFDE_1", "MR_6", "brier_minFDE_6", "minATE_6", "minCTE_6"):
            assert rows[model][metric] == pytest.approx(ref[model][metric], rel=1e-4, abs=1e-5), (model, metric)


def test_evaluate_real_files(checkpoint, tmp_path, capsys):
    from pyg_gorela import cli
    from pyg_gorela.training.evaluate_commonroad import evaluate_commonroad

    files = [osp.join(SHARED, f) for f in ("USA_Peach-4_8_T-1.xml", "USA_Lanker-1_1_T-1.xml")]
    if not all(osp.isfile(p) for p in files):
        pytest.skip(f"real CommonRoad scenarios not found under {SHARED!r}")
    (tmp_path / "real").mkdir()
    for p in files:
        os.symlink(p, tmp_path / "real" / osp.basename(p))
    # HighwaySim's protocol needs 6.4 s: both urban recordings (4 s, 6 s) are reported as too short
    code = cli.main(
        ["evaluate", checkpoint, "--dataset", "commonroad", "--root", str(tmp_path), "--split-folder", "real"]
    )
    err = capsys.readouterr().err
    assert code == 2 and "gorela: error: evaluate: no CommonRoad scene under" in err
    assert "USA_Lanker-1_1_T-1.xml: RecordingTooShortError" in err and "spans 4.00 s" in err
    # 12 future steps at 0.3 s fit both: one window each, metrics of every model
    short = ForecastProtocol(num_history=5, num_future=12, history_dt=0.1, future_dt=0.3, stride=10.0)
    rows, table, skipped = evaluate_commonroad(
        checkpoint, str(tmp_path), split="real", protocol=short, processed_root=str(tmp_path / "p")
    )
    assert skipped == {} and "2 scenes from 2 of 2 files" in table
    assert rows["constant_velocity"]["num_agents"] > 0 and np.isfinite(rows["gorela"]["minFDE_6"])
    with pytest.raises(ValueError, match="the checkpoint predicts 12 future steps but the protocol has 20"):
        evaluate_commonroad(checkpoint, str(tmp_path), split="real", protocol=ForecastProtocol(5, 20, 0.1, 0.1))


def test_protocol_from_checkpoint(checkpoint, tmp_path):
    from pyg_gorela.datasets import protocol_from_checkpoint

    assert protocol_from_checkpoint(checkpoint) == HIGHWAY_SIM_PROTOCOL
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="has no 'datamodule_hyper_parameters': not a checkpoint of gorela train"):
        protocol_from_checkpoint(str(tmp_path / "other.pt"))


def test_cli_commonroad_argument_errors(checkpoint, exported, tmp_path, capsys):
    from pyg_gorela import cli

    assert cli.main(["evaluate", checkpoint, "--dataset", "commonroad"]) == 2
    assert "evaluate: --dataset commonroad needs --root" in capsys.readouterr().err
    assert cli.main(["evaluate", checkpoint, "--dataset", "commonroad", "--root", exported[0], "--bf16"]) == 2
    assert "not supported with --dataset commonroad" in capsys.readouterr().err
    assert cli.main(["evaluate", checkpoint, "--dataset", "commonroad", "--root", str(tmp_path)]) == 2
    assert "CommonRoad: no folder" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "x"), "--maps", "0"]) == 2
    assert "argument --maps: must be at least 1, got 0" in capsys.readouterr().err


def test_cli_export(tmp_path, capsys):
    from pyg_gorela import cli

    assert cli.main(["export", str(tmp_path / "out"), "--maps", "1", "--split", "val"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert os.listdir(tmp_path / "out") == ["highway_sim_val_0000.xml"]


def test_lane_types_crosswalks_and_intersections_round_trip(tmp_path):
    from pyg_gorela.data.map import Crosswalk
    from pyg_gorela.datasets.commonroad_export import write_commonroad

    line = np.stack([np.linspace(0.0, 30.0, 7), np.zeros(7)], 1)
    lanes = [
        Lane(
            id=1,
            centerline=line,
            successors=[2],
            lane_type="VEHICLE",
            left_mark="DOUBLE_SOLID_YELLOW",
            right_mark="DASHED_WHITE",
            right_neighbor=3,
            speed_limit=13.5,
        ),
        Lane(id=2, centerline=line + [30.0, 0.0], predecessors=[1], lane_type="BUS", is_intersection=True),
        Lane(id=3, centerline=line - [0.0, 3.5], lane_type="BIKE", left_neighbor=1, left_mark="DASHED_WHITE"),
    ]
    polygon = np.array([[5.0, 5.0], [5.0, 9.0], [8.0, 9.0], [8.0, 5.0]])
    m = MapElements(lanes=lanes, crosswalks=[Crosswalk(id=9, polygon=polygon)])
    path = write_commonroad(to_commonroad(m, tags=("urban",)), str(tmp_path / "m.xml"))
    sc_map = CommonRoadFileReader(path).open()[0].lanelet_network
    assert {ll.lanelet_id for ll in sc_map.lanelets} == {1, 2, 3, 9}
    got = {lane.id: lane for lane in read_commonroad(path).map.lanes}
    assert (got[1].lane_type, got[2].lane_type, got[3].lane_type) == ("VEHICLE", "BUS", "BIKE")
    assert got[2].is_intersection and not got[1].is_intersection
    assert got[1].successors == [2] and got[2].predecessors == [1]
    assert got[1].right_neighbor == 3 and got[3].left_neighbor == 1
    assert (got[1].left_mark, got[1].right_mark, got[3].left_mark) == (
        "DOUBLE_SOLID_YELLOW",
        "DASHED_WHITE",
        "DASHED_WHITE",
    )
    assert got[1].speed_limit == 13.5 and got[2].speed_limit is None
    np.testing.assert_allclose(got[1].centerline, line, atol=1e-9)
    cws = read_commonroad(path).map.crosswalks
    assert [cw.id for cw in cws] == [9]
    np.testing.assert_allclose(cws[0].polygon, polygon, atol=1e-9)
