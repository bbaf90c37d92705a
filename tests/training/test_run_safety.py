"""A training run never mixes with another, survives SIGTERM / SIGINT with a resumable checkpoint, and refuses
what cannot work before any work: each as a real `gorela train` process (or `cli.main`, for the refusals that
happen before any data is touched)."""

import dataclasses
import glob
import json
import os
import os.path as osp
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

pytest.importorskip("lightning")

from pyg_gorela import cli  # noqa: E402
from pyg_gorela.training import SMOKE, train  # noqa: E402
from pyg_gorela.training.interrupt import TrainingInterrupted  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))
ENV = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
EPOCHS, STEPS_PER_EPOCH = 8, 4  # 16 training scenes of --smoke, batches of 4


def gorela(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "pyg_gorela.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=str(cwd),
        timeout=900,
    )


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("highway"))


def run_args(data_root, out, *more):
    return [
        "train",
        "--smoke",
        "--root",
        data_root,
        "--out",
        out,
        "--batch-size",
        "4",
        "--max-epochs",
        str(EPOCHS),
        "--no-baseline",
        "--threads",
        "1",
        # a checkpoint file every step: the tests see when training has started
        "--checkpoint-every-steps",
        "1",
        *more,
    ]


def last(out):
    return torch.load(osp.join(out, "checkpoints", "last.ckpt"), map_location="cpu", weights_only=False)


def metrics(out):
    with open(osp.join(out, "metrics.json")) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def uninterrupted(data_root, tmp_path_factory):
    """A finished run of EPOCHS epochs: the reference of the interrupted ones."""
    work = tmp_path_factory.mktemp("full")
    out = str(work / "run")
    proc = gorela(*run_args(data_root, out), cwd=work)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert metrics(out)["global_step"] == EPOCHS * STEPS_PER_EPOCH
    return out


def checkpoints(out):
    folder = osp.join(out, "checkpoints")
    return sorted(os.listdir(folder)) if osp.isdir(folder) else []


# --- case 3: signals ------------------------------------------------------------------------------
@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_signal_saves_a_checkpoint_that_resumes_to_the_same_run(sig, status, data_root, uninterrupted, tmp_path):
    out = str(tmp_path / "cut")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pyg_gorela.cli", *map(str, run_args(data_root, out))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=str(tmp_path),
    )
    deadline = time.time() + 600
    while not any(f.startswith("epoch") for f in checkpoints(out)):  # training has started
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        if time.time() > deadline:
            proc.kill()
            pytest.fail("the run did not start training")
        time.sleep(0.01)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == status, err[-3000:]
    assert "Traceback" not in err
    step = last(out)["global_step"]
    assert 0 < step < EPOCHS * STEPS_PER_EPOCH  # stopped during training, with the step it had reached
    name = signal.Signals(sig).name
    path = osp.join(out, "checkpoints", "last.ckpt")
    assert err.splitlines()[-1] == (
        f"gorela: interrupted by {name} at step {step}: saved the run to {path}; continue it with the same "
        f"options and --resume last"
    )
    assert not osp.exists(osp.join(out, "metrics.json"))  # no result of an unfinished run
    resumed = gorela(*run_args(data_root, out, "--resume", "last"), cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    got, want = metrics(out), metrics(uninterrupted)
    assert got["global_step"] == want["global_step"]
    assert got["metrics"] == pytest.approx(want["metrics"], rel=1e-9, abs=1e-12)
    a, b = last(out), last(uninterrupted)
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert not any("-v" in f for f in checkpoints(out))


def test_resume_from_the_middle_of_an_epoch_is_exact(data_root, tmp_path, monkeypatch):
    # a real SIGTERM to this process at a step inside an epoch (step 5 of 3 x 3): the resumed run skips the
    # two batches its epoch had done and ends with the uninterrupted run's weights
    from lightning.pytorch.callbacks import Callback

    import pyg_gorela.training.run as run

    base = dataclasses.replace(
        SMOKE, root=data_root, batch_size=4, max_epochs=3, num_train=12, compare_constant_velocity=False
    )
    full = train(dataclasses.replace(base, out=str(tmp_path / "full")), print_table=False)

    class Kill(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == 4:
                os.kill(os.getpid(), signal.SIGTERM)

    make_trainer = run.make_trainer

    def with_kill(cfg):
        trainer = make_trainer(cfg)
        trainer.callbacks.append(Kill())
        return trainer

    handler = signal.getsignal(signal.SIGTERM)
    with monkeypatch.context() as patch:
        patch.setattr(run, "make_trainer", with_kill)
        with pytest.raises(TrainingInterrupted, match="interrupted by SIGTERM at step 5") as info:
            train(dataclasses.replace(base, out=str(tmp_path / "cut")), print_table=False)
    assert info.value.exit_status == 143 and info.value.checkpoint.endswith("last.ckpt")
    assert last(str(tmp_path / "cut"))["global_step"] == 5
    assert signal.getsignal(signal.SIGTERM) is handler  # the handlers are given back
    resumed = train(dataclasses.replace(base, out=str(tmp_path / "cut"), resume="last"), print_table=False)
    assert resumed.global_step == full.global_step == 9
    assert resumed.metrics == pytest.approx(full.metrics, rel=1e-9, abs=1e-12)
    a, b = last(str(tmp_path / "cut")), last(str(tmp_path / "full"))
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key


# --- case 2: one run per folder --------------------------------------------------------------------
def test_a_new_run_into_a_folder_holding_a_run(data_root, uninterrupted, tmp_path, capsys):
    out = str(tmp_path / "run")
    shutil.copytree(uninterrupted, out)
    old = metrics(out)
    # refused, before any work (no data is generated under the new root)
    fresh_root = str(tmp_path / "no_data_here")
    assert cli.main(run_args(fresh_root, out, "--max-epochs", "2")) == 2
    err = capsys.readouterr().err
    assert err == (
        f"gorela: error: --out '{out}' holds another run ({out}/checkpoints/last.ckpt): continue it with --resume "
        f"last, or start a new run in a new --out (or pass --overwrite to delete the old run)\n"
    )
    assert not osp.exists(fresh_root) and metrics(out) == old
    # --overwrite: a new run whose last.ckpt is its own, with nothing of the old one left
    proc = gorela(*run_args(data_root, out, "--max-epochs", "2", "--overwrite"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert last(out)["global_step"] == 2 * STEPS_PER_EPOCH and metrics(out)["global_step"] == 8
    assert checkpoints(out) == ["epoch001-step8.ckpt", "last.ckpt"]
    assert os.listdir(osp.join(out, "logs")) == ["version_0"]
    # a resume writes last.ckpt again (never last-v1.ckpt) and removes the stray versioned copies a kill
    # between two saves left
    for stray in ("epoch000-step3-v1.ckpt", "last-v1.ckpt"):
        shutil.copy(osp.join(out, "checkpoints", "last.ckpt"), osp.join(out, "checkpoints", stray))
    proc = gorela(*run_args(data_root, out, "--max-epochs", "3", "--resume", "last"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert last(out)["global_step"] == 3 * STEPS_PER_EPOCH
    assert checkpoints(out) == ["epoch002-step12.ckpt", "last.ckpt"]


def test_overwrite_and_resume_together(uninterrupted, capsys):
    assert cli.main(["train", "--smoke", "--out", uninterrupted, "--resume", "last", "--overwrite"]) == 2
    assert capsys.readouterr().err == (
        "gorela: error: --overwrite starts a new run and --resume continues one: pass only one of them\n"
    )


def test_resume_of_another_folders_checkpoint_into_a_folder_holding_a_run(uninterrupted, copied_run, capsys):
    other = osp.join(uninterrupted, "checkpoints", "last.ckpt")
    assert cli.main(["train", "--smoke", "--out", copied_run, "--resume", other]) == 2
    assert f"--out '{copied_run}' holds another run" in capsys.readouterr().err


# --- case 7: a resume that is not the checkpoint's run ----------------------------------------------
@pytest.fixture
def copied_run(uninterrupted, tmp_path):
    out = str(tmp_path / "run")
    shutil.copytree(uninterrupted, out)
    return out


@pytest.mark.parametrize(
    "more,message",
    [
        (
            ["--hidden-channels", "32"],
            "--resume last: the checkpoint's run was trained with other options: --hidden-channels 16 (this "
            "command: 32); pass the run's options to continue it, or start a new run in a new --out",
        ),
        (
            ["--hidden-channels", "32", "--lr", "1e-3", "--seed", "3"],
            "--resume last: the checkpoint's run was trained with other options: --hidden-channels 16 (this "
            "command: 32), --lr 0.0005 (this command: 0.001), --seed 0 (this command: 3);",
        ),
        (
            ["--max-epochs", "3"],
            f"--resume last: --max-epochs 3 is below the {EPOCHS} epochs the checkpoint has done: pass --max-epochs "
            f"{EPOCHS} or more (or start a new run in a new --out)",
        ),
    ],
    ids=["hidden-channels", "three options", "max-epochs"],
)
def test_resume_with_other_options_is_refused_before_any_work(copied_run, tmp_path, capsys, more, message):
    fresh_root = str(tmp_path / "no_data_here")
    assert cli.main(run_args(fresh_root, copied_run, "--resume", "last", *more)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gorela: error: ") and message in err, err
    assert not osp.exists(fresh_root)


def test_resume_from_a_truncated_last_checkpoint(copied_run, capsys):
    path = osp.join(copied_run, "checkpoints", "last.ckpt")
    with open(path, "rb") as f:
        content = f.read()
    with open(path, "wb") as f:
        f.write(content[: len(content) // 2])
    assert cli.main(["train", "--smoke", "--out", copied_run, "--resume", "last"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"gorela: error: --resume last: '{path}' is not a checkpoint")


# --- case 8: a checkpoint that does not fit the command ---------------------------------------------
def test_submit_with_a_highway_checkpoint_is_refused_before_any_work(uninterrupted, av2_scenario_dir, tmp_path, capsys):
    root = tmp_path / "av2"
    shutil.copytree(av2_scenario_dir, root / "test" / osp.basename(av2_scenario_dir))
    ckpt = osp.join(uninterrupted, "checkpoints", "last.ckpt")
    assert cli.main(["submit", ckpt, "--root", str(root), "--output", str(tmp_path / "s.parquet")]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"gorela: error: submit: '{ckpt}' forecasts 12 steps of 0.5 s on highway scenes, an Argoverse 2 "
        f"submission needs 60 steps of 0.1 s: pass a checkpoint trained with --dataset av2\n"
    )
    assert not osp.exists(root / "processed")  # nothing was processed


def test_evaluate_with_a_checkpoint_of_another_horizon_is_refused_before_any_work(
    uninterrupted, av2_scenario_dir, tmp_path, capsys
):
    root = tmp_path / "av2"
    shutil.copytree(av2_scenario_dir, root / "val" / osp.basename(av2_scenario_dir))
    ckpt = osp.join(uninterrupted, "checkpoints", "last.ckpt")
    assert cli.main(["evaluate", ckpt, "--dataset", "av2", "--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"gorela: error: the checkpoint '{ckpt}' predicts 12 steps but the data has 60: evaluate it on the "
        f"dataset it was trained on\n"
    )
    assert not osp.exists(root / "processed")


# --- cases 4 and 6: a split whose every scenario was skipped ----------------------------------------
@pytest.mark.parametrize("bad", ["train", "val"])
def test_av2_split_whose_every_scenario_is_skipped(bad, av2_scenario_dir, tmp_path, capsys):
    root = tmp_path / "av2"
    sid = osp.basename(av2_scenario_dir)
    for split in ("train", "val"):
        shutil.copytree(av2_scenario_dir, root / split / sid)
    parquet = root / bad / sid / f"scenario_{sid}.parquet"
    parquet.write_bytes(parquet.read_bytes()[:5000])
    out = tmp_path / "run"
    assert cli.main(["train", "--smoke", "--dataset", "av2", "--root", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    name = {"train": "training", "val": "validation"}[bad]
    assert err.startswith(
        f"gorela: error: no {name} scenes: all 1 scenarios of '{root / bad}' were skipped (the first, '{sid}': "
        f"ScenarioReadError: could not read AV2 scenario parquet"
    ), err
    (report,) = glob.glob(str(root / "processed" / f"{bad}_*" / "report.json"))  # the settings-hash folder
    assert err.rstrip().endswith(f"see {report}") and err.count("\n") == 1
    assert not osp.exists(out / "checkpoints") and not osp.exists(out / "metrics.json")  # no training
