"""ForecastingModule / ForecastingDataModule units: options, the optimiser, the augmented batch."""

import pytest
import torch
from torch_geometric.data import Batch

pytest.importorskip("lightning")

from pyg_gorela.data import build_lane_graph, build_scene_graph  # noqa: E402
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks  # noqa: E402
from pyg_gorela.training import ForecastingDataModule, ForecastingModule, build_model, metrics_table  # noqa: E402
from pyg_gorela.training.evaluation import evaluate  # noqa: E402
from pyg_gorela.training.module import lr_factor  # noqa: E402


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
    module = ForecastingModule(num_future_steps=30, model_kwargs={"hidden_channels": 16}, lr_step_size=15)
    conf = module.configure_optimizers()
    opt, sched = conf["optimizer"], conf["lr_scheduler"]["scheduler"]
    assert isinstance(opt, torch.optim.Adam) and opt.param_groups[0]["lr"] == 5e-4
    assert sched.step_size == 15 and sched.gamma == 0.25 and conf["lr_scheduler"]["interval"] == "epoch"


def test_schedules_by_step_decay_within_any_budget():
    # The paper's decay at epoch 15 of 17, as a fraction of the steps: 17 steps decay after step 14.
    step = lr_factor("step", 17)
    assert [step(i) for i in range(17)] == [1.0] * 15 + [0.25] * 2
    assert lr_factor("step", 100, 0.5, 0.5)(49) == 1.0 and lr_factor("step", 100, 0.5, 0.5)(50) == 0.5
    cosine = lr_factor("cosine", 11, gamma=0.1)
    values = [cosine(i) for i in range(11)]
    assert values[0] == 1.0 and values[-1] == pytest.approx(0.1) and values[5] == pytest.approx(0.55)
    assert all(a > b for a, b in zip(values, values[1:]))
    with pytest.raises(ValueError, match="'lr_schedule' must be one of"):
        lr_factor("linear", 10)
    with pytest.raises(ValueError, match="'lr_schedule' must be one of"):
        ForecastingModule(lr_schedule="linear")
    with pytest.raises(ValueError, match="'lr_decay_at' must be in"):
        ForecastingModule(lr_decay_at=0.0)


@pytest.mark.filterwarnings("ignore")
def test_a_short_run_gets_its_decay(tmp_path):
    import lightning.pytorch as L
    from torch_geometric.loader import DataLoader

    scene = build_scene_graph(build_lane_graph(crossing_map()), crossing_tracks())
    module = ForecastingModule(
        num_future_steps=30,
        model_kwargs={"hidden_channels": 8, "num_lane_layers": 1, "num_scene_layers": 1, "num_decoder_layers": 1},
    )
    trainer = L.Trainer(
        max_epochs=4,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=str(tmp_path),
    )
    trainer.fit(module, DataLoader([scene] * 2, batch_size=1))  # 8 steps: decay after step 7 (round(7.06))
    assert trainer.global_step == 8
    assert trainer.optimizers[0].param_groups[0]["lr"] == pytest.approx(5e-4 * 0.25)


@pytest.mark.filterwarnings("ignore:You are trying to `self.log")
def test_prepare_batch_is_reproducible_and_augments():
    module = ForecastingModule(num_future_steps=30, model_kwargs={"hidden_channels": 16}, max_train_agents=1)
    batch = _batch()
    a, b = module.prepare_batch(batch), module.prepare_batch(batch)
    assert torch.equal(a["agent"].y, b["agent"].y)  # same step, same draw
    assert not torch.allclose(a["agent"].y, batch["agent"].y)  # scaled
    per_scene = torch.bincount(batch["agent"].batch[a["agent"].predict], minlength=2)
    assert per_scene.tolist() == [1, 1]
    loss = module.training_step(batch, 0)
    assert torch.isfinite(loss)


def test_validation_seed_fixes_the_validation_scenes(tmp_path):
    # Two training seeds, one validation set: the scored scenes do not change with the seed.
    a = ForecastingDataModule(root=str(tmp_path), num_train=4, num_val=4, seed=0, val_seed=7, progress=False)
    b = ForecastingDataModule(root=str(tmp_path), num_train=4, num_val=4, seed=1, val_seed=7, progress=False)
    c = ForecastingDataModule(root=str(tmp_path), num_train=4, num_val=4, seed=1, progress=False)
    sets = {}
    for name, dm in (("a", a), ("b", b), ("c", c)):
        dm.prepare_data()
        dm.setup("fit")
        sets[name] = (dm.train_set[0]["agent"].pose, dm.val_set[0]["agent"].pose)
    assert torch.equal(sets["a"][1], sets["b"][1])  # same validation scenes
    assert not torch.equal(sets["a"][0], sets["b"][0])  # other training scenes
    assert not torch.equal(sets["b"][1], sets["c"][1])  # val_seed=None follows the seed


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
