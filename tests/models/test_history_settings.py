"""The scene records the PairPose settings of its history inputs and GoRela
checks them against its own."""

import copy
import re

import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.data import build_scene_graph, history_pair_pose_settings
from pyg_gorela.data.synthetic import crossing_tracks
from pyg_gorela.models import GoRela


@pytest.fixture(scope="module")
def paper_scene(lane_graph):
    return build_scene_graph(lane_graph, crossing_tracks(20, 30), num_freqs=8, freq_mode="paper")


def test_scene_records_its_settings(scene, paper_scene, other_scene):
    assert (scene.history_num_freqs, scene.history_freq_mode) == (16, "inverse")
    assert history_pair_pose_settings(paper_scene) == (8, "paper")
    batch = Batch.from_data_list([scene, other_scene])
    assert history_pair_pose_settings(batch) == (16, "inverse")
    assert history_pair_pose_settings(batch.get_example(1)) == (16, "inverse")


def test_model_with_other_settings_names_both(paper_scene, small):
    model = GoRela(**small).eval()
    message = (
        "the scene's history features were built with num_freqs=8, freq_mode='paper' but this GoRela has "
        "num_freqs=16, freq_mode='inverse' (data['agent'].x has shape [4, 20, 45] but this GoRela (num_freqs=16) "
        "expects [A, T_h, 77]): build the scenes with the model's settings"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        model(paper_scene)
    with pytest.raises(ValueError, match=re.escape(message)):
        model.loss(paper_scene)


def test_freq_mode_alone_is_checked(scene, small):
    # same width of agent.x, so only the recorded setting tells them apart
    model = GoRela(**small, freq_mode="paper").eval()
    with pytest.raises(
        ValueError,
        match="^"
        + re.escape(
            "the scene's history features were built with num_freqs=16, freq_mode='inverse' but this GoRela has "
            "num_freqs=16, freq_mode='paper': build the scenes with the model's settings"
        )
        + "$",
    ):
        model(scene)


def test_matching_settings_run(paper_scene, small):
    model = GoRela(**small, num_freqs=8, freq_mode="paper").eval()
    assert torch.isfinite(model(paper_scene).trajectories).all()


def test_batch_of_scenes_built_differently(scene, lane_graph, small):
    odd = build_scene_graph(lane_graph, crossing_tracks(20, 30, seed=3), freq_mode="paper")
    batch = Batch.from_data_list([scene, odd])
    with pytest.raises(
        ValueError,
        match=re.escape(
            "the scenes of this batch were built with different history PairPose settings "
            "(num_freqs [16], freq_mode ['inverse', 'paper']): batch scenes built alike"
        ),
    ):
        GoRela(**small).eval()(batch)


def test_scene_without_recorded_settings_is_refused(scene, small):
    unrecorded = copy.copy(scene)
    del unrecorded.history_num_freqs, unrecorded.history_freq_mode
    message = (
        "the scene does not record the PairPose settings of data['agent'].x (data.history_num_freqs, "
        "data.history_freq_mode): build it with build_scene_graph"
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        history_pair_pose_settings(unrecorded)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        GoRela(**small).eval()(unrecorded)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        GoRela(**small).check_history_settings(unrecorded)
