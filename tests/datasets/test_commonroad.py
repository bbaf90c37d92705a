"""CommonRoad reader, protocol windows and dataset: on the real NGSIM scenarios and on broken copies; the reader
against the commonroad-io based reference (tests/commonroad_io_reference.py) where commonroad-io is installed."""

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

from pyg_gorela.datasets import (
    AV2_PROTOCOL,
    HIGHWAY_SIM_PROTOCOL,
    CommonRoad,
    ForecastProtocol,
)
from pyg_gorela.datasets.commonroad import (
    CommonRoadReadError,
    NoLaneletsError,
    NotCommonRoadError,
    RecordingTooShortError,
    ResampleError,
    TrackRecording,
    TruncatedXMLError,
    cut_windows,
    read_commonroad,
)
from pyg_gorela.datasets.protocol import protocol_from_datamodule_config

NEEDS_COMMONROAD_IO = "commonroad-io (the commonroad extra) is the reference the reader is compared against"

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
    pytest.importorskip("commonroad", reason=NEEDS_COMMONROAD_IO)
    from commonroad.common.file_reader import CommonRoadFileReader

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
def test_real_map_lanes_neighbours_marks(peach):
    m = peach.map
    m.validate()
    assert len(m.lanes) == 79 and m.crosswalks == []
    assert peach.repairs == {"dropped_obstacles": [], "dropped_references": 0}
    for lane in m.lanes:
        np.testing.assert_array_equal(lane.centerline, 0.5 * (lane.left_boundary + lane.right_boundary))
        assert lane.width == pytest.approx(np.linalg.norm(lane.left_boundary - lane.right_boundary, axis=1).mean())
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
    assert g.number_of_nodes() == 79 and g.number_of_edges() == sum(len(lane.successors) for lane in m.lanes)


def test_real_map_against_commonroad_io_objects(peach, peach_cr):
    net = peach_cr.lanelet_network
    assert len(peach.map.lanes) == len(net.lanelets)
    by_id = {ll.lanelet_id: ll for ll in net.lanelets}
    for lane in peach.map.lanes:
        ll = by_id[lane.id]
        np.testing.assert_array_equal(lane.centerline, ll.center_vertices)
        np.testing.assert_array_equal(lane.left_boundary, ll.left_vertices)
        assert lane.successors == list(ll.successor) and lane.predecessors == list(ll.predecessor)
        # neighbours only where the adjacent lanelet runs the same direction
        assert lane.left_neighbor == (ll.adj_left if ll.adj_left_same_direction else None)
        assert lane.right_neighbor == (ll.adj_right if ll.adj_right_same_direction else None)
    # oncoming lanelets exist and are not neighbours
    assert any(ll.adj_left is not None and not ll.adj_left_same_direction for ll in net.lanelets)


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


def test_reading_needs_no_commonroad_io(real, monkeypatch, tmp_path, capsys):
    import sys

    from pyg_gorela import cli

    for name in ["commonroad"] + [m for m in sys.modules if m.startswith("commonroad.")]:
        monkeypatch.setitem(sys.modules, name, None)  # import fails as if not installed
    assert read_commonroad(real[PEACH]).recording.position.shape == (9, 61, 2)
    (tmp_path / "real").mkdir()
    os.symlink(real[PEACH], tmp_path / "real" / PEACH)
    assert len(CommonRoad(str(tmp_path), split="real", protocol=SHORT, num_workers=0, log=False)) == 4
    # writing does need it, and says so
    assert cli.main(["export", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "writing CommonRoad files needs commonroad-io" in err and "pip install 'pyg-gorela[commonroad]'" in err


# --- the reader against commonroad-io ------------------------------------------------------------
US101 = ["USA_US101-17_1_T-1.xml", "USA_US101-24_2_T-1.xml", "USA_US101-5_1_T-1.xml", "USA_US101-6_1_T-1.xml"]
SHARED_FILES = [PEACH, LANKER] + [f"us101/{name}" for name in US101]  # 2020a and 2018b (Lanker)


def _assert_same_scenario(ours, ref):
    """Equal ids, repairs, recordings and map elements: arrays equal, not close."""
    assert ours.scenario_id == ref.scenario_id and ours.repairs == ref.repairs
    for name in ("track_ids", "object_type", "size", "position", "yaw", "speed", "observed"):
        np.testing.assert_array_equal(getattr(ours.recording, name), getattr(ref.recording, name), err_msg=name)
    assert ours.recording.dt == ref.recording.dt
    assert [lane.id for lane in ours.map.lanes] == [lane.id for lane in ref.map.lanes]
    for a, b in zip(ours.map.lanes, ref.map.lanes):
        for name in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"lane {a.id} {name}")
        for name in ("successors", "predecessors", "left_neighbor", "right_neighbor", "lane_type", "left_mark"):
            assert getattr(a, name) == getattr(b, name), f"lane {a.id} {name}"
        for name in ("right_mark", "is_intersection", "speed_limit", "width"):
            assert getattr(a, name) == getattr(b, name), f"lane {a.id} {name}"
    assert [c.id for c in ours.map.crosswalks] == [c.id for c in ref.map.crosswalks]
    for a, b in zip(ours.map.crosswalks, ref.map.crosswalks):
        np.testing.assert_array_equal(a.polygon, b.polygon)


@pytest.fixture(scope="module")
def reference():
    pytest.importorskip("commonroad", reason=NEEDS_COMMONROAD_IO)
    from commonroad_io_reference import read_with_commonroad_io

    return read_with_commonroad_io


@pytest.mark.parametrize("name", SHARED_FILES)
def test_reader_equals_commonroad_io_on_the_shared_files(name, reference):
    path = osp.join(SHARED, name)
    if not osp.isfile(path):
        pytest.skip(f"shared CommonRoad scenario {name!r} not found under {SHARED!r}")
    for yellow in (True, False):
        _assert_same_scenario(read_commonroad(path, yellow_left_edge=yellow), reference(path, yellow_left_edge=yellow))


def test_reader_equals_commonroad_io_on_intervals_and_shapes(real, reference, tmp_path):
    """What the shared files do not have: orientation and velocity intervals (one past 2 pi), circle and
    polygon shapes, a bus lane, a crosswalk and a sidewalk lanelet."""
    src = open(real[PEACH]).read()
    # the first trajectory state of obstacle 507: intervals around its exact orientation and velocity
    i = src.index("<trajectory>", src.index('<dynamicObstacle id="507">'))
    j = src.index("</state>", i)
    state = src[i:j]
    state = state.replace(
        "<exact>-2.5031</exact>", "<intervalStart>5.9</intervalStart><intervalEnd>6.5</intervalEnd>", 1
    )
    state = state.replace("<exact>6.9799</exact>", "<intervalStart>6.5</intervalStart><intervalEnd>7.5</intervalEnd>")
    src = src[:i] + state + src[j:]
    src = src.replace(
        "<rectangle>\n        <length>4.572</length>\n        <width>2.0422</width>\n      </rectangle>",
        "<circle><radius>1.1</radius></circle>",
        1,
    )
    k = src.index("<rectangle>", src.index('<dynamicObstacle id="512">'))
    m = src.index("</rectangle>", k) + len("</rectangle>")
    corners = "".join(f"<point><x>{x}</x><y>{y}</y></point>" for x, y in ((0, 0), (4.5, 0.2), (4.4, 2.1), (0, 1.9)))
    src = src[:k] + f"<polygon>{corners}</polygon>" + src[m:]
    lanelets = [mm.start() for mm in re.finditer(r"<laneletType>", src)]
    assert len(lanelets) >= 3
    for kind, at in zip(("sidewalk", "crosswalk", "busLane"), lanelets[-3:][::-1]):  # from the end: offsets hold
        end = src.index("</laneletType>", at)
        src = src[: at + len("<laneletType>")] + kind + src[end:]
    path = tmp_path / "variants.xml"
    path.write_text(src)
    ours = read_commonroad(str(path))
    assert len(ours.map.crosswalks) == 1 and {lane.lane_type for lane in ours.map.lanes} == {"VEHICLE", "BUS"}
    k507 = ours.recording.track_ids.index("507")
    assert ours.recording.speed[k507, 1] == 7.0 and tuple(ours.recording.size[k507]) == (2.2, 2.2)
    assert ours.recording.yaw[k507, 1] == pytest.approx(6.2 - 2 * math.pi)  # shifted into [-2 pi, 2 pi]
    np.testing.assert_allclose(ours.recording.size[ours.recording.track_ids.index("512")], [4.5, 2.1])
    _assert_same_scenario(ours, reference(str(path)))


# --- the reader on what commonroad-io does not check the same way -------------------------------
def _minimal(states: str, lanelet_extra: str = "", right_points=((0, -2), (10, -2)), root_extra="") -> str:
    """A 2020a scenario of one lanelet and one car whose initial state and trajectory are ``states``."""

    def points(ps):
        return "".join(f"<point><x>{x}</x><y>{y}</y></point>" for x, y in ps)

    return (
        f'<?xml version="1.0"?><commonRoad commonRoadVersion="2020a" benchmarkID="ZAM_Test-1_1_T-1" '
        f'timeStepSize="0.1"{root_extra}>'
        f'<lanelet id="1"><leftBound>{points(((0, 2), (10, 2)))}</leftBound>'
        f"<rightBound>{points(right_points)}</rightBound>{lanelet_extra}</lanelet>"
        f'<dynamicObstacle id="3"><type>car</type><shape><rectangle><length>4</length><width>2</width>'
        f"</rectangle></shape>{states}</dynamicObstacle></commonRoad>"
    )


def _state(tag, t, x, y, extra=""):
    return (
        f"<{tag}><position><point><x>{x}</x><y>{y}</y></point></position><time><exact>{t}</exact></time>{extra}</{tag}>"
    )


def test_missing_orientation_and_point_mass_velocity(tmp_path):
    # initial state without orientation and velocity: both from the motion (commonroad-io would set 0)
    motion = "".join(_state("state", t, 1.0 * t, 1.0 * t) for t in (1, 2))
    path = tmp_path / "motion.xml"
    path.write_text(_minimal(f"{_state('initialState', 0, 0, 0)}<trajectory>{motion}</trajectory>"))
    rec = read_commonroad(str(path)).recording
    np.testing.assert_allclose(rec.yaw[0], math.pi / 4)
    np.testing.assert_allclose(rec.speed[0], math.sqrt(2) / 0.1)
    # a point-mass state: (velocity, velocityY) is the map-frame velocity; the speed is along the heading
    pm = "<velocity><exact>3.0</exact></velocity><velocityY><exact>4.0</exact></velocityY>"
    path.write_text(_minimal(_state("initialState", 0, 0, 0, pm)))
    rec = read_commonroad(str(path)).recording
    assert rec.yaw[0, 0] == pytest.approx(math.atan2(4, 3)) and rec.speed[0, 0] == pytest.approx(5.0)
    np.testing.assert_allclose(rec.velocity[0, 0], [3.0, 4.0])


@pytest.mark.parametrize(
    "text, error, message",
    [
        (
            _minimal(_state("initialState", 0, 0, 0), right_points=((0, -2), (5, -2), (10, -2))),
            CommonRoadReadError,
            "lanelet 1: <leftBound> has 2 points but <rightBound> 3",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0), right_points=((0, -2),)),
            CommonRoadReadError,
            "lanelet 1: <rightBound> has 1 point(s); a bound needs 2 or more",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0)).replace("<y>-2</y>", "", 1),
            CommonRoadReadError,
            "lanelet 1: <point> has no <y> value",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0)).replace("<x>10</x>", "<x>ten</x>", 1),
            CommonRoadReadError,
            "lanelet 1: 'ten' is not a number",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0), '<successor ref="x"/>'),
            CommonRoadReadError,
            "lanelet 1: 'x' is not a number",
        ),
        (
            _minimal("<initialState><time><exact>0</exact></time></initialState><trajectory><state/></trajectory>"),
            CommonRoadReadError,
            "obstacle 3: a <state> has no <time>",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0, "<velocity><intervalStart>2</intervalStart></velocity>")),
            CommonRoadReadError,
            "obstacle 3: <velocity> has neither <exact> nor <intervalStart> and <intervalEnd>",
        ),
        (
            _minimal(
                _state(
                    "initialState",
                    0,
                    0,
                    0,
                    "<velocity><intervalStart>2</intervalStart><intervalEnd>1</intervalEnd></velocity>",
                )
            ),
            CommonRoadReadError,
            "obstacle 3: <velocity> interval starts at 2.0 after its end 1.0",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0)).replace(' timeStepSize="0.1"', ""),
            ResampleError,
            "time step size (timeStepSize) must be a finite number > 0, got None",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0)).replace("</commonRoad>", '<lanelet id="1"/></commonRoad>'),
            CommonRoadReadError,
            "lanelet 1 has no <leftBound>",
        ),
        (
            _minimal(_state("initialState", 0, 0, 0)).replace(
                '<?xml version="1.0"?>', '<?xml version="1.0"?><!DOCTYPE c [<!ENTITY a "aaaa">]>'
            ),
            NotCommonRoadError,
            "declares a DTD (<!DOCTYPE ...>): CommonRoad files have none",
        ),
    ],
    ids=[
        "bound_lengths",
        "short_bound",
        "point_without_y",
        "coordinate_not_a_number",
        "ref_not_a_number",
        "state_without_time",
        "half_interval",
        "reversed_interval",
        "no_time_step_size",
        "lanelet_without_bounds",
        "dtd",
    ],
)
def test_malformed_elements_are_named(tmp_path, text, error, message):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(error, match=re.escape(f"'{path}'") + ".*" + re.escape(message)):
        read_commonroad(str(path))


def test_duplicate_lanelet_ids_are_refused(tmp_path):
    text = _minimal(_state("initialState", 0, 0, 0))
    lanelet = text[text.index("<lanelet") : text.index("</lanelet>") + len("</lanelet>")]
    path = tmp_path / "twice.xml"
    path.write_text(text.replace(lanelet, lanelet * 2))
    with pytest.raises(CommonRoadReadError, match=re.escape("lanelet id(s) [1] appear more than once")):
        read_commonroad(str(path))
