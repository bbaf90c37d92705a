"""Every ``gorela`` mistake prints one line on stderr naming the flag or file and exits with 2; ``gorela train``'s
options are the ``TrainConfig`` fields."""

import argparse
import dataclasses
import os
import os.path as osp
import re
import subprocess
import sys
import typing

import pytest
import torch

pytest.importorskip("lightning")

from pyg_gorela import cli  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.abspath(__file__)))


@pytest.fixture
def files(tmp_path):
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "tensor.pt")
    torch.save(
        {
            "state_dict": {},
            "hyper_parameters": {"model": "gorela"},
            "datamodule_hyper_parameters": {"dataset": "av2", "root": str(tmp_path / "gone")},
        },
        tmp_path / "av2.ckpt",
    )
    (tmp_path / "empty").mkdir()
    (tmp_path / "no_scenarios" / "train").mkdir(parents=True)
    (tmp_path / "no_scenarios" / "val").mkdir(parents=True)
    return tmp_path


MISTAKES = [
    (["trian"], "unknown command 'trian' (did you mean 'train'?); the commands are train, evaluate, submit"),
    (["frobnicate", "--x"], "unknown command 'frobnicate'; the commands are train, evaluate, submit"),
    (
        ["evaluate", "{t}/missing.ckpt"],
        "checkpoint '{t}/missing.ckpt' does not exist: pass a .ckpt file written by `gorela train`",
    ),
    (["evaluate", "{t}/notes.txt"], "'{t}/notes.txt' is not a checkpoint (torch.load failed: UnpicklingError"),
    (["evaluate", "{t}/tensor.pt"], "'{t}/tensor.pt' is a PyTorch file but not a gorela checkpoint"),
    (["evaluate", "{t}/empty"], "checkpoint '{t}/empty' is a folder, not a file"),
    (["evaluate", "{t}/av2.ckpt"], "--root '{t}/gone' does not exist"),
    (["evaluate"], "evaluate: give a checkpoint file or --pretrained NAME (one of the two)"),
    (["evaluate", "x.ckpt", "--num-scenes", "0"], "evaluate: argument --num-scenes: must be at least 1, got 0"),
    (
        ["evaluate", "x.ckpt", "--dataset", "highway", "--split", "tset"],
        "evaluate: --split must be train, val or test for --dataset highway, got 'tset'",
    ),
    (
        ["evaluate", "x.ckpt", "--dataset", "av2", "--split", "us101"],
        "evaluate: --split must be train, val or test for --dataset av2, got 'us101' (an Argoverse 2 folder of "
        "another name: --split-folder)",
    ),
    (
        ["evaluate", "{t}/missing.ckpt", "--device", "gpu"],
        "evaluate: --device gpu does not work here: Expected one of cpu, cuda, ",
    ),
    (["submit", "{t}/missing.ckpt", "--root", "{t}"], "checkpoint '{t}/missing.ckpt' does not exist"),
    (["submit", "x.ckpt", "--root", "{t}", "--device", "cuda:x"], "submit: --device cuda:x does not work here: "),
    (
        ["submit", "x.ckpt", "--root", "{t}", "--batch-size", "0"],
        "submit: argument --batch-size: must be at least 1, got 0",
    ),
    (["train", "--dataset", "av2"], "--dataset av2 needs --root: the folder holding <split>/<scenario_id>/"),
    (["train", "--dataset", "av2", "--root", "{t}/gone"], "--root '{t}/gone' does not exist"),
    (["train", "--dataset", "av2", "--root", "{t}/empty"], "--root '{t}/empty' has no 'train' folder"),
    (
        ["train", "--dataset", "av2", "--root", "{t}/no_scenarios"],
        "--root: '{t}/no_scenarios/train' holds no scenario folders",
    ),
    (["train", "--root", "{t}/notes.txt"], "--root '{t}/notes.txt' is a file: pass a folder"),
    (["train", "--num-val", "0"], "train: argument --num-val: must be at least 1, got 0 (see 'gorela train --help')"),
    (["train", "--num-train", "-3"], "train: argument --num-train: must be at least 1, got -3"),
    (["train", "--num-train", "many"], "train: argument --num-train: expected an integer or all, got 'many'"),
    (["train", "--batch-size", "0"], "train: argument --batch-size: must be at least 1, got 0"),
    (["train", "--max-epochs", "0"], "train: argument --max-epochs: must be at least 1, got 0"),
    (["train", "--num-workers", "-1"], "train: argument --num-workers: must be at least 0, got -1"),
    (["train", "--train-fraction", "0"], "train: argument --train-fraction: must be above 0, got 0"),
    (["train", "--lr=-1e-3"], "train: argument --lr: must be above 0, got -1e-3"),
    (["train", "--resume", "{t}/missing.ckpt"], "--resume: checkpoint '{t}/missing.ckpt' does not exist"),
    (
        ["train", "--resume", "last", "--out", "{t}/run"],
        "--resume last: no checkpoint at '{t}/run/checkpoints/last.ckpt'",
    ),
    (["train", "--out", "{t}/notes.txt"], "--out '{t}/notes.txt' is a file: pass a folder"),
    (
        ["evaluate", "{t}/av2.ckpt", "--json", "{t}/gone/metrics.json"],
        "--json '{t}/gone/metrics.json': the folder '{t}/gone' does not exist: create it or pass another path",
    ),
    (["evaluate", "{t}/av2.ckpt", "--json", "{t}/empty"], "--json '{t}/empty' is a folder: pass a file name"),
    (["export", "{t}/notes.txt"], "export: '{t}/notes.txt' is a file: pass a folder for the XML files (OUT_DIR)"),
    # Lightning's options: checked by the parser, or by building the trainer before any data is touched
    (
        ["train", "--devices", "0"],
        "train: argument --devices: expected a number of devices >= 1, -1 (every device), auto, or device "
        "indices such as 0,1; got '0'",
    ),
    (["train", "--devices", "abc"], "train: argument --devices: expected a number of devices >= 1"),
    (
        ["train", "--out", "{t}/run", "--root", "{t}/no_data", "--accelerator", "cpu", "--devices", "-1"],
        "the trainer options (--accelerator cpu --devices -1 --strategy auto) do not work here: `devices` "
        "selected with `CPUAccelerator` should be an int > 0.",
    ),
    (["train", "--strategy", "bogus"], "train: argument --strategy: unknown strategy 'bogus'; the choices are auto, "),
    (
        ["train", "--precision", "bf17"],
        "train: argument --precision: unknown precision 'bf17' (did you mean 'bf16'?); the choices are ",
    ),
    (["train", "--accelerator", "gpux"], "train: argument --accelerator: unknown accelerator 'gpux' (did you mean"),
]


@pytest.mark.parametrize("argv,message", MISTAKES, ids=[" ".join(a) for a, _ in MISTAKES])
def test_mistake_is_one_line_and_exit_2(files, capsys, argv, message):
    argv = [a.format(t=files) for a in argv]
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("gorela: error: ") and message.format(t=files) in err, err
    assert "Traceback" not in err and out == ""


@pytest.mark.skipif(torch.cuda.is_available(), reason="the machine has CUDA")
def test_gpu_without_cuda_before_any_work(files, capsys):
    argv = ["train", "--out", str(files / "run"), "--root", str(files / "no_data"), "--accelerator", "gpu"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err == (
        "gorela: error: the trainer options (--accelerator gpu --devices 1 --strategy auto) do not work here: "
        "No supported gpu backend found!\n"
    )
    assert not (files / "no_data").exists() and not (files / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="the machine has CUDA")
@pytest.mark.parametrize("command", [["evaluate", "--pretrained", "highway"], ["submit", "x.ckpt", "--root", "."]])
def test_cuda_device_without_cuda_before_any_work(command, capsys):
    assert cli.main([*command, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"gorela: error: {command[0]}: --device cuda does not work here: ") and err.count("\n") == 1


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root reads every file")
def test_unreadable_checkpoint(files, capsys):
    path = files / "locked.ckpt"
    path.write_bytes(b"x")
    path.chmod(0)
    assert cli.main(["evaluate", str(path)]) == 2
    assert f"cannot read checkpoint '{path}' (Permission denied)" in capsys.readouterr().err


@pytest.fixture
def checkpoint(tmp_path):
    """A real (untrained) ForecastingModule checkpoint on HighwaySim with no test split."""
    import lightning

    from pyg_gorela.training import ForecastingDataModule, ForecastingModule

    module = ForecastingModule(
        model="gorela",
        num_future_steps=12,
        model_kwargs=dict(hidden_channels=8, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1),
    )
    dm = ForecastingDataModule(dataset="highway", root=str(tmp_path / "hs"), num_train=4, num_val=2, num_test=0)
    path = tmp_path / "real.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "datamodule_hyper_parameters": dict(dm.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        path,
    )
    return str(path)


def test_checkpoint_that_does_not_fit_the_data(checkpoint, capsys):
    assert cli.main(["evaluate", checkpoint, "--split", "test"]) == 2
    err = capsys.readouterr().err
    assert (
        err.count("\n") == 1
        and "the 'test' split has no scenes in the checkpoint's data settings: pass "
        "num_scenes (gorela evaluate --num-scenes N)"
        in err
    ), err
    assert cli.main(["evaluate", checkpoint, "--dataset", "av2"]) == 2
    assert "--dataset av2 needs --root" in capsys.readouterr().err


def test_debug_shows_the_traceback(files):
    with pytest.raises(cli.UsageError, match="does not exist"):
        cli.main(["evaluate", str(files / "missing.ckpt"), "--debug"])
    with pytest.raises(cli.UsageError, match="unknown command 'trian'"):
        cli.main(["--debug", "trian"])


def test_real_process_prints_one_line(files):
    env = dict(os.environ, PYTHONPATH=REPO)
    run = subprocess.run(
        [sys.executable, "-m", "pyg_gorela.cli", "evaluate", str(files / "notes.txt")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr == (
        f"gorela: error: '{files / 'notes.txt'}' is not a checkpoint (torch.load failed: "
        f"UnpicklingError: {run.stderr.split('UnpicklingError: ', 1)[-1].split('): ')[0]}): pass "
        f"a .ckpt file written by `gorela train` (for example runs/gorela/checkpoints/"
        f"last.ckpt)\n"
    ), run.stderr


def test_stats_two_datasets(tmp_path, capsys):
    root = str(tmp_path / "hs")
    out = tmp_path / "stats.json"
    comparison = cli.stats_main(
        [f"highway:{root}:val", f"highway:{root}:test", "--num-scenes", "4", "--json", str(out)]
    )
    table = capsys.readouterr().out
    assert "| speed at t = 0 (m/s) |" in table and "| share of vehicles below 5 m/s at t = 0 |" in table
    import json

    saved = json.loads(out.read_text())
    assert set(saved) == {"first", "reference", "distance"}
    assert saved["distance"] == pytest.approx(comparison.distance, nan_ok=True)
    assert saved["first"]["num_scenes"] == 4
    low, high = saved["reference"]["intervals"]["lane_changes_per_km"]
    assert low <= saved["reference"]["lane_changes_per_km"] <= high


@pytest.mark.parametrize(
    "argv, message",
    [
        (["stats", "nope:x", "highway:y"], "'nope:x' is not KIND:ROOT[:SPLIT]"),
        (["stats", "highway:x"], "the following arguments are required: reference"),
        (["stats", "highway:x", "commonroad:/no/such:test"], "no folder '/no/such/test'"),
        (["stats", "highway:x", "highway:y", "--json", "/no/such/dir/s.json"], "the folder of '/no/such/dir/s.json'"),
    ],
)
def test_stats_mistakes(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not os.listdir(tmp_path)  # refused before any data was generated


class TouchMarker:
    """Unpickling this runs ``os.system("touch <marker>")``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture
def evil(tmp_path):
    """A checkpoint whose hyper-parameters run code when unpickled, as ``out/checkpoints/last.ckpt`` of a run."""
    path = tmp_path / "run" / "checkpoints" / "last.ckpt"
    path.parent.mkdir(parents=True)
    marker = tmp_path / "PWNED"
    torch.save(
        {
            "state_dict": {"model.w": torch.zeros(2)},
            "hyper_parameters": {"model": "gorela", "model_kwargs": {"hidden_channels": TouchMarker(marker)}},
        },
        path,
    )
    return path, marker


REFUSED = (
    "refused to open checkpoint '{}': it holds a 'posix.system', which is not a tensor, a plain container or an "
    "allow-listed type, so loading it could run code (a checkpoint you trust can be converted: see 'Opening files "
    "safely' in docs/model.md)\n"
)


@pytest.mark.parametrize("command", ["evaluate", "submit", "train --resume", "train --resume last"])
def test_checkpoint_that_would_run_code_is_refused(evil, tmp_path, capsys, command):
    path, marker = evil
    argv = {
        "evaluate": ["evaluate", str(path)],
        "submit": ["submit", str(path), "--root", str(tmp_path)],
        "train --resume": ["train", "--resume", str(path), "--out", str(tmp_path / "new")],
        "train --resume last": ["train", "--resume", "last", "--out", str(tmp_path / "run")],
    }[command]
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    flag = {"train --resume": "--resume: ", "train --resume last": "--resume last: "}.get(command, "")
    assert err == "gorela: error: " + flag + REFUSED.format(path) and out == ""
    assert not marker.exists()


def test_refused_checkpoint_in_a_real_process(evil):
    path, marker = evil
    env = dict(os.environ, PYTHONPATH=REPO)
    run = subprocess.run(
        [sys.executable, "-m", "pyg_gorela.cli", "evaluate", str(path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert run.returncode == 2 and run.stdout == "" and run.stderr == "gorela: error: " + REFUSED.format(path)
    assert not marker.exists()


def _shown_default(help_text):
    found = re.search(r"\(default: ([^;)]*)", help_text)
    return found and found.group(1)


def test_train_options_are_the_train_config_fields():
    from pyg_gorela.training import SMALL, TrainConfig

    assert SMALL == TrainConfig()  # the defaults --help shows are the fields'
    hints = typing.get_type_hints(TrainConfig)
    options = {action.dest: action for action in cli.train_parser()._actions}
    for field in dataclasses.fields(TrainConfig):
        name, default = field.name, field.default if field.default is not dataclasses.MISSING else None
        if name in cli._NON_OPTION_FIELDS:
            assert name not in options, name
            continue
        action = options[name]
        assert action.option_strings == ["--" + name.replace("_", "-")], name
        if isinstance(default, bool):
            assert isinstance(action, argparse._StoreTrueAction) and default is False, name
            continue
        assert action.default is None, name  # not given: the preset's value
        shown = _shown_default(action.help)
        if default is None:  # a default shown for None is what None means, e.g. 'all'
            if shown is not None and action.type is not None:
                try:
                    assert action.type(shown) is None, name
                except argparse.ArgumentTypeError:
                    pass
            continue
        assert shown is not None, f"--help of {name} shows no default"
        if action.choices is not None:
            assert shown == default and default in action.choices, name
            continue
        value = action.type(shown) if action.type is not None else shown
        kinds = tuple(k for k in typing.get_args(hints[name]) or (hints[name],) if k is not type(None))
        if kinds != (typing.Any,):
            assert isinstance(value, kinds) and not isinstance(value, bool), (name, value, kinds)
        assert value == (pytest.approx(default, rel=1e-6) if isinstance(default, float) else default), (name, shown)
    # the switches of the fields that are not options, and the defaults they switch off
    assert {"no_scale_augment", "no_baseline", "no_progress"} <= set(options)
    low, high = SMALL.scale_augment
    assert f"disable the {low:g}-{high:g} scale augmentation" == options["no_scale_augment"].help
    assert SMALL.compare_constant_velocity and SMALL.progress


def test_train_help_shows_the_defaults_of_the_config():
    help_text = " ".join(cli.train_parser().format_help().split())
    for shown in ("Adam learning rate (default: 0.0005;", "(default: 0.882353; the paper's epoch 15 of 17)"):
        assert shown in help_text
    assert "decoded agents per training scene, 'all' = paper (default: all)" in help_text


def test_decoder_layers_is_an_option_of_its_own():
    from pyg_gorela.training import FULL, SMALL

    # the main job: 2 layers in the lane and scene stacks, 3 in the goal decoder; the paper's: 3 each
    layers = ("num_lane_layers", "num_scene_layers", "num_decoder_layers")
    assert [SMALL.model_config()[k] for k in layers] == [2, 2, 3]
    assert [FULL.model_config()[k] for k in layers] == [3, 3, 3]
    cfg = cli.config_from_args(cli.train_parser().parse_args(["--decoder-layers", "1", "--num-layers", "4"]))
    assert [cfg.model_config()[k] for k in layers] == [4, 4, 1]


def test_pair_pose_displacement_option_reaches_the_model_and_fine_tuning(tmp_path):
    from pyg_gorela.models import GoRela
    from pyg_gorela.training import FULL, SMALL
    from pyg_gorela.training.run import with_init_checkpoint
    from pyg_gorela.training.run_checks import _differences

    # the main job has the Cartesian terms; the paper's configuration and the model's default do not
    assert SMALL.model_config()["pair_pose_displacement"] == "polar+cartesian"
    assert FULL.model_config()["pair_pose_displacement"] == GoRela().config.pair_pose_displacement == "polar"
    args = cli.train_parser().parse_args(["--pair-pose-displacement", "polar"])
    assert cli.config_from_args(args).model_config()["pair_pose_displacement"] == "polar"
    with pytest.raises(cli.UsageError, match="--pair-pose-displacement: invalid choice: 'cartesian'"):
        cli.train_parser().parse_args(["--pair-pose-displacement", "cartesian"])
    # --init-from takes it from the checkpoint; one written before the option has the paper's PairPose
    cases = [({"hidden_channels": 8}, "polar"), ({"pair_pose_displacement": "polar+cartesian"}, "polar+cartesian")]
    for kwargs, expected in cases:
        path = tmp_path / "init.ckpt"
        torch.save({"hyper_parameters": {"model": "gorela", "model_kwargs": kwargs}, "state_dict": {}}, path)
        cfg = with_init_checkpoint(dataclasses.replace(SMALL, init_from=str(path)))
        assert cfg.model_config()["pair_pose_displacement"] == expected
    # resuming such a checkpoint: the absent option is at its default there, not a difference
    old, new = {"model_kwargs": {"hidden_channels": 8}}, {"model_kwargs": {"hidden_channels": 8}}
    new["model_kwargs"]["pair_pose_displacement"] = "polar"
    assert _differences(old, new) == {}
    new["model_kwargs"]["pair_pose_displacement"] = "polar+cartesian"
    assert _differences(old, new) == {"--pair-pose-displacement": ("polar", "polar+cartesian")}
