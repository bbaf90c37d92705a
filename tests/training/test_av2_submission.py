"""AV2 leaderboard export on the real scenario."""

import copy
import os.path as osp
import subprocess

import numpy as np
import pytest
import torch
from torch_geometric.loader import DataLoader

pq = pytest.importorskip("pyarrow.parquet")

from pyg_gorela.datasets.argoverse2 import build_av2_scene  # noqa: E402
from pyg_gorela.training.av2_submission import (  # noqa: E402
    SUBMISSION_COLUMNS,
    forecast_rows,
    predict_submission,
    read_submission,
    write_submission,
)
from pyg_gorela.models import ConstantVelocity, GoRela  # noqa: E402

AV2_PYTHON = "/work/venv-av2/bin/python"


@pytest.fixture(scope="module")
def scene(request):
    d = request.getfixturevalue("av2_scenario_dir")
    return build_av2_scene(d)


def test_submission_of_real_scenario(scene, tmp_path):
    torch.manual_seed(0)
    model = GoRela.variant(
        "gorela", hidden_channels=16, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1, num_future_steps=60
    ).eval()
    other = copy.copy(scene)
    other.scenario_id = "second"
    path = predict_submission(model, DataLoader([scene, other], batch_size=2), str(tmp_path / "sub.parquet"))
    table = pq.read_table(path)
    assert table.column_names == SUBMISSION_COLUMNS
    import pyarrow as pa

    field = table.schema.field("predicted_trajectory_x").type
    assert pa.types.is_list(field) and field.value_type == pa.float64()
    sub = read_submission(path)
    assert sorted(sub) == sorted([scene.scenario_id, "second"])  # 6 rows each
    probs, trajs = sub[scene.scenario_id]
    focal = int(scene["agent"].focal.nonzero()[0, 0])
    assert list(trajs) == [scene.track_ids[focal]]
    assert trajs[scene.track_ids[focal]].shape == (6, 60, 2)
    assert np.isclose(probs.sum(), 1.0) and (np.diff(probs) <= 1e-12).all()
    assert table.num_rows == 12
    # the two copies are the same scene: the same forecast, whatever its place in the batch
    assert np.allclose(sub["second"][1][scene.track_ids[focal]], trajs[scene.track_ids[focal]], atol=1e-3)


def test_constant_velocity_rows_are_in_city_frame(scene, tmp_path):
    fc = ConstantVelocity(num_future_steps=60)(scene)
    rows = forecast_rows(fc, scene, tracks="scored")
    predicted = int(scene["agent"].predict.sum())
    assert len(rows) == predicted  # one mode per track
    focal = int(scene["agent"].focal.nonzero()[0, 0])
    first = rows[0]
    assert first[1] == scene.track_ids[focal]
    city_now = scene["agent"].pose[focal, :2].double() + scene.origin[0]
    # a constant-velocity step of 0.1 s is within a few metres of the current city position, which is far
    # (kilometres) from the origin of the map frame: the rows really are city coordinates
    assert city_now.abs().max() > 100
    step = np.array([first[3][0], first[4][0]])
    assert np.linalg.norm(step - city_now.numpy()) < 5.0
    write_submission(rows, str(tmp_path / "cv.parquet"))
    sub = read_submission(str(tmp_path / "cv.parquet"))
    assert len(sub[scene.scenario_id][1]) == predicted


def test_bad_input_raises(scene):
    fc = ConstantVelocity(num_future_steps=30)(scene)
    with pytest.raises(ValueError, match="60 future steps"):
        forecast_rows(fc, scene)
    with pytest.raises(ValueError, match="tracks"):
        forecast_rows(ConstantVelocity(num_future_steps=60)(scene), scene, tracks="all")


@pytest.mark.skipif(not osp.isfile(AV2_PYTHON), reason="the av2 reference venv is not installed")
def test_av2_reads_our_submission(scene, tmp_path):
    """Cross-check with av2's own ChallengeSubmission.from_parquet (validates shapes and probabilities)."""
    fc = ConstantVelocity(num_future_steps=60)(scene)
    path = write_submission(forecast_rows(fc, scene, tracks="scored"), str(tmp_path / "cv.parquet"))
    code = (
        "import sys; from pathlib import Path; "
        "from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission as C; "
        "s = C.from_parquet(Path(sys.argv[1])); "
        "print(len(s.predictions), sum(len(t) for _, t in s.predictions.values()))"
    )
    out = subprocess.run([AV2_PYTHON, "-c", code, path], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", str(int(scene["agent"].predict.sum()))]
