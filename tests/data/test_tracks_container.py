import math

import numpy as np
import torch
import pytest

from pyg_gorela.data import DEFAULT_BOX_SIZE, OBJECT_TYPES, default_box_size


def test_types_and_shapes(tracks):
    tracks.validate()
    assert tracks.num_agents == 4 and tracks.num_history == 20
    assert tracks.history_position.dtype == np.float64 and tracks.history_observed.dtype == bool
    assert tracks.object_type.dtype == np.int64


def test_default_box_sizes():
    assert set(DEFAULT_BOX_SIZE) == set(OBJECT_TYPES)
    sizes = default_box_size(np.array([OBJECT_TYPES.index("bus"), OBJECT_TYPES.index("pedestrian")]))
    assert sizes.shape == (2, 2) and sizes[0, 0] > sizes[1, 0] > 0


def test_nan_at_unobserved_steps_is_fine(tracks):
    assert np.isnan(tracks.history_position[1, 0]).all() and not tracks.history_observed[1, 0]
    tracks.validate()


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda t: t.history_position.__setitem__((2, 3, 0), np.nan), "'history_position' has NaN.*'c'"),
        (lambda t: t.history_yaw.__setitem__((0, 4), np.inf), "'history_yaw' has NaN.*'a'"),
        (lambda t: setattr(t, "history_yaw", t.history_yaw[:, :5]), "'history_yaw' must have shape"),
        (lambda t: setattr(t, "size", -t.size), "'size' must be finite and positive"),
        (lambda t: setattr(t, "object_type", np.array([0, 1, 2, 99])), "'object_type'"),
        (lambda t: t.future_position.__setitem__((0, 2, 1), np.nan), "'future_position' has NaN.*'a'"),
        (lambda t: setattr(t, "track_ids", ["a", "a", "b", "c"]), "duplicate"),
        (lambda t: setattr(t, "history_dt", 0.0), "'history_dt'"),
    ],
)
def test_validate_names_the_problem(tracks, bad, match):
    bad(tracks)
    with pytest.raises(ValueError, match=match):
        tracks.validate()


def test_no_agents_rejected(tracks):
    with pytest.raises(ValueError, match="no agents"):
        tracks.select(np.zeros(4, dtype=bool)).validate()


def test_select_and_transform(tracks):
    sub = tracks.select(np.array([2, 0]))
    assert sub.track_ids == ["c", "a"]
    np.testing.assert_array_equal(sub.history_position[1], tracks.history_position[0])
    moved = tracks.transform(math.pi / 2, (100.0, 0.0))
    obs = tracks.history_observed
    np.testing.assert_allclose(moved.history_position[0, -1], [100 + 1.75, -40.0], atol=0.1)
    np.testing.assert_allclose(
        np.linalg.norm(moved.history_velocity[obs], axis=-1), np.linalg.norm(tracks.history_velocity[obs], axis=-1)
    )
    assert moved.future_position is not None and moved.track_ids == tracks.track_ids


# Conveniences: names for types, derived velocities and headings ###############################################

from pyg_gorela.data import (  # noqa: E402
    MIN_HEADING_SPEED,
    AgentTracks,
    build_lane_graph,
    build_scene_graph,
    history_velocity_from_positions,
    history_yaw_from_velocity,
)


def test_object_types_by_name():
    pos = np.zeros((3, 4, 2))
    tracks = AgentTracks(["a", "b", "c"], ["vehicle", "pedestrian", "bus"], pos)
    assert tracks.object_type.tolist() == [0, 1, 4] and tracks.object_type.dtype == np.int64
    assert AgentTracks(["a", "b"], ["cyclist", 0], pos[:2]).object_type.tolist() == [3, 0]
    assert AgentTracks(["a"], np.array([2]), pos[:1]).object_type.tolist() == [2]
    with pytest.raises(ValueError, match=r"unknown names \['car', 'truck'\]: the valid names are \['vehicle', "):
        AgentTracks(["a", "b", "c"], ["car", "vehicle", "truck"], pos)
    with pytest.raises(TypeError, match="names from OBJECT_TYPES or int indices"):
        AgentTracks(["a"], [1.5], pos[:1])


def test_defaults_of_a_tracks_built_from_positions_only():
    pos = np.stack([np.stack([np.arange(5.0), np.zeros(5)], -1)] * 2)
    pos[1, :2] = np.nan  # not yet seen
    tracks = AgentTracks(["car", "kid"], ["vehicle", "pedestrian"], pos)
    tracks.validate()
    assert tracks.history_observed.tolist() == [[True] * 5, [False, False, True, True, True]]
    np.testing.assert_array_equal(tracks.size, default_box_size(tracks.object_type))
    assert tracks.predict.tolist() == [True, True]
    with pytest.raises(ValueError, match=r"'history_position' must have shape \[A, T_h, 2\] to derive"):
        AgentTracks(["a"], ["vehicle"], np.zeros((1, 4, 3)))


def test_velocities_are_finite_differences_one_sided_at_the_ends():
    dt = 0.5
    t = np.arange(6) * dt
    pos = np.stack([t**2, 3.0 * t], -1)[None]  # x accelerates, y at 3 m/s
    observed = np.array([[True, True, True, False, True, True]])
    vel = history_velocity_from_positions(pos, observed, dt)
    # step 1: central over steps 0 and 2 (exact for a parabola: 2 t); steps 0, 2, 4, 5: one-sided
    expected_x = [
        (t[1] ** 2 - t[0] ** 2) / dt,  # first step: forward
        2 * t[1],  # central
        (t[2] ** 2 - t[1] ** 2) / dt,  # step 3 unobserved: backward
        0.0,  # unobserved
        (t[5] ** 2 - t[4] ** 2) / dt,  # step 3 unobserved: forward
        (t[5] ** 2 - t[4] ** 2) / dt,  # t = 0: backward
    ]
    np.testing.assert_allclose(vel[0, :, 0], expected_x, atol=1e-12)
    np.testing.assert_allclose(vel[0, :, 1], [3.0, 3.0, 3.0, 0.0, 3.0, 3.0], atol=1e-12)
    # a step observed alone has no neighbour: zero, and NaN at unobserved steps never enters
    lone = np.array([[False, True, False, False, False, False]])
    nan_pos = np.where(lone[..., None], pos, np.nan)
    assert np.array_equal(history_velocity_from_positions(nan_pos, lone, dt), np.zeros_like(pos))
    with pytest.raises(ValueError, match="'history_dt' must be finite and > 0"):
        history_velocity_from_positions(pos, observed, 0.0)


def test_headings_follow_the_motion_and_hold_when_stopped():
    vel = np.array(
        [
            [[0.0, 0.0], [0.1, 0.0], [0.0, 2.0], [0.0, 2.0], [0.0, 0.1], [0.0, 0.0]],  # starts, drives north, stops
            [[0.0, 0.0]] * 6,  # never moves
            [[-3.0, 0.0], [0.0, 0.0], [0.0, -3.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],  # west, then south
        ]
    )
    observed = np.ones((3, 6), bool)
    yaw = history_yaw_from_velocity(vel, observed)
    north, west, south = np.pi / 2, np.pi, -np.pi / 2
    np.testing.assert_allclose(yaw[0], [north] * 6)  # below MIN_HEADING_SPEED: the nearest heading
    np.testing.assert_allclose(yaw[1], np.zeros(6))
    np.testing.assert_allclose(yaw[2], [west, west, south, south, south, south])  # step 1: a tie, the earlier
    assert MIN_HEADING_SPEED == 0.5


def test_tracks_without_yaw_and_velocity_give_the_scene_of_hand_computed_ones(cmap):
    # What the user did: headings and velocities by hand; now left out, derived by the documented rule.
    dt = 0.1
    t = (np.arange(20) - 19) * dt
    pos = np.stack(
        [
            np.stack([-40.0 + 8.0 * t, np.full(20, -1.75)], -1),
            np.stack([np.zeros(20), 30.0 - 6.0 * t], -1),
        ]
    )
    future = pos[:, -1:] + (pos[:, -1:] - pos[:, -2:-1]) * np.arange(1, 31)[None, :, None]
    lane_graph = build_lane_graph(cmap, spacing=3.0)
    derived = AgentTracks(["a", "c"], ["vehicle", "cyclist"], pos, future_position=future)
    by_hand = AgentTracks(
        ["a", "c"],
        np.array([0, 3]),
        pos,
        history_yaw=np.stack([np.zeros(20), np.full(20, -np.pi / 2)]),
        history_velocity=np.stack([np.tile([8.0, 0.0], (20, 1)), np.tile([0.0, -6.0], (20, 1))]),
        history_observed=np.ones((2, 20), bool),
        size=np.array([[4.5, 2.0], [1.8, 0.7]]),
        predict=np.array([True, True]),
        future_position=future,
    )
    np.testing.assert_allclose(derived.history_velocity, by_hand.history_velocity, atol=1e-9)
    np.testing.assert_allclose(derived.history_yaw, by_hand.history_yaw, atol=1e-12)
    a, b = build_scene_graph(lane_graph, derived), build_scene_graph(lane_graph, by_hand)
    for key in ("x", "pose", "velocity", "history_pose", "type", "size", "y"):
        torch.testing.assert_close(a["agent"][key], b["agent"][key], atol=1e-5, rtol=0)
