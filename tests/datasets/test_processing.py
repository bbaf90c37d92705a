"""Processing that loses nothing: crashes, kills and interrupts are never recorded as bad scenarios, a
script without a ``__main__`` guard works, skipped scenarios are retried when their files change, and
splits know whether they need futures."""

import glob
import json
import os
import os.path as osp
import pickle
import signal
import subprocess
import sys
import textwrap

import pytest

from pyg_gorela.data.batching import SceneLoader, check_batchable
from pyg_gorela.datasets import Argoverse2
from pyg_gorela.datasets.argoverse2 import scenario_paths
from pyg_gorela.datasets.processing import ProcessingError, SkipReport, fingerprint, run_jobs, unguarded_main_line

pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow (the av2 extra) is needed to read AV2")

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
GOOD = ["good-1", "good-2", "good-3", "good-4"]


def _link(src_dir, split_dir, new_id):
    d = split_dir / new_id
    d.mkdir(parents=True)
    parquet, map_json = scenario_paths(src_dir)
    os.symlink(parquet, d / f"scenario_{new_id}.parquet")
    os.symlink(map_json, d / f"log_map_archive_{new_id}.json")
    return d


def _make_root(av2_scenario_dir, tmp_path, split="val"):
    """Four good scenarios and one whose parquet is not parquet."""
    split_dir = tmp_path / "av2" / split
    for sid in GOOD:
        _link(av2_scenario_dir, split_dir, sid)
    bad = _link(av2_scenario_dir, split_dir, "corrupt")
    os.remove(bad / "scenario_corrupt.parquet")
    (bad / "scenario_corrupt.parquet").write_bytes(b"PAR1 this is not parquet")
    return str(tmp_path / "av2")


def _processed_dir(root, split="val"):
    """The one processed folder of ``split`` (named by the hash of the default settings)."""
    found = glob.glob(osp.join(root, "processed", f"{split}_*"))
    assert len(found) == 1, found
    return found[0]


def _report(root, split="val"):
    path = osp.join(_processed_dir(root, split), "report.json")
    return json.load(open(path)) if osp.isfile(path) else {"skipped": {}}


class KillWorker:
    """pre_transform that kills its own (worker) process on its first scene, once (a marker file
    remembers, across processes)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __call__(self, data):
        if not osp.exists(self.marker):
            open(self.marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)
        return data


class InterruptOnce:
    """pre_transform that raises KeyboardInterrupt once, after ``after`` scenes of this copy (a worker
    unpickles a fresh copy for every job)."""

    def __init__(self, marker, after=0):
        self.marker, self.after, self.calls = str(marker), after, 0

    def __call__(self, data):
        self.calls += 1
        if self.calls > self.after and not osp.exists(self.marker):
            open(self.marker, "w").close()
            raise KeyboardInterrupt
        return data


def _check_clean_second_run(root, pre_transform=None, num_workers=2):
    ds = Argoverse2(root, split="val", num_workers=num_workers, log=False, pre_transform=pre_transform)
    assert ds.scenario_ids == GOOD and len(ds) == 4
    assert set(ds.skipped) == {"corrupt"} and "parquet" in ds.skipped["corrupt"]
    assert all(ds[i]["agent"].y.shape[1] == 60 for i in range(len(ds)))


def _run_script(tmp_path, root, guarded):
    body = (
        f"ds = Argoverse2({root!r}, split='val', num_workers=2, log=False)\nprint('LEN', len(ds), sorted(ds.skipped))\n"
    )
    if guarded:
        body = "if __name__ == '__main__':\n" + textwrap.indent(body, "    ")
    script = tmp_path / f"make_dataset_{'guarded' if guarded else 'unguarded'}.py"
    script.write_text("from pyg_gorela.datasets import Argoverse2\n" + body)
    env = dict(os.environ, PYTHONPATH=REPO, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    return script, out


def test_script_without_main_guard_then_with_it(av2_scenario_dir, tmp_path):
    """The sequence that lost every scenario: an unguarded script (its spawned workers would re-run it),
    then the same script guarded."""
    root = _make_root(av2_scenario_dir, tmp_path)
    script, out = _run_script(tmp_path, root, guarded=False)
    assert "LEN 4 ['corrupt']" in out.stdout
    warning = [line for line in out.stderr.splitlines() if "outside `if __name__" in line]
    assert len(warning) == 1, out.stderr
    assert f"{script}:2" in warning[0] and "processing 5 items in this process, not in 2 workers" in warning[0]
    assert set(_report(root)["skipped"]) == {"corrupt"}
    script, out = _run_script(tmp_path, root, guarded=True)
    assert "LEN 4 ['corrupt']" in out.stdout and "outside `if __name__" not in out.stderr


def test_worker_killed_mid_run(av2_scenario_dir, tmp_path):
    root = _make_root(av2_scenario_dir, tmp_path)
    kill = KillWorker(tmp_path / "killed")
    with pytest.raises(
        ProcessingError,
        match=r"Argoverse2: a worker process died .*no item was recorded as "
        r"bad: run it again to resume",
    ):
        Argoverse2(root, split="val", num_workers=2, log=False, pre_transform=kill)
    assert osp.exists(tmp_path / "killed")
    # nothing recorded about the scenarios that did not finish; what finished is kept
    assert set(_report(root)["skipped"]) <= {"corrupt"}
    done = {f[:-3] for f in os.listdir(_processed_dir(root)) if f.endswith(".pt")}
    assert done < set(GOOD)
    _check_clean_second_run(root, pre_transform=kill, num_workers=0)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_keyboard_interrupt_during_processing(av2_scenario_dir, tmp_path, num_workers):
    root = _make_root(av2_scenario_dir, tmp_path)
    interrupt = InterruptOnce(tmp_path / "interrupted", after=1 if num_workers == 0 else 0)
    with pytest.raises(KeyboardInterrupt):
        Argoverse2(root, split="val", num_workers=num_workers, log=False, pre_transform=interrupt)
    assert set(_report(root)["skipped"]) <= {"corrupt"}
    if num_workers == 0:  # in order: good-1 was finished before good-2 was interrupted, and is kept
        assert os.listdir(_processed_dir(root)).count("good-1.pt") == 1
    _check_clean_second_run(root, pre_transform=interrupt, num_workers=0)


def test_skipped_scenario_retried_when_its_files_change(av2_scenario_dir, tmp_path):
    root = _make_root(av2_scenario_dir, tmp_path)
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert len(ds) == 4 and set(ds.skipped) == {"corrupt"}
    report = _report(root)
    assert [f[0] for f in report["fingerprints"]["corrupt"]] == [
        "log_map_archive_corrupt.json",
        "scenario_corrupt.parquet",
    ]
    # unchanged files: still skipped, not retried
    assert len(Argoverse2(root, split="val", num_workers=0, log=False)) == 4
    # repaired: processed on the next instantiation and gone from the report
    bad = osp.join(root, "val", "corrupt", "scenario_corrupt.parquet")
    os.remove(bad)
    os.symlink(scenario_paths(av2_scenario_dir)[0], bad)
    ds = Argoverse2(root, split="val", num_workers=0, log=False)
    assert len(ds) == 5 and ds.skipped == {} and _report(root)["skipped"] == {}


def test_report_of_a_crashed_run_without_fingerprints_is_retried(av2_scenario_dir, tmp_path):
    """A report written before fingerprints existed (every scenario 'worker failed') loses nothing."""
    root = _make_root(av2_scenario_dir, tmp_path)
    folder = Argoverse2(root, split="val", num_workers=0, log=False).processed_dir
    os.remove(osp.join(folder, "records.jsonl"))  # nothing recorded as processed, every item in the report
    with open(osp.join(folder, "report.json"), "w") as f:
        json.dump({"skipped": {s: "worker failed: BrokenProcessPool: ..." for s in GOOD + ["corrupt"]}}, f)
    _check_clean_second_run(root, num_workers=0)


def _truncate_future(av2_scenario_dir, split_dir, sid):
    """A scenario whose parquet ends at the current step (timestep 49)."""
    d = _link(av2_scenario_dir, split_dir, sid)
    table = pq.read_table(scenario_paths(av2_scenario_dir)[0])
    keep = [t < 50 for t in table.column("timestep").to_pylist()]
    os.remove(d / f"scenario_{sid}.parquet")
    pq.write_table(table.filter(keep), d / f"scenario_{sid}.parquet")


@pytest.mark.parametrize("split", ["train", "val"])
def test_train_and_val_skip_scenarios_without_future(av2_scenario_dir, tmp_path, split):
    _link(av2_scenario_dir, tmp_path / "av2" / split, "good")
    _truncate_future(av2_scenario_dir, tmp_path / "av2" / split, "nofuture")
    ds = Argoverse2(str(tmp_path / "av2"), split=split, num_workers=0, log=False)
    assert ds.scenario_ids == ["good"]
    reason = _report(str(tmp_path / "av2"), split)["skipped"]["nofuture"]
    assert reason.startswith(
        "ScenarioReadError: AV2 scenario 'nofuture' has no future rows for its focal or "
        "scored agents (the parquet ends at the current step)"
    )


def test_test_split_keeps_scenes_without_y_and_batching_them_with_y_fails(av2_scenario_dir, tmp_path):
    _truncate_future(av2_scenario_dir, tmp_path / "av2" / "test", "nofuture")
    test = Argoverse2(str(tmp_path / "av2"), split="test", num_workers=0, log=False)
    assert test.scenario_ids == ["nofuture"] and "y" not in test[0]["agent"]
    _link(av2_scenario_dir, tmp_path / "av2" / "val", "good")
    val = Argoverse2(str(tmp_path / "av2"), split="val", num_workers=0, log=False)
    with_y, without_y = val[0], test[0]
    check_batchable([with_y, with_y])
    check_batchable([without_y, without_y])
    for scenes in ([with_y, without_y], [without_y, with_y]):
        with pytest.raises(
            ValueError,
            match=r"cannot batch scenes with targets and scenes without: scene \d "
            r"\('[\w-]+'\) has 'agent.y', scene \d \('[\w-]+'\) has not \(a "
            r"test-split scene",
        ):
            next(iter(SceneLoader(scenes, batch_size=2)))
    assert next(iter(SceneLoader([with_y, with_y], batch_size=2)))["agent"].y.shape[0] == 2 * with_y["agent"].num_nodes


def test_require_future_option(av2_scenario_dir, tmp_path):
    _truncate_future(av2_scenario_dir, tmp_path / "av2" / "val", "nofuture")
    ds = Argoverse2(
        str(tmp_path / "av2"),
        split="val",
        num_workers=0,
        log=False,
        require_future=False,
        processed_dir=str(tmp_path / "kept"),
    )
    assert ds.scenario_ids == ["nofuture"]
    with pytest.raises(ValueError, match="'num_workers' must be >= 0, got -1"):
        Argoverse2(str(tmp_path / "av2"), split="val", num_workers=-1)


# --- the processing module itself -----------------------------------------------------------------
def _square(x):
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x * x


def test_run_jobs_results_and_item_errors():
    # (in worker processes: the Argoverse2 tests above, and HighwaySim's)
    out = {k: (r, e) for k, r, e in run_jobs(_square, [("a", 2), ("b", -1), ("c", 3)], 0)}
    assert out["a"] == (4, None) and out["c"] == (9, None)
    assert out["b"][0] is None and isinstance(out["b"][1], ValueError) and str(out["b"][1]) == "negative: -1"


def test_run_jobs_unpicklable_job_is_a_machinery_error():
    with pytest.raises(
        ProcessingError,
        match=r"item 'a' could not be passed to or from a worker process .*"
        r"must be picklable, or pass num_workers=0",
    ):
        list(run_jobs(_square, [("a", lambda: 0), ("b", 1)], 2, what="X"))


def test_run_jobs_rejects_negative_workers():
    with pytest.raises(ValueError, match="X: 'num_workers' must be >= 0, got -2"):
        list(run_jobs(_square, [], -2, what="X"))


def test_skip_report_and_fingerprint(tmp_path):
    (tmp_path / "a").write_text("1")
    fp = fingerprint(str(tmp_path))
    assert [f[:2] for f in fp] == [["a", 1]]
    assert fingerprint(str(tmp_path / "missing")) == []
    assert fingerprint([str(tmp_path / "missing.txt")]) == [["missing.txt", -1, -1]]
    report = SkipReport(str(tmp_path / "out" / "report.json"))
    report.record("x", "broken", fp)
    report.save()
    again = SkipReport(str(tmp_path / "out" / "report.json"))
    assert again.skipped == {"x": "broken"} and again.is_skipped("x", fp) and not again.is_skipped("y", fp)
    (tmp_path / "a").write_text("22")
    assert not again.is_skipped("x", lambda: fingerprint(str(tmp_path)))
    (tmp_path / "out" / "report.json").write_text("{not json")
    assert SkipReport(str(tmp_path / "out" / "report.json")).skipped == {}


def test_unguarded_main_line_is_none_under_pytest():
    # pytest's own entry point is guarded, and this is not a script's top level
    assert unguarded_main_line() is None
    assert pickle.loads(pickle.dumps(ProcessingError("x"))).args == ("x",)


def test_highway_sim_in_workers_survives_a_killed_worker(tmp_path):
    """HighwaySim generates through the same runner: a killed worker raises ProcessingError, and the next
    run (in worker processes) completes the split with the scenes a single process generates."""
    from pyg_gorela.datasets import HighwaySim

    kwargs = dict(warmup_seconds=8.0, scenes_per_map=2, maps_per_batch=1, log=False)
    kill = KillWorker(tmp_path / "killed")
    with pytest.raises(ProcessingError, match="HighwaySim: a worker process died"):
        HighwaySim(str(tmp_path / "workers"), "train", num_scenes=4, num_workers=2, pre_transform=kill, **kwargs)
    ds = HighwaySim(str(tmp_path / "workers"), "train", num_scenes=4, num_workers=2, pre_transform=kill, **kwargs)
    ref = HighwaySim(str(tmp_path / "serial"), "train", num_scenes=4, num_workers=0, **kwargs)
    assert len(ds) == 4 and len(ds.stats) == 4
    for i in range(4):
        assert ds[i].scenario_id == ref[i].scenario_id
        assert (ds[i]["agent"].y == ref[i]["agent"].y).all()


def test_scene_files_round_trip_plain_data(tmp_path):
    """Every dtype, empty and 0-dim tensors, graph-level values, Data and HeteroData come back equal; a
    tensor shared by two scenes stays one tensor; the same scenes give the same bytes."""
    import torch
    from torch_geometric.data import Data, HeteroData

    from pyg_gorela.datasets.processing import load_scenes, save_scenes

    shared = torch.arange(12, dtype=torch.float32).view(3, 4)
    scenes = []
    for k in range(2):
        data = HeteroData()
        data["lane"].x = shared
        data["agent"].x = torch.randn(2, 5, 3, dtype=torch.float64)
        data["agent"].mask = torch.tensor([True, k == 0])
        data["agent"].none = torch.zeros(0, 2, dtype=torch.long)
        data["agent", "to", "lane"].edge_index = torch.tensor([[0, 1], [2, k]])
        data.scalar = torch.tensor(3.5)
        data.scenario_id, data.track_ids, data.window = f"s{k}", ["a", "b"], (1.0, None)
        scenes.append(data)
    scenes.append(Data(x=torch.ones(2, 2, dtype=torch.int32), name="plain"))
    (tmp_path / "other").mkdir()
    a, b = str(tmp_path / "a.pt"), str(tmp_path / "other" / "a.pt")  # torch names the archive by the file
    save_scenes(a, scenes)
    save_scenes(b, scenes)
    assert open(a, "rb").read() == open(b, "rb").read()
    back = load_scenes(a)
    assert [type(s) for s in back] == [HeteroData, HeteroData, Data]
    for s, r in zip(scenes, back):
        for x, y in zip(s.stores, r.stores):
            assert list(x.keys()) == list(y.keys())
            for key in x.keys():
                if isinstance(x[key], torch.Tensor):
                    assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key
                else:
                    assert x[key] == y[key], key
    assert back[0]["lane"].x is back[1]["lane"].x
    with pytest.raises(TypeError, match=r"scene 0 is a dict: processed scenes are Data or HeteroData objects"):
        save_scenes(a, [{"x": 1}])
    with pytest.raises(TypeError, match=r"data\['agent'\]\.odd is a builtins\.set: processed scenes hold tensors"):
        scenes[0]["agent"].odd = {1}
        save_scenes(a, scenes)
