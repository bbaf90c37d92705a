"""Resume from a checkpoint continues the run exactly; DDP over 2 CPU processes (gloo) trains and reduces the
validation metrics exactly (they equal the single-process metrics of the same checkpoint)."""

import dataclasses
import json
import os
import os.path as osp
import subprocess
import sys

import pytest
import torch

pytest.importorskip("lightning")

from pyg_gorela.training import SMOKE, evaluate, train  # noqa: E402
from pyg_gorela.models import GoRela, UnsafeCheckpointError  # noqa: E402
from pyg_gorela.serialization import safe_load  # noqa: E402
from pyg_gorela.training.evaluate_checkpoint import datamodule_from_checkpoint, load_checkpoint  # noqa: E402

REPO = osp.dirname(osp.dirname(osp.dirname(osp.abspath(__file__))))


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("highway"))


def _ckpt(out):
    # what gorela train writes opens with weights_only=True
    return safe_load(osp.join(out, "checkpoints", "last.ckpt"), what="checkpoint")


def _logged_steps(out, version):
    import csv

    with open(osp.join(out, "logs", f"version_{version}", "metrics.csv")) as f:
        return sorted(int(row["step"]) for row in csv.DictReader(f))


def test_resume_continues_exactly(data_root, tmp_path):
    base = dataclasses.replace(
        SMOKE, root=data_root, batch_size=4, max_epochs=3, num_train=12, compare_constant_velocity=False, lr_step_size=2
    )  # 3 steps/epoch, lr decays
    full = train(dataclasses.replace(base, out=str(tmp_path / "full")), print_table=False)
    # the same run, interrupted after its first epoch and resumed from its last checkpoint
    first = train(dataclasses.replace(base, out=str(tmp_path / "cut"), max_epochs=1), print_table=False)
    assert first.global_step == 3
    resumed = train(dataclasses.replace(base, out=str(tmp_path / "cut"), resume="last"), print_table=False)
    assert resumed.global_step == full.global_step == 9
    a, b = _ckpt(str(tmp_path / "full")), _ckpt(str(tmp_path / "cut"))
    assert a["global_step"] == b["global_step"] and a["epoch"] == b["epoch"]
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    opt_a, opt_b = a["optimizer_states"][0], b["optimizer_states"][0]
    assert opt_a["param_groups"][0]["lr"] == opt_b["param_groups"][0]["lr"] == pytest.approx(5e-4 * 0.25)
    for i, state in opt_a["state"].items():
        for k, v in state.items():
            assert torch.equal(v, opt_b["state"][i][k]), (i, k)
    assert a["lr_schedulers"] == b["lr_schedulers"]
    assert resumed.metrics == pytest.approx(full.metrics, rel=1e-9)
    # and it really continued rather than starting over (which would reach the same weights here): its log
    # (a new CSV version) starts at step 3, the uninterrupted run's at step 0
    assert _logged_steps(str(tmp_path / "cut"), 1)[0] == 3
    assert _logged_steps(str(tmp_path / "full"), 0)[0] == 0


def test_an_interrupted_run_leaves_its_last_epoch_checkpoint(data_root, tmp_path, monkeypatch):
    # validation only at the end (val_every=None): the checkpoint is still written after every epoch
    from lightning.pytorch.callbacks import Callback

    import pyg_gorela.training.run as run

    class Killed(Callback):
        def on_train_epoch_start(self, trainer, pl_module):
            if trainer.current_epoch == 1:
                raise RuntimeError("killed")

    make_trainer = run.make_trainer

    def interrupted(cfg):
        trainer = make_trainer(cfg)
        trainer.callbacks.append(Killed())
        return trainer

    monkeypatch.setattr(run, "make_trainer", interrupted)
    out = str(tmp_path / "cut")
    cfg = dataclasses.replace(
        SMOKE, root=data_root, batch_size=4, max_epochs=3, num_train=12, compare_constant_velocity=False, out=out
    )
    with pytest.raises(RuntimeError, match="killed"):
        train(cfg, print_table=False)
    assert _ckpt(out)["global_step"] == 3 and _ckpt(out)["epoch"] == 0


def test_resume_missing_checkpoint_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="resume"):
        train(dataclasses.replace(SMOKE, out=str(tmp_path), resume="last"))


class TouchMarker:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_resume_from_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    # refused before Lightning (whose own load may unpickle anything) opens it
    marker = tmp_path / "PWNED"
    path = tmp_path / "run" / "checkpoints" / "last.ckpt"
    path.parent.mkdir(parents=True)
    torch.save({"state_dict": {}, "hyper_parameters": {"model": "gorela"}, "loops": TouchMarker(marker)}, path)
    for resume in ("last", str(path)):
        cfg = dataclasses.replace(SMOKE, root=str(tmp_path / "data"), out=str(tmp_path / "run"), resume=resume)
        with pytest.raises(UnsafeCheckpointError, match=r"refused to open checkpoint .*it holds a 'posix.system'"):
            train(cfg, print_table=False)
    assert not marker.exists() and not (tmp_path / "data").exists()  # nothing ran, no data generated


def test_ddp_two_cpu_processes(data_root, tmp_path):
    out = str(tmp_path / "ddp")
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        osp.join(REPO, "examples", "train_gorela.py"),
        "--smoke",
        "--devices",
        "2",
        "--accelerator",
        "cpu",
        "--strategy",
        "ddp",
        "--root",
        data_root,
        "--out",
        out,
        "--no-baseline",
        "--threads",
        "1",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(osp.join(out, "metrics.json")) as f:
        result = json.load(f)
    # 16 training scenes, 8 per batch, sharded over 2 processes: 1 step per epoch
    assert result["global_step"] == SMOKE.max_epochs * 1
    ckpt = osp.join(out, "checkpoints", "last.ckpt")
    module = load_checkpoint(ckpt)
    single = evaluate(module.model, datamodule_from_checkpoint(ckpt).eval_loader("val"), along_cross_track=True)
    ddp = result["metrics"]
    # every validation agent counted exactly once over the two shards, and the same averages
    assert ddp["num_agents"] == single["num_agents"]
    for key, value in single.items():
        assert ddp[key] == pytest.approx(value, rel=1e-5, abs=1e-5), key


def test_training_with_a_reachable_decoder_region(data_root, tmp_path):
    # decoder_reach flows from the run configuration into the model and its checkpoint
    cfg = dataclasses.replace(
        SMOKE, root=data_root, out=str(tmp_path), decoder_reach=6.0, progress=False, compare_constant_velocity=False
    )
    result = train(cfg, print_table=False)
    model = load_checkpoint(result.checkpoint).model
    assert model.config.decoder_reach == 6.0
    # the model alone, without Lightning's module: the same configuration and weights
    alone = GoRela.from_checkpoint(result.checkpoint)
    assert alone.config == model.config and not alone.training
    for (key, a), (_, b) in zip(model.state_dict().items(), alone.state_dict().items()):
        assert torch.equal(a, b), key
    assert all(torch.isfinite(torch.tensor(v)) for v in result.metrics.values())
