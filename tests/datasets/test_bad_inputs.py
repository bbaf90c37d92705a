"""The bad-input matrix of docs/data.md ("Bad inputs"): every row is a case here, with the exact error or
repair, and every case's message is in the table."""

import json
import os
import os.path as osp
import re
import shutil
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import pytest
import torch

from pyg_gorela.data import build_lane_graph, build_scene_graph
from pyg_gorela.data.batching import check_batchable
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.datasets import Argoverse2
from pyg_gorela.datasets.argoverse2 import ScenarioReadError, build_av2_scene, parse_av2_map, scenario_paths
from pyg_gorela.models import GoRela

pa = pytest.importorskip("pyarrow", reason="pyarrow (the av2 extra) is needed to read AV2")
import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))


# --- mutations of a copied scenario folder -------------------------------------------------------
def _files(folder):
    return scenario_paths(str(folder))


def _edit_map(fn):
    def mutate(folder):
        path = _files(folder)[1]
        with open(path) as f:
            raw = json.load(f)
        text = fn(raw)
        with open(path, "w") as f:
            f.write(text if isinstance(text, str) else json.dumps(raw))

    return mutate


def _edit_table(fn):
    def mutate(folder):
        path = _files(folder)[0]
        pq.write_table(fn(pq.read_table(path)), path)

    return mutate


def _write_bytes(which, data):
    def mutate(folder):
        path = _files(folder)[which]
        with open(path, "rb") as f:
            content = f.read()
        with open(path, "wb") as f:
            f.write(data(content))

    return mutate


def _remove(which):
    return lambda folder: os.remove(_files(folder)[which])


def _first_lane(raw):
    return next(iter(raw["lane_segments"].values()))


def _one_point(raw):
    _first_lane(raw)["centerline"] = _first_lane(raw)["centerline"][:1]


def _zero_length(raw):
    lane = _first_lane(raw)
    lane["centerline"] = [lane["centerline"][0]] * len(lane["centerline"])


def _duplicate_id(raw):
    first, second = list(raw["lane_segments"].values())[:2]
    second["id"] = first["id"]


def _duplicate_key(raw):
    key, seg = next(iter(raw["lane_segments"].items()))
    return json.dumps(raw).replace('"lane_segments": {', f'"lane_segments": {{"{key}": {json.dumps(seg)}, ', 1)


def _dangling(raw):
    lane = next(seg for seg in raw["lane_segments"].values() if seg.get("left_neighbor_id") is None)
    lane["successors"] = list(lane["successors"]) + [999999999]
    lane["left_neighbor_id"] = 888888888


def _no_lanes(raw):
    raw["lane_segments"] = {}


def _not_a_map(raw):
    del raw["lane_segments"]


def _set(table, name, values):
    return table.set_column(table.column_names.index(name), name, pa.array(values, table.schema.field(name).type))


def _no_focal_or_scored(table):
    category = np.minimum(table.column("object_category").to_numpy(), 1)
    return _set(_set(table, "object_category", category), "focal_track_id", ["none"] * table.num_rows)


def _focal(table):
    return table.column("focal_track_id")[0].as_py()


def _focal_unobserved(table):
    row = pc.and_(pc.equal(table["track_id"], _focal(table)), pc.equal(table["timestep"], 49))
    return table.filter(pc.invert(row))


def _other_agent(table):
    """A non-focal track observed at the current step."""
    ids = table.column("track_id").to_numpy(zero_copy_only=False)
    t = table.column("timestep").to_numpy()
    return sorted(set(ids[(t == 49) & (ids != _focal(table))]))[0]


def _other_unobserved(table):
    row = pc.and_(pc.equal(table["track_id"], _other_agent(table)), pc.equal(table["timestep"], 49))
    return table.filter(pc.invert(row))


def _bad_value(column, value, future=False):
    def fn(table):
        x = table.column(column).to_numpy().copy()
        t = table.column("timestep").to_numpy()
        x[np.flatnonzero(t >= 50 if future else t == 49)[0]] = value
        return _set(table, column, x)

    return fn


def _no_future(table):
    return table.filter(pc.less(table["timestep"], 50))


def _duplicate_rows(table):
    """The focal track's rows appended again, 25 m away (two states of one track at one step)."""
    again = table.filter(pc.equal(table["track_id"], _focal(table)))
    return pa.concat_tables([table, _set(again, "position_x", again.column("position_x").to_numpy() + 25.0)])


# --- the matrix -----------------------------------------------------------------------------------
@dataclass
class Case:
    id: str
    mutate: Callable
    error: Optional[str] = None  # a fragment of the ScenarioReadError message (regex)
    repaired: Optional[Callable] = None  # check of the scene built anyway
    doc: str = ""  # text of the docs table row (defaults to ``error``)
    require_future: bool = True


def _dangling_dropped(data, folder, original):
    # the scene is built, and exactly the two added references are dropped on top of the crop's own
    def dropped(f):
        return parse_av2_map(json.load(open(_files(f)[1])))[1]

    assert dropped(folder) == dropped(original) + 2
    ref = build_av2_scene(original)
    for rel in ("successor", "left", "right"):
        key = [e for e in data.edge_types if e[0] == "lane" and e[2] == "lane" and e[1].startswith(rel)]
        assert all(torch.equal(data[k].edge_index, ref[k].edge_index) for k in key)


def _one_more_dropped(data, folder, original):
    ref = build_av2_scene(original)
    assert data.num_dropped_agents == ref.num_dropped_agents + 1
    assert data["agent"].num_nodes == ref["agent"].num_nodes - 1


def _kept_without_y(data, folder, original):
    assert "y" not in data["agent"] and data["agent"].predict.any()


CASES = [
    Case("truncated parquet", _write_bytes(0, lambda b: b[:5000]), r"could not read AV2 scenario parquet"),
    Case("empty parquet", _write_bytes(0, lambda b: b""), r"could not read AV2 scenario parquet"),
    Case("parquet without rows", _edit_table(lambda t: t.slice(0, 0)), r"has no rows"),
    Case(
        "parquet without AV2 columns",
        _edit_table(lambda t: t.drop(["heading"])),
        r"is not an AV2 scenario: missing columns \['heading'\]",
    ),
    Case("missing parquet", _remove(0), r"has no file 'scenario_"),
    Case("truncated map JSON", _write_bytes(1, lambda b: b[:1000]), r"could not read AV2 map"),
    Case("empty map JSON", _write_bytes(1, lambda b: b""), r"could not read AV2 map .*: Expecting value"),
    Case("missing map", _remove(1), r"has no file 'log_map_archive_"),
    Case("not an AV2 map", _edit_map(_not_a_map), r"not an AV2 map \(no 'lane_segments' key\)"),
    Case("duplicate JSON key", _edit_map(_duplicate_key), r"the key '\d+' appears twice in one JSON object"),
    Case("one-point lane", _edit_map(_one_point), r"centerline needs at least two distinct points"),
    Case("zero-length lane", _edit_map(_zero_length), r"centerline needs at least two distinct points"),
    Case("duplicate lane ids", _edit_map(_duplicate_id), r"duplicate lane id \d+"),
    Case("map without lanes", _edit_map(_no_lanes), r"map has no lanes"),
    Case(
        "dangling successor / neighbour ids",
        _edit_map(_dangling),
        repaired=_dangling_dropped,
        doc="dropped (`MapElements.drop_dangling_references`",
    ),
    Case("no focal or scored agent", _edit_table(_no_focal_or_scored), r"has no focal or scored track"),
    Case(
        "focal agent not observed at the current step",
        _edit_table(_focal_unobserved),
        r"the focal track '\d+' is not observed at the current step \(timestep 49\)",
    ),
    Case(
        "other agent not observed at the current step",
        _edit_table(_other_unobserved),
        repaired=_one_more_dropped,
        doc="dropped, counted in `data.num_dropped_agents`",
    ),
    Case(
        "duplicate (track_id, timestep) rows",
        _edit_table(_duplicate_rows),
        r"has 110 duplicate \(track_id, timestep\) rows: track '\d+' has 2 rows at timestep 0 \(a scenario has "
        r"one row per track and timestep\)",
        doc="duplicate (track_id, timestep) rows: track '<track>' has <k> rows at timestep <t> (a scenario has one row "
        "per track and timestep)",
    ),
    Case(
        "NaN position",
        _edit_table(_bad_value("position_x", np.nan)),
        r"'history_position' has NaN or infinite values at observed steps",
    ),
    Case(
        "infinite position",
        _edit_table(_bad_value("position_y", np.inf)),
        r"'history_position' has NaN or infinite values at observed steps",
    ),
    Case(
        "NaN future position",
        _edit_table(_bad_value("position_x", np.nan, future=True)),
        r"'future_position' has NaN or infinite values at valid steps",
    ),
    Case(
        "NaN heading",
        _edit_table(_bad_value("heading", np.nan)),
        r"'history_yaw' has NaN or infinite values at observed steps",
    ),
    Case(
        "train / val scenario without future rows",
        _edit_table(_no_future),
        r"has no future rows for its focal or scored agents",
    ),
    Case(
        "test scenario without future rows",
        _edit_table(_no_future),
        repaired=_kept_without_y,
        doc="kept without `y`",
        require_future=False,
    ),
]


@pytest.fixture(scope="module")
def scenario_copy(av2_scenario_dir, tmp_path_factory):
    """A function: a fresh copy of the real scenario (a real folder of real files) under a new name."""
    base = tmp_path_factory.mktemp("bad")
    sid = osp.basename(av2_scenario_dir)

    def copy(name):
        folder = base / name / sid
        shutil.copytree(av2_scenario_dir, folder)
        return str(folder)

    return copy


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_scenario(case, scenario_copy, av2_scenario_dir):
    folder = scenario_copy(case.id.replace(" ", "_").replace("/", ""))
    case.mutate(folder)
    if case.error is not None:
        with pytest.raises(ScenarioReadError, match=case.error):
            build_av2_scene(folder, require_future=case.require_future)
    else:
        case.repaired(build_av2_scene(folder, require_future=case.require_future), folder, av2_scenario_dir)


def test_one_bad_scenario_never_costs_the_others(av2_scenario_dir, tmp_path):
    """All the bad scenarios in one split: each is skipped with its own reason, the good ones are kept."""
    split = tmp_path / "av2" / "val"
    sid = osp.basename(av2_scenario_dir)
    for i, case in enumerate([None] + CASES):
        name = "good" if case is None else f"case{i - 1:02d}"
        shutil.copytree(av2_scenario_dir, split / name)
        for prefix, ext in (("scenario_", ".parquet"), ("log_map_archive_", ".json")):
            os.rename(split / name / f"{prefix}{sid}{ext}", split / name / f"{prefix}{name}{ext}")
        if case is not None:
            case.mutate(str(split / name))
    ds = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=0, log=False)
    expected_kept = {"good"} | {f"case{i:02d}" for i, c in enumerate(CASES) if c.error is None and c.require_future}
    assert set(ds.scenario_ids) == expected_kept
    for i, case in enumerate(CASES):
        key = f"case{i:02d}"
        if case.error is not None:
            assert re.search(case.error, ds.skipped[key]), (case.id, ds.skipped[key])
        elif not case.require_future:  # a val split needs the future: this one is skipped here
            assert "has no future rows" in ds.skipped[key]


# --- model-level rows -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    return build_scene_graph(build_lane_graph(crossing_map()), crossing_tracks(20, 30))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return GoRela(hidden_channels=16, num_future_steps=30, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1)


def test_wrong_agent_feature_width(model):
    scene = build_scene_graph(build_lane_graph(crossing_map()), crossing_tracks(20, 30), num_freqs=8)
    with pytest.raises(
        ValueError,
        match=re.escape("data['agent'].x has shape [4, 20, 45] but this GoRela (num_freqs=16) expects [A, T_h, 77]"),
    ):
        model(scene)


def test_wrong_lane_feature_width(model, scene):
    bad = scene.clone()
    bad["lane"].x = bad["lane"].x[:, :-1]
    with pytest.raises(
        ValueError,
        match=re.escape(f"data['lane'].x has shape [{bad['lane'].num_nodes}, 44] but this GoRela expects [N, 45]"),
    ):
        model(bad)


@pytest.mark.parametrize("call", ["forward", "loss"])
def test_horizon_other_than_the_model(call, scene):
    model = GoRela(hidden_channels=16, num_future_steps=12, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "the scene's targets data['agent'].y have 30 future steps but this GoRela forecasts num_future_steps=12"
        ),
    ):
        model(scene) if call == "forward" else model.loss(scene)
    model.config.num_future_steps  # unchanged
    assert (
        GoRela(hidden_channels=16, num_future_steps=30, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1)(
            scene
        ).trajectories.shape[2]
        == 30
    )


def test_mixed_targets_in_one_batch(scene):
    without = scene.clone()  # as a test-split scene: no targets
    for key in ("y", "y_valid", "goal_node", "goal_offset", "supervise"):
        del without["agent"][key]
    with pytest.raises(ValueError, match="cannot batch scenes with targets and scenes without"):
        check_batchable([without, scene])


# --- the table itself -----------------------------------------------------------------------------
#: Rows tested elsewhere (or above, without a scenario folder): (input, a piece of its row).
DOC_ONLY = [
    ("wrong agent feature width", "this GoRela (num_freqs=16) expects [A, T_h, 77]"),
    ("wrong lane feature width", "but this GoRela expects [N, 45]"),
    ("horizon other than the model's", "but this GoRela forecasts num_future_steps=<n>"),
    ("non-finite agent or lane features", "data['agent'].x has a non-finite value (nan) at row <i>, step <t>, column"),
    ("feature of magnitude above 1e6", "has a value of magnitude above 1e6 (1e+30) at row <i>"),
    ("scenes with and without `y` in one batch", "cannot batch scenes with targets and scenes without"),
    ("relation typo", "that this layer has no weights for"),
    ("checkpoint that would run code", "refused to open checkpoint '<file>': it holds a 'posix.system'"),
    ("map cache that would run code", "refused to open map cache '<file>': it holds a 'posix.system'"),
    # gorela: tests/training/test_run_safety.py and tests/test_cli.py
    ("training split whose every scenario was skipped", "no training scenes: all <n> scenarios of '<root>/train' were"),
    ("validation split whose every scenario was skipped", "no validation scenes: all <n> scenarios of"),
    ("a new run into an `--out` holding a run", "holds another run (<out>/checkpoints/last.ckpt): continue it with"),
    ("`--resume` with other options", "the checkpoint's run was trained with other options: --hidden-channels 16"),
    ("`--resume` with `--max-epochs` below its epochs", "is below the <n> epochs the checkpoint has done"),
    ("truncated `last.ckpt` with `--resume last`", "--resume last: '<out>/checkpoints/last.ckpt' is not a checkpoint"),
    ("SIGTERM or SIGINT during training", "interrupted by SIGTERM at step <k>: saved the run to"),
    ("`gorela submit` with a HighwaySim checkpoint", "forecasts 12 steps of 0.5 s on highway scenes, an Argoverse 2"),
    ("Lightning option values", "unknown precision 'bf17' (did you mean 'bf16'?)"),
    ("`evaluate --json` into a missing folder", "the folder '<folder>' does not exist: create it or pass another path"),
    ("`gorela export` onto a file", "is a file: pass a folder for the XML files (OUT_DIR)"),
]


@pytest.mark.parametrize("where", ["agent", "lane"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e30])
def test_bad_feature_value_named_by_the_model(model, scene, where, value):
    bad = scene.clone()
    row = 3 if where == "agent" else 17
    if where == "agent":
        bad["agent"].x[row, 5, 2] = value
        place = f"row {row}, step 5, column 2"
    else:
        bad["lane"].x[row, 2] = value
        place = f"row {row}, column 2"
    what = "a non-finite value" if value != 1e30 else "a value of magnitude above 1e6"
    message = f"data['{where}'].x has {what} ({value:g}) at {place}; bad rows: 1 of {bad[where].num_nodes}"
    with pytest.raises(ValueError, match=re.escape(message)):
        model(bad)
    with pytest.raises(ValueError, match=re.escape(message)):
        model.loss(bad)


def test_bad_feature_names_its_scene_in_a_batch(model, scene):
    from torch_geometric.data import Batch

    good, bad = scene.clone(), scene.clone()
    good.scenario_id, bad.scenario_id = "good", "bad"
    bad["agent"].x[1, 0, 0] = float("nan")
    batch = Batch.from_data_list([good, bad])
    row = good["agent"].num_nodes + 1
    with pytest.raises(ValueError, match=re.escape(f"at row {row}, step 0, column 0 (scene 'bad')")):
        model(batch)


def test_every_case_is_a_row_of_the_docs_table():
    text = open(osp.join(REPO, "docs", "data.md")).read()
    table = text[text.index("### Bad inputs") :]
    table = table[: table.index("\n\n", table.index("|---"))]
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| Input")]
    inputs = [r.split("|")[1].strip() for r in rows]
    assert inputs == [c.id for c in CASES] + [name for name, _ in DOC_ONLY]
    for row, case in zip(rows, CASES):
        what = row.split("|", 2)[2]  # the columns after "input"
        pieces = [case.doc] if case.doc else _plain_pieces(case.error)
        for piece in pieces:
            assert piece in what, (case.id, piece, what)
    for row, (name, piece) in zip(rows[len(CASES) :], DOC_ONLY):
        assert piece in row.split("|", 2)[2], (name, piece, row)


def _plain_pieces(regex):
    """The literal parts of a message regex (around its ``\\d+`` and ``.*``), unescaped."""
    parts = (re.sub(r"\\(.)", r"\1", p).strip(" '") for p in re.split(r"'?\\d\+'?|\.\*", regex))
    return [p for p in parts if p]
