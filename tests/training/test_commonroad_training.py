"""Training on CommonRoad recordings, fine-tuning with --init-from, the evaluation's window stride, and the
sim-to-real script, at smoke size on the shared US-101 recordings."""

import importlib.util
import json
import os
import os.path as osp

import pytest
import torch

pytest.importorskip("lightning")

from pyg_gorela import cli  # noqa: E402
from pyg_gorela.datasets import ForecastProtocol, protocol_from_checkpoint  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
SHARED = os.environ.get("PYG_GORELA_COMMONROAD_DIR", osp.join(REPO, "..", "shared", "data", "commonroad"))
US101 = osp.join(SHARED, "us101")
TRAIN, VAL = ["USA_US101-5_1_T-1.xml", "USA_US101-6_1_T-1.xml"], ["USA_US101-17_1_T-1.xml"]


def read(path):
    return torch.load(path, map_location="cpu", weights_only=False)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """DIR/train/ (two recordings) and DIR/val/ (a third), symbolic links to the shared files."""
    if not all(osp.isfile(osp.join(US101, f)) for f in TRAIN + VAL):
        pytest.skip(f"the shared US-101 recordings are not under {US101!r}")
    root = tmp_path_factory.mktemp("us101")
    for split, files in (("train", TRAIN), ("val", VAL)):
        (root / split).mkdir()
        for f in files:
            os.symlink(osp.join(US101, f), root / split / f)
    return str(root)


@pytest.fixture(scope="module")
def highway(tmp_path_factory):
    """A HighwaySim smoke checkpoint of another width than --smoke's (8 channels, not 16)."""
    root = tmp_path_factory.mktemp("highway")
    argv = ["train", "--smoke", "--hidden-channels", "8", "--root", str(root / "data"), "--out", str(root / "run")]
    assert cli.main(argv) == 0
    return str(root / "run" / "checkpoints" / "last.ckpt")


@pytest.fixture(scope="module")
def recorded(folders, tmp_path_factory):
    """A smoke run trained on the recordings, windows 0.5 s apart."""
    out = tmp_path_factory.mktemp("recorded")
    argv = ["train", "--smoke", "--dataset", "commonroad", "--root", folders, "--out", str(out), "--stride", "0.5"]
    assert cli.main(argv) == 0
    return str(out)


def test_train_on_recordings(recorded, folders, capsys):
    ckpt = osp.join(recorded, "checkpoints", "last.ckpt")
    hp = read(ckpt)["datamodule_hyper_parameters"]
    assert hp["dataset"] == "commonroad" and hp["root"] == folders
    # HighwaySim's windows by default, 0.5 s apart as asked, on 10 m lane nodes: saved in the checkpoint
    assert protocol_from_checkpoint(ckpt) == ForecastProtocol(5, 12, 0.1, 0.5, stride=0.5, scored="present")
    assert hp["commonroad_kwargs"]["spacing"] == 10.0
    saved = json.load(open(osp.join(recorded, "metrics.json")))
    assert saved["config"]["num_train"] is None  # every window, not --smoke's 16 scenes
    # its own data again: the validation folder's four windows, both baselines beside the model
    rows = cli.evaluate_main([ckpt])
    printed = capsys.readouterr().out
    assert "| constant_velocity_lane |" in printed and "minCTE_6" in printed
    assert rows["gorela"]["num_agents"] == saved["metrics"]["num_agents"]
    assert rows["constant_velocity"]["num_agents"] == rows["constant_velocity_lane"]["num_agents"]


def test_window_options(highway, folders):
    def windows(*extra):
        args = cli.train_parser().parse_args(["--dataset", "commonroad", "--root", folders, *extra])
        return cli.config_from_args(args).commonroad_kwargs

    assert windows()["protocol"] == ForecastProtocol(5, 12, 0.1, 0.5, stride=1.0, scored="present").to_dict()
    # a checkpoint's windows (HighwaySim's: 6.5 s apart) with the stride of --stride, and options on top
    kw = windows("--protocol-from", highway, "--future-steps", "6", "--future-dt", "1.0", "--lane-spacing", "5")
    assert kw["protocol"] == ForecastProtocol(5, 6, 0.1, 1.0, stride=1.0, scored="present").to_dict()
    assert kw["spacing"] == 5.0
    assert windows("--init-from", highway, "--scored", "full_window")["protocol"]["scored"] == "full_window"


def test_init_from_takes_the_weights_and_a_new_optimiser(highway, folders, tmp_path):
    out = tmp_path / "finetuned"
    argv = ["train", "--smoke", "--dataset", "commonroad", "--root", folders, "--out", str(out)]
    assert cli.main(argv + ["--init-from", highway, "--lr", "1e-9", "--max-epochs", "5", "--max-steps", "3"]) == 0
    init, tuned = read(highway), read(str(out / "checkpoints" / "last.ckpt"))
    # the checkpoint's model: 8 channels, not --smoke's 16
    assert tuned["hyper_parameters"]["model_kwargs"] == init["hyper_parameters"]["model_kwargs"]
    assert tuned["hyper_parameters"]["model_kwargs"]["hidden_channels"] == 8
    # its weights (three Adam steps of 1e-9 move nothing), a step count and Adam state of this run only
    for name, value in init["state_dict"].items():
        assert torch.allclose(tuned["state_dict"][name], value, atol=1e-7), name
    assert init["global_step"] == 4 and tuned["global_step"] == 3
    adam = tuned["optimizer_states"][0]["state"]
    assert all(float(s["step"]) == 3 for s in adam.values())
    # and its windows: HighwaySim's steps, the stride of --stride (1 s by default)
    assert protocol_from_checkpoint(str(out / "checkpoints" / "last.ckpt")).stride == 1.0


def test_usage_errors_name_the_option(highway, folders, tmp_path, capsys):
    def error(*argv):
        assert cli.main(list(argv)) == 2
        return capsys.readouterr().err

    assert "--stride describe(s) the windows of --dataset commonroad" in error("train", "--stride", "1")
    cr = ["train", "--dataset", "commonroad", "--root", folders]
    assert "--init-from takes the model and its hyper-parameters from the checkpoint: drop --hidden-channels" in error(
        *cr, "--init-from", highway, "--hidden-channels", "32"
    )
    assert "--init-from: the checkpoint predicts 12 future steps but the data has 6" in error(
        *cr, "--init-from", highway, "--future-steps", "6"
    )
    assert "--init-from: checkpoint 'nothing.ckpt' does not exist" in error(*cr, "--init-from", "nothing.ckpt")
    assert "does not exist" in error("train", "--dataset", "commonroad", "--root", str(tmp_path / "none"))
    (tmp_path / "only_train" / "train").mkdir(parents=True)
    (tmp_path / "only_train" / "train" / "a.xml").write_text("<commonRoad/>")
    assert "has no 'val' folder" in error("train", "--dataset", "commonroad", "--root", str(tmp_path / "only_train"))
    assert "evaluate: --stride cuts the windows of --dataset commonroad" in error("evaluate", highway, "--stride", "1")
    # a folder whose only recording is shorter than a window: named, before any training
    short = osp.join(SHARED, "USA_Peach-4_8_T-1.xml")
    if osp.isfile(short):
        root = tmp_path / "short"
        (root / "train").mkdir(parents=True)
        os.symlink(short, root / "train" / osp.basename(short))
        os.symlink(osp.join(folders, "val"), root / "val")
        err = error("train", "--smoke", "--dataset", "commonroad", "--root", str(root), "--out", str(tmp_path / "o"))
        assert "train: no CommonRoad scene under" in err and "RecordingTooShortError" in err


def test_evaluate_with_a_stride(highway, folders, capsys):
    argv = ["evaluate", highway, "--dataset", "commonroad", "--root", folders, "--split-folder", "val"]
    assert cli.main(argv + ["--stride", "1"]) == 0
    assert "2 scenes from 1 of 1 files (5 history steps at 0.1 s, 12 future steps at 0.5 s, windows 1 s apart)" in (
        capsys.readouterr().out
    )
    rows = cli.evaluate_main(argv[1:] + ["--stride", "0.5"])
    printed = capsys.readouterr().out
    assert "4 scenes from 1 of 1 files" in printed and "windows 0.5 s apart" in printed
    assert (
        "| gorela - constant_velocity_lane |" in printed
        and "95 % intervals of a bootstrap over the 1 recordings" in (printed)
    )
    speed = printed[printed.index("| speed (m/s) | agents |") :].splitlines()[2:8]
    assert sum(int(row.split("|")[2]) for row in speed) == rows["gorela"]["num_agents"]
    assert set(rows) == {"gorela", "constant_velocity", "constant_velocity_lane"}


def test_evaluate_takes_any_folder_as_a_commonroad_split(highway, folders, tmp_path, capsys):
    # a folder named after its recordings, as ../shared/data/commonroad/us101 is
    os.symlink(osp.join(folders, "val"), tmp_path / "us101")
    argv = ["evaluate", highway, "--dataset", "commonroad", "--root", str(tmp_path), "--split", "us101"]
    assert cli.main(argv + ["--stride", "1"]) == 0
    assert "2 scenes from 1 of 1 files" in capsys.readouterr().out
    assert cli.main(argv[:-1] + ["nowhere"]) == 2
    assert "evaluate: " in capsys.readouterr().err
    # a checkpoint's own split (HighwaySim here) is still one of three
    assert cli.main(["evaluate", highway, "--split", "us101"]) == 2
    assert "evaluate: --split must be train, val or test for --dataset highway, got 'us101'" in capsys.readouterr().err


def load_script():
    spec = importlib.util.spec_from_file_location("sim_to_real", osp.join(REPO, "examples/experiments/sim_to_real.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sim_to_real_script_one_fold(highway, folders, tmp_path, capsys):
    script = load_script()
    out, records, page, data = tmp_path / "out", tmp_path / "records", tmp_path / "page.md", tmp_path / "data"
    data.mkdir()
    for f in (TRAIN[0], VAL[0]):  # two recordings: the fold trains on one and scores the other
        os.symlink(osp.join(US101, f), data / f)
    common = ["--records", str(records), "--page", str(page), "--held-out", VAL[0]]
    argv = ["--checkpoint", highway, "--data", str(data), "--out", str(out), "--smoke", "--batch-size", "8"]
    rows = script.main(argv + common + ["--docs"])
    assert "training recordings_only without USA_US101-17_1_T-1.xml" in capsys.readouterr().out
    assert set(rows) == set(script.LABELS.values())
    assert len({row["num_agents"] for row in rows.values()}) == 1  # every model on the same vehicles
    text = page.read_text()
    assert "```{admonition} Placeholder numbers\n:class: warning\n" in text  # MyST, as Sphinx reads it
    assert "| HighwaySim, then fine-tuned on recordings |" in text
    assert "| recordings only - constant velocity along the lane |" in text and "leave-one-recording-out" in text
    assert "2 recordings of 8 to 10 s" in text
    verdict = (
        "| model | minFDE_1 / constant velocity | brier_minFDE_6 / constant velocity | minCTE_6 / constant velocity |"
    )
    assert (
        verdict in text and text.count("x (not resolved)") + text.count("x (smaller)") + text.count("x (larger)") == 12
    )
    # what is recorded is not trained again, and the page comes back from the records alone
    assert script.main(argv + common) == rows and "training" not in capsys.readouterr().out
    page.unlink()
    assert script.main(["--docs", *common]) == rows
    assert page.read_text() == text
