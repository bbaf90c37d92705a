"""Constant velocity along the lane: exact on straight and circular lanes, the successor rule, the fallback."""

import math

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from pyg_gorela.data.lane_graph import build_lane_graph
from pyg_gorela.data.map import Lane, MapElements
from pyg_gorela.data.scene_graph import build_scene_graph
from pyg_gorela.data.synthetic import crossing_map, crossing_tracks, straight
from pyg_gorela.data.tracks import AgentTracks
from pyg_gorela.models import ConstantVelocity, ConstantVelocityAlongLane
from pyg_gorela.testing import assert_se2_invariant

T_H, DT_H, T_F, DT_F = 5, 0.1, 12, 0.5
FUTURE_T = np.arange(1, T_F + 1) * DT_F


def scene(lanes, histories, spacing=10.0):
    """A scene of ``lanes`` and agents with the history positions ``histories`` ([T_H, 2] each), every agent
    predicted, yaw along its motion."""
    pos = np.stack([np.asarray(h, dtype=np.float64) for h in histories])
    d = np.diff(pos, axis=1)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    yaw = np.concatenate([yaw[:, :1], yaw], axis=1)
    a = len(histories)
    tracks = AgentTracks(
        track_ids=[str(i) for i in range(a)],
        object_type=np.zeros(a, dtype=np.int64),
        history_position=pos,
        history_yaw=yaw,
        history_velocity=np.zeros((a, T_H, 2)),
        history_observed=np.ones((a, T_H), dtype=bool),
        size=np.tile([4.5, 1.9], (a, 1)),
        predict=np.ones(a, dtype=bool),
        history_dt=DT_H,
    )
    return build_scene_graph(build_lane_graph(MapElements(lanes=lanes), spacing=spacing), tracks)


def forecast(data, **kwargs):
    """The forecasts ``[P, T_F, 2]`` in the map frame (float64)."""
    out = ConstantVelocityAlongLane(T_F, DT_F, DT_H, **kwargs)(data)
    assert out.trajectories.shape[1] == 1 and torch.equal(out.probabilities, torch.ones(out.num_agents, 1))
    return out.trajectories[:, 0].double().numpy() + data.origin.numpy()


def speeds(data):
    """The baseline's speed by definition: the last history displacement of the scene's own (float32) poses."""
    h = data["agent"].history_pose.double().numpy()
    return np.linalg.norm(h[:, -1, :2] - h[:, -2, :2], axis=-1) / DT_H


def line_history(start, direction, speed, offset=0.0):
    """History positions of an agent at ``start`` (t = 0) moving along ``direction`` at ``speed``, shifted
    ``offset`` to its left."""
    u = np.array([math.cos(direction), math.sin(direction)])
    n = np.array([-u[1], u[0]])
    t = (np.arange(T_H) - (T_H - 1)) * DT_H
    return np.asarray(start) + speed * t[:, None] * u + offset * n


def test_straight_lane_and_its_successor():
    lanes = [
        Lane(1, straight((0, 0), (100, 0), 3), successors=[2]),
        Lane(2, straight((100, 0), (300, 0), 2), predecessors=[1]),
    ]
    data = scene(lanes, [line_history((32.0, 0.4), 0.02, 15.0), line_history((3.0, -0.7), 0.0, 25.0)])
    v = speeds(data)
    s0 = np.array([32.0, 3.0])  # the agents' projections on the centreline
    expect = np.stack([s0[:, None] + v[:, None] * FUTURE_T, np.zeros((2, T_F))], -1)
    np.testing.assert_allclose(forecast(data), expect, atol=1e-4)
    # keeping the lateral offset: the same arc lengths, 0.4 m and -0.7 m to the side
    expect[0, :, 1], expect[1, :, 1] = 0.4, -0.7
    np.testing.assert_allclose(forecast(data, keep_offset=True), expect, atol=1e-4)
    # without the successor lane the path goes straight on past the last node: the same line here
    alone = scene([Lane(1, straight((0, 0), (100, 0), 3))], [line_history((32.0, 0.4), 0.02, 15.0)])
    np.testing.assert_allclose(forecast(alone)[0, :, 1], 0.0, atol=1e-4)


@pytest.mark.parametrize("turn", [1.0, -1.0])  # counter-clockwise (left) and clockwise (right)
@pytest.mark.parametrize("phi0", [0.02, 0.33, 0.37, 0.75])  # behind the first node, behind / ahead of a node
def test_circular_lane_is_followed_exactly(turn, phi0):
    R, v_true = 100.0, 20.0

    def on_circle(phi, r=R):  # angle phi on the circle of radius r about the lane's centre (0, turn * R)
        return np.stack([r * np.sin(phi), turn * (R - r * np.cos(phi))], -1)

    ang = np.linspace(0.0, math.pi, 3001)
    lane = Lane(1, on_circle(ang))
    for offset in (0.0, 1.2):  # on the centreline, and 1.2 m to the inside of the bend
        r = R - offset
        phi_hist = phi0 + (np.arange(T_H) - (T_H - 1)) * DT_H * v_true / r
        data = scene([lane], [on_circle(phi_hist, r)])
        v = speeds(data)[0]
        if offset == 0.0:  # moves on the centreline at its speed
            expect = on_circle(phi0 + v * FUTURE_T / R)
            np.testing.assert_allclose(forecast(data)[0], expect, atol=1e-4)
        else:  # started on the centreline (projected), or kept on its own circle of radius R - 1.2
            np.testing.assert_allclose(forecast(data)[0], on_circle(phi0 + v * FUTURE_T / R), atol=1e-4)
            expect = on_circle(phi0 + v * FUTURE_T / r, r)
            np.testing.assert_allclose(forecast(data, keep_offset=True)[0], expect, atol=1e-4)


def test_fork_takes_the_straightest_successor_then_the_lower_lane_id():
    def branch(i, angle, length=120.0):
        end = (100 + length * math.cos(angle), length * math.sin(angle))
        return Lane(i, straight((100, 0), end, 2), predecessors=[1])

    agent = [line_history((80.0, 0.0), 0.0, 10.0)]
    # a 25 degree left branch of the lower id and a straight one: the straight one
    lanes = [Lane(1, straight((0, 0), (100, 0), 2), successors=[3, 7]), branch(3, 0.44), branch(7, 0.0)]
    out = forecast(scene(lanes, agent))[0]
    np.testing.assert_allclose(out[:, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(out[:, 0], 80.0 + 10.0 * FUTURE_T, atol=1e-3)
    # two branches turning by the same angle: the lower lane id (5, to the right)
    lanes = [Lane(1, straight((0, 0), (100, 0), 2), successors=[8, 5]), branch(8, 0.35), branch(5, -0.35)]
    end = forecast(scene(lanes, agent))[0, -1]
    across = -math.sin(-0.35) * (end[0] - 100) + math.cos(-0.35) * end[1]  # distance from branch 5's line
    assert end[1] < -10 and abs(across) < 0.3


def test_off_lane_and_wrong_way_agents_keep_constant_velocity():
    lanes = [Lane(1, straight((0, 0), (200, 0), 2))]
    histories = [
        line_history((50.0, 6.0), 0.1, 12.0),  # 6 m beside the lane: farther than max_lane_distance
        line_history((60.0, 0.0), math.pi, 12.0),  # on the lane, driving against it
        line_history((70.0, 0.5), 1.2, 12.0),  # on the lane, crossing it at 69 degrees
        line_history((80.0, 1.0), 0.05, 12.0),  # on the lane
    ]
    data = scene(lanes, histories)
    cv = ConstantVelocity(T_F, DT_F, DT_H)(data).trajectories[:, 0].double().numpy() + data.origin.numpy()
    out = forecast(data)
    np.testing.assert_allclose(out[:3], cv[:3], atol=1e-6)
    np.testing.assert_allclose(out[3, :, 1], 0.0, atol=1e-4)
    # a wider reach and heading tolerance take the first and third onto the lane
    out = forecast(data, max_lane_distance=7.0, max_heading_difference=1.4)
    np.testing.assert_allclose(out[[0, 2], :, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(out[1], cv[1], atol=1e-6)


def test_batch_equals_scenes_and_agents_keep_to_their_scene():
    # the same place, a lane along x in one scene and along y in the other
    a = scene([Lane(1, straight((-100, 0), (100, 0), 2))], [line_history((0.0, 0.5), 0.0, 10.0)])
    b = scene([Lane(1, straight((0, -100), (0, 100), 2))], [line_history((0.5, 0.0), math.pi / 2, 10.0)])
    model = ConstantVelocityAlongLane(T_F, DT_F, DT_H)
    batch = model(Batch.from_data_list([a, b]))
    single = torch.cat([model(a).trajectories, model(b).trajectories])
    assert torch.allclose(batch.trajectories, single, atol=1e-5)
    assert batch.batch.tolist() == [0, 1]
    np.testing.assert_allclose(forecast(b)[0, :, 0], 0.0, atol=1e-4)  # on its own lane (x = 0), not on a's


def test_se2_invariant_on_a_crossing():
    lane_graph = build_lane_graph(crossing_map(), spacing=3.0)
    data = build_scene_graph(lane_graph, crossing_tracks())
    model = ConstantVelocityAlongLane(30, 0.1, 0.1)
    assert_se2_invariant(model, data, atol=1e-3)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="'max_lane_distance' must be a finite number > 0"):
        ConstantVelocityAlongLane(max_lane_distance=0.0)
    with pytest.raises(ValueError, match=r"'max_heading_difference' must lie in \(0, pi/2\)"):
        ConstantVelocityAlongLane(max_heading_difference=2.0)
    with pytest.raises(ValueError, match="'num_future_steps' must be an integer >= 1"):
        ConstantVelocityAlongLane(num_future_steps=0)
    data = scene([Lane(1, straight((0, 0), (100, 0), 2))], [line_history((10.0, 0.0), 0.0, 10.0)])
    del data["lane"].length
    with pytest.raises(ValueError, match=r"data\['lane'\] has no 'pose' and 'length'"):
        ConstantVelocityAlongLane()(data)
    assert "ConstantVelocityAlongLane(num_future_steps=60" in repr(ConstantVelocityAlongLane())
