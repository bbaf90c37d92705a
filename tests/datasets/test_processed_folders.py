"""Processed folders that never serve stale scenes and never run code, for the three datasets of the shared
base (``pyg_gorela.datasets.processing.ProcessedDataset``):

* every setting the scenes depend on names the folder: changing one gives new scenes, never the old ones
  (and going back serves the old ones again, unprocessed);
* each processed item is checked against its raw files on opening: edited, replaced and removed files are
  detected (``redone`` / ``dropped`` and a warning), a touched but unchanged file is not processed again;
* ``force_reload`` processes everything again;
* processed files are read with ``weights_only=True``: a code-running payload is refused and never runs, a
  truncated file is an error naming it.
"""

import dataclasses
import inspect
import json
import logging
import os
import os.path as osp
import shutil
from fractions import Fraction

import pytest
import torch

from pyg_gorela.datasets import HighwaySim
from pyg_gorela.datasets.processing import ProcessedFileError, load_scenes
from pyg_gorela.serialization import UnsafeFileError
from pyg_gorela.sim import HighwayMapConfig, TrafficConfig

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
COMMONROAD_DIR = os.environ.get("PYG_GORELA_COMMONROAD_DIR", osp.join(REPO, "..", "shared", "data", "commonroad"))
PEACH, LANKER = "USA_Peach-4_8_T-1.xml", "USA_Lanker-1_1_T-1.xml"
WARNINGS = "pyg_gorela.datasets.processing"


# --- helpers --------------------------------------------------------------------------------------
def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (
            isinstance(a, torch.Tensor)
            and isinstance(b, torch.Tensor)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and torch.equal(a, b)
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _scenes(ds):
    return [ds[i].to_dict() for i in range(len(ds))]


class Tag:
    """A picklable pre_transform whose repr shows its argument (as PyG's transforms do)."""

    def __init__(self, value):
        self.value = value

    def __call__(self, data):
        data.tag = self.value
        return data

    def __repr__(self):
        return f"Tag({self.value!r})"


class RejectAll:
    def __call__(self, data):
        return False


class SetFraction:
    """A pre_transform that leaves a value processed scenes cannot hold."""

    def __call__(self, data):
        data.extra = Fraction(1, 3)
        return data


class RunsCode:
    """Unpickling it runs ``touch <marker>``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _copy_scenario(src, split_dir, new_id):
    """A real copy (not links: the tests edit it) of an AV2 scenario folder under a new id."""
    from pyg_gorela.datasets.argoverse2 import scenario_paths

    d = split_dir / new_id
    d.mkdir(parents=True)
    parquet, map_json = scenario_paths(src)
    shutil.copy(parquet, d / f"scenario_{new_id}.parquet")
    shutil.copy(map_json, d / f"log_map_archive_{new_id}.json")
    return d


def _no_future_copy(src, split_dir, new_id):
    import pyarrow.parquet as pq

    d = _copy_scenario(src, split_dir, new_id)
    path = d / f"scenario_{new_id}.parquet"
    table = pq.read_table(path)
    pq.write_table(table.filter([t < 50 for t in table.column("timestep").to_pylist()]), path)
    return d


# --- Argoverse 2 ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def av2_split(av2_scenario_dir, tmp_path_factory):
    """A val split of two scenarios: the real one and a copy without future rows (skipped by default)."""
    pytest.importorskip("pyarrow")
    raw = tmp_path_factory.mktemp("av2raw") / "val"
    _copy_scenario(av2_scenario_dir, raw, "real")
    _no_future_copy(av2_scenario_dir, raw, "nofuture")
    return raw


def _av2_root(split_dir, parent):
    """A root whose val split is ``split_dir`` (linked): another root, so other processed folders."""
    root = parent / "root"
    root.mkdir()
    os.symlink(split_dir, root / "val", target_is_directory=True)
    return str(root)


AV2_VARIANTS = {
    "spacing": dict(spacing=10.0),
    "agent_radius": dict(scene_kwargs={"agent_radius": 20.0}),
    "num_freqs": dict(scene_kwargs={"num_freqs": 8}),
    "freq_mode": dict(scene_kwargs={"freq_mode": "paper"}),
    "supervise_radius": dict(scene_kwargs={"supervise_radius": 2.0}),
    "origin": dict(scene_kwargs={"origin": [0.0, 0.0]}),
    "require_future": dict(require_future=False),
    "pre_transform": dict(pre_transform=Tag("a")),
    "pre_transform argument": dict(pre_transform=Tag("b")),
    "pre_filter": dict(pre_filter=RejectAll()),
}


@pytest.fixture(scope="module")
def av2_baseline(av2_split, tmp_path_factory):
    from pyg_gorela.datasets import Argoverse2

    root = _av2_root(av2_split, tmp_path_factory.mktemp("av2base"))
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.scenario_ids == ["real"] and set(ds.skipped) == {"nofuture"}
    return root, ds.processed_dir, _scenes(ds)


@pytest.mark.parametrize("name", list(AV2_VARIANTS))
def test_av2_each_setting_gives_new_scenes(name, av2_split, av2_baseline, tmp_path):
    from pyg_gorela.datasets import Argoverse2

    root, base_dir, base = av2_baseline
    kwargs = dict(split="val", num_workers=0, log=False, **AV2_VARIANTS[name])
    other = Argoverse2(root, **kwargs)
    assert other.processed_dir != base_dir
    assert not _equal(_scenes(other), base)
    # the scenes are those a fresh root gives with this setting ...
    fresh = Argoverse2(_av2_root(av2_split, tmp_path), **kwargs)
    assert _equal(_scenes(other), _scenes(fresh))
    # ... and the default settings still serve theirs, without processing anything again
    again = Argoverse2(root, split="val", num_workers=0, log=False)
    assert again.processed_dir == base_dir and _equal(_scenes(again), base) and again.redone == []


def test_av2_spacing_after_a_default_run_serves_the_new_spacing(av2_baseline):
    """The reported case: spacing=10.0 after a run at 3.0 gave the 3 m scenes (502 lane nodes)."""
    from pyg_gorela.datasets import Argoverse2

    root, _, base = av2_baseline
    assert base[0]["lane"]["x"].shape[0] == 502
    assert Argoverse2(root, split="val", spacing=10.0, num_workers=0, log=False)[0]["lane"].num_nodes == 156


def test_av2_a_changed_builder_default_changes_the_folder(av2_baseline, monkeypatch):
    """The settings hold the builders' defaults, not only what was passed: a default changed in the code
    gives a new folder (with scenes built with it)."""
    import pyg_gorela.data.scene_graph as scene_graph
    from pyg_gorela.datasets import Argoverse2

    root, base_dir, base = av2_baseline
    original = scene_graph.build_scene_graph
    signature = inspect.signature(original)
    signature = signature.replace(
        parameters=[p.replace(default=20.0) if p.name == "agent_radius" else p for p in signature.parameters.values()]
    )

    def build_scene_graph(*args, **kwargs):  # the same function with another default agent_radius
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        return original(*bound.args, **bound.kwargs)

    build_scene_graph.__signature__ = signature
    monkeypatch.setattr(scene_graph, "build_scene_graph", build_scene_graph)
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.processed_dir != base_dir
    assert ds.processed_settings()["settings"]["scene_graph"]["agent_radius"] == 20.0
    assert not _equal(_scenes(ds), base)


def test_av2_given_processed_dir_is_rebuilt_for_other_settings(av2_split, tmp_path, caplog):
    from pyg_gorela.datasets import Argoverse2

    root, folder = _av2_root(av2_split, tmp_path), str(tmp_path / "mine")
    ds = Argoverse2(root, split="val", processed_dir=folder, num_workers=0, log=False)
    assert ds.processed_dir == folder and ds[0]["lane"].num_nodes == 502
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        other = Argoverse2(root, split="val", processed_dir=folder, spacing=10.0, num_workers=0, log=False)
    assert other.processed_dir == folder and other[0]["lane"].num_nodes == 156
    (line,) = [r.getMessage() for r in caplog.records if "other settings" in r.getMessage()]
    assert f"'{folder}' holds scenes made with other settings (settings.lane_graph.spacing: 3.0 -> 10.0)" in line
    with open(osp.join(folder, "settings.json")) as f:
        assert json.load(f)["settings"]["lane_graph"]["spacing"] == 10.0


def test_av2_edited_replaced_removed_and_touched_files(av2_scenario_dir, tmp_path, caplog):
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from pyg_gorela.datasets import Argoverse2
    from pyg_gorela.datasets.argoverse2 import build_av2_scene

    split = tmp_path / "av2" / "val"
    for sid in ("a", "b", "c"):
        _copy_scenario(av2_scenario_dir, split, sid)
    root = str(tmp_path / "av2")
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.scenario_ids == ["a", "b", "c"] and ds.redone == [] and ds.dropped == []
    old_a, old_b = ds[0].to_dict(), ds[1].to_dict()

    # a: the parquet edited (the focal agent's positions moved 100 m), b: the map replaced by another one
    parquet = split / "a" / "scenario_a.parquet"
    table = pq.read_table(parquet)
    focal = pc.equal(table.column("track_id"), table.column("focal_track_id"))
    moved = pc.if_else(focal, pc.add(table.column("position_x"), 100.0), table.column("position_x"))
    pq.write_table(table.set_column(table.column_names.index("position_x"), "position_x", moved), parquet)
    map_json = split / "b" / "log_map_archive_b.json"
    raw = json.loads(map_json.read_text())
    raw["lane_segments"].pop(next(iter(raw["lane_segments"])))
    map_json.write_text(json.dumps(raw))
    # c: touched only (a new modification time, the same content)
    os.utime(split / "c" / "scenario_c.parquet", ns=(1, 10**18))
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.redone == ["a", "b"] and ds.dropped == []
    assert "Argoverse2: 2 of 3 scenarios changed since they were processed and were processed again: a, b" in (
        caplog.text
    )
    assert _equal(ds[0].to_dict(), build_av2_scene(str(split / "a")).to_dict()) and not _equal(ds[0].to_dict(), old_a)
    assert ds[1]["lane"].num_nodes < old_b["lane"]["x"].shape[0]
    assert _equal(ds[1].to_dict(), build_av2_scene(str(split / "b")).to_dict())
    # the touched file keeps its scene; its record now holds the new time (not hashed again next time)
    times = {entry[0]: entry[2] for entry in ds.records["c"]["fingerprint"]}
    assert times["scenario_c.parquet"] == 10**18
    caplog.clear()

    # removed: dropped, with its processed file
    shutil.rmtree(split / "b")
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.scenario_ids == ["a", "c"] and ds.dropped == ["b"] and ds.redone == []
    assert "1 scenarios processed before are no longer in" in caplog.text and "dropped: b" in caplog.text
    assert not osp.exists(osp.join(ds.processed_dir, "b.pt"))
    # a changed file that cannot be built any more: skipped, its old scene not served
    (split / "c" / "scenario_c.parquet").write_bytes(b"PAR1 not parquet any more")
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert ds.scenario_ids == ["a"] and set(ds.skipped) == {"c"} and ds.redone == ["c"]
    assert not osp.exists(osp.join(ds.processed_dir, "c.pt"))


def test_av2_scene_values_must_be_plain(av2_scenario_dir, tmp_path):
    from pyg_gorela.datasets import Argoverse2

    _copy_scenario(av2_scenario_dir, tmp_path / "av2" / "val", "a")
    ds = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=0, log=False, pre_transform=SetFraction())
    assert len(ds) == 0
    assert ds.skipped["a"].startswith("TypeError: data.extra is a fractions.Fraction: processed scenes hold tensors")


# --- CommonRoad -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def commonroad_files():
    paths = {f: osp.join(COMMONROAD_DIR, f) for f in (PEACH, LANKER)}
    if not all(osp.isfile(p) for p in paths.values()):
        pytest.skip(f"real CommonRoad scenarios not found under {COMMONROAD_DIR!r}")
    return paths


def _short(**changes):
    from pyg_gorela.datasets import ForecastProtocol

    kwargs = dict(num_history=11, num_future=20, history_dt=0.1, future_dt=0.1, stride=1.0)
    return ForecastProtocol(**{**kwargs, **changes})


def _commonroad_root(files, parent, names=(PEACH,)):
    split = parent / "cr" / "real"
    split.mkdir(parents=True)
    for name in names:
        shutil.copy(files[name], split / name)
    return str(parent / "cr")


CR_VARIANTS = {
    "protocol": dict(protocol=_short(num_future=10)),
    "spacing": dict(spacing=10.0),
    "yellow_left_edge": dict(yellow_left_edge=False),
    "scene_kwargs": dict(scene_kwargs={"num_freqs": 8}),
    "pre_transform": dict(pre_transform=Tag("a")),
    "pre_filter": dict(pre_filter=RejectAll()),
}


@pytest.fixture(scope="module")
def commonroad_baseline(commonroad_files, tmp_path_factory):
    from pyg_gorela.datasets import CommonRoad

    root = _commonroad_root(commonroad_files, tmp_path_factory.mktemp("crbase"))
    ds = CommonRoad(root, split="real", protocol=_short(), num_workers=0, log=False)
    assert len(ds) == 4
    return root, ds.processed_dir, _scenes(ds)


@pytest.mark.parametrize("name", list(CR_VARIANTS))
def test_commonroad_each_setting_gives_new_scenes(name, commonroad_files, commonroad_baseline, tmp_path):
    from pyg_gorela.datasets import CommonRoad

    root, base_dir, base = commonroad_baseline
    kwargs = dict(split="real", num_workers=0, log=False, **{"protocol": _short(), **CR_VARIANTS[name]})
    other = CommonRoad(root, **kwargs)
    assert other.processed_dir != base_dir
    assert not _equal(_scenes(other), base)
    fresh = CommonRoad(_commonroad_root(commonroad_files, tmp_path), **kwargs)
    assert _equal(_scenes(other), _scenes(fresh))
    again = CommonRoad(root, split="real", protocol=_short(), num_workers=0, log=False)
    assert again.processed_dir == base_dir and _equal(_scenes(again), base) and again.redone == []


def test_commonroad_file_replaced_under_the_same_name_and_removed(commonroad_files, tmp_path, caplog):
    """The reported case: a CommonRoad XML replaced by another under the same name served the old scenes."""
    from pyg_gorela.datasets import CommonRoad
    from pyg_gorela.datasets.commonroad import build_commonroad_scenes

    root = _commonroad_root(commonroad_files, tmp_path, names=(PEACH, LANKER))
    split = osp.join(root, "real")
    ds = CommonRoad(root, split="real", protocol=_short(), num_workers=0, log=False)
    assert ds.records[PEACH]["scenes"] == 4 and ds.records[LANKER]["scenes"] == 2
    shutil.copy(commonroad_files[LANKER], osp.join(split, PEACH))  # Peach's name, Lanker's recording
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        ds = CommonRoad(root, split="real", protocol=_short(), num_workers=0, log=False)
    assert ds.redone == [PEACH] and ds.records[PEACH]["scenario_id"] == "USA_Lanker-1_1_T-1"
    assert "CommonRoad: 1 of 2 files changed since they were processed" in caplog.text
    assert len(ds) == 4 and [ds[i].source_file for i in range(4)] == [LANKER, LANKER, PEACH, PEACH]
    fresh, _ = build_commonroad_scenes(osp.join(split, PEACH), _short())
    assert _equal([ds[2].to_dict(), ds[3].to_dict()], [d.to_dict() for d in fresh])
    # the two windows Peach had beyond Lanker's two are gone from the folder
    names = sorted(f for f in os.listdir(ds.processed_dir) if f.startswith("USA_Peach"))
    assert names == ["USA_Peach-4_8_T-1__0000.pt", "USA_Peach-4_8_T-1__0001.pt"]
    os.remove(osp.join(split, LANKER))
    ds = CommonRoad(root, split="real", protocol=_short(), num_workers=0, log=False)
    assert ds.dropped == [LANKER] and list(ds.records) == [PEACH] and len(ds) == 2


def test_commonroad_folds_share_one_processed_root(commonroad_files, tmp_path, caplog):
    """Two raw folders of one split and settings (leave-one-out folds) with one processed root: each keeps
    its own scenes; before, each opening dropped the other's as gone from its raw files."""
    from pyg_gorela.datasets import CommonRoad

    kwargs = dict(split="real", protocol=_short(), num_workers=0, log=False, processed_root=str(tmp_path / "p"))
    a_root = _commonroad_root(commonroad_files, tmp_path / "a", names=(PEACH,))
    b_root = _commonroad_root(commonroad_files, tmp_path / "b", names=(LANKER,))
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        a = CommonRoad(a_root, **kwargs)
        b = CommonRoad(b_root, **kwargs)
        a_again = CommonRoad(a_root, **kwargs)
    assert a.processed_dir != b.processed_dir and a_again.processed_dir == a.processed_dir
    assert list(a_again.records) == [PEACH] and list(b.records) == [LANKER]
    assert a_again.dropped == [] and a_again.redone == [] and "were dropped" not in caplog.text
    assert len(a_again) == 4 and len(b) == 2


# --- HighwaySim -----------------------------------------------------------------------------------
HS_BASE = dict(num_scenes=2, warmup_seconds=8.0, scenes_per_map=2, log=False)
HS_VARIANTS = {
    "num_scenes": dict(num_scenes=3),
    "seed": dict(seed=1),
    "history_seconds": dict(history_seconds=0.3),
    "history_dt": dict(history_dt=0.5),
    "future_seconds": dict(future_seconds=3.0),
    "future_dt": dict(future_dt=1.0),
    "warmup_seconds": dict(warmup_seconds=9.0),
    "scenes_per_map": dict(scenes_per_map=1),
    "scene_interval": dict(scene_interval=7.0),
    "lane_spacing": dict(lane_spacing=5.0),
    "map_config": dict(map_config=HighwayMapConfig(lane_km=1.2)),
    "traffic_config": dict(traffic_config=TrafficConfig(lane_change_rate=0.3)),
    "scene_kwargs": dict(scene_kwargs={"agent_radius": 20.0}),
    "pre_transform": dict(pre_transform=Tag("a")),
}


@pytest.fixture(scope="module")
def highway_baseline(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("hs"))
    ds = HighwaySim(root, "train", **HS_BASE)
    return root, ds.processed_dir, _scenes(ds)


@pytest.mark.parametrize("name", list(HS_VARIANTS))
def test_highway_sim_each_setting_gives_new_scenes(name, highway_baseline):
    root, base_dir, base = highway_baseline
    other = HighwaySim(root, "train", **{**HS_BASE, **HS_VARIANTS[name]})
    assert other.processed_dir != base_dir
    assert not _equal(_scenes(other), base)
    again = HighwaySim(root, "train", **HS_BASE)
    assert again.processed_dir == base_dir and _equal(_scenes(again), base)


def test_highway_sim_a_changed_config_default_changes_the_folder(highway_baseline, monkeypatch):
    """Every field of the map and traffic configurations is in the settings, so a default changed in
    ``sim/traffic.py`` or ``sim/highway_map.py`` gives new folders."""
    root, base_dir, base = highway_baseline
    ds = HighwaySim(root, "train", **HS_BASE)
    held = ds.processed_settings()["settings"]
    assert set(held["traffic_config"]) == {f.name for f in dataclasses.fields(TrafficConfig)}
    assert set(held["map_config"]) == {f.name for f in dataclasses.fields(HighwayMapConfig)}
    names = [f.name for f in dataclasses.fields(TrafficConfig)]
    defaults = list(TrafficConfig.__init__.__defaults__)
    defaults[names.index("lane_change_rate")] = 0.3
    monkeypatch.setattr(TrafficConfig.__init__, "__defaults__", tuple(defaults))
    assert TrafficConfig().lane_change_rate == 0.3
    changed = HighwaySim(root, "train", **HS_BASE)
    assert changed.processed_dir != base_dir and not _equal(_scenes(changed), base)


# --- every dataset: force_reload, unsafe and truncated processed files ----------------------------
def _make(kind, tmp_path, av2_scenario_dir=None, commonroad_files=None, **kwargs):
    if kind == "Argoverse2":
        from pyg_gorela.datasets import Argoverse2

        if not osp.isdir(tmp_path / "av2" / "val"):
            _copy_scenario(av2_scenario_dir, tmp_path / "av2" / "val", "a")
        return Argoverse2(str(tmp_path / "av2"), split="val", num_workers=0, log=False, **kwargs)
    if kind == "CommonRoad":
        from pyg_gorela.datasets import CommonRoad

        if not osp.isdir(tmp_path / "cr"):
            _commonroad_root(commonroad_files, tmp_path)
        return CommonRoad(str(tmp_path / "cr"), split="real", protocol=_short(), num_workers=0, log=False, **kwargs)
    return HighwaySim(str(tmp_path / "hs"), "train", **HS_BASE, **kwargs)


@pytest.fixture(params=["Argoverse2", "CommonRoad", "HighwaySim"])
def make(request, tmp_path):
    kind = request.param
    av2 = request.getfixturevalue("av2_scenario_dir") if kind == "Argoverse2" else None
    cr = request.getfixturevalue("commonroad_files") if kind == "CommonRoad" else None
    if kind == "Argoverse2":
        pytest.importorskip("pyarrow")
    return lambda **kwargs: _make(kind, tmp_path, av2, cr, **kwargs)


def _scene_files(ds):
    return sorted(osp.join(ds.processed_dir, f) for f in ds.processed_file_names)


def test_force_reload_processes_everything_again(make):
    ds = make()
    base, files = _scenes(ds), _scene_files(ds)
    with open(files[0], "r+b") as f:  # a damaged processed file: an error naming it
        f.truncate(100)
    with pytest.raises(ProcessedFileError, match=rf"cannot read the processed scene file '{files[0]}' .*force_reload"):
        make()[0]
    stamps = {f: os.stat(f).st_mtime_ns for f in files}
    reloaded = make(force_reload=True)
    assert reloaded.processed_dir == ds.processed_dir and _scene_files(reloaded) == files
    assert all(os.stat(f).st_mtime_ns != stamps[f] for f in files)
    assert _equal(_scenes(reloaded), base)


def test_a_deleted_processed_file_is_made_again(make, caplog):
    ds = make()
    base, files = _scenes(ds), _scene_files(ds)
    os.remove(files[-1])
    with caplog.at_level(logging.WARNING, logger=WARNINGS):
        again = make()
    assert f"were missing from '{ds.processed_dir}' and were made again" in caplog.text
    assert osp.isfile(files[-1]) and _equal(_scenes(again), base) and again.redone == []


def test_code_running_payloads_are_refused_and_never_run(make, tmp_path):
    ds = make()
    marker = tmp_path / "PWNED"
    target = _scene_files(ds)[0]
    torch.save({"version": 1, "scenes": [RunsCode(marker)]}, target)
    # PyG's own record of the pre_transform, which PyG unpickles with weights_only=False, is never read
    for name in ("pre_transform.pt", "pre_filter.pt"):
        torch.save(RunsCode(marker), osp.join(ds.processed_dir, name))
    opened = make()
    with pytest.raises(UnsafeFileError) as info:
        opened[0]
    message = str(info.value)
    assert message.startswith(f"refused to open processed scene file '{target}': it holds a 'posix.system'")
    assert "\n" not in message
    with pytest.raises(UnsafeFileError):
        load_scenes(target)
    assert not marker.exists()


def test_old_processed_files_are_never_unpickled(av2_scenario_dir, tmp_path):
    """A folder of the previous format (pickled HeteroData, no settings.json) given as processed_dir is
    processed again: its files are replaced, never loaded."""
    from pyg_gorela.datasets import Argoverse2
    from pyg_gorela.datasets.argoverse2 import build_av2_scene

    pytest.importorskip("pyarrow")
    split = tmp_path / "av2" / "val"
    _copy_scenario(av2_scenario_dir, split, "a")
    old = tmp_path / "old"
    old.mkdir()
    marker = tmp_path / "PWNED"
    torch.save(RunsCode(marker), old / "a.pt")
    (old / "report.json").write_text(json.dumps({"skipped": {}, "fingerprints": {}}))
    ds = Argoverse2(str(tmp_path / "av2"), split="val", processed_dir=str(old), num_workers=0, log=False)
    assert _equal(ds[0].to_dict(), build_av2_scene(str(split / "a")).to_dict())
    assert not marker.exists()
