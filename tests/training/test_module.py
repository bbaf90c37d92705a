"""ForecastingModule / ForecastingDataModule units: options, the optimiser, the augmented batch."""
import pytest
import torch
from torch_geometric.data import Batch

pytest.importorskip("lightning")

from pyg_gorela.data import build_lane_graph, build_scene_graph  # noqa: E402
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks  # noqa: E402
from pyg_gorela.training import ForecastingDataModule, ForecastingModule, build_model, metrics_table  # noqa: E402
from pyg_gorela.training.evaluation import evaluate  # noqa: E402


def _batch():
    scene = build_scene_graph(build_lane_graph(crossing_map()), crossing_tracks())
    return Batch.from_data_list([scene, scene])


def test_options_are_checked():
    with pytest.raises(ValueError, match="constant_velocity"):
        ForecastingModule("constant_velocity")
    with pytest.raises(ValueError, match="model"):
        build_model("gorela2", 30)
    with pytest.raises(ValueError, match="lr"):
        ForecastingModule(lr=0.0)
    with pytest.raises(ValueError, match="dataset"):
        ForecastingDataModule("nuscenes")
    with pytest.raises(ValueError, match="root"):
        ForecastingDataModule("av2")
    with pytest.raises(ValueError, match="train_fraction"):
        ForecastingDataModule(train_fraction=0.0)


def test_paper_optimiser():
    module = ForecastingModule(num_future_steps=30, model_kwargs={"hidden_channels": 16})
    conf = module.configure_optimizers()
    opt, sched = conf["optimizer"], conf["lr_scheduler"]["scheduler"]
    assert isinstance(opt, torch.optim.Adam) and opt.param_groups[0]["lr"] == 5e-4
    assert sched.step_size == 15 and sched.gamma == 0.25 and conf["lr_scheduler"]["interval"] == "epoch"


@pytest.mark.filterwarnings("ignore:You are trying to `self.log")
def test_prepare_batch_is_reproducible_and_augments():
    module = ForecastingModule(num_future_steps=30, model_kwargs={"hidden_channels": 16}, max_train_agents=1)
    batch = _batch()
    a, b = module.prepare_batch(batch), module.prepare_batch(batch)
    assert torch.equal(a["agent"].y, b["agent"].y)               # same step, same draw
    assert not torch.allclose(a["agent"].y, batch["agent"].y)     # scaled
    per_scene = torch.bincount(batch["agent"].batch[a["agent"].predict], minlength=2)
    assert per_scene.tolist() == [1, 1]
    loss = module.training_step(batch, 0)
    assert torch.isfinite(loss)


def test_datamodule_protocol():
    dm = ForecastingDataModule()
    assert dm.num_future_steps == 12 and dm.future_dt == 0.5 and dm.along_cross_track
    dm = ForecastingDataModule("av2", root="/nonexistent")
    assert dm.num_future_steps == 60 and not dm.along_cross_track


def test_evaluate_and_table():
    batch = _batch()
    cv = build_model("constant_velocity", 30)
    m = evaluate(cv, [batch])
    assert m["num_agents"] == 4 and m["minFDE_1"] == m["minFDE_6"]
    table = metrics_table({"cv": m})
    assert table.splitlines()[0].startswith("| model | minADE_1")
    with pytest.raises(ValueError, match="future steps"):
        evaluate(build_model("constant_velocity", 12), [batch])


@pytest.mark.parametrize("progress", [True, False])
def test_datamodule_progress_option_silences_generation(tmp_path, capfd, progress):
    dm = ForecastingDataModule(root=str(tmp_path), num_train=4, num_val=4, progress=progress)
    dm.prepare_data()
    err = capfd.readouterr().err
    assert ("Generating HighwaySim train" in err) == progress
    assert ("Generating HighwaySim val" in err) == progress
    if not progress:
        assert err == ""
    dm.setup("fit")  # the generated splits load (silently either way)
    assert len(dm.train_set) == 4 and len(dm.val_set) == 4
