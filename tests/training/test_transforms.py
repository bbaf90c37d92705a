"""Scale augmentation and agent sub-sampling (pyg_gorela.transforms)."""

import copy
import dataclasses
import re

import pytest
import torch
import torch_geometric.transforms
from torch_geometric.data import Batch

import pyg_gorela.transforms
from pyg_gorela.data import Crosswalk, MapElements, build_lane_graph, build_scene_graph, history_feature_dim
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks
from pyg_gorela.transforms import RandomSceneScale, sample_predicted_agents, scale_scene

SPACING, CONFLICT, AGENT_R, SUP_R = 3.0, 2.5, 100.0, 10.0


def _scaled_map(m: MapElements, s: float) -> MapElements:
    def sc(a):
        return None if a is None else a * s

    # A lane with neither width nor boundaries gets the builder's constant default width (3.5 m), which is a
    # prior, not a measurement of the world: give those lanes that width explicitly so that it scales.
    m = MapElements(
        [
            l if l.width is not None or l.left_boundary is not None else dataclasses.replace(l, width=3.5)
            for l in m.lanes
        ],
        m.crosswalks,
    )
    lanes = [
        dataclasses.replace(
            l,
            centerline=l.centerline * s,
            left_boundary=sc(l.left_boundary),
            right_boundary=sc(l.right_boundary),
            speed_limit=None if l.speed_limit is None else l.speed_limit * s,
            width=None if l.width is None else l.width * s,
        )
        for l in m.lanes
    ]
    return MapElements(lanes, [Crosswalk(c.id, c.polygon * s) for c in m.crosswalks])


def _scene(s: float = 1.0, **scene_kwargs):
    tracks = crossing_tracks()
    if s != 1.0:
        tracks = dataclasses.replace(
            tracks,
            history_position=tracks.history_position * s,
            history_velocity=tracks.history_velocity * s,
            size=tracks.size * s,
            future_position=tracks.future_position * s,
        )
    lane_graph = build_lane_graph(_scaled_map(crossing_map(), s), spacing=SPACING * s, conflict_radius=CONFLICT * s)
    return build_scene_graph(lane_graph, tracks, agent_radius=AGENT_R * s, supervise_radius=SUP_R * s, **scene_kwargs)


def _assert_same(a, b, atol):
    assert set(a.node_types) == set(b.node_types)
    for nt in a.node_types:
        assert set(a[nt].keys()) == set(b[nt].keys()), nt
        for key, va in a[nt].items():
            vb = b[nt][key]
            if torch.is_tensor(va) and va.is_floating_point():
                assert va.shape == vb.shape, (nt, key)
                # agent.x: the bearing features (sin b, cos b) of near-zero displacements (a pedestrian's
                # last 0.1 s) amplify float32 rounding of the stored positions to ~1e-4
                tol = max(atol, 2e-4) if (nt, key) == ("agent", "x") else atol
                assert torch.allclose(va.double(), vb.double(), atol=tol, rtol=1e-5), (
                    nt,
                    key,
                    (va.double() - vb.double()).abs().max(),
                )
            elif torch.is_tensor(va):
                assert torch.equal(va, vb), (nt, key)
    for et in a.edge_types:
        assert torch.equal(a[et].edge_index, b[et].edge_index), et
    assert torch.allclose(a.origin, b.origin, atol=1e-9)


def test_scale_one_is_identity():
    data = _scene()
    _assert_same(scale_scene(data, 1.0), data, atol=1e-5)


@pytest.mark.parametrize("s", [0.8, 1.17])
def test_scaled_scene_equals_scene_from_scaled_world(s):
    data = _scene()
    scaled = scale_scene(data, s)
    _assert_same(scaled, _scene(s), atol=2e-5)
    # and something really changed
    assert not torch.allclose(scaled["agent"].x, data["agent"].x, atol=1e-3)
    assert torch.allclose(scaled["agent"].y, data["agent"].y * s)


def test_scale_reads_the_pair_pose_settings_the_scene_records():
    data = _scene(num_freqs=4, freq_mode="paper")
    scaled = scale_scene(data, 1.17)
    assert scaled["agent"].x.shape[-1] == history_feature_dim(4)
    _assert_same(scaled, _scene(1.17, num_freqs=4, freq_mode="paper"), atol=2e-5)
    assert (scaled.history_num_freqs, scaled.history_freq_mode) == (4, "paper")
    # the same through the transform, and on a batch, with no freq_mode given
    batch = Batch.from_data_list([data, data])
    out = RandomSceneScale(1.17, 1.17)(batch)
    assert torch.equal(out["agent"].x[: data["agent"].num_nodes], scaled["agent"].x)


def test_scale_checks_a_given_freq_mode_against_the_scene():
    data = _scene(num_freqs=4, freq_mode="paper")
    message = "freq_mode='inverse' was given but the scene's history features were built with freq_mode='paper'"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        scale_scene(data, 1.2, freq_mode="inverse")
    with pytest.raises(ValueError, match=re.escape(message)):
        RandomSceneScale(freq_mode="inverse")(data)
    assert torch.equal(scale_scene(data, 1.2, freq_mode="paper")["agent"].x, scale_scene(data, 1.2)["agent"].x)


def test_scale_of_a_scene_without_recorded_settings_is_refused():
    unrecorded = copy.copy(_scene(num_freqs=4, freq_mode="paper"))
    del unrecorded.history_num_freqs, unrecorded.history_freq_mode
    with pytest.raises(ValueError, match=r"^the scene does not record the PairPose settings of data\['agent'\]\.x"):
        scale_scene(unrecorded, 1.2, freq_mode="paper")


def test_scale_does_not_modify_input():
    data = _scene()
    before = data["agent"].x.clone(), data["lane"].pose.clone()
    scale_scene(data, 1.2)
    assert torch.equal(data["agent"].x, before[0]) and torch.equal(data["lane"].pose, before[1])


def test_batch_gets_one_factor_per_scene():
    a, b = _scene(), _scene()
    batch = Batch.from_data_list([a, b])
    out = scale_scene(batch, torch.tensor([1.0, 1.2]))
    first, second = out.get_example(0), out.get_example(1)
    _assert_same(first, a, atol=1e-5)
    _assert_same(second, scale_scene(b, 1.2), atol=1e-5)
    g = torch.Generator().manual_seed(0)
    out = RandomSceneScale(generator=g)(batch)
    ratio = out["agent"].y[..., 0] / batch["agent"].y[..., 0].where(batch["agent"].y[..., 0].abs() > 1, torch.nan)
    r = [ratio[batch["agent"].batch == i].nan_to_num(0).max().item() for i in range(2)]
    assert all(0.8 <= x <= 1.2 for x in r) and abs(r[0] - r[1]) > 1e-6


def test_bad_factor_raises():
    with pytest.raises(ValueError, match="factor"):
        scale_scene(_scene(), 0.0)
    with pytest.raises(ValueError, match="low"):
        RandomSceneScale(1.2, 0.8)


def test_sample_predicted_agents():
    scenes = []
    for _ in range(3):
        d = _scene()
        d["agent"].predict = torch.ones(d["agent"].num_nodes, dtype=torch.bool)
        scenes.append(d)
    batch = Batch.from_data_list(scenes)
    out = sample_predicted_agents(batch, 2, torch.Generator().manual_seed(1))
    counts = torch.bincount(batch["agent"].batch[out["agent"].predict], minlength=3)
    assert counts.tolist() == [2, 2, 2]
    assert not (out["agent"].supervise & ~out["agent"].predict).any()
    # fewer predicted agents than the limit: all kept
    out = sample_predicted_agents(batch, 10)
    assert torch.equal(out["agent"].predict, batch["agent"].predict)
    with pytest.raises(ValueError, match="max_agents"):
        sample_predicted_agents(batch, 0)


def test_no_transform_shadows_a_pyg_transform():
    # `from torch_geometric.transforms import *` next to ours must not swap one
    # class for another of the same name and a different signature.
    assert set(pyg_gorela.transforms.__all__) & set(torch_geometric.transforms.__all__) == set()
