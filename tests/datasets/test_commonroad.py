"""CommonRoad reader, protocol windows and dataset: on the two real NGSIM scenarios and on broken copies."""

import json
import math
import os
import os.path as osp
import re
import shutil
from collections import Counter

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad")

from commonroad.common.file_reader import CommonRoadFileReader  # noqa: E402

from pyg_gorela.datasets import (
    AV2_PROTOCOL,
    HIGHWAY_SIM_PROTOCOL,
    CommonRoad,  # noqa: E402
    ForecastProtocol,
)
from pyg_gorela.datasets.commonroad import (
    NoLaneletsError,
    NotCommonRoadError,  # noqa: E402
    RecordingTooShortError,
    ResampleError,
    TrackRecording,
    TruncatedXMLError,
    cut_windows,
    read_commonroad,
)
from pyg_gorela.datasets.protocol import protocol_from_datamodule_config  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
SHARED = os.environ.get("PYG_GORELA_COMMONROAD_DIR", osp.join(REPO, "..", "shared", "data", "commonroad"))
PEACH, LANKER = "USA_Peach-4_8_T-1.xml", "USA_Lanker-1_1_T-1.xml"
#: 1 s of history and 2 s of future at 10 Hz: fits the 4 s and 6 s recordings.
SHORT = ForecastProtocol(num_history=11, num_future=20, history_dt=0.1, future_dt=0.1, stride=1.0)


@pytest.fixture(scope="module")
def real():
    paths = {f: osp.join(SHARED, f) for f in (PEACH, LANKER)}
    if not all(osp.isfile(p) for p in paths.values()):
        pytest.skip(f"real CommonRoad scenarios not found under {SHARED!r}")
    return paths


@pytest.fixture(scope="module")
def peach(real):
    return read_commonroad(real[PEACH])


@pytest.fixture(scope="module")
def peach_cr(real):
    return CommonRoadFileReader(real[PEACH]).open()[0]


# --- protocol ------------------------------------------------------------------------------------
def test_protocol_instances_and_checks():
    assert (AV2_PROTOCOL.num_history, AV2_PROTOCOL.num_future) == (50, 60)
    assert AV2_PROTOCOL.window_seconds == pytest.approx(10.9)
    assert HIGHWAY_SIM_PROTOCOL.window_seconds == pytest.approx(6.4) and HIGHWAY_SIM_PROTOCOL.scored == "present"
    assert ForecastProtocol(3, 4, 0.1, 0.5).stride == pytest.approx(2.2)  # default: windows do not overlap
    with pytest.raises(ValueError, match="'num_history' must be an integer >= 1, got 0"):
        ForecastProtocol(0, 4, 0.1, 0.5)
    with pytest.raises(ValueError, match="'future_dt' must be a finite number > 0, got nan"):
        ForecastProtocol(3, 4, 0.1, float("nan"))
    with pytest.raises(ValueError, match="'scored' must be one of"):
        ForecastProtocol(3, 4, 0.1, 0.5, scored="focal")
    hp = {"dataset": "highway", "highway_kwargs": {"future_seconds": 3.0, "future_dt": 0.3}}
    assert protocol_from_datamodule_config(hp) == ForecastProtocol(5, 10, 0.1, 0.3, stride=6.5, scored="present")
    assert protocol_from_datamodule_config({"dataset": "highway"}) == HIGHWAY_SIM_PROTOCOL
    assert protocol_from_datamodule_config({"dataset": "av2"}) == AV2_PROTOCOL


# --- map -----------------------------------------------------------------------------------------
def test_real_map_lanes_neighbours_marks(peach, peach_cr):
    m = peach.map
    m.validate()
    net = peach_cr.lanelet_network
    assert len(m.lanes) == len(net.lanelets) == 79 and m.crosswalks == []
    assert peach.repairs == {"dropped_obstacles": [], "dropped_references": 0}
    by_id = {ll.lanelet_id: ll for ll in net.lanelets}
    for lane in m.lanes:
        ll = by_id[lane.id]
        np.testing.assert_array_equal(lane.centerline, ll.center_vertices)
        np.testing.assert_array_equal(lane.left_boundary, ll.left_vertices)
        assert lane.successors == list(ll.successor) and lane.predecessors == list(ll.predecessor)
        # neighbours only where the adjacent lanelet runs the same direction
        assert lane.left_neighbor == (ll.adj_left if ll.adj_left_same_direction else None)
        assert lane.right_neighbor == (ll.adj_right if ll.adj_right_same_direction else None)
        assert lane.width == pytest.approx(np.linalg.norm(ll.left_vertices - ll.right_vertices, axis=1).mean())
    # oncoming lanelets exist and are not neighbours
    assert any(ll.adj_left is not None and not ll.adj_left_same_direction for ll in net.lanelets)
    # broad_solid -> SOLID; left lines without a same-direction left neighbour are yellow (US convention)
    assert Counter(lane.left_mark for lane in m.lanes) == {
        "UNKNOWN": 37,
        "DASHED_WHITE": 19,
        "SOLID_YELLOW": 16,
        "SOLID_WHITE": 7,
    }
    assert all(lane.left_neighbor is None for lane in m.lanes if lane.left_mark == "SOLID_YELLOW")
    assert Counter(lane.speed_limit for lane in m.lanes) == {11.176: 41, 15.6464: 38}  # 25 and 35 mph signs
    assert sum(lane.is_intersection for lane in m.lanes) == 16  # the outgoing lanelets of the intersection
    assert {lane.lane_type for lane in m.lanes} == {"VEHICLE"}
    g = m.to_networkx()
    assert g.number_of_nodes() == 79 and g.number_of_edges() == sum(len(ll.successor) for ll in net.lanelets)


def test_real_map_without_colour_rule(real):
    m = read_commonroad(real[PEACH], yellow_left_edge=False).map
    assert not any(lane.left_mark.endswith("YELLOW") for lane in m.lanes)


# --- tracks --------------------------------------------------------------------------------------
def test_real_tracks(peach, peach_cr):
    rec = peach.recording
    assert rec.position.shape == (9, 61, 2) and rec.dt == pytest.approx(0.1) and rec.duration == pytest.approx(6.0)
    obstacles = sorted(peach_cr.dynamic_obstacles, key=lambda o: o.obstacle_id)
    assert rec.track_ids == [str(o.obstacle_id) for o in obstacles]
    for i, o in enumerate(obstacles):
        states = [o.initial_state] + o.prediction.trajectory.state_list
        assert rec.observed[i].sum() == len(states)
        for s in states:
            np.testing.assert_array_equal(rec.position[i, s.time_step], s.position)
            assert rec.yaw[i, s.time_step] == s.orientation and rec.speed[i, s.time_step] == s.velocity
        # CommonRoad's velocity is the speed along the heading
        k = states[-1].time_step
        np.testing.assert_allclose(
            rec.velocity[i, k],
            states[-1].velocity * np.array([math.cos(states[-1].orientation), math.sin(states[-1].orientation)]),
        )
        assert tuple(rec.size[i]) == (o.obstacle_shape.length, o.obstacle_shape.width)
    assert set(rec.object_type.tolist()) == {0}  # cars -> "vehicle"


def test_windows_of_a_short_protocol(peach):
    rec = peach.recording
    windows, empty = cut_windows(rec, SHORT)
    # t0 = 1.0, 2.0, 3.0, 4.0 s: the future (2 s) must end by 6.0 s
    assert [t0 for t0, _ in windows] == pytest.approx([1.0, 2.0, 3.0, 4.0]) and empty == 0
    t0, tr = windows[0]
    tr.validate()
    k0 = 10
    agents = np.flatnonzero(rec.observed[:, k0])
    assert tr.track_ids == [rec.track_ids[i] for i in agents]
    np.testing.assert_array_equal(tr.history_position, rec.position[agents, 0:11])
    np.testing.assert_array_equal(tr.future_position[tr.future_valid], rec.position[agents, 11:31][tr.future_valid])
    # scored ("full_window"): observed at all 31 steps of the window
    np.testing.assert_array_equal(tr.predict, rec.observed[agents, 0:31].all(1))
    assert tr.focal.sum() == 1 and tr.predict[tr.focal].all()
    # "present": every agent at t = 0
    assert cut_windows(rec, ForecastProtocol(11, 20, 0.1, 0.1, 1.0, scored="present"))[0][0][1].predict.all()


def test_resampling(peach):
    rec = peach.recording
    # every second step: exact
    ((t0, tr),) = cut_windows(rec, ForecastProtocol(3, 10, 0.2, 0.2, stride=10.0))[0]
    np.testing.assert_array_equal(tr.history_position[:, -1], rec.position[rec.observed[:, 4], 4])
    # 0.15 s: linear between the two neighbouring steps
    ((t0, tr),) = cut_windows(rec, ForecastProtocol(3, 10, 0.15, 0.15, stride=10.0))[0]
    assert t0 == pytest.approx(0.3)
    agents = np.flatnonzero(rec.observed[:, 3])
    mid = 0.5 * (rec.position[agents, 1] + rec.position[agents, 2])  # t = 0.15 s
    ok = tr.history_observed[:, 1]
    np.testing.assert_allclose(tr.history_position[ok, 1], mid[ok])
    with pytest.raises(ResampleError, match="time step 0.1 s is coarser than the protocol's history_dt 0.05 s"):
        cut_windows(rec, ForecastProtocol(3, 10, 0.05, 0.1))


def test_highd_rate_interpolated_to_the_highway_protocol():
    # 25 Hz (dt 0.04 s) is no divisor of 0.1 s or 0.5 s: linear interpolation, exact for uniform motion
    t = np.arange(200) * 0.04
    position = np.stack([3.0 + 20.0 * t, 1.0 + 0.5 * t], -1)[None]
    rec = TrackRecording(
        track_ids=["1"],
        object_type=np.zeros(1, np.int64),
        size=np.array([[4.5, 2.0]]),
        position=position,
        yaw=np.full((1, 200), 0.3),
        speed=np.full((1, 200), 20.0),
        observed=np.ones((1, 200), bool),
        dt=0.04,
    )
    windows, _ = cut_windows(rec, HIGHWAY_SIM_PROTOCOL)
    assert [t0 for t0, _ in windows] == pytest.approx([0.4])  # 0.4 + 6 s of the 7.96 s; the next needs 12.9 s
    tr = windows[0][1]
    times = 0.4 + np.concatenate([np.arange(-4, 1) * 0.1, np.arange(1, 13) * 0.5])
    want = np.stack([3.0 + 20.0 * times, 1.0 + 0.5 * times], -1)
    np.testing.assert_allclose(np.concatenate([tr.history_position[0], tr.future_position[0]]), want, atol=1e-9)
    assert tr.history_observed.all() and tr.future_valid.all()
    np.testing.assert_allclose(tr.history_velocity[0, -1], 20.0 * np.array([np.cos(0.3), np.sin(0.3)]))


def test_too_short_recording_is_a_named_error(peach):
    with pytest.raises(
        RecordingTooShortError,
        match=r"spans 6.00 s, shorter than one window of the protocol "
        r"\(0.4 s of history \+ 6 s of future = 6.4 s\)",
    ):
        cut_windows(peach.recording, HIGHWAY_SIM_PROTOCOL)
    empty = TrackRecording(
        track_ids=["1"],
        object_type=np.zeros(1, np.int64),
        size=np.ones((1, 2)),
        position=np.zeros((1, 40, 2)),
        yaw=np.zeros((1, 40)),
        speed=np.zeros((1, 40)),
        observed=np.eye(1, 40, dtype=bool),
        dt=0.1,
    )
    with pytest.raises(RecordingTooShortError, match="none of the 1 window"):
        cut_windows(empty, SHORT)


# --- dataset -------------------------------------------------------------------------------------
def test_dataset_on_the_real_files(real, tmp_path):
    split = tmp_path / "real"
    split.mkdir()
    for p in real.values():
        os.symlink(p, split / osp.basename(p))
    ds = CommonRoad(str(tmp_path), split="real", protocol=SHORT, num_workers=2, log=False)
    # Lanker: 4.0 s -> t0 = 1.0, 2.0 s; Peach: 6.0 s -> 4 windows
    assert len(ds) == 6 and ds.skipped == {}
    ids = [ds[i].scenario_id for i in range(len(ds))]
    assert ids == ["USA_Lanker-1_1_T-1@1.00s", "USA_Lanker-1_1_T-1@2.00s"] + [
        f"USA_Peach-4_8_T-1@{t:.2f}s" for t in (1.0, 2.0, 3.0, 4.0)
    ]
    data = ds[2]
    assert data["agent"].y.shape[1] == 20 and data["agent"].history_pose.shape[1] == 11
    assert data.source_file == PEACH and data.window_start == pytest.approx(1.0)
    assert torch.isfinite(data["lane"].x).all() and data["agent"].predict.any()
    # processed again: nothing to do, same scenes
    again = CommonRoad(str(tmp_path), split="real", protocol=SHORT, num_workers=0, log=False)
    assert len(again) == 6 and again.processed_dir == ds.processed_dir
    # another protocol: another processed folder
    hw = CommonRoad(str(tmp_path), split="real", protocol=HIGHWAY_SIM_PROTOCOL, num_workers=0, log=False)
    assert hw.processed_dir != ds.processed_dir and len(hw) == 0
    assert set(hw.skipped) == {PEACH, LANKER}
    assert all(r.startswith("RecordingTooShortError") for r in hw.skipped.values())


def _write_bad_files(folder, source):
    src = open(source).read()
    files = {}
    files["not_commonroad.xml"] = "<?xml version='1.0'?><osm version='0.6'><node id='1'/></osm>"
    files["truncated.xml"] = src[: len(src) // 2]
    files["no_lanelets.xml"] = re.sub(r"<lanelet id=.*?</lanelet>\s*", "", src, flags=re.S)
    i = src.index("<dynamicObstacle")
    j = src.index("</dynamicObstacle>", i)
    block = re.sub(r"<initialState>.*?</initialState>|<trajectory>.*?</trajectory>", "", src[i:j], flags=re.S)
    files["obstacle_without_states.xml"] = src[:i] + block + src[j:]
    k = src.index('<successor ref="') + len('<successor ref="')
    files["dangling_successor.xml"] = src[:k] + "999999" + src[src.index('"', k) :]
    files["no_obstacles.xml"] = re.sub(r"<dynamicObstacle id=.*?</dynamicObstacle>\s*", "", src, flags=re.S)
    files["coarse_dt.xml"] = src.replace('timeStepSize="0.1"', 'timeStepSize="0.3"')
    for name, text in files.items():
        (folder / name).write_text(text)


def test_bad_input_named_errors_and_repairs(real, tmp_path):
    split = tmp_path / "mixed"
    split.mkdir()
    shutil.copy(real[PEACH], split / "good.xml")
    _write_bad_files(split, real[PEACH])
    ds = CommonRoad(str(tmp_path), split="mixed", protocol=SHORT, num_workers=0, log=False)
    skipped = ds.skipped
    assert (
        skipped["not_commonroad.xml"].startswith("NotCommonRoadError: ")
        and "its root element is <osm>, not <commonRoad>" in skipped["not_commonroad.xml"]
    )
    assert skipped["truncated.xml"].startswith("TruncatedXMLError: ") and "truncated" in skipped["truncated.xml"]
    assert skipped["no_lanelets.xml"].startswith("NoLaneletsError: ")
    assert skipped["coarse_dt.xml"].startswith("ResampleError: ") and "0.3 s is coarser" in skipped["coarse_dt.xml"]
    assert (
        skipped["no_obstacles.xml"].startswith("RecordingTooShortError: ")
        and "has no dynamic obstacle with states" in skipped["no_obstacles.xml"]
    )
    assert set(skipped) == {
        "not_commonroad.xml",
        "truncated.xml",
        "no_lanelets.xml",
        "coarse_dt.xml",
        "no_obstacles.xml",
    }
    # repairs: the obstacle without states is dropped, the dangling successor removed; both files kept
    records = ds.records
    assert records["obstacle_without_states.xml"]["repairs"]["dropped_obstacles"] == ["507"]
    assert records["dangling_successor.xml"]["repairs"]["dropped_references"] == 1
    assert records["good.xml"]["scenes"] == records["dangling_successor.xml"]["scenes"] == 4
    assert len(ds) == 12  # good + the two repaired files, 4 windows each
    report = json.load(open(osp.join(ds.processed_dir, "report.json")))
    assert report["skipped"] == skipped and set(report["fingerprints"]) == set(skipped)
    assert set(records) == set(os.listdir(split)) - set(skipped)
    # the named errors, raised by the reader itself
    with pytest.raises(NotCommonRoadError):
        read_commonroad(str(split / "not_commonroad.xml"))
    with pytest.raises(TruncatedXMLError):
        read_commonroad(str(split / "truncated.xml"))
    with pytest.raises(NoLaneletsError, match="has no lanelet: a scene needs a map"):
        read_commonroad(str(split / "no_lanelets.xml"))
    # a skipped file is not retried while unchanged, and is processed once it is replaced
    again = CommonRoad(str(tmp_path), split="mixed", protocol=SHORT, num_workers=0, log=False)
    assert again.skipped == skipped and len(again) == 12
    shutil.copy(real[PEACH], split / "truncated.xml")
    fixed = CommonRoad(str(tmp_path), split="mixed", protocol=SHORT, num_workers=0, log=False)
    assert "truncated.xml" not in fixed.skipped and len(fixed) == 16


def test_missing_folder_and_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="CommonRoad: no folder"):
        CommonRoad(str(tmp_path), split="nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="CommonRoad: no .xml file in"):
        CommonRoad(str(tmp_path), split="empty")
    (tmp_path / "empty" / "a.xml").write_text("<commonRoad/>")
    with pytest.raises(TypeError, match="'protocol' must be a ForecastProtocol, got dict"):
        CommonRoad(str(tmp_path), split="empty", protocol={"num_history": 5})
    with pytest.raises(ValueError, match="'spacing' must be a finite number > 0, got 0"):
        CommonRoad(str(tmp_path), split="empty", spacing=0)
